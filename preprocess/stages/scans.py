"""Reading a sequence's scans for the stages: readers, checked scans, dynamic masks, fingerprints.

The stage wrappers read scans only through these functions, so that every read error names the
dataset, sequence and frame, and every stage refuses the same unusable scans (empty, unlabelled
where labels are needed, a non-finite pose). ``fingerprint_files`` keys a sequence's input
files: with the reader's options it is the ``data`` input of every stage's cache key
(``Job.data_key``).
"""

from __future__ import annotations

import hashlib
import os
import queue
import threading
import warnings
from collections.abc import Iterable, Iterator
from functools import lru_cache
from pathlib import Path

import numpy as np

from adaptlps.preprocess.config import DatasetConfig
from adaptlps.shared.errors import DataError
from adaptlps.shared.labels import label_space
from adaptlps.shared.scan import Scan
from adaptlps.shared.store import TMP_MARK


def where(dataset: str, sequence: str, frame: int | None = None) -> str:
    """The location named in error messages: ``dataset/sequence[/frame N]``."""
    return f"{dataset}/{sequence}" + (f"/frame {frame}" if frame is not None else "")


def open_sequence(
    dataset: DatasetConfig,
    sequence: str,
    labels: bool = True,
    require_poses: bool = True,
    rings: bool = True,
):
    """Open a sequence's reader; reader errors are re-raised naming dataset and sequence.

    Args:
        dataset: the dataset's configuration.
        sequence: the sequence name.
        labels: read the label files.
        require_poses: refuse a sequence without pose files.
        rings: the readers' ``rings`` option: False may leave each scan's ring None where
            recovering it costs (SemanticKITTI unfolds the stored point order, 13-25 ms a scan,
            more than reading its files; nuScenes records them; PandaSet gives none). Rings
            only decide the pixels of a scan's own range image (the shard stores and the return
            model); the pose, map, mesh and intensity stages never read them. A dataset whose
            options say ``rings = false`` never gets them.
    """
    from adaptlps.preprocess.datasets import open_reader

    options = {"label_space": dataset.label_space, **dataset.options}
    options.setdefault("require_poses", require_poses)
    options["labels"] = labels
    options["rings"] = bool(rings and options.get("rings", True))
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


def read_ahead(items: Iterable, depth: int = 2) -> Iterator:
    """The items of ``items``, produced by a helper thread up to ``depth`` items ahead.

    Reading a scan (its files, label mapping, masks: numpy and I/O, which release the GIL)
    then overlaps the consumer's work on the previous one. An exception of ``items`` is raised
    here, at the item it failed on; a consumer that stops early stops the thread.
    """
    end = object()
    q: queue.Queue = queue.Queue(maxsize=max(depth, 1))
    stop = threading.Event()

    def put(entry) -> bool:
        while not stop.is_set():
            try:
                q.put(entry, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def produce() -> None:
        try:
            for item in items:
                if not put((item, None)):
                    return
            put((end, None))
        except BaseException as e:  # noqa: BLE001 - re-raised in the consumer
            put((end, e))

    thread = threading.Thread(target=produce, name="read-ahead", daemon=True)
    thread.start()
    try:
        while True:
            item, error = q.get()
            if item is end:
                if error is not None:
                    raise error
                return
            yield item
    finally:
        stop.set()
        thread.join()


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
