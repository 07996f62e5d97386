import warnings

import numpy as np
import pytest

from adaptlps.preprocess.datasets import SemanticKittiReader, list_sequences, open_reader
from adaptlps.preprocess.datasets.semantickitti import unfolded_rings
from adaptlps.shared.errors import ConfigError, DataError
from adaptlps.shared.estimation import count_beams, fit_road_plane, unfold_scan_rows
from adaptlps.shared.labels import CHALLENGE16, SEM13, decode_kitti
from adaptlps.shared.sensors import preset


def _read_real(real_data, seq, **options):
    with pytest.warns(UserWarning, match="IDENTITY poses"):
        reader = open_reader("semantickitti", real_data / "semantickitti", seq, **options)
    return reader, reader[0]


@pytest.mark.parametrize(
    ("seq", "n_points", "height", "objects", "raw_ids", "inst_points"),
    [("00", 124_668, 1.76, 14, 14, 4322), ("08", 123_389, 1.74, 14, 11, 1712)],
)
def test_real_scan(real_data, seq, n_points, height, objects, raw_ids, inst_points):
    reader, scan = _read_real(real_data, seq)
    assert len(reader) == 1 and not reader.has_poses
    assert len(scan) == n_points
    assert scan.points.dtype == np.float32 and scan.points.shape == (n_points, 3)
    assert scan.intensity.dtype == np.float32
    assert 0.0 <= scan.intensity.min() and scan.intensity.max() <= 1.0
    np.testing.assert_array_equal(scan.T_world_sensor, np.eye(4))
    # rings from scan unfolding: 64 of them, 0 = the lowest beam
    assert scan.ring.dtype == np.int16 and set(np.unique(scan.ring)) == set(range(64))
    raw = np.fromfile(real_data / f"semantickitti/sequences/{seq}/labels/000000.label", np.uint32)
    sem_raw, inst_raw = decode_kitti(raw)
    # instances: 14 objects in both scans; in "08" the raw instance numbers 1-3 are used by a
    # moving car AND a moving person each (ids are per class), so 11 distinct upper halves.
    assert len(np.unique(inst_raw[inst_raw > 0])) == raw_ids
    assert len(np.unique(scan.instance[scan.instance > 0])) == objects
    assert int((scan.instance > 0).sum()) == inst_points
    assert CHALLENGE16.thing_mask()[scan.semantic[scan.instance > 0]].all()
    # moving flag = raw ids 252-259
    np.testing.assert_array_equal(scan.moving, sem_raw >= 252)
    # the road plane (AdaptLPS pose correction) at the published height
    plane = fit_road_plane(scan.points)
    assert plane.ok and abs(plane.height_m - height) < 0.1
    assert count_beams(scan.points) == 64


def test_real_classes(real_data):
    _, scan00 = _read_real(real_data, "00")
    _, scan08 = _read_real(real_data, "08")
    names = lambda s: {CHALLENGE16.names[k] for k in np.unique(s.semantic)}  # noqa: E731
    # 00 raw: 0 1 10 40 44 48 50 51 52 60 70 71 72 80 81 99 255
    assert names(scan00) == {"ignore", "car", "driveable_surface", "sidewalk", "manmade",
                             "vegetation", "terrain", "motorcycle"}  # fmt: skip
    # 08 adds 11 bicycle, 30/254 person and 252 moving car
    assert {"bicycle", "pedestrian", "car"} <= names(scan08)
    assert scan08.moving.sum() == 433 + 171 + 386 + 70 + 13 + 55


def test_real_sem13_label_space(real_data):
    _, scan = _read_real(real_data, "08", label_space="sem13")
    assert scan.semantic.max() < SEM13.num_classes
    assert "car" in {SEM13.names[k] for k in np.unique(scan.semantic)}
    assert SEM13.thing_mask()[scan.semantic[scan.instance > 0]].all()


def test_require_poses_refuses_the_pose_less_samples(real_data):
    with pytest.raises(DataError, match="poses.txt"):
        open_reader("semantickitti", real_data / "semantickitti", "00", require_poses=True)


def test_poses_from_poses_and_calib(tiny_kitti):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a complete sequence warns about nothing
        reader = open_reader("semantickitti", tiny_kitti.root, "00", require_poses=True)
    assert reader.has_poses and len(reader) == 2
    scans = list(reader)
    for i, scan in enumerate(scans):
        Tr = tiny_kitti.tr
        expected = np.linalg.inv(Tr) @ tiny_kitti.cam_poses[i] @ Tr
        np.testing.assert_allclose(scan.T_world_sensor, expected, atol=1e-9)
        assert scan.timestamp == pytest.approx(tiny_kitti.times[i])
        assert scan.frame == i
        np.testing.assert_array_equal(scan.points, tiny_kitti.points[i][:, :3])
    np.testing.assert_allclose(scans[0].T_world_sensor, np.eye(4), atol=1e-12)
    # cam0 moved 1.5 m along its z (= velodyne forward) and 0.3 m along its x (= velodyne right)
    np.testing.assert_allclose(scans[1].T_world_sensor[:3, 3], [1.5, -0.3, 0.0], atol=0.05)


def test_instances_stable_across_moving_and_unique_across_classes(tiny_kitti):
    reader = open_reader("semantickitti", tiny_kitti.root, "00")
    s0, s1 = reader[0], reader[1]
    car0, car1 = np.unique(s0.instance[600:700]), np.unique(s1.instance[600:700])
    person = np.unique(s0.instance[700:800])
    assert len(car0) == len(person) == 1 and car0[0] != 0 and person[0] != 0
    np.testing.assert_array_equal(car0, car1)  # parked in scan 0, moving in scan 1: same id
    assert car0[0] != person[0]  # the same raw instance number on another class
    assert not s0.moving.any() and s1.moving[600:700].all() and s1.moving.sum() == 100
    assert (s0.instance[:600] == 0).all()


def test_indexing_and_iteration(tiny_kitti):
    reader = SemanticKittiReader(tiny_kitti.root, "00")
    assert [s.frame for s in reader] == [0, 1]
    assert reader[-1].frame == 1
    with pytest.raises(IndexError):
        reader[2]


def test_without_labels(tiny_kitti):
    scan = open_reader("semantickitti", tiny_kitti.root, "00", labels=False)[0]
    assert scan.semantic is None and scan.instance is None and scan.moving is None


def test_list_sequences(real_data, tiny_kitti):
    root = real_data / "semantickitti"
    assert list_sequences("semantickitti", root) == ["00", "08"]
    assert list_sequences("semantickitti", root, "train") == ["00"]
    assert list_sequences("semantickitti", root, "valid") == ["08"]
    assert list_sequences("semantickitti", root, "test") == []
    assert list_sequences("semantickitti", root / "sequences", ["08"]) == ["08"]
    with pytest.raises(DataError, match="no sequence"):
        list_sequences("semantickitti", root, ["05"])
    with pytest.raises(ConfigError):
        list_sequences("semantickitti", root, "nope")
    with pytest.raises(ConfigError, match="unknown dataset format"):
        list_sequences("kitti", root)
    with pytest.raises(ConfigError, match="unknown label space"):
        open_reader("semantickitti", tiny_kitti.root, "00", label_space="sem19")
    with pytest.raises(ConfigError, match="unexpected keyword"):
        open_reader("semantickitti", tiny_kitti.root, "00", sweeps=True)


@pytest.mark.parametrize(
    ("seq", "fill_unfold", "fill_nearest"), [("00", 0.91, 0.854), ("08", 0.893, 0.839)]
)
def test_real_rings_fill_more_than_nearest_beam(real_data, seq, fill_unfold, fill_nearest):
    sensor = preset("hdl64")
    _, scan = _read_real(real_data, seq)
    _, plain = _read_real(real_data, seq, rings=False)
    assert plain.ring is None
    np.testing.assert_array_equal(scan.ring, 63 - unfold_scan_rows(scan.points))

    def fill(ring):
        row, col, rng = sensor.project(scan.points, ring)
        ok = (row >= 0) & (rng >= sensor.min_range_m) & (rng <= sensor.max_range_m)
        return len(np.unique(row[ok].astype(np.int64) * sensor.width + col[ok])) / (64 * 1024)

    # Unfolded rows leave ~6 % fewer holes (one point per ring and column, as the laser fired).
    assert fill(scan.ring) == pytest.approx(fill_unfold, abs=0.003)
    assert fill(None) == pytest.approx(fill_nearest, abs=0.003)
    # The top ring's mean elevation is the table's top beam (+2.5 deg), the bottom ring's -23.7.
    el = np.degrees(np.arcsin(scan.points[:, 2] / np.linalg.norm(scan.points, axis=1)))
    assert np.median(el[scan.ring == 63]) == pytest.approx(2.5, abs=0.15)
    assert np.median(el[scan.ring == 0]) == pytest.approx(-23.75, abs=0.15)


def test_rings_fall_back_to_none_when_the_order_is_lost(real_data):
    _, scan = _read_real(real_data, "00")
    assert unfolded_rings(scan.points).max() == 63
    shuffled = scan.points[np.random.default_rng(0).permutation(len(scan))]
    assert unfolded_rings(shuffled) is None  # hundreds of wraps
    assert unfolded_rings(scan.points[scan.ring >= 2]) is None  # 62 rings: cropped
    assert unfolded_rings(scan.points[:10]) is None
    # two rings swapped: the right count, but elevations no longer fall ring by ring
    a, b = scan.ring == 40, scan.ring == 41
    swapped = np.concatenate([scan.points[scan.ring > 41], scan.points[a], scan.points[b],
                              scan.points[scan.ring < 40]])  # fmt: skip
    assert unfolded_rings(swapped) is None


def _unfold_reference(points, min_ring_points=64):
    # The unfolding as first written in numpy (% 360, masked bincounts): the kernel must agree.
    az = np.degrees(np.arctan2(points[:, 1], points[:, 0])) % 360.0
    bounds = np.concatenate([[0], np.flatnonzero(np.diff(az) < -300.0) + 1, [len(points)]])
    long_enough = np.diff(bounds) >= min_ring_points
    long_enough[0] = True
    ring = np.zeros(len(points), np.int32)
    ring[bounds[:-1][long_enough][1:]] = 1
    top_first = np.cumsum(ring, dtype=np.int32)
    if len(points) < 64 or top_first[-1] != 63:
        return top_first, None
    r = np.linalg.norm(points, axis=1)
    ok = r > 1.0
    counts = np.bincount(top_first[ok], minlength=64)
    if (counts == 0).any():
        return top_first, None
    mean_sin = np.bincount(top_first[ok], points[ok, 2] / r[ok], minlength=64) / counts
    if not (np.diff(mean_sin) < 0).all():
        return top_first, None
    return top_first, (63 - top_first).astype(np.int16)


@pytest.mark.parametrize("seq", ["00", "08"])
def test_unfolding_equals_the_numpy_reference(real_data, seq):
    _, scan = _read_real(real_data, seq)
    rng = np.random.default_rng(1)
    p = scan.points
    wide = np.c_[p, np.ones(len(p), np.float32)]
    for pts in (p, wide[:, :3], p.astype(np.float64), p[::2], p[rng.permutation(len(p))], p[:50]):
        top_first, ring = _unfold_reference(pts)
        np.testing.assert_array_equal(unfold_scan_rows(pts), top_first)
        got = unfolded_rings(pts)
        assert (got is None) == (ring is None)
        if ring is not None:
            np.testing.assert_array_equal(got, ring)
