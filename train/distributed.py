"""Several processes (``torchrun``): the device of a rank and the few collectives the loop needs.

Each rank trains on its own slice of every batch slot (data.RunSampler). The model is called
twice per step (source, then target) and the adapter's parameters train with it, so gradients
are reduced explicitly (``all_reduce_grads``: one all-reduce per step) rather than through the
DistributedDataParallel wrapper; batch-norm statistics are averaged across ranks before each
evaluation and checkpoint (``sync_buffers``). Rank 0 evaluates, logs and writes checkpoints.
With one process every function here is a no-op.
"""

from __future__ import annotations

import os

import torch

from adaptlps.shared.errors import AdaptLPSError, ConfigError
from adaptlps.train.config import TrainConfig


def device_of(cfg: TrainConfig) -> torch.device:
    """The device a run trains on: ``cfg.device``, CUDA's ``LOCAL_RANK``-th card under torchrun."""
    if cfg.device == "cpu" or (cfg.device == "auto" and not torch.cuda.is_available()):
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise ConfigError("device=cuda but no CUDA device is available")
    return torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))


def init_distributed(device: torch.device) -> tuple[int, int, bool]:
    """``(rank, world, own_group)``; ``own_group``: this call started the process group."""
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


def all_reduce_grads(params: list[torch.nn.Parameter], world: int) -> None:
    """Average the gradients over the ranks, in one all-reduce."""
    if world <= 1:
        return
    # Parameters without a gradient this step contribute zeros, so every rank sends the same
    # layout.
    grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in params]
    flat = torch.cat([g.reshape(-1) for g in grads])
    torch.distributed.all_reduce(flat)
    flat /= world
    offset = 0
    for p, g in zip(params, grads, strict=True):
        n = g.numel()
        p.grad = flat[offset : offset + n].view_as(p).clone()
        offset += n


def sync_buffers(modules, world: int) -> None:
    """Average the floating-point buffers (batch-norm statistics) of ``modules`` over the ranks."""
    if world <= 1:
        return
    for module in modules:
        if module is None:
            continue
        for buf in module.buffers():
            if buf.is_floating_point():
                torch.distributed.all_reduce(buf)
                buf /= world


def check_replicas(model: torch.nn.Module, world: int) -> None:
    """Raise unless every rank holds rank 0's weights (else the gradient reduction is broken)."""
    if world <= 1:
        return
    # reshape, not parameters_to_vector's view: channels_last weights are not contiguous
    flat = torch.cat([p.detach().reshape(-1) for p in model.parameters()])
    reference = flat.clone()
    torch.distributed.broadcast(reference, 0)
    if not torch.equal(flat, reference):
        raise AdaptLPSError(f"rank {torch.distributed.get_rank()}: weights differ from rank 0's")


def broadcast_flag(flag: bool, world: int, device: torch.device) -> bool:
    """Rank 0's ``flag`` on every rank."""
    if world <= 1:
        return flag
    t = torch.tensor([int(flag)], device=device)  # NCCL only moves CUDA tensors
    torch.distributed.broadcast(t, 0)
    return bool(t.item())


def close(own_group: bool) -> None:
    """End the process group if ``init_distributed`` started it."""
    if own_group:
        torch.distributed.destroy_process_group()
