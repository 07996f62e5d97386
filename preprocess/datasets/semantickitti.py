"""SemanticKITTI reader (SPEC-datasets.md 2.1).

Layout: ``ROOT/sequences/NN/velodyne/XXXXXX.bin`` (float32 x, y, z, remission),
``labels/XXXXXX.label`` (uint32 = instance << 16 | raw semantic id), ``poses.txt`` (cam0 pose
of each scan relative to scan 0, 3x4 row-major), ``calib.txt`` (``Tr:`` velodyne -> cam0) and
``times.txt`` (seconds). ROOT may also be the ``sequences`` folder itself.

Conversions at the boundary:
- poses: T_world_sensor = Tr^-1 P_i Tr (world = the velodyne frame of scan 0; the formula of
  semantic-kitti-api, confirmed by its maintainer);
- the frame is already the common one (x forward, y left, z up); remission is already [0, 1];
- labels: raw ids -> the label space through labelmaps/semantickitti.yaml; ids 252-259 set the
  moving flag;
- instances: the upper 16 bits are unique per class, so the id is the full 32-bit label with
  the moving classes folded onto their static class (252 moving-car -> 10 car), which keeps an
  object's id when it starts or stops moving. Ids are unique and stable within a sequence but
  not dense (densifying would need every label file of the sequence read first).
- rings: the scans are stored ring by ring from the top beam (SPEC 1.3), so ``ring`` comes from
  scan unfolding (azimuth wraps in the stored order, ``unfold_scan_rows``), as 0 = the lowest
  beam. Only when that finds the HDL-64E's 64 rings with elevations falling ring by ring;
  otherwise (a reordered or cropped file) ``ring`` is None and rows come from the nearest beam.
  On the real sample scans the unfolded rows fill 91.0% / 89.3% of a 64 x 1024 image where
  nearest-beam rows fill 85.4% / 83.9%, and the two agree on only 47% / 39% of the points.

A sequence without poses.txt/calib.txt (like the real sample scans) is read with identity poses
and a warning, unless ``require_poses=True``, which refuses it.
"""

from __future__ import annotations

from pathlib import Path

import numba
import numpy as np

from adaptlps.preprocess.datasets.base import (
    SequenceReader,
    check_count,
    check_points,
    no_poses,
    read_records,
)
from adaptlps.shared.errors import ConfigError, DataError
from adaptlps.shared.estimation import unfold_scan_rows
from adaptlps.shared.labels import label_map
from adaptlps.shared.scan import Scan

SPLITS = {
    "train": ["00", "01", "02", "03", "04", "05", "06", "07", "09", "10"],
    "valid": ["08"],
    "test": [f"{i:02d}" for i in range(11, 22)],
}
SPLITS["val"] = SPLITS["valid"]
FRAME_PERIOD_S = 0.1  # 10 Hz, used when times.txt is absent
BEAMS = 64  # the HDL-64E's


def unfolded_rings(points: np.ndarray, beams: int = BEAMS) -> np.ndarray | None:
    """Ring index (0 = the lowest beam) of a scan in SemanticKITTI's point order, or None.

    Scan unfolding (``unfold_scan_rows``) counts rings from the top beam; the result is kept
    only when it finds exactly ``beams`` rings whose mean elevations fall strictly from ring to
    ring (the stored order is intact), else None (use the nearest beam instead).

    Args:
        points: (N, 3) float32, sensor frame, in file order.
        beams: the sensor's number of beams.

    Returns:
        (N,) int16 ring index, or None.
    """
    if len(points) < beams:
        return None
    top_first = unfold_scan_rows(points)
    if int(top_first[-1]) + 1 != beams:  # the index never falls: the last point has the max
        return None
    counts, sums = _ring_sine_sums(top_first, np.asarray(points), beams)
    if (counts == 0).any():
        return None
    if not (np.diff(sums / counts) < 0).all():
        return None
    return (beams - 1 - top_first).astype(np.int16)


@numba.njit(cache=True, nogil=True)
def _ring_sine_sums(ring, points, beams):
    # Per ring, over returns farther than 1 m: their count and the sum of their sin(elevation)
    # z / r, summed in point order in float64 (what np.bincount with weights does), with r and
    # z / r in the points' own precision as numpy computes them. One pass, no masked copies.
    counts = np.zeros(beams, np.int64)
    sums = np.zeros(beams, np.float64)
    for i in range(len(ring)):
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        r = np.sqrt(x * x + y * y + z * z)
        if r > 1.0:
            k = ring[i]
            counts[k] += 1
            sums[k] += np.float64(z / r)
    return counts, sums


def _sequences_dir(root: Path) -> Path:
    return root / "sequences" if (root / "sequences").is_dir() else root


def _read_matrices(path: Path, lines: list[str]) -> np.ndarray:
    """(K, 4, 4) poses from lines of 12 floats (3x4 row-major)."""
    fields = [line.split() for line in lines]
    if any(len(f) != 12 for f in fields):
        raise DataError(path, "every line must hold 12 numbers (a 3x4 row-major matrix)")
    try:
        # numpy parses the strings (a Python float() per value took 4 ms per 1,000 poses, and
        # every stage's task opens the sequence).
        rows = np.array(fields, np.float64).reshape(len(fields), 12)
    except ValueError as e:
        raise DataError(path, f"not a number ({e})") from None
    T = np.tile(np.eye(4), (len(rows), 1, 1))
    T[:, :3, :4] = rows.reshape(-1, 3, 4)
    if not np.isfinite(T).all():
        raise DataError(path, "NaN or infinite values")
    return T


def read_calib_tr(path: Path) -> np.ndarray:
    """The (4, 4) ``Tr`` (velodyne -> cam0) of a calib.txt; DataError when it has none."""
    for line in path.read_text().splitlines():
        key, _, values = line.partition(":")
        if key.strip() == "Tr":
            return _read_matrices(path, [values])[0]
    raise DataError(path, "no 'Tr:' line (the velodyne -> cam0 transform)")


def read_poses(poses_path: Path, calib_path: Path) -> np.ndarray:
    """(K, 4, 4) sensor-to-world poses Tr^-1 P_i Tr of a sequence."""
    lines = [ln for ln in poses_path.read_text().splitlines() if ln.strip()]
    if not lines:
        raise DataError(poses_path, "empty")
    P = _read_matrices(poses_path, lines)
    Tr = read_calib_tr(calib_path)
    return np.linalg.inv(Tr) @ P @ Tr


def sequence_has_labels(root: Path | str, sequence: str) -> bool:
    """True when every scan of a sequence has its ``labels/XXXXXX.label`` (test: none do)."""
    folder = _sequences_dir(Path(root)) / str(sequence)
    scans = {p.stem for p in (folder / "velodyne").glob("*.bin")}
    labels = {p.stem for p in (folder / "labels").glob("*.label")}
    return bool(scans) and scans <= labels


class SemanticKittiReader(SequenceReader):
    """Scans of one SemanticKITTI sequence, read lazily in order.

    Args:
        root: the dataset root (holding ``sequences/``) or the ``sequences`` folder.
        sequence: e.g. "00".
        label_space: "challenge16" (the common space) or "sem13".
        require_poses: refuse a sequence without poses.txt/calib.txt instead of warning.
        labels: read the .label files when they exist.
        rings: give each scan its rings from the stored point order when it allows it (see
            ``unfolded_rings``); False: always None (nearest-beam rows), and 13-25 ms a scan
            faster.
    """

    sensor = "hdl64"

    def __init__(
        self,
        root: Path | str,
        sequence: str,
        *,
        label_space: str = "challenge16",
        require_poses: bool = False,
        labels: bool = True,
        rings: bool = True,
    ):
        self.root, self.sequence = Path(root), str(sequence)
        self.rings = bool(rings)
        self.dir = _sequences_dir(self.root) / self.sequence
        # Sorted by name (the folder is one): Path comparisons took 50 ms for 4,500 scans.
        self.files = sorted((self.dir / "velodyne").glob("*.bin"), key=lambda p: p.name)
        if not self.files:
            raise DataError(self.dir / "velodyne", "no .bin scans found")
        self.frames = [int(f.stem) for f in self.files]
        self.map = label_map("semantickitti", label_space)
        self.labels = labels
        self.poses = self._poses(require_poses)
        self.times = self._times()
        # Moving flag and "static twin" of each raw id as lookup tables (faster than isin).
        self.thing = self.map.space.thing_mask()
        self.moving_lut = np.zeros(len(self.map.lut), bool)
        self.moving_lut[list(self.map.moving_ids)] = True
        by_name = {name: i for i, name in self.map.raw_names.items()}
        self.static_lut = np.arange(len(self.map.lut), dtype=np.uint32)
        for raw_id in self.map.moving_ids:
            twin = by_name.get(self.map.raw_names[raw_id].removeprefix("moving-"))
            if twin is not None:
                self.static_lut[raw_id] = twin

    def _poses(self, require_poses: bool) -> np.ndarray | None:
        poses_path, calib_path = self.dir / "poses.txt", self.dir / "calib.txt"
        missing = [p.name for p in (poses_path, calib_path) if not p.is_file()]
        if missing:
            self.has_poses = False
            no_poses(self.dir, f"no {' / '.join(missing)}", require_poses)
            return None
        poses = read_poses(poses_path, calib_path)
        if len(poses) <= max(self.frames):
            raise DataError(
                poses_path, f"{len(poses)} poses, but the sequence has scan {max(self.frames)}"
            )
        return poses

    def _times(self) -> np.ndarray:
        path = self.dir / "times.txt"
        if not path.is_file():
            return np.asarray(self.frames, np.float64) * FRAME_PERIOD_S
        try:
            t = np.array(path.read_text().split(), np.float64)
        except ValueError as e:
            raise DataError(path, f"not a number ({e})") from None
        if len(t) <= max(self.frames):
            raise DataError(path, f"{len(t)} times, but the sequence has scan {max(self.frames)}")
        return t

    def __len__(self) -> int:
        return len(self.files)

    def _read(self, index: int) -> Scan:
        path, frame = self.files[index], self.frames[index]
        data = read_records(path, np.float32, 4)
        points = np.ascontiguousarray(data[:, :3])
        check_points(points, path)
        intensity = np.clip(data[:, 3], 0.0, 1.0)
        semantic = instance = moving = None
        label_path = self.dir / "labels" / f"{path.stem}.label"
        if self.labels and label_path.is_file():
            label = read_records(label_path, np.uint32, 1)
            check_count(label, len(points), label_path, path)
            raw = (label & np.uint32(0xFFFF)).astype(np.intp)  # intp: gathers are 3x faster
            semantic = self.map(raw, label_path)
            moving = self.moving_lut[raw]
            # id = upper half (instance) | static twin of the class, on thing points only
            ids = (label & np.uint32(0xFFFF0000)) | self.static_lut[raw]
            keep = (label > np.uint32(0xFFFF)) & self.thing[semantic]
            instance = np.where(keep, ids, np.uint32(0))
        pose = np.eye(4) if self.poses is None else self.poses[frame].copy()
        return Scan(
            points,
            intensity,
            semantic,
            instance,
            moving,
            unfolded_rings(points) if self.rings else None,
            pose,
            float(self.times[frame]),
            frame,
            str(path),
        )

    @classmethod
    def sequences(cls, root: Path | str, split: str | list[str] = "all") -> list[str]:
        """The sequences of a split that exist under ``root``.

        Args:
            root: the dataset root.
            split: "train", "valid" (or "val"), "test", "all", or a list of sequence names.
        """
        folder = _sequences_dir(Path(root))
        if not folder.is_dir():
            raise DataError(folder, "not a folder")
        present = sorted(p.name for p in folder.iterdir() if (p / "velodyne").is_dir())
        if not isinstance(split, str):
            missing = [str(s) for s in split if str(s) not in present]
            if missing:
                raise DataError(folder, f"no sequence(s) {missing}")
            return [str(s) for s in split]
        if split == "all":
            return present
        if split not in SPLITS:
            raise ConfigError(f"unknown SemanticKITTI split {split!r}; known: all, {list(SPLITS)}")
        return [s for s in SPLITS[split] if s in present]
