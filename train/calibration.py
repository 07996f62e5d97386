"""Batch-norm recalibration on target data: PDC-Lite (the first layer) and PDC (every layer).

Paper III-C. Batch norm keeps source statistics; recomputing them on target scans removes a domain
gap. PDC (Wu et al., SqueezeSegV2) recalibrates every batch-norm layer progressively: layer k is
recomputed with layers < k already recalibrated, one pass over the data per layer. PDC-Lite
recomputes only the first layer: the later ones see normalised activations. Both use a cumulative
average over the batches (``momentum=None``), and neither touches any parameter.

Speed: a pass for layer k only needs the network up to layer k, so the forward is cut there (an
exception raised from a hook after the layer has updated its statistics). The statistics are the
same as with full passes; PDC-Lite then costs a fraction of one forward pass over the data, and PDC
about half a full pass per layer.
"""

from __future__ import annotations

import contextlib
import copy
from collections.abc import Callable, Iterable

import torch
from torch import nn

from adaptlps.shared.errors import AdaptLPSError

__all__ = [
    "DomainStatistics",
    "batch_norm_layers",
    "recalibrate_bn",
    "running_stats_kept",
    "running_stats_used",
    "target_batch_norm",
]

_BN = nn.modules.batchnorm._BatchNorm


class _Stop(Exception):
    """Raised by a forward hook to end a pass once the layer being calibrated has run."""


def batch_norm_layers(model: nn.Module) -> list[_BN]:
    """Every batch-norm layer of ``model`` in ``modules()`` order (the first is "the first")."""
    return [m for m in model.modules() if isinstance(m, _BN)]


def _image(batch) -> torch.Tensor:
    if isinstance(batch, torch.Tensor):
        return batch
    if isinstance(batch, dict):
        if "image" in batch:
            return batch["image"]
        if "target" in batch:  # a paired training batch
            return batch["target"]["image"]
        if "source" in batch:  # an eval-loader batch
            return batch["source"]["image"]
    if isinstance(batch, list | tuple) and batch and isinstance(batch[0], torch.Tensor):
        return batch[0]
    raise AdaptLPSError(f"recalibrate_bn: cannot find an image in a batch of type {type(batch)}")


def _execution_order(model: nn.Module, layers: list[_BN], image: torch.Tensor) -> list[_BN]:
    # The order the layers first run in, from one forward pass (registration order may differ).
    seen: list[_BN] = []
    handles = [
        m.register_forward_hook(lambda mod, _i, _o: seen.append(mod) if mod not in seen else None)
        for m in layers
    ]
    try:
        with torch.no_grad():
            model(image)
    finally:
        for h in handles:
            h.remove()
    return seen + [m for m in layers if m not in seen]


def recalibrate_bn(
    model: nn.Module,
    loader_or_batches: Iterable,
    mode: str = "first",
    prepare: Callable[[torch.Tensor], torch.Tensor] | None = None,
    max_batches: int | None = None,
    *,
    early_exit: bool = True,
) -> nn.Module:
    """Recompute batch-norm running statistics on target data, in place.

    Args:
        model: the network; its parameters and every other buffer are left unchanged.
        loader_or_batches: an iterable of batches: image tensors (B, 5, H, W), dicts with an
            "image" (or loader batches with "source"/"target" sides), or (image, ...) tuples.
            Iterated once per recalibrated layer, so PDC needs a re-iterable (a DataLoader or a
            list) or a zero-argument callable returning a fresh iterable each time; a one-shot
            generator is materialised into a list first (every batch held in memory).
        mode: "first" (PDC-Lite: the first batch-norm layer in ``modules()`` order) or "all"
            (PDC: every layer, progressively in forward order).
        prepare: applied to each image before the model (e.g. the adapter's prepare_target).
        max_batches: use only the first this many batches.
        early_exit: end each pass right after the layer being recalibrated (same statistics).

    Returns:
        ``model``, with the train/eval mode of every module as it was.

    Raises:
        AdaptLPSError: no batch-norm layer, no batch, or an unknown mode.
    """
    if mode not in ("first", "all"):
        raise AdaptLPSError(f"recalibrate_bn: mode must be 'first' or 'all', got {mode!r}")
    layers = batch_norm_layers(model)
    if not layers:
        raise AdaptLPSError("recalibrate_bn: the model has no batch-norm layer")
    device = next(model.parameters()).device
    factory = loader_or_batches if callable(loader_or_batches) else None
    if factory is None and mode == "all" and iter(loader_or_batches) is loader_or_batches:
        loader_or_batches = list(loader_or_batches)  # several passes over a one-shot iterator

    def images():
        source = factory() if factory is not None else loader_or_batches
        for k, batch in enumerate(source):
            if max_batches is not None and k >= max_batches:
                break
            image = _image(batch).to(device, non_blocking=True)
            yield prepare(image) if prepare is not None else image

    modes = {m: m.training for m in model.modules()}
    momenta = {m: m.momentum for m in layers}
    try:
        model.eval()
        if mode == "first":
            order = layers[:1]
        else:
            first = next(iter(images()), None)
            if first is None:
                raise AdaptLPSError("recalibrate_bn: no target batch to calibrate on")
            order = _execution_order(model, layers, first)
        for layer in order:
            _recalibrate_one(model, layer, images(), early_exit)
    finally:
        for m, training in modes.items():
            m.train(training)
        for m, momentum in momenta.items():
            m.momentum = momentum
    return model


def _recalibrate_one(model: nn.Module, layer: _BN, images: Iterable, early_exit: bool) -> None:
    # Only this layer is in train mode (it normalises with the batch statistics and accumulates
    # the running ones); all others, including those recalibrated before it, use running stats.
    backup = {name: buf.clone() for name, buf in layer.named_buffers(recurse=False)}
    layer.reset_running_stats()
    layer.momentum = None  # cumulative moving average: every batch counts equally
    layer.train()

    def stop(_module, _inputs, _output):
        raise _Stop

    handle = layer.register_forward_hook(stop) if early_exit else None
    n = 0
    try:
        with torch.no_grad():
            for image in images:
                try:
                    model(image)
                except _Stop:
                    pass
                n += 1
        if n == 0:
            raise AdaptLPSError("recalibrate_bn: no target batch to calibrate on")
    except BaseException:
        # Leave the layer's source statistics as they were rather than half-computed ones.
        with torch.no_grad():
            for name, buf in layer.named_buffers(recurse=False):
                buf.copy_(backup[name])
        raise
    finally:
        if handle is not None:
            handle.remove()
        layer.eval()


class DomainStatistics(nn.Module):
    """Target running statistics of every batch-norm layer (domain-specific batch norm).

    One batch-norm regime for target features: in training, a target batch is normalised by its
    own statistics (train mode) and moves these running statistics, never the source's; at
    evaluation on the target, ``applied_to`` copies them into a model, so every layer normalises
    target features with target statistics, as they were normalised when the losses saw them.
    The affine parameters stay shared. Started from the model's (source) statistics, so an
    adaptation run fine-tuned from a source-only model starts from what it evaluated with.

    Args:
        model: the network whose batch-norm layers (``batch_norm_layers`` order) it follows.
    """

    def __init__(self, model: nn.Module):
        super().__init__()
        layers = batch_norm_layers(model)
        for k, layer in enumerate(layers):
            self.register_buffer(f"mean_{k}", layer.running_mean.detach().clone())
            self.register_buffer(f"var_{k}", layer.running_var.detach().clone())
        self.count = len(layers)

    def reset_from(self, model: nn.Module) -> None:
        """Start again from the model's current running statistics (after ``init_from``)."""
        with torch.no_grad():
            for k, layer in enumerate(self._layers(model)):
                getattr(self, f"mean_{k}").copy_(layer.running_mean)
                getattr(self, f"var_{k}").copy_(layer.running_var)

    def _layers(self, model: nn.Module) -> list[_BN]:
        layers = batch_norm_layers(model)
        if len(layers) != self.count:
            raise AdaptLPSError(
                f"DomainStatistics: {self.count} batch-norm layers recorded, "
                f"the model has {len(layers)}"
            )
        return layers

    @contextlib.contextmanager
    def swapped_in(self, model: nn.Module):
        """Within the block the model's batch norms read and update these statistics.

        The layers' buffers are re-pointed (not copied), so a training forward updates the
        target statistics in place and the source ones are untouched; the batch counters are
        put back afterwards.
        """
        layers = self._layers(model)
        saved = [(m.running_mean, m.running_var, m.num_batches_tracked.clone()) for m in layers]
        for k, m in enumerate(layers):
            m.running_mean = getattr(self, f"mean_{k}")
            m.running_var = getattr(self, f"var_{k}")
        try:
            yield
        finally:
            for m, (mean, var, count) in zip(layers, saved, strict=True):
                m.running_mean, m.running_var = mean, var
                m.num_batches_tracked.copy_(count)

    @torch.no_grad()
    def applied_to(self, model: nn.Module) -> nn.Module:
        """A copy of ``model`` whose batch norms hold the target statistics (for evaluation)."""
        target = copy.deepcopy(model)
        for k, m in enumerate(self._layers(target)):
            m.running_mean.copy_(getattr(self, f"mean_{k}"))
            m.running_var.copy_(getattr(self, f"var_{k}"))
        return target


def target_batch_norm(model: nn.Module, stats: DomainStatistics | None, target_bn: str):
    """How a target batch passes the batch norms in training (``TrainConfig.target_bn``).

    ``domain``: the run's target statistics (``stats``) swapped in; ``batch``: the batch's own
    statistics, leaving the running (source) ones as they are; ``mixed``: as a source batch;
    ``source``: the running (source) statistics, as evaluation without calibration uses them.
    """
    if stats is not None:
        return stats.swapped_in(model)
    if target_bn == "source":
        return running_stats_used(model)
    return running_stats_kept(model, target_bn == "batch")


@contextlib.contextmanager
def running_stats_used(model: nn.Module):
    """Batch norms normalise with their running statistics and leave them as they are.

    Target batches in training under ``target_bn = "source"``: they meet the layers exactly as
    an uncalibrated evaluation will (the batch norms in eval mode, the rest of the network in
    whatever mode it is), and gradients pass the layers' fixed affine maps.
    """
    layers = [m for m in batch_norm_layers(model) if m.training]
    for m in layers:
        m.eval()
    try:
        yield
    finally:
        for m in layers:
            m.train()


@contextlib.contextmanager
def running_stats_kept(model: nn.Module, keep: bool):
    """Batch norms normalise with the batch's statistics but keep their running ones (``keep``).

    Target batches in training: their own statistics normalise them (as PDC-Lite's recalibrated
    first layer and the aligned later ones will at evaluation), while the running statistics
    stay the source's, so source validation sees the network it was trained as.
    """
    if not keep:
        yield
        return
    layers = batch_norm_layers(model)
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
