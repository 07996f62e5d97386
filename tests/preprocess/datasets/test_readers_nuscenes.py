import importlib.util
import os
import warnings

import numpy as np
import pytest

from adaptlps.preprocess.datasets import NuScenesReader, list_sequences, open_reader
from adaptlps.shared.errors import ConfigError, DataError
from adaptlps.shared.estimation import beam_elevations_from_rings, fit_road_plane
from adaptlps.shared.geometry import T_COMMON_RIGHTFWD, transform
from adaptlps.shared.labels import CHALLENGE16
from adaptlps.shared.range_image import labels_to_points, project_points
from adaptlps.shared.sensors import preset

FULL = "samples/LIDAR_TOP/n015-2018-07-24-11-22-45+0800__LIDAR_TOP__1532402927647951.pcd.bin"
SMALL = "samples/LIDAR_TOP/n015-2018-08-02-17-16-37+0800__LIDAR_TOP__1533201470948018.pcd.bin"
SEG = "lidarseg/v1.0-trainval/5f6c1e0a0c3b444b97e78d2aa3fa34d2_lidarseg.bin"


def _one(path, lidarseg=None, **kw):
    with pytest.warns(UserWarning, match="IDENTITY poses"):
        return NuScenesReader.from_files(path, lidarseg, **kw)[0]


@pytest.fixture(scope="module")
def full_scan(real_data):
    return _one(real_data / "nuscenes" / FULL)


def test_full_keyframe(real_data, full_scan):
    scan = full_scan
    raw = np.fromfile(real_data / "nuscenes" / FULL, np.float32).reshape(-1, 5)
    assert len(scan) == 34_688 and scan.semantic is None and scan.moving is None
    # x right, y forward -> x forward, y left
    np.testing.assert_array_equal(scan.points, transform(T_COMMON_RIGHTFWD, raw[:, :3]))
    np.testing.assert_allclose(scan.intensity, raw[:, 3] / 255, rtol=1e-6)
    assert scan.intensity.max() == pytest.approx(1.0)
    assert scan.ring.dtype == np.int16 and len(np.unique(scan.ring)) == 32
    el = beam_elevations_from_rings(scan.points, scan.ring)
    assert abs(el[0] - (-30.67)) < 0.2 and abs(el[-1] - 10.67) < 0.2
    assert np.all(np.diff(el) > 0)  # ring 0 is the lowest beam
    plane = fit_road_plane(scan.points)
    assert plane.ok and abs(plane.height_m - 1.84) < 0.1
    assert scan.timestamp == pytest.approx(1532402927.647951)


def test_forty_point_fixture_with_lidarseg(real_data):
    root = real_data / "nuscenes"
    scan = _one(root / SMALL, root / SEG)
    assert len(scan) == 40 and scan.instance is None
    counts = {CHALLENGE16.names[k]: int(c) for k, c in enumerate(np.bincount(scan.semantic)) if c}
    # general: 17 car x2, 24 driveable x15, 27 terrain x1, 28 manmade x12, 30 vegetation x1,
    # 31 ego x9 (-> ignore)
    assert counts == {"car": 2, "driveable_surface": 15, "terrain": 1, "manmade": 12,
                      "vegetation": 1, "ignore": 9}  # fmt: skip
    # the ego points lie near the origin, the driveable ones on the ground
    r = np.linalg.norm(scan.points, axis=1)
    assert r[scan.semantic == 0].max() < 2.5
    assert np.median(scan.points[scan.semantic == CHALLENGE16.index("driveable_surface"), 2]) < -1.5


def test_bare_samples_as_one_pseudo_sequence(real_data):
    root = real_data / "nuscenes"
    assert list_sequences("nuscenes", root) == ["samples"]
    with pytest.warns(UserWarning) as record:
        reader = open_reader("nuscenes", root, "samples")
    messages = " ".join(str(w.message) for w in record)
    assert "IDENTITY poses" in messages and "paired" in messages
    assert len(reader) == 2 and not reader.has_poses
    full, small = reader[0], reader[1]
    assert len(full) == 34_688 and full.semantic is None  # no labels exist for it
    assert len(small) == 40 and small.semantic is not None  # paired by point count
    assert full.timestamp < small.timestamp
    with pytest.raises(DataError, match="needs sensor poses"):
        open_reader("nuscenes", root, "samples", require_poses=True)
    with pytest.raises(DataError, match="no nuScenes tables"):
        open_reader("nuscenes", root, "scene-0061")


def test_projection_round_trip_with_rings(full_scan):
    scan, sensor = full_scan, preset("hdl32")
    row, col, rng = sensor.project(scan.points, scan.ring)
    np.testing.assert_array_equal(row, 31 - scan.ring)
    np.testing.assert_allclose(rng, np.linalg.norm(scan.points, axis=1), rtol=1e-5)
    # the column's azimuth interval holds the point's azimuth
    az = np.arctan2(scan.points[:, 1], scan.points[:, 0])
    centre = sensor.column_azimuths_rad()[col]
    far = rng > 2.5
    err = np.angle(np.exp(1j * (az - centre)))[far]
    assert np.abs(err).max() <= np.pi / sensor.width + 1e-4
    # nearest-beam rows mostly agree with the rings, and are off by at most one row; the lower
    # rings disagree more on the nearby ground (the beams do not start at the sensor origin),
    # which is why rings are used where they exist
    row_nb, _, _ = sensor.project(scan.points)
    assert (row_nb[far] == row[far]).mean() > 0.85
    assert (np.abs(row_nb[far].astype(int) - row[far]) <= 1).mean() > 0.99
    assert (row_nb[far & (scan.ring >= 14)] == row[far & (scan.ring >= 14)]).all()
    # image and back: every kept pixel holds its point, every point finds its pixel
    image = project_points(sensor, scan.points, scan.intensity, ring=scan.ring)
    kept = image.point_index[image.mask]
    np.testing.assert_array_equal(image.image[1:4, image.mask].T, scan.points[kept])
    ids = np.arange(len(scan), dtype=np.int64)
    pixel_ids = np.full(image.shape, -1, np.int64)
    pixel_ids[image.mask] = kept
    back = labels_to_points(pixel_ids, image.row, image.col, fill=-1)
    assert (back[kept] == ids[kept]).all()
    assert (image.row[~far & (rng < sensor.min_range_m)] == -1).all()


def test_tables_scenes_poses_and_frames(tiny_nuscenes):
    root = tiny_nuscenes.root
    assert list_sequences("nuscenes", root) == ["scene-0001", "scene-0002"]
    assert list_sequences("nuscenes", root, ["scene-0002"]) == ["scene-0002"]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        reader = open_reader("nuscenes", root, "scene-0002", require_poses=True)
    truth = [f for f in tiny_nuscenes.scenes["scene-0002"] if f["key"]]
    assert len(reader) == 2 and reader.has_poses  # keyframes only; camera rows skipped
    for scan, f in zip(reader, truth, strict=True):
        assert scan.source == str(f["path"])
        assert scan.timestamp == pytest.approx(f["timestamp"] * 1e-6)
        # the devkit's transform: global = ego_pose @ calibrated_sensor @ p (sensor frame)
        cs = np.eye(4)
        cs[:3, :3] = [[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
        cs[:3, 3] = [0.94, 0.0, 1.84]
        expected = transform(f["ego"] @ cs, f["rf"].astype(np.float64))
        got = transform(scan.T_world_sensor, scan.points.astype(np.float64))
        np.testing.assert_allclose(got, expected, atol=1e-4)
        # LIDAR_TOP is mounted facing forward: in the common frame its axes are the ego's
        np.testing.assert_allclose(scan.T_world_sensor[:3, :3], f["ego"][:3, :3], atol=1e-9)
        np.testing.assert_array_equal(scan.ring, f["ring"].astype(np.int16))


def test_sweeps_option(tiny_nuscenes):
    reader = open_reader("nuscenes", tiny_nuscenes.root, "scene-0002", sweeps=True)
    truth = tiny_nuscenes.scenes["scene-0002"]
    assert len(reader) == 3
    stamps = [s.timestamp for s in reader]
    assert stamps == sorted(stamps)
    assert reader[1].semantic is None  # sweeps carry no labels
    assert reader[1].source == str(truth[1]["path"]) and not truth[1]["key"]


def test_labels_by_name_and_panoptic_instances(tiny_nuscenes):
    reader = open_reader("nuscenes", tiny_nuscenes.root, "scene-0002")
    first, second = reader[0], reader[1]
    truth = tiny_nuscenes.scenes["scene-0002"][0]
    # category.json's indices are shuffled; mapping by name must still give these classes
    car, road = CHALLENGE16.index("car"), CHALLENGE16.index("driveable_surface")
    expected = np.where(truth["general"] == 17, car, np.where(truth["general"] == 24, road, 0))
    np.testing.assert_array_equal(first.semantic, expected)
    np.testing.assert_array_equal(second.semantic, expected)
    # panoptic on the first keyframe: two cars, unique ids; lidarseg only on the second
    ids = np.unique(first.instance[first.instance > 0])
    assert len(ids) == 2 and (first.instance[first.semantic != car] == 0).all()
    assert (first.instance[40:52] == first.instance[40]).all() and first.instance[52] != 0
    assert second.instance is None


def test_default_label_order_without_category_table(tiny_nuscenes):
    (tiny_nuscenes.tables / "category.json").unlink()
    (tiny_nuscenes.tables / "panoptic.json").unlink()
    # without category.json the v1.0 index order applies; the shuffled lidarseg files then
    # decode to other classes: shows the by-name path was the one used above
    scan = open_reader("nuscenes", tiny_nuscenes.root, "scene-0002")[0]
    truth = tiny_nuscenes.scenes["scene-0002"][0]
    assert not np.array_equal(scan.semantic[truth["general"] == 17], np.full(20, 4))


def test_splits_need_the_devkit(tiny_nuscenes):
    if importlib.util.find_spec("nuscenes") is not None:
        pytest.skip("nuscenes-devkit is installed")
    with pytest.raises(ConfigError, match="nuscenes-devkit"):
        list_sequences("nuscenes", tiny_nuscenes.root, "train")


def test_unknown_scene(tiny_nuscenes):
    with pytest.raises(DataError, match="scene-9999"):
        open_reader("nuscenes", tiny_nuscenes.root, "scene-9999")
    with pytest.raises(DataError, match="no scene"):
        list_sequences("nuscenes", tiny_nuscenes.root, ["scene-9999"])


# --- fingerprints: exactly the scene's files -------------------------------------------------


def _key(root, scene):
    from adaptlps.preprocess.stages.scans import fingerprint_files

    reader = open_reader("nuscenes", root, scene, labels=False)
    return fingerprint_files(str(root), scene, reader.input_files())


def test_input_files_are_the_scenes_own(tiny_nuscenes):
    root = tiny_nuscenes.root
    files = set(open_reader("nuscenes", root, "scene-0002", labels=False).input_files())
    own = {f["path"] for f in tiny_nuscenes.scenes["scene-0002"] if f["key"]}
    assert own <= files  # keyframes only: the sweep is not read
    assert not {f["path"] for f in tiny_nuscenes.scenes["scene-0001"]} & files
    assert tiny_nuscenes.tables / "sample_data.json" in files
    labels = {p for p in files if "lidarseg" in p.parts or "panoptic" in p.parts}
    assert len(labels) == 3  # two lidarseg files and one panoptic file, even with labels=False
    with_sweeps = open_reader("nuscenes", root, "scene-0002", sweeps=True).input_files()
    assert len(with_sweeps) == len(files) + 1


def test_fingerprint_ignores_other_files_and_sees_the_scenes(tiny_nuscenes):
    root = tiny_nuscenes.root
    key = _key(root, "scene-0002")
    # files elsewhere under the root: a camera image, a map, another scene's scan
    (root / "samples" / "CAM_FRONT" / "x.jpg").write_bytes(b"\xff\xd8")
    (root / "maps").mkdir()
    (root / "maps" / "expansion.png").write_bytes(b"png")
    other = tiny_nuscenes.scenes["scene-0001"][0]["path"]
    st = other.stat()
    os.utime(other, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    assert _key(root, "scene-0002") == key
    # touching one of the scene's own lidar files changes it
    own = tiny_nuscenes.scenes["scene-0002"][0]["path"]
    st = own.stat()
    os.utime(own, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    changed = _key(root, "scene-0002")
    assert changed != key
    # and so does a label file of the scene
    seg = (
        tiny_nuscenes.root / f"lidarseg/v1.0-mini/{tiny_nuscenes.scenes['scene-0002'][0]['token']}"
    )
    seg = seg.with_name(seg.name + "_lidarseg.bin")
    seg.write_bytes(seg.read_bytes())
    os.utime(seg, ns=(st.st_atime_ns, st.st_mtime_ns + 3 * 10**9))
    assert _key(root, "scene-0002") != changed


def test_fingerprint_of_a_missing_listed_file_is_defined(tmp_path):
    from adaptlps.preprocess.stages.scans import fingerprint_files

    a = tmp_path / "a.bin"
    a.write_bytes(b"1")
    k1 = fingerprint_files(str(tmp_path), "s", [a, tmp_path / "gone.bin"])
    assert k1 == fingerprint_files(str(tmp_path), "s", [tmp_path / "gone.bin", a])
    (tmp_path / "gone.bin").write_bytes(b"")
    assert fingerprint_files(str(tmp_path), "s", [a, tmp_path / "gone.bin"]) != k1


def test_pseudo_sequence_inputs(real_data):
    root = real_data / "nuscenes"
    with pytest.warns(UserWarning):
        files = open_reader("nuscenes", root, "samples", labels=False).input_files()
    assert {p.name for p in files} == {
        FULL.split("/")[-1],
        SMALL.split("/")[-1],
        SEG.split("/")[-1],
    }


# --- lidarseg without panoptic: blocker 3 ------------------------------------------------------


def test_lidarseg_without_instances_is_a_clear_error_in_the_map_stages(tiny_nuscenes):
    from adaptlps.preprocess.stages.scans import dynamic_mask

    scan = open_reader("nuscenes", tiny_nuscenes.root, "scene-0002")[1]  # lidarseg only, no boxes
    assert scan.semantic is not None and scan.instance is None and scan.moving is None
    with pytest.raises(DataError, match="panoptic expansion") as e:
        dynamic_mask(scan, "moving", "challenge16")
    assert scan.source in str(e.value)
    with pytest.raises(DataError, match="instance ids"):
        dynamic_mask(scan, "things", "challenge16")


# --- boxes ---------------------------------------------------------------------------------


def _boxes(rows):
    from adaptlps.preprocess.datasets.nuscenes import BOX_DTYPE

    out = np.zeros(len(rows), BOX_DTYPE)
    for k, (centre, size, yaw, inst, general, moving) in enumerate(rows):
        out[k]["centre"], out[k]["size"] = centre, size
        out[k]["rotation"] = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
        out[k]["instance"], out[k]["general"], out[k]["moving"] = inst, general, moving
    return out


def test_points_in_boxes_rotated_known_answer():
    from adaptlps.preprocess.datasets.nuscenes import points_in_boxes

    # a 4 m long (x), 2 m wide box yawed by 90 deg: it spans 2 m in x and 4 m in y
    boxes = _boxes([((10.0, 0.0, 1.0), (2.0, 4.0, 2.0), np.pi / 2, 1, 17, False)])
    pts = np.array([[10.0, 1.9, 1.0], [10.9, 0.0, 1.0], [11.5, 0.0, 1.0], [10.0, 0.0, 2.5]])
    np.testing.assert_array_equal(points_in_boxes(pts, boxes)[:, 0], [True, True, False, False])
    assert points_in_boxes(pts, boxes[:0]).shape == (4, 0)


def test_panoptic_from_boxes_follows_the_devkit_rule():
    from adaptlps.preprocess.datasets.nuscenes import panoptic_from_boxes

    car = ((0, 0, 0), (1, 1, 1), 0.0, 3, 17, False)
    boxes = _boxes([car, ((5, 0, 0), (1, 1, 1), 0.0, 4, 2, True)])
    general = np.array([17, 24, 17, 17, 2, 17])
    inside = np.array([[1, 0], [1, 0], [1, 1], [0, 0], [0, 1], [0, 1]], bool)
    # car in its box; road in a box (stuff, kept); car in two boxes but matching one; car in no
    # box (-> 0); pedestrian in its box; car in the pedestrian's box (no match -> 0)
    np.testing.assert_array_equal(
        panoptic_from_boxes(general, inside, boxes), [17003, 24000, 17003, 0, 2004, 0]
    )
    two_cars = _boxes([car, car])
    assert panoptic_from_boxes(np.array([17]), np.ones((1, 2), bool), two_cars)[0] == 0


def test_moving_points_uniform_per_instance():
    from adaptlps.preprocess.datasets.nuscenes import moving_points

    boxes = _boxes(
        [((0, 0, 0), (1, 1, 1), 0.0, 1, 17, True), ((5, 0, 0), (1, 1, 1), 0.0, 2, 17, False)]
    )
    inside = np.array([[1, 0], [1, 0], [0, 0], [0, 1], [1, 0]], bool)
    things = np.array([True, True, True, True, False])
    np.testing.assert_array_equal(
        moving_points(inside, boxes, things, None), [True, True, False, False, False]
    )
    instance = np.array([7, 7, 7, 8, 0], np.uint32)  # instance 7: 2 of 3 points in a moving box
    np.testing.assert_array_equal(
        moving_points(inside, boxes, things, instance), [True, True, True, False, False]
    )


# --- the parsed index on disk ---------------------------------------------------------------


def test_index_is_stored_once_and_reused(tiny_nuscenes, tmp_path, monkeypatch):
    from adaptlps.preprocess.datasets import nuscenes as nus

    cache = tmp_path / "index-cache"
    monkeypatch.setenv("ADAPTLPS_INDEX_CACHE", str(cache))
    monkeypatch.setattr(nus, "DISK_INDEX_MIN_BYTES", 0)
    nus._load_index.cache_clear()
    first = open_reader("nuscenes", tiny_nuscenes.root, "scene-0002")
    stored = list(cache.glob("*.npz"))
    assert len(stored) == 1 and not list(cache.glob("*tmp*"))

    # a new process (no lru entry) loads the stored index and never parses the tables
    def no_parse(*args):
        raise AssertionError("parsed the tables again")

    nus._load_index.cache_clear()
    monkeypatch.setattr(nus, "_parse_index", no_parse)
    again = open_reader("nuscenes", tiny_nuscenes.root, "scene-0002")
    assert [f.pcd for f in again.frames] == [f.pcd for f in first.frames]
    for a, b in zip(again.frames, first.frames, strict=True):
        np.testing.assert_array_equal(a.pose, b.pose)
        assert (a.lidarseg, a.panoptic) == (b.lidarseg, b.panoptic)
    np.testing.assert_array_equal(again[0].instance, first[0].instance)
    # a changed table is a new key: parsed again
    nus._load_index.cache_clear()
    (tiny_nuscenes.tables / "scene.json").write_text(
        (tiny_nuscenes.tables / "scene.json").read_text() + " "
    )
    with pytest.raises(AssertionError, match="parsed the tables again"):
        open_reader("nuscenes", tiny_nuscenes.root, "scene-0002")
    # a damaged stored index is parsed again instead of failing
    monkeypatch.undo()
    monkeypatch.setenv("ADAPTLPS_INDEX_CACHE", str(cache))
    monkeypatch.setattr(nus, "DISK_INDEX_MIN_BYTES", 0)
    nus._load_index.cache_clear()
    for p in cache.glob("*.npz"):
        p.write_bytes(b"garbage")
    assert len(open_reader("nuscenes", tiny_nuscenes.root, "scene-0002")) == 2
    nus._load_index.cache_clear()


def test_small_tables_are_not_stored(tiny_nuscenes, tmp_path, monkeypatch):
    from adaptlps.preprocess.datasets import nuscenes as nus

    monkeypatch.setenv("ADAPTLPS_INDEX_CACHE", str(tmp_path / "c"))
    nus._load_index.cache_clear()
    open_reader("nuscenes", tiny_nuscenes.root, "scene-0002")
    assert not (tmp_path / "c").exists()
    monkeypatch.setenv("ADAPTLPS_INDEX_CACHE", "off")
    assert nus.index_cache_dir() is None
