"""Fixtures of the preprocess tests: the real sample scans, tiny native-format datasets, and
the pipeline tests' tiny known world (pipeline_world.py) with its configs.

The tiny datasets are written into tmp_path in each dataset's own layout (SPEC-datasets.md
2.1-2.3) with known poses and labels, so the readers' conversions can be checked exactly.
"""

from __future__ import annotations

import hashlib
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from adaptlps.shared.geometry import make_pose, rot_to_quat, rot_z
from adaptlps.shared.sensors import preset

sys.path.insert(0, str(Path(__file__).resolve().parent))

import pipeline_world  # noqa: E402

REAL = Path(__file__).parents[2].parent / "shared" / "data" / "real"


@pytest.fixture(scope="session")
def real_data() -> Path:
    """../shared/data/real beside the checkout; tests skip when it is absent."""
    if not REAL.is_dir():
        pytest.skip(f"real sample data not found at {REAL}")
    return REAL


def ground_and_box(rng, n_ground=600, n_box=200, height=1.73):
    """Sensor-frame points (x fwd, y left, z up): a road plane below and a box ahead."""
    r = rng.uniform(3, 30, n_ground)
    a = rng.uniform(-np.pi, np.pi, n_ground)
    ground = np.stack([r * np.cos(a), r * np.sin(a), np.full(n_ground, -height)], 1)
    box = rng.uniform([8, -1, -height + 0.2], [12, 1, -height + 1.6], (n_box, 3))
    return np.concatenate([ground, box]).astype(np.float32)


# --- SemanticKITTI --------------------------------------------------------------------------


# velodyne -> cam0 of KITTI (x_cam = -y_velo, y_cam = -z_velo, z_cam = x_velo) plus an offset.
KITTI_TR = make_pose(
    np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]]), np.array([0.05, -0.08, -0.27])
)


def _kitti_line(T: np.ndarray) -> str:
    return " ".join(f"{v:.12e}" for v in T[:3, :4].reshape(-1))


@dataclass
class TinyKitti:
    root: Path
    dir: Path
    points: list[np.ndarray]
    labels: list[np.ndarray]
    cam_poses: np.ndarray
    times: list[float]
    tr: np.ndarray = field(default_factory=lambda: KITTI_TR.copy())


def write_kitti(root: Path, sequence="00", n_scans=2, poses=True, seed=0) -> TinyKitti:
    rng = np.random.default_rng(seed)
    seq = root / "sequences" / sequence
    (seq / "velodyne").mkdir(parents=True)
    (seq / "labels").mkdir()
    all_points, all_labels = [], []
    for i in range(n_scans):
        pts = ground_and_box(rng)
        data = np.concatenate([pts, rng.uniform(0, 1, (len(pts), 1)).astype(np.float32)], 1)
        data.astype(np.float32).tofile(seq / "velodyne" / f"{i:06d}.bin")
        sem = np.full(len(pts), 40, np.uint32)  # road
        inst = np.zeros(len(pts), np.uint32)
        sem[600:700], inst[600:700] = (10 if i == 0 else 252), 7  # a car that starts to move
        sem[700:800], inst[700:800] = 30, 7  # a person with the same raw instance number
        label = (inst << 16) | sem
        label.tofile(seq / "labels" / f"{i:06d}.label")
        all_points.append(data)
        all_labels.append(label)
    cam = np.stack(
        [make_pose(rot_z(0.0), np.zeros(3))]
        + [
            make_pose(  # cam0: y down, so a yaw of the car is a rotation about cam y
                np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]),
                np.array([0.3 * i, 0.0, 1.5 * i]),
            )
            for i, a in zip(range(1, n_scans), np.linspace(0.05, 0.2, n_scans - 1), strict=True)
        ]
    )
    times = [0.1037 * i for i in range(n_scans)]
    if poses:
        (seq / "poses.txt").write_text("\n".join(_kitti_line(T) for T in cam) + "\n")
        eye = _kitti_line(np.eye(4))
        calib = [f"P{k}: {eye}" for k in range(4)] + [f"Tr: {_kitti_line(KITTI_TR)}"]
        (seq / "calib.txt").write_text("\n".join(calib) + "\n")
        (seq / "times.txt").write_text("\n".join(f"{t:.6e}" for t in times) + "\n")
    return TinyKitti(root, seq, all_points, all_labels, cam, times)


@pytest.fixture
def tiny_kitti(tmp_path) -> TinyKitti:
    """A 2-scan SemanticKITTI sequence 00 with poses.txt, calib.txt and times.txt."""
    return write_kitti(tmp_path / "kitti")


# --- nuScenes -------------------------------------------------------------------------------


def _token(name: str) -> str:
    return hashlib.md5(name.encode()).hexdigest()


# A category.json in a SHUFFLED index order: readers must map by name, not by index.
NUSCENES_NAMES = [
    "noise",
    "animal",
    "human.pedestrian.adult",
    "human.pedestrian.child",
    "human.pedestrian.construction_worker",
    "human.pedestrian.personal_mobility",
    "human.pedestrian.police_officer",
    "human.pedestrian.stroller",
    "human.pedestrian.wheelchair",
    "movable_object.barrier",
    "movable_object.debris",
    "movable_object.pushable_pullable",
    "movable_object.trafficcone",
    "static_object.bicycle_rack",
    "vehicle.bicycle",
    "vehicle.bus.bendy",
    "vehicle.bus.rigid",
    "vehicle.car",
    "vehicle.construction",
    "vehicle.emergency.ambulance",
    "vehicle.emergency.police",
    "vehicle.motorcycle",
    "vehicle.trailer",
    "vehicle.truck",
    "flat.driveable_surface",
    "flat.other",
    "flat.sidewalk",
    "flat.terrain",
    "static.manmade",
    "static.other",
    "static.vegetation",
    "vehicle.ego",
]
SHUFFLED_INDEX = {name: (i * 7 + 3) % 32 for i, name in enumerate(NUSCENES_NAMES)}


@dataclass
class TinyNuScenes:
    root: Path
    tables: Path
    # per scene: list of dicts (token, pcd path, rf points, ego pose, cs pose, key, timestamp)
    scenes: dict[str, list[dict]] = field(default_factory=dict)


def write_nuscenes(root: Path, seed=0) -> TinyNuScenes:
    rng = np.random.default_rng(seed)
    version = "v1.0-mini"
    tables = root / version
    for d in (
        "samples/LIDAR_TOP",
        "sweeps/LIDAR_TOP",
        "samples/CAM_FRONT",
        tables,
        f"lidarseg/{version}",
        f"panoptic/{version}",
    ):
        (root / d).mkdir(parents=True, exist_ok=True)
    sensor = [
        {"token": _token("lidar"), "channel": "LIDAR_TOP", "modality": "lidar"},
        {"token": _token("cam"), "channel": "CAM_FRONT", "modality": "camera"},
    ]
    # LIDAR_TOP is x right, y forward: sensor -> ego is a yaw of -90 deg (+ mounting offset).
    cs_R = rot_z(-np.pi / 2)
    cs = [
        {
            "token": _token("cs-lidar"),
            "sensor_token": _token("lidar"),
            "translation": [0.94, 0.0, 1.84],
            "rotation": rot_to_quat(cs_R).tolist(),
            "camera_intrinsic": [],
        },
        {
            "token": _token("cs-cam"),
            "sensor_token": _token("cam"),
            "translation": [1.7, 0.0, 1.5],
            "rotation": [1.0, 0.0, 0.0, 0.0],
            "camera_intrinsic": [],
        },
    ]
    out = TinyNuScenes(root, tables)
    scene_rows, sample_rows, sd_rows, ego_rows, seg_rows, pan_rows = [], [], [], [], [], []
    category = [
        {"token": _token(n), "name": n, "description": "", "index": SHUFFLED_INDEX[n]}
        for n in NUSCENES_NAMES
    ]
    t0 = 1532402927647951
    for s, (scene, n_key) in enumerate([("scene-0002", 2), ("scene-0001", 1)]):
        frames = []
        samples = [_token(f"{scene}-sample{k}") for k in range(n_key)]
        for k, sample in enumerate(samples):
            sample_rows.append(
                {
                    "token": sample,
                    "scene_token": _token(scene),
                    "timestamp": t0 + s * 10**8 + k * 500000,
                }
            )
        # keyframe 0, a sweep, keyframe 1 ... (LIDAR_TOP), and one camera row that is skipped
        plan = []
        for k in range(n_key):
            plan.append((True, k))
            if k + 1 < n_key:
                plan.append((False, k + 1))
        for j, (key, k) in enumerate(plan):
            stamp = t0 + s * 10**8 + j * 250000
            token = _token(f"{scene}-sd{j}")
            folder = "samples" if key else "sweeps"
            name = f"n000-2018__LIDAR_TOP__{stamp}.pcd.bin"
            yaw = 0.3 * j + s
            ego = make_pose(rot_z(yaw), np.array([600.0 + 5 * j, 1600.0 + s, 0.0]))
            ego_rows.append(
                {
                    "token": _token(f"{scene}-ego{j}"),
                    "timestamp": stamp,
                    "rotation": rot_to_quat(ego[:3, :3]).tolist(),
                    "translation": ego[:3, 3].tolist(),
                }
            )
            n = 64
            rf = rng.uniform([-20, -20, -1.9], [20, 20, 3], (n, 3)).astype(np.float32)
            intensity = rng.integers(0, 256, n).astype(np.float32)
            ring = (np.arange(n) % 32).astype(np.float32)
            data = np.concatenate([rf, intensity[:, None], ring[:, None]], 1).astype(np.float32)
            data.tofile(root / folder / "LIDAR_TOP" / name)
            general = np.where(np.arange(n) < 40, 24, 17)  # driveable_surface, then cars
            general[-4:] = 31  # vehicle.ego
            inst = np.where(general == 17, 1 + (np.arange(n) >= 52), 0)
            frame = {
                "token": token,
                "rf": rf,
                "intensity": intensity,
                "ring": ring,
                "ego": ego,
                "key": key,
                "timestamp": stamp,
                "general": general,
                "inst": inst,
                "path": root / folder / "LIDAR_TOP" / name,
            }
            if key:
                seg_idx = np.array([SHUFFLED_INDEX[NUSCENES_NAMES[g]] for g in general], np.uint8)
                seg_name = f"lidarseg/{version}/{token}_lidarseg.bin"
                seg_idx.tofile(root / seg_name)
                seg_rows.append({"token": token, "sample_data_token": token, "filename": seg_name})
                if k == 0:  # a panoptic file for the first keyframe only
                    pan = (seg_idx.astype(np.int64) * 1000 + inst).astype(np.uint16)
                    pan_name = f"panoptic/{version}/{token}_panoptic.npz"
                    np.savez_compressed(root / pan_name, data=pan)
                    pan_rows.append(
                        {"token": token, "sample_data_token": token, "filename": pan_name}
                    )
            sd_rows.append(
                {
                    "token": token,
                    "sample_token": samples[k],
                    "ego_pose_token": _token(f"{scene}-ego{j}"),
                    "calibrated_sensor_token": _token("cs-lidar"),
                    "timestamp": stamp,
                    "fileformat": "pcd",
                    "is_key_frame": key,
                    "height": 0,
                    "width": 0,
                    "filename": f"{folder}/LIDAR_TOP/{name}",
                    "prev": "",
                    "next": "",
                }
            )
            frames.append(frame)
        sd_rows.append(
            {
                "token": _token(f"{scene}-cam"),
                "sample_token": samples[0],
                "ego_pose_token": _token(f"{scene}-ego0"),
                "calibrated_sensor_token": _token("cs-cam"),
                "timestamp": t0,
                "fileformat": "jpg",
                "is_key_frame": True,
                "height": 900,
                "width": 1600,
                "filename": "samples/CAM_FRONT/x.jpg",
                "prev": "",
                "next": "",
            }
        )
        scene_rows.append(
            {
                "token": _token(scene),
                "name": scene,
                "nbr_samples": n_key,
                "first_sample_token": samples[0],
                "last_sample_token": samples[-1],
                "log_token": "",
                "description": "",
            }
        )
        out.scenes[scene] = frames
    rng.shuffle(sd_rows)  # the readers must order by timestamp, not by table order
    for name, rows in [
        ("scene", scene_rows),
        ("sample", sample_rows),
        ("sample_data", sd_rows),
        ("ego_pose", ego_rows),
        ("calibrated_sensor", cs),
        ("sensor", sensor),
        ("category", category),
        ("lidarseg", seg_rows),
        ("panoptic", pan_rows),
    ]:
        (tables / f"{name}.json").write_text(json.dumps(rows, indent=1))
    return out


@pytest.fixture
def tiny_nuscenes(tmp_path) -> TinyNuScenes:
    """A v1.0-mini layout: scene-0002 (2 keyframes + 1 sweep), scene-0001 (1 keyframe)."""
    return write_nuscenes(tmp_path / "nuscenes")


# --- PandaSet -------------------------------------------------------------------------------


@dataclass
class TinyPandaSet:
    root: Path
    dir: Path
    sensor_points: list[np.ndarray]  # (N, 3) lidar frame, x right, y forward
    d: list[np.ndarray]
    poses: list[np.ndarray]
    classes: list[np.ndarray]
    expected_box: list[np.ndarray]  # the uuid index each point should get (-1 = none)


PANDASET_BOXES = [
    # uuid, label, centre (lidar frame), dims (x across, y along, z), yaw, sensor_id, motion, stat
    ("car-a", "Car", (0.0, 10.0, 0.0), (2.0, 4.0, 1.6), 0.0, -1, "Parked", True),
    ("car-b", "Car", (-6.0, 10.0, 0.0), (2.0, 4.0, 1.6), np.pi / 2, -1, "Moving", False),
    ("car-b-gt", "Car", (-6.0, 10.0, 0.0), (2.0, 4.0, 1.6), np.pi / 2, 1, "Moving", False),
    ("ped", "Pedestrian", (5.0, 10.0, 0.0), (1.0, 1.0, 1.8), 0.0, -1, np.nan, False),
    ("ov-1", "Car", (0.0, -10.0, 0.0), (2.0, 4.0, 1.6), 0.0, -1, "Parked", True),
    ("ov-2", "Car", (0.0, -11.0, 0.0), (2.0, 4.0, 1.6), 0.0, -1, "Parked", True),
]


def write_pandaset(root: Path, sequence="001", n_frames=2, seed=0) -> TinyPandaSet:
    import pandas as pd

    rng = np.random.default_rng(seed)
    seq = root / sequence
    for d in ("lidar", "annotations/semseg", "annotations/cuboids", "meta"):
        (seq / d).mkdir(parents=True, exist_ok=True)
    poses, out = [], TinyPandaSet(root, seq, [], [], [], [], [])
    for f in range(n_frames):
        T = make_pose(rot_z(0.5 + 0.1 * f), np.array([10.0 + f, 5.0, 1.5]))
        poses.append(T)
        # Points, in the lidar frame: a road, and points inside/around every box.
        road = np.column_stack([rng.uniform(-30, 30, (300, 2)), np.full(300, -1.6)])
        pts, cls, box_of = [road], [np.full(300, 7)], [np.full(300, -1)]
        # 20 points of the box's class inside each of car-a, car-b (also inside car-b-gt, a
        # PandarGT box the reader must skip) and ped.
        for b in (0, 1, 3):
            _, label, c, dims, yaw, *_rest = PANDASET_BOXES[b]
            local = rng.uniform(-0.4, 0.4, (20, 3)) * np.array(dims)
            pts.append(local @ rot_z(yaw).T + np.array(c))
            cls.append(np.full(20, 13 if label == "Car" else 30))
            box_of.append(np.full(20, b))
        # ov-1 spans y in [-12, -8], ov-2 y in [-13, -9]: points in both get no instance, points
        # only in ov-1 keep it.
        both = np.column_stack(
            [rng.uniform(-0.8, 0.8, 10), rng.uniform(-11.8, -9.2, 10), rng.uniform(-0.6, 0.6, 10)]
        )
        only = np.column_stack(
            [rng.uniform(-0.8, 0.8, 10), rng.uniform(-8.9, -8.1, 10), rng.uniform(-0.6, 0.6, 10)]
        )
        pts += [both, only]
        cls += [np.full(10, 13), np.full(10, 13)]
        box_of += [np.full(10, -1), np.full(10, 4)]
        # pedestrian-labelled points inside the Car box car-a: the classes disagree, no instance
        mism = rng.uniform(-0.3, 0.3, (5, 3)) + np.array([0.0, 10.0, 0.0])
        pts.append(mism), cls.append(np.full(5, 30)), box_of.append(np.full(5, -1))
        sensor = np.concatenate(pts)
        n = len(sensor)
        d = np.zeros(n, np.int64)
        d[:8] = 1  # a few road points come from PandarGT
        world = sensor @ T[:3, :3].T + T[:3, 3]
        lidar = pd.DataFrame(
            {
                "x": world[:, 0],
                "y": world[:, 1],
                "z": world[:, 2],
                "i": rng.integers(0, 256, n).astype(float),
                "t": 1557539956.5 + 0.1 * f + rng.uniform(0, 0.1, n),
                "d": d,
            }
        )
        lidar.index.name = "index"
        lidar.to_pickle(seq / "lidar" / f"{f:02d}.pkl.gz")
        pd.DataFrame({"class": np.concatenate(cls).astype(np.int64)}).to_pickle(
            seq / "annotations" / "semseg" / f"{f:02d}.pkl.gz"
        )
        rows = []
        for uuid, label, c, dims, yaw, sid, motion, stat in PANDASET_BOXES:
            cw = T[:3, :3] @ np.array(c) + T[:3, 3]
            rows.append(
                {
                    "uuid": uuid,
                    "label": label,
                    "yaw": yaw + 0.5 + 0.1 * f,
                    "stationary": stat,
                    "camera_used": 0,
                    "position.x": cw[0],
                    "position.y": cw[1],
                    "position.z": cw[2],
                    "dimensions.x": dims[0],
                    "dimensions.y": dims[1],
                    "dimensions.z": dims[2],
                    "attributes.object_motion": motion,
                    "cuboids.sibling_id": "-",
                    "cuboids.sensor_id": sid,
                }
            )
        pd.DataFrame(rows).to_pickle(seq / "annotations" / "cuboids" / f"{f:02d}.pkl.gz")
        out.sensor_points.append(sensor)
        out.d.append(d)
        out.classes.append(np.concatenate(cls))
        out.expected_box.append(np.concatenate(box_of))
    out.poses = poses
    pose_rows = []
    for T in poses:
        q = rot_to_quat(T[:3, :3])
        pose_rows.append(
            {
                "position": dict(zip("xyz", T[:3, 3].tolist(), strict=True)),
                "heading": dict(zip("wxyz", q.tolist(), strict=True)),
            }
        )
    (seq / "lidar" / "poses.json").write_text(json.dumps(pose_rows))
    stamps = [1557539956.5 + 0.1 * f for f in range(n_frames)]
    (seq / "lidar" / "timestamps.json").write_text(json.dumps(stamps))
    return out


@pytest.fixture
def tiny_pandaset(tmp_path) -> TinyPandaSet:
    """A 2-frame PandaSet sequence 001 with poses, semseg and cuboids (known instance answer)."""
    return write_pandaset(tmp_path / "pandaset")


# --- the pipeline tests' world -----------------------------------------------------------


@pytest.fixture(scope="session")
def world_roots(tmp_path_factory) -> dict[str, Path]:
    """A source (hdl64, 12 frames) and a target (hdl32, 4 frames) sequence of the test world."""
    root = tmp_path_factory.mktemp("world")
    pipeline_world.write_kitti(root / "src", "00", preset("hdl64"), pipeline_world.SRC_FRAMES)
    pipeline_world.write_kitti(root / "tgt", "00", preset("hdl32"), pipeline_world.TGT_FRAMES)
    return {"src": root / "src", "tgt": root / "tgt"}


@pytest.fixture
def write_config(tmp_path, world_roots):
    """``write_config(extra="", **kw) -> path`` of a pipelines.toml in tmp_path."""

    def make(extra: str = "", name: str = "pipelines.toml", **kw) -> Path:
        path = tmp_path / name
        text = pipeline_world.config_text(
            world_roots["src"], world_roots["tgt"], tmp_path, extra, **kw
        )
        path.write_text(text)
        return path

    return make
