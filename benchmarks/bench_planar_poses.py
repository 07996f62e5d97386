"""How far 2-D poses (nuScenes' ego_pose) put the static map's points, with and without refinement.

    python benchmarks/bench_planar_poses.py [--frames 80] [--seed 21] [--json FILE]

A synthetic nuScenes sequence (urban, hdl32, keyframes at 2 Hz) is generated under
data/bench-planar/ (once). Its ego body pitches, rolls and wobbles on its suspension
(``synth.trajectory.body_motion``); its ego_pose is 2-D, as the real one. The pose stage runs
on it as the pipeline runs it (``poses.run_pose``, into a temporary cache), and its stored poses
are compared with the ground truth's true sensor pose:

- the tilt error (deg) and height error (m) of the reader's poses and of the refined ones;
- where each scan's static points land in the world: their displacement from the true
  position, median and 95th percentile, all points and those beyond 20 m (what the static map
  accumulates from every scan).
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
from pathlib import Path

import numpy as np
import zarr

REPO = Path(__file__).resolve().parents[1]


def ensure_data(root: Path, frames: int, seed: int) -> Path:
    from adaptlps.preprocess.synth.api import generate_dataset

    stamp = root / f"frames-{frames}-seed-{seed}.done"
    if not stamp.exists():
        shutil.rmtree(root, ignore_errors=True)
        generate_dataset(
            root, style="urban", sensor="hdl32", format="nuscenes", frames=frames, seed=seed
        )
        stamp.write_text("done\n")
    return root


def pose_config(folder: Path, root: Path) -> Path:
    """A pipelines.toml with the dataset (the pair's target is the same folder: only the pose
    stage of its source runs)."""
    path = folder / "pipelines.toml"
    dataset = f'format = "nuscenes"\nroot = "{root}"\nsensor = "hdl32"\nsplit = {{ train = "all" }}'
    path.write_text(
        f'[run]\ncache_dir = "{folder / "cache"}"\nshards_dir = "{folder / "shards"}"\n'
        f"workers = 1\n[datasets.nus]\n{dataset}\n[datasets.other]\n{dataset}\n"
        '[pairs.nus-to-other]\nsource = "nus"\ntarget = "other"\n'
    )
    return path


def tilt_deg(T: np.ndarray, T_true: np.ndarray) -> np.ndarray:
    """Angle between the sensors' up axes (deg)."""
    up, up_true = T[:, :3, 2], T_true[:, :3, 2]
    return np.degrees(np.arccos(np.clip((up * up_true).sum(axis=1), -1.0, 1.0)))


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--frames", type=int, default=80)
    ap.add_argument("--seed", type=int, default=21)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()

    from adaptlps.preprocess.config import load_config
    from adaptlps.preprocess.datasets import list_sequences, open_reader
    from adaptlps.preprocess.runner import Pipeline
    from adaptlps.preprocess.stages.poses import run_pose
    from adaptlps.shared.geometry import transform
    from adaptlps.shared.labels import CHALLENGE16

    root = ensure_data(REPO / "data" / "bench-planar", args.frames, args.seed)
    (seq,) = list_sequences("nuscenes", root)
    scans = list(open_reader("nuscenes", root, seq, require_poses=True))
    gt = zarr.open_group(str(root / "groundtruth.zarr"), mode="r")
    T_true = gt["T_dataset_world"][0] @ gt["T_world_source"][:]
    with tempfile.TemporaryDirectory(prefix="adaptlps-planar-") as tmp:
        cfg = load_config(pose_config(Path(tmp), root))
        (job,) = Pipeline(cfg).jobs(cfg.dataset("nus"), cfg.pair("nus-to-other").stages)["train"]
        out = run_pose(job)
        T_reader = out.group["T_world_sensor_reader"][:]
        T_refined = out.group["T_world_sensor"][:]
        stats = out.attrs["stats"]
    result = {"scans": len(scans), "fallback_scans": stats["n_fallback"]}
    static = ~CHALLENGE16.thing_mask()
    result["true_body_tilt_deg"] = {
        "mean": float(tilt_deg(T_reader, T_true).mean()),
        "max": float(tilt_deg(T_reader, T_true).max()),
    }
    for name, T in (("reader", T_reader), ("refined", T_refined)):
        err, far = [], []
        for i, s in enumerate(scans):
            keep = static[s.semantic] & (s.semantic > 0)
            p = s.points[keep]
            d = np.linalg.norm(transform(T[i], p) - transform(T_true[i], p), axis=1)
            err.append(d)
            far.append(d[np.linalg.norm(p[:, :2], axis=1) > 20.0])
        err, far = np.concatenate(err), np.concatenate(far)
        t = tilt_deg(T, T_true)
        result[name] = {
            "tilt_error_deg_mean": float(t.mean()),
            "tilt_error_deg_max": float(t.max()),
            "height_error_m_mean": float(np.abs(T[:, 2, 3] - T_true[:, 2, 3]).mean()),
            "point_error_m_median": float(np.median(err)),
            "point_error_m_p95": float(np.percentile(err, 95)),
            "point_error_beyond_20m_m_median": float(np.median(far)),
            "point_error_beyond_20m_m_p95": float(np.percentile(far, 95)),
        }
    print(json.dumps(result, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
