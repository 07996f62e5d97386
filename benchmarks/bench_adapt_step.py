"""Where an adapting training step spends its time, against a source-only step on the same data.

    python benchmarks/bench_adapt_step.py SHARDS [--runs kitti-to-nuscenes/source-only/s0
        kitti-to-nuscenes/adaptlps/s0] [--init CHECKPOINT] [--steps 6] [--set KEY=VALUE ...]

Each run's settings are those ``make benchmark`` gives it (pipelines.toml's [benchmark] tables,
``adaptlps.bench.plan``), ``--set`` overrides applied to every run. The step is the training
loop's (``adaptlps.train.loop._step_loss``, backward, clipping, optimiser step) on batches read
beforehand, so the loader's time is apart: it is measured on its own, as the CPU seconds of one
batch read in this process (the loop reads them in ``workers`` processes beside it).

Inside the step: source forward and task loss; target forward; the adaptation loss and, for
MS-FSOT, its parts (IMN, the target's pseudo-labels, sampling, costs, the Sinkhorn solve);
backward; optimiser. Every part is the median over the timed steps; the first steps (warm-up:
numba compilation, allocator) are left out. ``--init`` starts the model from a checkpoint (e.g. the
benchmark's source-only model) so that the pseudo-labels hold the instances a fine-tuning run
sees; without it the weights are random.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from collections import defaultdict
from contextlib import contextmanager
from pathlib import Path

import torch

from adaptlps.bench.plan import load_benchmark, make_plan
from adaptlps.train import adapt as adapt_module
from adaptlps.train import loop
from adaptlps.train.adapt import Adapter, build_adapter
from adaptlps.train.checkpoint import load_checkpoint, restore_module
from adaptlps.train.config import TrainConfig, apply_overrides
from adaptlps.train.data import train_loader
from adaptlps.train.model import build_model, memory_format
from adaptlps.train.optim import make_optimizer, param_groups

REPO = Path(__file__).resolve().parents[1]


class Timer:
    """Seconds per named part, per step."""

    def __init__(self):
        self.step: dict[str, float] = defaultdict(float)
        self.steps: list[dict[str, float]] = []

    @contextmanager
    def part(self, name: str):
        start = time.perf_counter()
        try:
            yield
        finally:
            self.step[name] += time.perf_counter() - start

    def wrap(self, owner, attr: str, name: str):
        """Time every call of owner.attr as part ``name`` (for the process's lifetime)."""
        inner = getattr(owner, attr)
        timer = self

        def timed(*args, **kwargs):
            with timer.part(name):
                return inner(*args, **kwargs)

        setattr(owner, attr, timed)

    def end_step(self) -> None:
        self.steps.append(dict(self.step))
        self.step.clear()

    def medians(self, skip: int) -> dict[str, float]:
        rows = self.steps[skip:]
        names = dict.fromkeys(k for r in rows for k in r)
        return {k: statistics.median(r.get(k, 0.0) for r in rows) for k in names}


def instrument(timer: Timer) -> None:
    # The adaptation loss's parts, where adapt.py calls them.
    timer.wrap(Adapter, "_imn_loss", "  IMN")
    timer.wrap(Adapter, "_target_labels", "  pseudo-labels")
    timer.wrap(Adapter, "_samples", "  sampling")
    timer.wrap(adapt_module, "fsot_feature_cost", "  costs")
    timer.wrap(adapt_module, "ms_fsot_loss", "  OT loss")
    from adaptlps.train import ot as ot_module

    timer.wrap(ot_module, "sinkhorn_unbalanced", "    Sinkhorn")
    timer.wrap(Adapter, "loss", " adaptation loss")


def run_config(name: str, overrides: list[str], quick: bool) -> TrainConfig:
    plan = make_plan(load_benchmark(REPO / "pipelines.toml", quick=quick))
    run = plan.run(name)
    cfg = TrainConfig.from_dict({**run.settings, "method": run.method}, where=name)
    return apply_overrides(cfg, overrides)


def bench_run(
    timer: Timer, cfg: TrainConfig, shards: str, init: str | None, steps: int, warmup: int
) -> dict:
    torch.manual_seed(cfg.seed)
    device = torch.device("cpu")
    data = loop._run_data(cfg, shards, 1, None)
    space = data.space
    model = build_model(cfg, space.num_classes).to(device, memory_format=memory_format(cfg))
    adapter = build_adapter(cfg, model, device)
    if init:
        restore_module(model, load_checkpoint(Path(init))["model"], "model", Path(init))
        if adapter is not None and adapter.target_stats is not None:
            adapter.target_stats.reset_from(model)
    groups = param_groups(cfg, model, adapter)
    params = [p for g in groups for p in g["params"]]
    optimizer = make_optimizer(cfg, groups)
    for group in optimizer.param_groups:
        group["lr"] = 1e-4 * group["lr_scale"]  # small: the weights barely move while timed
    class_weights = torch.as_tensor(data.stats.class_weights)
    things = torch.as_tensor(space.thing_mask())

    # The batches, read first; the reading timed on its own (in this process, one core).
    loader_cfg = apply_overrides(cfg, ["workers=0"])
    total = warmup + steps
    loader = train_loader(data.train_set, data.target_set, loader_cfg, total, total, 0, 0, 1)
    batches, read = [], []
    it = iter(loader)
    for _ in range(total):
        start = time.process_time()
        batches.append(loop._to_device(next(it), device, memory_format(cfg)))
        read.append(time.process_time() - start)

    timer.steps.clear()
    model.train()
    for k, batch in enumerate(batches):
        with timer.part("step"):
            with timer.part(" forward + losses"):
                loss, _ = loop._step_loss(
                    model, adapter, batch, cfg, class_weights, things, k / total
                )
            with timer.part(" backward"):
                loss.backward()
            with timer.part(" optimiser"):
                torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
                optimizer.step()
                optimizer.zero_grad(set_to_none=True)
        timer.end_step()
    out = timer.medians(warmup)
    out["batch read (CPU s, one process)"] = statistics.median(read[warmup:])
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("shards")
    parser.add_argument(
        "--runs",
        nargs="+",
        default=["kitti-to-nuscenes/source-only/s0", "kitti-to-nuscenes/adaptlps/s0"],
        help="benchmark runs whose settings to time (the first is the baseline)",
    )
    parser.add_argument("--init", default=None, help="checkpoint to start every run from")
    parser.add_argument("--steps", type=int, default=6)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--quick", action="store_true", help="the --quick benchmark's settings")
    parser.add_argument("--set", dest="overrides", action="append", default=[])
    args = parser.parse_args()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, load average "
          f"{os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")  # fmt: skip
    timer = Timer()
    instrument(timer)
    timer_parts = {}
    for name in args.runs:
        cfg = run_config(name, args.overrides, args.quick)
        timer_parts[name] = bench_run(timer, cfg, args.shards, args.init, args.steps, args.warmup)
    print(f"load average {os.getloadavg()[0]:.2f}")
    base = timer_parts[args.runs[0]]["step"]
    names = dict.fromkeys(k for r in timer_parts.values() for k in r)
    print(f"\nmedian seconds over {args.steps} steps (after {args.warmup} warm-up)")
    print(f"{'part':<36}" + "".join(f"{n.split('/')[1]:>14}" for n in args.runs))
    for k in names:
        print(f"{k:<36}" + "".join(f"{timer_parts[n].get(k, 0.0):>14.3f}" for n in args.runs))
    print(f"{'x ' + args.runs[0].split('/')[1] + ' (step)':<36}" + "".join(
        f"{timer_parts[n]['step'] / base:>14.2f}" for n in args.runs))  # fmt: skip
    print(f"overrides: {args.overrides or 'none'}; init: {args.init or 'random weights'}")


if __name__ == "__main__":
    main()
