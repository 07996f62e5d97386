"""The training loop.

``train`` reads top-down (STYLE.md, "Trainer loop"): seed, device and processes; the run's data;
model, adapter and optimiser; resume; then one ``while True`` loop that evaluates, checkpoints
and early-stops at each epoch's end, and otherwise takes one step. Evaluation lives in
``evaluate.py``, the multi-process plumbing in ``distributed.py``.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
from tqdm import tqdm

from adaptlps.shared.errors import AdaptLPSError, ConfigError, DataError
from adaptlps.shared.jsonio import to_jsonable, write_json
from adaptlps.shared.labels import LabelSpace
from adaptlps.shared.store import git_sha
from adaptlps.train import distributed as dist
from adaptlps.train.adapt import build_adapter
from adaptlps.train.calibration import target_batch_norm
from adaptlps.train.checkpoint import (
    check_same_run,
    load_checkpoint,
    make_state,
    restore_module,
    restore_rng,
    save_checkpoint,
)
from adaptlps.train.config import TrainConfig
from adaptlps.train.data import (
    DataStats,
    ShardSet,
    Stores,
    calibration_set,
    compute_stats,
    eval_loader,
    select_stores,
    target_training_set,
    train_loader,
    training_set,
)
from adaptlps.train.diagnostics import learning_report
from adaptlps.train.evaluate import evaluate_splits, target_stats
from adaptlps.train.losses import panoptic_loss
from adaptlps.train.model import autocast, build_model, memory_format
from adaptlps.train.optim import lr_at, make_optimizer, param_groups


@dataclass
class TrainResult:
    """What a run ended with (also written as ``out_dir/result.json``)."""

    out_dir: Path
    step: int
    epoch: int
    best_value: float
    best_epoch: int
    stopped_early: bool
    history: list[dict] = field(default_factory=list)
    learning: dict = field(default_factory=dict)  # diagnostics.learning_report


@dataclass
class EarlyStopping:
    """Model selection and early stopping on one validation metric (``patience`` 0: never stop).

    ``state()`` is what checkpoints keep (``early_stop``).
    """

    patience: int
    best: float = -math.inf
    best_epoch: int = 0
    bad: int = 0  # evaluations since the last improvement

    def update(self, value: float, epoch: int) -> bool:
        """Record an evaluation; True when it is the best so far (NaN never is)."""
        improved = value > self.best
        if improved:
            self.best, self.best_epoch, self.bad = value, epoch, 0
        else:
            self.bad += 1
        return improved

    @property
    def stopped(self) -> bool:
        """The run has gone ``patience`` evaluations without improving."""
        return bool(self.patience) and self.bad >= self.patience

    def state(self) -> dict:
        """``{"best", "best_epoch", "bad"}``."""
        return {"best": self.best, "best_epoch": self.best_epoch, "bad": self.bad}

    def load(self, state: dict) -> None:
        """Continue from a checkpoint's ``state()``."""
        self.best, self.best_epoch, self.bad = state["best"], state["best_epoch"], state["bad"]


@dataclass
class RunData:
    """What a run reads: its stores, statistics, training and validation sets, and its length."""

    stores: Stores
    stats: DataStats
    train_set: ShardSet
    target_set: ShardSet | None  # target/train scans of an adapting run (images only used)
    val_sets: dict[str, ShardSet]
    val_loaders: dict[str, torch.utils.data.DataLoader]
    calibration_set: ShardSet | None  # PDC-Lite's target/train scans
    steps_per_epoch: int
    total_steps: int

    @property
    def space(self) -> LabelSpace:
        """The label space of the stores."""
        return self.stores.space


def train(
    cfg: TrainConfig,
    shards_dir: str | Path,
    *,
    resume: bool = False,
    stop_at_step: int | None = None,
) -> TrainResult:
    """Train a panoptic model on the shard stores under ``shards_dir``.

    Args:
        cfg: the run's configuration (``cfg.out_dir`` receives checkpoints and logs).
        shards_dir: the folder of shard stores, found by their attrs.
        resume: continue the run saved in ``out_dir/last.pt`` (same config required).
        stop_at_step: stop after this step as if interrupted, saving a resumable ``last.pt``
            (for jobs under a wall-time limit, and for the resume test).

    Returns:
        The TrainResult; ``out_dir`` holds last.pt, best.pt, metrics.jsonl and result.json.
    """
    # 1. Seed, device, processes.
    torch.manual_seed(cfg.seed)
    device = dist.device_of(cfg)
    rank, world, own_group = dist.init_distributed(device)
    out_dir = Path(cfg.out_dir)
    last_path, best_path = out_dir / "last.pt", out_dir / "best.pt"

    # 2. The checkpoint to resume or start from, and the data (whose statistics come from it).
    state = _resumed_state(cfg, last_path, resume)
    init = load_checkpoint(Path(cfg.init_from)) if cfg.init_from and not resume else None
    data = _run_data(cfg, shards_dir, world, (state or init or {}).get("data_stats"))
    space, steps_per_epoch, total_steps = data.space, data.steps_per_epoch, data.total_steps
    split, metric = cfg.selection

    # 3. Model, adapter, optimiser; then the weights and the progress to continue from.
    model = build_model(cfg, space.num_classes).to(device, memory_format=memory_format(cfg))
    if world > 1 and device.type == "cuda":
        # One set of batch statistics across the ranks' slices of each batch.
        model = torch.nn.SyncBatchNorm.convert_sync_batchnorm(model)
    adapter = build_adapter(cfg, model, device)
    groups = param_groups(cfg, model, adapter)
    params = [p for g in groups for p in g["params"]]
    optimizer = make_optimizer(cfg, groups)
    class_weights = torch.as_tensor(data.stats.class_weights, device=device)
    things = torch.as_tensor(space.thing_mask(), device=device)
    early = EarlyStopping(cfg.patience)
    step, history = _restore(cfg, state, init, last_path, model, adapter, optimizer, early)
    start_step = step
    # The weights the run started from, for the learned-ness report (kept beside the
    # checkpoints, so a resumed run still compares against its true start).
    initial_path = out_dir / "initial.pt"
    if rank == 0 and not resume:
        _save_weights(model, initial_path)

    def checkpoint(path: Path) -> None:
        save_checkpoint(
            path,
            make_state(
                cfg=cfg,
                model=model,
                adapter=adapter,
                optimizer=optimizer,
                step=step,
                epoch=math.ceil(step / steps_per_epoch),
                data_stats=data.stats.to_dict(),
                stores=data.stores.provenance(),
                early_stop=early.state(),
                history=history,
                num_classes=space.num_classes,
            ),
        )

    loader = train_loader(
        data.train_set,
        data.target_set,
        cfg,
        steps_per_epoch,
        total_steps,
        start_step,
        rank,
        world,
        pin_memory=device.type == "cuda",
    )
    batches = iter(loader)
    log = _JsonlLog(out_dir / "metrics.jsonl") if rank == 0 else _NullLog()
    bar = tqdm(
        total=total_steps, initial=start_step, disable=not (cfg.progress and rank == 0), unit="step"
    )
    terms = _EpochTerms(cfg.curve_every or max(1, steps_per_epoch // 10))
    t_epoch, step_seconds = time.perf_counter(), 0.0
    stopped_early = early.stopped  # a resumed run that had already stopped stays stopped

    # 4. The loop: evaluate and checkpoint at every epoch's end (and the last step), then step.
    model.train()
    while not stopped_early:
        last_step = step == total_steps
        if step > start_step and (step % steps_per_epoch == 0 or last_step):
            epoch = math.ceil(step / steps_per_epoch)
            dist.sync_buffers((model, adapter), world)
            if rank == 0:
                if epoch % cfg.eval_every == 0 or last_step:
                    results = evaluate_splits(
                        model,
                        adapter,
                        data.val_sets,
                        data.val_loaders,
                        data.calibration_set,
                        cfg,
                        space,
                        device,
                    )
                    value = results[split][metric]
                    improved = early.update(value, epoch)
                    record = {
                        "epoch": epoch,
                        "step": step,
                        "lr": lr_at(cfg, step - 1, total_steps, steps_per_epoch),
                        "time_s": round(time.perf_counter() - t_epoch, 3),
                        "train_s": round(step_seconds, 3),  # the steps alone, no evaluation
                        "train": terms.means(),
                        "train_curve": terms.curve(),
                        **results,
                        "select": {"metric": f"{split}/{metric}", "value": value, **early.state()},
                    }
                    _check_finite(record["train"], epoch)
                    history.append(_summary(record))
                    log.write(record)
                    bar.set_postfix({f"{split}/{metric}": f"{value:.3f}"})
                    if improved:
                        checkpoint(best_path)
                checkpoint(last_path)
            stopped_early = dist.broadcast_flag(early.stopped, world, device)
            terms.reset()
            t_epoch, step_seconds = time.perf_counter(), 0.0
            model.train()
            if stopped_early:
                break
        if last_step:
            break
        if stop_at_step is not None and step >= stop_at_step:
            dist.sync_buffers((model, adapter), world)
            if rank == 0:
                checkpoint(last_path)
            break

        # One step: source batch (task loss), target batch (adaptation loss), update.
        t_step = time.perf_counter()
        batch = _to_device(next(batches), device, memory_format(cfg))
        lr = lr_at(cfg, step, total_steps, steps_per_epoch)
        for group in optimizer.param_groups:
            group["lr"] = lr * group["lr_scale"]
        with autocast(cfg, device):
            loss, logs = _step_loss(
                model, adapter, batch, cfg, class_weights, things, step / total_steps
            )
        loss.backward()
        dist.all_reduce_grads(params, world)
        if cfg.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        step_seconds += time.perf_counter() - t_step
        step += 1
        terms.add(step, logs)
        bar.update(1)

    # 5. The result, and what the run learned.
    bar.close()
    dist.check_replicas(model, world)
    epoch = math.ceil(step / steps_per_epoch)
    result = TrainResult(out_dir, step, epoch, early.best, early.best_epoch, stopped_early, history)
    if rank == 0 and initial_path.exists():
        initial = torch.load(initial_path, map_location="cpu", weights_only=True)
        result.learning = learning_report(cfg.method, history, initial, model.state_dict())
    if rank == 0 and (step == total_steps or stopped_early):
        # The commit that trained it, so that a report can say which code made its numbers.
        # Written whole or not at all: the benchmark takes a run with a result.json as done.
        record = {**to_jsonable(result.__dict__, strict=True), "git_sha": git_sha()}
        write_json(out_dir / "result.json", record)
    dist.close(own_group)
    return result


def _step_loss(model, adapter, batch: dict, cfg: TrainConfig, class_weights, things, progress):
    # The task loss of the source batch, plus the adapter's loss of the target batch.
    source, target = batch["source"], batch.get("target")
    source_out = model(source["image"])
    loss, logs = panoptic_loss(
        source_out,
        source,
        class_weights,
        things,
        cfg.lovasz_weight,
        cfg.center_weight,
        cfg.offset_weight,
        cfg.semantic_only,
        center_kind=cfg.center_loss,
    )
    if adapter is not None:
        image = adapter.prepare_target(target["image"])
        with target_batch_norm(model, target_stats(adapter), cfg.target_bn):
            with torch.set_grad_enabled(cfg.target_backward and torch.is_grad_enabled()):
                target_out = model(image)
        adapt_loss, adapt_logs = adapter.loss(
            source_out, target_out, source, target, progress=progress
        )
        loss = loss + adapt_loss
        logs.update(adapt_logs, adapt=adapt_loss.detach())
    return loss, logs


# --- setting a run up -------------------------------------------------------------------------


def _resumed_state(cfg: TrainConfig, last_path: Path, resume: bool) -> dict | None:
    # The checkpoint a resumed run continues; a fresh run must not overwrite another's.
    if not resume:
        if last_path.exists():
            raise ConfigError(
                f"{last_path.parent} already holds a run (last.pt): resume it with --resume, "
                "or set out_dir"
            )
        return None
    state = load_checkpoint(last_path)
    check_same_run(state, cfg, last_path)
    return state


def _run_data(cfg: TrainConfig, shards_dir, world: int, stats_dict: dict | None) -> RunData:
    # The stores and sets of a run; statistics from the checkpoint it continues, else computed.
    stores = select_stores(cfg, shards_dir)
    space = stores.space
    stats = (
        DataStats.from_dict(stats_dict)
        if stats_dict is not None
        else compute_stats(stores.train, space, cfg.class_weight_power)
    )

    train_set = training_set(stores.train, stats, space, cfg)
    steps_per_epoch = cfg.steps_per_epoch or len(train_set) // (cfg.batch_size * world)
    if steps_per_epoch == 0:
        raise DataError(
            stores.train[0].path,
            f"{len(train_set)} training scans are fewer than one batch "
            f"({cfg.batch_size} x {world} ranks)",
        )
    splits = [("source_val", stores.source_val)]
    if cfg.val_target:
        splits.append(("target_val", stores.target_val))
    val_sets = {
        name: ShardSet(infos, stats, space, with_points=cfg.eval_on_points, targets=False)
        for name, infos in splits
    }
    val_sets = {k: v for k, v in val_sets.items() if len(v)}
    calibration = None
    if cfg.calibrates and "target_val" in val_sets:
        if not stores.target_train:
            raise DataError(shards_dir, "PDC-Lite recalibrates on target/train scans: none found")
        calibration = calibration_set(stores.target_train, stats, space, cfg)
    split = cfg.selection[0]
    if split not in val_sets:
        raise DataError(
            shards_dir, f"select_metric needs a {split.replace('_', '/')} store, none found"
        )
    return RunData(
        stores=stores,
        stats=stats,
        train_set=train_set,
        target_set=(
            target_training_set(stores.target_train, stats, space, cfg) if cfg.adapts else None
        ),
        val_sets=val_sets,
        val_loaders={
            k: eval_loader(v, cfg.eval_batch_size, cfg.workers, persistent=True)
            for k, v in val_sets.items()
        },
        calibration_set=calibration,
        steps_per_epoch=steps_per_epoch,
        total_steps=cfg.steps or cfg.epochs * steps_per_epoch,
    )


def _restore(cfg, state, init, last_path, model, adapter, optimizer, early) -> tuple[int, list]:
    # A fine-tuning run starts from init's weights (and its target statistics from them); a
    # resumed run continues everything from its last checkpoint. Returns (step, history).
    if init is not None:
        restore_module(model, init["model"], "model", Path(cfg.init_from))
        if target_stats(adapter) is not None:
            adapter.target_stats.reset_from(model)
    if state is None:
        return 0, []
    restore_module(model, state["model"], "model", last_path)
    if adapter is not None and state["adapter"] is not None:
        restore_module(adapter, state["adapter"], "adapter", last_path)
    optimizer.load_state_dict(state["optimizer"])
    early.load(state["early_stop"])
    restore_rng(state)
    return state["step"], list(state["history"])


def _save_weights(model: torch.nn.Module, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({k: v.detach().cpu().clone() for k, v in model.state_dict().items()}, path)


def _to_device(batch: dict, device: torch.device, layout=torch.contiguous_format) -> dict:
    def move(k, v):
        if not isinstance(v, torch.Tensor):
            return v
        v = v.to(device, non_blocking=True)
        return v.contiguous(memory_format=layout) if k == "image" else v

    return {side: {k: move(k, v) for k, v in b.items()} for side, b in batch.items()}


def _means(sums: dict[str, float]) -> dict[str, float]:
    # Each term's mean over the steps summed (``_n`` counts them).
    n = max(sums.get("_n", 1), 1)
    return {k: v / n for k, v in sums.items() if k != "_n"}


class _EpochTerms:
    """The logged terms of an epoch: their means over it, and over every ``every`` steps."""

    def __init__(self, every: int):
        self.every = every
        self.reset()

    def reset(self) -> None:
        self._epoch: dict[str, float] = {}
        self._window: dict[str, float] = {}
        self._points: list[dict] = []
        self._last = 0

    def add(self, step: int, logs: dict) -> None:
        """The logs of the step that brought the run to ``step``."""
        for sums in (self._epoch, self._window):
            for k, v in logs.items():
                sums[k] = sums.get(k, 0.0) + float(v)
            sums["_n"] = sums.get("_n", 0) + 1
        self._last = step
        if step % self.every == 0:
            self._points.append({"step": step, **_means(self._window)})
            self._window = {}

    def means(self) -> dict[str, float]:
        """Each term's mean over the epoch."""
        return _means(self._epoch)

    def curve(self) -> list[dict]:
        """The epoch's points, a last partial window included."""
        if self._window:
            return [*self._points, {"step": self._last, **_means(self._window)}]
        return list(self._points)


def _check_finite(train_logs: dict, epoch: int) -> None:
    bad = {k: v for k, v in train_logs.items() if not math.isfinite(v)}
    if bad:
        raise AdaptLPSError(
            f"training diverged in epoch {epoch}: {bad} (try a lower lr or grad_clip)"
        )


def _summary(record: dict) -> dict:
    # History kept in checkpoints: the headline numbers of each evaluation.
    keys = ("PQ", "SQ", "RQ", "mIoU", "PQ_dagger", "PQ_th", "PQ_st")
    out = {k: record[k] for k in ("epoch", "step", "lr")}
    for split in ("source_val", "target_val"):
        if split in record:
            out[split] = {k: record[split][k] for k in keys}
    out["train"] = record["train"]
    out["train_curve"] = record.get("train_curve", [])
    return out


class _JsonlLog:
    """Appends one JSON object per line."""

    def __init__(self, path: Path):
        self.path = path
        path.parent.mkdir(parents=True, exist_ok=True)

    def write(self, record: dict) -> None:
        with self.path.open("a") as f:
            f.write(json.dumps(to_jsonable(record, strict=True)) + "\n")


class _NullLog:
    """Logging switched off (ranks other than 0)."""

    def write(self, record: dict) -> None:
        pass
