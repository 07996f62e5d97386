"""Surfel sizing: virtual scans cover what the source saw, whatever the map's density."""

from pathlib import Path

import numpy as np
import pytest

from adaptlps.preprocess.config import MapConfig, RaycastConfig
from adaptlps.preprocess.fidelity import coverage_ratio, render_scan_alone
from adaptlps.preprocess.stages.aggregate import (
    StaticPoints,
    aggregate_static_map,
    beam_gap_rad,
)
from adaptlps.preprocess.stages.raycast import surfel_half_size
from adaptlps.shared.labels import CHALLENGE16, SEM13
from adaptlps.shared.sensors import preset

REAL_KITTI = Path(__file__).resolve().parents[4] / "shared" / "data" / "real" / "semantickitti"


def ring_scan(sensor, height=1.73, radius_m=30.0):
    """A sensor's rings on a flat road (one point per 0.18 deg): the sparse map of one scan."""
    el = np.radians(np.asarray(sensor.elevations_deg))
    el = el[(el < 0) & (height / np.tan(-el) < radius_m)]
    az = np.radians(np.arange(0, 360, 0.18))
    r = height / np.tan(-el)[:, None]
    x, y = r * np.cos(az), r * np.sin(az)
    pts = np.c_[x.ravel(), y.ravel(), np.full(x.size, -height)].astype(np.float32)
    return pts[np.hypot(pts[:, 0], pts[:, 1]) > 3.0]


def grid_plane(step=0.05, extent=25.0, z=-1.73):
    g = np.arange(-extent, extent, step, dtype=np.float32)
    x, y = np.meshgrid(g, g)
    pts = np.c_[x.ravel(), y.ravel(), np.full(x.size, z, np.float32)]
    return pts[np.hypot(pts[:, 0], pts[:, 1]) > 3.0]


def test_coverage_ratio_counts_only_the_source_fov():
    target, source = preset("hdl32"), preset("hdl64")
    H, W = target.shape
    naive = np.ones((H, W), bool)
    virtual = np.zeros((H, W), bool)
    el = np.asarray(target.elevations_deg)
    inside = (el >= min(source.elevations_deg)) & (el <= max(source.elevations_deg))
    virtual[inside, : W // 2] = True
    virtual[~inside] = False  # outside the source's FOV: not counted either way
    out = coverage_ratio(virtual, naive, target, source)
    assert out["rows"] == inside.sum() and 0 < out["rows"] < H
    assert out["ratio"] == pytest.approx(0.5)


def test_beam_gap_follows_the_table():
    sensor = preset("hdl32")  # uniform 1.333 deg
    gap = np.degrees(beam_gap_rad(np.radians([-10.0, 0.0, 5.0, -40.0]), sensor.elevations_deg))
    np.testing.assert_allclose(gap, 4 / 3, atol=0.01)


def test_sparse_rings_are_covered():
    # One scan's rings on a road: the along-ring spacing is one voxel, the gaps between rings
    # grow with range. The target (another beam table) must still see the road everywhere
    # its rays hit it within the rings' extent.
    source, target = preset("hdl64"), preset("hdl32")
    pts = ring_scan(source)
    sem = np.full(len(pts), 11, np.uint8)
    out = render_scan_alone(pts, sem, source, target, MapConfig(), RaycastConfig())
    cov = out["coverage"]
    assert cov["naive"] > 0.1
    assert cov["ratio"] >= 0.9, cov


def _map_tiles(pts, cfg, source):
    # The static map of one scan's points (class 11, seen from the origin) as tiles.
    sp = StaticPoints(
        pts,
        np.zeros(len(pts), np.float32),
        np.full(len(pts), 11, np.uint8),
        np.zeros(len(pts), np.uint32),
        np.eye(4),
    )
    return list(aggregate_static_map([sp], np.zeros((1, 3)), cfg, 0.0, source_sensor=source))


def test_dense_map_keeps_small_surfels():
    # A densely sampled plane: every voxel has neighbours all round, so gaps stay at the voxel
    # spacing and surfels as small as before (silhouettes do not grow).
    cfg = MapConfig()
    pts = grid_plane()
    tiles = _map_tiles(pts, cfg, preset("hdl64"))
    gap = np.concatenate([t.gap for t in tiles])
    normal = np.concatenate([t.normal for t in tiles])
    assert np.median(gap) == pytest.approx(cfg.voxel_m, rel=0.15)
    assert np.quantile(gap, 0.95) < 1.6 * cfg.voxel_m
    assert np.mean(np.abs(normal[:, 2]) > 0.99) > 0.99
    h = np.concatenate([surfel_half_size(t, RaycastConfig(), cfg.voxel_m) for t in tiles])
    # At the lower clamp (0.75 voxel) but for tile corners (neighbours are searched per tile).
    assert np.median(h) == pytest.approx(0.075) and np.quantile(h, 0.99) < 0.1


def test_ring_voxels_get_gaps_across_the_rings():
    # A single ring (no neighbour ring in reach): a linear neighbourhood, so the surfel faces
    # the sensor and is sized by the source's beam gap at that range.
    source = preset("hdl64")
    r = 35.0  # the beam gap (0.24 m) exceeds the voxel spacing along the ring (0.1-0.14 m)
    az = np.radians(np.arange(0, 360, 0.18))
    pts = np.c_[r * np.cos(az), r * np.sin(az), np.full(az.size, -1.73)].astype(np.float32)
    tiles = _map_tiles(pts, MapConfig(), source)
    gap = np.concatenate([t.gap for t in tiles])
    normal = np.concatenate([t.normal for t in tiles])
    p = np.concatenate([t.points for t in tiles])
    view = -p / np.linalg.norm(p, axis=1, keepdims=True)
    assert np.median((normal * view).sum(axis=1)) > 0.99  # faces the sensor
    el = np.arcsin(-1.73 / np.linalg.norm(p, axis=1))
    expected = np.linalg.norm(p, axis=1) * beam_gap_rad(el, source.elevations_deg)
    np.testing.assert_allclose(np.median(gap), np.median(expected), rtol=0.05)


@pytest.mark.parametrize("space", ["challenge16", "sem13"])
def test_thing_surfels_shrink_in_the_maps_own_label_space(space):
    ls = {"challenge16": CHALLENGE16, "sem13": SEM13}[space]
    ids = np.arange(ls.num_classes, dtype=np.uint8)
    n = len(ids)
    from adaptlps.preprocess.stages.aggregate import MapTile

    tile = MapTile(
        (0, 0),
        np.zeros((n, 3), np.float32),
        np.tile(np.float32([0, 0, 1]), (n, 1)),
        np.zeros(n, np.float32),
        ids,
        np.zeros(n, np.uint32),
        np.ones(n, np.uint32),
        np.full(n, 0.3, np.float32),
    )
    cfg = RaycastConfig(surfel_scale=1.0, thing_surfel_factor=0.5)
    h = surfel_half_size(tile, cfg, 0.1, space)
    np.testing.assert_allclose(h[ls.thing_mask()], 0.15)
    np.testing.assert_allclose(h[~ls.thing_mask()], 0.3)


@pytest.mark.skipif(not REAL_KITTI.is_dir(), reason="no real SemanticKITTI fixture")
def test_real_kitti_scan_alone_covers_what_the_source_saw():
    from adaptlps.preprocess.datasets import open_reader

    with pytest.warns(UserWarning):
        scan = open_reader("semantickitti", REAL_KITTI, "00", require_poses=False)[0]
    out = render_scan_alone(
        scan.points, scan.semantic, preset("hdl64"), preset("hdl32"), MapConfig(), RaycastConfig()
    )
    cov = out["coverage"]
    # Before the across-ring gap: 0.72 of the pixels against naive 0.94 (ratio 0.77).
    assert cov["naive"] > 0.85
    assert cov["ratio"] >= 0.9, cov
    near = [v["ratio"] for e, v in cov["per_row"].items() if -11.5 <= e <= -5]
    assert min(near) >= 0.85, cov["per_row"]
