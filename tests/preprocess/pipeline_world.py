"""A tiny known world for the pipeline tests, written in the SemanticKITTI layout.

A straight road (z = 0) between two building walls, a pole, a parked car (a static instance)
and a car driving along the road (a moving instance). Scans are ray cast with the given sensor
model at a trajectory along x; because the world is known, ``render`` also gives the exact scan
of any other sensor at any pose: the ground truth of the fidelity tests.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from adaptlps.preprocess.stages.raycast import build_scene
from adaptlps.shared.geometry import make_pose, rot_z
from adaptlps.shared.sensors import SensorModel

# SemanticKITTI raw ids.
ROAD, SIDEWALK, BUILDING, POLE, CAR, MOVING_CAR, VEGETATION = 40, 48, 50, 80, 10, 252, 70


def box(lo, hi):
    """Triangles (12, 3, 3) of an axis-aligned box."""
    x0, y0, z0 = lo
    x1, y1, z1 = hi
    v = np.array(
        [[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0],
         [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]], np.float64
    )  # fmt: skip
    f = [[0, 1, 2], [0, 2, 3], [4, 6, 5], [4, 7, 6], [0, 4, 5], [0, 5, 1],
         [1, 5, 6], [1, 6, 2], [2, 6, 7], [2, 7, 3], [3, 7, 4], [3, 4, 0]]  # fmt: skip
    return v[np.array(f)]


def quad(corners):
    c = np.asarray(corners, np.float64)
    return np.stack([c[[0, 1, 2]], c[[0, 2, 3]]])


@dataclass
class World:
    """Triangles with a raw label, an instance id and a reflectivity each."""

    triangles: np.ndarray  # (T, 3, 3)
    label: np.ndarray  # (T,) raw SemanticKITTI id
    instance: np.ndarray  # (T,)
    reflectivity: np.ndarray  # (T,)


def make_world(frame: int, speed_m: float = 1.0) -> World:
    """The world at a frame (only the moving car depends on it)."""
    parts = []

    def add(tris, label, inst, refl):
        parts.append(
            (tris, np.full(len(tris), label), np.full(len(tris), inst), np.full(len(tris), refl))
        )

    add(quad([[-60, -6, 0], [120, -6, 0], [120, 6, 0], [-60, 6, 0]]), ROAD, 0, 0.2)
    add(quad([[-60, 6, 0.15], [120, 6, 0.15], [120, 9, 0.15], [-60, 9, 0.15]]), SIDEWALK, 0, 0.35)
    add(
        quad([[-60, -9, 0.15], [120, -9, 0.15], [120, -6, 0.15], [-60, -6, 0.15]]),
        SIDEWALK,
        0,
        0.35,
    )
    # Curb faces: without them rays slip under the sidewalks' edges.
    add(quad([[-60, 6, 0], [120, 6, 0], [120, 6, 0.15], [-60, 6, 0.15]]), SIDEWALK, 0, 0.35)
    add(quad([[-60, -6, 0], [120, -6, 0], [120, -6, 0.15], [-60, -6, 0.15]]), SIDEWALK, 0, 0.35)
    add(box([-60, 9, 0], [120, 12, 8]), BUILDING, 0, 0.5)
    add(box([-60, -12, 0], [40, -9, 6]), BUILDING, 0, 0.55)
    add(box([45, -14, 0], [60, -11, 3]), VEGETATION, 0, 0.7)
    add(box([12, -7.0, 0], [12.2, -6.8, 5]), POLE, 0, 0.8)
    add(box([20, 3.5, 0], [24.5, 5.3, 1.5]), CAR, 1, 0.9)
    x = 8 + speed_m * 1.5 * frame  # faster than the ego vehicle: it pulls away ahead
    add(box([x, -3.5, 0], [x + 4.5, -1.7, 1.6]), MOVING_CAR, 2, 0.85)
    tris = np.concatenate([p[0] for p in parts])
    return World(
        tris,
        np.concatenate([p[1] for p in parts]).astype(np.uint32),
        np.concatenate([p[2] for p in parts]).astype(np.uint32),
        np.concatenate([p[3] for p in parts]).astype(np.float32),
    )


def trajectory(n: int, speed_m: float = 1.0) -> np.ndarray:
    """(n, 4, 4) ego (vehicle, on the road) poses along x with a gentle yaw wobble."""
    return np.stack(
        [
            make_pose(
                rot_z(0.03 * np.sin(0.3 * i)), np.array([speed_m * i, 0.2 * np.sin(0.2 * i), 0.0])
            )
            for i in range(n)
        ]
    )


def render(
    world: World,
    sensor: SensorModel,
    T_world_sensor: np.ndarray,
    noise_m: float = 0.0,
    seed: int = 0,
):
    """Ray cast a scan: points (sensor frame), intensity, raw label, instance, per-pixel range.

    Returns:
        dict with points (N, 3) float32, intensity (N,), label (N,) uint32 raw ids, instance
        (N,) uint32, range_image (H, W) float32 (0 = no return), label_image, instance_image.
    """
    rng = np.random.default_rng(seed)
    H, W = sensor.shape
    dirs = sensor.ray_directions().reshape(-1, 3).astype(np.float64)
    R, t = T_world_sensor[:3, :3], T_world_sensor[:3, 3]
    scene = build_scene(
        world.triangles.reshape(-1, 3).astype(np.float32),
        np.arange(3 * len(world.triangles)).reshape(-1, 3),
        "open3d",
    )
    d_world = (dirs @ R.T).astype(np.float32)
    hit_t, prim, _ = scene.cast(np.broadcast_to(t.astype(np.float32), d_world.shape), d_world)
    ok = np.isfinite(hit_t) & (hit_t >= sensor.min_range_m) & (hit_t <= sensor.max_range_m)
    r = np.where(ok, hit_t + (rng.normal(0, noise_m, len(hit_t)) if noise_m else 0), 0).astype(
        np.float32
    )
    p = prim.clip(0)
    # A simple intensity model: reflectivity times a cosine-ish falloff with range.
    inten = np.clip(world.reflectivity[p] * (1.0 - 0.004 * r), 0, 1).astype(np.float32)
    points = (dirs * r[:, None]).astype(np.float32)
    label = np.where(ok, world.label[p], 0).astype(np.uint32)
    inst = np.where(ok, world.instance[p], 0).astype(np.uint32)
    return {
        "points": points[ok],
        "intensity": inten[ok],
        "label": label[ok],
        "instance": inst[ok],
        "range_image": r.reshape(H, W),
        "label_image": label.reshape(H, W),
        "instance_image": inst.reshape(H, W),
        "intensity_image": np.where(ok, inten, 0).reshape(H, W),
    }


def write_kitti(
    root: Path,
    sequence: str,
    sensor: SensorModel,
    n_frames: int,
    noise_m: float = 0.01,
    with_poses: bool = True,
    empty_frame: int | None = None,
) -> np.ndarray:
    """Write a SemanticKITTI-layout sequence of the world; returns the sensor poses (n, 4, 4)."""
    seq = Path(root) / "sequences" / sequence
    (seq / "velodyne").mkdir(parents=True, exist_ok=True)
    (seq / "labels").mkdir(exist_ok=True)
    T_vehicle_sensor = sensor.T_level_sensor()
    poses = trajectory(n_frames) @ T_vehicle_sensor
    for i in range(n_frames):
        scan = render(make_world(i), sensor, poses[i], noise_m, seed=i)
        pts = scan["points"]
        if empty_frame == i:
            pts = pts[:0]
        data = np.c_[pts, scan["intensity"][: len(pts)]].astype(np.float32)
        data.tofile(seq / "velodyne" / f"{i:06d}.bin")
        # Instance ids in the upper 16 bits, raw semantic id in the lower.
        label = (scan["instance"][: len(pts)] << 16) | scan["label"][: len(pts)]
        label.astype(np.uint32).tofile(seq / "labels" / f"{i:06d}.label")
    if with_poses:
        rows = poses[:, :3, :4].reshape(n_frames, 12)
        np.savetxt(seq / "poses.txt", rows, fmt="%.9f")
        (seq / "calib.txt").write_text("Tr: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    (seq / "times.txt").write_text("\n".join(f"{0.1 * i:.6f}" for i in range(n_frames)) + "\n")
    return poses


SRC_FRAMES = 12
TGT_FRAMES = 4


def config_text(
    src: Path, tgt: Path, out: Path, extra: str = "", workers: int = 1, chunk: int = 5
) -> str:
    """A pipelines.toml for the test world (``extra`` is appended: stage tables, ...)."""
    return f"""
default_pair = "a-to-b"
[run]
cache_dir = "{out / "cache"}"
shards_dir = "{out / "shards"}"
workers = {workers}
part_scans = {chunk}
[datasets.a]
format = "semantickitti"
root = "{src}"
sensor = "hdl64"
split = {{ train = ["00"] }}
[datasets.b]
format = "semantickitti"
root = "{tgt}"
sensor = "hdl32"
split = {{ train = ["00"] }}
[pairs.a-to-b]
source = "a"
target = "b"
{extra}
"""
