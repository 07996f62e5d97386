"""TOML tables into frozen dataclasses: the one configuration parser of the project.

Every configuration (``pipelines.toml``'s stage and run tables, its ``[benchmark]`` table, the
trainer's TOML files and ``--set`` overrides) is a frozen dataclass filled from a table by
``from_table``::

    @dataclass(frozen=True)
    class RunConfig:
        DEPRECATED_KEYS: ClassVar[dict[str, str]] = {"chunk_scans": "part_scans"}
        workers: int = 2
        part_scans: int = 25

    run = from_table(RunConfig, {"workers": 4}, where="run", file="pipelines.toml")

The field annotations are the schema (resolved with ``typing.get_type_hints``, not parsed as
text): ``bool``, ``int``, ``float`` (an integer widens), ``str``, ``Path`` (from a string),
``tuple[X, ...]`` (from an array), ``dict`` (any table), ``Any``, unions such as ``float | None``
or ``float | str`` (the first arm that takes the value), and nested dataclasses (a sub-table,
read the same way). Unknown keys, values of the wrong type and missing required keys raise a
one-line ``ConfigError`` naming the file, the table and the key:

    pipelines.toml: [run] workers must be an integer, got 'many'
    pipelines.toml: [run] unknown key(s) ['worker']; known: ['cache_dir', ...]

A class may rename a key and keep the old name working: ``DEPRECATED_KEYS`` maps old names to
new ones, and a table using an old name is read as the new one with a
``ConfigDeprecationWarning`` (a FutureWarning: shown to users by default).
"""

from __future__ import annotations

import dataclasses
import os
import tomllib
import types
import typing
import warnings
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, TypeVar

from adaptlps.shared.errors import ConfigError

T = TypeVar("T")

__all__ = [
    "ConfigDeprecationWarning",
    "check_keys",
    "from_table",
    "read_toml",
    "where_prefix",
]

_TRUE = ("true", "yes", "on")
_FALSE = ("false", "no", "off")


class ConfigDeprecationWarning(FutureWarning):
    """A configuration key or command that still works under an old name."""


def read_toml(path: str | os.PathLike) -> dict:
    """The parsed TOML file at ``path``.

    Raises:
        ConfigError: ``{path}: cannot read (...)`` or ``{path}: not valid TOML (...)``.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as err:
        raise ConfigError(f"{path}: cannot read ({err.strerror or err})") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: not valid TOML ({err})") from None


def where_prefix(file: str | os.PathLike | None = None, where: str = "") -> str:
    """The start of a configuration message: ``"file: [table] "`` (either part may be absent)."""
    return (f"{file}: " if file is not None else "") + (f"[{where}] " if where else "")


def check_keys(
    table: Mapping, known, *, where: str = "", file: str | os.PathLike | None = None
) -> None:
    """Raise ConfigError for keys of ``table`` not in ``known``, listing the known ones."""
    unknown = sorted(set(table) - set(known))
    if unknown:
        raise ConfigError(
            f"{where_prefix(file, where)}unknown key(s) {unknown}; known: {sorted(known)}"
        )


def from_table(
    cls: type[T],
    table: Mapping[str, Any],
    *,
    where: str = "",
    file: str | os.PathLike | None = None,
    base: T | None = None,
    convert: Mapping[str, Callable[[Any, str], Any]] | None = None,
    from_cli: bool = False,
) -> T:
    """An instance of the dataclass ``cls`` from a TOML table (see the module docstring).

    Args:
        cls: a dataclass; its annotations are the schema, its ``DEPRECATED_KEYS`` (old -> new
            name, optional) the aliases it still accepts.
        table: the parsed table.
        where: the table's name in messages, e.g. ``"pose"`` or ``"pairs.a-to-b.raycast"``;
            sub-tables are ``where.field``.
        file: the file (or another source, e.g. ``"--set"``) named in messages.
        base: the instance whose values the table changes (default: the class defaults; then
            fields without a default are required).
        convert: field name -> ``f(value, prefix)`` that builds that field's value itself
            (e.g. a model preset name or table); ``prefix`` is the message start.
        from_cli: also take the strings a command line gives: ``none``/``null`` for an optional
            field, ``true/false/yes/no/on/off`` for a boolean, and a scalar for a one-element
            tuple.

    Returns:
        The instance (its ``__post_init__`` checks run).

    Raises:
        ConfigError: unknown or missing keys, wrong types, a key given under both its old and
            new name, or what the class's own checks raise (prefixed with ``file``).
    """
    prefix = where_prefix(file, where)
    if not isinstance(table, Mapping):
        raise ConfigError(f"{prefix}expected a table, got {type(table).__name__}")
    table = _renamed(cls, dict(table), prefix)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    check_keys(table, fields, where=where, file=file)
    hints = typing.get_type_hints(cls)
    values = {}
    for key, raw in table.items():
        if convert and key in convert:
            values[key] = convert[key](raw, prefix)
            continue
        hint = hints[key]
        if _is_dataclass_type(hint):
            if not isinstance(raw, Mapping):
                raise ConfigError(f"{prefix}{key} must be a table, got {raw!r}")
            inner = getattr(base, key) if base is not None else _default(fields[key])
            values[key] = from_table(
                hint,
                raw,
                where=f"{where}.{key}" if where else key,
                file=file,
                base=inner if isinstance(inner, hint) else None,
                from_cli=from_cli,
            )
        else:
            values[key] = _coerce(raw, hint, f"{prefix}{key}", from_cli)
    if base is None:
        missing = [
            name for name, f in fields.items() if name not in values and _default(f) is _MISSING
        ]
        if missing:
            raise ConfigError(f"{prefix}needs {', '.join(repr(m) for m in missing)}")
    try:
        return dataclasses.replace(base, **values) if base is not None else cls(**values)
    except ConfigError as err:
        # The class's own checks name the table and the key; add the file.
        text = str(err)
        if file is not None and not text.startswith(f"{file}:"):
            raise ConfigError(f"{file}: {text}") from None
        raise
    except (TypeError, ValueError) as err:
        raise ConfigError(f"{prefix}{err}") from None


_MISSING = object()


def _default(f: dataclasses.Field):
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return _MISSING


def _renamed(cls, table: dict, prefix: str) -> dict:
    for old, new in getattr(cls, "DEPRECATED_KEYS", {}).items():
        if old not in table:
            continue
        if new in table:
            raise ConfigError(f"{prefix}{old} is the old name of {new}; give only {new}")
        warnings.warn(
            f"{prefix}{old} is deprecated; call it {new}",
            ConfigDeprecationWarning,
            stacklevel=3,
        )
        table[new] = table.pop(old)
    return table


def _is_dataclass_type(hint) -> bool:
    return isinstance(hint, type) and dataclasses.is_dataclass(hint)


def _coerce(value, hint, what: str, from_cli: bool):
    # Accept exactly what the annotation says, with the usual TOML widenings (int -> float,
    # array -> tuple); everything else is a ConfigError naming the key.
    if hint is Any:
        return value
    origin = typing.get_origin(hint)
    if origin in (types.UnionType, typing.Union):
        args = typing.get_args(hint)
        if type(None) in args and (
            value is None
            or (from_cli and isinstance(value, str) and value.lower() in ("none", "null"))
        ):
            return None
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, what, from_cli)
            except ConfigError:
                continue
        raise ConfigError(f"{what} must be {_describe(hint)}, got {value!r}")
    if origin is tuple:
        args = typing.get_args(hint)
        if from_cli and not isinstance(value, list | tuple):
            value = [value]
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{what} must be {_describe(hint)}, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], what, from_cli) for v in value)
        if args and len(args) != len(value):
            raise ConfigError(f"{what} must be {_describe(hint)}, got {value!r}")
        return tuple(_coerce(v, a, what, from_cli) for v, a in zip(value, args, strict=False))
    if origin is dict or hint is dict:
        if not isinstance(value, Mapping):
            raise ConfigError(f"{what} must be a table, got {value!r}")
        return dict(value)
    if hint is bool:
        if isinstance(value, bool):
            return value
        if from_cli and isinstance(value, str) and value.lower() in _TRUE + _FALSE:
            return value.lower() in _TRUE
        raise ConfigError(f"{what} must be true or false, got {value!r}")
    if hint is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise ConfigError(f"{what} must be an integer, got {value!r}")
    if hint is float:
        if isinstance(value, int | float) and not isinstance(value, bool):
            return float(value)
        raise ConfigError(f"{what} must be a number, got {value!r}")
    if hint is str:
        if isinstance(value, str):
            return value
        raise ConfigError(f"{what} must be a string, got {value!r}")
    if hint is Path:
        if isinstance(value, str | os.PathLike):
            return Path(value)
        raise ConfigError(f"{what} must be a path (a string), got {value!r}")
    raise ConfigError(f"{what}: unsupported type {hint}")


def _describe(hint) -> str:
    origin = typing.get_origin(hint)
    if origin in (types.UnionType, typing.Union):
        return " or ".join(_describe(a) for a in typing.get_args(hint) if a is not type(None))
    if origin is tuple:
        args = typing.get_args(hint)
        return f"a list of {_plural(args[0])}" if args else "a list"
    names = {
        bool: "true or false",
        int: "an integer",
        float: "a number",
        str: "a string",
        Path: "a path (a string)",
        dict: "a table",
    }
    return names.get(hint, names.get(origin, str(hint)))


def _plural(hint) -> str:
    return {int: "integers", float: "numbers", str: "strings", bool: "booleans"}.get(
        hint, _describe(hint)
    )
