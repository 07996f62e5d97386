"""What PDC-Lite changes: its first batch norm's mean and variance apart, and the far returns.

    python benchmarks/bench_pdc_lite.py SHARDS CHECKPOINT... [--quantile 0.99] [--json FILE]

PDC-Lite (``adaptlps.train.calibration``) replaces the first batch norm's running mean and
variance with those of the target training scans. For each checkpoint this evaluates the target
validation scans as ``adaptlps-eval`` does (its IMN, its target statistics) with the first batch
norm's statistics taken

- from training (no calibration) and from PDC-Lite, as the benchmark's rows;
- mean from PDC-Lite, variance from training, and the other way round: which of the two moves PQ;
- from PDC-Lite computed without the target's returns beyond the run's training scans' reach
  (farther than the ``--quantile`` of their ranges; those pixels read as no return, as the
  virtual scans have none there): whether the far returns, which a static map aggregated from the
  source cannot hold, are what changes the statistics.

It prints the first batch norm's variance ratio (PDC-Lite / training) over its channels and the
mean's shift in units of the training standard deviation. Numbers go to stdout (and --json).
"""

from __future__ import annotations

import argparse
import copy
import json
from pathlib import Path

import numpy as np
import torch

from adaptlps.train.data import ShardSet, calibration_set, find_stores, select_stores
from adaptlps.train.evaluate import (
    _PreparedBatches,
    calibrated,
    evaluate,
    load_for_evaluation,
)

RANGE = 0  # the range channel of the network's input image


def _with_first_bn(model, mean_from, var_from):
    out = copy.deepcopy(model)
    bn = out.first_bn
    bn.running_mean.copy_(mean_from.first_bn.running_mean)
    bn.running_var.copy_(var_from.first_bn.running_var)
    return out.eval()


class _NearBatches:
    """PDC-Lite's calibration batches with the returns farther than ``cut`` (normalised range)
    set to no return (0, the encoding of a pixel without one)."""

    def __init__(self, batches, cut: float):
        self.batches, self.cut = batches, cut

    def __len__(self) -> int:
        return len(self.batches)

    def __iter__(self):
        for b in self.batches:  # new dicts: the batches may be kept for another pass
            image = b["image"]
            far = image[:, RANGE : RANGE + 1] > self.cut
            yield {**b, "image": torch.where(far, torch.zeros_like(image), image)}


def _ranges(shards: ShardSet, count: int = 40) -> np.ndarray:
    # The normalised ranges of the returns of about ``count`` scans spread over the set.
    step = max(1, len(shards) // count)
    scans = (shards.load(i) for i in range(0, len(shards), step))
    return np.concatenate([s["image"][RANGE][s["mask"]] for s in scans])


def analyse(path: str, shards_dir: str, quantile: float) -> dict:
    # The network as the target meets it (its target statistics, IMN), before any calibration.
    plain = load_for_evaluation(path, shards_dir, "none", "target", workers=0)
    cfg, space, stats, device = plain.cfg, plain.space, plain.stats, plain.device
    val = ShardSet(
        find_stores(cfg, shards_dir, "target", "val"),
        stats,
        space,
        with_points=cfg.eval_on_points,
        targets=False,
    )
    images = {"targets": False, "labels": False}
    target_train = find_stores(cfg, shards_dir, "target", "train")
    calibration = calibration_set(target_train, stats, space, cfg)
    trained_on = ShardSet(select_stores(cfg, shards_dir).train, stats, space, **images)
    cut = float(np.quantile(_ranges(trained_on), quantile))
    # adaptlps-eval's PDC-Lite, and the same without the far returns, from one read of the
    # calibration scans: the first pass keeps the prepared batches for the second.
    batches = _PreparedBatches(calibration, plain.adapter, cfg, device)
    pdc = calibrated(plain.model, plain.adapter, calibration, cfg, device, batches=batches)
    near = calibrated(
        plain.model, plain.adapter, calibration, cfg, device, batches=_NearBatches(batches, cut)
    )
    models = {
        "none": plain.model,
        "pdc-lite": pdc,
        "pdc-lite mean only": _with_first_bn(plain.model, pdc, plain.model),
        "pdc-lite variance only": _with_first_bn(plain.model, plain.model, pdc),
        "pdc-lite without far returns": near,
    }
    pq = {}
    for name, model in models.items():
        metrics = evaluate(model, val, cfg, space, device, adapter=plain.adapter)
        pq[name] = {k: float(metrics[k]) for k in ("PQ", "PQ_th", "PQ_st", "mIoU")}
    trained, target = plain.model.first_bn, pdc.first_bn
    ratio = (target.running_var / trained.running_var).numpy()
    shift = (target.running_mean - trained.running_mean).abs() / trained.running_var.sqrt()
    return {
        "checkpoint": path,
        "variance_ratio": {
            "median": float(np.median(ratio)),
            "min": float(ratio.min()),
            "max": float(ratio.max()),
        },
        "mean_shift_median": float(shift.median()),
        "far_quantile": quantile,
        "far_cut": cut,
        "far_share_of_target_returns": float((_ranges(calibration) > cut).mean()),
        "pq": pq,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("shards")
    parser.add_argument("checkpoints", nargs="+")
    parser.add_argument("--quantile", type=float, default=0.99)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    torch.set_num_threads(1)
    names = ("none", "pdc-lite", "pdc-lite mean only", "pdc-lite variance only")
    head = " | ".join(f"{n:>12}" for n in (*names, "without far"))
    print(f"target PQ (PQ_th) with the first batch norm's statistics from: {head} | variance "
          "ratio median [min, max] | mean shift | far returns")  # fmt: skip
    results = []
    for path in args.checkpoints:
        r = analyse(path, args.shards, args.quantile)
        results.append(r)
        cells = [r["pq"][n] for n in (*names, "pdc-lite without far returns")]
        v = r["variance_ratio"]
        print(
            f"{Path(path).parent}: "
            + " | ".join(f"{100 * c['PQ']:>5.1f} ({100 * c['PQ_th']:>4.1f})" for c in cells)
            + f" | {v['median']:.2f} [{v['min']:.2f}, {v['max']:.2f}]"
            f" | {r['mean_shift_median']:.2f} | {100 * r['far_share_of_target_returns']:.1f}%"
            f" beyond {r['far_cut']:.2f}",
            flush=True,
        )
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
