"""Which feature-map locations MS-FSOT aligns: instance-aware sampling (IAS) and random sampling.

Paper III-B: the panoptic labels are brought to each feature map's size, then a fixed number of
locations (64) is drawn for every (class, instance) pair, so that small instances and rare classes
weigh as much as the road; ground truth on source, the network's own panoptic predictions on
target. A linear curriculum moves from random sampling (predictions are poor early on) to IAS.
Every sample carries its thing/stuff flag, so the plan can forbid stuff-thing matches.

Everything is vectorised torch over the whole batch: labels are grouped with one ``torch.unique``
over 64-bit keys ``(cell or image) << 40 | class << 32 | instance`` and pairs are sampled with one
sort, no Python loop over pixels or pairs. On the CPU the majority vote of ``downsample_labels``
is a compiled loop over the cells instead (``_vote``: each cell sorts its own few keys, where the
torch path sorts every pixel's key of the batch at once). It gives the same labels; on the 8 calls
of a benchmark step it took 0.05 s against the torch path's 0.67 s (2 shared cores).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numba
import numpy as np
import torch

__all__ = [
    "Samples",
    "downsample_labels",
    "downsample_valid",
    "ias_sample",
    "random_sample",
    "curriculum_sample",
]

_CLASS_SHIFT = 32
_CELL_SHIFT = 40  # keys: cell/image (23 bits) | class (8 bits) | instance (32 bits)
_MAX_CLASSES = 1 << (_CELL_SHIFT - _CLASS_SHIFT)
_MAX_INSTANCE = 1 << _CLASS_SHIFT


class Samples(NamedTuple):
    """Sampled feature-map locations of one batch at one scale.

    Attributes:
        index: (N,) int64 into the flattened (B, h, w) map, i.e. into
            ``features.permute(0, 2, 3, 1).reshape(-1, C)``.
        is_thing: (N,) bool, the sample's (ground-truth or predicted) class is a thing class.
        by_ias: (N,) bool, drawn by IAS (True) or by random sampling (False).
    """

    index: torch.Tensor
    is_thing: torch.Tensor
    by_ias: torch.Tensor


def _thing_lut(things: Sequence[int] | torch.Tensor, device) -> torch.Tensor:
    lut = torch.zeros(_MAX_CLASSES, dtype=torch.bool, device=device)
    things = torch.as_tensor(things, device=device)
    if things.dtype == torch.bool:  # a (num_classes,) thing mask
        lut[: things.numel()] = things
    elif things.numel():
        lut[things.long()] = True
    return lut


def _batched(x: torch.Tensor) -> torch.Tensor:
    return x[None] if x.dim() == 2 else x


def _cells(B: int, H: int, W: int, h: int, w: int, device) -> torch.Tensor:
    # (B, H, W) global id of the (h, w) cell each pixel falls into: row r * h // H, col c * w // W.
    rows = torch.arange(H, device=device) * h // H
    cols = torch.arange(W, device=device) * w // W
    cell = (torch.arange(B, device=device)[:, None, None] * h + rows[None, :, None]) * w
    return cell + cols[None, None, :]


def downsample_valid(valid: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Cells of an (h, w) feature map that hold at least one valid pixel.

    The cells are those of :func:`downsample_labels`.

    Args:
        valid: (B, H, W) or (H, W) bool.
        size: (h, w).

    Returns:
        (B, h, w) (or (h, w)) bool.
    """
    unbatched = valid.dim() == 2
    valid = _batched(valid)
    B, H, W = valid.shape
    h, w = size
    out = torch.zeros(B * h * w, dtype=torch.bool, device=valid.device)
    out[_cells(B, H, W, h, w, valid.device)[valid]] = True
    out = out.reshape(B, h, w)
    return out[0] if unbatched else out


def downsample_labels(
    semantic: torch.Tensor,
    instance: torch.Tensor,
    valid: torch.Tensor,
    size: tuple[int, int],
    things: Sequence[int] | torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Panoptic labels at a feature map's size, by majority vote of the (class, instance) pairs.

    Pixel (r, c) of an (H, W) image falls into cell (r * h // H, c * w // W) of the (h, w) map, the
    block a strided convolution covers (exact blocks when the sizes divide). Each cell takes the
    most frequent (class, instance) pair among its valid labelled (class != 0) pixels; ties go to
    the smaller class, then instance.

    Args:
        semantic: (B, H, W) or (H, W) integer class ids (0 = ignore), < 256.
        instance: same shape, instance ids < 2**32 (ignored where ``things`` says stuff).
        valid: same shape, bool, pixels with a return.
        size: (h, w) of the feature map.
        things: thing class ids or a (num_classes,) bool mask; with it, the instance id of stuff
            pixels is set to 0 first, so each stuff class is one pair.

    Returns:
        (semantic, instance, valid) at (B, h, w) (or (h, w) for unbatched input): int64 class and
        instance of each cell (0, 0 where no labelled pixel falls), and whether any valid pixel
        falls in the cell.
    """
    unbatched = semantic.dim() == 2
    semantic, instance, valid = _batched(semantic), _batched(instance), _batched(valid)
    if semantic.device.type == "cpu":
        result = _vote_cpu(semantic, instance, valid, size, things)
    else:
        result = _vote_torch(semantic, instance, valid, size, things)
    return tuple(r[0] for r in result) if unbatched else result


def _vote_cpu(semantic, instance, valid, size, things):
    B, H, W = semantic.shape
    h, w = size
    lut = np.ones(_MAX_CLASSES, bool)  # without ``things`` every class keeps its instances
    if things is not None:
        lut = _thing_lut(things, "cpu").numpy()
    out_sem = np.zeros((B, h, w), np.int64)
    out_inst = np.zeros((B, h, w), np.int64)
    out_valid = np.zeros((B, h, w), bool)
    _vote(
        semantic.long().contiguous().numpy(),
        instance.long().contiguous().numpy(),
        valid.bool().contiguous().numpy(),
        lut,
        out_sem,
        out_inst,
        out_valid,
    )
    return torch.from_numpy(out_sem), torch.from_numpy(out_inst), torch.from_numpy(out_valid)


@numba.njit(cache=True, nogil=True)
def _vote(semantic, instance, valid, lut, out_sem, out_inst, out_valid):
    # Pixel row r falls into cell row r * h // H, i.e. cell row i holds rows
    # ceil(i H / h) .. ceil((i + 1) H / h) - 1 (and the same for columns).
    B, H, W = semantic.shape
    h, w = out_sem.shape[1], out_sem.shape[2]
    keys = np.empty((H // h + 2) * (W // w + 2), np.int64)
    for b in range(B):
        for i in range(h):
            r0, r1 = (i * H + h - 1) // h, ((i + 1) * H + h - 1) // h
            for j in range(w):
                c0, c1 = (j * W + w - 1) // w, ((j + 1) * W + w - 1) // w
                n = 0
                for r in range(r0, r1):
                    for c in range(c0, c1):
                        if valid[b, r, c]:
                            out_valid[b, i, j] = True
                            cls = semantic[b, r, c]
                            if cls > 0:
                                inst = instance[b, r, c] if lut[cls] else 0
                                keys[n] = (cls << _CLASS_SHIFT) | (inst & (_MAX_INSTANCE - 1))
                                n += 1
                if n == 0:
                    continue
                run = np.sort(keys[:n])
                # The most frequent key; ties go to the smallest (the first run of that length).
                best, best_count, count = run[0], 1, 1
                for k in range(1, n):
                    count = count + 1 if run[k] == run[k - 1] else 1
                    if count > best_count:
                        best, best_count = run[k], count
                out_sem[b, i, j] = best >> _CLASS_SHIFT
                out_inst[b, i, j] = best & (_MAX_INSTANCE - 1)


def _vote_torch(semantic, instance, valid, size, things):
    B, H, W = semantic.shape
    h, w = size
    device = semantic.device
    if B * h * w >= 1 << (63 - _CELL_SHIFT):
        raise ValueError(f"too many cells for 64-bit keys: {B} x {h} x {w}")
    semantic, instance = semantic.long(), instance.long()
    if things is not None:
        instance = torch.where(_thing_lut(things, device)[semantic], instance, 0)
    cell = _cells(B, H, W, h, w, device)
    n_cells = B * h * w
    cell_valid = torch.zeros(n_cells, dtype=torch.bool, device=device)
    cell_valid[cell[valid]] = True
    labelled = valid & (semantic > 0)
    key = (
        (cell[labelled] << _CELL_SHIFT) | (semantic[labelled] << _CLASS_SHIFT) | instance[labelled]
    )
    out_sem = torch.zeros(n_cells, dtype=torch.long, device=device)
    out_inst = torch.zeros(n_cells, dtype=torch.long, device=device)
    if key.numel():
        pairs, counts = torch.unique(key, return_counts=True)  # sorted, so ties pick the smallest
        pair_cell = pairs >> _CELL_SHIFT
        best = torch.zeros(n_cells, dtype=counts.dtype, device=device)
        best.scatter_reduce_(0, pair_cell, counts, "amax")
        winner = counts == best[pair_cell]
        chosen = torch.full((n_cells,), torch.iinfo(torch.long).max, device=device)
        chosen.scatter_reduce_(0, pair_cell[winner], pairs[winner], "amin")
        has = chosen != torch.iinfo(torch.long).max
        label = chosen & ((1 << _CELL_SHIFT) - 1)
        out_sem = torch.where(has, label >> _CLASS_SHIFT, 0)
        out_inst = torch.where(has, label & (_MAX_INSTANCE - 1), 0)
    shape = (B, h, w)
    return out_sem.reshape(shape), out_inst.reshape(shape), cell_valid.reshape(shape)


def ias_sample(
    semantic: torch.Tensor,
    instance: torch.Tensor,
    valid: torch.Tensor,
    things: Sequence[int] | torch.Tensor,
    n_per_pair: int = 64,
    *,
    semantic_only: bool = False,
    max_samples: int | None = None,
    generator: torch.Generator | None = None,
) -> Samples:
    """Instance-aware sampling: ``n_per_pair`` locations for every (class, instance) pair.

    Pairs are per image (instance ids are per scan); stuff classes are one pair per image whatever
    their instance ids. A pair with at least ``n_per_pair`` cells gives distinct cells; a smaller
    one gives each of its cells once and fills up with draws with replacement. Cells with class 0
    (ignore) are never drawn.

    Args:
        semantic: (B, h, w) or (h, w) class ids at the feature map's size (downsample_labels).
        instance: same shape, instance ids.
        valid: same shape, bool.
        things: thing class ids or a (num_classes,) bool mask.
        n_per_pair: samples per pair (the paper's 64).
        semantic_only: class-based sampling: one pair per (image, class), instances ignored.
        max_samples: cap on the total; above it every pair gets ``max_samples // pairs`` samples
            (at least one; if even that is too many, a random subset of pairs gets one each).
        generator: torch random generator (on the labels' device), or None.

    Returns:
        Samples with ``by_ias`` all True; pairs in (image, class, instance) order, each pair's
        samples contiguous.
    """
    semantic, instance, valid = _batched(semantic), _batched(instance), _batched(valid)
    B, h, w = semantic.shape
    device = semantic.device
    lut = _thing_lut(things, device)
    sem = semantic.reshape(-1).long()
    inst = instance.reshape(-1).long()
    inst = torch.zeros_like(inst) if semantic_only else torch.where(lut[sem], inst, 0)
    usable = valid.reshape(-1) & (sem > 0)
    cells = usable.nonzero()[:, 0]
    if cells.numel() == 0:
        empty = torch.zeros(0, dtype=torch.long, device=device)
        return Samples(empty, empty.bool(), empty.bool())
    image = cells // (h * w)
    key = (image << _CELL_SHIFT) | (sem[cells] << _CLASS_SHIFT) | inst[cells]
    pairs, pair_of, counts = torch.unique(key, return_inverse=True, return_counts=True)
    n_pairs = pairs.numel()

    # Group the cells by pair in random order: sort by pair + U[0, 1).
    jitter = torch.rand(cells.numel(), generator=generator, device=device, dtype=torch.float64)
    order = torch.argsort(pair_of.double() + jitter)
    grouped = cells[order]
    start = torch.cumsum(counts, 0) - counts

    k = n_per_pair
    chosen_pairs = torch.arange(n_pairs, device=device)
    if max_samples is not None and n_pairs * k > max_samples:
        k = max(1, max_samples // n_pairs)
        if n_pairs > max_samples:
            pick = torch.randperm(n_pairs, generator=generator, device=device)[:max_samples]
            chosen_pairs = pick.sort().values
    cnt = counts[chosen_pairs][:, None]
    j = torch.arange(k, device=device)[None, :]
    # Position in the pair's shuffled cells: j itself while it exists, a random one after.
    fill = torch.rand((chosen_pairs.numel(), k), generator=generator, device=device) * cnt
    fill = fill.long().clamp_max(cnt - 1)
    pos = torch.where(j < cnt, j, fill)
    index = grouped[start[chosen_pairs][:, None] + pos].reshape(-1)
    pair_class = (pairs[chosen_pairs] >> _CLASS_SHIFT) & (_MAX_CLASSES - 1)
    is_thing = lut[pair_class][:, None].expand(-1, k).reshape(-1)
    return Samples(index, is_thing, torch.ones_like(is_thing))


def random_sample(
    valid: torch.Tensor,
    n: int,
    semantic: torch.Tensor | None = None,
    things: Sequence[int] | torch.Tensor | None = None,
    *,
    generator: torch.Generator | None = None,
) -> Samples:
    """Uniform sampling of ``n`` valid locations over the whole batch.

    Without replacement when there are enough valid cells, with replacement otherwise.

    Args:
        valid: (B, h, w) or (h, w) bool.
        n: number of samples.
        semantic: class ids of the cells, for the thing flags (None: all flagged stuff).
        things: thing class ids or mask (with ``semantic``).
        generator: torch random generator, or None.

    Returns:
        Samples with ``by_ias`` all False.
    """
    device = valid.device
    cells = valid.reshape(-1).nonzero()[:, 0]
    if cells.numel() == 0 or n <= 0:
        empty = torch.zeros(0, dtype=torch.long, device=device)
        return Samples(empty, empty.bool(), empty.bool())
    if n <= cells.numel():
        pick = torch.randperm(cells.numel(), generator=generator, device=device)[:n]
    else:
        pick = torch.randint(cells.numel(), (n,), generator=generator, device=device)
    index = cells[pick]
    is_thing = torch.zeros(n, dtype=torch.bool, device=device)
    if semantic is not None and things is not None:
        is_thing = _thing_lut(things, device)[semantic.reshape(-1).long()[index]]
    return Samples(index, is_thing, torch.zeros_like(is_thing))


def curriculum_sample(
    semantic: torch.Tensor,
    instance: torch.Tensor,
    valid: torch.Tensor,
    things: Sequence[int] | torch.Tensor,
    ias_fraction: float,
    n_per_pair: int = 64,
    *,
    semantic_only: bool = False,
    max_samples: int | None = None,
    generator: torch.Generator | None = None,
) -> Samples:
    """The linear curriculum from random sampling to IAS.

    A fraction ``ias_fraction`` of the samples is drawn by IAS, the rest uniformly at random, for
    the total that IAS would draw.

    Args:
        semantic, instance, valid, things, n_per_pair, semantic_only, max_samples, generator:
            as in :func:`ias_sample`.
        ias_fraction: in [0, 1]; the training progress p under the paper's linear schedule.

    Returns:
        Samples; the random ones' thing flags come from ``semantic`` as well.
    """
    ias = ias_sample(
        semantic,
        instance,
        valid,
        things,
        n_per_pair,
        semantic_only=semantic_only,
        max_samples=max_samples,
        generator=generator,
    )
    total = ias.index.numel()
    fraction = min(max(float(ias_fraction), 0.0), 1.0)
    n_ias = int(round(fraction * total))
    if n_ias == total:
        return ias
    # Keep a random subset of the IAS draws (not whole pairs) and fill up at random.
    keep = torch.randperm(total, generator=generator, device=ias.index.device)[:n_ias]
    rand = random_sample(valid, total - n_ias, semantic, things, generator=generator)
    return Samples(
        torch.cat([ias.index[keep], rand.index]),
        torch.cat([ias.is_thing[keep], rand.is_thing]),
        torch.cat([ias.by_ias[keep], rand.by_ias]),
    )
