import numpy as np
import pytest
import zarr

from adaptlps.shared.errors import DataError
from adaptlps.shared.store import (
    ShardWriter,
    atomic_store,
    find_shards,
    is_complete,
    open_shards,
    open_store,
    shard_attrs,
    write_array,
)


def _attrs(**kw):
    base = dict(role="target", split="val", sensor={"name": "hdl32"}, dataset="nuscenes",
                source_dataset="kitti", target_dataset="nuscenes")  # fmt: skip
    return shard_attrs(**{**base, **kw})


def _write(path, n=3, attrs=None, with_points=True):
    with atomic_store(path, attrs or _attrs()) as g:
        w = ShardWriter(g, n, 4, 16, scans_per_chunk=2, with_points=with_points)
        for i in range(n):
            img = np.full((5, 4, 16), i, np.float32)
            pts = tuple(
                np.full(i + 1, i, d) for d in (np.int16, np.int16, np.float32, np.uint8, np.uint32)
            )
            w.write(i, img, img[0] > 0, None, None, frame=i, points=pts)
        w.close()


def test_atomic_store_is_complete_and_opens_with_xarray(tmp_path):
    xr = pytest.importorskip("xarray")
    path = tmp_path / "a.zarr"
    _write(path)
    assert is_complete(path)
    g, info = open_shards(path)
    assert info.n_scans == 3 and info.role == "target" and info.attrs["labels_for_evaluation_only"]
    assert g["point_offset"][:].tolist() == [0, 1, 3, 6]
    assert g["range_image"].chunks == (2, 5, 4, 16)
    ds = xr.open_zarr(path)  # no adaptlps needed to read it
    assert ds["range_image"].dims == ("scan", "channel", "row", "col")
    assert float(ds["range_image"][2].mean()) == 2.0
    assert [s.path for s in find_shards(tmp_path)] == [path]


def test_failed_write_leaves_nothing_and_keeps_the_old_store(tmp_path):
    path = tmp_path / "a.zarr"
    _write(path)
    with pytest.raises(RuntimeError):
        with atomic_store(path, {"x": 1}) as g:
            write_array(g, "junk", np.zeros(3), ("i",))
            raise RuntimeError("killed")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.zarr"]
    assert open_shards(path)[1].n_scans == 3


def test_incomplete_or_foreign_stores_are_refused(tmp_path):
    half = tmp_path / "half.zarr"
    zarr.open_group(str(half), mode="w").attrs["role"] = "virtual"
    with pytest.raises(DataError, match="incomplete"):
        open_store(half)
    with pytest.raises(DataError, match="no zarr store"):
        open_store(tmp_path / "none.zarr")
    bare = tmp_path / "bare.zarr"
    with atomic_store(bare, {}) as g:
        write_array(g, "x", np.zeros(2), ("i",))
    with pytest.raises(DataError, match="not a shard store"):
        open_shards(bare)
    empty = tmp_path / "empty.zarr"
    _write(empty, n=0, with_points=False)
    with pytest.raises(DataError, match="no scans"):
        open_shards(empty)


def test_unwritten_scans_are_an_error(tmp_path):
    with pytest.raises(RuntimeError, match="unwritten"):
        with atomic_store(tmp_path / "b.zarr", _attrs()) as g:
            ShardWriter(g, 2, 4, 16).close()
    assert not (tmp_path / "b.zarr").exists()


def test_data_errors_survive_pickling():
    import pickle

    err = pickle.loads(pickle.dumps(DataError("a/b.bin", "truncated")))
    assert isinstance(err, DataError) and str(err) == "a/b.bin: truncated"
    assert err.where == "a/b.bin"


@pytest.mark.parametrize("order", ["in order", "shuffled"])
def test_shard_writer_blocks_hold_every_scan_whatever_the_order(tmp_path, order):
    # 37 scans in chunks of 3: blocks of 18 scans, the last one partial; a shuffled order
    # flushes part blocks and comes back to chunks already written.
    n, H, W = 37, 4, 8
    rng = np.random.default_rng(0)
    images = rng.random((n, 5, H, W), dtype=np.float32)
    sem = rng.integers(0, 20, (n, H, W), dtype=np.uint8)
    inst = rng.integers(0, 9, (n, H, W)).astype(np.uint32)
    indices = np.arange(n) if order == "in order" else rng.permutation(n)
    path = tmp_path / "s.zarr"
    with atomic_store(path, _attrs(role="virtual")) as g:
        w = ShardWriter(g, n, H, W, scans_per_chunk=3)
        for i in indices:
            w.write(int(i), images[i], images[i, 0] > 0.5, sem[i], None if i % 5 else inst[i], i)
        w.close()
    g, _ = open_shards(path)
    np.testing.assert_array_equal(g["range_image"][:], images)
    np.testing.assert_array_equal(g["mask"][:], images[:, 0] > 0.5)
    np.testing.assert_array_equal(g["semantic"][:], sem)
    expected = np.where((np.arange(n) % 5 == 0)[:, None, None], inst, 0)
    np.testing.assert_array_equal(g["instance"][:], expected)
    np.testing.assert_array_equal(g["frame"][:], np.arange(n))


def test_completeness_is_read_from_the_group_metadata(tmp_path):
    path = tmp_path / "a.zarr"
    _write(path)
    assert is_complete(path)
    assert not is_complete(path / "range_image")  # an array, not a group
    (tmp_path / "junk.zarr").mkdir()
    (tmp_path / "junk.zarr" / "zarr.json").write_text("{not json")
    assert not is_complete(tmp_path / "junk.zarr")
    with pytest.raises(DataError, match="incomplete"):
        open_store(tmp_path / "junk.zarr")
