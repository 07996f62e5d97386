"""Toy shard stores: a ground plane, a wall, boxes as cars and pedestrians, in seconds.

For smoke tests and device checks (``scripts/gpu-check.sh``), where no preprocessed dataset is at
hand. Source (virtual) and target scans share the geometry generator but differ in intensity
scale (target = 0.5 x source + 0.1), like two sensors with different calibrations. The test
suite's ``shards_dir`` fixture is ``write_pair``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from adaptlps.shared.labels import CHALLENGE16
from adaptlps.shared.store import ShardWriter, atomic_store, shard_attrs

CAR = CHALLENGE16.index("car")
PEDESTRIAN = CHALLENGE16.index("pedestrian")
ROAD = CHALLENGE16.index("driveable_surface")
MANMADE = CHALLENGE16.index("manmade")
REFLECTIVITY = {ROAD: 0.2, MANMADE: 0.5, CAR: 0.8, PEDESTRIAN: 0.35}


def synthetic_scan(
    rng: np.random.Generator,
    H: int = 32,
    W: int = 256,
    intensity_scale: float = 1.0,
    intensity_offset: float = 0.0,
):
    """One range image with labels: (image (5,H,W), mask, semantic, instance)."""
    rows = np.arange(H)[:, None] * np.ones((1, W))
    horizon = int(H * 0.45)
    sem = np.where(rows >= horizon, ROAD, MANMADE).astype(np.uint8)
    rng_m = np.where(rows >= horizon, 40.0 - 35.0 * (rows - horizon) / (H - horizon), 25.0)
    inst = np.zeros((H, W), np.uint32)
    mask = rows >= int(H * 0.2)
    next_id = 1
    for cls, n, height, width, dist in (
        (CAR, 3, (6, 10), (18, 34), (8.0, 14.0)),
        (PEDESTRIAN, 1, (6, 9), (4, 7), (6.0, 9.0)),
    ):
        for _ in range(n):
            h = int(rng.integers(*height)) * H // 32
            w = int(rng.integers(*width))
            r0 = int(rng.integers(horizon - h // 2, horizon + 2))
            c0 = int(rng.integers(0, W - w))
            box = (slice(r0, min(r0 + h, H)), slice(c0, c0 + w))
            free = inst[box] == 0
            sem[box] = np.where(free, cls, sem[box])
            inst[box] = np.where(free, next_id, inst[box])
            rng_m[box] = np.where(free, rng.uniform(*dist), rng_m[box])
            next_id += 1
    azimuth = np.linspace(np.pi, -np.pi, W, endpoint=False)[None, :] * np.ones((H, 1))
    elevation = np.linspace(0.18, -0.45, H)[:, None] * np.ones((1, W))
    rng_m = rng_m + rng.normal(0, 0.05, (H, W))
    x = rng_m * np.cos(elevation) * np.cos(azimuth)
    y = rng_m * np.cos(elevation) * np.sin(azimuth)
    z = rng_m * np.sin(elevation)
    lut = np.zeros(CHALLENGE16.num_classes)
    lut[list(REFLECTIVITY)] = list(REFLECTIVITY.values())
    refl = lut[sem] + rng.normal(0, 0.03, (H, W))
    intensity = np.clip(refl * intensity_scale + intensity_offset, 0, 1)
    image = np.stack([rng_m, x, y, z, intensity]).astype(np.float32)
    image[:, ~mask] = 0
    sem[~mask] = 0
    inst[~mask] = 0
    return image, mask, sem, inst


def scan_points(rng, mask, sem, inst, image):
    """Per-point arrays: every valid pixel once, a few pixels twice, a few dropped points."""
    rows, cols = np.nonzero(mask)
    extra = rng.choice(len(rows), size=len(rows) // 10, replace=False)
    r = np.concatenate([rows, rows[extra], np.full(5, -1)])
    c = np.concatenate([cols, cols[extra], np.full(5, -1)])
    rr = np.concatenate(
        [image[0, rows, cols], image[0, rows[extra], cols[extra]] + 0.5, np.full(5, 200.0)]
    )
    s = np.concatenate([sem[rows, cols], sem[rows[extra], cols[extra]], np.full(5, ROAD)])
    i = np.concatenate([inst[rows, cols], inst[rows[extra], cols[extra]], np.zeros(5)])
    return r, c, rr.astype(np.float32), s, i


def write_store(
    path: Path,
    role: str,
    split: str,
    n: int,
    seed: int,
    H: int = 32,
    W: int = 256,
    label_space: str = "challenge16",
    with_points: bool | None = None,
    attrs: bool = True,
    pose_corrected: bool = True,
    intensity: tuple[float, float] | None = None,
    datasets: tuple[str, str] = ("synth-src", "synth-tgt"),
) -> Path:
    """Write a synthetic shard store (role target: intensities rescaled, per-point arrays)."""
    rng = np.random.default_rng(seed)
    with_points = (role == "target") if with_points is None else with_points
    scale, offset = intensity or ((0.5, 0.1) if role == "target" else (1.0, 0.0))
    meta = (
        shard_attrs(
            role=role,
            split=split,
            sensor={"name": f"test{H}", "height": H, "width": W},
            dataset={"source": datasets[0], "target": datasets[1]}.get(role, "synthetic"),
            source_dataset=datasets[0],
            target_dataset=datasets[1],
            label_space=label_space,
            pose_corrected=pose_corrected,
            sequences=["seq0"],
        )
        if attrs
        else {}
    )
    with atomic_store(path, meta) as group:
        writer = ShardWriter(group, n, H, W, with_points=with_points)
        for k in range(n):
            image, mask, sem, inst = synthetic_scan(rng, H, W, scale, offset)
            points = scan_points(rng, mask, sem, inst, image) if with_points else None
            writer.write(k, image, mask, sem, inst, frame=k, points=points)
        writer.close()
    return path


def write_pair(root: Path, n_train: int = 8, n_val: int = 4, source: bool = False) -> Path:
    """A shards folder: virtual/train, virtual/val, target/train, target/val (and raw source)."""
    root.mkdir(parents=True, exist_ok=True)
    write_store(root / "virtual_train.zarr", "virtual", "train", n_train, seed=1)
    write_store(root / "virtual_val.zarr", "virtual", "val", n_val, seed=2)
    write_store(root / "target_train.zarr", "target", "train", n_train, seed=3)
    write_store(root / "target_val.zarr", "target", "val", n_val, seed=4)
    if source:
        write_store(root / "source_train.zarr", "source", "train", n_train, seed=5, H=64)
        write_store(root / "source_val.zarr", "source", "val", n_val, seed=6, H=64)
    return root
