import numpy as np
import pytest

from adaptlps.preprocess.config import MapConfig
from adaptlps.preprocess.stages.aggregate import StaticPoints, aggregate_static_map, tile_cover


def plane_scan(x, n=20000, seed=0, z=-1.5, label=11, inst=0):
    rng = np.random.default_rng(seed)
    p = np.c_[rng.uniform(-20, 20, n), rng.uniform(-20, 20, n), np.full(n, z)].astype(np.float32)
    T = np.eye(4)
    T[0, 3] = x
    return StaticPoints(
        p, np.full(n, 0.25, np.float32), np.full(n, label, np.uint8), np.full(n, inst, np.uint32), T
    )


def run(scans, positions, cfg, spill=None):
    stats = {}
    tiles = list(aggregate_static_map(iter(scans), positions, cfg, 0.0, spill, stats))
    return tiles, stats


def gather(tiles, name):
    return np.concatenate([getattr(t, name) for t in tiles])


def test_plane_voxels_means_labels_normals():
    cfg = MapConfig(voxel_m=0.5, tile_m=10, max_range_m=40)
    scans = [plane_scan(0.0, seed=s) for s in range(3)]
    pos = np.zeros((3, 3))
    tiles, stats = run(scans, pos, cfg)
    pts = gather(tiles, "points")
    assert np.allclose(pts[:, 2], -1.5, atol=1e-5)  # the mean of points on the plane
    assert np.allclose(gather(tiles, "intensity"), 0.25)
    assert set(gather(tiles, "semantic").tolist()) == {11}
    n = gather(tiles, "normal")
    assert np.all(n[:, 2] > 0.999)  # up, facing the sensor above the plane
    assert gather(tiles, "count").sum() == stats["n_points"] == 60000
    # Each voxel appears once, in exactly one tile.
    keys = np.floor(pts / 0.5).astype(np.int64)
    assert len(np.unique(keys, axis=0)) == len(pts)
    # Spacing: about one voxel (the means are jittered inside their voxels).
    assert 0.45 < np.median(gather(tiles, "spacing")) < 0.7


def test_majority_label_and_instance():
    cfg = MapConfig(voxel_m=1.0, tile_m=10, max_range_m=40)
    p = np.array([[0.2, 0.2, 0.2]] * 3 + [[0.7, 0.7, 0.7]] * 2, np.float32)
    sem = np.array([4, 4, 4, 11, 11], np.uint8)
    inst = np.array([7, 7, 7, 0, 0], np.uint32)
    s = StaticPoints(p, np.array([0.1, 0.2, 0.3, 0.4, 0.5], np.float32), sem, inst, np.eye(4))
    tiles, _ = run([s], np.zeros((1, 3)), cfg)
    (t,) = tiles
    assert len(t) == 1 and t.semantic[0] == 4 and t.instance[0] == 7 and t.count[0] == 5
    assert t.intensity[0] == pytest.approx(0.3)
    assert np.allclose(t.points[0], [0.4, 0.4, 0.4])


def test_range_limits_drop_points():
    cfg = MapConfig(voxel_m=0.5, tile_m=10, max_range_m=10)
    tiles, stats = run([plane_scan(0.0)], np.zeros((1, 3)), cfg)
    assert np.all(np.linalg.norm(gather(tiles, "points"), axis=1) <= 10.5)
    assert stats["n_points"] < 20000


def test_tiles_finish_before_the_end_and_memory_stays_bounded():
    # A long straight drive: tiles behind the sensor are emitted while it drives on, so the
    # open entries stay at what is in reach of one scan however long the drive is.
    cfg = MapConfig(voxel_m=0.5, tile_m=10, max_range_m=15)
    peaks = []
    for n in (20, 60):
        pos = np.c_[np.arange(n) * 2.0, np.zeros(n), np.zeros(n)]
        emitted_at = []
        scans = (plane_scan(x, n=4000, seed=i) for i, x in enumerate(pos[:, 0]))

        def counting(gen, emitted_at=emitted_at):
            for i, s in enumerate(gen):
                emitted_at.append(i)
                yield s

        stats = {}
        out = []
        for tile in aggregate_static_map(counting(scans), pos, cfg, 0.0, None, stats):
            out.append((len(emitted_at), tile.ij))
        assert out[0][0] < n  # the first tile came out long before the last scan
        peaks.append(stats["peak_entries"])
    assert peaks[1] <= peaks[0] * 1.2


def test_parked_tiles_give_the_same_map():
    # Drive out and come back: tiles of the start are parked, then reopened.
    cfg = MapConfig(voxel_m=0.5, tile_m=10, max_range_m=12)
    xs = np.r_[np.arange(0, 120, 2.0), np.arange(118, -2, -2.0)]
    pos = np.c_[xs, np.zeros_like(xs), np.zeros_like(xs)]
    scans = [plane_scan(x, n=3000, seed=i) for i, x in enumerate(xs)]
    spill = {}
    tiles, stats = run(scans, pos, cfg, spill)
    assert stats["parked_tiles"] > 0 and not spill
    # Reference: no tile is ever far enough in the future to be parked.
    import adaptlps.preprocess.stages.aggregate as agg

    old = agg.PARK_AFTER_SCANS
    agg.PARK_AFTER_SCANS = 10**9
    try:
        ref, _ = run(scans, pos, cfg)
    finally:
        agg.PARK_AFTER_SCANS = old
    a = {t.ij: t for t in tiles}
    b = {t.ij: t for t in ref}
    assert a.keys() == b.keys()
    for k in a:
        assert np.array_equal(a[k].count, b[k].count)
        assert np.allclose(a[k].points, b[k].points, atol=1e-5)


def test_tiles_finished_on_threads_equal_tiles_finished_in_order():
    # A drive that finishes tiles as it goes, parks some and comes back: the helper threads
    # must yield the same tiles in the same order with the same values as the serial pass.
    cfg = MapConfig(voxel_m=0.5, tile_m=10, max_range_m=12)
    xs = np.r_[np.arange(0, 120, 2.0), np.arange(118, 40, -2.0)]
    pos = np.c_[xs, np.zeros_like(xs), np.zeros_like(xs)]
    scans = [plane_scan(x, n=3000, seed=i) for i, x in enumerate(xs)]
    out = {}
    for threads in (0, 1, 3):
        stats = {}
        out[threads] = list(
            aggregate_static_map(iter(scans), pos, cfg, 0.0, None, stats, finish_threads=threads)
        )
        assert stats["parked_tiles"] > 0
    ref = out[0]
    assert len(ref) > 5
    for threads in (1, 3):
        assert [t.ij for t in out[threads]] == [t.ij for t in ref]
        for a, b in zip(out[threads], ref, strict=True):
            for name in ("points", "normal", "intensity", "semantic", "instance", "count"):
                assert np.array_equal(getattr(a, name), getattr(b, name)), name


def test_an_error_finishing_a_tile_is_raised_and_no_thread_is_left(monkeypatch):
    import threading

    import adaptlps.preprocess.stages.aggregate as agg

    def broken(tile, *args):
        raise FloatingPointError(f"tile {tile}")

    monkeypatch.setattr(agg, "_finalize_tile", broken)
    cfg = MapConfig(voxel_m=0.5, tile_m=10, max_range_m=12)
    pos = np.c_[np.arange(0, 40, 2.0), np.zeros(20), np.zeros(20)]
    scans = [plane_scan(x, n=2000, seed=i) for i, x in enumerate(pos[:, 0])]
    before = threading.active_count()
    with pytest.raises(FloatingPointError, match="tile"):
        list(aggregate_static_map(iter(scans), pos, cfg, 0.0, finish_threads=2))
    assert threading.active_count() == before


def test_tile_cover_is_a_disc():
    cover = tile_cover(np.array([[5.0, 5.0]]), 12.0, 10.0)[0]
    assert {tuple(t) for t in cover} >= {(0, 0), (1, 0), (-1, 0), (0, 1), (0, -1)}
    assert (2, 2) not in {tuple(t) for t in cover}  # its nearest corner is 21 m away


def test_static_map_tiles_read_together_equal_tiles_read_alone(tmp_path, monkeypatch):
    import zarr

    from adaptlps.preprocess.stages import aggregate
    from adaptlps.preprocess.stages.aggregate import TILE_FIELDS, StaticMap, write_static_map

    cfg = MapConfig(tile_m=10.0, max_range_m=15.0)
    xs = np.arange(0.0, 60.0, 5.0)
    positions = np.c_[xs, np.zeros((len(xs), 2))]
    group = zarr.open_group(str(tmp_path / "map.zarr"), mode="w")
    scans = [plane_scan(x, n=4000, seed=int(x)) for x in xs]
    write_static_map(group, scans, positions, positions[0], cfg, 0.0, tmp_path / "spill")
    alone = StaticMap(group)
    n = len(alone.tile_ij)
    assert n > 4
    # Runs of consecutive tiles are split at READ_VOXELS: make that happen here too.
    monkeypatch.setattr(aggregate, "READ_VOXELS", int(np.diff(alone._offset).max()) + 1)
    ids = [n - 1, 0, 1, 2, 2, n - 2]
    together = StaticMap(group, cache_tiles=3).tiles(ids)
    for k, tile in zip(ids, together, strict=True):
        a, b = int(alone._offset[k]), int(alone._offset[k + 1])
        assert tile.ij == tuple(int(v) for v in alone.tile_ij[k])
        for name, _, _ in TILE_FIELDS:
            np.testing.assert_array_equal(getattr(tile, name), group[name][a:b])


def test_sector8_is_the_arctangent_sector():
    from adaptlps.preprocess.kernels import _sector8

    rng = np.random.default_rng(0)
    ab = rng.normal(size=(20000, 2))
    # Sector boundaries: axes, diagonals, zeros, and points within rounding of them.
    edge = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
    edge = np.r_[edge, -edge, [[0.0, 0.0], [1.0, 1.0 + 1e-15], [-1e-300, 1.0], [-2.0, -0.0]]]
    ab = np.r_[ab, edge, edge * 1e-7, edge + rng.normal(scale=1e-12, size=edge.shape)]
    want = ((np.arctan2(ab[:, 1], ab[:, 0]) + np.pi) * (4.0 / np.pi)).astype(np.int64) % 8
    got = np.array([_sector8.py_func(a, b) for a, b in ab])
    np.testing.assert_array_equal(got, want)
    assert set(got[:20000]) == set(range(8))
