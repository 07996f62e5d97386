"""End to end on tiny worlds of the synthetic-data generator, through the CLI (slow)."""

import json

import numpy as np
import pytest
from click.testing import CliRunner

from adaptlps.preprocess.cli import main
from adaptlps.shared.sensors import preset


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
part_scans = 4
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
    # Hit IoU pooled over the whole image is no contest to assert since the synthetic sensors
    # have ego bodies (measured on this world, 12 scans; virtual / naive):
    # - the ideal hdl32 scans lack the pixels its own car blocks, in the lowest rows, the only
    #   ones naive re-projection leaves empty, so filling them costs: 0.670 / 0.718 with the
    #   return model off, 0.759 / 0.701 without ego bodies, the rows from -1.3 to -17 deg
    #   unchanged either way (0.86-1.0 / 0.98-1.0);
    # - the return model drops what the target does not record (keep 0.65 / 0.74 at -1.3 /
    #   -2.7 deg: dark far road) by a seeded draw: the ideal scans have no such drops, and the
    #   draw is independent of a recorded scan's own, so a row kept with p against one kept with
    #   p scores IoU p / (2 - p) < p: those rows fall to 0.60 / 0.66 (0.683 / 0.718 overall);
    # - even a perfect ego-body mask gives 0.716 / 0.718: from the same pose, the denser source
    #   covers the beams it shares with the target better (0.98 / 0.90 in its field of view).
    # So: virtual scans fill the rows below the source's field of view, cover most of the rest,
    # and are far more accurate where they return.
    el = np.asarray(preset("hdl32").elevations_deg)
    below = el < m["source_fov_deg"][0]
    rows_v, rows_n = (np.asarray(m["hit_iou_per_row"][k])[below] for k in ("virtual", "naive"))
    assert below.sum() >= 4 and rows_v.mean() > rows_n.mean() + 0.2  # 0.59 / 0.22
    assert m["hit_iou_in_source_fov"]["virtual"] > 0.85  # 0.90
    assert v["range_error_median_m"] < 0.5 * n["range_error_median_m"]  # 0.010 / 0.143
    assert v["range_error_p90_m"] < 0.5 * n["range_error_p90_m"]  # 0.061 / 1.86
    assert v["semantic_agreement"] > 0.9 and v["range_error_median_m"] < 0.05
    # Against the recorded scans too, with the target's return model applied.
    assert set(m["against"]) == {"ideal", "recorded"} and m["return_model"]
    rec = m["against"]["recorded"]
    assert rec["virtual"]["range_error_median_m"] < rec["naive"]["range_error_median_m"]
    assert rec["virtual"]["semantic_agreement"] > rec["naive"]["semantic_agreement"]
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
