"""What the stage wrappers share: the job of one (dataset, sequence), readers, chunked outputs.

A ``Job`` names everything a stage wrapper needs (it is small and picklable, so it travels to
process-pool and Dask workers): the dataset entry, the sequence, the stage parameters, the cache
folder, the sequence's fingerprint and scan count (computed once by the runner) and, for the
virtual-scan stages, the target.

Chunked stages (pose, mesh, raycast, intensity) compute scans ``[start, stop)`` into *part*
stores, ``<stage>.parts/<start>-<stop>.zarr``, each cached on its own, so a killed run resumes
at chunk granularity. When all parts exist the stage's group is assembled: per-scan stages move
the parts into it as child groups ``chunks/<start>-<stop>`` (no copy); the pose stage reduces
them (the sequence median needs every scan).
"""

from __future__ import annotations

import hashlib
import os
import warnings
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, replace
from functools import lru_cache
from pathlib import Path

import numpy as np
import zarr

from adaptlps.preprocess.cache import (
    StageOutput,
    StageSpec,
    cached_stage,
    remove_parts,
    stage_key,
)
from adaptlps.preprocess.config import DatasetConfig, StageConfigs
from adaptlps.shared.errors import AdaptLPSError, DataError
from adaptlps.shared.labels import label_space
from adaptlps.shared.scan import Scan
from adaptlps.shared.sensors import SensorModel
from adaptlps.shared.store import TMP_MARK, write_array


def where(dataset: str, sequence: str, frame: int | None = None) -> str:
    """The location named in error messages: ``dataset/sequence[/frame N]``."""
    return f"{dataset}/{sequence}" + (f"/frame {frame}" if frame is not None else "")


@dataclass(frozen=True)
class Target:
    """The sensor that virtual scans are rendered with, and where it sits.

    Attributes:
        dataset: the target dataset's name (used in stage names: ``raycast@<dataset>``).
        sensor: the target sensor; its mounting_height_m, roll_deg, pitch_deg are the ones the
            virtual sensor is mounted with (estimated from the target dataset by default).
        pose_corrected: True: the virtual sensor is placed relative to the source's corrected
            (level, canonical-height) frame; False: it sits exactly at the source sensor's pose.
        canonical_height_m: height of the corrected frame above the road (pose.target_height_m).
        return_keep: the target's return model, keep probability per (row, column bin), rounded
            (``stages.returns``); None: virtual scans stay ideal. It travels with the target
            (a few kB) so that it reaches every worker and enters the raycast key.
    """

    dataset: str
    sensor: SensorModel
    pose_corrected: bool = True
    canonical_height_m: float = 1.75
    return_keep: tuple[tuple[float, ...], ...] | None = None

    @property
    def suffix(self) -> str:
        """Stage-name suffix: ``@nuscenes`` or ``@nuscenes-nopose``."""
        return f"@{self.dataset}" + ("" if self.pose_corrected else "-nopose")

    def T_corrected_virtual(self) -> np.ndarray:
        """(4, 4) pose of the virtual sensor in the source's corrected frame (pose-corrected).

        The corrected frame has the road at z = -canonical_height_m; the virtual sensor sits
        its mounting height above the road with its mounting tilt.
        """
        T = self.sensor.T_level_sensor()
        T[2, 3] -= self.canonical_height_m
        return T

    def parameters(self) -> dict:
        """The target's part of a stage's parameters (all of it changes the virtual scans)."""
        return {
            "dataset": self.dataset,
            "sensor": self.sensor.to_dict(),
            "pose_corrected": self.pose_corrected,
            "canonical_height_m": self.canonical_height_m,
            "return_keep": self.return_keep,
        }


@dataclass(frozen=True)
class Job:
    """One sequence of one dataset, as the stage wrappers see it.

    Attributes:
        dataset: the dataset entry.
        sequence: the sequence name.
        stages: the stage parameters.
        cache_dir: the cache root.
        chunk_scans: scans per chunk of the chunked stages.
        fingerprint: key of the sequence's input files (see ``fingerprint_files``).
        n_scans: the number of scans.
        target: for the virtual-scan stages, the target sensor.
    """

    dataset: DatasetConfig
    sequence: str
    stages: StageConfigs
    cache_dir: Path
    chunk_scans: int
    fingerprint: str
    n_scans: int
    target: Target | None = None

    def path(self, stage: str) -> Path:
        """``cache/<dataset>/<sequence>/<stage>.zarr``."""
        return Path(self.cache_dir) / self.dataset.name / self.sequence / f"{stage}.zarr"

    def where(self, frame: int | None = None) -> str:
        """``dataset/sequence[/frame N]`` for error messages."""
        return where(self.dataset.name, self.sequence, frame)

    def chunks(self) -> list[tuple[int, int]]:
        """The [start, stop) scan ranges of the chunked stages."""
        c = self.chunk_scans
        return [(s, min(s + c, self.n_scans)) for s in range(0, self.n_scans, c)]

    @property
    def data_key(self) -> str:
        """The key of what the reader yields: the files' fingerprint and how they are read.

        Reader options (nuScenes ``sweeps`` and ``version``, PandaSet ``lidar``, ...), the format
        and the label space change the scans as much as the files do; every stage's ``data``
        input is this key, not the bare fingerprint.
        """
        return stage_key(
            "data",
            1,
            {
                "format": self.dataset.format,
                "label_space": self.dataset.label_space,
                "options": dict(self.dataset.options),
            },
            {"files": self.fingerprint},
        )

    def with_target(self, target: Target) -> Job:
        """A copy for the virtual-scan stages of ``target``."""
        return replace(self, target=target)

    def reader(self, labels: bool = True, require_poses: bool = True):
        """Open the sequence; errors name the dataset and sequence.

        Args:
            labels: read the label files.
            require_poses: refuse a sequence without pose files (the map needs poses; pose
                correction and target shards work scan by scan without them).
        """
        return open_sequence(
            self.dataset, self.sequence, labels=labels, require_poses=require_poses
        )

    def require_target(self) -> Target:
        """The target; a clear error when a virtual-scan stage runs without one."""
        if self.target is None:
            raise AdaptLPSError(f"{self.where()}: this stage needs a target sensor")
        return self.target


def open_sequence(dataset: DatasetConfig, sequence: str, labels: bool = True, require_poses=True):
    """Open a sequence's reader; reader errors are re-raised naming dataset and sequence."""
    from adaptlps.preprocess.datasets import open_reader

    options = {"label_space": dataset.label_space, **dataset.options}
    options.setdefault("require_poses", require_poses)
    options["labels"] = labels
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return open_reader(dataset.format, dataset.root, sequence, **options)
    except DataError as e:
        raise DataError(where(dataset.name, sequence), str(e)) from None


def read_scan(reader, index: int, dataset: str, sequence: str, labels: bool = True) -> Scan:
    """Read scan ``index`` and check it is usable.

    Raises:
        DataError: naming dataset, sequence and frame: a read error, an empty scan, missing
            labels (when ``labels``) or a non-finite pose.
    """
    try:
        scan = reader[index]
    except DataError as e:
        raise DataError(where(dataset, sequence, index), str(e)) from None
    loc = where(dataset, sequence, scan.frame)
    if len(scan) == 0:
        raise DataError(loc, "empty scan (0 points)")
    if labels and scan.semantic is None:
        raise DataError(
            loc, "scan has no labels; the virtual-scan pipeline needs labelled source scans"
        )
    if not np.isfinite(scan.T_world_sensor).all():
        raise DataError(loc, "pose is not finite")
    return scan


def iter_scans(
    reader, start: int, stop: int, dataset: str, sequence: str, labels: bool = True
) -> Iterator[tuple[int, Scan]]:
    """``(index, scan)`` for scans ``[start, stop)``, checked by ``read_scan``."""
    for i in range(start, stop):
        yield i, read_scan(reader, i, dataset, sequence, labels)


def dynamic_mask(scan: Scan, mode: str, space_name: str) -> np.ndarray:
    """(N,) bool: points of dynamic objects (meshed per scan, kept out of the static map).

    Args:
        scan: a labelled scan.
        mode: "moving" (the moving flag; scans without one: every thing instance) or "things".
        space_name: the scan's label space.

    Raises:
        DataError: the scan has semantic labels but no instance ids (nuScenes lidarseg without
            the panoptic expansion and without sample_annotation boxes): the map and the meshes
            are built per instance.
    """
    if scan.instance is None:
        raise DataError(
            scan.source or f"frame {scan.frame}",
            "semantic labels without instance ids; the static map and the dynamic meshes need "
            "instances (nuScenes: add the panoptic expansion, panoptic/<version>/ and "
            "panoptic.json, or the sample_annotation/instance tables to derive them from boxes)",
        )
    things = label_space(space_name).thing_mask()[scan.semantic] & (scan.instance > 0)
    if mode == "things" or scan.moving is None:
        return things
    return np.asarray(scan.moving, bool)


# --- fingerprints --------------------------------------------------------------------------------


def fingerprint_files(root: str, sequence: str, files: Iterable[str | Path] | None = None) -> str:
    """A key of a sequence's input files: sha256 over (path, size, mtime) of each file.

    Args:
        root: the dataset root (its resolved path is part of the key; the files' paths are
            hashed relative to it).
        sequence: the sequence name.
        files: exactly the files the sequence is read from (``reader.input_files()``); only
            these are stat-ed, so files added elsewhere under the root leave the key alone. A
            listed file that is missing is hashed as missing (the reader reports it when read).
            None: every file under the sequence's folder (``root/sequences/SEQ`` or
            ``root/SEQ``), else under the whole root, as the readers' default
            ``input_files`` lists them.
    """
    if files is None:
        files = _walk_files(root, sequence)
    base = Path(root)
    h = hashlib.sha256()
    h.update(str(base.resolve()).encode())
    h.update(sequence.encode())
    for p in sorted({os.fspath(f) for f in files}):
        try:
            st = os.stat(p)
            stamp = f"{st.st_size}\0{st.st_mtime_ns}"
        except FileNotFoundError:
            stamp = "missing"
        h.update(f"{os.path.relpath(p, base)}\0{stamp}\n".encode())
    return h.hexdigest()


@lru_cache(maxsize=64)
def _walk_files(root: str, sequence: str) -> tuple[str, ...]:
    base = Path(root)
    for candidate in (base / "sequences" / sequence, base / sequence):
        if candidate.is_dir():
            base = candidate
            break
    out = []
    for dirpath, dirnames, filenames in os.walk(base):
        dirnames[:] = sorted(d for d in dirnames if not d.endswith(".zarr") and TMP_MARK not in d)
        out += [os.path.join(dirpath, name) for name in sorted(filenames)]
    return tuple(out)


# --- chunked stages ------------------------------------------------------------------------------


def parts_dir(path: Path) -> Path:
    """The folder of a stage's part stores (beside its group)."""
    return path.with_name(path.name.removesuffix(".zarr") + ".parts")


def part_spec(spec: StageSpec, start: int, stop: int) -> StageSpec:
    """The spec of the part store of scans [start, stop) of a chunked stage."""
    return StageSpec(
        parts_dir(spec.path) / f"{start:06d}-{stop:06d}.zarr",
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


def chunk_name(start: int, stop: int) -> str:
    """The child-group name of a chunk inside an assembled stage group."""
    return f"{start:06d}-{stop:06d}"


def assemble_by_move(
    spec: StageSpec,
    chunks: list[tuple[int, int]],
    compute_part,
    stats: Callable[[list[dict]], dict] | None = None,
) -> StageOutput:
    """The stage group of a per-scan stage: its part stores moved in as ``chunks/<range>``.

    Missing parts are computed here first (serially), so calling this alone runs the stage.

    Args:
        spec: the stage's spec.
        chunks: the [start, stop) ranges.
        compute_part: ``compute_part(start, stop) -> compute(group)`` for ``run_part``.
        stats: folds the parts' statistics into the stage's.
    """

    def compute(group: zarr.Group):
        part_stats = []
        tmp = Path(group.store.root)
        chunks_folder = tmp / "chunks"
        zarr.open_group(str(chunks_folder), mode="w")
        for start, stop in chunks:
            out = run_part(spec, start, stop, compute_part(start, stop))
            part_stats.append(out.attrs.get("stats", {}))
            os.replace(part_spec(spec, start, stop).path, chunks_folder / chunk_name(start, stop))
        write_array(group, "chunk_start", np.array([c[0] for c in chunks], np.int64), ("chunk",))
        write_array(group, "chunk_stop", np.array([c[1] for c in chunks], np.int64), ("chunk",))
        return stats(part_stats) if stats else None

    if spec.is_current():
        return cached_stage(spec, compute)
    out = cached_stage(spec, compute)
    remove_parts(parts_dir(spec.path))
    return out


def chunk_groups(group: zarr.Group) -> list[tuple[int, int, zarr.Group]]:
    """The (start, stop, child group) of an assembled per-scan stage group."""
    starts, stops = group["chunk_start"][:], group["chunk_stop"][:]
    return [
        (int(a), int(b), group[f"chunks/{chunk_name(int(a), int(b))}"])
        for a, b in zip(starts, stops, strict=True)
    ]


def chunk_of(group: zarr.Group, index: int) -> tuple[int, zarr.Group]:
    """(start, child group) of the chunk holding scan ``index``."""
    starts, stops = group["chunk_start"][:], group["chunk_stop"][:]
    k = int(np.searchsorted(stops, index, side="right"))
    if k >= len(starts) or not starts[k] <= index < stops[k]:
        raise IndexError(f"scan {index} is in no chunk of {group.store}")
    return int(starts[k]), group[f"chunks/{chunk_name(int(starts[k]), int(stops[k]))}"]


def stage_chunk(spec: StageSpec, start: int, stop: int) -> dict[str, np.ndarray]:
    """The arrays of chunk [start, stop) of a per-scan stage, assembled or not yet.

    A downstream chunk may start as soon as its upstream chunk is done (before the upstream
    stage is assembled): it then reads the part store.
    """
    if spec.is_current():
        child = zarr.open_group(str(spec.path), mode="r")[f"chunks/{chunk_name(start, stop)}"]
    else:
        part = part_spec(spec, start, stop)
        if not part.is_current():
            raise AdaptLPSError(f"{part.path}: chunk not computed yet (run the upstream stage)")
        child = zarr.open_group(str(part.path), mode="r")
    return {name: arr[...] for name, arr in child.arrays()}


class ChunkReader:
    """Reads an assembled per-scan stage group a whole chunk at a time.

    A zarr read costs a round trip through zarr's event-loop thread; reading each array of a
    chunk once (instead of once per scan) takes that out of the per-scan cost.
    """

    def __init__(self, group: zarr.Group):
        self.group = group
        self.starts = group["chunk_start"][:]
        self.stops = group["chunk_stop"][:]
        self._start = self._stop = -1
        self._arrays: dict[str, np.ndarray] = {}

    def chunk(self, index: int) -> tuple[int, dict[str, np.ndarray]]:
        """(local index of scan ``index`` in its chunk, that chunk's arrays)."""
        if not self._start <= index < self._stop:
            k = int(np.searchsorted(self.stops, index, side="right"))
            if k >= len(self.starts) or not self.starts[k] <= index < self.stops[k]:
                raise IndexError(f"scan {index} is in no chunk of {self.group.store}")
            a, b = int(self.starts[k]), int(self.stops[k])
            child = self.group[f"chunks/{chunk_name(a, b)}"]
            self._arrays = {name: arr[...] for name, arr in child.arrays()}
            self._start, self._stop = a, b
        return index - self._start, self._arrays


def ragged(
    values: list[np.ndarray], dtype, width: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Concatenate per-scan arrays and their offsets (scan i owns offset[i]:offset[i+1])."""
    shape = (0,) if width is None else (0, width)
    counts = [len(v) for v in values]
    offset = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    data = (
        np.concatenate([np.asarray(v, dtype) for v in values]) if values else np.zeros(shape, dtype)
    )
    if data.size == 0:
        data = np.zeros(shape, dtype)
    return data, offset
