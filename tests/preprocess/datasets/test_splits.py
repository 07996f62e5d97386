"""Dataset splits on copies laid out like the real ones: official defaults, unlabelled sequences."""

import pytest

from adaptlps.preprocess.config import load_config
from adaptlps.preprocess.datasets import resolve_splits
from adaptlps.shared.errors import ConfigError, DataError


@pytest.fixture
def kitti_root(tmp_path):
    """Sequences 00-10 with labels, 11-13 without (like the test split), empty scan files."""
    root = tmp_path / "kitti"
    for k in range(14):
        seq = root / "sequences" / f"{k:02d}"
        (seq / "velodyne").mkdir(parents=True)
        (seq / "velodyne" / "000000.bin").touch()
        if k <= 10:
            (seq / "labels").mkdir()
            (seq / "labels" / "000000.label").touch()
    return root


@pytest.fixture
def pandaset_root(tmp_path):
    """Sequences 001-010 with semseg, 011-012 with cuboids only."""
    root = tmp_path / "pandaset"
    for k in range(1, 13):
        seq = root / f"{k:03d}"
        (seq / "lidar").mkdir(parents=True)
        (seq / "lidar" / "00.pkl.gz").touch()
        if k <= 10:
            (seq / "annotations" / "semseg").mkdir(parents=True)
            (seq / "annotations" / "semseg" / "00.pkl.gz").touch()
    return root


OFFICIAL_TRAIN = ["00", "01", "02", "03", "04", "05", "06", "07", "09", "10"]


def test_no_split_means_the_official_one(kitti_root, pandaset_root):
    assert resolve_splits("semantickitti", kitti_root, {}) == {
        "train": OFFICIAL_TRAIN,
        "val": ["08"],
    }
    ps = resolve_splits("pandaset", pandaset_root, {})
    assert ps == {"train": [f"{k:03d}" for k in range(1, 9)], "val": ["009", "010"]}


def test_last_and_rest_pass_over_unlabelled_sequences(kitti_root, pandaset_root):
    # The demo entries' split, repointed at real copies: never the unlabelled 11-13 / 011-012.
    demo = {"val": "last", "train": "rest"}
    kitti = resolve_splits("semantickitti", kitti_root, demo, "kitti")
    assert kitti == {"val": ["10"], "train": [f"{k:02d}" for k in range(10)]}
    ps = resolve_splits("pandaset", pandaset_root, demo, "pandaset")
    assert ps["val"] == ["010"] and "011" not in ps["train"] and len(ps["train"]) == 9
    assert resolve_splits("semantickitti", kitti_root, {"train": "all"})["train"][-1] == "10"
    # Only a split named "test" takes them.
    out = resolve_splits("semantickitti", kitti_root, {"train": "train", "test": "test"})
    assert out["test"] == ["11", "12", "13"]
    out = resolve_splits("pandaset", pandaset_root, {"train": "train", "test": "rest"})
    assert out["test"] == ["009", "010", "011", "012"]


@pytest.mark.parametrize(
    ("fmt", "splits", "seq"),
    [
        ("semantickitti", {"train": ["00", "12"]}, "12"),
        ("semantickitti", {"val": "test"}, "11"),
        ("pandaset", {"train": ["001"], "val": ["011"]}, "011"),
    ],
)
def test_a_labelled_split_naming_an_unlabelled_sequence_is_an_error(
    kitti_root, pandaset_root, fmt, splits, seq
):
    root = kitti_root if fmt == "semantickitti" else pandaset_root
    with pytest.raises(DataError) as e:
        resolve_splits(fmt, root, splits, "mine")
    msg = str(e.value)
    assert "\n" not in msg and "dataset 'mine'" in msg and f"sequence {seq!r}" in msg
    assert "no labels" in msg


def test_labels_missing_for_an_official_sequence(kitti_root):
    (kitti_root / "sequences" / "03" / "labels" / "000000.label").unlink()
    with pytest.raises(DataError, match="sequence '03', which has no labels"):
        resolve_splits("semantickitti", kitti_root, {}, "kitti")


def test_two_splits_sharing_a_sequence(kitti_root):
    with pytest.raises(ConfigError, match="in both"):
        resolve_splits("semantickitti", kitti_root, {"train": "train", "val": ["00"]}, "k")


def test_config_without_split_keeps_it_empty(tmp_path, kitti_root):
    path = tmp_path / "pipelines.toml"
    path.write_text(
        f'[datasets.k]\nformat = "semantickitti"\nroot = "{kitti_root}"\nsensor = "hdl64"\n'
    )
    assert load_config(path).dataset("k").splits == {}


def test_nuscenes_scenes_without_lidarseg_are_unlabelled(tiny_nuscenes):
    from adaptlps.preprocess.datasets import LABEL_CHECKS
    from adaptlps.preprocess.datasets.nuscenes import NuScenesReader

    root = tiny_nuscenes.root
    check = LABEL_CHECKS["nuscenes"]
    assert check(root, "scene-0001") and check(root, "scene-0002")
    assert resolve_splits("nuscenes", root, {"train": "all"}) == {
        "train": ["scene-0001", "scene-0002"]
    }
    # One keyframe of scene-0002 loses its lidarseg file: the scene is unlabelled.
    frames = NuScenesReader(root, "scene-0002").frames
    segs = [f.lidarseg for f in frames if f.lidarseg is not None]
    assert segs
    segs[-1].unlink()
    assert not check(root, "scene-0002") and check(root, "scene-0001")
    assert resolve_splits("nuscenes", root, {"train": "all"}) == {"train": ["scene-0001"]}
    with pytest.raises(DataError, match="scene-0002"):
        resolve_splits("nuscenes", root, {"train": ["scene-0002"]})
    assert resolve_splits("nuscenes", root, {"test": "all"}) == {
        "test": ["scene-0001", "scene-0002"]
    }
