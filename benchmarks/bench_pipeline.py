"""Virtual-scan pipeline benchmarks: throughput end to end, per-stage cost, peak memory.

    python benchmarks/bench_pipeline.py throughput [--frames 200] [--workers 2]
        A synthetic kitti (hdl64, suburban) -> nuscenes (hdl32, urban) pair generated with
        adaptlps.preprocess.synth under data/bench/ (once), the whole ``virtual-scans`` run from
        an empty cache: virtual scans per second (amortised, map and everything else included),
        seconds per stage, peak memory of the processes (each one's, and the sum of all of them
        at once, sampled); then every stage again in this process for its CPU milliseconds per
        scan (--skip-stage-cpu leaves that out).

        Measured (2 cores, nothing else running; 6c4a6b3): 4.89 virtual scans/s, 365 CPU-ms a
        virtual scan; per stage, serially, CPU-ms a scan: pose 51.5 (source) and 36.6 (target),
        map 65.3, mesh 43.9 (Qhull's Delaunay about 70% of it), raycast 67.6, intensity 29.0,
        shards 16.0. After the compiled road-plane candidates and RANSAC scoring (8f6219a) the
        pose stage took 24.6 and 26.5 in a run whose unchanged stages ran 1.5x slower (the
        machine's speed drifts); no end-to-end figure of it is comparable.

        Measured on another 2-core machine (AVX-512, nothing else running; 2d3eb17): 8.77
        virtual scans/s, 203 CPU-ms a virtual scan (peak of all processes 2.15 GB); per stage,
        CPU-ms a scan: pose 11.1 (source) and 9.7 (target), map 41.8, mesh 24.0, raycast 44.6
        (Embree's cast about 13 of it: 2.4-2.7 M rays/s on one thread), intensity 16.1,
        shards 11.0.

        Measured on a third 2-core machine (AMD EPYC, the training benchmark stopped for the
        run; b291432): 6.72 virtual scans/s, 256 CPU-ms a virtual scan (peak of all processes
        2.16 GB); per stage, CPU-ms a scan: pose 19.0 (source) and 11.7 (target), map 39.4,
        mesh 28.3, raycast 52.3, intensity 18.8, shards 11.3 (169 in all), so a third of the
        end-to-end cost lies outside the stage functions: each process's imports take 1.7
        CPU-s (open3d alone 0.73, its plotly visualisation 0.29), which 200 scans amortise to
        about 25 ms a scan over three processes; the rest (the source and target shards, which
        the per-stage list leaves out, the planning, two processes sharing the caches) is not
        broken down here.

        Ray casting with Embree called directly (``[raycast] backend = "embree"``, the default
        since 2026-12-23) against Open3D, five runs of each interleaved on one machine whose
        speed drifted by 30% between runs (2 cores; a short script of ours shared them during one
        of the embree runs): best 7.33 ->
        8.23 virtual scans/s, 240 -> 211 CPU-ms a virtual scan (medians 6.51 -> 7.18 and 273 ->
        244); peak of all processes 2.11-2.21 -> 1.92-1.97 GB. (``--backend open3d`` runs the
        old one.)

        With square surfels as Embree quads, the normals' sector pass from a buffer, readers kept
        per process and part readers that read only their part (c403621) against 99c6c2a, three
        runs of each interleaved (2 cores, nothing else running): best 7.38 -> 8.14 virtual
        scans/s, 236 -> 216 CPU-ms a virtual scan (medians 6.99 -> 8.05 and 251 -> 223); peak of
        all processes 1.60-1.63 -> 1.11-1.45 GB.

    python benchmarks/bench_pipeline.py throughput --frames 4500 --skip-stage-cpu
        The same end to end on a KITTI-00-length sequence of the synthetic world: the peak of
        all processes at once is what a 2-worker ``virtual-scans`` needs (target <= 12 GB).

        Measured (2 cores shared with other jobs, load 2.5-6): 4,500 suburban hdl64 scans ->
        hdl32, peak of all processes at once 4.24 GB (main process 1.95 GB, a worker 1.86 GB).
        The run's times are not a throughput figure: the machine was shared, and the code of the
        pose stage changed while it ran, so the main process (started before) recomputed the
        workers' raycast and intensity parts itself; its peak includes that work.

        Again on 2026-12-23 (2 cores, nothing else running; the data generated in 1,144 s):
        at 990c571, 8.16 virtual scans/s, 220 CPU-ms a virtual scan, peak of all processes
        2.86 GB (main process 0.94 GB, a worker 1.24 GB). Per stage, serially (``stage_cpu``),
        CPU-ms a scan: pose 16.0 (source) and 19.3 (target), map 40.1, mesh 16.2, raycast 62.5,
        intensity 45.1, shards 13.1: raycast and intensity cost 1.5-2x their 200-scan figures
        because every part task read every part's offsets of its input stores and opened the
        sequence's reader again (both grow with the sequence). With part readers that read only
        their part and readers kept per process (c403621): 10.84 virtual scans/s, 165 CPU-ms a
        virtual scan, peak of all processes 2.65 GB (main 0.24 GB, a worker 1.27 GB). The map
        stage, one task per sequence, then takes 176 s of the 415 s, and the virtual shards, one
        task per split after the last intensity part, about a minute at the end.

        On 2026-12-24 (2 cores, nothing else running), one run of each back to back: 4c9ee81
        428.3 s, 10.51 virtual scans/s, 171.3 CPU-ms a virtual scan (peak of all processes
        2.62 GB); with the map's tiles finished on helper threads and its scans read ahead,
        ``row_norms``, the unfolded rings in numba and lz4 for float arrays (008d98a)
        387.9 s, 11.60 virtual scans/s, 155.3 CPU-ms (2.84 GB). The run's own CPU per stage
        (``stage_cpu_ms_per_virtual_scan_in_run``, from ``Report.cpu_seconds``): pose 14.0,
        map 39.2, mesh 15.8, raycast 37.0, intensity 17.3, shards 30.5 (all three stores; the
        source store, 64x1024 images of scans read with their unfolded rings, is most of it:
        at 8bdc20b the shards took 42.6, the virtual store alone about 11). The run is
        CPU-bound (155 CPU-ms at 2 cores is 12.9 scans/s): the map on a second core shortens
        the map stage (180.6 -> 130.4 s of wall clock here) but the source shards and the mesh
        parts already filled that core, so only less CPU makes it faster. At 64845c9 (a scan's
        road candidates found once), one run more: 399.5 s, 11.26 virtual scans/s, 157.1
        CPU-ms; the pose stage 11.3 CPU-ms (14.0), while the unchanged map, mesh and intensity
        stages took 5-11% more than in the run before (the machine's speed drifts).

    python benchmarks/bench_pipeline.py memory [--scans 4500]
        The static map of a KITTI-00-scale sequence (4,500 hdl64 scans, ~3.7 km with loops),
        scans synthesised on the fly (ground and building walls along a winding road, hit by
        the hdl64's 64 x 1900 rays), streamed through the map stage and written to a zarr store
        exactly as ``run_map`` does. Reports peak RSS: it should not grow with the scan count.

    python benchmarks/bench_pipeline.py memory --world dense [--scans 4500]
        The same trajectory at real density: hedges and tree crowns (volumes: every scan's
        returns land at other depths inside them, so their voxels keep growing), parked cars
        along both curbs (static instances, in the map), facades. Three fresh processes, as a
        2-worker ``virtual-scans`` holds them: the map stage over every scan (one worker's
        peak), then the ray-casting scene of the densest ``scene_block_m`` block of that map,
        built and cast into the way a raycast worker does, twice in a row through the scene
        cache (two neighbouring blocks: the peak of a block change), and the main process of a
        ``virtual-scans`` run (``throughput``'s ``peak_rss_parent_mb``, measured there).
        The sum of the worst concurrent pair of workers plus the main process is what a
        2-worker run needs; the target is <= 12 GB.

        Measured (2 cores, load 4.5-5.5): 4,500 scans, 3.6 km, 120k points a scan, 47.2 M
        voxels in 124 tiles, map stage peak 1.49 GB; the densest block scene 10.5 M voxels,
        20.9 M triangles, 3.97 GB at its peak through a block change (5.66 GB when the scene
        cache built the new scene before evicting the old). 2 x 3.97 + 0.37 (main) = 8.3 GB.

        Again on 2026-12-23, the same map (4,500 scans, 47.2 M voxels; map stage peak 1.46 GB),
        the surfels now written straight into one vertex and one index array: the densest
        block scene (20.9 M triangles) peaks at 3.31 GB with the direct Embree backend (built
        and cast into in 17.5 s, the neighbouring block in 14.5 s) and 3.50 GB with Open3D
        (29.0 s, 20.2 s). Before that change the direct backend, which builds its BVH at once
        while the per-tile pieces and their concatenation were still held, peaked at 4.77 GB.
        2 x 3.31 + 0.37 (main) = 7.0 GB (``--backend open3d`` measures the other). With the
        blocks built as the stage builds them (``raycast.block_scene``: instances of per-tile
        scenes, each tile built once while blocks reach it): the densest block 16.0 s and
        2.79 GB at its peak, the neighbouring block 1.4 s (it reuses the tiles they share), so
        2 x 2.79 + 0.37 = 6.0 GB. With each square surfel one Embree quad instead of two
        triangles (10.5 M faces): the densest block 11.0 s and 2.19 GB at its peak, the
        neighbouring block 0.87 s, so 2 x 2.19 + 0.37 = 4.8 GB. With the map's finished tiles
        reduced on two helper threads (8bdc20b), the map stage of this world takes 216 s instead
        of 348 (the same 47.2 M voxels, bit for bit) and peaks at 1.81 GB instead of 1.46 (tiles
        in flight): below a scene worker's 2.19, so the 2-worker need stays 4.8 GB.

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


def bench_config(
    root: Path, out: Path, workers: int, chunk: int, backend: str | None = None
) -> Path:
    path = out / "pipelines.toml"
    raycast = f'[raycast]\nbackend = "{backend}"' if backend else ""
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
{raycast}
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
        cfg = load_config(bench_config(root, out, args.workers, args.chunk, args.backend))
        cpu0 = cpu_seconds()
        t0 = time.perf_counter()
        with TreeRss() as tree, make_executor(cfg.run.workers) as ex:
            report = Pipeline(cfg, ex, progress=False).virtual_scans(cfg.pair())
        total = time.perf_counter() - t0
        cpu = cpu_seconds() - cpu0  # the pool's workers have exited: their time is counted
        children = peak_rss_mb(resource.RUSAGE_CHILDREN)
        result = {
            "scans": args.frames,
            "workers": args.workers,
            "backend": cfg.pair().stages.raycast.backend,
            "total_s": total,
            "virtual_scans_per_s": args.frames / total,
            # The machine is shared: CPU seconds (all processes) are what the run cost, and
            # on idle cores a well-overlapped run takes about cpu_s / cores.
            "cpu_s": cpu,
            "cpu_ms_per_virtual_scan": cpu * 1000 / args.frames,
            "idle_machine_estimate_scans_per_s": args.frames / (cpu / max(args.workers, 1)),
            "stage_wall_s": report.seconds,
            # The CPU each stage's tasks cost in the run itself (every process), per virtual scan.
            "stage_cpu_ms_per_virtual_scan_in_run": {
                k: v * 1000 / args.frames for k, v in report.cpu_seconds.items()
            },
            "peak_rss_parent_mb": peak_rss_mb(),
            "peak_rss_worker_mb": children,
            # What the run held at once (main process and workers), sampled every 0.5 s.
            "peak_rss_all_processes_mb": tree.peak_mb,
            "cpu_count": os.cpu_count(),
            "load_avg_1min": os.getloadavg()[0],
        }
        if not args.skip_stage_cpu:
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
    vjobs = [j.with_virtual_sensor(target) for j in src_jobs]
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
    raycast.clear_scenes()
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


def _face_hit(t, d, s, lo_hi, period, length, gaps=False):
    """t where rays meet a face at ray parameter ``t`` (inf: behind or missed).

    The face lies on a lattice along x (world position ``s`` + x): slots ``period`` apart,
    ``length`` long, every fifth slot empty when ``gaps``; ``lo_hi`` bounds the coordinate the
    face spans besides x ((axis, lo, hi)).
    """
    axis, lo, hi = lo_hi
    with np.errstate(invalid="ignore"):
        t = np.where(np.isfinite(t), t, -1.0)
        x = s + t * d[:, 0]
        c = t * d[:, axis]
        slot = np.floor(x / period)
        ok = (t > 0) & (x - slot * period < length) & (c >= lo) & (c <= hi)
    if gaps:
        ok &= (slot.astype(np.int64) * 7919) % 5 != 0
    return np.where(ok, t, np.inf), slot


def dense_scan(s: float, rays: np.ndarray, rng) -> tuple:
    """Points of a dense street at distance ``s`` along the trajectory (road frame, x along it).

    Ground (road, sidewalk beyond |y| > 4), facades 11-15 m either side, parked cars along both
    curbs (a 4.4 m box every 6 m, a fifth of the slots empty; static instances), hedges in
    front of the facades (40 m of every 50) and tree crowns over the sidewalks every 12 m.
    Hedges and crowns are volumes: a ray entering one stops at an exponentially distributed
    depth inside (foliage), so every scan puts its returns elsewhere in them, as real
    vegetation does. Faces are intersected analytically, O(rays) per face.
    """
    d = rays
    R = len(d)
    off = 13.0 + 2.0 * np.sin(s / 37.0)
    with np.errstate(divide="ignore"):
        down = np.where(d[:, 2] < -1e-3, 1.0 / np.maximum(-d[:, 2], 1e-9), np.inf)
        side = np.where(np.abs(d[:, 1]) > 1e-3, 1.0 / np.maximum(np.abs(d[:, 1]), 1e-9), np.inf)
    t_g = 1.73 * down
    t_w = off * side
    t_w = np.where(t_w * d[:, 2] < 10.3, t_w, np.inf)
    best = np.minimum(t_g, t_w)
    sem = np.where(t_g <= t_w, 11, 15).astype(np.uint8)
    inst = np.zeros(R, np.uint32)
    # Parked cars (z -1.58..-0.25, |y| 4.6..6.4): the face towards the road and the roof.
    t_side, slot = _face_hit(4.6 * side, d, s, (2, -1.58, -0.25), 6.0, 4.4, gaps=True)
    t_roof, slot_r = _face_hit(0.25 * down, d, s, (1, -6.4, 6.4), 6.0, 4.4, gaps=True)
    t_roof = np.where(np.abs(t_roof * d[:, 1]) >= 4.6, t_roof, np.inf)
    roof = t_roof < t_side
    t_car = np.where(roof, t_roof, t_side)
    car = t_car < best
    best = np.where(car, t_car, best)
    sem[car] = 4
    k = np.where(roof, slot_r, slot)[car].astype(np.int64)
    inst[car] = (1000 + 2 * k + (d[car, 1] > 0)).astype(np.uint32)
    # Hedges (z -1.73..-0.2, |y| from off - 2.2 to the facade): front face and top.
    t_front, _ = _face_hit((off - 2.2) * side, d, s, (2, -1.73, -0.2), 50.0, 40.0)
    t_top, _ = _face_hit(1.53 * down, d, s, (1, -off, off), 50.0, 40.0)
    t_top = np.where(np.abs(t_top * d[:, 1]) >= off - 2.2, t_top, np.inf)
    t_in = np.minimum(t_front, t_top)
    # Tree crowns: spheres (r = 2.5 m, centre 2.5 m above the sensor) at |y| = off - 3.5, every
    # 12 m: each ray tests the crowns of the slots around where it crosses their line.
    for sign in (1.0, -1.0):
        yc = sign * (off - 3.5)
        with np.errstate(divide="ignore", invalid="ignore"):
            t_line = np.where(d[:, 1] * sign > 1e-3, yc / d[:, 1], np.nan)
        slot = np.floor((s + t_line * d[:, 0] - 6.0) / 12.0)
        for ds in (-1.0, 0.0, 1.0):
            cx = (slot + ds) * 12.0 + 6.0 - s
            b = d[:, 0] * cx + d[:, 1] * yc + d[:, 2] * 2.5
            disc = b**2 - (cx**2 + yc**2 + 2.5**2 - 6.25)
            with np.errstate(invalid="ignore"):
                hit = (disc > 0) & (b > 0)
            enter = np.where(hit, b - np.sqrt(np.where(hit, disc, 0.0)), np.inf)
            t_in = np.minimum(t_in, enter)
    t_v = t_in + rng.exponential(0.4, R)
    veg = t_v < best
    best = np.where(veg, t_v, best)
    sem[veg] = 16
    inst[veg] = 0
    ok = best < 80.0
    t = best[ok] + rng.normal(0, 0.02, ok.sum())
    pts = (d[ok] * t[:, None]).astype(np.float32)
    return pts, rng.random(len(pts), dtype=np.float32), sem[ok], inst[ok]


def memory(args) -> dict:
    """Runs in a fresh process: peak RSS is this process's (the map stage's worker)."""
    import zarr

    from adaptlps.preprocess.config import MapConfig
    from adaptlps.preprocess.stages.aggregate import StaticPoints, write_static_map
    from adaptlps.shared.sensors import preset

    n = args.scans
    pos = kitti00_trajectory(n)
    # Distance along the trajectory: what stays put in the dense world (cars, trees).
    along = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(pos[:, :2], axis=0), axis=1))]
    # A road frame per scan: heading along the trajectory, sensor 1.73 m up (points are
    # sensor-frame; the map frame is the trajectory's, with the road at z = -1.73 there).
    heading = np.gradient(pos[:, :2], axis=0)
    heading /= np.maximum(np.linalg.norm(heading, axis=1, keepdims=True), 1e-9)
    sensor = preset("hdl64").with_(width=1900)  # ~122k rays, like an HDL-64E sweep
    rays = sensor.ray_directions().reshape(-1, 3).astype(np.float64)
    rng = np.random.default_rng(0)
    cfg = MapConfig()
    dense = args.world == "dense"

    def scans():
        for i in range(n):
            c, s = heading[i]
            T = np.eye(4)
            T[:2, :2] = [[c, -s], [s, c]]
            T[:3, 3] = pos[i]
            if dense:
                pts, inten, sem, inst = dense_scan(along[i], rays, rng)
            else:
                pts, inten, sem = synthetic_scan(pos[i], (1.0, 0.0), rays, rng)
                inst = np.zeros(len(pts), np.uint32)
            yield StaticPoints(pts, inten, sem, inst, T)
            if i % 500 == 0:
                print(f"  scan {i}/{n}: peak RSS {peak_rss_mb():.0f} MB", flush=True)

    tmp = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="adaptlps-mem-"))
    tmp.mkdir(parents=True, exist_ok=True)
    shutil.rmtree(tmp / "map.zarr", ignore_errors=True)
    try:
        t = time.perf_counter()
        group = zarr.open_group(str(tmp / "map.zarr"), mode="w")
        # As run_map: the source sensor's beam table sizes the surfels of sparse stretches.
        stats = write_static_map(
            group, scans(), pos, pos[0], cfg, 1.0, tmp / "spill", preset("hdl64")
        )
        seconds = time.perf_counter() - t
        size = sum(f.stat().st_size for f in (tmp / "map.zarr").rglob("*") if f.is_file())
    finally:
        if not args.keep:
            shutil.rmtree(tmp, ignore_errors=True)
    return {
        "world": args.world,
        "scans": n,
        "trajectory_km": float(along[-1] / 1000),
        "points_per_scan": stats["n_points"] / n,
        "voxels": stats["n_voxels"],
        "tiles": stats["n_tiles"],
        "parked_tiles": stats["parked_tiles"],
        "peak_open_entries": stats["peak_entries"],
        "seconds": seconds,
        "scans_per_s": n / seconds,
        "store_mb": size / 2**20,
        "peak_rss_mb": peak_rss_mb(),
        "cpu_count": os.cpu_count(),
        "load_avg_1min": os.getloadavg()[0],
    }


class TreeRss:
    """The peak of this process's and all its descendants' summed resident sets, sampled.

    ``ru_maxrss`` gives each process's own peak, not what they held at the same moment; a pool
    of workers needs the concurrent sum. Sampled every ``every_s`` from /proc (Linux).
    """

    def __init__(self, every_s: float = 0.5):
        import threading

        self.every_s, self.peak_mb, self._stop = every_s, 0.0, threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()

    def _run(self) -> None:
        while not self._stop.wait(self.every_s):
            self.peak_mb = max(self.peak_mb, sum(map(_rss_mb, _tree(os.getpid()))))


def _tree(pid: int) -> list[int]:
    """pid and its descendants (from /proc/*/stat's parent field)."""
    parent = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                parent[int(d.name)] = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
    out, frontier = [pid], {pid}
    while frontier:
        frontier = {c for c, p in parent.items() if p in frontier}
        out += frontier
    return out


def _rss_mb(pid: int) -> float:
    try:
        with open(f"/proc/{pid}/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, IndexError, ValueError):
        return 0.0


def current_rss_mb() -> float:
    """This process's resident set now (not its peak)."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def scene_memory(args) -> dict:
    """A raycast worker's peak on the map ``memory --keep`` wrote: its densest block scenes.

    Runs in a fresh process. The blocks are those of the trajectory (``scene_block``); the two
    with the most voxels within reach that lie next to each other are built one after the
    other through a ``SceneCache(1)`` (as ``_compute_part`` does when the trajectory crosses
    into the next block), each cast into by one hdl32 scan (Embree builds its BVH at the
    first cast).
    """
    import zarr

    from adaptlps.preprocess.config import RaycastConfig
    from adaptlps.preprocess.stages import raycast
    from adaptlps.preprocess.stages.aggregate import TILE_FIELDS, StaticMap
    from adaptlps.shared.sensors import preset

    base_rss = current_rss_mb()
    static_map = StaticMap(zarr.open_group(str(Path(args.keep) / "map.zarr"), mode="r"))
    cfg = RaycastConfig(**({"backend": args.backend} if args.backend else {}))
    sensor = preset("hdl32")
    reach = sensor.max_range_m + cfg.surfel_max_m
    pos = static_map.group["positions"][:]
    blocks = sorted({raycast.scene_block(p, cfg.scene_block_m) for p in pos})
    off = static_map._offset
    sizes = {}
    for b in blocks:
        ids = raycast.tiles_for_block(static_map, b, cfg.scene_block_m, reach)
        sizes[b] = int(sum(off[k + 1] - off[k] for k in ids))
    # The densest block, and its densest neighbour on the trajectory.
    first = max(sizes, key=sizes.get)
    near = [b for b in sizes if b != first and max(abs(b[0] - first[0]), abs(b[1] - first[1])) == 1]
    order = [first] + ([max(near, key=sizes.get)] if near else [])
    cache = raycast.SceneCache(1)
    dirs = sensor.ray_directions().reshape(-1, 3)
    out = {"blocks": len(blocks), "load_avg_1min": os.getloadavg()[0]}
    static = None
    for k, b in enumerate(order):
        ids = raycast.tiles_for_block(static_map, b, cfg.scene_block_m, reach)
        t = time.perf_counter()

        def build(b=b):  # as the stage builds it (per-tile scenes reused with Embree)
            return raycast.block_scene(
                static_map, b, cfg, sensor.max_range_m, "challenge16", str(args.keep)
            )

        static = None  # as _compute_part: no reference to the old scene while the cache evicts
        static = cache.get(b, build)
        centre = (np.array(b, float)) * cfg.scene_block_m
        o = np.broadcast_to(np.r_[centre, 0.0].astype(np.float32), dirs.shape)
        static.scene.cast(o, dirs)
        out["backend"] = cfg.backend
        out[f"block_{k}"] = {
            "block": list(b),
            "tiles": len(ids),
            "voxels": sizes[b],
            "faces": int(static.scene.n_faces),
            "surfels": int(len(static.semantic)),
            "build_and_first_cast_s": time.perf_counter() - t,
            "rss_after_mb": current_rss_mb(),
            "peak_rss_mb": peak_rss_mb(),
        }
        print(f"  block {b}: {out[f'block_{k}']}", flush=True)
    out["rss_before_mb"] = base_rss
    out["peak_rss_mb"] = peak_rss_mb()
    decoded = sum(
        np.asarray(getattr(t, name)).nbytes
        for t in static_map._cache.values()
        for name, _, _ in TILE_FIELDS
    )
    out["decoded_tiles_mb"] = decoded / 2**20
    return out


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
    t.add_argument("--backend", default=None, help="[raycast] backend (default: the code's)")
    t.add_argument(
        "--skip-stage-cpu", action="store_true", help="only the run (e.g. --frames 4500 for memory)"
    )
    t.add_argument("--json", default=None)
    m = sub.add_parser("memory")
    m.add_argument("--scans", type=int, default=4500)
    m.add_argument("--json", default=None)
    m.add_argument("--world", choices=("corridor", "dense"), default="corridor")
    m.add_argument("--backend", default=None, help="[raycast] backend of the scene phase")
    m.add_argument("--keep", default=None, help="folder to keep the map in (dense: a temp one)")
    m.add_argument("--parent-mb", type=float, default=None, help="main process peak to add")
    m.add_argument("--child", choices=("map", "scene"), default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.what == "memory" and args.child is None:
        result = memory_parent(args)
    elif args.what == "memory":
        result = memory(args) if args.child == "map" else scene_memory(args)
    else:
        result = throughput(args)
    print(json.dumps(result, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")


def memory_parent(args) -> dict:
    """The memory phases, each in a fresh process (its peak RSS is that phase's alone)."""

    def child(phase: str, keep: str | None) -> dict:
        folder = Path(tempfile.mkdtemp(prefix="adaptlps-mem-json-"))
        try:
            cmd = [sys.executable, __file__, "memory", "--scans", str(args.scans)]
            cmd += ["--world", args.world, "--child", phase, "--json", str(folder / "r.json")]
            cmd += ["--keep", keep] if keep else []
            cmd += ["--backend", args.backend] if args.backend else []
            subprocess.check_call(cmd, stdout=sys.stderr)
            return json.loads((folder / "r.json").read_text())
        finally:
            shutil.rmtree(folder, ignore_errors=True)

    if args.world == "corridor" and not args.keep:
        return child("map", None)
    keep = args.keep or tempfile.mkdtemp(prefix="adaptlps-mem-map-")
    try:
        result = {"map_stage": child("map", keep), "raycast_scene": child("scene", keep)}
    finally:
        if not args.keep:
            shutil.rmtree(keep, ignore_errors=True)
    worker = max(result["map_stage"]["peak_rss_mb"], result["raycast_scene"]["peak_rss_mb"])
    # Two workers, the worst one twice (one may map a sequence while the other ray casts the
    # densest block of another), plus the main process (measured by ``throughput``).
    result["two_workers_worst_mb"] = 2 * worker
    if args.parent_mb:
        result["main_process_mb"] = args.parent_mb
        result["total_mb"] = 2 * worker + args.parent_mb
    return result


if __name__ == "__main__":
    main()
