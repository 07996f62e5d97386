"""The training loop, evaluation, and evaluation of a saved checkpoint.

``train`` reads top-down (STYLE.md, "Trainer loop"): seed, device and autocast; stores,
loaders, model, adapter and optimiser; resume; then one ``while True`` loop that evaluates,
checkpoints and early-stops at each epoch's end, and otherwise takes one step.

Several processes: started by ``torchrun``, each rank trains on its own slice of every batch
slot (data.RunSampler) and gradients are averaged with one all-reduce per step. The model is
called twice per step (source, then target) and the adapter's parameters train with it, so the
gradients are reduced explicitly rather than through the DistributedDataParallel wrapper; batch
norm statistics are averaged across ranks before each evaluation and checkpoint. Rank 0
evaluates, logs and writes checkpoints.
"""

from __future__ import annotations

import contextlib
import copy
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from adaptlps.shared.errors import AdaptLPSError, ConfigError, DataError
from adaptlps.shared.labels import LabelSpace, label_space
from adaptlps.train.checkpoint import (
    check_same_run,
    config_of,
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
    compute_stats,
    eval_loader,
    find_stores,
    select_stores,
    train_loader,
)
from adaptlps.train.diagnostics import learning_report
from adaptlps.train.losses import panoptic_loss
from adaptlps.train.metrics import PanopticEvaluator
from adaptlps.train.model import build_model
from adaptlps.train.postprocess import panoptic_from_outputs, to_points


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


def lr_at(cfg: TrainConfig, step: int, total_steps: int, steps_per_epoch: int) -> float:
    """The learning rate of a step (a pure function of the step).

    ``step`` schedule: SGD x ``lr_gamma`` at each of ``lr_milestones`` (fractions of the run);
    Adam(W) x ``adam_epoch_decay`` per epoch. ``cosine``: half a cosine from the base lr to
    ``lr_final`` x it over the steps after the warm-up. All with a linear warm-up over
    ``warmup_steps``.
    """
    if cfg.lr_schedule == "cosine":
        span = max(total_steps - cfg.warmup_steps, 1)
        t = min(max(step - cfg.warmup_steps, 0) / span, 1.0)
        factor = cfg.lr_final + (1 - cfg.lr_final) * 0.5 * (1 + math.cos(math.pi * t))
    elif cfg.optimizer == "sgd":
        factor = cfg.lr_gamma ** sum(step >= m * total_steps for m in cfg.lr_milestones)
    else:
        factor = cfg.adam_epoch_decay ** (step // steps_per_epoch)
    if step < cfg.warmup_steps:
        factor *= (step + 1) / cfg.warmup_steps
    return cfg.base_lr * factor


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
    # 1. Seed, device, autocast, processes.
    torch.manual_seed(cfg.seed)
    device = _device(cfg)
    rank, world, own_group = _init_distributed(device)
    autocast = (
        torch.autocast("cuda", dtype=torch.bfloat16)
        if cfg.amp and device.type == "cuda"
        else contextlib.nullcontext()
    )
    out_dir = Path(cfg.out_dir)
    last_path, best_path = out_dir / "last.pt", out_dir / "best.pt"

    # 2. Stores and loaders; the statistics of a resumed run come from its checkpoint.
    stores = select_stores(cfg, shards_dir)
    space = stores.space
    state = None
    if resume:
        state = load_checkpoint(last_path)
        check_same_run(state, cfg, last_path)
    elif last_path.exists():
        raise ConfigError(
            f"{out_dir} already holds a run (last.pt): resume it with --resume, or set out_dir"
        )
    init = None
    if cfg.init_from and not resume:
        init = load_checkpoint(Path(cfg.init_from))
    stats = (
        DataStats.from_dict((state or init)["data_stats"])
        if state or init
        else compute_stats(stores.train, space, cfg.class_weight_power)
    )

    def augmented(infos) -> ShardSet:
        return ShardSet(
            infos, stats, space, cfg.crop_width, cfg.flip, cfg.center_sigma, offsets=cfg.offsets
        )

    train_set = augmented(stores.train)
    target_set = augmented(stores.target_train) if cfg.adapts else None
    steps_per_epoch = cfg.steps_per_epoch or len(train_set) // (cfg.batch_size * world)
    if steps_per_epoch == 0:
        raise DataError(
            stores.train[0].path,
            f"{len(train_set)} training scans are fewer than one batch "
            f"({cfg.batch_size} x {world} ranks)",
        )
    total_steps = cfg.steps or cfg.epochs * steps_per_epoch
    val_sets = {
        name: ShardSet(infos, stats, space, with_points=cfg.eval_on_points, targets=False)
        for name, infos in (("source_val", stores.source_val), ("target_val", stores.target_val))
    }
    val_sets = {k: v for k, v in val_sets.items() if len(v)}
    val_loaders = {
        k: eval_loader(v, cfg.eval_batch_size, cfg.workers, persistent=True)
        for k, v in val_sets.items()
    }
    calibration_set = None
    if cfg.calibrates and "target_val" in val_sets:
        if not stores.target_train:
            raise DataError(shards_dir, "PDC-Lite recalibrates on target/train scans: none found")
        calibration_set = ShardSet(stores.target_train, stats, space, targets=False)
    split, metric = cfg.selection
    if split not in val_sets:
        raise DataError(
            shards_dir, f"select_metric needs a {split.replace('_', '/')} store, none found"
        )

    # 3. Model, adapter, optimiser; then resume.
    model = build_model(cfg, space.num_classes).to(device, memory_format=_memory_format(cfg))
    if world > 1 and device.type == "cuda":
        # One set of batch statistics across the ranks' slices of each batch.
        model = torch.nn.SyncBatchNorm.convert_sync_batchnorm(model)
    adapter = _build_adapter(cfg, model, device)
    groups = _param_groups(cfg, model, adapter)
    params = [p for g in groups for p in g["params"]]
    if cfg.optimizer == "sgd":
        optimizer = torch.optim.SGD(
            groups, lr=cfg.base_lr, momentum=cfg.momentum, weight_decay=cfg.weight_decay
        )
    else:
        adam = torch.optim.Adam if cfg.optimizer == "adam" else torch.optim.AdamW
        optimizer = adam(groups, lr=cfg.base_lr, betas=(0.9, 0.99), weight_decay=cfg.weight_decay)
    class_weights = torch.as_tensor(stats.class_weights, device=device)
    things = torch.as_tensor(space.thing_mask(), device=device)
    step, history = 0, []
    early = {"best": -math.inf, "best_epoch": 0, "bad": 0}
    if init is not None:
        restore_module(model, init["model"], "model", Path(cfg.init_from))
        if _target_stats(adapter) is not None:
            adapter.target_stats.reset_from(model)
    if state:
        restore_module(model, state["model"], "model", last_path)
        if adapter is not None and state["adapter"] is not None:
            restore_module(adapter, state["adapter"], "adapter", last_path)
        optimizer.load_state_dict(state["optimizer"])
        step, history, early = state["step"], list(state["history"]), dict(state["early_stop"])
        restore_rng(state)
    start_step = step
    # The weights the run started from, for the learned-ness report (kept beside the
    # checkpoints, so a resumed run still compares against its true start).
    initial_path = out_dir / "initial.pt"
    if rank == 0 and not resume:
        out_dir.mkdir(parents=True, exist_ok=True)
        torch.save(
            {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}, initial_path
        )
    loader = train_loader(
        train_set,
        target_set,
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
    running: dict[str, float] = {}
    t_epoch, step_seconds = time.perf_counter(), 0.0
    # A resumed run that had already stopped early stays stopped.
    stopped_early = bool(cfg.patience) and early["bad"] >= cfg.patience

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
                data_stats=stats.to_dict(),
                stores=stores.provenance(),
                early_stop=early,
                history=history,
                num_classes=space.num_classes,
            ),
        )

    # 4. The loop: evaluate and checkpoint at every epoch's end (and the last step), then step.
    model.train()
    while not stopped_early:
        last_step = step == total_steps
        if step > start_step and (step % steps_per_epoch == 0 or last_step):
            epoch = math.ceil(step / steps_per_epoch)
            _sync_buffers(model, adapter, world)
            stop = False
            if rank == 0:
                if epoch % cfg.eval_every == 0 or last_step:
                    results = {
                        name: evaluate(
                            _target_model(model, adapter, calibration_set, cfg, device)
                            if name == "target_val"
                            else model,
                            shards,
                            cfg,
                            space,
                            device,
                            adapter=adapter if name == "target_val" else None,
                            loader=val_loaders[name],
                        )
                        for name, shards in val_sets.items()
                    }
                    value = results[split][metric]
                    improved = value > early["best"]  # NaN never improves
                    if improved:
                        early.update(best=value, best_epoch=epoch, bad=0)
                    else:
                        early["bad"] += 1
                    stop = bool(cfg.patience) and early["bad"] >= cfg.patience
                    record = {
                        "epoch": epoch,
                        "step": step,
                        "lr": lr_at(cfg, step - 1, total_steps, steps_per_epoch),
                        "time_s": round(time.perf_counter() - t_epoch, 3),
                        "train_s": round(step_seconds, 3),  # the steps alone, no evaluation
                        "train": {
                            k: v / max(running.get("_n", 1), 1)
                            for k, v in running.items()
                            if k != "_n"
                        },
                        **results,
                        "select": {"metric": f"{split}/{metric}", "value": value, **early},
                    }
                    _check_finite(record["train"], epoch)
                    history.append(_summary(record))
                    log.write(record)
                    bar.set_postfix({f"{split}/{metric}": f"{value:.3f}"})
                    if improved:
                        checkpoint(best_path)
                checkpoint(last_path)
            stop = _broadcast_flag(stop, world, device)
            running, t_epoch, step_seconds = {}, time.perf_counter(), 0.0
            model.train()
            if stop:
                stopped_early = True
                break
        if last_step:
            break
        if stop_at_step is not None and step >= stop_at_step:
            _sync_buffers(model, adapter, world)
            if rank == 0:
                checkpoint(last_path)
            break

        # One step: source batch (task loss), target batch (adaptation loss), update.
        t_step = time.perf_counter()
        batch = _to_device(next(batches), device, _memory_format(cfg))
        lr = lr_at(cfg, step, total_steps, steps_per_epoch)
        for group in optimizer.param_groups:
            group["lr"] = lr * group["lr_scale"]
        source, target = batch["source"], batch.get("target")
        with autocast:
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
                with _target_batch_norm(model, adapter, cfg):
                    target_out = model(adapter.prepare_target(target["image"]))
                adapt_loss, adapt_logs = adapter.loss(
                    source_out, target_out, source, target, progress=step / total_steps
                )
                loss = loss + adapt_loss
                logs.update(adapt_logs, adapt=adapt_loss.detach())
        loss.backward()
        if world > 1:
            _all_reduce_grads(params, world)
        if cfg.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        for k, v in logs.items():
            running[k] = running.get(k, 0.0) + float(v)
        running["_n"] = running.get("_n", 0) + 1
        step_seconds += time.perf_counter() - t_step
        step += 1
        bar.update(1)

    bar.close()
    _check_replicas(model, world)
    result = TrainResult(
        out_dir,
        step,
        math.ceil(step / steps_per_epoch),
        early["best"],
        early["best_epoch"],
        stopped_early,
        history,
    )
    if rank == 0 and initial_path.exists():
        initial = torch.load(initial_path, map_location="cpu", weights_only=True)
        result.learning = learning_report(cfg.method, history, initial, model.state_dict())
    if rank == 0 and (step == total_steps or stopped_early):
        (out_dir / "result.json").write_text(json.dumps(_jsonable(result.__dict__), indent=2))
    if own_group:
        torch.distributed.destroy_process_group()
    return result


@torch.no_grad()
def evaluate(
    model: torch.nn.Module,
    shards: ShardSet,
    cfg: TrainConfig,
    space: LabelSpace,
    device: torch.device,
    adapter: torch.nn.Module | None = None,
    loader: torch.utils.data.DataLoader | None = None,
) -> dict:
    """PQ, SQ, RQ and IoU of a model on every scan of a ShardSet.

    Scans are evaluated on every 3D point when the store keeps per-point labels (and
    ``cfg.eval_on_points``), else on the valid pixels. Ground-truth instance ids of stuff classes
    are set to 0 so each stuff class is one segment per scan.

    Args:
        adapter: when given, images go through ``adapter.prepare_target`` (target data).
        loader: ``eval_loader(shards)`` to reuse (a run's persistent one); default: a new one.

    Returns:
        ``PanopticEvaluator.compute()``.
    """
    was_training = model.training
    adapter_training = adapter.training if adapter is not None else False
    model.eval()
    if adapter is not None:
        adapter.eval()
    evaluator = PanopticEvaluator(
        space.num_classes, space.ignore_index, space.things, cfg.eval_min_points, space.names
    )
    is_thing = space.thing_mask()
    autocast = (
        torch.autocast("cuda", dtype=torch.bfloat16)
        if cfg.amp and device.type == "cuda"
        else contextlib.nullcontext()
    )
    if loader is None:
        loader = eval_loader(shards, cfg.eval_batch_size, cfg.workers)
    for batch in loader:
        b = batch["source"]
        image = b["image"].to(device).contiguous(memory_format=_memory_format(cfg))
        if adapter is not None:
            image = adapter.prepare_target(image)
        with autocast:
            out = model(image)
        sem, inst = panoptic_of(out, b["mask"].to(device), cfg, space, b["xyz"].to(device))
        sem, inst = sem.cpu().numpy(), inst.cpu().numpy()
        preds_s, preds_i, gts_s, gts_i = [], [], [], []
        for j in range(len(sem)):
            if "point_row" in b:
                ps, pi = to_points(
                    sem[j], inst[j], b["point_row"][j].numpy(), b["point_col"][j].numpy()
                )
                gs, gi = b["point_semantic"][j].numpy(), b["point_instance"][j].numpy()
            else:
                valid = b["mask"][j].numpy()
                ps, pi = sem[j][valid], inst[j][valid]
                gs, gi = b["semantic"][j].numpy()[valid], b["instance"][j].numpy()[valid]
            preds_s.append(ps)
            preds_i.append(pi)
            gts_s.append(gs)
            gts_i.append(np.where(is_thing[gs], gi, 0))
        evaluator.add(preds_s, preds_i, gts_s, gts_i)
    model.train(was_training)
    if adapter is not None:
        adapter.train(adapter_training)
    return evaluator.compute()


def panoptic_of(
    out: dict,
    mask: torch.Tensor,
    cfg: TrainConfig,
    space: LabelSpace,
    xyz: torch.Tensor | None = None,
):
    """Semantic and instance ids (B, H, W) from the network's outputs, as the run sets them.

    ``xyz`` (B, 3, H, W): the pixels' points in metres, needed with metric offsets.
    """
    return panoptic_from_outputs(
        out["semantic_logits"],
        out["center"],
        out["offset"],
        () if cfg.semantic_only else space.things,
        cfg.center_threshold,
        cfg.nms_kernel,
        cfg.top_k,
        mask=mask,
        ignore_index=space.ignore_index,
        xyz=xyz,
    )


@dataclass
class EvalModel:
    """A checkpoint ready to evaluate: its network (recalibrated if asked), adapter and setting."""

    model: torch.nn.Module
    adapter: torch.nn.Module | None
    cfg: TrainConfig
    space: LabelSpace
    stats: DataStats
    calibration: str
    device: torch.device


def load_for_evaluation(
    path: str | Path,
    shards_dir: str | Path,
    calibration: str = "auto",
    role: str = "target",
    dataset: str | None = None,
    workers: int | None = None,
    device: torch.device | None = None,
) -> EvalModel:
    """Load a checkpoint and recalibrate its batch norms on ``role``'s training stores if asked.

    Args:
        calibration: ``auto`` (as the run evaluated), ``none``, ``pdc-lite`` or ``pdc``.
        role, dataset: which stores (see ``evaluate_checkpoint``).
        workers: loader processes (default: the checkpoint's).
        device: default: the checkpoint's setting.
    """
    state = load_checkpoint(path)
    cfg = config_of(state, path)
    if workers is not None:
        cfg = _replace(cfg, workers=workers)
    if role not in ("target", "source"):
        raise ConfigError(f"role must be target or source, got {role!r}")
    if dataset:
        cfg = _replace(cfg, **{f"{role}_dataset": dataset})
    device = device or _device(cfg)
    space = label_space(cfg.label_space)
    if state["num_classes"] != space.num_classes:
        raise ConfigError(
            f"{path}: {state['num_classes']} classes but label space {space.name} "
            f"has {space.num_classes}"
        )
    stats = DataStats.from_dict(state["data_stats"])
    model = build_model(cfg, space.num_classes).to(device, memory_format=_memory_format(cfg))
    restore_module(model, state["model"], "model", path)
    adapter = None
    if state["adapter"] is not None:
        adapter = _build_adapter(cfg, model, device)
        if adapter is not None:
            restore_module(adapter, state["adapter"], "adapter", path)
    if calibration == "auto":
        calibration = "pdc-lite" if cfg.calibrates else "none"
    if calibration not in ("none", "pdc-lite", "pdc"):
        raise ConfigError(f"calibration must be auto, none, pdc-lite or pdc, got {calibration!r}")
    cal = None
    if calibration != "none":
        cal = ShardSet(find_stores(cfg, shards_dir, role, "train"), stats, space, targets=False)
    mode = "first" if calibration == "pdc-lite" else "all"
    if role == "target":  # the run's target statistics apply to target scans only
        model = _target_model(model, adapter, cal, cfg, device, mode)
    elif cal is not None:
        model = _calibrated(model, adapter, cal, cfg, device, mode=mode)
    return EvalModel(model, adapter, cfg, space, stats, calibration, device)


def evaluate_checkpoint(
    path: str | Path,
    shards_dir: str | Path,
    split: str = "val",
    calibration: str = "auto",
    workers: int | None = None,
    dataset: str | None = None,
    role: str = "target",
) -> dict:
    """Evaluate a checkpoint on the target (or source) stores of one split.

    Args:
        path: a checkpoint written by ``train``.
        shards_dir: folder of shard stores (<role>/<split>, and <role>/train for calibration).
        calibration: ``auto`` (as the run evaluated), ``none``, ``pdc-lite`` (the first batch
            norm) or ``pdc`` (every batch norm, progressively).
        workers: loader processes (default: the checkpoint's).
        dataset: evaluate on this dataset's stores instead of the run's (cross-domain tests).
        role: ``target`` (the real scans projected with their own sensor) or ``source``.

    Returns:
        ``{"checkpoint", "split", "calibration", "label_space",
        "metrics": PanopticEvaluator.compute()}``.
    """
    m = load_for_evaluation(path, shards_dir, calibration, role, dataset, workers)
    stores = find_stores(m.cfg, shards_dir, role, split)
    shards = ShardSet(stores, m.stats, m.space, with_points=m.cfg.eval_on_points, targets=False)
    metrics = evaluate(m.model, shards, m.cfg, m.space, m.device, adapter=m.adapter)
    return {
        "checkpoint": str(path),
        "split": split,
        "role": role,
        "dataset": stores[0].attrs.get("dataset", ""),
        "calibration": m.calibration,
        "label_space": m.space.name,
        "metrics": metrics,
    }


# --- helpers ----------------------------------------------------------------------------------


def _device(cfg: TrainConfig) -> torch.device:
    if cfg.device == "cpu" or (cfg.device == "auto" and not torch.cuda.is_available()):
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise ConfigError("device=cuda but no CUDA device is available")
    return torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))


def _init_distributed(device: torch.device) -> tuple[int, int, bool]:
    world = int(os.environ.get("WORLD_SIZE", 1))
    if world <= 1:
        return 0, 1, False
    dist = torch.distributed
    if dist.is_initialized():
        return dist.get_rank(), dist.get_world_size(), False
    if device.type == "cuda":
        torch.cuda.set_device(device)
    dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return dist.get_rank(), dist.get_world_size(), True


def _all_reduce_grads(params: list[torch.nn.Parameter], world: int) -> None:
    # One all-reduce over all gradients flattened together (parameters without a gradient this
    # step contribute zeros, so every rank sends the same layout).
    grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in params]
    flat = torch.cat([g.reshape(-1) for g in grads])
    torch.distributed.all_reduce(flat)
    flat /= world
    offset = 0
    for p, g in zip(params, grads, strict=True):
        n = g.numel()
        p.grad = flat[offset : offset + n].view_as(p).clone()
        offset += n


def _sync_buffers(model, adapter, world: int) -> None:
    if world <= 1:
        return
    for module in (model, adapter):
        if module is None:
            continue
        for buf in module.buffers():
            if buf.is_floating_point():
                torch.distributed.all_reduce(buf)
                buf /= world


def _check_replicas(model: torch.nn.Module, world: int) -> None:
    # Every rank must hold the same weights; a mismatch means the gradient reduction is broken.
    if world <= 1:
        return
    # reshape, not parameters_to_vector's view: channels_last weights are not contiguous
    flat = torch.cat([p.detach().reshape(-1) for p in model.parameters()])
    reference = flat.clone()
    torch.distributed.broadcast(reference, 0)
    if not torch.equal(flat, reference):
        raise AdaptLPSError(f"rank {torch.distributed.get_rank()}: weights differ from rank 0's")


def _broadcast_flag(flag: bool, world: int, device: torch.device) -> bool:
    if world <= 1:
        return flag
    t = torch.tensor([int(flag)], device=device)  # NCCL only moves CUDA tensors
    torch.distributed.broadcast(t, 0)
    return bool(t.item())


def _param_groups(cfg: TrainConfig, model: torch.nn.Module, adapter) -> list[dict]:
    # IMN starts as the identity and must learn a large shift (nuScenes' intensities are about a
    # quarter of KITTI's), so it gets its own learning rate; everything else the run's.
    imn = getattr(adapter, "imn", None) if adapter is not None else None
    imn_params = list(imn.parameters()) if imn is not None else []
    own = {id(p) for p in imn_params}
    rest = list(model.parameters())
    if adapter is not None:
        rest += [p for p in adapter.parameters() if id(p) not in own]
    groups = [{"params": rest, "lr_scale": 1.0}]
    if imn_params:
        groups.append({"params": imn_params, "lr_scale": cfg.imn_lr_scale})
    return groups


def _target_stats(adapter):
    # The run's target batch-norm statistics (target_bn = "domain"), or None.
    return getattr(adapter, "target_stats", None)


def _target_batch_norm(model: torch.nn.Module, adapter, cfg: TrainConfig):
    # How a target batch passes the batch norms in training (TrainConfig.target_bn).
    stats = _target_stats(adapter)
    if stats is not None:
        return stats.swapped_in(model)
    return _running_stats_kept(model, cfg.target_bn == "batch")


def _target_model(model, adapter, calibration_set, cfg: TrainConfig, device, mode="first"):
    # The network as it meets target scans: target batch-norm statistics where the run kept
    # them, then PDC-Lite (mode "first") or PDC ("all") where it recalibrates.
    stats = _target_stats(adapter)
    if stats is not None:
        model = stats.applied_to(model).eval()
    if calibration_set is not None:
        model = _calibrated(model, adapter, calibration_set, cfg, device, mode=mode)
    return model


@contextlib.contextmanager
def _running_stats_kept(model: torch.nn.Module, keep: bool):
    """Batch norms normalise with the batch's statistics but keep their running ones (``keep``).

    Target batches in training: their own statistics normalise them (as PDC-Lite's recalibrated
    first layer and the aligned later ones will at evaluation), while the running statistics
    stay the source's, so source validation sees the network it was trained as.
    """
    if not keep:
        yield
        return
    layers = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    # momentum 0 leaves the running statistics as they are (restoring them afterwards would
    # change tensors autograd saved); only the batch counter needs putting back.
    saved = [(m.momentum, m.num_batches_tracked.clone()) for m in layers]
    for m in layers:
        m.momentum = 0.0
    try:
        yield
    finally:
        for m, (momentum, count) in zip(layers, saved, strict=True):
            m.momentum = momentum
            m.num_batches_tracked.copy_(count)


def _build_adapter(cfg: TrainConfig, model: torch.nn.Module, device: torch.device):
    if not cfg.adapts:
        return None
    try:
        from adaptlps.train.adapt import build_adapter
    except ModuleNotFoundError as err:
        if err.name != "adaptlps.train.adapt":
            raise
        raise ConfigError(
            f"method {cfg.method} needs adaptlps.train.adapt, which is not installed"
        ) from None
    adapter = build_adapter(cfg, model)
    return adapter.to(device) if adapter is not None else None


def _calibrated(model, adapter, shards: ShardSet, cfg: TrainConfig, device, mode: str = "first"):
    """A copy of the model whose batch norm is recalibrated on target scans (PDC-Lite / PDC)."""
    try:
        from adaptlps.train.calibration import recalibrate_bn
    except ModuleNotFoundError as err:
        if err.name != "adaptlps.train.calibration":
            raise
        raise ConfigError(
            "pdc_lite needs adaptlps.train.calibration, which is not installed"
        ) from None
    calibrated = copy.deepcopy(model)
    recalibrate_bn(calibrated, _PreparedBatches(shards, adapter, cfg, device), mode=mode)
    calibrated.eval()
    return calibrated


class _PreparedBatches:
    """Target batches as the model sees them: on the device and through IMN (in eval mode).

    Re-iterable (each pass reads the store again), so PDC's one pass per layer needs no copy of
    the whole target set in memory.
    """

    def __init__(self, shards: ShardSet, adapter, cfg: TrainConfig, device):
        self.shards, self.adapter, self.cfg, self.device = shards, adapter, cfg, device

    def __len__(self) -> int:
        return math.ceil(len(self.shards) / self.cfg.eval_batch_size)

    def __iter__(self):
        adapter = self.adapter
        training = adapter.training if adapter is not None else False
        try:
            if adapter is not None:
                adapter.eval()
            for batch in eval_loader(self.shards, self.cfg.eval_batch_size, self.cfg.workers):
                b = {
                    k: v.to(self.device)
                    for k, v in batch["source"].items()
                    if isinstance(v, torch.Tensor)
                }
                if adapter is not None:
                    with torch.no_grad():
                        b["image"] = adapter.prepare_target(b["image"])
                yield b
        finally:
            if adapter is not None:
                adapter.train(training)


def _memory_format(cfg: TrainConfig) -> torch.memory_format:
    return torch.channels_last if cfg.channels_last else torch.contiguous_format


def _to_device(batch: dict, device: torch.device, memory_format=torch.contiguous_format) -> dict:
    def move(k, v):
        if not isinstance(v, torch.Tensor):
            return v
        v = v.to(device, non_blocking=True)
        return v.contiguous(memory_format=memory_format) if k == "image" else v

    return {side: {k: move(k, v) for k, v in b.items()} for side, b in batch.items()}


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
    return out


def _replace(cfg: TrainConfig, **changes) -> TrainConfig:
    import dataclasses

    return dataclasses.replace(cfg, **changes)


def _jsonable(value):
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, np.generic):
        return value.item()
    return value


class _JsonlLog:
    """Appends one JSON object per line."""

    def __init__(self, path: Path):
        self.path = path
        path.parent.mkdir(parents=True, exist_ok=True)

    def write(self, record: dict) -> None:
        with self.path.open("a") as f:
            f.write(json.dumps(_jsonable(record)) + "\n")


class _NullLog:
    """Logging switched off (ranks other than 0)."""

    def write(self, record: dict) -> None:
        pass
