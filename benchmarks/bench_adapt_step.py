"""Where an adapting training step spends its time, against a source-only step on the same data.

    python benchmarks/bench_adapt_step.py SHARDS [--runs kitti-to-nuscenes/source-only/s0
        kitti-to-nuscenes/adaptlps/s0 kitti-to-nuscenes/adaptlps/s0+target_backward=false]
        [--init CHECKPOINT] [--steps 6] [--set KEY=VALUE ...] [--json FILE]

Each run's settings are those ``make benchmark`` gives it (pipelines.toml's [benchmark] tables,
``adaptlps.bench.plan``), ``--set`` overrides applied to every run. The step is the training
loop's (``adaptlps.train.loop._step_loss``, backward, clipping, optimiser step) on batches read
beforehand, so the loader's time is apart: it is measured on its own, as the CPU seconds of one
batch read in this process (the loop reads them in ``workers`` processes beside it).

Inside the step: forward with the losses (the source's task loss, the target forward, the
adaptation loss and its parts: IMN, the target's pseudo-labels, sampling, the OT loss and its
Sinkhorn solve, GCA, UDABP); backward; optimiser. The runs take their steps in turn (step k of
every run, then step k + 1), so that they share whatever load the machine has. Every part is the
median over the timed steps; the first steps (warm-up: numba compilation, allocator) are left
out. ``--init`` starts the model from a checkpoint (e.g. the
benchmark's source-only model) so that the pseudo-labels hold the instances a fine-tuning run
sees; without it the weights are random.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import torch

from adaptlps.bench.plan import load_benchmark, make_plan
from adaptlps.train import adapt as adapt_module
from adaptlps.train import loop
from adaptlps.train.adapt import Adapter, build_adapter
from adaptlps.train.checkpoint import load_checkpoint
from adaptlps.train.config import TrainConfig, apply_overrides
from adaptlps.train.data import train_loader
from adaptlps.train.model import build_model, memory_format
from adaptlps.train.optim import make_optimizer, param_groups

REPO = Path(__file__).resolve().parents[1]


class Timer:
    """Seconds per named part, per step, of the run being stepped (``current``)."""

    def __init__(self):
        self.current: dict[str, float] = {}

    @contextmanager
    def part(self, name: str):
        start = time.perf_counter()
        try:
            yield
        finally:
            self.current[name] = self.current.get(name, 0.0) + time.perf_counter() - start

    def wrap(self, owner, attr: str, name: str):
        """Time every call of owner.attr as part ``name`` (for the process's lifetime)."""
        inner = getattr(owner, attr)
        timer = self

        def timed(*args, **kwargs):
            with timer.part(name):
                return inner(*args, **kwargs)

        setattr(owner, attr, timed)


def instrument(timer: Timer) -> None:
    # The adaptation loss's parts, where adapt.py calls them.
    from adaptlps.train import ot as ot_module

    timer.wrap(Adapter, "_imn_loss", "  IMN")
    timer.wrap(Adapter, "_target_labels", "  pseudo-labels")
    timer.wrap(Adapter, "_samples", "  sampling")
    timer.wrap(adapt_module, "ms_fsot_loss", "  OT loss (costs, plan, transport)")
    timer.wrap(ot_module, "sinkhorn_unbalanced", "    Sinkhorn")
    timer.wrap(Adapter, "_gca", "  GCA loss")
    timer.wrap(Adapter, "_udabp", "  UDABP loss")
    timer.wrap(Adapter, "loss", " adaptation loss")


def run_config(name: str, overrides: list[str], quick: bool, config: Path) -> TrainConfig:
    plan = make_plan(load_benchmark(config, quick=quick))
    run = plan.run(name)
    cfg = TrainConfig.from_dict({**run.settings, "method": run.method}, where=name)
    return apply_overrides(cfg, overrides)


@dataclass
class Bench:
    """One run's model, optimiser and batches, stepped in turn with the others."""

    cfg: TrainConfig
    model: torch.nn.Module
    adapter: Adapter | None
    optimizer: torch.optim.Optimizer
    params: list
    class_weights: torch.Tensor
    things: torch.Tensor
    batches: list
    read: list[float]
    steps: list[dict] = field(default_factory=list)


def setup(cfg: TrainConfig, shards: str, init: str | None, total: int) -> Bench:
    # As train() sets a run up: the data (with the statistics of the model it starts from),
    # model, adapter, optimiser, and the start's weights (loop._restore).
    torch.manual_seed(cfg.seed)
    device = torch.device("cpu")
    if init:
        cfg = apply_overrides(cfg, [f"init_from={init}"])
    start = load_checkpoint(Path(init)) if init else None
    data = loop._run_data(cfg, shards, 1, (start or {}).get("data_stats"))
    space = data.space
    model = build_model(cfg, space.num_classes).to(device, memory_format=memory_format(cfg))
    adapter = build_adapter(cfg, model, device)
    groups = param_groups(cfg, model, adapter)
    optimizer = make_optimizer(cfg, groups)
    loop._restore(cfg, None, start, None, model, adapter, optimizer, None)
    for group in optimizer.param_groups:
        group["lr"] = 1e-4 * group["lr_scale"]  # small: the weights barely move while timed
    # The batches, read first; the reading timed on its own (in this process, one core).
    loader_cfg = apply_overrides(cfg, ["workers=0"])
    loader = train_loader(data.train_set, data.target_set, loader_cfg, total, total, 0, 0, 1)
    batches, read = [], []
    it = iter(loader)
    for _ in range(total):
        start = time.process_time()
        batches.append(loop._to_device(next(it), device, memory_format(cfg)))
        read.append(time.process_time() - start)
    return Bench(
        cfg,
        model,
        adapter,
        optimizer,
        [p for g in groups for p in g["params"]],
        torch.as_tensor(data.stats.class_weights),
        torch.as_tensor(space.thing_mask()),
        batches,
        read,
    )


def step(bench: Bench, k: int, timer: Timer) -> None:
    timer.current = {}
    bench.model.train()
    with timer.part("step"):
        with timer.part(" forward + losses"):
            loss, _ = loop._step_loss(
                bench.model,
                bench.adapter,
                bench.batches[k],
                bench.cfg,
                bench.class_weights,
                bench.things,
                k / len(bench.batches),
            )
        with timer.part(" backward"):
            loss.backward()
        with timer.part(" optimiser"):
            torch.nn.utils.clip_grad_norm_(bench.params, bench.cfg.grad_clip)
            bench.optimizer.step()
            bench.optimizer.zero_grad(set_to_none=True)
    bench.steps.append(timer.current)


def medians(bench: Bench, warmup: int) -> dict[str, float]:
    rows = bench.steps[warmup:]
    names = dict.fromkeys(k for r in rows for k in r)
    out = {k: statistics.median(r.get(k, 0.0) for r in rows) for k in names}
    out["batch read (CPU s, one process)"] = statistics.median(bench.read[warmup:])
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("shards")
    parser.add_argument(
        "--runs",
        nargs="+",
        default=["kitti-to-nuscenes/source-only/s0", "kitti-to-nuscenes/adaptlps/s0"],
        help="benchmark runs whose settings to time (the first is the baseline); RUN+K=V,K=V "
        "times RUN with those settings changed",
    )
    parser.add_argument("--init", default=None, help="checkpoint to start every run from")
    parser.add_argument("--steps", type=int, default=6)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--quick", action="store_true", help="the --quick benchmark's settings")
    parser.add_argument("--config", type=Path, default=REPO / "pipelines.toml")
    parser.add_argument("--set", dest="overrides", action="append", default=[])
    parser.add_argument("--json", default=None, help="also write the medians here")
    args = parser.parse_args()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, load average "
          f"{os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")  # fmt: skip
    timer = Timer()
    instrument(timer)
    total = args.warmup + args.steps
    benches = {}
    for spec in args.runs:
        name, _, changed = spec.partition("+")
        overrides = [*args.overrides, *(c for c in changed.split(",") if c)]
        cfg = run_config(name, overrides, args.quick, args.config)
        label = name.split("/")[1] + (f" +{changed}" if changed else "")
        benches[label] = setup(cfg, args.shards, args.init, total)
    for k in range(total):  # the runs in turn, step by step: they share whatever load there is
        for bench in benches.values():
            step(bench, k, timer)
    print(f"load average {os.getloadavg()[0]:.2f}")
    parts = {label: medians(bench, args.warmup) for label, bench in benches.items()}
    base = next(iter(parts.values()))["step"]
    names = dict.fromkeys(k for r in parts.values() for k in r)
    width = {label: max(14, len(label) + 2) for label in parts}
    print(f"\nmedian seconds over {args.steps} steps (after {args.warmup} warm-up)")
    print(f"{'part':<36}" + "".join(f"{label:>{width[label]}}" for label in parts))
    for k in names:
        print(f"{k:<36}" + "".join(f"{parts[n].get(k, 0.0):>{width[n]}.3f}" for n in parts))
    print(f"{'x the first (step)':<36}" + "".join(
        f"{parts[n]['step'] / base:>{width[n]}.2f}" for n in parts))  # fmt: skip
    print(f"overrides: {args.overrides or 'none'}; init: {args.init or 'random weights'}")
    if args.json:
        Path(args.json).write_text(json.dumps({"steps": args.steps, "parts": parts}, indent=2))


if __name__ == "__main__":
    main()
