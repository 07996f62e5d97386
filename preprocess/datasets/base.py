"""Helpers shared by the dataset readers: checked binary reads, streamed JSON, label finishing."""

from __future__ import annotations

import json
import os
import re
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import ClassVar

import numpy as np

from adaptlps.shared.errors import DataError
from adaptlps.shared.labels import LabelSpace
from adaptlps.shared.scan import Scan
from adaptlps.shared.store import TMP_MARK


class SequenceReader:
    """Base of the readers: ``len()``, lazy ``reader[i]`` and in-order iteration.

    Subclasses set ``self.root``, ``self.sequence`` and implement ``__len__`` and ``_read(i)``.
    """

    root: Path
    sequence: str
    has_poses: bool = True
    planar_poses: ClassVar[bool] = False

    def __len__(self) -> int:  # pragma: no cover - every subclass overrides
        raise NotImplementedError

    def _read(self, index: int) -> Scan:  # pragma: no cover
        raise NotImplementedError

    def input_files(self) -> list[Path]:
        """The files the sequence is read from (its cache key is computed over them).

        This default: every file under the sequence's own folder (``root/sequences/SEQ`` or
        ``root/SEQ``), skipping zarr stores (ground truth, caches) and temporary folders.
        Readers whose sequences share folders (nuScenes) list their files exactly.
        """
        for base in (self.root / "sequences" / self.sequence, self.root / self.sequence):
            if base.is_dir():
                break
        else:
            base = self.root
        files = []
        for dirpath, dirnames, filenames in os.walk(base):
            dirnames[:] = sorted(
                d for d in dirnames if not d.endswith(".zarr") and TMP_MARK not in d
            )
            files += [Path(dirpath) / name for name in sorted(filenames)]
        return files

    def __getitem__(self, index: int) -> Scan:
        """The scan at ``index`` (negative indices count from the end), read from disk now."""
        n = len(self)
        if not isinstance(index, int | np.integer):
            raise TypeError(f"scan index must be an integer, not {type(index).__name__}")
        if index < 0:
            index += n
        if not 0 <= index < n:
            raise IndexError(f"{self.sequence}: scan {index} out of range (0..{n - 1})")
        return self._read(int(index))

    def __iter__(self) -> Iterator[Scan]:
        for i in range(len(self)):
            yield self._read(i)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({str(self.root)!r}, {self.sequence!r}, scans={len(self)})"


def no_poses(where: object, what: str, require_poses: bool) -> None:
    """Refuse (``require_poses``) or warn that a sequence is read with identity poses."""
    if require_poses:
        raise DataError(where, f"{what}; this use needs sensor poses")
    warnings.warn(
        f"{where}: {what}; reading scan by scan with IDENTITY poses (nothing that needs poses "
        "can use this sequence)",
        stacklevel=3,
    )


def read_records(path: Path, dtype: np.dtype | type, width: int) -> np.ndarray:
    """Read a flat binary file of fixed-size records.

    Args:
        path: the file.
        dtype: the element type.
        width: elements per record.

    Returns:
        (N, width) array, or (N,) when ``width`` is 1.

    Raises:
        DataError: missing file, or a size that is not a whole number of records.
    """
    dtype = np.dtype(dtype)
    record = dtype.itemsize * width
    try:
        size = path.stat().st_size
    except FileNotFoundError:
        raise DataError(path, "file not found") from None
    if size % record:
        raise DataError(
            path,
            f"truncated: {size} bytes is not a multiple of the {record}-byte record "
            f"({width} x {dtype.name})",
        )
    data = np.fromfile(path, dtype=dtype)
    return data if width == 1 else data.reshape(-1, width)


def check_points(points: np.ndarray, path: object) -> None:
    """Raise DataError when any coordinate is NaN or infinite."""
    # One float64 sum is NaN/inf exactly when some element is (float64 cannot overflow on
    # float32 inputs), and it is ~10x cheaper than isfinite(points).all(axis=1).
    if np.isfinite(np.sum(points, dtype=np.float64)):
        return
    finite = np.isfinite(points).all(axis=1)
    if not finite.all():
        first = int(np.flatnonzero(~finite)[0])
        bad = int((~finite).sum())
        raise DataError(path, f"{bad} point(s) with NaN or infinite coordinates (first: {first})")


def check_count(labels: np.ndarray, n_points: int, path: object, points_path: object) -> None:
    """Raise DataError when a label file does not hold one value per point."""
    if len(labels) != n_points:
        raise DataError(
            path, f"{len(labels)} labels for {n_points} points (in {Path(str(points_path)).name})"
        )


def things_only(instance: np.ndarray, semantic: np.ndarray, space: LabelSpace) -> np.ndarray:
    """Zero the instance ids of points whose class is not a thing of the label space."""
    return np.where(space.thing_mask()[semantic], instance, 0).astype(np.uint32)


def load_json(path: Path) -> object:
    """A whole JSON file; DataError naming the file when it is missing or not valid JSON."""
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except FileNotFoundError:
        raise DataError(path, "file not found") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DataError(path, f"not valid JSON ({e})") from None


_SPACE = re.compile(r"\s*")
_SEP = re.compile(r"\s*,\s*")


def iter_json_array(path: Path, chunk_chars: int = 1 << 22) -> Iterator[dict]:
    """Stream the elements of a JSON file holding one top-level array, one at a time.

    nuScenes' sample_data.json and ego_pose.json hold millions of rows (~1 GB for
    v1.0-trainval); ``json.load`` would hold the whole text and every row as a dict. This parses
    a chunk at a time with ``JSONDecoder.raw_decode``, so memory stays at one chunk plus the rows
    the caller keeps.

    Raises:
        DataError: missing file, or text that is not a JSON array.
    """
    raw_decode = json.JSONDecoder().raw_decode
    try:
        f = open(path, encoding="utf-8")  # noqa: SIM115 - closed in the finally below
    except FileNotFoundError:
        raise DataError(path, "file not found") from None
    # state: "start" expects '[', "first" a value or ']', "value" a value, "sep" ',' or ']'.
    buf, eof, pos, offset, state = "", False, 0, 0, "start"
    try:
        while True:
            pos = _SPACE.match(buf, pos).end()
            if pos >= len(buf) or (state in ("first", "value") and not eof and len(buf) - pos < 2):
                if eof:
                    if pos >= len(buf):
                        raise DataError(path, f"not valid JSON: unexpected end at {offset + pos}")
                else:
                    more = f.read(chunk_chars)
                    offset, buf, pos, eof = offset + pos, buf[pos:] + more, 0, not more
                    continue
            ch = buf[pos]
            if state == "start":
                if ch != "[":
                    raise DataError(path, "not valid JSON: expected a top-level array")
                pos, state = pos + 1, "first"
            elif state == "sep" or (state == "first" and ch == "]"):
                if ch == "]":
                    if buf[pos + 1 :].strip() or f.read(1 << 16).strip():
                        raise DataError(path, "not valid JSON: text after the closing ']'")
                    return
                if ch != ",":
                    raise DataError(path, f"not valid JSON: expected ',' or ']' at {offset + pos}")
                pos, state = pos + 1, "value"
            else:
                try:
                    obj, end = raw_decode(buf, pos)
                    complete = end < len(buf) or eof
                except json.JSONDecodeError as e:
                    if eof:
                        raise DataError(
                            path, f"not valid JSON: {e.msg} at {offset + e.pos}"
                        ) from None
                    complete = False
                if not complete:
                    # The element may go on in the next chunk: read more and decode again.
                    more = f.read(chunk_chars)
                    offset, buf, pos, eof = offset + pos, buf[pos:] + more, 0, not more
                    continue
                yield obj
                pos, state = end, "sep"
                # Fast path for the common case: ', {...}' rows wholly inside the buffer.
                n = len(buf)
                while True:
                    m = _SEP.match(buf, pos)
                    if m is None:
                        break
                    try:
                        obj, end = raw_decode(buf, m.end())
                    except json.JSONDecodeError:
                        break
                    if end >= n and not eof:
                        break
                    yield obj
                    pos = end
    except UnicodeDecodeError as e:
        raise DataError(path, f"not valid UTF-8 JSON ({e})") from None
    finally:
        f.close()
