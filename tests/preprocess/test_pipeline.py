"""End to end on the tiny test world: stages, cache behaviour, shard stores, bad input."""

import shutil
from pathlib import Path

import numpy as np
import pipeline_world
import pytest
import zarr
from pipeline_world import config_text

from adaptlps.preprocess.config import load_config
from adaptlps.preprocess.executor import SerialExecutor
from adaptlps.preprocess.runner import Pipeline, _contiguous
from adaptlps.preprocess.stages.raycast import run_raycast_parts
from adaptlps.shared.errors import ConfigError, DataError
from adaptlps.shared.sensors import preset
from adaptlps.shared.store import TMP_MARK, find_shards, open_shards


@pytest.fixture(scope="module")
def baseline(tmp_path_factory, world_roots):
    """One serial run of the pair a -> b; its folder is copied by tests that change things."""
    out = tmp_path_factory.mktemp("baseline")
    path = out / "pipelines.toml"
    path.write_text(config_text(world_roots["src"], world_roots["tgt"], out))
    cfg = load_config(path)
    report = Pipeline(cfg, progress=False).virtual_scans(cfg.pair())
    return out, report


def copy_run(baseline, tmp_path, world_roots, extra=""):
    out, _ = baseline
    shutil.copytree(out / "cache", tmp_path / "cache")
    shutil.copytree(out / "shards", tmp_path / "shards")
    path = tmp_path / "pipelines.toml"
    path.write_text(config_text(world_roots["src"], world_roots["tgt"], tmp_path, extra))
    return load_config(path)


def test_writes_virtual_target_and_source_stores(baseline):
    out, report = baseline
    infos = {(i.role, i.attrs["dataset"]): i for i in find_shards(out / "shards")}
    assert set(infos) == {("virtual", "a"), ("target", "b"), ("source", "a")}
    v, t, s = infos["virtual", "a"], infos["target", "b"], infos["source", "a"]
    assert v.n_scans == 12 and s.n_scans == 12 and t.n_scans == 4
    assert v.attrs["sensor"]["name"] == "hdl32" and len(v.attrs["sensor"]["elevations_deg"]) == 32
    assert v.attrs["source_dataset"] == "a" and v.attrs["target_dataset"] == "b"
    assert (
        t.attrs["labels_for_evaluation_only"] is True
        and v.attrs["labels_for_evaluation_only"] is False
    )
    assert all(i.attrs["pose_corrected"] for i in infos.values())
    assert all(
        i.attrs["label_space"] == "challenge16" and i.split == "train" for i in infos.values()
    )
    # The virtual sensor is mounted as estimated from the target dataset (1.84 m, level).
    assert v.attrs["sensor"]["mounting_height_m"] == pytest.approx(1.84, abs=0.01)
    assert report.mounting["height_m"] == pytest.approx(1.84, abs=0.01)
    group, _ = open_shards(v.path)
    img, mask = group["range_image"][:], group["mask"][:]
    assert img.shape == (12, 5, 32, 1024) and mask.mean() > 0.5
    # Channels agree: range = |xyz|, zeros off the mask, labels only on hits.
    r = np.linalg.norm(img[:, 1:4], axis=1)
    assert np.allclose(img[:, 0][mask], r[mask], atol=1e-3)
    assert np.all(img[:, 0][~mask] == 0) and np.all(group["semantic"][:][~mask] == 0)
    assert set(np.unique(group["semantic"][:][mask])) <= set(range(1, 17))
    # Pose-corrected: the road lies 1.75 m below the sensor.
    road = (group["semantic"][:] == 11) & mask
    assert np.median(img[:, 3][road]) == pytest.approx(-1.75, abs=0.02)
    # Target stores keep every point's pixel for evaluation on all points.
    tg, _ = open_shards(t.path)
    off = tg["point_offset"][:]
    assert len(off) == 5 and off[-1] == tg["point_row"].shape[0] > 4 * 20000
    assert tg.attrs["sequences"] == ["00"] and np.all(tg["frame"][:] == np.arange(4))


def test_the_report_counts_each_computed_stages_cpu(baseline):
    _, report = baseline
    computed = {name for name, n in report.computed.items() if n}
    assert computed >= {"pose", "map", "mesh", "raycast@b", "intensity@b", "shards"}
    assert all(report.cpu_seconds.get(name, 0) > 0 for name in computed)
    # A stage's CPU in one process cannot exceed its wall-clock span by much (serial run).
    assert report.cpu_seconds["map"] < 2.5 * report.seconds["map"] + 0.5


def test_stores_open_with_xarray(baseline):
    xr = pytest.importorskip("xarray")
    out, _ = baseline
    ds = xr.open_zarr(out / "shards" / "a-to-b" / "virtual-train.zarr")
    assert ds["range_image"].dims == ("scan", "channel", "row", "col")
    assert ds["mask"].dims == ("scan", "row", "col")
    m = xr.open_zarr(out / "cache" / "a" / "00" / "map.zarr")
    assert m["points"].dims == ("voxel", "xyz")


def test_rerun_does_no_work(baseline, tmp_path, world_roots):
    cfg = copy_run(baseline, tmp_path, world_roots)
    report = Pipeline(cfg, progress=False).virtual_scans(cfg.pair())
    assert report.total_computed == 0
    assert report.skipped["raycast@b"] == 1 and report.skipped["shards"] == 3


def test_changed_parameter_recomputes_only_downstream(baseline, tmp_path, world_roots):
    cfg = copy_run(baseline, tmp_path, world_roots, "[raycast]\nsurfel_scale = 0.8\n")
    before = zarr.open_group(str(tmp_path / "shards/a-to-b/virtual-train.zarr"), mode="r")[
        "range_image"
    ][:]
    report = Pipeline(cfg, progress=False).virtual_scans(cfg.pair())
    assert report.computed["pose"] == report.computed["map"] == report.computed["mesh"] == 0
    assert report.computed["raycast@b"] == 3 and report.computed["intensity@b"] == 3  # 3 parts
    assert report.computed["shards"] == 1  # only the virtual store
    after = zarr.open_group(str(tmp_path / "shards/a-to-b/virtual-train.zarr"), mode="r")[
        "range_image"
    ][:]
    assert not np.array_equal(before, after)


class _TwoWorkers(SerialExecutor):
    """Runs tasks at once, like SerialExecutor, but says it has two workers; records tasks."""

    _max_workers = 2

    def __init__(self):
        self.calls = []

    def submit(self, fn, /, *args, **kwargs):
        self.calls.append((fn.__name__, args))
        return super().submit(fn, *args, **kwargs)


def test_raycast_tasks_of_consecutive_parts_give_the_same_scans(baseline, tmp_path, world_roots):
    cfg = copy_run(baseline, tmp_path, world_roots, "[raycast]\nsurfel_scale = 0.8\n")
    ex = _TwoWorkers()
    p = Pipeline(cfg, ex, progress=False)
    assert p.workers == 2
    report = p.virtual_scans(cfg.pair())
    batches = [a for name, a in ex.calls if name == "run_timed" and a[0] is run_raycast_parts]
    # 3 parts of one sequence, two workers: a task of 2 consecutive parts and a task of 1.
    assert [len(a[2]) for a in batches] == [2, 1] and batches[0][2][0][1] == batches[0][2][1][0]
    assert report.computed["raycast@b"] == 3  # counted in parts
    serial = copy_run(baseline, tmp_path / "serial", world_roots, "[raycast]\nsurfel_scale = 0.8\n")
    Pipeline(serial, progress=False).virtual_scans(serial.pair())  # one part per task
    a, b = (
        zarr.open_group(str(root / "shards/a-to-b/virtual-train.zarr"), mode="r")["range_image"][:]
        for root in (tmp_path, tmp_path / "serial")
    )
    np.testing.assert_array_equal(a, b)


def test_contiguous_groups():
    assert _contiguous([1, 2, 3, 4, 5], 2) == [[1, 2, 3], [4, 5]]
    assert _contiguous([1, 2], 5) == [[1], [2]]
    assert _contiguous([], 3) == []


def test_uncorrected_variant(baseline, tmp_path, world_roots):
    cfg = copy_run(baseline, tmp_path, world_roots, "[shards]\nuncorrected = true\n")
    Pipeline(cfg, progress=False).virtual_scans(cfg.pair())
    infos = {(i.role, i.attrs["pose_corrected"]) for i in find_shards(tmp_path / "shards")}
    assert {("virtual", False), ("target", False), ("source", False), ("virtual", True)} <= infos
    g, _ = open_shards(tmp_path / "shards/a-to-b/virtual-train-nopose.zarr")
    road = (g["semantic"][:] == 11) & g["mask"][:]
    # Without correction the virtual sensor sits at the source pose: the road is 1.73 m below.
    assert np.median(g["range_image"][:, 3][road]) == pytest.approx(-1.73, abs=0.02)


def test_unknown_dataset(baseline):
    out, _ = baseline
    cfg = load_config(out / "pipelines.toml")
    with pytest.raises(ConfigError, match="unknown dataset 'zz'"):
        cfg.pair_for("a", "zz")


def bad_world(tmp_path, **kw):
    pipeline_world.write_kitti(tmp_path / "bad", "00", preset("hdl64"), 4, **kw)
    path = tmp_path / "pipelines.toml"
    path.write_text(
        config_text(tmp_path / "bad", tmp_path / "bad", tmp_path).replace(
            'sensor = "hdl32"', 'sensor = "hdl64"'
        )
    )
    cfg = load_config(path)
    return cfg, tmp_path / "cache"


def no_complete_output(cache: Path, stage: str) -> bool:
    return not (cache / "a" / "00" / f"{stage}.zarr").exists() and not list(
        cache.rglob(f"*{TMP_MARK}*")
    )


def test_sequence_without_poses(tmp_path):
    cfg, cache = bad_world(tmp_path, with_poses=False)
    with pytest.raises(DataError, match=r"a/00.*poses"):
        Pipeline(cfg, progress=False).virtual_scans(cfg.pair())
    # Pose correction works scan by scan (a target needs no poses); the map refuses.
    assert no_complete_output(cache, "map")


def test_empty_scan_names_the_frame(tmp_path):
    cfg, cache = bad_world(tmp_path, empty_frame=2)
    with pytest.raises(DataError, match=r"[ab]/00/frame 2: empty scan"):
        Pipeline(cfg, progress=False).virtual_scans(cfg.pair())
    assert no_complete_output(cache, "pose")


def test_scans_with_no_ground(tmp_path):
    cfg, cache = bad_world(tmp_path)
    # Replace every scan by its points above the road: walls only, no ground anywhere.
    for f in sorted((tmp_path / "bad/sequences/00/velodyne").glob("*.bin")):
        data = np.fromfile(f, np.float32).reshape(-1, 4)
        keep = data[:, 2] > -1.4
        data[keep].tofile(f)
        lab = f.parent.parent / "labels" / f.name.replace(".bin", ".label")
        np.fromfile(lab, np.uint32)[keep].tofile(lab)
    with pytest.raises(DataError, match=r"[ab]/00.*no scan of 4 has a plausible road plane"):
        Pipeline(cfg, progress=False).virtual_scans(cfg.pair())
    assert no_complete_output(cache, "pose")
