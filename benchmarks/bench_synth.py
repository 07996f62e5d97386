"""Synthetic-world speed: frames per second per sensor, raw Embree throughput, dynamic scenes.

Targets (issue 3) on this 2-core machine: >= 10 frames/s for hdl32 and >= 4 frames/s for hdl64
(simulating one native sweep: dynamic scene, ray cast, noise / drop / intensity, labels).
Also printed: the world build and static BVH time per sequence, the writers' time per frame,
the ground-truth time per frame, raw Embree rays/s on the world's static scene, and the two ways
of handling moving objects (a small dynamic scene per frame vs re-building one merged scene).
The machine is shared with other jobs: the load average is printed with the numbers.

    python benchmarks/bench_synth.py [--frames 20] [--sensors hdl64 hdl32 pandar64]
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
from embreex import mesh_construction, rtcore_scene

from adaptlps.preprocess.synth.api import frame_cuboids, scan_labels
from adaptlps.preprocess.synth.lidar import (
    SceneCaster,
    cast_scan,
    finish_scan,
    lidar_spec,
    sensor_pose,
    simulate_pair,
    simulate_scan,
)
from adaptlps.preprocess.synth.primitives import concat_meshes
from adaptlps.preprocess.synth.styles import STYLES
from adaptlps.preprocess.synth.world import build_world
from adaptlps.preprocess.synth.writers import WRITERS, FrameRecord, SequenceInfo
from adaptlps.shared.sensors import PRESETS

SETUPS = {
    "hdl64": ("suburban", "semantickitti", 0.1),
    "hdl32": ("urban", "nuscenes", 0.5),
    "pandar64": ("urban", "pandaset", 0.1),
}
TARGET_FPS = {"hdl64": 4.0, "hdl32": 10.0}


def _ms(values) -> str:
    return f"{1e3 * statistics.median(values):7.1f} ms"


def bench_sensor(name: str, frames: int, out: Path) -> dict:
    style, fmt, dt = SETUPS[name]
    spec = lidar_spec(PRESETS[name])
    t0 = time.perf_counter()
    world = build_world(STYLES[style], 7, frames, dt, 150.0)
    t_world = time.perf_counter() - t0
    t0 = time.perf_counter()
    caster = SceneCaster(world)
    caster.static.scene.run(np.zeros((1, 3), np.float32), np.ones((1, 3), np.float32))
    t_bvh = time.perf_counter() - t0
    dirs = spec.ray_directions()
    rng = np.random.default_rng(0)
    writer = WRITERS[fmt](out / name, spec, style)
    writer.begin_sequence(SequenceInfo(0, writer.sequence_names(1)[0], style, 0))
    gt = {g: lidar_spec(p) for g, p in PRESETS.items() if g != name}
    gt_dirs = {g: s.sensor.ray_directions() for g, s in gt.items()}
    # Warm-up (numba kernels compile or load from cache).
    caster.set_time(0.0)
    simulate_scan(caster, spec, sensor_pose(spec.sensor, world.ego.T_world_ego[0]), rng, dirs)
    t = {k: [] for k in ("dynamic", "cast", "finish", "labels", "write", "groundtruth", "frame")}
    points = []
    for f in range(frames):
        T_ego = world.ego.T_world_ego[f]
        T = sensor_pose(spec.sensor, world.ego.body(f))  # as generate_dataset: on the body
        a = time.perf_counter()
        caster._frame_t = None  # force the per-frame rebuild
        caster.set_time(float(world.ego.times_s[f]), T_ego[:3, 3], 200.0)
        b = time.perf_counter()
        hits = cast_scan(caster, spec, T, dirs)
        c = time.perf_counter()
        scan = finish_scan(hits, spec, T, dirs, rng)
        d = time.perf_counter()
        _, inst, mov = scan_labels(world, scan)
        e = time.perf_counter()
        cub = (
            frame_cuboids(world, float(world.ego.times_s[f]), T, spec.sensor.max_range_m)
            if fmt == "pandaset"
            else []
        )
        writer.write_frame(FrameRecord(f, float(world.ego.times_s[f]), T_ego, scan, inst, mov, cub))
        g = time.perf_counter()
        for gname, gspec in gt.items():
            simulate_pair(caster, gspec, sensor_pose(gspec.sensor, T_ego), rng, gt_dirs[gname])
        h = time.perf_counter()
        for key, val in zip(t, (b - a, c - b, d - c, e - d, g - e, h - g, e - a), strict=True):
            t[key].append(val)
        points.append(int(scan.valid.sum()))
    writer.end_sequence()
    writer.close()

    # Raw Embree on the static scene: the same rays, no attribute lookups.
    flat = np.ascontiguousarray(dirs.reshape(-1, 3))
    T = sensor_pose(spec.sensor, world.ego.T_world_ego[0])
    wd = np.ascontiguousarray(flat @ T[:3, :3].T.astype(np.float32))
    org = np.broadcast_to(T[:3, 3].astype(np.float32), wd.shape).copy()
    raw = []
    for _ in range(3):
        a = time.perf_counter()
        caster.static.scene.run(
            org, wd, dists=np.full(len(wd), spec.sensor.max_range_m, np.float32), output=1
        )
        raw.append(time.perf_counter() - a)

    # Alternative for moving objects: one scene holding static + dynamic, rebuilt per frame.
    merged_build = []
    for f in range(min(3, frames)):
        dyn, _ = world.dynamic_mesh(float(world.ego.times_s[f]))
        m = concat_meshes([world.static_mesh, dyn])
        a = time.perf_counter()
        sc = rtcore_scene.EmbreeScene()
        mesh_construction.TriangleMesh(sc, m.vertices.astype(np.float32), m.faces)
        sc.run(org[:1], wd[:1])
        merged_build.append(time.perf_counter() - a)

    fps = 1.0 / statistics.median(t["frame"])
    print(
        f"\n{name} ({style}, {fmt}): {spec.sensor.height} x {spec.azimuth_steps} rays, "
        f"{statistics.mean(points):.0f} points/scan"
    )
    print(
        f"  world build            {t_world:7.2f} s   ({world.static_mesh.n_faces} static "
        f"triangles, {len(world.actors)} actors)"
    )
    print(f"  static BVH             {t_bvh:7.2f} s   (once per sequence)")
    print(f"  dynamic scene / frame  {_ms(t['dynamic'])}")
    print(f"  cast (static+dynamic)  {_ms(t['cast'])}")
    print(f"  noise, drop, intensity {_ms(t['finish'])}")
    print(f"  labels                 {_ms(t['labels'])}")
    print(
        f"  simulate total         {_ms(t['frame'])}  = {fps:5.1f} frames/s"
        + (f"  (target >= {TARGET_FPS[name]:.0f})" if name in TARGET_FPS else "")
    )
    print(f"  write {fmt:13s}    {_ms(t['write'])}")
    print(f"  ground truth ({', '.join(gt)}) {_ms(t['groundtruth'])}")
    raw_rate = len(wd) / statistics.median(raw) / 1e6
    print(
        f"  raw Embree (static)    {1e3 * statistics.median(raw):7.1f} ms = {raw_rate:.2f} M rays/s"
    )
    print(
        f"  moving objects: small scene per frame {_ms(t['dynamic'])} + its cast share, "
        f"vs merged scene rebuilt per frame {_ms(merged_build)} (build alone)"
    )
    return {"fps": fps, "points": statistics.mean(points), "raw_mrays": raw_rate}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--sensors", nargs="+", default=list(SETUPS))
    args = parser.parse_args()
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.sensors:
            results[name] = bench_sensor(name, args.frames, Path(tmp))
    print(f"\nload average {os.getloadavg()[0]:.2f}")
    print("frames/s: " + ", ".join(f"{k} {v['fps']:.1f}" for k, v in results.items()))


if __name__ == "__main__":
    main()
