"""Dataset readers: one module per format behind one interface (DESIGN.md section 3).

Usage::

    from adaptlps.preprocess.datasets import list_sequences, open_reader

    for seq in list_sequences("semantickitti", root, split="valid"):
        reader = open_reader("semantickitti", root, seq, require_poses=True)
        for scan in reader:  # lazily, in order; reader[i] reads one scan
            ...

Options every reader takes: ``label_space`` ("challenge16", the common space, or "sem13"),
``require_poses`` (refuse sources without poses instead of reading them with identity poses and
a warning), ``labels`` (False skips the label files) and ``rings`` (False may leave each scan's
ring None where recovering it costs). Format-specific ones: nuScenes ``version``, ``sweeps``;
PandaSet ``lidar``, ``optical_centre_m``. Registering a reader is one line in ``READERS``.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import ClassVar, Protocol

from adaptlps.preprocess.datasets import nuscenes, pandaset, semantickitti
from adaptlps.preprocess.datasets.nuscenes import NuScenesReader
from adaptlps.preprocess.datasets.pandaset import PandaSetReader
from adaptlps.preprocess.datasets.semantickitti import SemanticKittiReader
from adaptlps.shared.errors import ConfigError, DataError
from adaptlps.shared.labels import LABEL_SPACES
from adaptlps.shared.scan import Scan


class Reader(Protocol):
    """The contract of a dataset reader.

    ``Reader(root, sequence, **options)`` opens one sequence; ``len(reader)`` is its number of
    scans, ``reader[i]`` reads scan ``i`` from disk (a Scan in the common sensor frame, x forward,
    y left, z up, with ``T_world_sensor``, intensity in [0, 1] and labels in the label space),
    and iterating yields the scans in order.

    Every reader takes the options named in this module's docstring; ``rings`` True gives each
    scan its ``ring`` where the format records it or allows recovering it.

    Attributes:
        sensor: name of the sensor preset of the dataset (adaptlps.shared.sensors.PRESETS).
        root: the dataset root.
        sequence: the sequence name.
        has_poses: False when the sequence is read with identity poses (no pose files).
        planar_poses: the format's poses are 2-D (x, y, yaw; nuScenes' ego_pose): they lack
            the sensor's height, roll and pitch changes, which the pose stage then recovers
            from each scan's road plane (``[pose] refine_planar_poses``).
    """

    sensor: ClassVar[str]
    planar_poses: ClassVar[bool]
    root: Path
    sequence: str
    has_poses: bool

    def __init__(self, root: Path | str, sequence: str, **options) -> None: ...

    def __len__(self) -> int: ...

    def __getitem__(self, index: int) -> Scan: ...

    def __iter__(self) -> Iterator[Scan]: ...

    def input_files(self) -> list[Path]:
        """The files the sequence is read from (labels included): its cache key covers them."""
        ...

    @classmethod
    def sequences(cls, root: Path | str, split: str | list[str] = "all") -> list[str]:
        """The sequence names of a split that exist under ``root``."""
        ...


READERS: dict[str, type[Reader]] = {
    "semantickitti": SemanticKittiReader,
    "nuscenes": NuScenesReader,
    "pandaset": PandaSetReader,
}


DEFAULT_SPLITS: dict[str, dict[str, str]] = {
    "semantickitti": {"train": "train", "val": "valid"},  # official: 00-07, 09-10 / 08
    "pandaset": {"train": "train", "val": "val"},  # labelled sequences, the last 20% validate
    "nuscenes": {"train": "train", "val": "val"},  # the devkit's splits
}
"""The splits of a dataset entry that names none: the reader's official ones."""

LABEL_CHECKS: dict[str, Callable[[Path, str], bool]] = {
    "semantickitti": semantickitti.sequence_has_labels,
    "nuscenes": nuscenes.sequence_has_labels,
    "pandaset": pandaset.sequence_has_labels,
}
"""``check(root, sequence)``: every scan of the sequence has labels (nuScenes: every keyframe
of the scene has its lidarseg file)."""

UNLABELLED_SPLIT = "test"
"""The one split name that may hold sequences without labels."""


def reader_class(format: str) -> type[Reader]:
    """The reader class registered for a format name."""
    try:
        return READERS[format]
    except KeyError:
        raise ConfigError(f"unknown dataset format {format!r}; known: {sorted(READERS)}") from None


def open_reader(format: str, root: Path | str, sequence: str, **options) -> Reader:
    """Open one sequence of a dataset.

    Args:
        format: a key of ``READERS`` ("semantickitti", "nuscenes", "pandaset").
        root: the dataset root folder.
        sequence: the sequence name (KITTI "08", nuScenes "scene-0061", PandaSet "002").
        **options: reader options (see the module docstring).

    Raises:
        ConfigError: an unknown format or option.
        DataError: missing or malformed files.
    """
    cls = reader_class(format)
    space = options.get("label_space", "challenge16")
    if space not in LABEL_SPACES:
        raise ConfigError(f"unknown label space {space!r}; known: {sorted(LABEL_SPACES)}")
    try:
        return cls(Path(root), str(sequence), **options)
    except TypeError as e:
        if "unexpected keyword argument" in str(e):
            raise ConfigError(f"{format} reader: {e}") from None
        raise


def list_sequences(format: str, root: Path | str, split: str | list[str] = "all") -> list[str]:
    """The sequences of a split of a dataset that exist under ``root``.

    Args:
        format: a key of ``READERS``.
        root: the dataset root folder.
        split: "all", a list of names, or a split of the dataset (KITTI "train"/"valid"/"test",
            PandaSet "train"/"val", nuScenes the devkit's splits, which need nuscenes-devkit).
    """
    return reader_class(format).sequences(Path(root), split)


def resolve_splits(
    format: str, root: Path | str, splits: dict[str, tuple[str, ...] | str], name: str = ""
) -> dict[str, list[str]]:
    """The sequences of each split of a dataset entry.

    A split is a list of sequence names (all must exist), "all", "last" (the last sequence in
    sorted order, when there are at least two), "rest" (every sequence no other split takes) or
    a split name of the reader ("train", "valid", ...); no splits at all means the reader's
    official ones (``DEFAULT_SPLITS``). Sequences without labels (``LABEL_CHECKS``: KITTI
    11-21, PandaSet sequences without semseg, nuScenes scenes without lidarseg) are never in a
    labelled split: "all", "last" and "rest" pass them over, and a list or reader split that
    selects one is an error. Only a split named "test" may hold them (and takes them all). Empty
    splits are left out.

    Args:
        format: a key of ``READERS``.
        root: the dataset root folder.
        splits: split name -> a tuple of names or a string (``DatasetConfig.splits``).
        name: the dataset entry's name, for errors.

    Returns:
        split name -> sequence names, in the order of ``splits``.

    Raises:
        DataError: a missing sequence, a labelled split selecting a sequence without labels, or
            no sequence in any split.
        ConfigError: an unknown reader split, or a sequence in two splits.
    """
    where = f"dataset {name!r}" if name else f"{format} dataset"
    splits = dict(splits) or dict(DEFAULT_SPLITS[format])

    def listing(value):
        try:
            return list_sequences(format, root, value)
        except DataError as e:
            raise DataError(where, str(e)) from None

    present = sorted(listing("all"))
    check = LABEL_CHECKS.get(format)
    unlabelled = {s for s in present if check is not None and not check(Path(root), s)}
    candidates = {
        split: present if split == UNLABELLED_SPLIT else [s for s in present if s not in unlabelled]
        for split in splits
    }
    out: dict[str, list[str]] = {}
    for split, value in splits.items():
        if isinstance(value, tuple | list):
            out[split] = listing(list(value))
        elif value == "all":
            out[split] = list(candidates[split])
        elif value == "last":
            out[split] = candidates[split][-1:] if len(candidates[split]) >= 2 else []
        elif value != "rest":
            out[split] = listing(value)
    taken = {s for names in out.values() for s in names}
    for split, value in splits.items():
        if value == "rest":
            out[split] = [s for s in candidates[split] if s not in taken]
    out = {split: out[split] for split in splits if out.get(split)}
    if not out:
        raise DataError(where, f"no sequences under {root} in splits {splits}")
    seen: dict[str, str] = {}
    for split, names in out.items():
        for s in names:
            if s in seen:
                raise ConfigError(
                    f"[datasets.{name}.split] sequence {s!r} is in both {seen[s]!r} and {split!r}"
                )
            seen[s] = split
            if s in unlabelled and split != UNLABELLED_SPLIT:
                raise DataError(
                    where,
                    f"split {split!r} selects sequence {s!r}, which has no labels (only a "
                    f"split named {UNLABELLED_SPLIT!r} may hold unlabelled sequences)",
                )
    return out


__all__ = [
    "DEFAULT_SPLITS",
    "LABEL_CHECKS",
    "READERS",
    "NuScenesReader",
    "PandaSetReader",
    "Reader",
    "SemanticKittiReader",
    "list_sequences",
    "open_reader",
    "reader_class",
    "resolve_splits",
]
