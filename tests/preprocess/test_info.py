import json

import pytest
from click.testing import CliRunner

from adaptlps.preprocess.cli import main


def _info(*args):
    result = CliRunner().invoke(main, ["info", *map(str, args)])
    assert result.exit_code == 0, result.output
    return result


def _json(*args):
    result = _info(*args, "--json")
    doc = json.loads(result.stdout)
    return {s["sequence"]: s for s in doc["sequences"]}, doc, result


def test_info_semantickitti_real(real_data):
    seqs, doc, result = _json("--format", "semantickitti", real_data / "semantickitti")
    assert doc["format"] == "semantickitti" and doc["label_space"] == "challenge16"
    assert set(seqs) == {"00", "08"}
    for name, points, height in [("00", 124_668, 1.76), ("08", 123_389, 1.74)]:
        s = seqs[name]
        assert s["scans"] == 1 and s["points_per_scan"] == [points]
        assert abs(s["height_m"] - height) < 0.1 and 0 <= s["tilt_deg"] < 5
        assert s["beams"] == 64 and s["beams_method"] == "scan unfolding"
        assert s["instances"] == 14 and not s["has_poses"]
        assert sum(s["points_per_class"].values()) == points
    assert seqs["00"]["points_per_class"]["car"] == 4234
    assert seqs["08"]["points_per_class"]["pedestrian"] == 161
    assert "IDENTITY poses" in result.stderr  # the warning, on stderr, not in the JSON


def test_info_nuscenes_real(real_data):
    seqs, _, _ = _json("--format", "nuscenes", real_data / "nuscenes")
    s = seqs["samples"]
    assert s["scans"] == 2 and sorted(s["points_per_scan"]) == [40, 34_688]
    assert s["beams"] == 32 and s["beams_method"] == "distinct ring indices"
    assert abs(s["elevation_first_deg"] - (-30.67)) < 0.2 and s["elevations_monotonic"]
    assert s["elevation_last_deg"] > s["elevation_first_deg"]  # rising with the ring index
    assert abs(s["height_m"] - 1.84) < 0.1
    assert s["planes_found"] == 1  # 40 points hold no road plane
    assert s["points_per_class"]["driveable_surface"] == 15


def test_info_pandaset_real(real_data):
    seqs, doc, _ = _json("--format", "pandaset", real_data / "pandaset")
    s = seqs["002"]
    assert s["scans"] == 2 and s["points_per_scan"] == [106_169, 106_183]
    assert s["beams"] is None and 0 < s["occupied_rows"] <= 64
    assert s["instances"] > 50 and s["has_poses"]
    # from the optical centre the reader fits (about 1.55 m above the pose origin, from which
    # the road would be only 0.2-0.3 m down): a roof-mounted sensor's height
    assert 1.4 < s["height_m"] < 2.2
    assert "optical centre" in doc["note"]


def test_info_table(real_data):
    result = _info("--format", "semantickitti", real_data / "semantickitti", "--sequence", "08")
    out = result.stdout
    assert "sequence" in out and "height_m" in out and "points per class" in out
    assert "08" in out and "123,389" in out and "64 (scan unfolding)" in out
    assert "\n00 " not in out  # only the sequence asked for
    assert "Traceback" not in result.output


def test_info_pandaset_table_says_why_no_beams(real_data):
    out = _info("--format", "pandaset", real_data / "pandaset", "--max-scans", "1").stdout
    assert "n/a (" in out and "pandar64 rows occupied" in out
    assert "not the optical" in out


def test_info_max_scans_and_poses(tiny_kitti):
    seqs, _, result = _json("--format", "semantickitti", tiny_kitti.root, "--max-scans", "1")
    s = seqs["00"]
    assert s["scans"] == 2 and s["scans_read"] == 1 and s["has_poses"]
    assert result.stderr == ""  # a complete sequence: no warnings
    seqs, _, _ = _json("--format", "semantickitti", tiny_kitti.root, "--label-space", "sem13")
    assert set(seqs["00"]["points_per_class"]) == {"road", "car", "person"}


def test_info_nuscenes_tables(tiny_nuscenes):
    seqs, _, _ = _json("--format", "nuscenes", tiny_nuscenes.root)
    assert seqs["scene-0002"]["scans"] == 2 and seqs["scene-0001"]["scans"] == 1
    assert seqs["scene-0002"]["instances"] == 2 and seqs["scene-0002"]["has_poses"]


@pytest.mark.parametrize(
    "args",
    [["--format", "kitti", "ROOT"], ["--format", "semantickitti"], ["--max-scans", "0"]],
)
def test_info_usage_errors(real_data, args):
    args = [str(real_data / "semantickitti") if a == "ROOT" else a for a in args]
    if "--format" not in args:
        args = ["--format", "semantickitti", str(real_data / "semantickitti"), *args]
    result = CliRunner().invoke(main, ["info", *args])
    assert result.exit_code == 2 and "Traceback" not in result.output


def test_info_json_to_a_file_or_to_stdout(tiny_kitti, tmp_path):
    args = ["info", "--format", "semantickitti", str(tiny_kitti.root)]
    runner = CliRunner()
    to_file = runner.invoke(main, [*args, "--json", str(tmp_path / "out" / "info.json")])
    assert to_file.exit_code == 0, to_file.output
    doc = json.loads((tmp_path / "out" / "info.json").read_text())
    assert "00" in to_file.stdout and to_file.stdout == _info(*args[1:]).stdout  # the table
    to_stdout = runner.invoke(main, [*args, "--json", "-"])
    assert json.loads(to_stdout.stdout) == doc  # the JSON alone on stdout
    assert to_stdout.stderr == ""
    folder = runner.invoke(main, [*args, "--json", str(tmp_path)])
    assert folder.exit_code == 2 and "is a folder" in folder.output
