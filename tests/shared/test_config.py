import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import pytest

from adaptlps.shared.config import ConfigDeprecationWarning, from_table, read_toml
from adaptlps.shared.errors import ConfigError


@dataclass(frozen=True)
class Inner:
    size_m: float = 1.0
    name: str = "a"


@dataclass(frozen=True)
class Outer:
    DEPRECATED_KEYS: ClassVar[dict[str, str]] = {"old_count": "count"}

    count: int = 2
    ratio: float = 0.5
    flag: bool = False
    folder: Path = Path("x")
    height: float | str = "estimated"
    limit: float | None = None
    sizes: tuple[int, ...] = (1, 2)
    options: dict[str, Any] = field(default_factory=dict)
    inner: Inner = field(default_factory=Inner)

    def __post_init__(self):
        if self.count < 0:
            raise ConfigError("[outer] count must be >= 0")


@dataclass(frozen=True)
class Required:
    name: str
    n: int = 0


def test_types_follow_the_annotations():
    cfg = from_table(
        Outer,
        {
            "count": 3,
            "ratio": 2,  # an integer widens to a float
            "flag": True,
            "folder": "a/b",
            "height": 1.5,
            "limit": 7,
            "sizes": [4, 8],
            "options": {"k": [1]},
            "inner": {"size_m": 3},
        },
    )
    assert cfg.count == 3 and cfg.ratio == 2.0 and isinstance(cfg.ratio, float) and cfg.flag
    assert cfg.folder == Path("a/b") and cfg.height == 1.5 and cfg.limit == 7.0
    assert cfg.sizes == (4, 8) and cfg.options == {"k": [1]}
    assert cfg.inner == Inner(size_m=3.0, name="a")
    assert from_table(Outer, {"height": "sensor"}).height == "sensor"  # the union's str arm
    assert from_table(Outer, {}) == Outer()


def test_base_and_nested_tables_start_from_the_base():
    base = Outer(count=5, inner=Inner(size_m=2.0, name="b"))
    cfg = from_table(Outer, {"inner": {"name": "c"}}, base=base)
    assert cfg.count == 5 and cfg.inner == Inner(size_m=2.0, name="c")


@pytest.mark.parametrize(
    ("table", "message"),
    [
        ({"count": 2.5}, r"^f\.toml: \[t\] count must be an integer, got 2\.5$"),
        ({"count": True}, r"\[t\] count must be an integer, got True"),
        ({"ratio": "big"}, r"\[t\] ratio must be a number, got 'big'"),
        ({"flag": "yes"}, r"\[t\] flag must be true or false"),
        ({"folder": 3}, r"\[t\] folder must be a path"),
        ({"height": [1]}, r"\[t\] height must be a number or a string"),
        ({"sizes": [1, "x"]}, r"\[t\] sizes must be an integer"),
        ({"sizes": 4}, r"\[t\] sizes must be a list of integers"),
        ({"options": 1}, r"\[t\] options must be a table"),
        ({"inner": 1}, r"\[t\] inner must be a table"),
        ({"inner": {"size_m": "x"}}, r"^f\.toml: \[t\.inner\] size_m must be a number"),
        ({"inner": {"bogus": 1}}, r"\[t\.inner\] unknown key\(s\) \['bogus'\]; known: \['name'"),
        ({"cuont": 1}, r"\[t\] unknown key\(s\) \['cuont'\]; known: \['count', 'flag',"),
        ({"count": -1}, r"^f\.toml: \[outer\] count must be >= 0$"),  # __post_init__, + file
        ({"count": 1, "old_count": 1}, r"\[t\] old_count is the old name of count"),
    ],
)
def test_errors_name_file_table_and_key(table, message):
    with pytest.raises(ConfigError, match=message) as err:
        from_table(Outer, table, where="t", file="f.toml")
    assert "\n" not in str(err.value)


def test_required_fields_and_top_level_messages():
    with pytest.raises(ConfigError, match=r"^run\.toml: needs 'name'$"):
        from_table(Required, {"n": 1}, file="run.toml")
    assert from_table(Required, {"name": "x"}) == Required("x")
    with pytest.raises(ConfigError, match=r"^expected a table, got list$"):
        from_table(Required, [1])


def test_deprecated_key_works_and_warns():
    with pytest.warns(ConfigDeprecationWarning, match=r"f\.toml: \[t\] old_count is deprecated"):
        cfg = from_table(Outer, {"old_count": 7}, where="t", file="f.toml")
    assert cfg.count == 7
    assert issubclass(ConfigDeprecationWarning, FutureWarning)  # shown to users by default
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert from_table(Outer, {"count": 7}).count == 7  # the new name: no warning


def test_command_line_strings_only_when_asked():
    cli = from_table(
        Outer, {"flag": "on", "limit": "none", "sizes": 8}, from_cli=True, base=Outer(limit=1.0)
    )
    assert cli.flag is True and cli.limit is None and cli.sizes == (8,)
    with pytest.raises(ConfigError, match="limit must be a number"):
        from_table(Outer, {"limit": "none"})


def test_convert_builds_a_field_itself():
    seen = []

    def inner(value, prefix):
        seen.append(prefix)
        return Inner(name=value)

    cfg = from_table(Outer, {"inner": "z"}, file="f", convert={"inner": inner})
    assert cfg.inner == Inner(name="z") and seen == ["f: "]


def test_read_toml(tmp_path):
    good = tmp_path / "a.toml"
    good.write_text("x = 1\n[t]\ny = 'z'\n")
    assert read_toml(good) == {"x": 1, "t": {"y": "z"}}
    with pytest.raises(ConfigError, match=r"none\.toml: cannot read"):
        read_toml(tmp_path / "none.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("x = = 1")
    with pytest.raises(ConfigError, match=r"bad\.toml: not valid TOML"):
        read_toml(bad)
