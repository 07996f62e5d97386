"""The panoptic task loss: weighted cross-entropy + Lovasz-softmax, centre and offset losses."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def lovasz_softmax(
    probs: torch.Tensor, labels: torch.Tensor, ignore_index: int = 0
) -> torch.Tensor:
    """Lovasz-softmax loss (Berman et al., CVPR 2018) over the classes present in ``labels``.

    Vectorised over classes: the errors of the present classes only are sorted at once, each
    class's a contiguous row. Sorted down the columns of a (pixels, classes) array, absent
    classes included, this term's forward and backward took 80-89 ms of a 270-300 ms CPU step
    on the demo's batches (4 x 32 x 512, 11 classes present, 2 cores); so, 42-46 ms, with the
    same gradient bit for bit (``benchmarks/bench_train.py --loss-parts --shards``).

    Args:
        probs: (B, C, H, W) softmax probabilities.
        labels: (B, H, W) int64 class ids; ``ignore_index`` pixels are left out.

    Returns:
        Scalar: the mean over present classes of the Lovasz extension of the Jaccard loss.
    """
    C = probs.shape[1]
    probs = probs.permute(0, 2, 3, 1).reshape(-1, C).float()
    labels = labels.reshape(-1)
    keep = labels != ignore_index
    probs, labels = probs[keep], labels[keep]
    if labels.numel() == 0:
        return probs.sum() * 0.0
    present = (torch.bincount(labels, minlength=C) > 0).nonzero().squeeze(1)  # (K,)
    fg = (labels[None, :] == present[:, None]).to(probs.dtype)  # (K, P)
    errors = (fg - probs.t()[present]).abs()
    errors_sorted, order = torch.sort(errors, dim=1, descending=True)
    fg_sorted = fg.gather(1, order)
    # Gradient of the Lovasz extension w.r.t. the sorted errors (Alg. 1 of the paper).
    gts = fg_sorted.sum(1, keepdim=True)
    fg_seen = fg_sorted.cumsum(1)  # whole numbers, exact in float32 below 2**24 pixels
    seen = torch.arange(1, fg.shape[1] + 1, dtype=fg.dtype, device=fg.device)
    intersection = gts - fg_seen
    union = gts + (seen - fg_seen)  # the background seen so far
    jaccard = 1.0 - intersection / union
    jaccard = torch.cat([jaccard[:, :1], jaccard[:, 1:] - jaccard[:, :-1]], 1)
    return (errors_sorted * jaccard).sum(1).mean()


def center_focal_loss(
    logits: torch.Tensor,
    target: torch.Tensor,
    mask: torch.Tensor,
    alpha: float = 2.0,
    beta: float = 4.0,
) -> torch.Tensor:
    """CenterNet's penalty-reduced focal loss (Zhou et al., 2019) on Gaussian heatmap targets.

    Positives are the peaks of the targets (their local maxima above 0.5); every other valid
    pixel is a negative whose penalty shrinks by ``(1 - target) ** beta`` near a centre. The sum
    is divided by the number of peaks, so a scan with few objects still gets a full-strength
    signal, and the ``(1 - p) ** alpha`` factor keeps pushing peaks up until they are confident
    (binary cross-entropy on Gaussian targets settles on low, flat peaks).

    Args:
        logits: (B, 1, H, W) centre logits; target: (B, 1, H, W) in [0, 1]; mask: (B, 1, H, W)
            float, 1 on valid pixels.
    """
    logits = logits.float()
    pooled = F.max_pool2d(target, 3, stride=1, padding=1)
    positive = ((target == pooled) & (target > 0.5)).float() * mask
    negative = (1.0 - positive) * mask
    log_p = F.logsigmoid(logits)
    log_not_p = F.logsigmoid(-logits)
    p = log_p.exp()
    pos = (1 - p) ** alpha * log_p * positive
    neg = (1 - target) ** beta * p**alpha * log_not_p * negative
    return -(pos.sum() + neg.sum()) / positive.sum().clamp_min(1.0)


def center_loss(
    kind: str, logits: torch.Tensor, target: torch.Tensor, mask: torch.Tensor
) -> torch.Tensor:
    """The centre heatmap loss of ``kind`` (``focal``, ``bce`` or ``mse``) on valid pixels."""
    if kind == "focal":
        return center_focal_loss(logits, target, mask)
    if kind == "bce":
        bce = F.binary_cross_entropy_with_logits(logits.float(), target, reduction="none")
        return (bce * mask).sum() / mask.sum().clamp_min(1.0)
    if kind == "mse":  # Panoptic-DeepLab: squared error x 200, averaged over pixels
        err = (torch.sigmoid(logits.float()) - target) ** 2
        return 200.0 * (err * mask).sum() / mask.sum().clamp_min(1.0)
    raise ValueError(f"unknown centre loss {kind!r}")


def panoptic_loss(
    out: dict,
    batch: dict,
    class_weights: torch.Tensor,
    things: torch.Tensor,
    lovasz_weight: float = 1.0,
    center_weight: float = 1.0,
    offset_weight: float = 0.1,
    semantic_only: bool = False,
    ignore_index: int = 0,
    center_kind: str = "focal",
) -> tuple[torch.Tensor, dict]:
    """The task loss of one batch.

    semantic: weighted cross-entropy + ``lovasz_weight`` x Lovasz-softmax, on labelled pixels;
    centre: ``center_loss(center_kind)`` of the heatmap against the Gaussian targets on valid
    pixels; offset: L1 (summed over the offset's components, metres or pixels) on the pixels of
    instances.

    Args:
        out: the model's outputs (``semantic_logits``, ``center_logits``, ``offset``).
        batch: ``semantic``, ``mask``, ``center``, ``offset`` targets (data.py).
        class_weights: (C,) float.
        things: (C,) bool, True for thing classes.
        semantic_only: leave out the instance losses.

    Returns:
        (loss, logs): the scalar loss and its detached parts.
    """
    logits = out["semantic_logits"].float()
    semantic = batch["semantic"]
    ce = F.cross_entropy(logits, semantic, weight=class_weights, ignore_index=ignore_index)
    if not (semantic != ignore_index).any():
        ce = logits.sum() * 0.0  # cross_entropy is NaN when every pixel is ignored
    lovasz = lovasz_softmax(logits.softmax(1), semantic, ignore_index)
    loss = ce + lovasz_weight * lovasz
    logs = {"ce": ce.detach(), "lovasz": lovasz.detach()}
    if not semantic_only:
        mask = batch["mask"].unsqueeze(1).float()
        center = center_loss(center_kind, out["center_logits"], batch["center"], mask)
        on_instance = (
            (things[semantic] & (batch["instance"] > 0) & batch["mask"]).unsqueeze(1).float()
        )
        l1 = (out["offset"].float() - batch["offset"]).abs().sum(1, keepdim=True)
        offset = (l1 * on_instance).sum() / on_instance.sum().clamp_min(1.0)
        loss = loss + center_weight * center + offset_weight * offset
        logs.update(center=center.detach(), offset=offset.detach())
    logs["task"] = loss.detach()
    return loss, logs
