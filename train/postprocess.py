"""From network outputs to panoptic labels: centres, grouping of thing pixels, back to 3D points."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from adaptlps.shared.range_image import labels_to_points
from adaptlps.train.data import from_local


@torch.no_grad()
def panoptic_from_outputs(
    semantic_logits: torch.Tensor,
    center: torch.Tensor,
    offset: torch.Tensor,
    things: tuple[int, ...],
    threshold: float = 0.1,
    nms_kernel: int = 5,
    top_k: int = 100,
    mask: torch.Tensor | None = None,
    ignore_index: int = 0,
    majority_vote: bool = True,
    xyz: torch.Tensor | None = None,
    merge_radius: float = 0.0,
    knn: int = 0,
    knn_window: int = 5,
    knn_cutoff: float = 1.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Panoptic segmentation of a batch (Panoptic-DeepLab style grouping).

    1. semantic = argmax of the logits over every class but ``ignore_index``; with ``knn`` > 0
       refined by :func:`knn_refine` (each pixel takes the majority class of its neighbours
       nearest in range, RangeNet++'s post-processing);
    2. centres = local maxima of the heatmap (``nms_kernel`` max-pool) above ``threshold``, the
       ``top_k`` highest per image;
    3. with metric offsets and ``merge_radius`` > 0, a centre whose voted 3D position lies
       within ``merge_radius`` metres of a higher-scoring centre's is dropped (Fast NMS in 3D:
       on a range image one near object spans dozens of columns, and several heatmap peaks on
       it that all point at one centre would otherwise split it);
    4. each thing pixel joins the centre nearest to where its offset points: with metric
       offsets (3 channels, in the pixel's radial/tangential/up frame, ``data.to_local``), its
       point plus its offset against each centre pixel's point plus that pixel's offset, in
       metres; with pixel offsets (2 channels), its (row, col) plus its
       offset against the centre pixels (the column seam at 0/W is not wrapped);
    5. with ``majority_vote``, every pixel of an instance takes the instance's majority class.

    Args:
        semantic_logits: (B, C, H, W).
        center: (B, 1, H, W) heatmap in [0, 1].
        offset: (B, 3, H, W) offsets in metres (radial, tangential, up at each pixel), or
            (B, 2, H, W) in pixels (row, col).
        things: thing class ids.
        mask: (B, H, W) bool valid pixels, or None (labels outside it are 0).
        xyz: (B, 3, H, W) the pixels' points in metres; required with metric offsets.
        merge_radius: metres; 0 keeps every peak (pixel offsets ignore it).
        knn, knn_window, knn_cutoff: :func:`knn_refine`'s k, window and cutoff (metres); knn 0
            leaves the argmax as it is. Needs ``xyz``.

    Returns:
        semantic (B, H, W) int64 and instance (B, H, W) int64: instance ids 1..top_k on thing
        pixels that found a centre, 0 everywhere else.
    """
    B, C, H, W = semantic_logits.shape
    device = semantic_logits.device
    logits = semantic_logits.float().clone()
    logits[:, ignore_index] = -torch.inf
    semantic = logits.argmax(1)
    if knn > 0:
        if xyz is None:
            raise ValueError("the kNN refinement needs the pixels' points (xyz)")
        valid = mask if mask is not None else (xyz != 0).any(1)
        ranges = xyz.float().norm(dim=1)
        semantic = knn_refine(semantic, ranges, valid, knn, knn_window, knn_cutoff, C)
    is_thing = torch.zeros(C, dtype=torch.bool, device=device)
    is_thing[list(things)] = True
    thing = is_thing[semantic]
    if mask is not None:
        thing &= mask

    metric = offset.shape[1] == 3
    if metric and xyz is None:
        raise ValueError("metric (3-channel) offsets need the pixels' points (xyz)")

    # Centres: non-maximum suppression by max-pooling, then the top_k peaks per image. A metric
    # centre is located by its peak pixel's point and offset, so it must lie on a thing pixel.
    heat = center[:, 0].float()
    pooled = F.max_pool2d(heat[:, None], nms_kernel, stride=1, padding=nms_kernel // 2)[:, 0]
    peaks = (heat == pooled) & (heat > threshold)
    if metric:
        peaks &= thing
    scores = torch.where(peaks, heat, torch.full_like(heat, -1.0)).reshape(B, -1)
    values, index = scores.topk(min(top_k, H * W), dim=1)  # (B, top_k), best first
    k = int((values > threshold).sum(1).max())  # keep only as many slots as any image needs
    values, index = values[:, :k], index[:, :k]
    valid = values > threshold

    # Grouping: each thing pixel votes for its position plus its offset and joins the nearest
    # valid centre of its image; distances only for thing pixels x kept centres.
    instance = torch.zeros(B, H * W, dtype=torch.long, device=device)
    b, p = thing.reshape(B, -1).nonzero(as_tuple=True)
    if k > 0 and len(p):
        flat_offset = offset.float().reshape(B, offset.shape[1], -1)
        if metric:
            points = xyz.float().reshape(B, 3, -1)
            # offsets are in each pixel's own (radial, tangential, up) frame (data.to_local)
            world = from_local(flat_offset.transpose(0, 1), points.transpose(0, 1)).transpose(0, 1)
            target = points + world  # (B, 3, HW): where each pixel points
            vote = target[b, :, p]  # (N, 3)
            centre = target.gather(2, index[:, None, :].expand(B, 3, k)).transpose(1, 2)
            if merge_radius > 0:
                valid &= ~_covered(centre, valid, merge_radius)
            dist = ((vote[:, None, :] - centre[b]) ** 2).sum(-1)  # (N, k)
        else:
            c_row, c_col = (index // W).float(), (index % W).float()
            v_row = (p // W).float() + flat_offset[b, 0, p]
            v_col = (p % W).float() + flat_offset[b, 1, p]
            dist = (v_row[:, None] - c_row[b]) ** 2 + (v_col[:, None] - c_col[b]) ** 2
        dist = dist.masked_fill(~valid[b], torch.inf)
        found = valid[b].any(1)
        instance[b[found], p[found]] = dist[found].argmin(1) + 1
    instance = instance.reshape(B, H, W)

    if majority_vote and bool((instance > 0).any()):
        # Class votes per (image, instance): one bincount over (b, instance, class).
        key = (torch.arange(B, device=device)[:, None, None] * (k + 1) + instance) * C + semantic
        votes = torch.bincount(key[instance > 0], minlength=B * (k + 1) * C).reshape(B, k + 1, C)
        winner = votes.argmax(2)  # (B, K + 1)
        voted = winner.gather(1, instance.reshape(B, -1)).reshape(B, H, W)
        semantic = torch.where(instance > 0, voted, semantic)
    if mask is not None:
        semantic = torch.where(mask, semantic, torch.zeros_like(semantic))
    return semantic, instance


@torch.no_grad()
def knn_refine(
    semantic: torch.Tensor,
    ranges: torch.Tensor,
    mask: torch.Tensor,
    k: int = 5,
    window: int = 5,
    cutoff: float = 1.0,
    num_classes: int | None = None,
) -> torch.Tensor:
    """Range-image kNN label refinement (Milioto et al., RangeNet++, 2019).

    A range-image network's labels bleed across depth edges: the pixels around a pedestrian,
    on the wall behind it, come out as pedestrian. Each valid pixel here takes the majority class
    of the ``k`` valid pixels of its ``window`` x ``window`` neighbourhood nearest to it in range
    (itself included, at distance 0; among equal ranges the nearest in the image), counting
    only those within ``cutoff`` metres; its own class wins ties. Windows stop at the image's
    edges (no wrap at the azimuth seam, so that a crop is not joined end to end).

    Args:
        semantic: (B, H, W) int64 classes.
        ranges: (B, H, W) metres.
        mask: (B, H, W) bool pixels with a return (the others neither vote nor change).
        num_classes: above every class id (default: taken from ``semantic``, which costs a
            device sync on the GPU).

    Returns:
        (B, H, W) int64 refined classes.
    """
    B, H, W = semantic.shape
    pad = window // 2
    n = window * window

    def windows(x: torch.Tensor) -> torch.Tensor:  # (B, H, W) -> (B, n, H, W)
        return F.unfold(x[:, None].float(), window, padding=pad).view(B, n, H, W)

    near = (windows(ranges) - ranges[:, None].float()).abs()
    # Equal ranges (a flat patch) go to the neighbours nearest in the image: a millimetre per
    # pixel of offset, below any range difference that matters.
    step = torch.arange(window, device=ranges.device, dtype=torch.float32) - pad
    offset = (step[:, None] ** 2 + step[None, :] ** 2).sqrt().reshape(1, n, 1, 1)
    near = near + 1e-3 * offset
    near = near.masked_fill(windows(mask) == 0, torch.inf)  # padding and pixels without a return
    dist, idx = near.topk(min(k, n), dim=1, largest=False)
    labels = windows(semantic).gather(1, idx).long()
    weight = (dist <= cutoff).float()
    C = num_classes or (int(semantic.max()) + 1 if semantic.numel() else 1)
    votes = torch.zeros(B, C, H, W, device=semantic.device)
    votes.scatter_add_(1, labels, weight)
    votes.scatter_add_(1, semantic[:, None], torch.full_like(weight[:, :1], 0.5))  # ties: keep
    return torch.where(mask, votes.argmax(1), semantic)


def _covered(centre: torch.Tensor, valid: torch.Tensor, radius: float) -> torch.Tensor:
    """(B, k) True where a higher-scoring valid centre lies within ``radius`` (Fast NMS).

    ``centre`` (B, k, 3) is sorted best first, so "higher-scoring" is "earlier". A centre is
    dropped by any earlier one in reach, kept or not: one matrix, no sequential pass.
    """
    k = centre.shape[1]
    near = torch.cdist(centre, centre) < radius  # (B, k, k)
    earlier = torch.ones(k, k, dtype=torch.bool, device=centre.device).triu(1)  # [i, j]: i < j
    return (near & earlier & valid[:, :, None]).any(1)


def to_points(
    semantic: np.ndarray, instance: np.ndarray, point_row: np.ndarray, point_col: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Map one scan's pixel predictions back to every original 3D point.

    A pixel holds the nearest point that fell into it; the other points of that pixel take its
    labels (the label of the nearest kept point of their ray). Points the range image dropped
    (row -1: outside the range limits) get class 0 and instance 0, so they count as missed.

    Args:
        semantic, instance: (H, W) predictions of one scan.
        point_row, point_col: (N,) pixel of every point (the store's point_row / point_col).

    Returns:
        (N,) semantic and (N,) instance labels.
    """
    row = np.asarray(point_row, np.int64)
    col = np.asarray(point_col, np.int64)
    return labels_to_points(semantic, row, col, fill=0), labels_to_points(
        instance, row, col, fill=0
    )
