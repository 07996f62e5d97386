import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import click
import numpy as np
import pytest
from click.testing import CliRunner

from adaptlps.shared.errors import ConfigError
from adaptlps.shared.jsonio import json_option, to_jsonable, to_stdout, write_json


@dataclass(frozen=True)
class Params:
    new_name: float = field(default=1.5, metadata={"json_name": "old_name"})
    sizes: tuple[int, ...] = (1, 2)
    folder: Path = Path("a/b")


def test_to_jsonable_converts_numpy_paths_dataclasses_and_keys():
    value = {
        "array": np.arange(3, dtype=np.int64),
        "f32": np.float32(0.5),
        "flag": np.bool_(True),
        "path": Path("x/y"),
        "tuple": (1, (2, 3)),
        "set": {"b", "a"},
        "params": Params(),
        1: "int key",
        None: "none key",
    }
    out = to_jsonable(value)
    assert out == {
        "array": [0, 1, 2],
        "f32": 0.5,
        "flag": True,
        "path": "x/y",
        "tuple": [1, [2, 3]],
        "set": ["a", "b"],
        "params": {"old_name": 1.5, "sizes": [1, 2], "folder": "a/b"},  # json_name renames
        "1": "int key",
        "null": "none key",
    }
    assert type(out["f32"]) is float and type(out["array"][0]) is int
    # What json.dumps makes of the keys: the same dict after a round trip.
    assert json.loads(json.dumps(out)) == out


def test_strict_turns_non_finite_into_null():
    value = {"a": math.nan, "b": [np.float64(np.inf), 1.0], "c": np.array([np.nan])}
    loose = to_jsonable(value)
    assert math.isnan(loose["a"]) and loose["b"][0] == math.inf
    assert to_jsonable(value, strict=True) == {"a": None, "b": [None, 1.0], "c": [None]}


def test_unknown_types_are_a_type_error():
    with pytest.raises(TypeError, match="object"):
        to_jsonable({"x": object()})


def test_write_json_to_a_file_or_stdout(tmp_path, capsys):
    path = write_json(tmp_path / "sub" / "r.json", {"x": math.nan, "n": np.int32(3)})
    assert path == tmp_path / "sub" / "r.json"
    assert json.loads(path.read_text()) == {"x": None, "n": 3}
    assert path.read_text().endswith("\n") and list(path.parent.iterdir()) == [path]
    loose = write_json(tmp_path / "loose.json", {"x": math.nan}, strict=False)
    assert "NaN" in loose.read_text()
    assert write_json("-", {"y": 1}) is None
    assert json.loads(capsys.readouterr().out) == {"y": 1}
    with pytest.raises(ConfigError, match="a folder"):
        write_json(tmp_path, {})
    assert to_stdout("-") and not to_stdout(None) and not to_stdout(tmp_path / "r.json")


@click.command()
@click.argument("root")
@json_option()
def _cmd(root, json_path):
    click.echo(repr(json_path))


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["R"], None),
        (["R", "--json"], "'-'"),  # the old flag form: stdout
        (["R", "--json", "-"], "'-'"),
        (["R", "--json", "out.json"], "'out.json'"),
        (["--json", "out.json", "R"], "'out.json'"),
    ],
)
def test_json_option_forms(args, expected):
    result = CliRunner().invoke(_cmd, args)
    assert result.exit_code == 0, result.output
    assert result.output.strip() == (expected or "None")


def test_json_option_rejects_a_folder(tmp_path):
    result = CliRunner().invoke(_cmd, ["R", "--json", str(tmp_path)])
    assert result.exit_code == 2 and "is a folder" in result.output
