"""What a stage task is given: the ``Job`` of one (dataset, sequence) and the ``VirtualSensor``.

A ``Job`` names everything a stage wrapper needs (it is small and picklable, so it travels to
process-pool and Dask workers): the dataset entry, the sequence, the stage parameters, the cache
folder, the scans per part, the sequence's fingerprint and scan count (computed once by the
runner) and, for the virtual-scan stages, the virtual sensor they render with.

A *part* is the scan range ``[start, stop)`` a per-part stage computes in one task
(``Job.parts()``, ``[run] part_scans`` scans each); it is cached on its own, so a killed run
resumes part by part.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from adaptlps.preprocess.cache import stage_key
from adaptlps.preprocess.config import DatasetConfig, StageConfigs
from adaptlps.preprocess.stages.scans import open_sequence, where
from adaptlps.shared.errors import AdaptLPSError
from adaptlps.shared.sensors import SensorModel

# The sequence readers this process opened (``Job.reader``), least recently used first.
_READERS: OrderedDict = OrderedDict()
_KEEP_READERS = 8


@dataclass(frozen=True)
class VirtualSensor:
    """The target sensor that virtual scans are rendered with, and where it sits.

    Attributes:
        dataset: the target dataset's name (used in stage names: ``raycast@<dataset>``).
        sensor: the target sensor; its mounting_height_m, roll_deg, pitch_deg are the ones the
            virtual sensor is mounted with (estimated from the target dataset by default).
        pose_corrected: True: the virtual sensor is placed relative to the source's corrected
            (level, canonical-height) frame; False: it sits exactly at the source sensor's pose.
        canonical_height_m: height of the corrected frame above the road (the pose stage's).
        return_keep: the target's return model, keep probability per (row, column bin), rounded
            (``stages.returns``); None: virtual scans stay ideal. It travels with the sensor
            (a few kB) so that it reaches every worker and enters the raycast key.
    """

    dataset: str
    sensor: SensorModel
    pose_corrected: bool = True
    canonical_height_m: float = 1.75
    return_keep: tuple[tuple[float, ...], ...] | None = None

    @classmethod
    def mounted(
        cls,
        dataset: DatasetConfig,
        mounting: dict | None,
        stages: StageConfigs,
        pose_corrected: bool,
        return_keep=None,
    ) -> VirtualSensor:
        """The virtual sensor of a target dataset: its sensor, mounted as ``[raycast]`` says.

        Args:
            dataset: the target dataset.
            mounting: its mounting estimate (``poses.mounting_estimate``), or None.
            stages: the stage parameters (raycast.target_height_m / target_tilt).
            pose_corrected: the virtual-scan variant.
            return_keep: (H, B) keep probability of the target's return model, or None.
        """
        cfg = stages.raycast
        changes = {}
        if cfg.target_height_m == "estimated":
            changes["mounting_height_m"] = round(float(mounting["height_m"]), 4)
        elif not isinstance(cfg.target_height_m, str):
            changes["mounting_height_m"] = float(cfg.target_height_m)
        if cfg.target_tilt == "estimated":
            changes["roll_deg"] = round(float(mounting["roll_deg"]), 4)
            changes["pitch_deg"] = round(float(mounting["pitch_deg"]), 4)
        elif cfg.target_tilt == "level":
            changes["roll_deg"] = changes["pitch_deg"] = 0.0
        keep = None
        if return_keep is not None:
            # Rounded: the table enters the raycast key, which must not move with float noise.
            keep = tuple(tuple(round(float(v), 4) for v in row) for row in np.asarray(return_keep))
        return cls(
            dataset.name,
            dataset.sensor.with_(**changes),
            pose_corrected,
            stages.pose.corrected_height_m,
            keep,
        )

    @property
    def suffix(self) -> str:
        """Stage-name suffix: ``@nuscenes`` or ``@nuscenes-nopose``."""
        return f"@{self.dataset}" + ("" if self.pose_corrected else "-nopose")

    def T_corrected_virtual(self) -> np.ndarray:
        """(4, 4) pose of the virtual sensor in the source's corrected frame (pose-corrected).

        The corrected frame has the road at z = -canonical_height_m; the virtual sensor sits
        its mounting height above the road with its mounting tilt.
        """
        T = self.sensor.T_level_sensor()
        T[2, 3] -= self.canonical_height_m
        return T

    def parameters(self) -> dict:
        """The sensor's part of a stage's parameters (all of it changes the virtual scans)."""
        return {
            "dataset": self.dataset,
            "sensor": self.sensor.to_dict(),
            "pose_corrected": self.pose_corrected,
            "canonical_height_m": self.canonical_height_m,
            "return_keep": self.return_keep,
        }


@dataclass(frozen=True)
class Job:
    """One sequence of one dataset, as the stage wrappers see it.

    Attributes:
        dataset: the dataset entry.
        sequence: the sequence name.
        stages: the stage parameters.
        cache_dir: the cache root.
        part_scans: scans per part of the per-part stages.
        fingerprint: key of the sequence's input files (see ``fingerprint_files``).
        n_scans: the number of scans.
        virtual_sensor: for the virtual-scan stages, the sensor they render.
    """

    dataset: DatasetConfig
    sequence: str
    stages: StageConfigs
    cache_dir: Path
    part_scans: int
    fingerprint: str
    n_scans: int
    virtual_sensor: VirtualSensor | None = None

    def path(self, stage: str) -> Path:
        """``cache/<dataset>/<sequence>/<stage>.zarr``."""
        return Path(self.cache_dir) / self.dataset.name / self.sequence / f"{stage}.zarr"

    def where(self, frame: int | None = None) -> str:
        """``dataset/sequence[/frame N]`` for error messages."""
        return where(self.dataset.name, self.sequence, frame)

    def parts(self) -> list[tuple[int, int]]:
        """The [start, stop) scan ranges of the per-part stages."""
        c = self.part_scans
        return [(s, min(s + c, self.n_scans)) for s in range(0, self.n_scans, c)]

    @property
    def data_key(self) -> str:
        """The key of what the reader yields: the files' fingerprint and how they are read.

        Reader options (nuScenes ``sweeps`` and ``version``, PandaSet ``lidar``, ...), the format
        and the label space change the scans as much as the files do; every stage's ``data``
        input is this key, not the bare fingerprint.
        """
        return stage_key(
            "data",
            1,
            {
                "format": self.dataset.format,
                "label_space": self.dataset.label_space,
                "options": dict(self.dataset.options),
            },
            {"files": self.fingerprint},
        )

    def with_virtual_sensor(self, sensor: VirtualSensor) -> Job:
        """A copy for the virtual-scan stages rendered with ``sensor``."""
        return replace(self, virtual_sensor=sensor)

    def reader(self, labels: bool = True, require_poses: bool = True, rings: bool = True):
        """Open the sequence; errors name the dataset and sequence.

        Args:
            labels: read the label files.
            require_poses: refuse a sequence without pose files (the map needs poses; pose
                correction and target shards work scan by scan without them).
            rings: recover the scans' rings (``scans.open_sequence``); stages that do not read
                ``scan.ring`` pass False.
        """
        # Each task of a stage opens its sequence, and opening one parses its pose and time
        # files and lists its scans (tens of ms at 4,500 scans): a process keeps the readers it
        # opened, keyed by the files' fingerprint (changed files make a new reader).
        if not self.fingerprint:
            return self._open(labels, require_poses, rings)
        key = (str(self.dataset.root), self.sequence, self.data_key, labels, require_poses, rings)
        reader = _READERS.pop(key, None)
        if reader is None:
            reader = self._open(labels, require_poses, rings)
        _READERS[key] = reader
        while len(_READERS) > _KEEP_READERS:
            _READERS.popitem(last=False)
        return reader

    def _open(self, labels: bool, require_poses: bool, rings: bool):
        return open_sequence(
            self.dataset, self.sequence, labels=labels, require_poses=require_poses, rings=rings
        )

    def require_virtual_sensor(self) -> VirtualSensor:
        """The virtual sensor; a clear error when a virtual-scan stage runs without one."""
        if self.virtual_sensor is None:
            raise AdaptLPSError(f"{self.where()}: this stage needs a virtual sensor")
        return self.virtual_sensor
