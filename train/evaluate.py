"""Evaluation: PQ/SQ/RQ/mIoU of a network on shard stores, during a run and from a checkpoint.

A network meets target scans as the run trained it to (``target_model``): with the run's
target batch-norm statistics where it kept them (``target_bn = "domain"``), then recalibrated
by PDC-Lite (the first batch norm) or PDC (every one) where the run asks, and through IMN
(``adapter.prepare_target``). Source scans see the network as it is.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from adaptlps.shared.errors import ConfigError
from adaptlps.shared.labels import LabelSpace, label_space
from adaptlps.train.adapt import build_adapter
from adaptlps.train.calibration import recalibrate_bn
from adaptlps.train.checkpoint import config_of, load_checkpoint, restore_module
from adaptlps.train.config import TrainConfig, apply_overrides
from adaptlps.train.data import (
    DataStats,
    ShardSet,
    calibration_loader,
    calibration_set,
    eval_loader,
    find_stores,
)
from adaptlps.train.distributed import device_of
from adaptlps.train.metrics import PanopticEvaluator
from adaptlps.train.model import autocast, build_model, memory_format
from adaptlps.train.postprocess import panoptic_from_outputs, to_points

CALIBRATIONS = ("none", "pdc-lite", "pdc")
# What an evaluation may set differently from the run (adaptlps-eval --set): post-processing and
# evaluation only, never what the network was trained with.
EVAL_SETTINGS = (
    "center_threshold",
    "nms_kernel",
    "center_merge_m",
    "knn",
    "knn_window",
    "knn_cutoff_m",
    "top_k",
    "eval_min_points",
    "eval_on_points",
    "eval_batch_size",
    "workers",
)
# Whose scans an evaluation reads: the real target scans, the real source scans (in-domain), or
# the virtual scans the run trained on.
ROLES = ("target", "source", "virtual")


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
    if loader is None:
        loader = eval_loader(shards, cfg.eval_batch_size, cfg.workers)
    for batch in loader:
        b = batch["source"]
        image = b["image"].to(device).contiguous(memory_format=memory_format(cfg))
        if adapter is not None:
            image = adapter.prepare_target(image)
        with autocast(cfg, device):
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


def evaluate_splits(
    model: torch.nn.Module,
    adapter: torch.nn.Module | None,
    val_sets: dict[str, ShardSet],
    loaders: dict[str, torch.utils.data.DataLoader],
    calibration_set: ShardSet | None,
    cfg: TrainConfig,
    space: LabelSpace,
    device: torch.device,
) -> dict[str, dict]:
    """A run's evaluation at an epoch's end: each validation split, target ones as targets."""
    results = {}
    for name, shards in val_sets.items():
        on_target = name == "target_val"
        net = target_model(model, adapter, calibration_set, cfg, device) if on_target else model
        results[name] = evaluate(
            net,
            shards,
            cfg,
            space,
            device,
            adapter=adapter if on_target else None,
            loader=loaders[name],
        )
    return results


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
        merge_radius=cfg.center_merge_m,
        knn=cfg.knn,
        knn_window=cfg.knn_window,
        knn_cutoff=cfg.knn_cutoff_m,
    )


# --- the network as target scans meet it ------------------------------------------------------


def target_stats(adapter):
    """The run's target batch-norm statistics (``target_bn = "domain"``), or None."""
    return getattr(adapter, "target_stats", None)


def target_model(model, adapter, calibration_set, cfg: TrainConfig, device, mode="first"):
    """The network as it meets target scans.

    The run's target batch-norm statistics where it kept them, then PDC-Lite (mode ``first``)
    or PDC (``all``) where ``calibration_set`` is given. The model itself when neither applies,
    else a copy.
    """
    stats = target_stats(adapter)
    if stats is not None:
        model = stats.applied_to(model).eval()
    if calibration_set is not None:
        model = calibrated(model, adapter, calibration_set, cfg, device, mode=mode)
    return model


def calibrated(
    model, adapter, shards: ShardSet, cfg: TrainConfig, device, mode: str = "first", batches=None
):
    """A copy of the model whose batch norm is recalibrated on target scans (PDC-Lite / PDC).

    ``batches``: the calibration batches, if already made (a ``_PreparedBatches`` that has made
    its pass replays them); default: ``shards``' as ``_PreparedBatches`` prepares them.
    """
    out = copy.deepcopy(model)
    if batches is None:
        batches = _PreparedBatches(shards, adapter, cfg, device)
    recalibrate_bn(out, batches, mode=mode)
    return out.eval()


# PDC reads the calibration scans once per batch-norm layer. Up to this many bytes of their
# prepared batches (on the device, through IMN) stay in memory after the first pass, so that the
# later passes skip the store and IMN: on the quick benchmark's 200 target scans (131 MB) a pass
# took 5.1 s to read them and run IMN (IMN 4.3 s of it) against 1.5 s of forward up to the
# layer, over 29 layers; the PDC evaluation went from 175 to 46 s (whole scans then; the
# training crops of ``calibration_loader`` hold as many bytes in twice as many batches, and the
# evaluation took 84.5 s). Larger calibration sets are read and prepared again every pass.
CALIBRATION_CACHE_BYTES = 1 << 30


class _PreparedBatches:
    """Calibration batches as the network saw its training scans: cropped and flipped.

    As the run's training loader crops and flips (``data.calibration_loader``); on the device
    and through IMN (in eval mode).

    Re-iterable. The first whole pass reads the store; if its batches fit in
    ``CALIBRATION_CACHE_BYTES`` the later passes replay them (IMN in eval mode is a fixed map),
    else each pass reads and prepares them again, so PDC's one pass per layer never holds more
    than that.
    """

    def __init__(self, shards: ShardSet, adapter, cfg: TrainConfig, device):
        self.shards, self.adapter, self.cfg, self.device = shards, adapter, cfg, device
        self._cache: list[dict] | None = None

    def __len__(self) -> int:
        return len(self._loader())

    def _loader(self):
        cfg = self.cfg
        return calibration_loader(self.shards, cfg.eval_batch_size, cfg.workers, cfg.seed)

    def __iter__(self):
        if self._cache is not None:
            yield from self._cache
            return
        adapter = self.adapter
        training = adapter.training if adapter is not None else False
        kept: list[dict] | None = []
        size = 0
        try:
            if adapter is not None:
                adapter.eval()
            for batch in self._loader():
                b = {
                    k: v.to(self.device)
                    for k, v in batch["source"].items()
                    if isinstance(v, torch.Tensor)
                }
                if adapter is not None:
                    with torch.no_grad():
                        b["image"] = adapter.prepare_target(b["image"])
                if kept is not None:
                    size += sum(v.numel() * v.element_size() for v in b.values())
                    if size <= CALIBRATION_CACHE_BYTES:
                        # Own copies of a loader worker's tensors: those live in shared
                        # memory, a file descriptor each, and thousands held would exhaust them.
                        b = {k: v.clone() if v.is_shared() else v for k, v in b.items()}
                        kept.append(b)
                    else:
                        kept = None
                yield b
            self._cache = kept
        finally:
            if adapter is not None:
                adapter.train(training)


# --- a saved checkpoint -----------------------------------------------------------------------


@dataclass
class EvalModel:
    """A checkpoint ready to evaluate: its network (recalibrated if asked), adapter and setting.

    ``adapter`` is what the scans evaluated go through first: the run's target adapter (IMN) for
    target scans, None for source and virtual scans (IMN maps target intensities onto the
    source's; applied to source-side scans it would distort them).
    """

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
    settings: Sequence[str] = (),
) -> EvalModel:
    """Load a checkpoint and recalibrate its batch norms on ``role``'s training stores if asked.

    Args:
        calibration: ``auto`` (as the run evaluated), ``none``, ``pdc-lite`` or ``pdc``.
        role, dataset: which stores (see ``evaluate_checkpoint``).
        workers: loader processes (default: the checkpoint's).
        device: default: the checkpoint's setting.
        settings: ``key=value`` changes of the run's post-processing and evaluation settings
            (``EVAL_SETTINGS``), e.g. ``knn=0``.

    Raises:
        ConfigError: a setting outside ``EVAL_SETTINGS`` or a bad value.
    """
    state = load_checkpoint(path)
    cfg = config_of(state, path)
    if workers is not None:
        cfg = dataclasses.replace(cfg, workers=workers)
    if settings:
        keys = [item.partition("=")[0].strip() for item in settings]
        other = [k for k in keys if k not in EVAL_SETTINGS]
        if other:
            raise ConfigError(
                "an evaluation sets post-processing and evaluation only "
                f"({', '.join(EVAL_SETTINGS)}), not {', '.join(other)}"
            )
        cfg = apply_overrides(cfg, settings)
    if role not in ROLES:
        raise ConfigError(f"role must be one of {', '.join(ROLES)}, got {role!r}")
    if dataset and role == "virtual":
        raise ConfigError(
            "a virtual evaluation reads the run's own virtual stores; --dataset names a source "
            "or target dataset"
        )
    if dataset:
        cfg = dataclasses.replace(cfg, **{f"{role}_dataset": dataset})
    device = device or device_of(cfg)
    space = label_space(cfg.label_space)
    if state["num_classes"] != space.num_classes:
        raise ConfigError(
            f"{path}: {state['num_classes']} classes but label space {space.name} "
            f"has {space.num_classes}"
        )
    stats = DataStats.from_dict(state["data_stats"])
    model = build_model(cfg, space.num_classes).to(device, memory_format=memory_format(cfg))
    restore_module(model, state["model"], "model", path)
    adapter = None
    if state["adapter"] is not None:
        adapter = build_adapter(cfg, model, device)
        if adapter is not None:
            restore_module(adapter, state["adapter"], "adapter", path)
    if calibration == "auto":
        calibration = "pdc-lite" if cfg.calibrates else "none"
    if calibration not in CALIBRATIONS:
        raise ConfigError(f"calibration must be auto, none, pdc-lite or pdc, got {calibration!r}")
    cal = None
    if calibration != "none":
        # The calibration scans' images only: their labels are never read.
        stores = find_stores(cfg, shards_dir, role, "train")
        cal = calibration_set(stores, stats, space, cfg)
    mode = "first" if calibration == "pdc-lite" else "all"
    if role == "target":  # the run's target statistics and IMN apply to target scans only
        model = target_model(model, adapter, cal, cfg, device, mode)
    else:
        adapter = None
        if cal is not None:
            model = calibrated(model, None, cal, cfg, device, mode=mode)
    return EvalModel(model, adapter, cfg, space, stats, calibration, device)


def evaluate_checkpoint(
    path: str | Path,
    shards_dir: str | Path,
    split: str = "val",
    calibration: str = "auto",
    workers: int | None = None,
    dataset: str | None = None,
    role: str = "target",
    settings: Sequence[str] = (),
) -> dict:
    """Evaluate a checkpoint on the target (or source) stores of one split.

    Args:
        path: a checkpoint written by ``train``.
        shards_dir: folder of shard stores (<role>/<split>, and <role>/train for calibration).
        calibration: ``auto`` (as the run evaluated), ``none``, ``pdc-lite`` (the first batch
            norm) or ``pdc`` (every batch norm, progressively).
        workers: loader processes (default: the checkpoint's).
        dataset: evaluate on this dataset's stores instead of the run's (cross-domain tests).
        role: ``target`` (the real scans projected with their own sensor), ``source`` (in-domain
            tests) or ``virtual`` (the virtual scans the run trained on; with ``pdc-lite``
            calibrated on its virtual training scans: PDC-Lite's control, which should change
            next to nothing).
        settings: ``key=value`` post-processing and evaluation settings (``EVAL_SETTINGS``)
            in place of the run's.

    Returns:
        ``{"checkpoint", "split", "calibration", "label_space",
        "metrics": PanopticEvaluator.compute()}``.
    """
    m = load_for_evaluation(
        path, shards_dir, calibration, role, dataset, workers, settings=settings
    )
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
