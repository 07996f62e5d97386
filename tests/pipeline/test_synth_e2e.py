"""End to end on tiny worlds of the synthetic-data generator, through the CLI (slow)."""

import json

import pytest
from click.testing import CliRunner

from adaptlps.preprocess.cli import main


@pytest.fixture(scope="module")
def synth_config(tmp_path_factory):
    from adaptlps.preprocess.synth.api import generate_dataset

    root = tmp_path_factory.mktemp("synth")
    generate_dataset(
        root / "kitti",
        style="suburban",
        sensor="hdl64",
        format="semantickitti",
        sequences=2,
        frames=6,
        seed=3,
    )
    generate_dataset(
        root / "nusc",
        style="urban",
        sensor="hdl32",
        format="nuscenes",
        sequences=2,
        frames=3,
        seed=4,
    )
    path = root / "pipelines.toml"
    path.write_text(
        f"""
default_pair = "k-to-n"
[run]
cache_dir = "{root / "cache"}"
shards_dir = "{root / "shards"}"
workers = 1
chunk_scans = 4
[datasets.k]
format = "semantickitti"
root = "{root / "kitti"}"
sensor = "hdl64"
split = {{ val = "last", train = "rest" }}
[datasets.n]
format = "nuscenes"
root = "{root / "nusc"}"
sensor = "hdl32"
split = {{ val = "last", train = "rest" }}
[pairs.k-to-n]
source = "k"
target = "n"
"""
    )
    return path


@pytest.mark.slow
def test_cli_virtual_scans_fidelity_preview(synth_config, tmp_path):
    runner = CliRunner()
    res = runner.invoke(main, ["virtual-scans", "--config", str(synth_config), "--no-progress"])
    assert res.exit_code == 0, res.output
    for name in (
        "k-to-n/virtual-train.zarr",
        "k-to-n/virtual-val.zarr",
        "n/target-train.zarr",
        "n/target-val.zarr",
        "k/source-train.zarr",
    ):
        assert (synth_config.parent / "shards" / name / "zarr.json").is_file(), name
    again = runner.invoke(main, ["virtual-scans", "--config", str(synth_config), "--no-progress"])
    assert (
        again.exit_code == 0
        and " 0 task(s) run" in again.output
        and "1 task(s) run" not in again.output
    )
    out = tmp_path / "fid.json"
    res = runner.invoke(
        main, ["fidelity", "--config", str(synth_config), "--no-progress", "--json", str(out)]
    )
    assert res.exit_code == 0, res.output
    m = json.loads(out.read_text())
    v, n = m["virtual"], m["naive"]
    assert v["hit_iou"] > n["hit_iou"] and v["range_error_median_m"] < n["range_error_median_m"]
    assert v["semantic_agreement"] > 0.9 and v["range_error_median_m"] < 0.05
    # Against the recorded scans too, with the target's return model applied.
    assert set(m["against"]) == {"ideal", "recorded"} and m["return_model"]
    rec = m["against"]["recorded"]
    assert rec["virtual"]["hit_iou"] > rec["naive"]["hit_iou"]
    res = runner.invoke(
        main,
        [
            "preview",
            "--config",
            str(synth_config),
            "--no-progress",
            "--frame",
            "1",
            "--out",
            str(tmp_path / "png"),
        ],
    )
    assert res.exit_code == 0, res.output
    pngs = sorted(p.name for p in (tmp_path / "png").glob("*.png"))
    assert len(pngs) == 2 and any("map_tile" in p for p in pngs)
    res = runner.invoke(
        main, ["shards", "--config", str(synth_config), "--no-progress", "--dataset", "k"]
    )
    assert res.exit_code == 0, res.output
    assert (synth_config.parent / "shards/k/target-train.zarr/zarr.json").is_file()


@pytest.mark.slow
def test_cli_errors_are_one_line(synth_config):
    res = CliRunner().invoke(
        main, ["virtual-scans", "--config", str(synth_config), "--src", "k", "--tgt", "zz"]
    )
    assert (
        res.exit_code == 1
        and "unknown dataset 'zz'" in res.output
        and "Traceback" not in res.output
    )
