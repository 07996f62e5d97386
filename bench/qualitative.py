"""Per-pixel predictions of checkpoints on one target scan, for the report's Fig. 3 panels."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from adaptlps.shared.labels import label_space
from adaptlps.train.checkpoint import config_of, load_checkpoint, restore_module
from adaptlps.train.data import DataStats, ShardSet, find_stores
from adaptlps.train.loop import _build_adapter, _calibrated, _replace
from adaptlps.train.model import PanopticNet
from adaptlps.train.postprocess import panoptic_from_outputs

__all__ = ["predict_scan", "target_scan"]


def target_scan(checkpoint: str | Path, shards_dir: str | Path, index: int | None = None) -> dict:
    """Scan ``index`` (None: the middle one) of the run's target validation stores.

    Returns:
        range_m, mask, semantic (H, W), the scan's index and n_scans of the stores.
    """
    state = load_checkpoint(checkpoint)
    cfg = config_of(state, checkpoint)
    stats = DataStats.from_dict(state["data_stats"])
    space = label_space(cfg.label_space)
    shards = ShardSet(find_stores(cfg, shards_dir, "target", "val"), stats, space)
    index = len(shards) // 2 if index is None else index % len(shards)
    item = shards.load(index)
    range_m = item["image"][0] * stats.std[0] + stats.mean[0]
    return {
        "range_m": np.where(item["mask"], range_m, 0.0),
        "mask": item["mask"],
        "semantic": item["semantic"],
        "index": index,
        "n_scans": len(shards),
    }


@torch.no_grad()
def predict_scan(
    checkpoint: str | Path, shards_dir: str | Path, index: int, calibration: str = "auto"
) -> np.ndarray:
    """The semantic prediction (H, W) of a checkpoint on target validation scan ``index``.

    The model sees the scan as ``adaptlps-eval`` would: through IMN when the run has one, with
    PDC-Lite (``auto``: when the run calibrates) recomputed on the target training scans.
    """
    state = load_checkpoint(checkpoint)
    cfg = _replace(config_of(state, checkpoint), workers=0)
    device = torch.device("cpu")
    space = label_space(cfg.label_space)
    stats = DataStats.from_dict(state["data_stats"])
    model = PanopticNet(cfg.model, space.num_classes)
    restore_module(model, state["model"], "model", checkpoint)
    adapter = None
    if state["adapter"] is not None:
        adapter = _build_adapter(cfg, model, device)
        if adapter is not None:
            restore_module(adapter, state["adapter"], "adapter", checkpoint)
            adapter.eval()
    if calibration == "auto":
        calibration = "pdc-lite" if cfg.calibrates else "none"
    if calibration != "none":
        cal = ShardSet(find_stores(cfg, shards_dir, "target", "train"), stats, space)
        model = _calibrated(
            model, adapter, cal, cfg, device, "first" if calibration == "pdc-lite" else "all"
        )
    model.eval()
    shards = ShardSet(find_stores(cfg, shards_dir, "target", "val"), stats, space)
    item = shards.load(index % len(shards))
    image = torch.from_numpy(item["image"])[None]
    mask = torch.from_numpy(item["mask"])[None]
    if adapter is not None:
        image = adapter.prepare_target(image)
    out = model(image)
    things = () if cfg.semantic_only else space.things
    sem, _ = panoptic_from_outputs(
        out["semantic_logits"],
        out["center"],
        out["offset"],
        things,
        cfg.center_threshold,
        cfg.nms_kernel,
        cfg.top_k,
        mask=mask,
        ignore_index=space.ignore_index,
    )
    return sem[0].numpy()
