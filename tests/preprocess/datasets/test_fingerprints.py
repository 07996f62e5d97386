"""Cache keys of a sequence's input files: exactly the files its reader reads."""

import os

from adaptlps.preprocess.datasets import open_reader
from adaptlps.preprocess.stages.scans import fingerprint_files


def _touch_later(path):
    st = path.stat()
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))


def _key(fmt, root, seq):
    reader = open_reader(fmt, root, seq, labels=False)
    return fingerprint_files(str(root), seq, reader.input_files())


def test_kitti_key_covers_its_sequence_folder_only(tiny_kitti):
    root = tiny_kitti.root
    files = open_reader("semantickitti", root, "00", labels=False).input_files()
    names = {p.relative_to(tiny_kitti.dir).as_posix() for p in files}
    assert {"velodyne/000000.bin", "labels/000001.label", "poses.txt", "calib.txt"} <= names
    key = _key("semantickitti", root, "00")
    # the default listing equals the former walk of the sequence folder
    assert fingerprint_files(str(root), "00") == key
    (root / "sequences" / "01").mkdir()
    (root / "sequences" / "01" / "poses.txt").write_text("x")
    (tiny_kitti.dir / "groundtruth.zarr").mkdir()  # stores inside are skipped
    (tiny_kitti.dir / "groundtruth.zarr" / "zarr.json").write_text("{}")
    assert _key("semantickitti", root, "00") == key
    _touch_later(tiny_kitti.dir / "labels" / "000001.label")
    assert _key("semantickitti", root, "00") != key


def test_pandaset_key_covers_its_sequence_folder_only(tiny_pandaset):
    root = tiny_pandaset.root
    key = _key("pandaset", root, "001")
    (root / "002").mkdir()
    (root / "002" / "meta.json").write_text("{}")
    assert _key("pandaset", root, "001") == key
    _touch_later(tiny_pandaset.dir / "lidar" / "00.pkl.gz")
    assert _key("pandaset", root, "001") != key
