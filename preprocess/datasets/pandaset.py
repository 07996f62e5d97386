"""PandaSet reader (SPEC-datasets.md 2.3). Needs pandas (imported lazily, through safe_pickle).

Layout of a sequence ``ROOT/NNN/``: ``lidar/NN.pkl.gz`` (DataFrame x, y, z in the WORLD frame,
i 0-255, t, d: 0 = Pandar64, 1 = PandarGT), ``lidar/poses.json`` (per frame ``position`` and
``heading`` w, x, y, z: the lidar pose in world), ``lidar/timestamps.json``,
``annotations/semseg/NN.pkl.gz`` (column ``class``, same index as the lidar frame) and
``annotations/cuboids/NN.pkl.gz``. Every pickle goes through adaptlps.preprocess.safe_pickle.

Conversions at the boundary:
- frame: points to the lidar frame p_s = R^T (p_w - t) (x right, y forward, z up), then to
  the common frame (x forward, y left) by ``T_COMMON_RIGHTFWD``; T_world_sensor = T_world_lidar
  @ T_COMMON_RIGHTFWD^-1. Without poses.json a frame cannot be put in the sensor frame at all,
  so a missing poses.json is always an error.
- optical centre: the pose's origin is NOT the lidar's optical centre (SPEC 1.2; on the real
  seq 002 it lies ~0.2 m above the road, the centre ~1.55 m above it). The reader fits the
  centre's height above the origin to the Pandar64 beam table (``fit_optical_centre``) once per
  sequence, on its first frame, and puts the sensor frame's origin there, so that elevations,
  nearest-beam rows and estimated mounting heights are the sensor's. ``optical_centre_m`` fixes
  the height instead (0: the pose origin).
- only the Pandar64 points (``d == 0``) by default (``lidar=1``: PandarGT, ``None``: both);
- intensity / 255; semantic ids -> label space via labelmaps/pandaset.yaml;
- instances from cuboids: a point gets a box's id when it lies inside the box AND its class
  (in the common challenge-16 space) is the box label's; points in more than one such box get
  0; boxes of the other lidar (``cuboids.sensor_id`` not in {-1, lidar}) are skipped. Ids are
  ``uuid`` ranks over every cuboid file of the sequence (stable and dense within it).
- moving: a point's box is "Moving" (``attributes.object_motion``), or, where that attribute
  is empty (pedestrians), not ``stationary``; False elsewhere; None without cuboids.
"""

from __future__ import annotations

from functools import cached_property
from pathlib import Path

import numpy as np

from adaptlps.preprocess.datasets.base import (
    SequenceReader,
    check_count,
    check_points,
    load_json,
    things_only,
)
from adaptlps.preprocess.safe_pickle import read_dataframe
from adaptlps.shared.errors import ConfigError, DataError
from adaptlps.shared.estimation import fit_optical_centre
from adaptlps.shared.geometry import T_COMMON_RIGHTFWD, inverse, make_pose, quat_to_rot
from adaptlps.shared.labels import label_map
from adaptlps.shared.scan import Scan
from adaptlps.shared.sensors import preset

FRAME_PERIOD_S = 0.1
VALIDATION_SHARE = 0.2  # AdaptLPS: sequences sorted numerically, the last 20% validate
_T_SENSOR_COMMON = inverse(T_COMMON_RIGHTFWD)
_BOX_COLUMNS = ("uuid", "label", "yaw", "position.x", "position.y", "position.z")
_BOX_COLUMNS += ("dimensions.x", "dimensions.y", "dimensions.z")


def _columns(df, path: Path, names: tuple[str, ...]) -> None:
    missing = [c for c in names if c not in df.columns]
    if missing:
        raise DataError(path, f"missing column(s) {missing}")


def read_poses(path: Path) -> np.ndarray:
    """(K, 4, 4) lidar-to-world poses of a ``poses.json``."""
    rows = load_json(path)
    try:
        poses = [
            make_pose(
                quat_to_rot(*(r["heading"][k] for k in "wxyz")),
                np.array([r["position"][k] for k in "xyz"], float),
            )
            for r in rows
        ]
    except (KeyError, TypeError, ValueError) as e:
        raise DataError(path, f"expected a list of position/heading objects ({e})") from None
    return np.asarray(poses).reshape(-1, 4, 4)


def sequence_has_labels(root: Path | str, sequence: str) -> bool:
    """True when every lidar frame of a sequence has its ``annotations/semseg`` file.

    About a quarter of PandaSet's sequences have cuboids but no semseg.
    """
    folder = Path(root) / str(sequence)
    frames = {p.name for p in (folder / "lidar").glob("*.pkl.gz")}
    labels = {p.name for p in (folder / "annotations" / "semseg").glob("*.pkl.gz")}
    return bool(frames) and frames <= labels


class PandaSetReader(SequenceReader):
    """Frames of one PandaSet sequence, read lazily in order.

    Args:
        root: the dataset root (holding ``001/``, ``002/``, ...).
        sequence: e.g. "002".
        lidar: 0 = Pandar64 (default), 1 = PandarGT, None = both.
        label_space: "challenge16" or "sem13".
        require_poses: accepted for the common interface; PandaSet always needs its poses.
        labels: read semseg and cuboids when they exist.
        optical_centre_m: height of the optical centre above the pose origin (lidar z, metres);
            None (default) fits it to the Pandar64 beam table on the sequence's first frame.
    """

    sensor = "pandar64"

    def __init__(
        self,
        root: Path | str,
        sequence: str,
        *,
        lidar: int | None = 0,
        label_space: str = "challenge16",
        require_poses: bool = False,
        labels: bool = True,
        optical_centre_m: float | None = None,
        rings: bool = True,
    ):
        del require_poses  # poses are always required here
        del rings  # not recovered for PandaSet: scan.ring is always None
        self.root, self.sequence, self.lidar, self.labels = Path(root), str(sequence), lidar, labels
        if lidar not in (0, 1, None):
            raise ConfigError(f"PandaSet lidar must be 0, 1 or None, not {lidar!r}")
        if optical_centre_m is not None and not isinstance(optical_centre_m, int | float):
            raise ConfigError(
                f"PandaSet optical_centre_m must be a number, not {optical_centre_m!r}"
            )
        self._centre_m = None if optical_centre_m is None else float(optical_centre_m)
        self.dir = self.root / self.sequence
        self.files = sorted((self.dir / "lidar").glob("*.pkl.gz"))
        if not self.files:
            raise DataError(self.dir / "lidar", "no .pkl.gz frames found")
        try:
            self.frames = [int(f.name.split(".")[0]) for f in self.files]
        except ValueError:
            raise DataError(self.dir / "lidar", "frame files must be named NN.pkl.gz") from None
        self.poses = read_poses(self.dir / "lidar" / "poses.json")
        if len(self.poses) <= max(self.frames):
            raise DataError(
                self.dir / "lidar" / "poses.json",
                f"{len(self.poses)} poses, but the sequence has frame {max(self.frames):02d}",
            )
        times_path = self.dir / "lidar" / "timestamps.json"
        self.times = np.asarray(self.frames, float) * FRAME_PERIOD_S
        if times_path.is_file():
            times = np.asarray(load_json(times_path), dtype=object)
            if times.ndim != 1 or len(times) <= max(self.frames):
                raise DataError(times_path, f"expected a list of >= {max(self.frames) + 1} times")
            self.times = times.astype(float)
        self.map = label_map("pandaset", label_space)
        self.common = label_map("pandaset", "challenge16")  # cuboid agreement is tested here
        self.name_to_id = {name: i for i, name in self.common.raw_names.items()}

    def __len__(self) -> int:
        return len(self.files)

    def _annotation(self, kind: str, index: int) -> Path:
        return self.dir / "annotations" / kind / self.files[index].name

    @cached_property
    def uuid_ids(self) -> dict[str, int]:
        """Uuid -> instance id (rank + 1 among every uuid in the sequence's cuboid files)."""
        uuids: set[str] = set()
        for path in sorted((self.dir / "annotations" / "cuboids").glob("*.pkl.gz")):
            boxes = read_dataframe(path)
            _columns(boxes, path, ("uuid",))
            uuids.update(str(u) for u in boxes["uuid"])
        return {u: i + 1 for i, u in enumerate(sorted(uuids))}

    @property
    def optical_centre_m(self) -> float:
        """Height of the optical centre above the pose origin (fitted once, on frame 0)."""
        if self._centre_m is None:
            _, _, _, points = self._points(0)
            table = preset("pandar64").elevations_deg
            self._centre_m = fit_optical_centre(points, table, max_points=20000).offset_m
        return self._centre_m

    def _points(self, index: int):
        """(frame DataFrame, row mask, world points, points in the pose frame's common axes)."""
        path, frame = self.files[index], self.frames[index]
        df = read_dataframe(path)
        _columns(df, path, ("x", "y", "z", "i", "d"))
        keep = slice(None) if self.lidar is None else df["d"].to_numpy() == self.lidar
        world = df[["x", "y", "z"]].to_numpy(np.float64)[keep]
        check_points(world, path)
        T_world_lidar = self.poses[frame]
        lidar_pts = (world - T_world_lidar[:3, 3]) @ T_world_lidar[:3, :3]  # R^T (p - t)
        points = np.stack([lidar_pts[:, 1], -lidar_pts[:, 0], lidar_pts[:, 2]], axis=1)
        return df, keep, world, points

    def _read(self, index: int) -> Scan:
        path, frame = self.files[index], self.frames[index]
        df, keep, world, points = self._points(index)
        # Origin at the optical centre: the centre is optical_centre_m up the lidar's z axis.
        centre_m = self.optical_centre_m
        points[:, 2] -= centre_m
        T_world_sensor = self.poses[frame] @ _T_SENSOR_COMMON
        T_world_sensor[:3, 3] += centre_m * T_world_sensor[:3, 2]
        intensity = np.clip(df["i"].to_numpy(np.float32)[keep] / 255.0, 0.0, 1.0)
        semantic = instance = moving = None
        seg_path = self._annotation("semseg", index)
        if self.labels and seg_path.is_file():
            seg = read_dataframe(seg_path)
            _columns(seg, seg_path, ("class",))
            check_count(seg, len(df), seg_path, path)
            if not seg.index.equals(df.index):
                raise DataError(seg_path, f"its index does not match {path.name}'s")
            raw = seg["class"].to_numpy()
            semantic = self.map(raw, seg_path)[keep]  # every row checked, of either lidar
            raw = raw[keep]
            box_path = self._annotation("cuboids", index)
            if box_path.is_file():
                instance, moving = self._instances(world, self.common(raw, seg_path), box_path)
                instance = things_only(instance, semantic, self.map.space)
        return Scan(
            points.astype(np.float32),
            intensity,
            semantic,
            instance,
            moving,
            None,
            T_world_sensor,
            float(self.times[frame]),
            frame,
            str(path),
        )

    def _instances(self, world: np.ndarray, common: np.ndarray, path: Path):
        """Instance ids and moving flags of points from the frame's cuboids (world frame)."""
        boxes = read_dataframe(path)
        _columns(boxes, path, _BOX_COLUMNS)
        if "cuboids.sensor_id" in boxes.columns:
            own = {-1, 0 if self.lidar is None else self.lidar}
            boxes = boxes[boxes["cuboids.sensor_id"].isin(own)]
        unknown = sorted(set(boxes["label"]) - set(self.name_to_id))
        if unknown:
            raise DataError(path, f"unknown cuboid label(s) {unknown[:5]}")
        box_class = self.common.lut[[self.name_to_id[n] for n in boxes["label"]]]
        box_moving = self._box_moving(boxes)
        centre = boxes[["position.x", "position.y", "position.z"]].to_numpy(float)
        dims = boxes[["dimensions.x", "dimensions.y", "dimensions.z"]].to_numpy(float)
        yaw = boxes["yaw"].to_numpy(float)
        ids = np.array([self.uuid_ids.get(str(u), 0) for u in boxes["uuid"]], np.uint32)
        reach = 0.5 * np.hypot(dims[:, 0], dims[:, 1])  # circumscribed radius in x-y
        thing = self.common.space.thing_mask()
        count = np.zeros(len(world), np.uint8)
        instance = np.zeros(len(world), np.uint32)
        moving = np.zeros(len(world), bool)
        for cls in np.unique(box_class[thing[box_class]]):
            # Only points of the box's class can join it; sorted by x, each box tests just the
            # slab of points within its reach (searchsorted), not every point.
            cand = np.flatnonzero(common == cls)
            cand = cand[np.argsort(world[cand, 0], kind="stable")]
            xs = world[cand, 0]
            for b in np.flatnonzero(box_class == cls):
                lo, hi = np.searchsorted(xs, [centre[b, 0] - reach[b], centre[b, 0] + reach[b]])
                sel = cand[lo:hi]
                d = world[sel] - centre[b]
                c, s = np.cos(yaw[b]), np.sin(yaw[b])
                # Box frame: local x across (dimensions.x), local y along (dimensions.y).
                inside = (
                    (np.abs(c * d[:, 0] + s * d[:, 1]) <= 0.5 * dims[b, 0])
                    & (np.abs(-s * d[:, 0] + c * d[:, 1]) <= 0.5 * dims[b, 1])
                    & (np.abs(d[:, 2]) <= 0.5 * dims[b, 2])
                )
                hit = sel[inside]
                count[hit] += 1
                instance[hit] = ids[b]
                moving[hit] |= box_moving[b]
        instance[count > 1] = 0  # ambiguous: inside more than one agreeing box
        return instance, moving

    @staticmethod
    def _box_moving(boxes) -> np.ndarray:
        """Per box: object_motion is "Moving", or, where it is empty, not stationary."""
        n = len(boxes)
        motion = boxes["attributes.object_motion"] if "attributes.object_motion" in boxes else None
        stationary = (
            boxes["stationary"].to_numpy(bool) if "stationary" in boxes else np.ones(n, bool)
        )
        if motion is None:
            return ~stationary
        has_motion = motion.map(lambda m: isinstance(m, str)).to_numpy(bool)
        return np.where(has_motion, (motion == "Moving").to_numpy(bool), ~stationary)

    @classmethod
    def sequences(cls, root: Path | str, split: str | list[str] = "all") -> list[str]:
        """Sequence folders of a split, sorted numerically.

        Args:
            root: the dataset root.
            split: "all", "train" (the first 80% of the sequences with semseg), "val" (the
                last 20% of them, AdaptLPS), "test" (the sequences without semseg) or a list.
        """
        root = Path(root)
        if not root.is_dir():
            raise DataError(root, "not a folder")
        present = sorted(
            (p.name for p in root.iterdir() if (p / "lidar").is_dir()),
            key=lambda s: (int(s) if s.isdigit() else 1 << 30, s),
        )
        if not isinstance(split, str):
            missing = [s for s in split if s not in present]
            if missing:
                raise DataError(root, f"no sequence(s) {missing}")
            return list(split)
        # Train and val split only the labelled sequences; the rest is "test".
        labelled = [s for s in present if sequence_has_labels(root, s)]
        n_val = int(round(VALIDATION_SHARE * len(labelled)))
        splits = {"all": present, "train": labelled[: len(labelled) - n_val]}
        splits["val"] = labelled[len(labelled) - n_val :]
        splits["test"] = [s for s in present if s not in set(labelled)]
        if split not in splits:
            raise ConfigError(f"unknown PandaSet split {split!r}; known: {sorted(splits)}")
        return splits[split]
