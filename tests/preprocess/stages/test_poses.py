import math

import numpy as np
import pytest

from adaptlps.preprocess.config import PoseConfig
from adaptlps.preprocess.stages.poses import correct_poses, estimate_road_plane, tilt_from_normal
from adaptlps.shared.errors import DataError
from adaptlps.shared.geometry import inverse, transform
from adaptlps.shared.sensors import preset


def tilted_scan(height, roll_deg, pitch_deg, seed=0, outliers=0.3, n=20000):
    """Road points (plus outliers) seen by a sensor at a known height and tilt."""
    rng = np.random.default_rng(seed)
    sensor = preset("hdl64").with_(mounting_height_m=height, roll_deg=roll_deg, pitch_deg=pitch_deg)
    T_level_sensor = sensor.T_level_sensor()  # level frame: road at z = 0
    road = np.c_[rng.uniform(-30, 30, n), rng.uniform(-30, 30, n), rng.normal(0, 0.01, n)]
    junk = np.c_[
        rng.uniform(-30, 30, int(n * outliers)),
        rng.uniform(-30, 30, int(n * outliers)),
        rng.uniform(0.2, 5, int(n * outliers)),
    ]
    pts = transform(inverse(T_level_sensor), np.concatenate([road, junk]))
    return pts.astype(np.float32), T_level_sensor


@pytest.mark.parametrize(
    "height, roll, pitch", [(1.73, 0.0, 0.0), (1.84, 1.5, -2.0), (2.1, -3.0, 4.0)]
)
def test_correction_levels_the_sensor_at_1_75(height, roll, pitch):
    pts, _ = tilted_scan(height, roll, pitch)
    cfg = PoseConfig()
    plane = estimate_road_plane(pts, cfg)
    assert plane.ok
    assert plane.height_m == pytest.approx(height, abs=0.01)
    # The estimated tilt, in SensorModel's convention, is the true one.
    r, p = tilt_from_normal(plane.normal)
    assert r == pytest.approx(roll, abs=0.1) and p == pytest.approx(pitch, abs=0.1)
    res = correct_poses(plane.normal[None], np.array([plane.height_m]), np.array([True]), cfg)
    road = pts[pts[:, 2] < -0.5]
    corrected = transform(res.T_corrected_sensor[0], road.astype(np.float64))
    # After correction the road is level, 1.75 m below the sensor.
    near_road = np.abs(corrected[:, 2] + 1.75) < 0.05
    assert near_road.mean() > 0.6
    assert np.median(corrected[near_road, 2]) == pytest.approx(-1.75, abs=0.005)


def test_tilt_convention_matches_sensor_model():
    s = preset("hdl32").with_(roll_deg=2.0, pitch_deg=-3.0)
    R = s.T_level_sensor()[:3, :3]
    up_in_sensor = R.T @ np.array([0.0, 0.0, 1.0])
    assert tilt_from_normal(up_in_sensor) == pytest.approx((2.0, -3.0), abs=1e-9)


def test_implausible_scans_fall_back_to_the_median():
    cfg = PoseConfig()
    n = 10
    normals = np.tile([0.0, 0.0, 1.0], (n, 1))
    heights = np.full(n, 1.73)
    ok = np.ones(n, bool)
    ok[3] = False  # RANSAC failed (no ground)
    heights[5] = 0.9  # fitted a car roof: far from the median
    normals[5] = [math.sin(0.05), 0.0, math.cos(0.05)]
    res = correct_poses(normals, heights, ok, cfg)
    assert res.n_fallback == 2
    assert not res.plausible[3] and not res.plausible[5]
    assert res.height_m[5] == pytest.approx(1.73) and np.allclose(res.normal[5], [0, 0, 1])
    assert np.allclose(res.T_corrected_sensor[3], res.T_corrected_sensor[0])


def test_no_ground_anywhere_is_an_error():
    cfg = PoseConfig()
    with pytest.raises(DataError, match="kitti/00.*no scan of 3 has a plausible road plane"):
        correct_poses(
            np.tile([0.0, 0.0, 1.0], (3, 1)), np.full(3, np.nan), np.zeros(3, bool), cfg, "kitti/00"
        )


def test_low_inlier_share_is_implausible():
    cfg = PoseConfig()
    res = correct_poses(
        np.tile([0.0, 0.0, 1.0], (3, 1)),
        np.full(3, 1.7),
        np.ones(3, bool),
        cfg,
        inlier_ratio=np.array([0.5, 0.01, 0.4]),
    )
    assert res.plausible.tolist() == [True, False, True]


def test_a_street_canyon_without_ground_has_no_supported_plane():
    # Two facades and a far wall, no road: RANSAC finds a level slice through the walls, whose
    # support is nil (as many wall points above its band as in it).
    rng = np.random.default_rng(0)
    n = 20000
    walls = [
        np.c_[rng.uniform(-40, 40, n), np.full(n, 6.0), rng.uniform(-1.8, 10, n)],
        np.c_[rng.uniform(-40, 40, n), np.full(n, -7.0), rng.uniform(-1.8, 10, n)],
        np.c_[np.full(n, 30.0), rng.uniform(-7, 6, n), rng.uniform(-1.8, 10, n)],
    ]
    plane = estimate_road_plane(np.concatenate(walls).astype(np.float32), PoseConfig())
    assert not plane.ok or plane.inlier_ratio < PoseConfig().min_inlier_ratio


def test_scan_without_ground_has_no_plane():
    rng = np.random.default_rng(0)
    walls = np.c_[rng.uniform(-10, 10, 5000), np.full(5000, 5.0), rng.uniform(0, 3, 5000)].astype(
        np.float32
    )
    assert not estimate_road_plane(walls, PoseConfig()).ok
    assert not estimate_road_plane(np.zeros((0, 3), np.float32), PoseConfig()).ok


def test_deterministic_per_frame():
    pts, _ = tilted_scan(1.8, 1.0, 1.0, seed=3)
    a = estimate_road_plane(pts, PoseConfig(), frame=7)
    b = estimate_road_plane(pts, PoseConfig(), frame=7)
    assert np.array_equal(a.normal, b.normal) and a.offset == b.offset


def roofs_over_road(seed=0):
    """A sparse road 1.8 m below the sensor under a denser level layer 0.5 m below it.

    The layer stands for what a horizontal slice 0.3-0.7 m below a real lidar cuts: parked cars'
    roofs and bonnets, hedges, walls. It holds more points in RANSAC's band than the road.
    """
    rng = np.random.default_rng(seed)
    road = np.c_[rng.uniform(-30, 30, (6000, 2)), rng.normal(-1.8, 0.01, 6000)]
    layer = np.c_[rng.uniform(-30, 30, (9000, 2)), rng.normal(-0.5, 0.02, 9000)]
    return np.concatenate([road, layer]).astype(np.float32)


def test_the_lowest_surface_wins_over_a_denser_layer_above_the_road():
    pts = roofs_over_road()
    plane = estimate_road_plane(pts, PoseConfig())
    assert plane.ok and plane.height_m == pytest.approx(1.8, abs=0.01)
    # Counting inliers alone, the layer above the road wins.
    assert estimate_road_plane(pts, PoseConfig(below_weight=0.0)).height_m == pytest.approx(
        0.5, abs=0.05
    )


def test_real_pandaset_road_at_the_default_settings(real_root):
    import warnings

    from adaptlps.preprocess.datasets import open_reader

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the fixture's missing frames
        reader = open_reader("pandaset", real_root / "pandaset", "002")
        scans = [reader[i].points for i in range(len(reader))]
    cfg = PoseConfig()
    hits = []
    for points in scans:
        for seed in range(10):
            p = estimate_road_plane(points, PoseConfig(seed=seed))
            hits.append(
                p.ok
                and p.inlier_ratio >= cfg.min_inlier_ratio
                and p.height_m == pytest.approx(1.84, abs=0.1)
            )
    # Measured over 20 seeds: 0.80 (the misses are planes a few cm under the road, rejected,
    # so the scan takes its sequence's median); 0.125 over 40 seeds with inliers-only scoring,
    # 60 hypotheses and the tight band's share, which the parked cars' roofs or the share check
    # failed. A sequence needs one plausible scan.
    assert np.mean(hits) >= 0.65


def test_planar_poses_get_the_tilt_and_height_their_road_planes_measure():
    from adaptlps.preprocess.stages.poses import refine_planar_poses
    from adaptlps.shared.estimation import RoadPlane
    from adaptlps.shared.geometry import make_pose, rot_x, rot_y, rot_z

    rng = np.random.default_rng(3)
    n, h0 = 40, 1.84
    mount = preset("hdl32").with_(mounting_height_m=h0, roll_deg=0.4, pitch_deg=-0.7)
    T_mount = mount.T_level_sensor()
    yaw = np.cumsum(rng.normal(0, 0.05, n))
    xy = np.cumsum(np.c_[np.cos(yaw), np.sin(yaw)] * 5.0, axis=0)
    pitch, roll = np.radians(rng.normal(0, 0.6, (2, n)))
    heave = rng.normal(0, 0.02, n)
    T_true, T_raw = [], []
    for i in range(n):
        T_ego = make_pose(rot_z(yaw[i]), np.r_[xy[i], 0.0])
        T_body = T_ego @ make_pose(rot_y(pitch[i]) @ rot_x(roll[i]), np.r_[0.0, 0.0, heave[i]])
        T_true.append(T_body @ T_mount)
        T_raw.append(T_ego @ T_mount)  # 2-D: no pitch, roll or heave
    T_true, T_raw = np.stack(T_true), np.stack(T_raw)
    # The road (z = 0) as each true sensor sees it.
    normal = np.stack([T[:3, :3].T @ np.r_[0.0, 0.0, 1.0] for T in T_true])
    height = T_true[:, 2, 3]
    T_c = np.stack(
        [
            RoadPlane(nm, float(hh), 1.0, 0).correction()
            for nm, hh in zip(normal, height, strict=True)
        ]
    )

    refined = refine_planar_poses(T_raw, T_c, height)

    def tilt_error_deg(T):
        up = np.einsum("nij,j->ni", T[:, :3, :3], [0.0, 0.0, 1.0])
        up_true = np.einsum("nij,j->ni", T_true[:, :3, :3], [0.0, 0.0, 1.0])
        return np.degrees(np.arccos(np.clip((up * up_true).sum(1), -1, 1)))

    assert tilt_error_deg(T_raw).mean() > 0.5  # what 2-D poses miss
    assert tilt_error_deg(refined).max() < 0.01
    R_err = np.einsum("nji,njk->nik", refined[:, :3, :3], T_true[:, :3, :3])
    assert (
        np.degrees(np.arccos(np.clip((np.trace(R_err, axis1=1, axis2=2) - 1) / 2, -1, 1))).max()
        < 0.05
    )
    np.testing.assert_allclose(refined[:, :2, 3], T_raw[:, :2, 3])  # the localisation's x, y
    # Heights: the true ones up to one offset (the median heave), the road level.
    dz = refined[:, 2, 3] - T_true[:, 2, 3]
    assert np.ptp(dz) < 1e-9 and abs(np.median(dz)) < 0.02


def test_only_formats_with_2d_poses_are_refined():
    from adaptlps.preprocess.datasets import READERS

    assert {f for f, cls in READERS.items() if cls.planar_poses} == {"nuscenes"}
