"""The synthetic world against the real fixtures: low-ring fill and intensity spread.

    python benchmarks/bench_synth_realism.py [--frames 2] [--json out.json]

Generates a small nuScenes-style (hdl32) and SemanticKITTI-style (hdl64) dataset in a temporary
folder, reads them back through the real readers and prints, next to the real fixtures in
../shared/data/real:

- nuScenes: the fill of rings 0-7 (share of the 1,084 columns with a return within the range
  limits, by the ring index);
- the intensity mean and standard deviation of the returns, overall and per class.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import warnings
from pathlib import Path

import numpy as np

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
NUSC_KEYFRAME = "n015-2018-07-24-11-22-45+0800__LIDAR_TOP__1532402927647951.pcd.bin"


def ring_fill(scans, sensor, columns: int = 1084) -> np.ndarray:
    """(H,) mean share of columns with a return per ring (ring 0 = lowest), over the scans."""
    H = sensor.height
    fill = np.zeros(H)
    for scan in scans:
        r = np.linalg.norm(scan.points, axis=1)
        ok = (r >= sensor.min_range_m) & (r <= sensor.max_range_m)
        fill += np.bincount(scan.ring[ok], minlength=H)[:H] / columns
    return fill / max(len(scans), 1)


def intensity_stats(scans, sensor) -> dict:
    """Mean and std of the intensities of the returns within range, overall and per class."""
    from adaptlps.shared.labels import CHALLENGE16

    inten, sem = [], []
    for scan in scans:
        r = np.linalg.norm(scan.points, axis=1)
        ok = (r >= sensor.min_range_m) & (r <= sensor.max_range_m)
        inten.append(scan.intensity[ok])
        if scan.semantic is not None:
            sem.append(scan.semantic[ok])
    i = np.concatenate(inten)
    out = {"mean": float(i.mean()), "std": float(i.std())}
    if sem:
        s = np.concatenate(sem)
        out["per_class"] = {
            CHALLENGE16.names[c]: (round(float(v.mean()), 3), round(float(v.std()), 3))
            for c in np.unique(s)
            if c > 0 and len(v := i[s == c]) >= 500
        }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=2)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()

    from adaptlps.preprocess.datasets import list_sequences, open_reader
    from adaptlps.preprocess.datasets.nuscenes import NuScenesReader
    from adaptlps.preprocess.synth.api import generate_dataset
    from adaptlps.shared.sensors import preset

    warnings.simplefilter("ignore")
    out: dict = {}
    hdl32, hdl64 = preset("hdl32"), preset("hdl64")
    real_n = NuScenesReader.from_files(REAL / "nuscenes" / "samples" / "LIDAR_TOP" / NUSC_KEYFRAME)
    real_k = open_reader("semantickitti", REAL / "semantickitti", "00", require_poses=False)
    out["real"] = {
        "nuscenes_ring_fill_0_7": ring_fill([real_n[0]], hdl32)[:8].round(3).tolist(),
        "nuscenes_intensity": intensity_stats([real_n[0]], hdl32),
        "kitti_intensity": intensity_stats([real_k[0]], hdl64),
    }
    with tempfile.TemporaryDirectory(prefix="adaptlps-realism-") as tmp:
        for fmt, style, sensor, seed in (
            ("nuscenes", "urban", hdl32, 12),
            ("semantickitti", "suburban", hdl64, 11),
        ):
            root = Path(tmp) / fmt
            generate_dataset(root, style, sensor.name, fmt, 1, args.frames, seed, groundtruth=False)
            seq = list_sequences(fmt, root)[0]
            scans = list(open_reader(fmt, root, seq))
            key = "nuscenes" if fmt == "nuscenes" else "kitti"
            out.setdefault("synthetic", {})[f"{key}_intensity"] = intensity_stats(scans, sensor)
            if fmt == "nuscenes":
                fill = ring_fill(scans, sensor)[:8].round(3).tolist()
                out["synthetic"]["nuscenes_ring_fill_0_7"] = fill
    for side in ("real", "synthetic"):
        o = out[side]
        print(f"{side}:")
        print("  nuScenes ring fill 0-7:", o["nuscenes_ring_fill_0_7"])
        for key in ("nuscenes_intensity", "kitti_intensity"):
            s = o[key]
            print(f"  {key}: mean {s['mean']:.3f} std {s['std']:.3f}")
            for name, (m, sd) in s.get("per_class", {}).items():
                print(f"      {name:18s} mean {m:.3f} std {sd:.3f}")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
