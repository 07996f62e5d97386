"""The optimiser of a run, its parameter groups and its learning-rate schedule."""

from __future__ import annotations

import math

import torch

from adaptlps.train.config import TrainConfig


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


def param_groups(cfg: TrainConfig, model: torch.nn.Module, adapter) -> list[dict]:
    """The parameter groups of a run, each with its ``lr_scale``: model and adapter, IMN, UDABP.

    IMN starts as the identity and must learn a large shift (nuScenes' intensities are about a
    quarter of KITTI's), so it gets its own learning rate (``imn_lr_scale``). UDABP's domain
    classifier starts from random weights in a run that fine-tunes a trained network; at the
    network's rate it crept to 0.61 accuracy in 200 steps, so the reversed gradient had little to
    push against; it gets ``udabp_lr_scale`` (the usual 10x of a new layer). Everything else
    the run's.
    """
    own_rate = [  # the adapter's modules with a learning rate of their own
        {"params": list(module.parameters()), "lr_scale": scale}
        for module, scale in (
            (getattr(adapter, "imn", None), cfg.imn_lr_scale),
            (getattr(adapter, "domain_heads", None), cfg.udabp_lr_scale),
        )
        if module is not None
    ]
    own = {id(p) for group in own_rate for p in group["params"]}
    rest = list(model.parameters())
    if adapter is not None:
        rest += [p for p in adapter.parameters() if id(p) not in own]
    return [{"params": rest, "lr_scale": 1.0}, *(g for g in own_rate if g["params"])]


def make_optimizer(cfg: TrainConfig, groups: list[dict]) -> torch.optim.Optimizer:
    """SGD with momentum, Adam or AdamW over ``groups`` (``cfg.optimizer``), at the base lr."""
    if cfg.optimizer == "sgd":
        return torch.optim.SGD(
            groups, lr=cfg.base_lr, momentum=cfg.momentum, weight_decay=cfg.weight_decay
        )
    adam = torch.optim.Adam if cfg.optimizer == "adam" else torch.optim.AdamW
    return adam(groups, lr=cfg.base_lr, betas=(0.9, 0.99), weight_decay=cfg.weight_decay)
