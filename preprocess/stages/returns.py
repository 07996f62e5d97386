"""The target's return model: where its sensor records a return, per row and column bin.

Virtual scans are ideal: every ray that meets a surface returns. A real sensor does not: its
own vehicle blocks the lowest beams over part of the sweep (nuScenes' lowest ring is 16 %
filled on the real keyframe, a quarter of its points within 2.5 m), and dark or wet road at
grazing incidence gives no return. The model is a keep probability per (row, column bin),
estimated from the target's training scans and applied to the virtual scans as a seeded draw.

What the target's return rate ``p[h, b]`` measures is P(surface) x P(return | surface); only the
second belongs in the model:

- rows whose rays meet level ground within the sensor's range (below the horizon) always have
  a surface: keep = p (the ego body, which blocks downward rays only, lies in these rows);
- the other rows' surface probability is the scene's, which the target's scans cannot tell
  apart from the sensor's: keep = 1 (their misses come from the virtual scene itself).

The ``ego`` mode (``[raycast] return_model = "ego"``) keeps only the sure part of the model: the
bins that (nearly) never return, where the target's own vehicle blocks the beams, drop every
virtual return; every other return is kept (``ego_hole``). It removes the ego-body hole without
the random drops of dark road.

Pure functions over arrays (``return_counts``, ``keep_probability``, ``ego_hole``,
``apply_return_model``) and one thin wrapper over a dataset's readers
(``estimate_return_model``).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import replace

import numpy as np

from adaptlps.shared.sensors import SensorModel


def column_bins(width: int, bins: int) -> np.ndarray:
    """(W,) int64: the bin of each image column (``bins`` equal bins, fewer when W < bins)."""
    bins = max(1, min(int(bins), int(width)))
    return (np.arange(width) * bins // width).astype(np.int64)


def return_counts(mask: np.ndarray, bins: int) -> np.ndarray:
    """(H, B) int64: returns of one image (H, W bool) per row and column bin."""
    mask = np.asarray(mask, bool)
    H, W = mask.shape
    b = column_bins(W, bins)
    out = np.zeros((H, int(b.max()) + 1), np.int64)
    np.add.at(out, (slice(None), b), mask.astype(np.int64))
    return out


def ground_rows(sensor: SensorModel) -> np.ndarray:
    """(H,) bool: the beams that meet level ground within the sensor's range."""
    el = np.radians(np.asarray(sensor.elevations_deg, np.float64))
    with np.errstate(divide="ignore"):
        reach = np.where(el < 0, sensor.mounting_height_m / np.tan(-el), np.inf)
    return reach <= sensor.max_range_m


def keep_probability(
    counts: np.ndarray, n_scans: int, sensor: SensorModel, bins: int
) -> np.ndarray:
    """The keep probability of a virtual return per (row, column bin).

    Args:
        counts: (H, B) returns summed over the target scans (``return_counts``).
        n_scans: how many scans were summed.
        sensor: the target sensor (image width, beams, mounting height, range).
        bins: the column bins.

    Returns:
        (H, B) float64 in [0, 1] (see the module docstring); all ones without scans.
    """
    counts = np.asarray(counts, np.float64)
    if n_scans <= 0:
        return np.ones_like(counts)
    per_bin = np.bincount(column_bins(sensor.width, bins)).astype(np.float64)
    p = counts / (n_scans * per_bin[None, :])
    keep = np.where(ground_rows(sensor)[:, None], p, 1.0)
    return np.clip(keep, 0.0, 1.0)


# A bin that returns in fewer of the target's scans than this is taken as blocked (ego body).
EGO_HOLE_BELOW = 0.05


def ego_hole(keep: np.ndarray, below: float = EGO_HOLE_BELOW) -> np.ndarray:
    """The return model reduced to the ego-body hole: keep 0 where ``keep < below``, else 1.

    Args:
        keep: (H, B) keep probability (``keep_probability``).
        below: bins returning less often are blocked.

    Returns:
        (H, B) float64 of 0 and 1.
    """
    return np.where(np.asarray(keep, np.float64) < below, 0.0, 1.0)


def apply_return_model(vs, keep: np.ndarray, seed: int, frame: int):
    """A virtual scan with the returns the target sensor would not record removed.

    Args:
        vs: the ``raycast.VirtualScan``.
        keep: (H, B) keep probability per row and column bin.
        seed, frame: the draw is ``default_rng((seed, frame))``: the same scan always loses
            the same pixels.

    Returns:
        A new VirtualScan (dropped pixels: range 0, no labels, miss).
    """
    keep = np.asarray(keep, np.float64)
    H, W = vs.range_m.shape
    per_pixel = keep[:, column_bins(W, keep.shape[1])]
    u = np.random.default_rng((int(seed), int(frame))).random((H, W))
    drop = vs.mask & (u >= per_pixel)
    if not drop.any():
        return vs

    def zero(a):
        out = np.array(a, copy=True)
        out[drop] = 0
        return out

    return replace(
        vs,
        range_m=zero(vs.range_m),
        mask=vs.mask & ~drop,
        semantic=zero(vs.semantic),
        instance=zero(vs.instance),
        surface_intensity=zero(vs.surface_intensity),
        hit_kind=zero(vs.hit_kind),
    )


def masks_of(scans: Iterable, sensor: SensorModel) -> Iterable[np.ndarray]:
    """The (H, W) return mask of each scan as its own sensor's range image holds it."""
    from adaptlps.preprocess.stages.shards import scan_image

    for scan in scans:
        yield scan_image(scan, sensor, np.eye(4))[1]


def estimate_return_model(
    dataset, sequences: Sequence[str], sensor: SensorModel, bins: int, max_scans: int
) -> np.ndarray:
    """The keep probability (H, B) of a target dataset, from up to ``max_scans`` of its scans.

    Args:
        dataset: the target's DatasetConfig.
        sequences: its training sequences.
        sensor: the virtual sensor (the target's, with its estimated mounting: it decides which
            rows meet the ground).
        bins: column bins.
        max_scans: scans read at most, spread evenly over the sequences.

    Returns:
        (H, B) float64 keep probability.
    """
    from adaptlps.preprocess.stages.scans import open_sequence, read_scan

    readers = [open_sequence(dataset, s, labels=False, require_poses=False) for s in sequences]
    index = [(k, i) for k, r in enumerate(readers) for i in range(len(r))]
    if len(index) > max_scans:
        picks = np.linspace(0, len(index) - 1, max_scans).round().astype(int)
        index = [index[i] for i in np.unique(picks)]
    counts = np.zeros((sensor.height, len(np.unique(column_bins(sensor.width, bins)))), np.int64)

    def scans():
        for k, i in index:
            yield read_scan(readers[k], i, dataset.name, sequences[k], labels=False)

    # Rows from the dataset's own sensor (its ring index): the mask is the target's as recorded.
    for mask in masks_of(scans(), dataset.sensor):
        counts += return_counts(mask, bins)
    return keep_probability(counts, len(index), sensor, bins)
