"""Shard datasets: store selection by attrs, normalisation, augmentation, targets, paired loading.

A run's stores are found by their attrs (role, split, label_space, pose_corrected) under one
shards directory (``select_stores``). Samples are read lazily from zarr, in worker processes: a
store whose scan images fit ``MEMORY_STORE_MB`` decoded is read whole into each process the
first time it is used (one read per array instead of one per scan and array: zarr's per-call cost
was most of a batch's reading), a larger one scan by scan.

Randomness is a pure function of keys: the sampler yields, for every sample slot of the run, a
key (train index, target index, seed, position) from which the dataset derives the scan to read
and its flip and crop. A run is therefore reproducible whatever the number of workers, and a
resumed run reads exactly the batches the uninterrupted one would have read.

Normalisation: each of the 5 channels (range, x, y, z, intensity) is standardised with the mean
and standard deviation over the valid pixels of the *training* store (taken from its attrs
``parameters.channel_mean`` / ``channel_std`` when the pipeline stored them, else computed from
up to 64 evenly spaced scans); target images use the same statistics, so their intensity shift
stays visible to IMN. Empty pixels are 0 after normalisation.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import zarr

from adaptlps.shared.errors import ConfigError, DataError
from adaptlps.shared.labels import LabelSpace, label_space
from adaptlps.shared.store import SHARD_SCHEMA, ShardInfo, find_shards, is_complete
from adaptlps.train.config import TrainConfig

Y_CHANNEL = 2  # mirrored by horizontal flips
INTENSITY_CHANNEL = 4
# The largest store (its per-scan image arrays, decoded) a process holds in memory; larger ones
# are read scan by scan. Measured on the benchmark's 32 x 1024 stores: reading one scan's four
# arrays from zarr cost 3.8 ms, the whole 50-scan range_image array (33 MB) 0.11 s.
MEMORY_STORE_MB = 1024
# The arrays of a scan image (read whole); the per-point arrays are read by range, from zarr.
_IMAGE_ARRAYS = ("range_image", "mask", "semantic", "instance")


# --- store selection ----------------------------------------------------------------------------


@dataclass(frozen=True)
class Stores:
    """The shard stores of one run.

    Attributes:
        train: stores the task loss trains on (virtual or source; target for the oracle).
        target_train: unlabelled target scans (adaptation, PDC-Lite); may be empty.
        source_val: validation stores of the source side (virtual, else source).
        target_val: labelled target validation stores (evaluation); may be empty.
        space: the label space all of them share.
    """

    train: tuple[ShardInfo, ...]
    target_train: tuple[ShardInfo, ...]
    source_val: tuple[ShardInfo, ...]
    target_val: tuple[ShardInfo, ...]
    space: LabelSpace

    def all(self) -> tuple[ShardInfo, ...]:
        """Every store, each once."""
        seen: dict[Path, ShardInfo] = {}
        for info in self.train + self.target_train + self.source_val + self.target_val:
            seen.setdefault(info.path, info)
        return tuple(seen.values())

    def provenance(self) -> list[dict]:
        """What a checkpoint records about its stores."""
        return [
            {
                "path": str(s.path),
                "role": s.role,
                "split": s.split,
                "n_scans": s.n_scans,
                "dataset": s.attrs.get("dataset"),
                "label_space": s.attrs.get("label_space"),
                "provenance": s.attrs.get("provenance", {}),
            }
            for s in self.all()
        ]


def select_stores(cfg: TrainConfig, shards_dir: str | Path) -> Stores:
    """Find the stores of a run under ``shards_dir`` by their attrs.

    Train on ``virtual/train`` (``source="auto"``: when present, else ``source/train``), or on
    ``target/train`` for the oracle. Only stores with ``pose_corrected == cfg.pose_corrected``
    are used.

    Raises:
        DataError: no usable stores, a store that is not a shard store, an empty store, stores in
            different label spaces.
        ConfigError: the label space or pose correction the config asks for is not on disk.
    """
    shards_dir = Path(shards_dir)
    usable, skipped = _usable(cfg, shards_dir)

    def pick(role: str, split: str) -> tuple[ShardInfo, ...]:
        picked = tuple(s for s in usable if s.role == role and s.split == split)
        return _one_dataset(picked, shards_dir)

    if cfg.method == "oracle":
        train_role = "target"
    elif cfg.source == "auto":
        train_role = "virtual" if pick("virtual", "train") else "source"
    else:
        train_role = cfg.source
    train = pick(train_role, "train")
    if not train:
        have = sorted({f"{s.role}/{s.split}" for s in usable})
        hint = f"; not shard stores: {skipped}" if skipped else ""
        hint += "".join(
            f"; of {k}={v!r}"
            for k, v in (
                ("source_dataset", cfg.source_dataset),
                ("target_dataset", cfg.target_dataset),
            )
            if v
        )
        raise DataError(shards_dir, f"no {train_role}/train shard store (found {have}){hint}")
    source_role = train_role
    if train_role == "target":
        source_role = "virtual" if pick("virtual", "val") else "source"
    stores = Stores(
        train=train,
        target_train=pick("target", "train"),
        source_val=pick(source_role, "val"),
        target_val=pick("target", "val"),
        space=label_space(cfg.label_space),
    )
    if cfg.adapts and not stores.target_train:
        raise DataError(shards_dir, f"method {cfg.method} needs a target/train shard store")
    _check_space(stores.all(), cfg, shards_dir)
    return stores


def find_stores(
    cfg: TrainConfig, shards_dir: str | Path, role: str, split: str
) -> tuple[ShardInfo, ...]:
    """The stores of one role and split (for evaluation), checked against the config.

    Raises:
        DataError: as ``select_stores``, or none of that role and split.
    """
    shards_dir = Path(shards_dir)
    usable, skipped = _usable(cfg, shards_dir)
    picked = _one_dataset(
        tuple(s for s in usable if s.role == role and s.split == split), shards_dir
    )
    if not picked:
        have = sorted({f"{s.role}/{s.split}" for s in usable})
        hint = f"; not shard stores: {skipped}" if skipped else ""
        raise DataError(shards_dir, f"no {role}/{split} shard store (found {have}){hint}")
    _check_space(picked, cfg, shards_dir)
    return picked


def _usable(cfg: TrainConfig, shards_dir: Path) -> tuple[list[ShardInfo], list[str]]:
    found = find_shards(shards_dir)  # raises DataError on an empty or broken shard store
    skipped = _skipped_stores(shards_dir, found)
    if not found:
        hint = f"; not shard stores: {skipped}" if skipped else ""
        raise DataError(shards_dir, f"no shard stores found (run the preprocessing first){hint}")
    usable = [s for s in found if bool(s.attrs.get("pose_corrected", True)) == cfg.pose_corrected]
    if not usable:
        raise ConfigError(
            f"{shards_dir}: every shard store has pose_corrected={not cfg.pose_corrected}; "
            f"set pose_corrected={str(not cfg.pose_corrected).lower()}"
        )
    return _of_datasets(usable, cfg, shards_dir), skipped


def _store_datasets(s: ShardInfo) -> tuple[str, str]:
    # (source side, target side) of a store: a virtual store is both, a real one is one dataset.
    a = s.attrs
    if s.role == "virtual":
        return a.get("source_dataset", ""), a.get("target_dataset", "")
    name = a.get("dataset", "")
    return (name, "") if s.role == "source" else ("", name)


def _of_datasets(stores: list[ShardInfo], cfg: TrainConfig, shards_dir: Path) -> list[ShardInfo]:
    """The stores of the run's datasets.

    Source stores must match ``source_dataset``, target stores ``target_dataset`` and virtual
    stores both (an empty name matches any); ``_one_dataset`` then refuses a picked role whose
    stores still come from several datasets.
    """
    kept = []
    for s in stores:
        src, tgt = _store_datasets(s)
        if cfg.source_dataset and s.role in ("virtual", "source") and src != cfg.source_dataset:
            continue
        if cfg.target_dataset and s.role in ("virtual", "target") and tgt != cfg.target_dataset:
            continue
        kept.append(s)
    if not kept:
        want = [
            f"{k}={v!r}"
            for k, v in (
                ("source_dataset", cfg.source_dataset),
                ("target_dataset", cfg.target_dataset),
            )
            if v
        ]
        have = sorted({f"{s.role}:{'-to-'.join(filter(None, _store_datasets(s)))}" for s in stores})
        raise DataError(shards_dir, f"no shard store of {', '.join(want)} (found {have})")
    return kept


def _one_dataset(picked: tuple[ShardInfo, ...], shards_dir: Path) -> tuple[ShardInfo, ...]:
    names = sorted({"-to-".join(filter(None, _store_datasets(s))) for s in picked})
    if len(names) > 1:
        role = picked[0].role
        key = {"virtual": "source_dataset and target_dataset", "source": "source_dataset"}
        raise ConfigError(
            f"{shards_dir}: {role} stores of several datasets ({', '.join(names)}); "
            f"choose with {key.get(role, 'target_dataset')}"
        )
    return picked


def _check_space(stores: Sequence[ShardInfo], cfg: TrainConfig, shards_dir: Path) -> None:
    spaces = {s.attrs["label_space"]: s for s in stores}
    if len(spaces) > 1:
        listing = ", ".join(f"{s.path.name}: {name}" for name, s in spaces.items())
        raise DataError(shards_dir, f"shard stores in different label spaces ({listing})")
    (space,) = spaces
    if space != cfg.label_space:
        raise ConfigError(
            f"{shards_dir}: the shard stores are in label space {space!r} but "
            f"label_space={cfg.label_space!r}; set label_space={space}"
        )


def _skipped_stores(directory: Path, found: Sequence[ShardInfo]) -> list[str]:
    # find_shards passes over zarr groups without the shard schema; name them in errors, since a
    # store that lost its attrs is a likelier mistake than a stray folder.
    kept = {s.path for s in found}
    names = []
    for path in sorted(directory.glob("*.zarr")) + sorted(directory.glob("*/*.zarr")):
        if path in kept or ".tmp-" in path.name:
            continue
        if not is_complete(path):
            names.append(f"{path.name} (incomplete)")
        elif zarr.open_group(str(path), mode="r").attrs.get("schema") != SHARD_SCHEMA:
            names.append(f"{path.name} (no shard attrs)")
    return names


# --- statistics ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class DataStats:
    """Per-channel normalisation and class weights of the training stores.

    Attributes:
        mean, std: (5,) float32 over valid pixels.
        class_weights: (num_classes,) float32, 0 for the ignore class.
    """

    mean: np.ndarray
    std: np.ndarray
    class_weights: np.ndarray

    def to_dict(self) -> dict:
        """Plain lists (for checkpoints)."""
        return {k: getattr(self, k).tolist() for k in ("mean", "std", "class_weights")}

    @classmethod
    def from_dict(cls, d: dict) -> DataStats:
        """Inverse of ``to_dict``."""
        return cls(*(np.asarray(d[k], np.float32) for k in ("mean", "std", "class_weights")))


def compute_stats(
    stores: Sequence[ShardInfo], space: LabelSpace, power: float = 0.5, max_scans: int = 64
) -> DataStats:
    """Channel statistics and inverse-frequency class weights from up to ``max_scans`` scans.

    Args:
        stores: the training stores.
        space: their label space.
        power: class weight = (frequency + 1e-3) ** -power, normalised to mean 1 over the
            classes that occur; 0 for the ignore class.
        max_scans: scans read, evenly spaced over the stores.
    """
    total = sum(s.n_scans for s in stores)
    picks = np.unique(np.linspace(0, total - 1, min(total, max_scans)).round().astype(int))
    offsets = np.cumsum([0] + [s.n_scans for s in stores])
    sums = np.zeros(5)
    squares = np.zeros(5)
    count = 0
    freq = np.zeros(space.num_classes)
    for g in picks:
        k = int(np.searchsorted(offsets, g, side="right") - 1)
        group = zarr.open_group(str(stores[k].path), mode="r")
        i = int(g - offsets[k])
        mask = group["mask"][i]
        values = group["range_image"][i][:, mask].astype(np.float64)
        sums += values.sum(1)
        squares += (values**2).sum(1)
        count += values.shape[1]
        freq += np.bincount(group["semantic"][i][mask], minlength=space.num_classes)[
            : space.num_classes
        ]
    stored = stores[0].attrs.get("parameters", {})
    if count == 0:
        raise DataError(stores[0].path, "training store has no valid pixel in the scans read")
    mean = sums / count
    std = np.sqrt(np.maximum(squares / count - mean**2, 1e-12))
    if "channel_mean" in stored and "channel_std" in stored:
        mean = np.asarray(stored["channel_mean"], np.float64)
        std = np.asarray(stored["channel_std"], np.float64)
    freq[space.ignore_index] = 0
    freq = freq / max(freq.sum(), 1)
    weights = (freq + 1e-3) ** -power
    weights[space.ignore_index] = 0
    present = freq > 0
    if present.any():
        weights = weights / weights[present].mean()
    return DataStats(
        mean.astype(np.float32),
        np.maximum(std, 1e-6).astype(np.float32),
        weights.astype(np.float32),
    )


# --- samples ------------------------------------------------------------------------------------


def to_local(vectors, points):
    """Sensor-frame (x, y, z) vectors at ``points`` -> each point's (radial, tangential, up).

    Radial is the horizontal direction of the point's ray, tangential the horizontal normal to it
    (towards increasing azimuth), up is z. Works on numpy arrays and torch tensors of shape
    (3, ...) alike; ``from_local`` is the inverse.
    """
    c, s = _azimuth_cos_sin(points)
    x, y, z = vectors[0], vectors[1], vectors[2]
    return _stack([c * x + s * y, c * y - s * x, z], vectors)


def from_local(vectors, points):
    """Inverse of ``to_local``: (radial, tangential, up) at ``points`` -> (x, y, z)."""
    c, s = _azimuth_cos_sin(points)
    r, t, z = vectors[0], vectors[1], vectors[2]
    return _stack([c * r - s * t, s * r + c * t, z], vectors)


def _azimuth_cos_sin(points):
    x, y = points[0], points[1]
    norm = (x * x + y * y) ** 0.5
    safe = norm + (norm == 0)  # a point on the axis (an empty pixel) keeps radial = x
    return x / safe + (norm == 0), y / safe


def _stack(parts, like):
    if isinstance(like, torch.Tensor):
        return torch.stack(parts)
    return np.stack(parts)


def instance_targets(
    semantic: np.ndarray,
    instance: np.ndarray,
    mask: np.ndarray,
    things: np.ndarray,
    sigma: float,
    xyz: np.ndarray | None = None,
    sigma_scale: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Centre heatmap and offset targets of one range image.

    Every thing pixel with an instance id belongs to its (class, instance) segment.

    Pixel offsets (``xyz`` None, Panoptic-DeepLab): the segment's centre is the mean (row, col)
    of its pixels, and the offset is centre minus pixel in pixels. On a range image these are
    poorly posed: a car at 5 m spans 80 columns, one at 40 m 10, so the same object asks for
    offsets that differ eightfold with its range.

    Metric offsets (``xyz`` given, after Milioto et al. / BonnetalPS): the centre is the mean
    3D point of the segment and the offset is centre minus the pixel's point, in metres; it
    depends on the object's size only. It is expressed in the pixel's own frame (``to_local``:
    along its ray, across it, up), so an object seen at another azimuth, which a range image
    shows shifted by some columns, asks for the same offsets: the target is as equivariant as
    the convolutions are. The heatmap peak sits on the segment's pixel whose point lies nearest
    the 3D centre, so the peak pixel always belongs to the object and its own predicted offset
    locates the centre in post-processing.

    Args:
        semantic, instance: (H, W) labels; mask: (H, W) bool; things: (C,) bool thing classes.
        sigma: Gaussian standard deviation in pixels (the smallest, with ``sigma_scale``).
        sigma_scale: > 0: each instance's sigma is ``max(sigma, sigma_scale * sqrt(pixels))``,
            so a near object that spans dozens of columns gets a peak as wide as it is
            (CenterNet sizes its Gaussians by the box); 0: ``sigma`` for every instance.
        xyz: (3, H, W) float, the points of the pixels (sensor frame, metres), or None.

    Returns:
        center (1, H, W) float32: max over instances of a Gaussian at each centre (1 at it);
        offset (2 or 3, H, W) float32: (rows, cols) in pixels, or (radial, tangential, up) in
        metres with ``xyz``, on instance pixels, else 0.
    """
    H, W = semantic.shape
    dims = 2 if xyz is None else 3
    center = np.zeros((1, H, W), np.float32)
    offset = np.zeros((dims, H, W), np.float32)
    sel = mask & things[semantic] & (instance > 0)
    if not sel.any():
        return center, offset
    rows, cols = np.nonzero(sel)
    key = (instance[sel].astype(np.int64) << 8) | semantic[sel].astype(np.int64)
    _, seg, counts = np.unique(key, return_inverse=True, return_counts=True)
    if xyz is None:
        c_row = np.bincount(seg, rows) / counts
        c_col = np.bincount(seg, cols) / counts
        offset[0, rows, cols] = c_row[seg] - rows
        offset[1, rows, cols] = c_col[seg] - cols
    else:
        points = xyz[:, rows, cols].astype(np.float64)  # (3, N)
        centroid = np.stack([np.bincount(seg, p) / counts for p in points])  # (3, K)
        to_centre = centroid[:, seg] - points
        offset[:, rows, cols] = to_local(to_centre, points)
        # The peak pixel of each segment: its point nearest the centroid (one lexsort).
        first = np.lexsort(((to_centre**2).sum(0), seg))
        peak = first[np.searchsorted(seg[first], np.arange(len(counts)))]
        c_row, c_col = rows[peak].astype(np.float64), cols[peak].astype(np.float64)
    # Separable Gaussians: (K, H) x (K, W) -> max over K of their outer products.
    s = np.maximum(sigma, sigma_scale * np.sqrt(counts))[:, None] if sigma_scale > 0 else sigma
    g_row = np.exp(-((np.arange(H)[None] - c_row[:, None]) ** 2) / (2 * s**2))
    g_col = np.exp(-((np.arange(W)[None] - c_col[:, None]) ** 2) / (2 * s**2))
    center[0] = np.einsum("kh,kw->khw", g_row, g_col).max(0)
    return center, offset


class ShardSet:
    """Scans of one or more shard stores, normalised, optionally augmented.

    Args:
        stores: the stores, concatenated in order.
        stats: normalisation statistics.
        space: the label space (for the thing classes of the targets).
        crop_width: training crop width (ignored without augmentation).
        flip: random horizontal flips in training.
        intensity_dropout: in training, the probability that a scan's intensity channel is set
            to its normalised mean (0); no draw is taken at 0, so the other draws stay the same.
        sigma: centre heatmap sigma in pixels; sigma_scale: see ``instance_targets``.
        with_points: also return the per-point arrays (evaluation on every point).
        offsets: ``metric`` (3D offsets in metres) or ``pixel`` targets (``instance_targets``).
        targets: compute the centre and offset targets (training); evaluation and calibration
            sets leave them out.
        labels: read the labels; False (the target scans an adapting run trains on): a scan is
            its image, points and mask only, and its labels are never read.
    """

    def __init__(
        self,
        stores: Sequence[ShardInfo],
        stats: DataStats,
        space: LabelSpace,
        crop_width: int = 768,
        flip: bool = True,
        intensity_dropout: float = 0.0,
        sigma: float = 2.0,
        sigma_scale: float = 0.0,
        with_points: bool = False,
        offsets: str = "metric",
        targets: bool = True,
        labels: bool = True,
    ):
        self.stores = tuple(stores)
        self.metric = offsets == "metric"
        self.labels = labels
        self.targets = targets and labels
        self.stats = stats
        self.things = space.thing_mask()
        self.crop_width = crop_width
        self.flip = flip
        self.intensity_dropout = intensity_dropout
        self.sigma, self.sigma_scale = sigma, sigma_scale
        self.with_points = with_points and all(
            "point_offset" in _group(s.path) for s in self.stores
        )
        self.offsets = np.cumsum([0] + [s.n_scans for s in self.stores])
        self._groups: dict[int, _StoreReader] = {}

    def __len__(self) -> int:
        return int(self.offsets[-1])

    @property
    def width(self) -> int:
        """The scans' width in pixels (the first store's; 0 for no store)."""
        return int(_group(self.stores[0].path)["mask"].shape[-1]) if self.stores else 0

    def _locate(self, index: int) -> tuple[_StoreReader, int]:
        k = int(np.searchsorted(self.offsets, index, side="right") - 1)
        if k not in self._groups:  # opened lazily, so each worker process has its own handle
            self._groups[k] = _StoreReader(self.stores[k].path, MEMORY_STORE_MB)
        return self._groups[k], int(index - self.offsets[k])

    def load(self, index: int, rng: np.random.Generator | None = None) -> dict:
        """Scan ``index``, augmented with ``rng`` (None: full width, no flip).

        Returns:
            A dict of numpy arrays: image (5, H, W) float32 (normalised), xyz (3, H, W) float32
            (the points in metres, 0 outside the mask), mask (H, W) bool, index; with ``labels``
            semantic and instance (H, W) int64; with ``targets`` center (1, H, W) and offset (3
            or 2, H, W); with points also point_row, point_col (N,) int64 and point_semantic,
            point_instance (N,) int64.
        """
        store, i = self._locate(index)
        where = store.path
        # The scan's (..., W) arrays, cropped and flipped alike: the labels only where read.
        scan = {
            "image": store.scan("range_image", i, np.float32),
            "mask": store.scan("mask", i, bool),
        }
        if self.labels:
            scan["semantic"] = store.scan("semantic", i, np.int64)
            scan["instance"] = store.scan("instance", i, np.int64)
            top = scan["semantic"].max(initial=0)
            if top >= len(self.things):
                raise DataError(where, f"scan {i}: class id {top} outside the label space")
        W = scan["mask"].shape[1]
        if rng is not None:
            if self.flip and rng.random() < 0.5:
                scan = {k: v[..., ::-1].copy() for k, v in scan.items()}
                scan["image"][Y_CHANNEL] = -scan["image"][Y_CHANNEL]  # mirroring azimuth mirrors y
            if self.crop_width < W:
                c0 = int(rng.integers(0, W - self.crop_width + 1))
                scan = {k: v[..., c0 : c0 + self.crop_width] for k, v in scan.items()}
        image, mask = scan["image"], scan["mask"]
        xyz = np.where(mask[None], image[1:4], 0).astype(np.float32)  # metres, after the flip
        image = (image - self.stats.mean[:, None, None]) / self.stats.std[:, None, None]
        image = np.where(mask[None], image, 0).astype(np.float32)
        if rng is not None and self.intensity_dropout > 0 and rng.random() < self.intensity_dropout:
            image[INTENSITY_CHANNEL] = 0
        out = {"image": image, "xyz": xyz, "mask": mask, "index": index}
        if self.labels:
            semantic = out["semantic"] = np.where(mask, scan["semantic"], 0)
            instance = out["instance"] = np.where(mask, scan["instance"], 0)
        if self.targets:
            out["center"], out["offset"] = instance_targets(
                semantic,
                instance,
                mask,
                self.things,
                self.sigma,
                xyz if self.metric else None,
                self.sigma_scale,
            )
        if self.with_points and self.labels and rng is None:
            lo, hi = (int(v) for v in _read(store.group, "point_offset", slice(i, i + 2), where))
            for name in ("point_row", "point_col", "point_semantic", "point_instance"):
                out[name] = _read(store.group, name, slice(lo, hi), where, np.int64)
        return out


def training_set(
    infos: Sequence[ShardInfo], stats: DataStats, space: LabelSpace, cfg: TrainConfig
) -> ShardSet:
    """A run's training ShardSet: crops, flips and instance targets as ``cfg`` sets them.

    Scans loaded without an rng are whole and unflipped, with the same targets (what a
    diagnostic that compares a model with its training targets reads).
    """
    return ShardSet(
        infos,
        stats,
        space,
        crop_width=cfg.crop_width,
        flip=cfg.flip,
        intensity_dropout=cfg.intensity_dropout,
        sigma=cfg.center_sigma,
        sigma_scale=cfg.center_sigma_scale,
        offsets=cfg.offsets,
    )


def target_training_set(
    infos: Sequence[ShardInfo], stats: DataStats, space: LabelSpace, cfg: TrainConfig
) -> ShardSet:
    """The target scans an adapting run trains on, read without their labels.

    Crops and flips as ``training_set``'s; a scan is its image, points and mask (all that the
    adaptation losses see), and its labels are never read.
    """
    return ShardSet(infos, stats, space, crop_width=cfg.crop_width, flip=cfg.flip, labels=False)


def calibration_set(
    infos: Sequence[ShardInfo], stats: DataStats, space: LabelSpace, cfg: TrainConfig
) -> ShardSet:
    """The scans a run's batch norm is recalibrated on (PDC-Lite, PDC), of any role.

    Read as an adapting run reads its target scans (``target_training_set``): images only, the
    run's crops and flips, which ``calibration_loader`` applies.
    """
    return target_training_set(infos, stats, space, cfg)


def _read(group: zarr.Group, name: str, index, where: Path, dtype=None) -> np.ndarray:
    # One line naming the store, the array and the scan for a damaged chunk, instead of the
    # codec's traceback from inside zarr.
    try:
        return np.asarray(group[name][index], dtype)
    except KeyError:
        raise DataError(where, f"no array {name!r} (not a complete shard store)") from None
    except Exception as err:  # noqa: BLE001 - a codec or I/O failure means a damaged chunk
        what = f"scan {index}" if isinstance(index, int) else f"entries {index.start}:{index.stop}"
        first = (str(err).strip().splitlines() or [""])[0][:120]
        raise DataError(
            where, f"{name}, {what}: damaged chunk, cannot decode ({type(err).__name__}: {first})"
        ) from None


def _group(path) -> zarr.Group:
    return zarr.open_group(str(path), mode="r")


class _StoreReader:
    """One shard store's scans in this process: from memory if its images fit, else from zarr.

    The image arrays are read whole on first use when together (decoded) they take at most
    ``memory_mb``; a scan is then a copy out of them, with the same values and dtype as a read
    of that scan. Where a whole read fails (a damaged chunk) the store is read scan by scan, so
    the error names the scan.
    """

    def __init__(self, path, memory_mb: float):
        self.path = Path(path)
        self.group = _group(path)
        names = [n for n in _IMAGE_ARRAYS if n in self.group]
        decoded = sum(self.group[n].nbytes for n in names)
        self.in_memory = decoded <= memory_mb * 2**20
        self._arrays: dict[str, np.ndarray] = {}

    def scan(self, name: str, index: int, dtype) -> np.ndarray:
        """Scan ``index`` of array ``name`` as ``dtype`` (a new array)."""
        if self.in_memory and name not in self._arrays and name in self.group:
            try:
                self._arrays[name] = np.asarray(self.group[name][:])
            except Exception:  # noqa: BLE001 - find the damaged scan by reading scan by scan
                self.in_memory = False
        if self.in_memory and name in self._arrays:
            return np.array(self._arrays[name][index], dtype)
        return _read(self.group, name, index, self.path, dtype)


class PairedDataset(torch.utils.data.Dataset):
    """Items keyed by the sampler: ``(train_index, target_index, seed, position)``.

    ``target_index`` -1 means no target sample; ``seed`` None means no augmentation.
    """

    def __init__(self, train: ShardSet, target: ShardSet | None = None):
        self.train = train
        self.target = target

    def __len__(self) -> int:
        return len(self.train)

    def __getitem__(self, key) -> dict:  # noqa: D105
        index, target_index, seed, position = key
        rng = None if seed is None else np.random.default_rng([seed, position, 0])
        item = {"source": self.train.load(index, rng)}
        if target_index >= 0 and self.target is not None:
            rng = None if seed is None else np.random.default_rng([seed, position, 1])
            item["target"] = self.target.load(target_index, rng)
        return item


class RunSampler(torch.utils.data.Sampler):
    """The keys of every training sample of a run, from ``start_step`` to ``total_steps``.

    Step ``s`` of rank ``r`` (of ``world``) takes the ``batch_size`` slots
    ``(s * world + r) * batch_size + j``. Epoch ``e`` visits the training scans in a permutation
    seeded by ``(seed, e)`` (dropping the remainder); target scans cycle through their own seeded
    permutations, independent of epochs. Like ``DistributedSampler``, ranks see disjoint scans.
    With ``target_batch_size`` k < batch_size only a step's first k slots take a target scan
    (the others say -1), the target scans still read one after the other.
    """

    def __init__(
        self,
        n_train: int,
        n_target: int,
        seed: int,
        batch_size: int,
        steps_per_epoch: int,
        total_steps: int,
        start_step: int = 0,
        rank: int = 0,
        world: int = 1,
        target_batch_size: int = 0,
    ):
        self.n_train, self.n_target, self.seed = n_train, n_target, seed
        self.batch_size, self.steps_per_epoch = batch_size, steps_per_epoch
        self.target_batch_size = target_batch_size or batch_size
        self.total_steps, self.start_step = total_steps, start_step
        self.rank, self.world = rank, world

    def __len__(self) -> int:
        return max(self.total_steps - self.start_step, 0) * self.batch_size

    def __iter__(self) -> Iterator[tuple[int, int, int, int]]:
        B, G, K = self.batch_size, self.batch_size * self.world, self.target_batch_size
        perms: dict[tuple[int, int], np.ndarray] = {}

        def perm(kind: int, cycle: int, n: int) -> np.ndarray:
            if (kind, cycle) not in perms:
                if len(perms) > 4:
                    perms.clear()
                perms[(kind, cycle)] = np.random.default_rng([self.seed, kind, cycle]).permutation(
                    n
                )
            return perms[(kind, cycle)]

        for step in range(self.start_step, self.total_steps):
            epoch, in_epoch = divmod(step, self.steps_per_epoch)
            for j in range(B):
                slot = in_epoch * G + self.rank * B + j
                position = step * G + self.rank * B + j
                index = int(perm(1, epoch, self.n_train)[slot % self.n_train])
                target = -1
                if self.n_target and j < K:
                    cycle, k = divmod((step * self.world + self.rank) * K + j, self.n_target)
                    target = int(perm(2, cycle, self.n_target)[k])
                yield index, target, self.seed, position


def collate(items: list[dict]) -> dict:
    """Stack samples into batches of tensors (per-point arrays stay lists)."""
    out = {}
    for side in items[0]:
        samples = [item[side] for item in items if side in item]  # fewer target than source
        batch = {}
        for name in samples[0]:
            if name.startswith("point_"):
                batch[name] = [torch.from_numpy(s[name]) for s in samples]
            elif name == "index":
                batch[name] = torch.tensor([s[name] for s in samples])
            else:
                batch[name] = torch.from_numpy(np.stack([s[name] for s in samples]))
        out[side] = batch
    return out


def train_loader(
    train: ShardSet,
    target: ShardSet | None,
    cfg: TrainConfig,
    steps_per_epoch: int,
    total_steps: int,
    start_step: int = 0,
    rank: int = 0,
    world: int = 1,
    pin_memory: bool = False,
) -> torch.utils.data.DataLoader:
    """The loader of a whole run: batches of ``{"source": batch, "target": batch?}``.

    Each side is a dict of tensors: image (B, 5, h, w) float32, xyz (B, 3, h, w), mask (B, h, w)
    bool, semantic and instance (B, h, w) int64, center (B, 1, h, w), offset (B, 3 or 2, h, w),
    index (B,).
    """
    sampler = RunSampler(
        len(train),
        len(target) if target is not None else 0,
        cfg.seed,
        cfg.batch_size,
        steps_per_epoch,
        total_steps,
        start_step,
        rank,
        world,
        cfg.target_batch_size,
    )
    return _loader(
        PairedDataset(train, target), sampler, cfg.batch_size, cfg.workers, pin_memory=pin_memory
    )


def eval_loader(
    shards: ShardSet, batch_size: int, workers: int, persistent: bool = False
) -> torch.utils.data.DataLoader:
    """Every scan of a ShardSet in order, full width, no augmentation (``batch["source"]``).

    ``persistent``: the worker processes outlive each pass, so a run that evaluates every
    epoch with one loader does not start new workers each time.
    """
    keys = [(i, -1, None, None) for i in range(len(shards))]
    return _loader(PairedDataset(shards), keys, batch_size, workers, persistent=persistent)


def calibration_loader(
    shards: ShardSet, batch_size: int, workers: int, seed: int
) -> torch.utils.data.DataLoader:
    """Every scan of a ShardSet as training augments it, for batch-norm recalibration.

    Each scan is read ``ceil(width / crop_width)`` times (so the crops hold about as many
    pixels as the whole scans), each view cropped and flipped as the training loader does (the
    ShardSet's ``crop_width`` and ``flip``), from draws fixed by ``seed``. Statistics taken
    this way are those of the population the network was trained on: a crop that does not wrap
    around holds the columns near the image's ends (behind the sensor) less often than the
    middle ones, so whole scans weight the view behind the car more than training did, and
    recalibrating on them moved PQ by 0.8-1.3 points on the very scans the model was trained
    on (crops: 0.7 at most, over the benchmark's six first-seed models).
    """
    W = shards.width
    views = -(-W // shards.crop_width) if 0 < shards.crop_width < W else 1
    n = len(shards)
    keys = [(i, -1, seed, v * n + i) for v in range(views) for i in range(n)]
    return _loader(PairedDataset(shards), keys, batch_size, workers)


def _loader(
    dataset, sampler, batch_size: int, workers: int, pin_memory=False, persistent=False
) -> torch.utils.data.DataLoader:
    return torch.utils.data.DataLoader(
        dataset,
        batch_size=batch_size,
        sampler=sampler,
        num_workers=workers,
        collate_fn=collate,
        drop_last=False,
        # A private generator: creating the iterator must not advance the global torch RNG
        # (the adapter samples from it), or a resumed run would diverge.
        generator=torch.Generator(),
        pin_memory=pin_memory,
        persistent_workers=persistent and workers > 0,
        prefetch_factor=4 if workers else None,
    )
