"""Checkpoints: everything needed to evaluate a model and to resume its run exactly.

A checkpoint is a dict of tensors and plain values (loadable with ``weights_only=True``):
model, adapter and optimiser state, step and epoch, ``TrainConfig.to_dict()``, the data
statistics, the early-stopping state and history, the global RNG states, and the provenance of
the shard stores trained on. Files are written to a temporary name and renamed, so a killed
run never leaves a truncated checkpoint.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch

from adaptlps.shared.errors import ConfigError, DataError
from adaptlps.train.config import RESUME_FREE, TrainConfig

FORMAT = "adaptlps.checkpoint/1"


def save_checkpoint(path: str | Path, state: dict) -> None:
    """Write ``state`` (a dict from ``make_state``) atomically to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}")
    torch.save(state, tmp)
    os.replace(tmp, path)


def make_state(
    *,
    cfg: TrainConfig,
    model: torch.nn.Module,
    adapter: torch.nn.Module | None,
    optimizer: torch.optim.Optimizer,
    step: int,
    epoch: int,
    data_stats: dict,
    stores: list[dict],
    early_stop: dict,
    history: list[dict],
    num_classes: int,
) -> dict:
    """Assemble a checkpoint dict (state dicts are cloned to CPU)."""
    rng = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        rng["cuda"] = torch.cuda.get_rng_state_all()
    return {
        "format": FORMAT,
        "config": cfg.to_dict(),
        "num_classes": num_classes,
        "model": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
        "adapter": None
        if adapter is None
        else {k: v.detach().cpu().clone() for k, v in adapter.state_dict().items()},
        "optimizer": optimizer.state_dict(),
        "step": step,
        "epoch": epoch,
        "data_stats": data_stats,
        "stores": stores,
        "early_stop": early_stop,
        "history": history,
        "rng": rng,
    }


def load_checkpoint(path: str | Path) -> dict:
    """Read a checkpoint with ``torch.load(weights_only=True)``.

    Raises:
        DataError: missing, unreadable or not an adaptlps checkpoint.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(path, "no checkpoint here")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - any unpickling failure means a bad file
        # torch's own messages run to a page of advice about weights_only: say what it means.
        if "pickl" in type(err).__name__.lower() or "weights only" in str(err).lower():
            reason = "not a torch file, or one holding objects other than tensors"
        elif isinstance(err, OSError | EOFError | RuntimeError):
            reason = "truncated or damaged"
        else:
            reason = (str(err).strip().splitlines() or [""])[0][:160]
        raise DataError(
            path, f"not a readable checkpoint: {reason} ({type(err).__name__})"
        ) from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise DataError(path, f"not an adaptlps checkpoint (format {FORMAT!r} expected)")
    return state


def config_of(state: dict, path: str | Path = "checkpoint") -> TrainConfig:
    """The TrainConfig a checkpoint was trained with."""
    try:
        return TrainConfig.from_dict(state["config"], where=f"{path}: config")
    except ConfigError as err:
        raise ConfigError(f"{path}: the checkpoint's config is not valid here ({err})") from None


def check_same_run(state: dict, cfg: TrainConfig, path: str | Path) -> None:
    """Refuse to resume a checkpoint whose config differs from ``cfg`` (but for RESUME_FREE).

    Raises:
        ConfigError: naming every key that differs, with both values.
    """
    # A key the checkpoint predates ran at its default: the code before it behaved that way.
    defaults = _flatten(TrainConfig(model=cfg.model).to_dict())
    saved = {**defaults, **_flatten(state["config"])}
    now = _flatten(cfg.to_dict())
    differ = sorted(
        k for k in set(saved) | set(now) if saved.get(k) != now.get(k) and k not in RESUME_FREE
    )
    if differ:
        listing = "; ".join(f"{k}: checkpoint {saved.get(k)!r}, now {now.get(k)!r}" for k in differ)
        raise ConfigError(f"{path}: checkpoint from another config ({listing})")


def restore_module(module: torch.nn.Module, weights: dict, what: str, path: str | Path) -> None:
    """Load a state dict, turning key or shape mismatches into a ConfigError."""
    try:
        module.load_state_dict(weights)
    except RuntimeError as err:
        first = str(err).strip().splitlines()
        raise ConfigError(
            f"{path}: the checkpoint's {what} does not fit this {what} (another model config?): "
            f"{' '.join(first[:3])[:300]}"
        ) from None


def restore_rng(state: dict) -> None:
    """Put the global RNGs back where the checkpoint left them."""
    torch.set_rng_state(state["rng"]["torch"])
    if "cuda" in state["rng"] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["rng"]["cuda"])


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out
