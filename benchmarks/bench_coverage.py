"""Coverage of virtual scans: a single scan rendered alone, against naive re-projection.

    python benchmarks/bench_coverage.py [--target hdl32] [--json out.json]

A scan's points become the static map (one scan, identity pose: the sparsest map there is),
the target sensor casts its rays into the surfels from the source pose, and the share of the
target pixels inside the source's vertical field of view that return is compared with the
naive re-projection of the same points (``adaptlps.preprocess.fidelity.coverage_ratio``). Maps:

- ``kitti``: the real SemanticKITTI scan (../shared/data/real/semantickitti, seq 00 frame 0);
- ``kitti-08``: the other real scan (filed as seq 08);
- ``dense``: a synthetic dense map (a road plane and walls sampled on a 5 cm grid): every
  voxel has neighbours all round, so surfels must stay as small as before.

The issue's requirement: virtual coverage >= 90 % of the naive coverage, whatever the density.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
REAL = REPO.parent / "shared" / "data" / "real"


def dense_points() -> tuple[np.ndarray, np.ndarray]:
    """A road plane 1.73 m below the sensor and two walls, on a 5 cm grid (sensor frame)."""
    g = np.arange(-30.0, 30.0, 0.05, dtype=np.float32)
    x, y = np.meshgrid(g, g)
    road = np.c_[x.ravel(), y.ravel(), np.full(x.size, -1.73, np.float32)]
    road = road[np.hypot(road[:, 0], road[:, 1]) > 2.0]
    z = np.arange(-1.73, 6.0, 0.05, dtype=np.float32)
    xs, zs = np.meshgrid(g, z)
    walls = [np.c_[xs.ravel(), np.full(xs.size, side, np.float32), zs.ravel()] for side in (-8, 9)]
    pts = np.concatenate([road, *walls]).astype(np.float32)
    sem = np.concatenate([np.full(len(road), 11), np.full(2 * len(walls[0]), 15)]).astype(np.uint8)
    return pts, sem


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--target", default="hdl32")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()

    from adaptlps.preprocess.config import MapConfig, RaycastConfig
    from adaptlps.preprocess.datasets import open_reader
    from adaptlps.preprocess.fidelity import render_scan_alone
    from adaptlps.shared.sensors import preset

    target = preset(args.target)
    results = {}
    cases = {}
    kitti = REAL / "semantickitti"
    for name, seq in (("kitti", "00"), ("kitti-08", "08")):
        scan = open_reader("semantickitti", kitti, seq, require_poses=False)[0]
        cases[name] = (scan.points, scan.semantic, preset("hdl64"))
    pts, sem = dense_points()
    cases["dense"] = (pts, sem, preset("hdl64"))
    for name, (points, semantic, source) in cases.items():
        out = render_scan_alone(points, semantic, source, target, MapConfig(), RaycastConfig())
        results[name] = out["coverage"]
        c = out["coverage"]
        print(
            f"{name:9s} virtual {c['virtual']:.3f}  naive {c['naive']:.3f}  "
            f"ratio {c['ratio']:.3f}  (rows {c['rows']}, map voxels {out['voxels']})"
        )
        worst = sorted(c["per_row"].items(), key=lambda kv: kv[1]["ratio"])[:4]
        print(
            "          worst rows: "
            + ", ".join(f"{el:+.1f} deg {v['ratio']:.2f}" for el, v in worst)
        )
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
