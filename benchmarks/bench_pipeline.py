"""Virtual-scan pipeline benchmarks: throughput end to end, per-stage cost, peak memory.

    python benchmarks/bench_pipeline.py throughput [--frames 200] [--workers 2]
        A synthetic kitti (hdl64, suburban) -> nuscenes (hdl32, urban) pair generated with
        adaptlps.preprocess.synth under data/bench/ (once), the whole ``virtual-scans`` run from
        an empty cache: virtual scans per second (amortised, map and everything else included),
        seconds per stage, peak memory of the processes; then every stage again in this process
        for its CPU milliseconds per scan.

    python benchmarks/bench_pipeline.py memory [--scans 4500]
        The static map of a KITTI-00-scale sequence (4,500 hdl64 scans, ~3.7 km with loops),
        scans synthesised on the fly (ground and building walls along a winding road, hit by
        the hdl64's 64 x 1900 rays), streamed through the map stage and written to a zarr store
        exactly as ``run_map`` does. Reports peak RSS: it should not grow with the scan count.

Numbers go to stdout (and --json FILE).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def cpu_seconds() -> float:
    """User + system CPU seconds of this process and its finished children."""
    s, c = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return s.ru_utime + s.ru_stime + c.ru_utime + c.ru_stime


def peak_rss_mb(who=resource.RUSAGE_SELF) -> float:
    return resource.getrusage(who).ru_maxrss / 1024.0


# --- throughput ----------------------------------------------------------------------------------


def bench_config(root: Path, out: Path, workers: int, chunk: int) -> Path:
    path = out / "pipelines.toml"
    path.write_text(
        f"""
default_pair = "kitti-to-nuscenes"
[run]
cache_dir = "{out / "cache"}"
shards_dir = "{out / "shards"}"
workers = {workers}
part_scans = {chunk}
[datasets.kitti]
format = "semantickitti"
root = "{root / "kitti"}"
sensor = "hdl64"
split = {{ train = "all" }}
[datasets.nuscenes]
format = "nuscenes"
root = "{root / "nuscenes"}"
sensor = "hdl32"
split = {{ train = "all" }}
[pairs.kitti-to-nuscenes]
source = "kitti"
target = "nuscenes"
"""
    )
    return path


def ensure_data(root: Path, frames: int, target_frames: int) -> None:
    from adaptlps.preprocess.synth.api import generate_dataset

    stamp = root / f"frames-{frames}-{target_frames}.done"
    if stamp.exists():
        return
    shutil.rmtree(root, ignore_errors=True)
    t = time.perf_counter()
    generate_dataset(
        root / "kitti",
        style="suburban",
        sensor="hdl64",
        format="semantickitti",
        sequences=1,
        frames=frames,
        seed=11,
    )
    generate_dataset(
        root / "nuscenes",
        style="urban",
        sensor="hdl32",
        format="nuscenes",
        sequences=1,
        frames=target_frames,
        seed=12,
    )
    stamp.write_text(f"{time.perf_counter() - t:.1f} s\n")


def throughput(args) -> dict:
    from adaptlps.preprocess.config import load_config
    from adaptlps.preprocess.executor import make_executor
    from adaptlps.preprocess.runner import Pipeline

    root = REPO / "data" / "bench"
    ensure_data(root, args.frames, args.target_frames)
    out = Path(tempfile.mkdtemp(prefix="adaptlps-bench-"))
    try:
        cfg = load_config(bench_config(root, out, args.workers, args.chunk))
        cpu0 = cpu_seconds()
        t0 = time.perf_counter()
        with make_executor(cfg.run.workers) as ex:
            report = Pipeline(cfg, ex, progress=False).virtual_scans(cfg.pair())
        total = time.perf_counter() - t0
        cpu = cpu_seconds() - cpu0  # the pool's workers have exited: their time is counted
        children = peak_rss_mb(resource.RUSAGE_CHILDREN)
        result = {
            "scans": args.frames,
            "workers": args.workers,
            "total_s": total,
            "virtual_scans_per_s": args.frames / total,
            # The machine is shared: CPU seconds (all processes) are what the run cost, and
            # on idle cores a well-overlapped run takes about cpu_s / cores.
            "cpu_s": cpu,
            "cpu_ms_per_virtual_scan": cpu * 1000 / args.frames,
            "idle_machine_estimate_scans_per_s": args.frames / (cpu / max(args.workers, 1)),
            "stage_wall_s": report.seconds,
            "peak_rss_parent_mb": peak_rss_mb(),
            "peak_rss_worker_mb": children,
            "cpu_count": os.cpu_count(),
            "load_avg_1min": os.getloadavg()[0],
        }
        result["stage_cpu_ms_per_scan"] = stage_cpu(cfg, args.frames)
    finally:
        shutil.rmtree(out, ignore_errors=True)
    return result


def stage_cpu(cfg, n_virtual: int) -> dict:
    """Each stage once more, serially in this process, from its inputs: CPU ms per scan."""
    from adaptlps.preprocess.runner import Pipeline, virtual_sensor
    from adaptlps.preprocess.stages import aggregate, intensity, mesh, poses, raycast, shards

    p = Pipeline(cfg.with_run(workers=1), progress=False)
    pair = cfg.pair()
    src_jobs = [j for js in p.jobs(cfg.dataset(pair.source), pair.stages).values() for j in js]
    tgt_jobs = [j for js in p.jobs(cfg.dataset(pair.target), pair.stages).values() for j in js]
    target = virtual_sensor(p, pair)
    vjobs = [j.with_target(target) for j in src_jobs]
    out = {}

    def timed(name, fn, jobs, spec_fn, n):
        for j in jobs:
            shutil.rmtree(spec_fn(j).path, ignore_errors=True)
        c = time.process_time()
        for j in jobs:
            fn(j)
        out[name] = (time.process_time() - c) * 1000 / max(n, 1)

    n_src = sum(j.n_scans for j in src_jobs)
    timed("pose (source)", poses.run_pose, src_jobs, poses.pose_spec, n_src)
    timed("map", aggregate.run_map, src_jobs, aggregate.map_spec, n_src)
    timed("mesh", mesh.run_mesh, src_jobs, mesh.mesh_spec, n_src)
    raycast._SCENES.clear()
    timed("raycast", raycast.run_raycast, vjobs, raycast.raycast_spec, n_virtual)
    timed("intensity", intensity.run_intensity, vjobs, intensity.intensity_spec, n_virtual)
    sj = shards.ShardJob(
        "virtual",
        "train",
        cfg.dataset(pair.source),
        tuple(vjobs),
        cfg.run.shards_dir,
        True,
        pair.source,
        pair.target,
    )
    shutil.rmtree(sj.path, ignore_errors=True)
    c = time.process_time()
    shards.run_shards(sj)
    out["shards (virtual)"] = (time.process_time() - c) * 1000 / n_virtual
    n_tgt = sum(j.n_scans for j in tgt_jobs)
    timed("pose (target)", poses.run_pose, tgt_jobs, poses.pose_spec, n_tgt)
    out["sum (source side, per virtual scan)"] = sum(v for k, v in out.items() if "target" not in k)
    return out


# --- memory ---------------------------------------------------------------------------------------


def kitti00_trajectory(n: int) -> np.ndarray:
    """(n, 3) positions: a ~3.7 km drive around a 600 m x 400 m block and back over half of it."""
    loop = np.array(
        [[0, 0], [600, 0], [600, 400], [0, 400], [0, 0], [600, 0], [600, 200], [0, 200], [0, 0]],
        float,
    )
    seg = np.linalg.norm(np.diff(loop, axis=0), axis=1)
    s = np.linspace(0, seg.sum() * 0.999, n)
    k = np.searchsorted(np.cumsum(seg), s, side="right")
    start = np.r_[0, np.cumsum(seg)][k]
    a, b = loop[k], loop[k + 1]
    xy = a + (b - a) * ((s - start) / seg[k])[:, None]
    return np.c_[xy, np.zeros(n)]


def synthetic_scan(position: np.ndarray, heading: np.ndarray, rays: np.ndarray, rng) -> tuple:
    """Points of a road corridor: ground (z = -1.73) and walls 10 m either side, up to 12 m."""
    # Rays in a frame aligned with the road: x along it, y across.
    d = rays
    t_ground = np.where(d[:, 2] < -1e-3, 1.73 / np.maximum(-d[:, 2], 1e-9), np.inf)
    off = 10.0 + 2.0 * np.sin(position[0] / 37.0 + position[1] / 53.0)  # facades vary
    t_wall = np.where(np.abs(d[:, 1]) > 1e-3, off / np.maximum(np.abs(d[:, 1]), 1e-9), np.inf)
    wall_z = t_wall * d[:, 2]
    t_wall = np.where((wall_z > -1.73) & (wall_z < 10.3), t_wall, np.inf)
    t = np.minimum(t_ground, t_wall)
    ok = t < 80.0
    t = t[ok] + rng.normal(0, 0.02, ok.sum())
    pts = d[ok] * t[:, None]
    sem = np.where(t_ground[ok] <= t_wall[ok], 11, 15).astype(np.uint8)
    c, s = heading
    R = np.array([[c, -s], [s, c]])
    pts[:, :2] = pts[:, :2] @ R.T  # into the sensor frame (x forward along the heading = road)
    return pts.astype(np.float32), rng.random(len(pts), dtype=np.float32), sem


def memory(args) -> dict:
    """Runs in a fresh process: peak RSS is this process's."""
    import zarr

    from adaptlps.preprocess.config import MapConfig
    from adaptlps.preprocess.stages.aggregate import StaticPoints, write_static_map
    from adaptlps.shared.sensors import preset

    n = args.scans
    pos = kitti00_trajectory(n)
    # A road frame per scan: heading along the trajectory, sensor 1.73 m up (points are
    # sensor-frame; the map frame is the trajectory's, with the road at z = -1.73 there).
    heading = np.gradient(pos[:, :2], axis=0)
    heading /= np.maximum(np.linalg.norm(heading, axis=1, keepdims=True), 1e-9)
    sensor = preset("hdl64").with_(width=1900)  # ~122k rays, like an HDL-64E sweep
    rays = sensor.ray_directions().reshape(-1, 3).astype(np.float64)
    rng = np.random.default_rng(0)
    cfg = MapConfig()

    def scans():
        for i in range(n):
            c, s = heading[i]
            T = np.eye(4)
            T[:2, :2] = [[c, -s], [s, c]]
            T[:3, 3] = pos[i]
            pts, inten, sem = synthetic_scan(pos[i], (1.0, 0.0), rays, rng)
            yield StaticPoints(pts, inten, sem, np.zeros(len(pts), np.uint32), T)
            if i % 500 == 0:
                print(f"  scan {i}/{n}: peak RSS {peak_rss_mb():.0f} MB", flush=True)

    tmp = Path(tempfile.mkdtemp(prefix="adaptlps-mem-"))
    try:
        t = time.perf_counter()
        group = zarr.open_group(str(tmp / "map.zarr"), mode="w")
        stats = write_static_map(group, scans(), pos, pos[0], cfg, 1.0, tmp / "spill")
        seconds = time.perf_counter() - t
        size = sum(f.stat().st_size for f in (tmp / "map.zarr").rglob("*") if f.is_file())
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return {
        "scans": n,
        "trajectory_km": float(np.linalg.norm(np.diff(pos[:, :2], axis=0), axis=1).sum() / 1000),
        "points_per_scan": stats["n_points"] / n,
        "voxels": stats["n_voxels"],
        "tiles": stats["n_tiles"],
        "parked_tiles": stats["parked_tiles"],
        "peak_open_entries": stats["peak_entries"],
        "seconds": seconds,
        "scans_per_s": n / seconds,
        "store_mb": size / 2**20,
        "peak_rss_mb": peak_rss_mb(),
    }


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = ap.add_subparsers(dest="what", required=True)
    t = sub.add_parser("throughput")
    t.add_argument("--frames", type=int, default=200)
    t.add_argument("--target-frames", type=int, default=20)
    t.add_argument("--workers", type=int, default=2)
    t.add_argument("--chunk", type=int, default=25)
    t.add_argument("--json", default=None)
    m = sub.add_parser("memory")
    m.add_argument("--scans", type=int, default=4500)
    m.add_argument("--json", default=None)
    m.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.what == "memory" and not args.child:
        # A fresh process, so the peak RSS is the map stage's alone.
        cmd = [sys.executable, __file__, "memory", "--scans", str(args.scans), "--child"] + (
            ["--json", args.json] if args.json else []
        )
        sys.exit(subprocess.call(cmd))
    result = throughput(args) if args.what == "throughput" else memory(args)
    print(json.dumps(result, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
