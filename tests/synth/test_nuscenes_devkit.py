"""The synthetic nuScenes layout, read by the official devkit and by our reader.

The devkit (nuscenes-devkit) pins numpy<2 but runs on numpy 2 for what is used here; it is
installed without its dependencies, and ``NuScenes`` imports cv2, pyquaternion, sklearn and
cachetools (with matplotlib, PIL, tqdm): the devkit tests skip until those are installed.
"""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from adaptlps.preprocess.datasets import open_reader
from adaptlps.shared.labels import CHALLENGE16

VERSION = "v1.0-trainval"
VEHICLE = {"vehicle.moving", "vehicle.stopped", "vehicle.parked"}
PEDESTRIAN = {"pedestrian.moving", "pedestrian.standing", "pedestrian.sitting_lying_down"}
CYCLE = {"cycle.with_rider", "cycle.without_rider"}


@pytest.fixture(scope="module")
def nusc(tiny):
    for name in ("cv2", "pyquaternion", "sklearn", "cachetools"):
        pytest.importorskip(name, reason=f"the nuScenes devkit imports {name}")
    devkit = pytest.importorskip("nuscenes.nuscenes")
    return devkit.NuScenes(version=VERSION, dataroot=str(tiny("nuscenes")), verbose=False)


def _sweep(nusc, sample):
    from nuscenes.utils.geometry_utils import points_in_box

    token = sample["data"]["LIDAR_TOP"]
    sd = nusc.get("sample_data", token)
    points = np.fromfile(f"{nusc.dataroot}/{sd['filename']}", np.float32).reshape(-1, 5)
    _, boxes, _ = nusc.get_sample_data(token)  # in the sensor frame, as the devkit places them
    anns = [nusc.get("sample_annotation", b.token) for b in boxes]
    inside = np.stack([points_in_box(b, points[:, :3].T) for b in boxes], axis=1)
    return token, points, anns, inside


def _attributes(nusc, ann):
    return {nusc.get("attribute", t)["name"] for t in ann["attribute_tokens"]}


def test_devkit_reads_every_lidar_sample(nusc):
    from nuscenes.utils.data_io import load_bin_file

    assert len(nusc.sample) == 2 and nusc.log[0]["map_token"] == nusc.map[0]["token"]
    for sample in nusc.sample:
        token = sample["data"]["LIDAR_TOP"]
        sd = nusc.get("sample_data", token)
        assert sd["channel"] == "LIDAR_TOP" and sd["is_key_frame"]
        n = len(np.fromfile(f"{nusc.dataroot}/{sd['filename']}", np.float32)) // 5
        # the devkit's access pattern: label records by the lidar sample_data token
        seg = load_bin_file(f"{nusc.dataroot}/{nusc.get('lidarseg', token)['filename']}")
        pan = load_bin_file(
            f"{nusc.dataroot}/{nusc.get('panoptic', token)['filename']}", type="panoptic"
        )
        assert len(seg) == len(pan) == n
        np.testing.assert_array_equal(pan // 1000, seg)
        assert len(sample["anns"]) > 10


def test_thing_instances_have_boxes_with_motion_attributes(nusc):
    n_checked = 0
    for sample in nusc.sample:
        token, points, anns, inside = _sweep(nusc, sample)
        pan = np.load(f"{nusc.dataroot}/{nusc.get('panoptic', token)['filename']}")["data"]
        general = pan // 1000
        # every thing instance lies in a box of its own category
        for value in np.unique(pan[pan % 1000 > 0]):
            pts = pan == value
            cover = inside[pts].mean(axis=0)
            b = int(np.argmax(cover))
            name = nusc.lidarseg_idx2name_mapping[int(value // 1000)]
            assert cover[b] > 0.95 and anns[b]["category_name"] == name, (value, cover[b])
            n_checked += 1
        for ann, col in zip(anns, inside.T, strict=True):
            names, cat = _attributes(nusc, ann), ann["category_name"]
            assert ann["num_lidar_pts"] <= int((col & (general > 0) & (pan % 1000 > 0)).sum())
            if cat.startswith("vehicle.") and cat not in ("vehicle.bicycle", "vehicle.motorcycle"):
                assert len(names & VEHICLE) == 1 and names <= VEHICLE
            elif cat.startswith("human.pedestrian"):
                assert len(names & PEDESTRIAN) == 1
            elif cat in ("vehicle.bicycle", "vehicle.motorcycle"):
                assert len(names & CYCLE) == 1
            else:
                assert not names  # barriers, cones
        # num_lidar_pts counts each instance's own points: every one exactly once
        assert sum(a["num_lidar_pts"] for a in anns) == int((pan % 1000 > 0).sum())
    assert n_checked > 20


def test_motion_attributes_follow_the_worlds_motion(nusc):
    moved = {"moving": [], "static": []}
    for ann in nusc.sample_annotation:
        if not ann["next"]:
            continue
        nxt = nusc.get("sample_annotation", ann["next"])
        step = np.linalg.norm(np.subtract(nxt["translation"], ann["translation"])[:2])
        names = _attributes(nusc, ann)
        if names & {"vehicle.moving", "pedestrian.moving"}:
            moved["moving"].append(step)
        elif names & {"vehicle.parked", "vehicle.stopped", "pedestrian.standing"}:
            moved["static"].append(step)
    assert len(moved["moving"]) > 3 and len(moved["static"]) > 3
    assert min(moved["moving"]) > 0.2 and max(moved["static"]) < 1e-6


def test_our_reader_moving_flag_from_the_boxes(nusc, tiny):
    reader = open_reader("nuscenes", tiny("nuscenes"), nusc.scene[0]["name"])
    assert len(reader) == len(nusc.sample)
    n_moving = n_parked = 0
    for scan, sample in zip(reader, nusc.sample, strict=True):
        token, points, anns, inside = _sweep(nusc, sample)
        assert scan.source.endswith(nusc.get("sample_data", token)["filename"])
        has = scan.instance > 0
        names = [_attributes(nusc, a) for a in anns]
        moving_box = np.array([bool(n & {"vehicle.moving", "pedestrian.moving"}) for n in names])
        rider = np.array([n == {"cycle.with_rider"} for n in names])
        parked = np.array([n == {"vehicle.parked"} for n in names])
        expected = has & (inside & (moving_box | rider)).any(axis=1)
        np.testing.assert_array_equal(scan.moving, expected)
        in_parked = has & (inside & parked).any(axis=1)
        assert not scan.moving[in_parked].any()
        n_moving += int(scan.moving.sum())
        n_parked += int(in_parked.sum())
    assert n_moving > 100 and n_parked > 100


def test_lidarseg_only_instances_from_boxes(tiny, tmp_path):
    """Without the panoptic expansion the reader derives instances from the boxes."""
    src = tiny("nuscenes")
    root = tmp_path / "nuscenes"
    shutil.copytree(src, root, ignore=shutil.ignore_patterns("*.zarr", "panoptic"))
    (root / VERSION / "panoptic.json").unlink()
    full = open_reader("nuscenes", src, "scene-0001")
    derived = open_reader("nuscenes", root, "scene-0001")
    car = CHALLENGE16.index("car")
    for a, b in zip(full, derived, strict=True):
        assert b.instance is not None and b.moving is not None
        # instances agree with the written panoptic labels on nearly every thing point
        things = a.instance > 0
        assert (b.instance[things] == a.instance[things]).mean() > 0.95
        assert (b.semantic[~things] == a.semantic[~things]).mean() > 0.99
        assert (b.moving == a.moving).mean() > 0.999
        assert (b.instance[b.semantic == car] > 0).all()
        assert a.moving.any() and (things & ~a.moving).any()  # moving and parked things
