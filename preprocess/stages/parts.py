"""Part stores: a stage's scans computed a range at a time, and their assembly into one store.

A *part* is a range of scans ``[start, stop)`` of a sequence that one task computes (the job's
``run.part_scans`` scans each; "chunk" itself means a zarr chunk). The per-scan stages (pose,
mesh, raycast, intensity) write each part into a part store,
``<stage>.parts/<start>-<stop>.zarr``, cached on its own, so a killed run resumes part by part.
When every part exists the stage's store is assembled from them:

- pose reduces its parts (the sequence's median plane needs every scan) and writes its own arrays;
- mesh, raycast and intensity are *assembled*: every array of the parts becomes one root array of
  the stage's store (``assemble``), so that ``xarray.open_zarr(stage_store)`` shows it::

      per-scan arrays   [scan, ...]       parts concatenated (range images, poses, frame)
      ragged arrays     [<item>, ...]     parts concatenated along a flat dim (vertex, ...)
      <item>_offset     int64 [scan]      scan i owns <item> offset[i] : offset[i] + count[i]
      <item>_count      int64 [scan]
      part_start, part_stop  int64 [part]  the scan ranges of the parts

Assembly copies nothing: a part's arrays are written with zarr chunks aligned to parts (a
per-scan array: one zarr chunk of ``part_scans`` scans per part; a ragged array: whole chunks of
``RAGGED_CHUNK`` items per part), so each part's chunk files are exactly chunks of the assembled
array and are hard-linked into it under their new chunk index. Between parts, a ragged array has
up to ``RAGGED_CHUNK - 1`` unused items (fill value, never inside any scan's offset..count).
The assembled store is built under a temporary name and renamed into place (``atomic_store``);
the part stores stay whole until then, so a run killed while assembling loses no part.
"""

from __future__ import annotations

import itertools
import json
import os
import shutil
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np
import zarr

from adaptlps.preprocess.cache import (
    StageOutput,
    StageSpec,
    cached_stage,
    remove_parts,
)
from adaptlps.shared.errors import AdaptLPSError
from adaptlps.shared.store import compressors_for

SCAN = "scan"
# Items per zarr chunk of a ragged array (vertices, triangles, samples): 64k vertices are 768 kB
# raw, and a part of 25 scans of the demo world holds 20-60k of them.
RAGGED_CHUNK = 1 << 16
OFFSET_ATTR = "offset_of"
COUNT_ATTR = "count_of"


# --- part stores ---------------------------------------------------------------------------------


def parts_dir(path: Path) -> Path:
    """The folder of a stage's part stores (beside its store)."""
    return path.with_name(path.name.removesuffix(".zarr") + ".parts")


def part_name(start: int, stop: int) -> str:
    """``<start>-<stop>``, zero-padded: the name of the part of scans [start, stop)."""
    return f"{start:06d}-{stop:06d}"


def part_spec(spec: StageSpec, start: int, stop: int) -> StageSpec:
    """The spec of the part store of scans [start, stop) of a per-scan stage."""
    return StageSpec(
        parts_dir(spec.path) / f"{part_name(start, stop)}.zarr",
        f"{spec.stage}/part",
        spec.version,
        spec.parameters,
        {**spec.inputs, "range": f"{start}:{stop}"},
    )


def run_part(
    spec: StageSpec, start: int, stop: int, compute: Callable[[zarr.Group], Mapping | None]
) -> StageOutput:
    """Compute (or reuse) one part store."""
    return cached_stage(part_spec(spec, start, stop), compute)


def _create(group: zarr.Group, name: str, shape, dtype, dims, chunks, attrs=None) -> zarr.Array:
    # As shared.store.create_array (its codecs, named dims), but the chunks are kept as given
    # even where they exceed the shape: a part's chunks must be the assembled array's. Chunk
    # files are named c.0.0.0, not c/0/0/0: one folder per array, not one per chunk row
    # (removing a part's folders, 2.5 ms each on an overlay file system, was half the
    # assembly's time).
    return group.create_array(
        name,
        shape=tuple(int(s) for s in shape),
        chunks=tuple(int(c) for c in chunks),
        dtype=dtype,
        dimension_names=list(dims),
        fill_value=0,
        compressors=compressors_for(dtype),
        chunk_key_encoding={"name": "default", "separator": "."},
        attributes=dict(attrs or {}),
    )


def write_scans(
    group: zarr.Group,
    name: str,
    data: np.ndarray,
    dims: Sequence[str],
    part_scans: int,
    attrs: Mapping | None = None,
) -> zarr.Array:
    """Write a per-scan array of a part store: ``dims[0]`` is ``scan``, one zarr chunk per part.

    Args:
        group: the part store.
        name: the array's name.
        data: (n, ...) the part's scans (n <= part_scans; fewer in the sequence's last part).
        dims: dimension names, starting with "scan".
        part_scans: scans per part (``Job.part_scans``): the zarr chunk along ``scan``.
        attrs: the array's attributes.
    """
    data = np.asarray(data)
    if dims[0] != SCAN or len(dims) != data.ndim:
        raise ValueError(f"{name}: dims {tuple(dims)} for a {data.ndim}-d per-scan array")
    if len(data) > part_scans:
        raise ValueError(f"{name}: {len(data)} scans in a part of {part_scans}")
    chunks = (part_scans, *data.shape[1:])
    array = _create(group, name, data.shape, data.dtype, dims, chunks, attrs)
    if data.size:
        array[...] = data
    return array


def write_ragged(
    group: zarr.Group,
    item: str,
    fields: Mapping[str, tuple[list[np.ndarray], object, tuple[str, ...]]],
    part_scans: int,
) -> None:
    """Write per-scan arrays of varying length into a part store, concatenated along ``item``.

    Args:
        group: the part store.
        item: the flat dimension (e.g. "vertex").
        fields: name -> (one array per scan, dtype, the trailing dims' names); every field has
            the same length per scan.
        part_scans: scans per part (the zarr chunk of ``<item>_offset`` and ``<item>_count``).

    Writes ``<name>`` [item, ...] for each field and ``<item>_offset``, ``<item>_count`` [scan]
    (offsets local to the part; assembly shifts them).
    """
    counts = None
    for name, (values, dtype, rest) in fields.items():
        c = np.array([len(v) for v in values], np.int64)
        if counts is None:
            counts = c
        elif not np.array_equal(c, counts):
            raise ValueError(f"{name}: per-scan lengths differ from the other {item} fields")
        parts = [np.asarray(v, dtype) for v in values]
        trailing = parts[0].shape[1:] if parts else ()
        if len(trailing) != len(rest):
            raise ValueError(f"{name}: {len(rest)} trailing dims for values of shape {trailing}")
        data = np.concatenate(parts) if parts else np.zeros((0, *trailing), dtype)
        array = _create(
            group, name, data.shape, dtype, (item, *rest), (RAGGED_CHUNK, *data.shape[1:])
        )
        if data.size:
            array[...] = data
    counts = np.zeros(0, np.int64) if counts is None else counts
    offset = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)[: len(counts)]
    write_scans(group, f"{item}_offset", offset, (SCAN,), part_scans, {OFFSET_ATTR: item})
    write_scans(group, f"{item}_count", counts, (SCAN,), part_scans, {COUNT_ATTR: item})


# --- assembly ------------------------------------------------------------------------------------


def _dims(array: zarr.Array) -> tuple[str, ...]:
    return tuple(array.metadata.dimension_names or ())


def _link_chunks(src: zarr.Array, src_root: Path, dst_root: Path, shift: int) -> None:
    """Hard-link every stored chunk of ``src`` into ``dst_root``, ``shift`` chunks on along dim 0.

    The destination array has the same chunk key encoding (its metadata is ``src``'s).
    """
    grid = [range(-(-s // c)) for s, c in zip(src.shape, src.chunks, strict=True)]
    for coords in itertools.product(*grid):
        a = src_root / src.metadata.encode_chunk_key(coords)
        if not a.is_file():
            continue  # an all-fill chunk is not stored (zarr's write_empty_chunks=False)
        b = dst_root / src.metadata.encode_chunk_key((coords[0] + shift, *coords[1:]))
        b.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.link(a, b)
        except OSError:
            shutil.copyfile(a, b)  # a file system without hard links


def _write_metadata(src_root: Path, dst_root: Path, shape: Sequence[int]) -> None:
    # The assembled array's zarr.json is its parts': same codecs, chunks, fill value, dims and
    # attributes, another shape. Written as JSON, since zarr's create_array costs ~9 ms an array.
    meta = json.loads((src_root / "zarr.json").read_bytes())
    meta["shape"] = [int(s) for s in shape]
    dst_root.mkdir(parents=True)
    (dst_root / "zarr.json").write_text(json.dumps(meta, indent=2))


def assemble_parts(
    group: zarr.Group, parts: Sequence[tuple[int, int, zarr.Group]], where: object
) -> None:
    """Fill ``group`` (an empty store on disk) with the root arrays of ``parts`` (see the module).

    Args:
        group: the store being assembled (the temporary ``atomic_store`` gives).
        parts: (start, stop, part store) in scan order, covering [0, n) without gaps.
        where: named in errors (the stage's path).

    Raises:
        AdaptLPSError: the parts do not tile the scans in equal steps, or disagree on an array.
    """
    if not parts:
        raise AdaptLPSError(f"{where}: no parts to assemble")
    # Every part's arrays, listed once (zarr costs ~1 ms a call).
    arrays = [dict(p.arrays()) for _, _, p in parts]
    first = arrays[0]
    names = sorted(first)
    dims = {name: _dims(first[name]) for name in names}
    per_scan = [name for name in names if dims[name][:1] == (SCAN,)]
    step = first[per_scan[0]].chunks[0] if per_scan else parts[0][1]
    for k, ((a, b, _), own) in enumerate(zip(parts, arrays, strict=True)):
        if sorted(own) != names:
            raise AdaptLPSError(f"{where}: part {part_name(a, b)} holds other arrays")
        if a != k * step or (b - a != step and k != len(parts) - 1) or b <= a:
            raise AdaptLPSError(
                f"{where}: parts {[p[:2] for p in parts]} are not {step} scans each"
            )
        for name in names:
            x, proto = own[name], first[name]
            if x.dtype != proto.dtype or x.chunks != proto.chunks or _dims(x) != dims[name]:
                raise AdaptLPSError(f"{where}: array {name} differs between parts")
    n_scans = parts[-1][1]
    root = Path(group.store.root) / group.path
    part_roots = [Path(p.store.root) / p.path for _, _, p in parts]
    # Where each part's items start along a ragged dim: after the previous parts' whole chunks.
    starts, length = {}, {}
    for item in {dims[name][0] for name in names} - {SCAN}:
        of_item = [name for name in names if dims[name][0] == item]
        n = [own[of_item[0]].shape[0] for own in arrays]
        pairs = zip(arrays, n, strict=True)
        if any(own[name].shape[0] != m for own, m in pairs for name in of_item):
            raise AdaptLPSError(f"{where}: {item} arrays of one part differ in length")
        padded = [-(-m // RAGGED_CHUNK) * RAGGED_CHUNK for m in n]
        starts[item] = np.concatenate([[0], np.cumsum(padded)[:-1]]).astype(np.int64)
        length[item] = int(starts[item][-1]) + n[-1]
    for name in names:
        proto, item = first[name], dims[name][0]
        shape = (n_scans if item == SCAN else length[item], *proto.shape[1:])
        _write_metadata(part_roots[0] / name, root / name, shape)
        if OFFSET_ATTR in proto.attrs:
            # Offsets move with their part's items: rewritten (n_scans int64, a few kB).
            shifts = starts[proto.attrs[OFFSET_ATTR]]
            values = [own[name][...] + s for own, s in zip(arrays, shifts, strict=True)]
            zarr.open_array(str(root / name), mode="r+")[...] = np.concatenate(values)
            continue
        for k, ((a, _, _), own) in enumerate(zip(parts, arrays, strict=True)):
            shift = (a if item == SCAN else int(starts[item][k])) // proto.chunks[0]
            _link_chunks(own[name], part_roots[k] / name, root / name, shift)
    bounds = np.array([p[:2] for p in parts], np.int64).reshape(-1, 2)
    for j, name in enumerate(("part_start", "part_stop")):
        _create(group, name, (len(parts),), np.int64, ("part",), (len(parts),))[...] = bounds[:, j]


def assemble(
    spec: StageSpec,
    parts: list[tuple[int, int]],
    compute_part: Callable[[int, int], Callable[[zarr.Group], Mapping | None]],
    stats: Callable[[list[dict]], dict] | None = None,
) -> StageOutput:
    """The store of a per-scan stage, assembled from its part stores (see the module docstring).

    Missing parts are computed here first (serially), so calling this alone runs the stage. The
    part stores are removed once the stage's store is in place.

    Args:
        spec: the stage's spec.
        parts: the [start, stop) ranges (``Job.parts()``).
        compute_part: ``compute_part(start, stop) -> compute(group)`` for ``run_part``.
        stats: folds the parts' statistics into the stage's.
    """
    if spec.is_current():
        return cached_stage(spec, lambda g: None)

    def compute(group: zarr.Group):
        outs = [(a, b, run_part(spec, a, b, compute_part(a, b))) for a, b in parts]
        assemble_parts(group, [(a, b, out.group) for a, b, out in outs], spec.path)
        return stats([out.attrs.get("stats", {}) for _, _, out in outs]) if stats else None

    out = cached_stage(spec, compute)
    remove_parts(parts_dir(spec.path))
    return out


# --- reading -------------------------------------------------------------------------------------


class PartReader:
    """Reads an assembled per-scan stage store a whole part at a time.

    A zarr read costs a round trip through zarr's event-loop thread; reading each array of a
    part once (one zarr chunk of a per-scan array) instead of once per scan takes that out of
    the per-scan cost. What ``part`` returns has the layout of a part store: per-scan arrays of
    the part's scans, ragged arrays of the part's items with offsets from 0.

    Only the part's own chunks are read, its offsets and counts included: a reader is opened
    for each part a task computes, and reading every part's offsets there (one chunk per part)
    made a 4,500-scan sequence's raycast and intensity stages quadratic in its length
    (216 ms a reader, 30-40% of their CPU).
    """

    def __init__(self, group: zarr.Group):
        self.group = group
        self.starts = group["part_start"][:]
        self.stops = group["part_stop"][:]
        self._start = self._stop = -1
        self._arrays: dict[str, np.ndarray] = {}
        self._scans, self._items = [], {}
        self._offset, self._count = {}, {}
        self._handles: dict[str, zarr.Array] = {}  # opened once: no metadata read per part
        for name, array in group.arrays():
            self._handles[name] = array
            dims, attrs = _dims(array), array.attrs
            if OFFSET_ATTR in attrs:
                self._offset[attrs[OFFSET_ATTR]] = name
            elif COUNT_ATTR in attrs:
                self._count[attrs[COUNT_ATTR]] = name
            elif dims[:1] == (SCAN,):
                self._scans.append(name)
            elif dims and dims[0] != "part":
                self._items.setdefault(dims[0], []).append(name)

    def part(self, index: int) -> tuple[int, dict[str, np.ndarray]]:
        """(index of scan ``index`` in its part, that part's arrays)."""
        if not self._start <= index < self._stop:
            k = int(np.searchsorted(self.stops, index, side="right"))
            if k >= len(self.starts) or not self.starts[k] <= index < self.stops[k]:
                raise IndexError(f"scan {index} is in no part of {self.group.store}")
            a, b = int(self.starts[k]), int(self.stops[k])
            h = self._handles
            arrays = {name: h[name][a:b] for name in self._scans}
            for item, names in self._items.items():
                oname, cname = self._offset[item], self._count[item]
                offset, count = h[oname][a:b], h[cname][a:b]
                lo, hi = int(offset[0]), int(offset[-1] + count[-1])
                arrays[oname], arrays[cname] = offset - lo, count
                arrays.update({name: h[name][lo:hi] for name in names})
            self._arrays, self._start, self._stop = arrays, a, b
        return index - self._start, self._arrays


def part_arrays(spec: StageSpec, start: int, stop: int) -> dict[str, np.ndarray]:
    """The arrays of part [start, stop) of a per-scan stage, assembled or not yet.

    A downstream part may start as soon as its upstream part is done (before the upstream stage
    is assembled): it then reads the part store.
    """
    if spec.is_current():
        local, arrays = PartReader(zarr.open_group(str(spec.path), mode="r")).part(start)
        if local != 0:
            raise AdaptLPSError(f"{spec.path}: no part starts at scan {start}")
        return arrays
    part = part_spec(spec, start, stop)
    if not part.is_current():
        raise AdaptLPSError(f"{part.path}: part not computed yet (run the upstream stage)")
    return {name: arr[...] for name, arr in zarr.open_group(str(part.path), mode="r").arrays()}


def scan_slice(arrays, item: str, index: int) -> slice:
    """The items of scan ``index``: ``arrays`` is a store (global index) or a part's arrays."""
    a = int(arrays[f"{item}_offset"][index])
    return slice(a, a + int(arrays[f"{item}_count"][index]))
