"""JSON out of the project's values, and the one ``--json PATH`` convention of its commands.

``to_jsonable`` is the only sanitiser: zarr attributes, cache keys, checkpoints' configs, result
files and training logs all pass through it. ``write_json`` writes a command's machine-readable
result to a file, or to stdout for ``-``; ``json_option`` is the ``--json`` option every command
that emits JSON takes::

    --json PATH   write the result as JSON to PATH (parent folders are created)
    --json -      write it to stdout, alone: the human-readable report is left out
                  (warnings and errors still go to stderr)
    --json        (no value) the same as ``--json -``

Without ``--json`` a command prints its human-readable report only (``adaptlps-eval`` also
writes its JSON next to the checkpoint, as it always has).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
from collections.abc import Mapping
from pathlib import Path, PurePath
from typing import Any

import numpy as np

from adaptlps.shared.errors import ConfigError

STDOUT = "-"


def to_jsonable(value: Any, *, strict: bool = False) -> Any:
    """``value`` as plain JSON values: dicts with string keys, lists, str, int, float, bool, None.

    Converts dataclass instances (to dicts of their fields, at any depth; a field's metadata
    ``json_name`` renames it), mappings, tuples and
    lists, sets (sorted), numpy arrays and scalars, and paths (to strings). Dict keys become
    strings the way ``json.dumps`` writes them (``1`` -> ``"1"``, ``True`` -> ``"true"``).

    Args:
        value: the value.
        strict: NaN and +-inf become None (strict JSON, RFC 8259, what other tools read);
            otherwise they stay floats (Python's ``json`` writes them as ``NaN``/``Infinity``).

    Raises:
        TypeError: a value of another type (a model, a file handle, ...).
    """
    # np.generic first: np.float64 is also a float, np.str_ a str.
    if isinstance(value, np.generic):
        return to_jsonable(value.item(), strict=strict)
    if value is None or isinstance(value, bool | int | str):
        return value
    if isinstance(value, float):
        return None if strict and not math.isfinite(value) else value
    if isinstance(value, np.ndarray):
        return to_jsonable(value.tolist(), strict=strict)
    if isinstance(value, PurePath):
        return str(value)
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        # A renamed field may keep its old name here (field metadata "json_name"), so that the
        # cache keys and store attributes it enters stay as they were.
        return {
            f.metadata.get("json_name", f.name): to_jsonable(getattr(value, f.name), strict=strict)
            for f in dataclasses.fields(value)
        }
    if isinstance(value, Mapping):
        return {_key(k): to_jsonable(v, strict=strict) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [to_jsonable(v, strict=strict) for v in value]
    if isinstance(value, set | frozenset):
        return sorted(to_jsonable(v, strict=strict) for v in value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def _key(key) -> str:
    # As json.dumps converts keys, so that a dict means the same before and after a round trip.
    if isinstance(key, np.generic):
        key = key.item()
    if isinstance(key, bool) or key is None:
        return json.dumps(key)
    return str(key)


def dumps(value: Any, *, strict: bool = True, indent: int | None = 2) -> str:
    """JSON text of ``value`` (through ``to_jsonable``), ending in a newline."""
    return json.dumps(to_jsonable(value, strict=strict), indent=indent, allow_nan=not strict) + "\n"


def write_json(target: str | os.PathLike, value: Any, *, strict: bool = True) -> Path | None:
    """Write ``value`` as JSON to the file ``target``, or to stdout when ``target`` is ``-``.

    A file is written whole or not at all (a temporary renamed into place), its parent folders
    created.

    Args:
        target: a file path, or ``-`` for stdout.
        value: anything ``to_jsonable`` takes.
        strict: NaN and +-inf as null (see ``to_jsonable``).

    Returns:
        The file written, or None for stdout.

    Raises:
        ConfigError: ``target`` is an existing folder.
    """
    text = dumps(value, strict=strict)
    if str(target) == STDOUT:
        sys.stdout.write(text)
        sys.stdout.flush()
        return None
    path = Path(target)
    if path.is_dir():
        raise ConfigError(f"--json {path}: a folder; give a file path or '-' for stdout")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)
    return path


def to_stdout(target: str | os.PathLike | None) -> bool:
    """Whether a ``--json`` value sends the JSON to stdout (so the report is left out)."""
    return target is not None and str(target) == STDOUT


def json_option(help: str = "Write the result as JSON to PATH ('-' or no PATH: stdout, alone)."):
    """The ``--json [PATH]`` click option of every command that emits JSON (see the module).

    The parameter it gives the command is ``json_path``: None (no ``--json``), ``"-"`` or a path.
    """
    import click  # only the commands need click

    def check(ctx, param, value):
        # Fail before the work, not after it.
        if value is not None and value != STDOUT and Path(value).is_dir():
            raise click.BadParameter(f"{value} is a folder; give a file path or '-' for stdout")
        return value

    return click.option(
        "--json",
        "json_path",
        is_flag=False,
        flag_value=STDOUT,
        default=None,
        metavar="PATH",
        callback=check,
        help=help,
    )
