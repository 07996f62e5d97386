"""Part stores and their assembly into one store with root arrays (stages/parts.py)."""

import numpy as np
import pytest
import zarr

from adaptlps.preprocess.cache import StageSpec
from adaptlps.preprocess.stages import parts
from adaptlps.preprocess.stages.parts import (
    PartReader,
    assemble,
    part_arrays,
    part_spec,
    parts_dir,
    run_part,
    scan_slice,
    write_ragged,
    write_scans,
)
from adaptlps.shared.errors import AdaptLPSError

STEP = 5
RANGES = [(0, 5), (5, 10), (10, 12)]


def scan_data(i: int):
    """What scan i of the fake stage holds: an image, a pose and a ragged point list."""
    rng = np.random.default_rng(i)
    n = [3, 0, 7, 1, 0, 0, 0, 0, 0, 0, 9, 2][i]  # a part (5-10) without any item
    image = rng.random((4, 6)).astype(np.float32) * (i % 3 != 1)  # some all-zero images
    return image, np.full((4, 4), i, np.float64), rng.random((n, 3)).astype(np.float32)


def compute_part(calls):
    def make(start, stop):
        def compute(group):
            calls.append(start)
            data = [scan_data(i) for i in range(start, stop)]
            write_scans(
                group, "image", np.stack([d[0] for d in data]), ("scan", "row", "col"), STEP
            )
            write_scans(group, "T", np.stack([d[1] for d in data]), ("scan", "i", "j"), STEP)
            write_scans(group, "frame", np.arange(start, stop, dtype=np.int32), ("scan",), STEP)
            points = [d[2] for d in data]
            write_ragged(
                group,
                "point",
                {
                    "points": (points, np.float32, ("xyz",)),
                    "height": ([p[:, 2] for p in points], np.float32, ()),
                },
                STEP,
            )
            return {"n": stop - start}

        return compute

    return make


@pytest.fixture
def small_chunks(monkeypatch):
    # 4 items per ragged chunk: parts span several chunks and leave padding between them.
    monkeypatch.setattr(parts, "RAGGED_CHUNK", 4)


def spec_in(tmp_path):
    return StageSpec(tmp_path / "fake.zarr", "fake", 1, {"p": 1}, {"data": "x"})


def test_assembled_store_has_root_arrays_over_scan(tmp_path, small_chunks):
    xr = pytest.importorskip("xarray")
    spec, calls = spec_in(tmp_path), []
    make = compute_part(calls)
    for a, b in RANGES:
        run_part(spec, a, b, make(a, b))
    before = {r: part_arrays(spec, *r) for r in RANGES}  # read from the part stores
    out = assemble(spec, RANGES, make, lambda s: {"n": sum(x["n"] for x in s)})
    assert calls == [0, 5, 10]  # the parts were not recomputed
    assert out.attrs["stats"] == {"n": 12} and not parts_dir(spec.path).exists()
    assert not [name for name, _ in out.group.groups()]  # no subgroups
    ds = xr.open_zarr(spec.path)
    assert ds["image"].dims == ("scan", "row", "col") and ds.sizes["scan"] == 12
    assert ds["points"].dims == ("point", "xyz") and ds["point_offset"].dims == ("scan",)
    assert list(ds["part_start"].values) == [0, 5, 10]
    assert list(ds["part_stop"].values) == [5, 10, 12]
    for i in range(12):
        image, T, points = scan_data(i)
        np.testing.assert_array_equal(ds["image"].values[i], image)
        np.testing.assert_array_equal(ds["T"].values[i], T)
        s = scan_slice(out.group, "point", i)
        np.testing.assert_array_equal(out.group["points"][s], points)
        np.testing.assert_array_equal(out.group["height"][s], points[:, 2])
    # Read a part at a time, the store gives what the part stores held.
    reader = PartReader(out.group)
    for a, b in RANGES:
        local, arrays = reader.part(a + 1 if b - a > 1 else a)
        assert local == (1 if b - a > 1 else 0)
        assert arrays.keys() == before[(a, b)].keys()
        for name in arrays:
            np.testing.assert_array_equal(arrays[name], before[(a, b)][name], err_msg=name)
        assert part_arrays(spec, a, b).keys() == arrays.keys()
    with pytest.raises(IndexError):
        reader.part(12)


def test_part_reader_reads_only_its_parts_chunks(tmp_path, small_chunks):
    # A task reads one part of a store that has one chunk per part: reading every part's
    # offsets made a long sequence's stages quadratic. The other parts' per-scan chunks
    # (offsets and counts included) are garbage here, and the middle part still reads.
    spec, calls = spec_in(tmp_path), []
    make = compute_part(calls)
    for a, b in RANGES:
        run_part(spec, a, b, make(a, b))
    before = part_arrays(spec, 5, 10)
    out = assemble(spec, RANGES, make)
    spoiled = 0
    for name in ("image", "T", "frame", "point_offset", "point_count"):
        for chunk in (spec.path / name).glob("c.*"):
            if chunk.name.split(".")[1] in ("0", "2"):
                chunk.unlink()  # a hard link to the part's file: write a new file instead
                chunk.write_bytes(b"not a zstd frame")
                spoiled += 1
    assert spoiled == 10
    local, arrays = PartReader(out.group).part(7)
    assert local == 2 and arrays.keys() == before.keys()
    for name in arrays:
        np.testing.assert_array_equal(arrays[name], before[name], err_msg=name)


def test_chunk_files_are_the_parts_bytes(tmp_path, small_chunks):
    spec = spec_in(tmp_path)
    make = compute_part([])
    files = {}
    for a, b in RANGES:
        run_part(spec, a, b, make(a, b))
        root = part_spec(spec, a, b).path
        chunk = root / "image" / "c.0.0.0"
        files[a] = (chunk.read_bytes(), chunk.stat().st_ino)
    assemble(spec, RANGES, make)
    # Part k's one image chunk is chunk k of the assembled array: the same file (a hard link).
    for k, (a, _) in enumerate(RANGES):
        dst = spec.path / "image" / f"c.{k}.0.0"
        assert (dst.read_bytes(), dst.stat().st_ino) == files[a]


def test_killed_assembly_keeps_every_part(tmp_path, small_chunks, monkeypatch):
    spec, calls = spec_in(tmp_path), []
    make = compute_part(calls)
    real = parts._link_chunks
    n = []

    def dying(*args):
        n.append(1)
        if len(n) == 3:
            raise KeyboardInterrupt  # killed half-way through linking
        return real(*args)

    monkeypatch.setattr(parts, "_link_chunks", dying)
    with pytest.raises(KeyboardInterrupt):
        assemble(spec, RANGES, make)
    assert not spec.path.exists() and calls == [0, 5, 10]
    assert all(part_spec(spec, a, b).is_current() for a, b in RANGES)
    monkeypatch.setattr(parts, "_link_chunks", real)
    out = assemble(spec, RANGES, make)
    assert calls == [0, 5, 10]  # no part computed twice
    np.testing.assert_array_equal(out.group["frame"][:], np.arange(12))


def test_parts_must_tile_the_scans(tmp_path):
    spec = spec_in(tmp_path)
    make = compute_part([])
    with pytest.raises(AdaptLPSError, match="not 5 scans each"):
        assemble(spec, [(0, 5), (6, 10)], make)
    assert not spec.path.exists()


def test_write_ragged_checks_lengths(tmp_path):
    g = zarr.open_group(str(tmp_path / "g.zarr"), mode="w")
    with pytest.raises(ValueError, match="lengths differ"):
        write_ragged(
            g,
            "vertex",
            {
                "a": ([np.zeros((2, 3))], np.float32, ("xyz",)),
                "b": ([np.zeros(3)], np.float32, ()),
            },
            5,
        )
