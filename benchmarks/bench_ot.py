"""Unbalanced Sinkhorn: adaptlps.train.ot.sinkhorn_unbalanced against POT, time and accuracy.

Problems like MS-FSOT's: n source and n target feature vectors in d = 128 dimensions drawn from a
16-component mixture (classes), the target shifted; cost = squared distances divided by their mean
(what the MS-FSOT loss hands the solver); uniform masses; reg_m = 1.

For each n it prints POT (numpy float64, its defaults: stopThr=1e-6, numItermax=1000) and ours
in float32 (the CPU's default fused backend with all torch threads and with one thread, and the
torch backend, the GPU's, on the CPU) and in float64; default tolerances; each the best of
--repeat runs after three untimed calls, with the max relative plan difference to POT's converged
plan (float64, stopThr=1e-12), i.e. max|P - P_ref| / max|P_ref|. The machine's load average is
printed too: on a shared 2-core machine other jobs make multi-threaded torch much slower (thread
barriers wait for time slices), while numpy's element-wise work is single-threaded. Finally it
shows POT's float32 failure at small reg (an all-zero plan) next to ours.

    python benchmarks/bench_ot.py [--n 1024 2048 4096] [--reg 0.05 0.01] [--device cuda]
"""

from __future__ import annotations

import argparse
import os
import time
import warnings

import numpy as np
import ot
import torch

from adaptlps.shared.store import git_sha
from adaptlps.train.ot import sinkhorn_unbalanced


def problem(n: int, d: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    centers = 0.3 * rng.normal(size=(16, d))
    x = centers[rng.integers(0, 16, n)] + 0.5 * rng.normal(size=(n, d))
    y = centers[rng.integers(0, 16, n)] + 0.1 + 0.5 * rng.normal(size=(n, d))
    # ||x||^2 + ||y||^2 - 2 x.y: the same formula as the loss, in float64 for the reference.
    cost = (x * x).sum(1)[:, None] + (y * y).sum(1)[None, :] - 2.0 * x @ y.T
    return np.maximum(cost, 0.0) / cost.mean()


def best_time(fn, repeat: int, sync=lambda: None, warmup: int = 3):
    # Untimed calls first: the steady state of repeated solves (as in training), not the first
    # solves after another library's (measured: ours at n = 1024 took 9.6-9.9 ms in the first
    # one or two calls after a POT solve, 6.3-7 ms after them; the first call also loads numba's
    # cache). Every solver gets the same warm-up.
    for _ in range(warmup):
        fn()
    sync()
    times, out = [], None
    for _ in range(repeat):
        sync()
        start = time.perf_counter()
        out = fn()
        sync()
        times.append(time.perf_counter() - start)
    return min(times), out


def rel(p: np.ndarray, ref: np.ndarray) -> float:
    return float(np.abs(p - ref).max() / np.abs(ref).max())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, nargs="+", default=[1024, 2048, 4096])
    parser.add_argument("--d", type=int, default=128)
    parser.add_argument("--reg", type=float, nargs="+", default=[0.05, 0.01])
    parser.add_argument("--reg-m", type=float, default=1.0)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args()
    device = torch.device(args.device)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    threads = torch.get_num_threads()
    print(
        f"torch {torch.__version__} threads={threads} device={device}; POT {ot.__version__}; "
        f"adaptlps at {git_sha()[:10]}"
    )
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")
    header = (
        f"{'n':>5} {'reg':>5} | {'POT s':>7} {'it':>4} {'err':>7} | {'ours32 s':>8} {'it':>4} "
        f"{'err':>7} {'x POT':>6} | {'1 thread':>8} {'x POT':>6} | {'torch32':>8} {'x POT':>6} | "
        f"{'ours64 s':>8} {'it':>4} {'err':>7}"
    )
    print(header)
    print("-" * len(header))
    for n in args.n:
        cost = problem(n, args.d, seed=n)
        a = np.full(n, 1.0 / n)
        for reg in args.reg:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                ref = ot.unbalanced.sinkhorn_unbalanced(
                    a,
                    a,
                    cost,
                    reg,
                    args.reg_m,
                    reg_type="entropy",
                    numItermax=100000,
                    stopThr=1e-12,
                )
                t_pot, (p_pot, log) = best_time(
                    lambda a=a, cost=cost, reg=reg: ot.unbalanced.sinkhorn_unbalanced(
                        a, a, cost, reg, args.reg_m, reg_type="entropy", log=True
                    ),
                    args.repeat,
                )
            row = f"{n:>5} {reg:>5} | {t_pot:>7.3f} {len(log['err']):>4} {rel(p_pot, ref):>7.1e} |"
            for dtype in (torch.float32, torch.float64):
                at = torch.tensor(a, dtype=dtype, device=device)
                ct = torch.tensor(cost, dtype=dtype, device=device)
                t_ours, (p_ours, info) = best_time(
                    lambda at=at, ct=ct, reg=reg: sinkhorn_unbalanced(
                        at, at, ct, reg, args.reg_m, return_info=True
                    ),
                    args.repeat,
                    sync,
                )
                err = rel(p_ours.double().cpu().numpy(), ref)
                row += f" {t_ours:>8.3f} {info.iterations:>4} {err:>7.1e}"
                if dtype == torch.float32:
                    row += f" {t_pot / t_ours:>6.1f} |"
                    for kwargs in ({"threads": 1}, {"backend": "torch"}):
                        t_alt, _ = best_time(
                            lambda at=at, ct=ct, reg=reg, kw=kwargs: sinkhorn_unbalanced(
                                at, at, ct, reg, args.reg_m, **kw
                            ),
                            args.repeat,
                            sync,
                        )
                        row += f" {t_alt:>8.3f} {t_pot / t_alt:>6.1f} |"
            print(row, flush=True)
    print(f"load average {os.getloadavg()[0]:.2f}")

    # POT in float32 at a small reg: exp(-M / reg) underflows and it returns an all-zero plan.
    n, reg = 256, 0.002
    cost = problem(n, args.d, seed=1).astype(np.float32)
    a = np.full(n, 1.0 / n, dtype=np.float32)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        p_pot = ot.unbalanced.sinkhorn_unbalanced(a, a, cost, reg, args.reg_m, reg_type="entropy")
    ours, info = sinkhorn_unbalanced(
        torch.tensor(a),
        torch.tensor(a),
        torch.tensor(cost),
        reg,
        args.reg_m,
        max_iter=20000,
        return_info=True,
    )
    print(
        f"\nfloat32, n={n}, reg={reg}: POT plan mass {float(p_pot.sum()):.3g} "
        f"({len(caught)} warnings); ours mass {float(ours.sum()):.3g}, {info.iterations} "
        f"iterations, converged={info.converged}"
    )


if __name__ == "__main__":
    main()
