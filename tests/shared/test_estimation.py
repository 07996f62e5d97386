import numpy as np
import pytest

from adaptlps.shared.estimation import (
    beam_elevations_from_order,
    beam_elevations_from_rings,
    count_beams,
    fit_road_plane,
    road_candidates,
    unfold_scan_rows,
)
from adaptlps.shared.geometry import euler_to_rot, transform
from adaptlps.shared.sensors import preset


def _scene(height, roll_deg, pitch_deg, outlier_share, seed=0):
    """A road plane seen by a sensor `height` above it and tilted, plus outliers."""
    rng = np.random.default_rng(seed)
    n_road = 20000
    xy = rng.uniform(-30, 30, (n_road, 2))
    road = np.column_stack([xy, np.full(n_road, -height)])
    n_out = int(n_road * outlier_share / (1 - outlier_share))
    # Outliers: walls, boxes and noise, mostly below the sensor so they compete as candidates.
    out = np.column_stack([rng.uniform(-30, 30, (n_out, 2)), rng.uniform(-height + 0.3, 1, n_out)])
    level = np.concatenate([road, out])
    # Points in the tilted sensor frame: p_sensor = R^T p_level.
    R = euler_to_rot(np.radians(roll_deg), np.radians(pitch_deg), 0.0)
    T = np.eye(4)
    T[:3, :3] = R.T
    return transform(T, level).astype(np.float32)


@pytest.mark.parametrize(
    "height, roll, pitch", [(1.73, 0.0, 0.0), (1.84, 2.0, -3.0), (2.1, -1.5, 4.0)]
)
def test_ransac_recovers_height_and_tilt_with_30_percent_outliers(height, roll, pitch):
    plane = fit_road_plane(_scene(height, roll, pitch, 0.3))
    assert plane.ok
    assert plane.height_m == pytest.approx(height, abs=0.02)
    r, p = plane.roll_pitch_deg
    assert r == pytest.approx(roll, abs=0.3) and p == pytest.approx(pitch, abs=0.3)
    # The correction levels the scan and puts the road 1.75 m below the sensor.
    corrected = transform(plane.correction(1.75), _scene(height, roll, pitch, 0.0))
    assert np.allclose(corrected[:, 2], -1.75, atol=0.02)


def test_ransac_rejects_steep_planes_and_empty_scans():
    rng = np.random.default_rng(0)
    wall = np.column_stack(
        [rng.uniform(-10, 10, 5000), np.full(5000, 3.0), rng.uniform(-3, -0.5, 5000)]
    )
    assert not fit_road_plane(wall).ok
    assert not fit_road_plane(np.zeros((0, 3))).ok


def test_real_kitti_height_and_unfolded_rings(real_root):
    for seq, height in (("00", 1.76), ("08", 1.74)):
        f = real_root / f"semantickitti/sequences/{seq}/velodyne/000000.bin"
        pts = np.fromfile(f, np.float32).reshape(-1, 4)[:, :3]
        assert fit_road_plane(pts).height_m == pytest.approx(height, abs=0.05)
        ring = unfold_scan_rows(pts)
        assert ring.max() + 1 == 64 == count_beams(pts)
        assert np.all(np.diff(ring) >= 0)
        el = beam_elevations_from_order(pts)
        assert np.all(np.diff(el) < 0)  # top beam first, strictly falling
        assert np.abs(el - np.array(preset("hdl64").elevations_deg)).max() < 0.15


def test_real_nuscenes_ring_elevations(real_root):
    f = next((real_root / "nuscenes/samples/LIDAR_TOP").glob("*1532402927647951.pcd.bin"))
    raw = np.fromfile(f, np.float32).reshape(-1, 5)
    el = beam_elevations_from_rings(raw[:, :3], raw[:, 4])
    assert len(el) == 32 and el[0] == pytest.approx(-30.67, abs=0.2)
    assert np.all(np.diff(el) > 0)
    assert np.abs(el - np.array(preset("hdl32").elevations_deg[::-1])).max() < 0.5
    assert fit_road_plane(raw[:, :3]).height_m == pytest.approx(1.84, abs=0.05)


@pytest.mark.parametrize("dtype", [np.float32, np.float64, np.int32])
def test_road_candidates_are_the_finite_points_below_and_near(dtype):
    rng = np.random.default_rng(5)
    p = (rng.uniform(-60, 60, (5000, 3)) * [1, 1, 0.05]).astype(dtype)
    if dtype != np.int32:
        p[:3] = [[np.nan, 0, -1], [0, np.inf, -1], [1, 1, -1]]
    got = road_candidates(p, 0.3, 40.0)
    q = p.astype(np.float64)
    keep = np.isfinite(q).all(axis=1) & (q[:, 2] < -0.3) & (np.hypot(q[:, 0], q[:, 1]) < 40.0)
    assert got.dtype == np.float64 and len(got) > 100
    np.testing.assert_array_equal(got, q[keep])


def test_a_plane_from_given_candidates_is_the_plane_found_alone():
    pts = _scene(1.8, 1.0, -2.0, 0.3, seed=4)
    alone = fit_road_plane(pts, seed=9)
    given = fit_road_plane(pts, seed=9, candidates=road_candidates(pts, 0.3, 40.0))
    assert alone.ok and given.ok
    np.testing.assert_array_equal(alone.normal, given.normal)
    assert (alone.offset, alone.n_inliers) == (given.offset, given.n_inliers)
