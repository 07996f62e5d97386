"""Per-pixel predictions of checkpoints on one target scan, for the report's Fig. 3 panels."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from adaptlps.shared.labels import label_space
from adaptlps.train.checkpoint import config_of, load_checkpoint
from adaptlps.train.data import DataStats, ShardSet, find_stores
from adaptlps.train.evaluate import load_for_evaluation, panoptic_of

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
    m = load_for_evaluation(
        checkpoint, shards_dir, calibration, workers=0, device=torch.device("cpu")
    )
    m.model.eval()
    if m.adapter is not None:
        m.adapter.eval()
    shards = ShardSet(find_stores(m.cfg, shards_dir, "target", "val"), m.stats, m.space)
    item = shards.load(index % len(shards))
    image = torch.from_numpy(item["image"])[None]
    if m.adapter is not None:
        image = m.adapter.prepare_target(image)
    sem, _ = panoptic_of(
        m.model(image),
        torch.from_numpy(item["mask"])[None],
        m.cfg,
        m.space,
        torch.from_numpy(item["xyz"])[None],
    )
    return sem[0].numpy()
