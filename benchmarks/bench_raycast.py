"""Ray casting: Embree called directly, Open3D's RaycastingScene and embreex on the same surfel
scene, and the raycast stage against raw Embree.

    python benchmarks/bench_raycast.py [--frames 60] [--scans 40]

The scene is the static map of a synthetic hdl64 sequence (data/bench, generated once by
bench_pipeline's generator), as the raycast stage builds it: one quad per voxel surfel with the
direct Embree backend (``embree``; ``embree-triangles`` casts the same surfels as two triangles
each), two triangles for Open3D and embreex.
Rays are the hdl32's (32 x 1024 per scan) from the sequence's virtual-sensor poses.

Measured, single-threaded (the pipeline runs one process per core):
- scene build: mesh construction + BVH (the first cast) for each backend;
- raw throughput: rays/s of one cast of all rays of a scan, labels ignored;
- the stage: ``raycast_scan`` per scan (static scene + the scan's dynamic meshes, nearest hit,
  labels and surface intensity) in rays/s, against raw Embree on the same scene.

The direct backend (``"embree"``) builds its BVH at construction: its mesh_s holds it.

Measured (2 cores, nothing else running; best of 3, 40 scans of 32,768 rays, 3.27 M triangles):
scene build 0.81 s embree, 1.97 s Open3D (0.19 + 1.78 for its BVH), 5.22 s embreex (4.45 of it
copying); raw 3.04, 2.51 and 2.60 M rays/s; the stage 47.7, 38.6 and 33.8 scans/s.

With the surfels as quads (1.64 M; 2026-12-23, same machine, best of 3): build 0.31 s (the same
surfels as triangles 0.64 s, Open3D 2.15 s, embreex 4.58 s); raw 3.13 M rays/s (2.85, 2.33,
2.38); the stage 46.0 scans/s (43.4, 32.7, 31.4); rays whose nearest surfel is not Open3D's:
58 of 1.31 M (as triangles: 30).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_pipeline import REPO, bench_config, ensure_data  # noqa: E402

# Variant -> (backend, faces): the direct backend casts square surfels as one quad each (as the
# stage does) and, for comparison, as the two triangles the other backends take.
VARIANTS = {
    "embree": ("embree", "quads"),
    "embree-triangles": ("embree", "triangles"),
    "open3d": ("open3d", "triangles"),
    "embreex": ("embreex", "triangles"),
}


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--frames", type=int, default=200, help="frames of the benchmark sequence")
    ap.add_argument("--scans", type=int, default=40, help="scans cast per measurement")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()

    from adaptlps.preprocess.config import load_config
    from adaptlps.preprocess.runner import Pipeline, virtual_sensor
    from adaptlps.preprocess.stages import aggregate, mesh, poses, raycast
    from adaptlps.preprocess.stages.parts import PartReader
    from adaptlps.shared.store import open_store

    root = REPO / "data" / "bench"
    ensure_data(root, args.frames, 20)
    out = Path(tempfile.mkdtemp(prefix="adaptlps-bench-ray-"))
    try:
        cfg = load_config(bench_config(root, out, 1, 25))
        p = Pipeline(cfg, progress=False)
        pair = cfg.pair()
        job = p.jobs(cfg.dataset(pair.source), pair.stages)["train"][0]
        for fn in (poses.run_pose, aggregate.run_map, mesh.run_mesh):
            fn(job)
        target = virtual_sensor(p, pair)
        vjob = job.with_virtual_sensor(target)
        sensor = target.sensor
        static_map = aggregate.StaticMap(open_store(aggregate.map_spec(job).path))
        pose = open_store(poses.pose_spec(job).path)
        T_wv, _ = raycast.virtual_poses(vjob, pose)
        T_ws = pose["T_world_sensor"][:]
        origin = static_map.origin
        rc = pair.stages.raycast
        tiles = [static_map.tile(k) for k in range(len(static_map.tile_ij))]
        verts, tris, base = [], [], 0
        for t in tiles:
            v, f = raycast.surfel_mesh(
                t.points,
                t.normal,
                raycast.surfel_half_size(t, rc, static_map.group.attrs["voxel_m"]),
            )
            verts.append(v)
            tris.append(f + base)
            base += len(v)
        V, F = np.concatenate(verts), np.concatenate(tris)
        faces = {"triangles": F, "quads": (4 * np.arange(len(V) // 4)[:, None] + np.arange(4))}
        per_surfel = {"triangles": 2, "quads": 1}
        picks = np.linspace(0, job.n_scans - 1, min(args.scans, job.n_scans)).round().astype(int)
        dirs0 = sensor.ray_directions().reshape(-1, 3)
        ray_sets = []
        for i in picks:
            T = T_wv[i].copy()
            T[:3, 3] -= origin
            d = (dirs0 @ T[:3, :3].T.astype(np.float32)).astype(np.float32)
            ray_sets.append((np.broadcast_to(T[:3, 3].astype(np.float32), d.shape).copy(), d))
        result = {
            "triangles": int(len(F)),
            "surfels": int(len(faces["quads"])),
            "voxels": int(static_map.n_voxels),
            "rays_per_scan": int(len(dirs0)),
            "scans": len(picks),
        }
        scenes, result_b = {}, {b: {} for b in VARIANTS}
        # Every measurement is repeated, the backends interleaved, and the best kept: the
        # machine is shared and single runs vary by 2x.
        for _ in range(args.repeats):
            for name, (backend, kind) in VARIANTS.items():
                t0 = time.perf_counter()
                scene = raycast.build_scene(V, faces[kind].astype(np.int32), backend)
                t1 = time.perf_counter()
                scene.cast(ray_sets[0][0][:1], ray_sets[0][1][:1])  # builds the BVH
                t2 = time.perf_counter()
                r = result_b[name]
                r["mesh_s"] = min(r.get("mesh_s", np.inf), t1 - t0)
                r["bvh_s"] = min(r.get("bvh_s", np.inf), t2 - t1)
                scenes[name] = scene
        n_rays = len(ray_sets) * len(dirs0)
        meshes = PartReader(open_store(mesh.mesh_spec(job).path))
        sem = np.concatenate([t.semantic for t in tiles])
        inst = np.concatenate([t.instance for t in tiles])
        inten = np.concatenate([t.intensity for t in tiles])
        emb = scenes["embreex"].scene
        for _ in range(args.repeats):
            c = time.perf_counter()
            for o, d in ray_sets:
                emb.run(o, d, output=1)  # raw Embree through embreex, its output as is
            raw = time.perf_counter() - c
            result_b["embreex"]["raw_run_rays_per_s"] = max(
                result_b["embreex"].get("raw_run_rays_per_s", 0), n_rays / raw
            )
            surfels = {}
            for name, (backend, kind) in VARIANTS.items():
                r = result_b[name]
                c = time.perf_counter()
                hits = 0
                surfels[name] = []
                for o, d in ray_sets:
                    _, prim, _ = scenes[name].cast(o, d)
                    hits += int((prim >= 0).sum())
                    surfels[name].append(np.where(prim >= 0, prim // per_surfel[kind], -1))
                r["raw_rays_per_s"] = max(
                    r.get("raw_rays_per_s", 0), n_rays / (time.perf_counter() - c)
                )
                r["hit_ratio"] = hits / n_rays
                # The stage: static + dynamic meshes + labels, per scan.
                static = raycast.StaticScene(scenes[name], sem, inst, inten, (), per_surfel[kind])
                c = time.perf_counter()
                for i in picks:
                    T_mv = T_wv[i].copy()
                    T_mv[:3, 3] -= origin
                    T_ms = T_ws[i].copy()
                    T_ms[:3, 3] -= origin
                    raycast.raycast_scan(
                        static, mesh.meshes_of_scan(meshes, int(i)), sensor, T_mv, T_ms, backend
                    )
                dt = time.perf_counter() - c
                r["stage_rays_per_s"] = max(r.get("stage_rays_per_s", 0), n_rays / dt)
                r["stage_scans_per_s"] = max(r.get("stage_scans_per_s", 0), len(picks) / dt)
        ref = np.concatenate(surfels["open3d"])
        for name, r in result_b.items():
            r["build_s"] = r["mesh_s"] + r["bvh_s"]
            r["rays_with_another_surfel_than_open3d"] = int(
                (np.concatenate(surfels[name]) != ref).sum()
            )
            result[name] = r
        fastest = max(
            VARIANTS,
            key=lambda b: (
                len(ray_sets)
                / (result[b]["build_s"] + len(ray_sets) * len(dirs0) / result[b]["raw_rays_per_s"])
            ),
        )
        result["faster_backend_build_plus_casts"] = fastest
        result["stage_vs_raw_embree"] = (
            result[fastest]["stage_rays_per_s"] / result["embreex"]["raw_run_rays_per_s"]
        )
    finally:
        shutil.rmtree(out, ignore_errors=True)
    print(json.dumps(result, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
