"""The tiny generated datasets: native layouts, read back by the real readers, with ground truth."""

import json

import numpy as np
import pandas as pd
import pytest
import zarr

from adaptlps.preprocess.datasets import list_sequences, open_reader
from adaptlps.preprocess.safe_pickle import ALLOWED_GLOBALS, pickle_globals, read_bytes
from adaptlps.preprocess.synth.groundtruth import CONVENTIONS, GT_SCHEMA
from adaptlps.shared.labels import CHALLENGE16
from adaptlps.shared.sensors import PRESETS

from .conftest import FRAMES, TINY

FORMATS = list(TINY)


def _scans(root, fmt):
    seqs = list_sequences(fmt, root)
    return seqs, [list(open_reader(fmt, root, s, require_poses=True)) for s in seqs]


@pytest.mark.parametrize("fmt", FORMATS)
def test_readers_read_it_and_poses_match_the_groundtruth(tiny, fmt):
    root = tiny(fmt)
    seqs, scans = _scans(root, fmt)
    assert len(seqs) == 1 and len(scans[0]) == FRAMES
    gt = zarr.open_group(str(root / "groundtruth.zarr"), mode="r")
    assert gt.attrs["complete"] and gt.attrs["schema"] == GT_SCHEMA
    assert gt.attrs["conventions"] == CONVENTIONS
    T_dw = gt["T_dataset_world"][0]
    T_ego_source = PRESETS[TINY[fmt][1]].T_level_sensor()
    for i, scan in enumerate(scans[0]):
        expected = T_dw @ gt["T_world_source"][i]
        if fmt == "nuscenes":  # ego_pose is 2-D: the body's pitch and roll are not in it
            expected = T_dw @ gt["T_world_ego"][i] @ T_ego_source
        np.testing.assert_allclose(scan.T_world_sensor, expected, atol=1e-6)
        assert scan.semantic is not None and scan.instance is not None
        assert CHALLENGE16.thing_mask()[scan.semantic[scan.instance > 0]].all()
        assert (
            np.isfinite(scan.points).all()
            and 0 <= scan.intensity.min() <= scan.intensity.max() <= 1
        )


@pytest.mark.parametrize("fmt", FORMATS)
def test_groundtruth_store(tiny, fmt):
    root = tiny(fmt)
    gt = zarr.open_group(str(root / "groundtruth.zarr"), mode="r")
    style, sensor, _ = TINY[fmt]
    expected = {p for p in PRESETS if p != sensor} | (
        {"vlp16"} if fmt == "semantickitti" else set()
    )
    assert set(gt.attrs["sensors"]) == expected
    src = PRESETS[sensor]
    ego = gt["T_world_ego"][:]
    np.testing.assert_allclose(ego[:, 2, 3], 0.0)  # the ego frame sits on the road
    for name in expected:
        g = gt[name]
        attrs = g.attrs
        H, W = len(attrs["sensor"]["elevations_deg"]), attrs["sensor"]["width"]
        T = g["T_world_sensor"][:]
        h = attrs["sensor"]["mounting_height_m"]
        np.testing.assert_allclose(T[:, 2, 3], h, atol=1e-9)  # its own height above the same ego
        np.testing.assert_allclose(
            np.asarray(attrs["T_source_sensor"])[2, 3], h - src.mounting_height_m, atol=1e-9
        )
        for i in range(FRAMES):
            np.testing.assert_allclose(T[i], ego[i] @ np.asarray(attrs["T_ego_sensor"]), atol=1e-9)
        ideal, rec = g["ideal"], g["recorded"]
        assert ideal["range"].shape == (FRAMES, H, W) and ideal[
            "range"
        ].metadata.dimension_names == ("scan", "row", "col")
        mi, mr = ideal["mask"][:], rec["mask"][:]
        assert mr.sum() < mi.sum() and mi.mean() > 0.5
        assert ((ideal["range"][:] > 0) == mi).all()
        both = mi & mr
        err = rec["range"][:][both] - ideal["range"][:][both]
        assert np.median(np.abs(err)) < 0.05
        sem = ideal["semantic"][:]
        assert (sem[~mi] == 0).all() and (sem[mi] > 0).mean() > 0.95
        inst = ideal["instance"][:]
        assert CHALLENGE16.thing_mask()[sem[inst > 0]].all() and (inst > 0).any()


def test_semantickitti_layout(tiny):
    root = tiny("semantickitti")
    seq = root / "sequences" / "00"
    for name in ("poses.txt", "calib.txt", "times.txt"):
        assert (seq / name).is_file()
    calib = (seq / "calib.txt").read_text().splitlines()
    assert [line.split(":")[0] for line in calib] == ["P0", "P1", "P2", "P3", "Tr"]
    poses = np.loadtxt(seq / "poses.txt")
    assert poses.shape == (FRAMES, 12)
    np.testing.assert_allclose(
        poses[0].reshape(3, 4), np.eye(4)[:3], atol=1e-9
    )  # relative to scan 0
    label = np.fromfile(seq / "labels" / "000001.label", np.uint32)
    pts = np.fromfile(seq / "velodyne" / "000001.bin", np.float32).reshape(-1, 4)
    assert len(label) == len(pts)
    sem, inst = label & 0xFFFF, label >> 16
    assert set(np.unique(sem)) <= {
        0,
        10,
        11,
        13,
        15,
        18,
        20,
        30,
        31,
        32,
        40,
        44,
        48,
        49,
        50,
        51,
        52,
        60,
        70,
        71,
        72,
        80,
        81,
        99,
        252,
        253,
        254,
        255,
        257,
        258,
        259,
    }
    assert (sem >= 252).any()  # moving objects carry the moving-* ids
    assert {40, 48, 50, 70, 71, 72} <= set(np.unique(sem))
    assert (inst[np.isin(sem, [40, 48, 50, 70, 72, 52, 99])] == 0).all()  # no instances on stuff
    assert (inst[np.isin(sem, [10, 252])] > 0).all()
    remission = pts[:, 3]
    np.testing.assert_allclose(remission * 100, np.round(remission * 100), atol=1e-3)  # 0.01 steps


def test_nuscenes_layout(tiny):
    root = tiny("nuscenes")
    tables = root / "v1.0-trainval"
    load = lambda n: json.loads((tables / f"{n}.json").read_text())  # noqa: E731
    scene, samples, sds = load("scene"), load("sample"), load("sample_data")
    assert scene[0]["nbr_samples"] == FRAMES and scene[0]["name"] == "scene-0001"
    assert (
        samples[0]["prev"] == ""
        and samples[0]["next"] == samples[1]["token"] == scene[0]["last_sample_token"]
    )
    cats = load("category")
    assert [c["index"] for c in cats] == list(range(32)) and cats[24][
        "name"
    ] == "flat.driveable_surface"
    calib = load("calibrated_sensor")[0]
    assert calib["translation"] == pytest.approx([0.0, 0.0, 1.84])
    assert all(p["translation"][2] == 0.0 for p in load("ego_pose"))
    for sd in sds:
        data = np.fromfile(root / sd["filename"], np.float32).reshape(-1, 5)
        assert len(data) == 32 * 1084  # every slot, no-returns included
        ring = data[:, 4].reshape(1084, 32)
        assert (ring == np.arange(32)).all()  # columns of 32, ring 0 (lowest) first
        intensity = data[:, 3]
        assert (intensity == np.round(intensity)).all() and intensity.max() <= 255
        seg = np.fromfile(root / f"lidarseg/v1.0-trainval/{sd['token']}_lidarseg.bin", np.uint8)
        pan = np.load(root / f"panoptic/v1.0-trainval/{sd['token']}_panoptic.npz")["data"]
        assert pan.dtype == np.uint16 and (pan // 1000 == seg).all()
        assert ((pan % 1000 > 0) <= (seg < 24)).all()  # instances only on things
        # sensor frame x right, y forward: the road lies 1.84 m below
        r = np.linalg.norm(data[:, :3], axis=1)
        road = (seg == 24) & (r < 20)
        assert np.median(data[road, 2]) == pytest.approx(-1.84, abs=0.02)


def test_pandaset_layout(tiny):
    root = tiny("pandaset")
    seq = root / "001"
    poses = json.loads((seq / "lidar" / "poses.json").read_text())
    stamps = json.loads((seq / "lidar" / "timestamps.json").read_text())
    assert len(poses) == len(stamps) == FRAMES
    classes = json.loads((seq / "annotations" / "semseg" / "classes.json").read_text())
    assert classes["35"] == "Road Barriers" and len(classes) == 42
    for k in range(FRAMES):
        for sub in ("lidar", "annotations/semseg", "annotations/cuboids"):
            raw = read_bytes(seq / sub / f"{k:02d}.pkl.gz")
            assert pickle_globals(raw) <= ALLOWED_GLOBALS  # only pandas / numpy classes
        df = pd.read_pickle(seq / "lidar" / f"{k:02d}.pkl.gz")
        assert list(df.columns) == ["x", "y", "z", "i", "t", "d"] and (df["d"] == 0).all()
        assert df["t"].max() - df["t"].min() == pytest.approx(0.1, abs=0.01)
        cub = pd.read_pickle(seq / "annotations" / "cuboids" / f"{k:02d}.pkl.gz")
        for col in (
            "uuid",
            "label",
            "yaw",
            "stationary",
            "position.x",
            "dimensions.z",
            "attributes.object_motion",
            "cuboids.sensor_id",
            "cuboids.sibling_id",
        ):
            assert col in cub.columns
        assert {"Car", "Pedestrian", "Bus", "Cones", "Road Barriers"} <= set(cub["label"])
    # instances from cuboids: (almost) every car point lies in its box
    scan = open_reader("pandaset", root, "001")[0]
    cars = scan.semantic == CHALLENGE16.index("car")
    assert cars.sum() > 100 and (scan.instance[cars] > 0).mean() > 0.95
    assert scan.moving.any()


def _tree_bytes(root):
    files = sorted(p.relative_to(root) for p in root.rglob("*") if p.is_file())
    return files, {f: (root / f).read_bytes() for f in files}


@pytest.mark.parametrize("fmt", FORMATS)
def test_same_seed_same_bytes(tmp_path, fmt, custom_sensor_toml):
    from adaptlps.preprocess.synth.api import generate_dataset

    style, sensor, seed = TINY[fmt]
    extra = [custom_sensor_toml] if fmt == "semantickitti" else []
    runs = []
    for k in range(2):  # small worlds (view 40 m) keep this quick
        out = tmp_path / str(k)
        generate_dataset(
            out,
            style,
            sensor,
            fmt,
            1,
            2,
            seed,
            gt_sensors=["hdl32" if sensor != "hdl32" else "hdl64"],
            extra_gt_sensors=extra,
            view_m=40.0,
        )
        runs.append((out, *_tree_bytes(out)))
    (a, files_a, bytes_a), (b, files_b, bytes_b) = runs
    assert files_a == files_b and len(files_a) > 10
    for rel in files_a:
        if str(rel) == "groundtruth.zarr/zarr.json":
            continue  # holds the provenance (creation time); compared below without it
        assert bytes_a[rel] == bytes_b[rel], f"{fmt}: {rel} differs"
    ga = dict(zarr.open_group(str(a / "groundtruth.zarr"), mode="r").attrs)
    gb = dict(zarr.open_group(str(b / "groundtruth.zarr"), mode="r").attrs)
    ga.pop("provenance"), gb.pop("provenance")
    assert ga == gb


@pytest.mark.slow
def test_same_seed_same_bytes_full_size(tiny, tmp_path, custom_sensor_toml):
    from .conftest import _generate

    for fmt in FORMATS:
        a = tiny(fmt)
        b = _generate(tmp_path, fmt, custom_sensor_toml)
        (files_a, bytes_a), (files_b, bytes_b) = _tree_bytes(a), _tree_bytes(b)
        assert files_a == files_b
        for rel in files_a:
            if str(rel) != "groundtruth.zarr/zarr.json":
                assert bytes_a[rel] == bytes_b[rel], f"{fmt}: {rel} differs"


def test_other_seed_other_bytes(tmp_path):
    from adaptlps.preprocess.synth.api import generate_dataset

    a = generate_dataset(
        tmp_path / "a", "suburban", "hdl32", "nuscenes", 1, 1, 1, groundtruth=False, view_m=40.0
    )
    b = generate_dataset(
        tmp_path / "b", "suburban", "hdl32", "nuscenes", 1, 1, 2, groundtruth=False, view_m=40.0
    )
    fa = sorted((a.root / "samples" / "LIDAR_TOP").iterdir())[0].read_bytes()
    fb = sorted((b.root / "samples" / "LIDAR_TOP").iterdir())[0].read_bytes()
    assert fa != fb
    assert not (a.root / "groundtruth.zarr").exists()
