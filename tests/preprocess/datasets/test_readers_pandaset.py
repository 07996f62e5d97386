import numpy as np
import pandas as pd
import pytest

from adaptlps.preprocess.config import PoseConfig
from adaptlps.preprocess.datasets import PandaSetReader, list_sequences, open_reader
from adaptlps.preprocess.stages.poses import estimate_road_plane
from adaptlps.preprocess.synth.writers import POSE_BELOW_OPTICAL_CENTRE_M
from adaptlps.shared.errors import ConfigError
from adaptlps.shared.estimation import fit_optical_centre
from adaptlps.shared.geometry import transform
from adaptlps.shared.labels import CHALLENGE16, label_map
from adaptlps.shared.sensors import preset


@pytest.fixture(scope="module")
def real_reader(real_data):
    return open_reader("pandaset", real_data / "pandaset", "002")


@pytest.fixture(scope="module")
def real_scans(real_reader):
    return [real_reader[0], real_reader[1]]


def test_real_frames(real_data, real_reader, real_scans):
    assert len(real_reader) == 2 and real_reader.has_poses
    assert [len(s) for s in real_scans] == [106_169, 106_183]  # Pandar64 (d == 0) only
    assert [s.frame for s in real_scans] == [0, 1]
    lidar = pd.read_pickle(real_data / "pandaset/002/lidar/00.pkl.gz")
    world = lidar[lidar.d == 0][["x", "y", "z"]].to_numpy()
    # sensor frame -> world with T_world_sensor gives the stored world coordinates back
    scan = real_scans[0]
    back = transform(scan.T_world_sensor, scan.points.astype(np.float64))
    np.testing.assert_allclose(back, world, atol=1e-4)
    assert scan.intensity.max() == pytest.approx(1.0) and scan.intensity.min() >= 0
    assert scan.timestamp == pytest.approx(1557539956.500022)


def test_real_frame_axes(real_data):
    # PandarGT looks forward: in the common frame (x forward) its points lie ahead
    scan = PandaSetReader(real_data / "pandaset", "002", lidar=1)[0]
    assert len(scan) == 60_599
    assert (scan.points[:, 0] > 0).mean() > 0.99
    both = PandaSetReader(real_data / "pandaset", "002", lidar=None)[0]
    assert len(both) == 166_768


def test_real_semseg_and_cuboid_instances(real_data, real_scans):
    seg = pd.read_pickle(real_data / "pandaset/002/annotations/semseg/00.pkl.gz")["class"]
    lidar = pd.read_pickle(real_data / "pandaset/002/lidar/00.pkl.gz")
    expected = label_map("pandaset")(seg.to_numpy()[lidar.d.to_numpy() == 0])
    np.testing.assert_array_equal(real_scans[0].semantic, expected)
    boxes = pd.read_pickle(real_data / "pandaset/002/annotations/cuboids/00.pkl.gz")
    own = boxes[boxes["cuboids.sensor_id"].isin([-1, 0])]
    for scan in real_scans:
        ids = np.unique(scan.instance[scan.instance > 0])
        assert 50 < len(ids) <= len(own)
        assert CHALLENGE16.thing_mask()[scan.semantic[scan.instance > 0]].all()
        cars = scan.semantic == CHALLENGE16.index("car")
        assert (scan.instance[cars] > 0).mean() > 0.95  # nearly every car point is in its box
        assert scan.moving[scan.instance == 0].sum() == 0
        assert 0 < scan.moving.sum() < (scan.instance > 0).sum()
    # uuid ids are stable: a parked car keeps its id and its world position between frames
    s0, s1 = real_scans
    shared = np.intersect1d(s0.instance[s0.instance > 0], s1.instance[s1.instance > 0])
    assert len(shared) > 50
    parked = [i for i in shared if not s0.moving[s0.instance == i].any()]
    for i in parked[:5]:
        w0 = transform(s0.T_world_sensor, s0.points[s0.instance == i].astype(float)).mean(0)
        w1 = transform(s1.T_world_sensor, s1.points[s1.instance == i].astype(float)).mean(0)
        assert np.linalg.norm(w0 - w1) < 0.5


def test_tiny_sequence_frames_and_poses(tiny_pandaset):
    # optical_centre_m=0: the sensor frame is the pose frame (the tiny scene has no beams to fit)
    reader = open_reader("pandaset", tiny_pandaset.root, "001", optical_centre_m=0.0)
    assert len(reader) == 2
    for f, scan in enumerate(reader):
        keep = tiny_pandaset.d[f] == 0
        rf = tiny_pandaset.sensor_points[f][keep]
        # lidar frame (x right, y forward) -> common (x forward, y left)
        np.testing.assert_allclose(scan.points, np.stack([rf[:, 1], -rf[:, 0], rf[:, 2]], 1),
                                   atol=1e-4)  # fmt: skip
        world = rf @ tiny_pandaset.poses[f][:3, :3].T + tiny_pandaset.poses[f][:3, 3]
        np.testing.assert_allclose(
            transform(scan.T_world_sensor, scan.points.astype(float)), world, atol=1e-4
        )
        assert scan.timestamp == pytest.approx(1557539956.5 + 0.1 * f)


def test_tiny_sequence_instances(tiny_pandaset):
    reader = open_reader("pandaset", tiny_pandaset.root, "001")
    ranks = {u: i + 1 for i, u in enumerate(sorted(["car-a", "car-b", "car-b-gt", "ped", "ov-1",
                                                    "ov-2"]))}  # fmt: skip
    names = ["car-a", "car-b", "car-b-gt", "ped", "ov-1", "ov-2"]
    for f, scan in enumerate(reader):
        keep = tiny_pandaset.d[f] == 0
        box = tiny_pandaset.expected_box[f][keep]
        expected = np.array([0 if b < 0 else ranks[names[b]] for b in box], np.uint32)
        # inside + class agreement; the PandarGT box car-b-gt is skipped; overlaps -> 0;
        # pedestrian points inside a Car box -> 0
        np.testing.assert_array_equal(scan.instance, expected)
        moving = np.isin(box, [1, 3])  # car-b "Moving", ped: no motion attribute, not stationary
        np.testing.assert_array_equal(scan.moving, moving)


def test_tiny_pandarGT_keeps_its_own_boxes(tiny_pandaset):
    scan = PandaSetReader(tiny_pandaset.root, "001", lidar=1)[0]
    assert len(scan) == 8 and (scan.instance == 0).all()


def test_list_sequences_split(tmp_path, tiny_pandaset):
    root = tiny_pandaset.root
    assert list_sequences("pandaset", root) == ["001"]
    for name in ("003", "010", "002", "004", "005"):
        (root / name / "lidar").mkdir(parents=True)
        (root / name / "lidar" / "00.pkl.gz").touch()
        if name != "005":  # 005: cuboids only, no semseg (like a quarter of PandaSet)
            (root / name / "annotations" / "semseg").mkdir(parents=True)
            (root / name / "annotations" / "semseg" / "00.pkl.gz").touch()
    assert list_sequences("pandaset", root) == ["001", "002", "003", "004", "005", "010"]
    assert list_sequences("pandaset", root, "train") == ["001", "002", "003", "004"]
    assert list_sequences("pandaset", root, "val") == ["010"]
    assert list_sequences("pandaset", root, "test") == ["005"]
    with pytest.raises(ConfigError):
        list_sequences("pandaset", root, "nope")
    with pytest.raises(ConfigError):
        PandaSetReader(root, "001", lidar=2)


def test_without_labels(tiny_pandaset):
    scan = PandaSetReader(tiny_pandaset.root, "001", labels=False)[0]
    assert scan.semantic is None and scan.instance is None and scan.moving is None


def _cones(centre_m: float, seed: int = 0) -> np.ndarray:
    """Returns of the Pandar64 table from an optical centre ``centre_m`` above the origin.

    The rays hit a road 1.8 m below the centre and walls 6-30 m away, with 2 cm range noise.
    """
    rng = np.random.default_rng(seed)
    el = np.radians(rng.choice(preset("pandar64").elevations_deg, 40000))
    az = rng.uniform(-np.pi, np.pi, len(el))
    d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], 1)
    wall = rng.uniform(6, 30, len(el)) / np.cos(el)
    road = np.where(el < 0, 1.8 / np.maximum(-np.sin(el), 1e-9), np.inf)
    t = np.minimum(wall, road) + rng.normal(0, 0.02, len(el))
    return (d * t[:, None] + [0.0, 0.0, centre_m]).astype(np.float32)


@pytest.mark.parametrize("centre_m", [0.0, 1.55, -0.4, 2.2])
def test_fit_optical_centre_known_answer(centre_m):
    fit = fit_optical_centre(_cones(centre_m), preset("pandar64").elevations_deg)
    assert fit.offset_m == pytest.approx(centre_m, abs=0.01)
    assert fit.residual < 0.1 and (centre_m == 0.0 or fit.residual_at_origin > 3 * fit.residual)


def test_real_optical_centre_puts_rows_and_road_right(real_data, real_scans):
    # Fitted to the beam table on frame 0 (1.545-1.55 m on either frame, any subsample).
    reader = open_reader("pandaset", real_data / "pandaset", "002")
    assert reader.optical_centre_m == pytest.approx(1.55, abs=0.01)
    raw = open_reader("pandaset", real_data / "pandaset", "002", optical_centre_m=0.0)
    sensor = preset("pandar64")
    for scan, plain in zip(real_scans, raw, strict=True):
        # The same world points, seen from 1.55 m higher up the lidar's z axis.
        np.testing.assert_allclose(
            plain.points - scan.points, [[0, 0, 1.55]] * len(scan), atol=2e-3
        )
        top6 = lambda s: (sensor.project(s.points)[0] < 6).mean()  # noqa: E731
        assert top6(plain) > 0.55 and top6(scan) < 0.15  # from the pose origin: 60 % on top
        el = np.degrees(np.arcsin(scan.points[:, 2] / np.linalg.norm(scan.points, axis=1)))
        lo, hi = np.percentile(el, [0.5, 99.9])
        assert -26 < lo < -20 and 14 < hi < 17  # the Pandar64's field of view, -24.9 to +14.9
        # The road plane is now 1.8 m below (0.22 m below the pose origin: implausible).
        # At the default settings: the parked cars' roofs 0.3-0.7 m below the lidar do not win.
        plane = estimate_road_plane(scan.points, PoseConfig(), scan.frame)
        assert plane.ok and plane.height_m == pytest.approx(1.84, abs=0.05)
        assert plane.inlier_ratio >= PoseConfig().min_inlier_ratio


def test_optical_centre_option_must_be_a_number(tiny_pandaset):
    # (The synthetic writer's poses sit POSE_BELOW_OPTICAL_CENTRE_M below the centre; that the
    # reader finds it exactly is tests/synth/test_datasets.py's pose check.)
    assert POSE_BELOW_OPTICAL_CENTRE_M == pytest.approx(1.55)
    with pytest.raises(ConfigError, match="optical_centre_m"):
        PandaSetReader(tiny_pandaset.root, "001", optical_centre_m="high")
