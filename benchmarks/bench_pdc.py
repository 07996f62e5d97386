"""PDC-Lite against PDC: time to recalibrate batch norm on target data (paper III-C: 30 s vs 810 s).

Times adaptlps.train.calibration.recalibrate_bn on a PanopticNet with random target batches:
PDC-Lite (first layer), PDC (every layer, progressively) with the forward cut after the layer
being calibrated, and PDC with full passes (the paper's cost model).

With --checkpoint and --shards it also evaluates a trained run with no calibration, PDC-Lite and
PDC (adaptlps.train.evaluate.evaluate_checkpoint), printing target PQ and mIoU next to the time.

    python benchmarks/bench_pdc.py [--batches 32] [--batch-size 4] [--preset cpu|gpu]
    python benchmarks/bench_pdc.py --checkpoint runs/a/best.pt --shards shards/
"""

from __future__ import annotations

import argparse
import copy
import os
import time

import torch

from adaptlps.train.calibration import batch_norm_layers, recalibrate_bn
from adaptlps.train.config import MODEL_PRESETS
from adaptlps.train.model import PanopticNet


def timed(fn):
    start = time.perf_counter()
    out = fn()
    if torch.cuda.is_available():
        torch.cuda.synchronize()
    return time.perf_counter() - start, out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", type=int, default=32)
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--height", type=int, default=32)
    parser.add_argument("--width", type=int, default=1024)
    parser.add_argument("--preset", default="cpu", choices=sorted(MODEL_PRESETS))
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--repeat", type=int, default=1, help="best of this many runs each")
    parser.add_argument("--checkpoint", default=None)
    parser.add_argument("--shards", default=None)
    args = parser.parse_args()
    device = torch.device(args.device)

    torch.manual_seed(0)
    model = PanopticNet(MODEL_PRESETS[args.preset], num_classes=17).to(device).eval()
    g = torch.Generator(device=device).manual_seed(1)
    shape = (args.batch_size, 5, args.height, args.width)
    # Target data with other statistics than the (random) source-trained layers expect.
    batches = [
        0.5 + 2.0 * torch.randn(shape, generator=g, device=device) for _ in range(args.batches)
    ]
    n_bn = len(batch_norm_layers(model))
    print(
        f"PanopticNet preset={args.preset}, {n_bn} batch-norm layers, {args.batches} batches of "
        f"{tuple(shape)} on {device} (torch threads={torch.get_num_threads()})"
    )
    with torch.no_grad():
        t_fwd, _ = timed(lambda: [model(x) for x in batches])
    print(f"one full forward pass over the data: {t_fwd:.2f} s")
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")

    results = {}
    for name, mode, early in (
        ("PDC-Lite", "first", True),
        ("PDC-Lite full passes", "first", False),
        ("PDC", "all", True),
        ("PDC full passes", "all", False),
    ):
        t = min(
            timed(
                lambda mode=mode, early=early: recalibrate_bn(
                    copy.deepcopy(model), batches, mode=mode, early_exit=early
                )
            )[0]
            for _ in range(args.repeat)
        )
        results[name] = t
        print(f"{name:>22}: {t:7.2f} s")
    t_lite, t_pdc = results["PDC-Lite"], results["PDC full passes"]
    print(f"PDC (full passes) / PDC-Lite: {t_pdc / t_lite:.1f}x (paper: 810 s / 30 s = 27x)")
    print(f"load average {os.getloadavg()[0]:.2f}")

    if args.checkpoint and args.shards:
        from adaptlps.train.evaluate import evaluate_checkpoint

        for calibration in ("none", "pdc-lite", "pdc"):
            t, res = timed(
                lambda c=calibration: evaluate_checkpoint(
                    args.checkpoint, args.shards, calibration=c
                )
            )
            metrics = res["metrics"]
            print(
                f"{calibration:>9}: PQ {metrics.get('PQ', float('nan')):.4f} "
                f"mIoU {metrics.get('mIoU', float('nan')):.4f} ({t:.1f} s with evaluation)"
            )


if __name__ == "__main__":
    main()
