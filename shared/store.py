"""Zarr stores: atomic writes, provenance, named dimensions, and the shard schema.

Every store adaptlps writes is a zarr v3 group that is built under a temporary name next to its
final path and renamed into place only when it is whole; its ``complete`` attribute is written
last. A killed run therefore leaves at most a ``*.tmp-*`` folder, never a store that looks
finished. Arrays carry ``dimension_names`` and metadata is consolidated, so
``xarray.open_zarr(path)`` opens any store without importing adaptlps.

The shard schema (DESIGN.md section 5), the contract between preprocess and train::

    range_image     float32 [scan, channel, row, col]  channel = range, x, y, z, intensity
    mask            bool    [scan, row, col]            True where a point landed
    semantic        uint8   [scan, row, col]            common label space, 0 = ignore
    instance        uint32  [scan, row, col]            0 = no instance
    frame           int32   [scan]                      frame index inside its sequence
    sequence        int32   [scan]                      index into attrs["sequences"]
    # optional, for evaluation on every point (target stores):
    point_offset    int64   [scan_edge]                 scan i owns points offset[i]:offset[i+1]
    point_row, point_col  int16 [point]                 the pixel of each original point
    point_range     float32 [point]
    point_semantic  uint8   [point]
    point_instance  uint32  [point]

    attrs: schema, role (virtual | target | source), split, dataset, source_dataset,
    target_dataset, sensor (all SensorModel fields), label_space, pose_corrected,
    labels_for_evaluation_only, sequences, parameters, provenance, complete (last).
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import shutil
import subprocess
import uuid
import warnings
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from functools import cache
from importlib import metadata
from pathlib import Path

import numpy as np
import zarr
from zarr.codecs import BloscCodec, ZstdCodec

from adaptlps.shared.errors import DataError
from adaptlps.shared.jsonio import to_jsonable

SHARD_SCHEMA = "adaptlps.shards/1"
CHANNELS = ("range", "x", "y", "z", "intensity")
ROLES = ("virtual", "target", "source")
TMP_MARK = ".tmp-"
COMPRESSION_LEVEL = 1  # zstd


def compressors_for(dtype) -> list:
    """The codec of an array of ``dtype``: byte-shuffled lz4 for floats, zstd level 1 else.

    On a shard scan's range image the codec alone encodes in 0.4-0.5x zstd level 1's CPU and
    decodes in 0.25-0.35x, at the same or a better ratio; through zarr, whose own cost is about
    5 ms a scan, a store writes and reads 0-35% faster and is 0.5-7% smaller. Labels and masks
    compress 2-5x better with zstd. Measured in ``benchmarks/bench_store.py``.
    """
    if np.issubdtype(np.dtype(dtype), np.floating):
        return [BloscCodec(cname="lz4", clevel=5, shuffle="shuffle")]
    return [ZstdCodec(level=COMPRESSION_LEVEL)]


# --- provenance ----------------------------------------------------------------------------------


@cache
def git_sha() -> str:
    """The commit of the adaptlps checkout, or "unknown" outside a git checkout."""
    here = Path(__file__).resolve().parent
    try:
        out = subprocess.run(
            ["git", "-C", str(here), "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=5,
            check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return out.stdout.strip() or "unknown"


def provenance() -> dict:
    """Attributes that say what wrote a store: git sha, package versions, creation time."""
    versions = {}
    for name in ("adaptlps", "numpy", "zarr", "numba", "embreex", "torch"):
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            pass
    return {
        "git_sha": git_sha(),
        "versions": versions,
        "created": _created(),
    }


def _created() -> str:
    # SOURCE_DATE_EPOCH (reproducible-builds convention) pins the time, so that a seeded run
    # writes byte-identical stores.
    epoch = os.environ.get("SOURCE_DATE_EPOCH")
    when = _dt.datetime.fromtimestamp(int(epoch), _dt.UTC) if epoch else _dt.datetime.now(_dt.UTC)
    return when.isoformat(timespec="seconds")


# --- atomic stores -------------------------------------------------------------------------------


def read_attrs(path: str | os.PathLike) -> dict | None:
    """The attributes of the zarr v3 group at ``path``, or None where there is no readable one.

    Read straight from its ``zarr.json`` (a JSON file): 30x cheaper than opening the group, and
    the cache asks this of every stage and part before it does anything.
    """
    try:
        meta = json.loads((Path(path) / "zarr.json").read_bytes())
    except (OSError, ValueError):
        return None
    if not isinstance(meta, dict) or meta.get("node_type") != "group":
        return None
    attrs = meta.get("attributes", {})
    return attrs if isinstance(attrs, dict) else None


def is_complete(path: str | os.PathLike) -> bool:
    """True when ``path`` is a zarr group whose ``complete`` attribute is true."""
    attrs = read_attrs(path)
    return bool(attrs and attrs.get("complete", False))


def open_store(path: str | os.PathLike) -> zarr.Group:
    """Open a finished store read-only.

    Raises:
        DataError: the path holds no store, or one that was never completed.
    """
    path = Path(path)
    if not (path / "zarr.json").is_file():
        raise DataError(path, "no zarr store here")
    if not is_complete(path):
        raise DataError(path, "store is incomplete (no complete attribute): rerun the stage")
    return zarr.open_group(str(path), mode="r")


def remove_stale_temporaries(path: str | os.PathLike) -> None:
    """Delete temporaries that killed runs left beside ``path``."""
    path = Path(path)
    if path.parent.is_dir():
        for stale in path.parent.glob(f"{path.name}{TMP_MARK}*"):
            shutil.rmtree(stale, ignore_errors=True)


@contextmanager
def atomic_store(path: str | os.PathLike, attrs: dict | None = None) -> Iterator[zarr.Group]:
    """Build a zarr group under a temporary name and move it to ``path`` when whole.

    Inside the block, write arrays into the yielded group. On normal exit the attributes
    ``attrs`` and ``provenance`` are set, metadata is consolidated, ``complete: true`` is written
    last and the folder renamed onto ``path`` (replacing an older store). On an exception the
    temporary is deleted and ``path`` is left as it was.

    Args:
        path: final location of the store (a folder, usually ``*.zarr``).
        attrs: JSON-able attributes to store.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path)
    tmp = path.with_name(f"{path.name}{TMP_MARK}{os.getpid()}-{uuid.uuid4().hex[:8]}")
    group = zarr.open_group(str(tmp), mode="w")
    try:
        yield group
        group.attrs.update(to_jsonable({**(attrs or {}), "provenance": provenance()}))
        group.attrs["complete"] = True
        consolidate(tmp)
        _replace_dir(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def consolidate(path: str | os.PathLike) -> None:
    """Consolidate a group's metadata (xarray and notebooks open it with one read)."""
    with warnings.catch_warnings():
        # zarr warns that consolidated metadata is not yet part of the v3 spec; xarray uses it.
        warnings.simplefilter("ignore", UserWarning)
        zarr.consolidate_metadata(str(path))


def _replace_dir(src: Path, dst: Path) -> None:
    # A directory cannot be os.replace'd onto a non-empty one: move the old store aside first, so
    # that at every instant `dst` is either the old whole store or the new whole store.
    if dst.exists():
        trash = dst.with_name(f"{dst.name}{TMP_MARK}old-{uuid.uuid4().hex[:8]}")
        os.replace(dst, trash)
        os.replace(src, dst)
        shutil.rmtree(trash, ignore_errors=True)
    else:
        os.replace(src, dst)


def create_array(
    group: zarr.Group,
    name: str,
    shape: Sequence[int],
    dtype,
    dims: Sequence[str],
    chunks: Sequence[int] | None = None,
    fill_value=0,
) -> zarr.Array:
    """Create a compressed array with named dimensions (``compressors_for`` its dtype).

    zstd at level 1 gives the same size as zarr's default level (3) on range images (448
    against 443 KB per 32x1024 scan) at 70% of its write time; floats take shuffled lz4
    (benchmarks/bench_store.py).
    """
    if len(dims) != len(shape):
        raise ValueError(f"{name}: {len(dims)} dimension names for a {len(shape)}-d array")
    chunks = tuple(chunks) if chunks is not None else tuple(max(1, s) for s in shape)
    chunks = tuple(max(1, min(c, s) if s > 0 else c) for c, s in zip(chunks, shape, strict=True))
    return group.create_array(
        name,
        shape=tuple(shape),
        chunks=chunks,
        dtype=dtype,
        dimension_names=list(dims),
        fill_value=fill_value,
        compressors=compressors_for(dtype),
    )


def write_array(
    group: zarr.Group,
    name: str,
    data: np.ndarray,
    dims: Sequence[str],
    chunks: Sequence[int] | None = None,
) -> zarr.Array:
    """Create an array of ``data``'s shape and dtype, with named dimensions, and fill it."""
    data = np.asarray(data)
    array = create_array(group, name, data.shape, data.dtype, dims, chunks)
    if data.size:
        array[...] = data
    return array


# --- shard stores --------------------------------------------------------------------------------


class ShardWriter:
    """Writes range images into a shard group, scan by scan.

    Scans are gathered in memory a block at a time (whole chunks, about ``BLOCK_SCANS`` scans)
    and each block goes to zarr in one write per array: zarr costs about 1.5 ms per call beyond
    the compression, four calls per scan when written one by one.

    Args:
        group: an (empty) group, usually the one ``atomic_store`` yields.
        n_scans: number of scans the store will hold.
        height, width: image size.
        scans_per_chunk: scans per zarr chunk.
        with_points: also store per-point pixels and labels (for evaluation on all points).
    """

    BLOCK_SCANS = 16

    def __init__(
        self,
        group: zarr.Group,
        n_scans: int,
        height: int,
        width: int,
        scans_per_chunk: int = 1,
        with_points: bool = False,
    ):
        c = scans_per_chunk
        self.group = group
        dims3 = ("scan", "row", "col")
        self.range_image = create_array(
            group,
            "range_image",
            (n_scans, len(CHANNELS), height, width),
            np.float32,
            ("scan", "channel", "row", "col"),
            (c, len(CHANNELS), height, width),
        )
        self.mask = create_array(
            group, "mask", (n_scans, height, width), bool, dims3, (c, height, width), False
        )
        self.semantic = create_array(
            group, "semantic", (n_scans, height, width), np.uint8, dims3, (c, height, width)
        )
        self.instance = create_array(
            group, "instance", (n_scans, height, width), np.uint32, dims3, (c, height, width)
        )
        self.frame = create_array(
            group, "frame", (n_scans,), np.int32, ("scan",), (max(n_scans, 1),)
        )
        self.sequence = create_array(
            group, "sequence", (n_scans,), np.int32, ("scan",), (max(n_scans, 1),)
        )
        self.with_points = with_points
        self._points: list[tuple[np.ndarray, ...]] = []
        self._written = np.zeros(n_scans, dtype=bool)
        # frame and sequence are one chunk each: kept here and written once by close(), since a
        # write per scan would read, decompress and rewrite the whole chunk every time.
        self._frame = np.zeros(n_scans, np.int32)
        self._sequence = np.zeros(n_scans, np.int32)
        # The block buffer: whole chunks, so that no chunk is written twice.
        self._block = max(1, -(-self.BLOCK_SCANS // c)) * c
        self._arrays = (self.range_image, self.mask, self.semantic, self.instance)
        self._buffers = tuple(np.zeros((self._block, *a.shape[1:]), a.dtype) for a in self._arrays)
        self._block_start = 0
        self._in_block = np.zeros(self._block, bool)

    def write(
        self,
        i: int,
        image: np.ndarray,
        mask: np.ndarray,
        semantic: np.ndarray | None,
        instance: np.ndarray | None,
        frame: int,
        sequence: int = 0,
        points: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None,
    ) -> None:
        """Write scan ``i``.

        Args:
            i: scan index in the store (write them in order when ``with_points``; otherwise any
                order works, in order is fastest).
            image: (5, H, W) float32; mask: (H, W) bool; semantic (H, W) uint8 and
                instance (H, W) uint32, or None (written as zeros).
            frame, sequence: frame index and index into attrs["sequences"].
            points: (row, col, range, semantic, instance) per original point.
        """
        if not 0 <= i < len(self._written):
            raise IndexError(f"scan {i} outside a store of {len(self._written)} scans")
        if self.with_points:
            if points is None:
                raise ValueError("this shard store keeps per-point data: pass points=")
            if i != len(self._points):
                raise ValueError("with points, scans must be written in order")
            self._points.append(points)
        start = i - i % self._block
        if start != self._block_start:
            self._flush()
            self._block_start = start
        k = i - start
        for buffer, value in zip(self._buffers, (image, mask, semantic, instance), strict=True):
            buffer[k] = 0 if value is None else value
        self._in_block[k] = True
        self._frame[i] = frame
        self._sequence[i] = sequence
        self._written[i] = True

    def _flush(self) -> None:
        """Write the buffered scans of the current block, a run of consecutive scans at a time."""
        held = self._in_block
        if not held.any():
            return
        edges = np.flatnonzero(np.diff(np.r_[0, held.astype(np.int8), 0]))
        for a, b in zip(edges[::2], edges[1::2], strict=True):
            s0 = self._block_start
            for array, buffer in zip(self._arrays, self._buffers, strict=True):
                array[s0 + a : s0 + b] = buffer[a:b]
        held[:] = False

    def close(self) -> None:
        """Write what is buffered; check every scan was written; store the per-point arrays."""
        self._flush()
        if not self._written.all():
            missing = np.flatnonzero(~self._written)[:5].tolist()
            raise RuntimeError(f"shard store closed with unwritten scans {missing}")
        if len(self._frame):
            self.frame[:] = self._frame
            self.sequence[:] = self._sequence
        if not self.with_points:
            return
        counts = [len(p[0]) for p in self._points]
        offset = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        write_array(self.group, "point_offset", offset, ("scan_edge",))
        names = ("point_row", "point_col", "point_range", "point_semantic", "point_instance")
        dtypes = (np.int16, np.int16, np.float32, np.uint8, np.uint32)
        for k, (name, dtype) in enumerate(zip(names, dtypes, strict=True)):
            values = (
                np.concatenate([np.asarray(p[k], dtype) for p in self._points])
                if self._points
                else np.zeros(0, dtype)
            )
            write_array(self.group, name, values, ("point",), (1 << 20,))


def shard_attrs(
    *,
    role: str,
    split: str,
    sensor: dict,
    dataset: str,
    source_dataset: str,
    target_dataset: str,
    label_space: str = "challenge16",
    pose_corrected: bool = True,
    sequences: Sequence[str] = (),
    parameters: dict | None = None,
) -> dict:
    """The attributes of a shard store (see the module docstring)."""
    if role not in ROLES:
        raise ValueError(f"role must be one of {ROLES}, got {role!r}")
    return {
        "schema": SHARD_SCHEMA,
        "role": role,
        "split": split,
        "dataset": dataset,
        "source_dataset": source_dataset,
        "target_dataset": target_dataset,
        "sensor": sensor,
        "label_space": label_space,
        "pose_corrected": bool(pose_corrected),
        "labels_for_evaluation_only": role == "target",
        "sequences": list(sequences),
        "parameters": parameters or {},
        "channels": list(CHANNELS),
    }


REQUIRED_SHARD_ATTRS = ("schema", "role", "split", "sensor", "label_space", "dataset")
REQUIRED_SHARD_ARRAYS = ("range_image", "mask", "semantic", "instance")


@dataclass(frozen=True)
class ShardInfo:
    """A shard store found on disk: its path, attributes and scan count."""

    path: Path
    attrs: dict
    n_scans: int

    @property
    def role(self) -> str:
        """virtual, target or source."""
        return self.attrs["role"]

    @property
    def split(self) -> str:
        """The split name (train, val, ...)."""
        return self.attrs["split"]


def open_shards(path: str | os.PathLike) -> tuple[zarr.Group, ShardInfo]:
    """Open a shard store and check it follows the schema.

    Raises:
        DataError: not a store, incomplete, missing attributes or arrays, or empty.
    """
    group = open_store(path)
    attrs = dict(group.attrs)
    missing = [k for k in REQUIRED_SHARD_ATTRS if k not in attrs]
    if missing:
        raise DataError(path, f"not a shard store: attrs {missing} missing")
    if attrs["schema"] != SHARD_SCHEMA:
        raise DataError(path, f"shard schema {attrs['schema']!r}, expected {SHARD_SCHEMA!r}")
    arrays = [k for k in REQUIRED_SHARD_ARRAYS if k not in group]
    if arrays:
        raise DataError(path, f"shard store lacks arrays {arrays}")
    n = group["range_image"].shape[0]
    if n == 0:
        raise DataError(path, "shard store holds no scans")
    return group, ShardInfo(Path(path), attrs, n)


def find_shards(directory: str | os.PathLike) -> list[ShardInfo]:
    """Every complete shard store directly under ``directory`` (or nested one level), sorted."""
    directory = Path(directory)
    if not directory.is_dir():
        raise DataError(directory, "shards directory does not exist")
    found = []
    for path in sorted(directory.glob("*.zarr")) + sorted(directory.glob("*/*.zarr")):
        if TMP_MARK in path.name or not is_complete(path):
            continue
        group = zarr.open_group(str(path), mode="r")
        if group.attrs.get("schema") != SHARD_SCHEMA:
            continue
        _, info = open_shards(path)
        found.append(info)
    return found
