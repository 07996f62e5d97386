"""Writers of simulated sweeps in the datasets' native layouts (SPEC-datasets.md 2.1-2.3).

- SemanticKITTI: ``sequences/NN/velodyne/XXXXXX.bin`` (float32 x, y, z, remission),
  ``labels/XXXXXX.label`` (uint32 instance << 16 | raw semantic id, moving-* ids 252-259),
  ``poses.txt`` (cam0 poses relative to the first scan), ``calib.txt`` (P0-P3, Tr) and
  ``times.txt``. Points are stored ring by ring from the top beam, azimuth increasing in
  [0, 360) within a ring, as the real scans (so scan unfolding recovers the rings).
- nuScenes: ``samples/LIDAR_TOP/*.pcd.bin`` (float32 x, y, z, intensity 0-255, ring with
  0 = lowest beam) holding every (column, ring) slot of the sweep, no-returns as zeros, in the
  sensor frame x right, y forward, z up; ``lidarseg/<version>/<token>_lidarseg.bin`` (uint8
  general index), ``panoptic/<version>/<token>_panoptic.npz`` (key ``data``, uint16 general
  index * 1000 + instance, instances 1.. per scene) and the json tables under ``<version>/``,
  every table the devkit loads (boxes with motion attributes, a map record and ``maps/*.png``;
  label records share the lidar sample_data token). Every sweep is a keyframe.
- PandaSet: ``<seq>/lidar/NN.pkl.gz`` (DataFrame x, y, z world frame, i 0-255, t, d = 0),
  ``poses.json``, ``timestamps.json``, ``annotations/semseg/NN.pkl.gz`` + ``classes.json``,
  ``annotations/cuboids/NN.pkl.gz`` and ``meta/``. Pickles hold only pandas and numpy objects
  (object-dtype string columns), written with gzip mtime 0.

Same inputs give the same bytes: no clock, fixed orders, deterministic tokens, fixed float
formats and zip/gzip timestamps.
"""

from __future__ import annotations

import gzip
import hashlib
import io
import json
import pickle
import uuid
import zipfile
import zlib
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from adaptlps.preprocess.synth.classes import (
    FINE_CLASSES,
    KITTI_MOVING,
    KITTI_STATIC,
    KITTI_THING,
    NUSCENES_CATEGORIES,
    NUSCENES_GENERAL,
    PANDASET_ID,
    THING,
)
from adaptlps.preprocess.synth.lidar import LidarSpec, SimScan
from adaptlps.shared.errors import ConfigError
from adaptlps.shared.geometry import T_COMMON_RIGHTFWD, inverse, rot_to_quat, rot_z
from adaptlps.shared.labels import encode_kitti, encode_nuscenes, label_map


@dataclass
class FrameRecord:
    """What a writer needs about one simulated frame.

    Attributes:
        index: frame index in the sequence.
        time_s: time since the sequence start.
        T_world_ego: (4, 4) ego pose (world frame, road at z = 0).
        scan: the recorded sweep (sensor frame = common frame, x forward, y left).
        instance: (H, N) uint32 instance id of each slot's hit (0: none or stuff).
        moving: (H, N) bool moving flag of each slot's hit.
        cuboids: list of dicts for the thing objects in range (PandaSet, nuScenes), see
            ``frame_cuboids``.
    """

    index: int
    time_s: float
    T_world_ego: np.ndarray
    scan: SimScan
    instance: np.ndarray
    moving: np.ndarray
    cuboids: list[dict]


@dataclass
class SequenceInfo:
    """A sequence as the writers see it: its index, its name in the dataset and its style."""

    index: int
    name: str
    style: str
    seed: int


def _det_token(*parts) -> str:
    """A deterministic 32-hex token (nuScenes style)."""
    return hashlib.md5("/".join(str(p) for p in parts).encode()).hexdigest()


def _write_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)


def _fmt(values) -> str:
    # A fixed, locale-free float format: the same numbers always give the same text.
    return " ".join(f"{float(v):.9e}" for v in values)


def _row_major_order(scan: SimScan) -> np.ndarray:
    """Flat indices of the valid slots, ring by ring (top first), azimuth ascending in [0, 2 pi)."""
    H, N = scan.valid.shape
    d = scan.directions
    az = np.mod(np.arctan2(d[..., 1], d[..., 0]), 2 * np.pi)
    # Sort key: row first, then the azimuth (per-beam offsets may reorder columns).
    key = np.lexsort((az.ravel(), np.repeat(np.arange(H), N)))
    return key[scan.valid.ravel()[key]]


class SemanticKittiWriter:
    """Writes sequences in SemanticKITTI's layout under ``root/sequences``."""

    # Projection matrices of KITTI odometry sequence 00 (calib.txt), and an idealised Tr
    # (velodyne -> cam0: x_cam = -y_velo, y_cam = -z_velo, z_cam = x_velo) with seq 00's lever
    # arm. Only Tr matters for the poses; P0-P3 are there for tools that expect them.
    P = (
        (
            7.188560000000e02,
            0.0,
            6.071928000000e02,
            0.0,
            0.0,
            7.188560000000e02,
            1.852157000000e02,
            0.0,
            0.0,
            0.0,
            1.0,
            0.0,
        ),
        (
            7.188560000000e02,
            0.0,
            6.071928000000e02,
            -3.861448000000e02,
            0.0,
            7.188560000000e02,
            1.852157000000e02,
            0.0,
            0.0,
            0.0,
            1.0,
            0.0,
        ),
        (
            7.188560000000e02,
            0.0,
            6.071928000000e02,
            4.538225000000e01,
            0.0,
            7.188560000000e02,
            1.852157000000e02,
            -1.130887000000e-01,
            0.0,
            0.0,
            1.0,
            3.779761000000e-03,
        ),
        (
            7.188560000000e02,
            0.0,
            6.071928000000e02,
            -3.372877000000e02,
            0.0,
            7.188560000000e02,
            1.852157000000e02,
            2.369057000000e00,
            0.0,
            0.0,
            1.0,
            4.915215000000e-03,
        ),
    )
    TR = np.array(
        [
            [0.0, -1.0, 0.0, -1.198459927713e-02],
            [0.0, 0.0, -1.0, -5.403984729748e-02],
            [1.0, 0.0, 0.0, -2.921968648686e-01],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )

    def __init__(self, root: Path, spec: LidarSpec, style: str):
        self.root = Path(root)
        self.spec = spec

    @staticmethod
    def sequence_names(n: int) -> list[str]:
        """Names of n sequences: train ids (00-07, 09, 10, then 11...) and 08 last (valid)."""
        train = ["00", "01", "02", "03", "04", "05", "06", "07", "09", "10"]
        train += [f"{k:02d}" for k in range(11, 22)]
        if n <= 1:
            return train[:n]
        if n - 1 > len(train):
            raise ConfigError(f"SemanticKITTI layout holds at most {len(train) + 1} sequences")
        return train[: n - 1] + ["08"]

    def begin_sequence(self, seq: SequenceInfo) -> None:
        """Start a sequence folder."""
        self.seq = seq
        self.dir = self.root / "sequences" / seq.name
        self.poses: list[np.ndarray] = []
        self.times: list[float] = []

    def write_frame(self, rec: FrameRecord) -> None:
        """Write one scan and its labels."""
        scan = rec.scan
        order = _row_major_order(scan)
        pts = scan.points.reshape(-1, 3)[order]
        rem = scan.intensity.ravel()[order]
        data = np.column_stack([pts, rem]).astype(np.float32)
        fine = scan.fine.ravel()[order]
        moving = rec.moving.ravel()[order]
        sem = np.where(moving, KITTI_MOVING[fine], KITTI_STATIC[fine])
        inst = np.where(KITTI_THING[fine], rec.instance.ravel()[order], 0)
        name = f"{rec.index:06d}"
        _write_bytes(self.dir / "velodyne" / f"{name}.bin", data.tobytes())
        _write_bytes(self.dir / "labels" / f"{name}.label", encode_kitti(sem, inst).tobytes())
        self.poses.append(scan.T_world_sensor)
        self.times.append(rec.time_s)

    def end_sequence(self) -> None:
        """Write poses.txt (cam0 frame, relative to scan 0), calib.txt and times.txt."""
        T0_inv = inverse(self.poses[0])
        Tr, Tr_inv = self.TR, inverse(self.TR)
        lines = []
        for T in self.poses:
            P = Tr @ (T0_inv @ T) @ Tr_inv  # the cam0 pose; readers invert: Tr^-1 P Tr
            lines.append(_fmt(P[:3].ravel()))
        (self.dir / "poses.txt").write_text("\n".join(lines) + "\n")
        calib = [f"P{k}: " + _fmt(p) for k, p in enumerate(self.P)]
        calib.append("Tr: " + _fmt(Tr[:3].ravel()))
        (self.dir / "calib.txt").write_text("\n".join(calib) + "\n")
        (self.dir / "times.txt").write_text("".join(f"{t:.6e}\n" for t in self.times))

    def dataset_world(self) -> np.ndarray:
        """T_dataset_world of the current sequence: the reader's world is the first scan's frame."""
        return inverse(self.poses[0])

    def close(self) -> None:
        """Nothing is pending."""


# --- nuScenes -------------------------------------------------------------------------------------

_NUSC_TRAIN = (
    "scene-0001", "scene-0002", "scene-0004", "scene-0005", "scene-0006", "scene-0007",
    "scene-0008", "scene-0009", "scene-0010", "scene-0011", "scene-0019", "scene-0020",
    "scene-0021", "scene-0022", "scene-0023", "scene-0024", "scene-0025", "scene-0026",
    "scene-0027", "scene-0028", "scene-0029", "scene-0030", "scene-0031", "scene-0032",
    "scene-0033", "scene-0034", "scene-0041", "scene-0042", "scene-0043", "scene-0044",
    "scene-0045", "scene-0046", "scene-0047", "scene-0048", "scene-0049", "scene-0050",
    "scene-0051", "scene-0052", "scene-0053", "scene-0054", "scene-0055", "scene-0056",
    "scene-0057", "scene-0058", "scene-0059", "scene-0060", "scene-0061", "scene-0062",
)  # fmt: skip
_NUSC_VAL = (
    "scene-0003", "scene-0012", "scene-0013", "scene-0014", "scene-0015", "scene-0016",
    "scene-0017", "scene-0018", "scene-0035", "scene-0036", "scene-0038", "scene-0039",
)  # fmt: skip


# nuScenes attribute.json (v1.0): the motion / rider / posture attributes of the boxes.
_NUSC_ATTRIBUTES = (
    "vehicle.moving", "vehicle.stopped", "vehicle.parked", "cycle.with_rider",
    "cycle.without_rider", "pedestrian.sitting_lying_down", "pedestrian.standing",
    "pedestrian.moving",
)  # fmt: skip
# visibility.json (v1.0): the fraction of the object visible in the cameras.
_NUSC_VISIBILITY = (("1", "v0-40"), ("2", "v40-60"), ("3", "v60-80"), ("4", "v80-100"))
_NUSC_VEHICLES = ("car", "truck", "bus", "trailer", "construction_vehicle")


def _nusc_category_token(name: str) -> str:
    return _det_token("category", name)


def _nusc_attributes(fine_name: str, moving: bool, motion: str) -> list[str]:
    """The attribute names of a box, from the world's own motion of its object."""
    if fine_name in _NUSC_VEHICLES:
        if moving:
            return ["vehicle.moving"]
        return ["vehicle.stopped" if motion == "Stopped" else "vehicle.parked"]
    if fine_name in ("cyclist", "motorcyclist"):
        return ["cycle.with_rider"]
    if fine_name in ("bicycle", "motorcycle"):
        return ["cycle.without_rider"]
    if fine_name == "pedestrian":
        return ["pedestrian.moving" if moving else "pedestrian.standing"]
    return []  # barriers, cones: no attributes, as in nuScenes


def _png_gray(pixels: np.ndarray) -> bytes:
    """A deterministic 8-bit greyscale PNG (the devkit's map masks are PNG files)."""
    h, w = pixels.shape

    def chunk(kind: bytes, data: bytes) -> bytes:
        body = kind + data
        return len(data).to_bytes(4, "big") + body + zlib.crc32(body).to_bytes(4, "big")

    raw = b"".join(b"\x00" + row.tobytes() for row in np.asarray(pixels, np.uint8))
    ihdr = w.to_bytes(4, "big") + h.to_bytes(4, "big") + bytes([8, 0, 0, 0, 0])
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(raw, 9))
        + chunk(b"IEND", b"")
    )


class NuScenesWriter:
    """Writes scenes in nuScenes' layout (keyframes only) under ``root``.

    The layout loads in the official devkit (``NuScenes(version, dataroot)``): every table it
    reads is written (a map record with a small semantic-prior PNG under ``maps/``), and the
    lidarseg and panoptic records carry the lidar sample_data token as their own token, as the
    devkit's ``nusc.get('lidarseg', lidar_token)`` expects. Thing objects within range get a
    sample_annotation per sample (global frame; size width, length, height; num_lidar_pts from
    the sweep) with motion attributes from the world's own motion of the object (moving ->
    vehicle.moving / pedestrian.moving, "Stopped" -> vehicle.stopped, else vehicle.parked /
    pedestrian.standing; cycles with_rider / without_rider), linked prev/next per instance.
    Panoptic instance ids are numbered 1.. per scene in order of first appearance, as the
    devkit's ``generate_panoptic_labels`` numbers them.
    """

    def __init__(self, root: Path, spec: LidarSpec, style: str, version: str = "v1.0-trainval"):
        self.root = Path(root)
        self.spec = spec
        self.version = version
        self.tables: dict[str, list[dict]] = {
            k: []
            for k in (
                "log",
                "sensor",
                "calibrated_sensor",
                "scene",
                "sample",
                "sample_data",
                "ego_pose",
                "lidarseg",
                "panoptic",
                "instance",
                "sample_annotation",
            )
        }
        self.sensor_token = _det_token("sensor", "LIDAR_TOP")
        self.tables["sensor"].append(
            {"token": self.sensor_token, "channel": "LIDAR_TOP", "modality": "lidar"}
        )

    @staticmethod
    def sequence_names(n: int) -> list[str]:
        """Scene names from the official splits: about 80 % train, the rest val."""
        n_val = 0 if n < 2 else max(1, round(0.2 * n))
        n_train = n - n_val
        if n_train > len(_NUSC_TRAIN) or n_val > len(_NUSC_VAL):
            raise ConfigError(
                f"nuScenes layout: at most {len(_NUSC_TRAIN) + len(_NUSC_VAL)} scenes"
            )
        return list(_NUSC_TRAIN[:n_train]) + list(_NUSC_VAL[:n_val])

    def begin_sequence(self, seq: SequenceInfo) -> None:
        """Start a scene (one log, one calibrated sensor)."""
        self.seq = seq
        self.log_name = f"n000-synth-{seq.style}-{seq.index:04d}"
        self.log_token = _det_token("log", seq.seed, seq.index)
        self.scene_token = _det_token("scene", seq.seed, seq.index)
        self.calib_token = _det_token("calibrated_sensor", seq.seed, seq.index)
        self.t0_us = 1_533_201_470_000_000 + seq.index * 3_600_000_000
        self.samples: list[dict] = []
        self.sample_datas: list[dict] = []
        self.panoptic_ids: dict[int, int] = {}  # world instance -> panoptic id in this scene
        self.tracks: dict[int, list[dict]] = {}  # world instance -> its annotations, in time
        self.track_fine: dict[int, int] = {}
        sensor = self.spec.sensor
        # calibrated_sensor: the LIDAR_TOP frame (x right, y forward) in the ego frame.
        T_ego_nus = sensor.T_level_sensor() @ T_COMMON_RIGHTFWD
        self.tables["log"].append(
            {
                "token": self.log_token,
                "logfile": self.log_name,
                "vehicle": "synth",
                "date_captured": "2018-08-02",
                "location": f"synth-{seq.style}",
            }
        )
        self.tables["calibrated_sensor"].append(
            {
                "token": self.calib_token,
                "sensor_token": self.sensor_token,
                "translation": [float(v) for v in T_ego_nus[:3, 3]],
                "rotation": [float(v) for v in rot_to_quat(T_ego_nus[:3, :3])],
                "camera_intrinsic": [],
            }
        )

    def _panoptic_id(self, instance: int) -> int:
        return self.panoptic_ids.setdefault(int(instance), len(self.panoptic_ids) + 1)

    def write_frame(self, rec: FrameRecord) -> None:
        """Write one keyframe: pcd.bin, lidarseg, panoptic, its boxes and its table rows."""
        scan = rec.scan
        H, N = scan.valid.shape
        # Column-major slots: columns clockwise (azimuth decreasing) from the left-rear, as the
        # real sweeps start near -177 deg in the nuScenes frame (93 deg in the common frame);
        # inside a column ring 0 (lowest beam) first.
        start = int(np.floor(np.radians(93.0) / (2 * np.pi) * N)) % N
        cols = (start - np.arange(N)) % N
        rows = np.arange(H)[::-1]
        idx = (rows[None, :] * N + cols[:, None]).ravel()  # (N, H) slots, flattened
        p = scan.points.reshape(-1, 3)[idx]
        pts_nus = np.column_stack([-p[:, 1], p[:, 0], p[:, 2]])  # common -> x right, y forward
        inten = np.round(scan.intensity.ravel()[idx] * 255.0)
        ring = np.tile(np.arange(H, dtype=np.float32), N)
        data = np.column_stack([pts_nus, inten, ring]).astype(np.float32)
        fine = scan.fine.ravel()[idx]
        general = NUSCENES_GENERAL[fine]
        world_inst = np.where(THING[fine], rec.instance.ravel()[idx], 0)
        # Panoptic ids 1.. per scene by first appearance: the boxes (in table order) first,
        # then any hit object without a box (none when the boxes cover the sensor's range).
        for c in rec.cuboids:
            self._panoptic_id(c["instance"])
        hit_ids, hit_counts = np.unique(world_inst[world_inst > 0], return_counts=True)
        for k in hit_ids:
            self._panoptic_id(k)
        lut_keys = np.array(sorted(self.panoptic_ids), np.int64)
        lut_vals = np.array([self.panoptic_ids[k] for k in lut_keys], np.int64)
        inst = np.zeros(len(world_inst), np.int64)
        has = world_inst > 0
        inst[has] = lut_vals[np.searchsorted(lut_keys, world_inst[has])]
        panoptic = encode_nuscenes(general, inst)

        ts = self.t0_us + int(round(rec.time_s * 1e6))
        sd_token = _det_token("sample_data", self.seq.seed, self.seq.index, rec.index)
        sample_token = _det_token("sample", self.seq.seed, self.seq.index, rec.index)
        ego_token = _det_token("ego_pose", self.seq.seed, self.seq.index, rec.index)
        fname = f"samples/LIDAR_TOP/{self.log_name}__LIDAR_TOP__{ts}.pcd.bin"
        _write_bytes(self.root / fname, data.tobytes())
        seg_name = f"lidarseg/{self.version}/{sd_token}_lidarseg.bin"
        _write_bytes(self.root / seg_name, general.astype(np.uint8).tobytes())
        pan_name = f"panoptic/{self.version}/{sd_token}_panoptic.npz"
        _write_bytes(self.root / pan_name, _npz_bytes(data=panoptic.astype(np.uint16)))

        T = rec.T_world_ego
        # ego_pose is 2-D, as nuScenes' localisation: z = 0 (the world's road plane).
        T_global_ego = T.copy()
        T_global_ego[2, 3] = 0.0
        self.tables["ego_pose"].append(
            {
                "token": ego_token,
                "timestamp": ts,
                "rotation": [float(v) for v in rot_to_quat(T_global_ego[:3, :3])],
                "translation": [float(v) for v in T_global_ego[:3, 3]],
            }
        )
        # Boxes in the global frame of the written ego pose: a parked car's box stays put, as
        # annotations do. The points the devkit places with ego_pose @ calibrated_sensor miss
        # the body's pitch and roll (as real nuScenes points do): up to a few cm off a box.
        T_global_world = T_global_ego @ inverse(T)
        points_of = dict(zip(hit_ids.tolist(), hit_counts.tolist(), strict=True))
        for c in rec.cuboids:
            k = int(c["instance"])
            fc = FINE_CLASSES[c["fine"]]
            centre = T_global_world[:3, :3] @ np.asarray(c["centre"], float) + T_global_world[:3, 3]
            R = T_global_world[:3, :3] @ rot_z(c["heading"])
            length, width, height = c["size"]
            n_pts = int(points_of.get(k, 0))
            self.tracks.setdefault(k, []).append(
                {
                    "token": _det_token(
                        "sample_annotation", self.seq.seed, self.seq.index, rec.index, k
                    ),
                    "sample_token": sample_token,
                    "instance_token": _det_token("instance", self.seq.seed, self.seq.index, k),
                    "visibility_token": "4" if n_pts > 0 else "1",
                    "attribute_tokens": [
                        _det_token("attribute", a)
                        for a in _nusc_attributes(fc.name, bool(c["moving"]), c["motion"])
                    ],
                    "translation": [float(v) for v in centre],
                    "size": [float(width), float(length), float(height)],
                    "rotation": [float(v) for v in rot_to_quat(R)],
                    "prev": "",
                    "next": "",
                    "num_lidar_pts": n_pts,
                    "num_radar_pts": 0,
                }
            )
            self.track_fine[k] = int(c["fine"])
            self.tables["sample_annotation"].append(self.tracks[k][-1])
        self.samples.append(
            {
                "token": sample_token,
                "timestamp": ts,
                "prev": "",
                "next": "",
                "scene_token": self.scene_token,
                "data": {"LIDAR_TOP": sd_token},
            }
        )
        self.sample_datas.append(
            {
                "token": sd_token,
                "sample_token": sample_token,
                "ego_pose_token": ego_token,
                "calibrated_sensor_token": self.calib_token,
                "timestamp": ts,
                "fileformat": "pcd",
                "is_key_frame": True,
                "height": 0,
                "width": 0,
                "filename": fname,
                "prev": "",
                "next": "",
            }
        )
        # The devkit reads labels as nusc.get('lidarseg', lidar_sample_data_token): the
        # records' own tokens are the sample_data tokens (as in the released tables).
        self.tables["lidarseg"].append(
            {"token": sd_token, "sample_data_token": sd_token, "filename": seg_name}
        )
        self.tables["panoptic"].append(
            {"token": sd_token, "sample_data_token": sd_token, "filename": pan_name}
        )

    def end_sequence(self) -> None:
        """Link the scene's samples and annotations (prev/next); add its scene and instances."""
        for rows in (self.samples, self.sample_datas, *self.tracks.values()):
            for a, b in zip(rows, rows[1:], strict=False):
                a["next"], b["prev"] = b["token"], a["token"]
        # `data` is the devkit's in-memory index, not part of sample.json.
        self.tables["sample"] += [{k: v for k, v in s.items() if k != "data"} for s in self.samples]
        self.tables["sample_data"] += self.sample_datas
        for k, track in self.tracks.items():
            name = NUSCENES_CATEGORIES[NUSCENES_GENERAL[self.track_fine[k]]]
            self.tables["instance"].append(
                {
                    "token": track[0]["instance_token"],
                    "category_token": _nusc_category_token(name),
                    "nbr_annotations": len(track),
                    "first_annotation_token": track[0]["token"],
                    "last_annotation_token": track[-1]["token"],
                }
            )
        self.tables["scene"].append(
            {
                "token": self.scene_token,
                "log_token": self.log_token,
                "nbr_samples": len(self.samples),
                "first_sample_token": self.samples[0]["token"],
                "last_sample_token": self.samples[-1]["token"],
                "name": self.seq.name,
                "description": f"synthetic {self.seq.style} world, seed {self.seq.seed}",
            }
        )

    def dataset_world(self) -> np.ndarray:
        """T_dataset_world: the global frame of ego_pose is the world frame."""
        return np.eye(4)

    def close(self) -> None:
        """Write the json tables, the fixed ones (category, attribute, visibility) and the map."""
        out = self.root / self.version
        out.mkdir(parents=True, exist_ok=True)
        categories = [
            {"token": _nusc_category_token(name), "name": name, "description": name, "index": i}
            for i, name in enumerate(NUSCENES_CATEGORIES)
        ]
        attributes = [
            {"token": _det_token("attribute", name), "name": name, "description": name}
            for name in _NUSC_ATTRIBUTES
        ]
        visibility = [
            {"token": token, "level": level, "description": f"visibility of whole object {level}"}
            for token, level in _NUSC_VISIBILITY
        ]
        # One semantic-prior map for every log (the devkit indexes log -> map on load).
        map_token = _det_token("map", self.version)
        map_name = f"maps/{map_token}.png"
        _write_bytes(self.root / map_name, _png_gray(np.zeros((8, 8), np.uint8)))
        maps = [
            {
                "token": map_token,
                "log_tokens": [r["token"] for r in self.tables["log"]],
                "category": "semantic_prior",
                "filename": map_name,
            }
        ]
        tables = {
            **self.tables,
            "category": categories,
            "attribute": attributes,
            "visibility": visibility,
            "map": maps,
        }
        for name, rows in sorted(tables.items()):
            (out / f"{name}.json").write_text(json.dumps(rows, indent=0) + "\n")


def _npz_bytes(**arrays) -> bytes:
    # np.savez stamps the current time into the zip entries; write the zip ourselves with a
    # fixed date so the same data gives the same bytes.
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for key, value in arrays.items():
            info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            npy = io.BytesIO()
            np.lib.format.write_array(npy, np.asanyarray(value), allow_pickle=False)
            zf.writestr(info, npy.getvalue())
    return buf.getvalue()


# --- PandaSet -------------------------------------------------------------------------------------


class _BackgroundFiles:
    """Writes files from a worker thread.

    zlib releases the GIL, so compressing a frame's pickles overlaps with ray casting the next
    frame on the second core.
    """

    def __init__(self):
        self.pool = ThreadPoolExecutor(max_workers=1)
        self.pending = []

    def submit(self, path: Path, make_bytes) -> None:
        self.pending.append(self.pool.submit(lambda: _write_bytes(path, make_bytes())))
        if len(self.pending) > 8:  # bound the memory held by queued frames
            self.pending.pop(0).result()

    def wait(self) -> None:
        for f in self.pending:
            f.result()  # re-raises a failed write
        self.pending = []


def _frame(columns: dict) -> pd.DataFrame:
    # Object-dtype column labels (as the real pickles): no pandas string arrays in the pickle.
    df = pd.DataFrame(columns)
    df.columns = pd.Index(list(columns), dtype=object)
    df.index.name = "index"
    return df


def _quat_dict(R: np.ndarray) -> dict:
    w, x, y, z = (float(v) for v in rot_to_quat(R))
    return {"w": w, "x": x, "y": y, "z": z}


POSE_BELOW_OPTICAL_CENTRE_M = 1.55
"""How far below the lidar's optical centre PandaSet's lidar pose origin lies (along the lidar's
z axis): fitted to the beam table on the real sequence 002 (``fit_optical_centre``, 1.545-1.55 m
on both frames). The writer puts its poses there, as the real data does, so the reader has to
find the centre as it does on real data."""


class PandaSetWriter:
    """Writes sequences in PandaSet's layout under ``root/<seq>``.

    The poses follow the real data's convention: their origin is POSE_BELOW_OPTICAL_CENTRE_M
    below the optical centre (the points, in the world frame, are where they are).
    """

    def __init__(self, root: Path, spec: LidarSpec, style: str):
        self.root = Path(root)
        self.spec = spec
        self.files = _BackgroundFiles()

    @staticmethod
    def sequence_names(n: int) -> list[str]:
        """Three-digit sequence ids 001, 002, ..."""
        return [f"{k + 1:03d}" for k in range(n)]

    def begin_sequence(self, seq: SequenceInfo) -> None:
        """Start a sequence folder."""
        self.seq = seq
        self.dir = self.root / seq.name
        self.poses: list[dict] = []
        self.stamps: list[float] = []
        self.t0 = 1_557_539_956.5 + 3600.0 * seq.index

    def write_frame(self, rec: FrameRecord) -> None:
        """Write the frame's lidar, semseg and cuboid DataFrames."""
        scan = rec.scan
        H, N = scan.valid.shape
        # Sweep order: columns clockwise from the rear, top beam first within a column.
        start = N // 2
        cols = (start - np.arange(N)) % N
        flat = (np.arange(H)[None, :] * N + cols[:, None]).ravel()
        flat = flat[scan.valid.ravel()[flat]]
        T = scan.T_world_sensor
        pw = scan.points.reshape(-1, 3)[flat].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
        stamp = self.t0 + rec.time_s
        col_pos = np.empty(N)
        col_pos[cols] = np.arange(N)
        t = stamp + (col_pos[flat % N] / N) / self.spec.rotation_hz
        lidar = _frame(
            {
                "x": pw[:, 0],
                "y": pw[:, 1],
                "z": pw[:, 2],
                "i": np.round(scan.intensity.ravel()[flat].astype(np.float64) * 255.0),
                "t": t,
                "d": np.zeros(len(flat), np.int64),
            }
        )
        semseg = _frame({"class": PANDASET_ID[scan.fine.ravel()[flat]].astype(np.int64)})
        name = f"{rec.index:02d}"
        cuboids = _cuboid_frame(rec.cuboids, self.seq)
        files = (
            (self.dir / "lidar" / f"{name}.pkl.gz", pickle.dumps(lidar, protocol=4)),
            (
                self.dir / "annotations" / "semseg" / f"{name}.pkl.gz",
                pickle.dumps(semseg, protocol=4),
            ),
            (
                self.dir / "annotations" / "cuboids" / f"{name}.pkl.gz",
                pickle.dumps(cuboids, protocol=4),
            ),
        )
        for path, raw in files:
            self.files.submit(path, lambda raw=raw: gzip.compress(raw, compresslevel=1, mtime=0))
        # The pose of the lidar (x right, y forward) in the world, its origin below the
        # optical centre along the lidar's z axis (the real convention, SPEC-datasets.md 1.2).
        T_nus = T @ T_COMMON_RIGHTFWD
        origin = T[:3, 3] - POSE_BELOW_OPTICAL_CENTRE_M * T[:3, 2]
        self.poses.append(
            {
                "position": {"x": float(origin[0]), "y": float(origin[1]), "z": float(origin[2])},
                "heading": _quat_dict(T_nus[:3, :3]),
            }
        )
        self.stamps.append(stamp)

    def end_sequence(self) -> None:
        """Write poses.json, timestamps.json, classes.json and meta/."""
        self.files.wait()
        lidar = self.dir / "lidar"
        (lidar / "poses.json").write_text(json.dumps(self.poses))
        (lidar / "timestamps.json").write_text(json.dumps(self.stamps))
        raw = label_map("pandaset").raw_names
        classes = {str(k): v for k, v in sorted(raw.items()) if k > 0}
        (self.dir / "annotations" / "semseg" / "classes.json").write_text(json.dumps(classes))
        meta = self.dir / "meta"
        meta.mkdir(parents=True, exist_ok=True)
        (meta / "timestamps.json").write_text(json.dumps(self.stamps))
        gps = [
            {
                "lat": 37.7761 + 1e-5 * p["position"]["y"],
                "long": -122.3993 + 1e-5 * p["position"]["x"],
                "height": 2.95,
                "xvel": 0.0,
                "yvel": 0.0,
            }
            for p in self.poses
        ]
        (meta / "gps.json").write_text(json.dumps(gps))

    def dataset_world(self) -> np.ndarray:
        """T_dataset_world: PandaSet's points and poses are in the world frame."""
        return np.eye(4)

    def close(self) -> None:
        """Wait for the background writes."""
        self.files.wait()
        self.files.pool.shutdown()


_CUBOID_COLUMNS = (
    "uuid", "label", "yaw", "stationary", "camera_used", "position.x", "position.y",
    "position.z", "dimensions.x", "dimensions.y", "dimensions.z", "attributes.object_motion",
    "cuboids.sibling_id", "cuboids.sensor_id", "attributes.rider_status",
    "attributes.pedestrian_behavior", "attributes.pedestrian_age",
)  # fmt: skip


def _cuboid_frame(cuboids: list[dict], seq: SequenceInfo) -> pd.DataFrame:
    rows = {k: [] for k in _CUBOID_COLUMNS}
    for c in cuboids:
        fine = FINE_CLASSES[c["fine"]]
        rows["uuid"].append(
            str(uuid.UUID(_det_token("cuboid", seq.seed, seq.index, c["instance"])))
        )
        rows["label"].append(fine.cuboid)
        # PandaSet yaw: 0 points along +y, counter-clockwise.
        yaw = (c["heading"] - np.pi / 2 + np.pi) % (2 * np.pi) - np.pi
        rows["yaw"].append(float(yaw))
        rows["stationary"].append(not c["moving"])
        rows["camera_used"].append(-1)
        for k, v in zip("xyz", c["centre"], strict=True):
            rows[f"position.{k}"].append(float(v))
        L, W, Hh = c["size"]
        rows["dimensions.x"].append(float(W))
        rows["dimensions.y"].append(float(L))
        rows["dimensions.z"].append(float(Hh))
        vehicle = fine.name not in ("pedestrian", "barrier", "traffic_cone")
        rows["attributes.object_motion"].append(c["motion"] if vehicle else np.nan)
        rows["cuboids.sibling_id"].append("-")
        rows["cuboids.sensor_id"].append(-1)
        ridden = fine.name in ("cyclist", "motorcyclist")
        rows["attributes.rider_status"].append("With Rider" if ridden else np.nan)
        ped = fine.name == "pedestrian"
        rows["attributes.pedestrian_behavior"].append(
            ("Walking" if c["moving"] else "Standing") if ped else np.nan
        )
        rows["attributes.pedestrian_age"].append("Adult" if ped else np.nan)
    cols = {}
    for k in _CUBOID_COLUMNS:
        if k in ("yaw",) or k.startswith(("position.", "dimensions.")):
            cols[k] = np.asarray(rows[k], np.float64)
        elif k == "stationary":
            cols[k] = np.asarray(rows[k], bool)
        elif k in ("camera_used", "cuboids.sensor_id"):
            cols[k] = np.asarray(rows[k], np.int64)
        else:
            cols[k] = np.asarray(rows[k], dtype=object)
    return _frame(cols)


WRITERS = {
    "semantickitti": SemanticKittiWriter,
    "nuscenes": NuScenesWriter,
    "pandaset": PandaSetWriter,
}

FRAME_INTERVAL_S = {"semantickitti": 0.1, "nuscenes": 0.5, "pandaset": 0.1}
"""Default time between written frames: KITTI and PandaSet sweeps at 10 Hz, nuScenes keyframes
at 2 Hz."""
