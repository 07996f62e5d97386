"""Shard stores (DESIGN.md section 5): the range images the trainer reads.

Three roles, each per split, each optionally also without pose correction (the ablation):

- ``virtual``: source scans rendered as the target sensor (raycast + intensity stages), in the
  source's corrected frame (level, ``pose.corrected_height_m`` above the road);
- ``target``: real target scans projected with the target sensor, in their corrected frame;
  labels are kept for evaluation only (``labels_for_evaluation_only``) and every original point
  keeps its pixel (``with_points``), so evaluation runs on all points;
- ``source``: source scans at their own resolution (the no-adaptation baseline).

Pose correction changes the coordinates, not the pixel grid: a real scan's pixels come from its
own sensor geometry (ring, or nearest beam in its own frame), and the range/x/y/z channels hold
the corrected coordinates. A virtual scan's pixels are its rays.

Layout: ``shards/<src>-to-<tgt>/virtual-<split>[-nopose].zarr`` and
``shards/<dataset>/{target,source}-<split>[-nopose].zarr``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zarr

from adaptlps.preprocess import kernels
from adaptlps.preprocess.cache import StageOutput, StageSpec, cached_stage
from adaptlps.preprocess.config import DatasetConfig, StageConfigs
from adaptlps.preprocess.stages.graph import SPLIT, Stage
from adaptlps.preprocess.stages.intensity import STAGE as INTENSITY_STAGE
from adaptlps.preprocess.stages.intensity import intensity_of, intensity_spec
from adaptlps.preprocess.stages.job import Job
from adaptlps.preprocess.stages.parts import PartReader
from adaptlps.preprocess.stages.poses import STAGE as POSE_STAGE
from adaptlps.preprocess.stages.poses import pose_spec
from adaptlps.preprocess.stages.raycast import STAGE as RAYCAST_STAGE
from adaptlps.preprocess.stages.raycast import VirtualScan, raycast_spec, virtual_scan_of
from adaptlps.preprocess.stages.scans import iter_scans
from adaptlps.shared.geometry import row_norms
from adaptlps.shared.range_image import build_range_image
from adaptlps.shared.scan import Scan
from adaptlps.shared.sensors import SensorModel
from adaptlps.shared.store import CHANNELS, ShardWriter, open_store, shard_attrs

# 2: the channel names of range_image as a ``channel`` coordinate (the arrays are unchanged).
VERSION = 2
# One store per split and role. Its inputs, per sequence: a virtual store reads the raycast and
# intensity stages (rendered with the jobs' virtual sensor); a target or source store reads the
# scans and, pose-corrected, the pose stage (``shard_spec``).
STAGE = Stage(
    "shards",
    VERSION,
    upstream=(POSE_STAGE, RAYCAST_STAGE, INTENSITY_STAGE),
    granularity=SPLIT,
)


def virtual_image(
    vs: VirtualScan, intensity: np.ndarray, sensor: SensorModel, T_out_virtual: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The shard range image of a virtual scan.

    Args:
        vs: the ray-cast scan.
        intensity: (H, W) float32 regressed intensity.
        sensor: the virtual sensor.
        T_out_virtual: (4, 4) maps virtual-sensor points into the output frame.

    Returns:
        image (5, H, W) float32 (range, x, y, z in the output frame; intensity), mask (H, W),
        semantic (H, W) uint8, instance (H, W) uint32.
    """
    H, W = sensor.shape
    mask = vs.mask
    pts = vs.points(sensor)[mask]
    out = kernels.transform_f64(np.asarray(T_out_virtual, np.float64), pts).astype(np.float32)
    image = np.zeros((5, H, W), np.float32)
    image[0][mask] = row_norms(out)
    image[1:4, mask] = out.T
    image[4][mask] = intensity[mask]
    return image, mask, np.where(mask, vs.semantic, 0), np.where(mask, vs.instance, 0)


def scan_image(scan: Scan, sensor: SensorModel, T_out_sensor: np.ndarray):
    """The shard range image of a real scan and the pixel of every point.

    Args:
        scan: the scan (sensor frame).
        sensor: its sensor model (rows from the ring index when the scan has one).
        T_out_sensor: (4, 4) maps sensor-frame points into the output frame.

    Returns:
        image (5, H, W), mask, semantic (H, W) or zeros, instance (H, W) or zeros, and per point
        (row int16, col int16, range float32 in the output frame, semantic uint8, instance
        uint32); points outside the image or the range limits have row = col = -1.
    """
    row, col, rng = sensor.project(scan.points, scan.ring)
    out = kernels.transform_f64(np.asarray(T_out_sensor, np.float64), scan.points).astype(
        np.float32
    )
    ri = build_range_image(
        out,
        scan.intensity,
        row,
        col,
        rng,
        sensor.shape,
        scan.semantic,
        scan.instance,
        sensor.min_range_m,
        sensor.max_range_m,
    )
    out_range = row_norms(out).astype(np.float32)
    # The nearest point of each pixel is chosen by its measured range; the channel holds its
    # range in the output frame.
    ri.image[0][ri.mask] = out_range[ri.point_index[ri.mask]]
    H, W = sensor.shape
    sem = ri.semantic if ri.semantic is not None else np.zeros((H, W), np.uint8)
    inst = ri.instance if ri.instance is not None else np.zeros((H, W), np.uint32)
    n = len(scan)
    psem = scan.semantic if scan.semantic is not None else np.zeros(n, np.uint8)
    pinst = scan.instance if scan.instance is not None else np.zeros(n, np.uint32)
    return ri.image, ri.mask, sem, inst, (ri.row, ri.col, out_range, psem, pinst)


@dataclass(frozen=True)
class ShardJob:
    """One shard store to write.

    Attributes:
        role: "virtual", "target" or "source".
        split: the split name.
        dataset: the dataset whose scans the store holds (the source, for virtual stores).
        jobs: the sequence jobs of the split, in order (with ``target`` set for virtual).
        shards_dir: the shard root.
        pose_corrected: write corrected coordinates.
        source_dataset, target_dataset: names for the attrs ("" when not applicable).
        parameters: the pipeline parameters recorded in the attrs.
    """

    role: str
    split: str
    dataset: DatasetConfig
    jobs: tuple[Job, ...]
    shards_dir: Path
    pose_corrected: bool = True
    source_dataset: str = ""
    target_dataset: str = ""
    parameters: dict = field(default_factory=dict)

    @property
    def path(self) -> Path:
        """Where the store goes."""
        suffix = "" if self.pose_corrected else "-nopose"
        folder = (
            f"{self.source_dataset}-to-{self.target_dataset}"
            if self.role == "virtual"
            else self.dataset.name
        )
        return Path(self.shards_dir) / folder / f"{self.role}-{self.split}{suffix}.zarr"

    @property
    def sensor(self) -> SensorModel:
        """The sensor of the store's images."""
        if self.role == "virtual":
            return self.jobs[0].require_virtual_sensor().sensor
        return self.dataset.sensor

    @property
    def stages(self) -> StageConfigs:
        """The stage parameters."""
        return self.jobs[0].stages


def shard_spec(sj: ShardJob) -> StageSpec:
    """The cache spec of a shard store."""
    inputs = {}
    for job in sj.jobs:
        if sj.role == "virtual":
            inputs[job.sequence] = raycast_spec(job).key + ":" + intensity_spec(job).key
        else:
            inputs[job.sequence] = job.data_key + (
                ":" + pose_spec(job).key if sj.pose_corrected else ""
            )
    return StageSpec(
        sj.path,
        f"{STAGE.name}/{sj.role}",
        STAGE.version,
        {
            "role": sj.role,
            "split": sj.split,
            "pose_corrected": sj.pose_corrected,
            "sensor": sj.sensor.to_dict(),
            "scans_per_chunk": sj.stages.shards.scans_per_chunk,
            "canonical_height_m": sj.stages.pose.corrected_height_m,
        },
        inputs,
    )


def run_shards(sj: ShardJob) -> StageOutput:
    """Write (or reuse) one shard store."""
    spec = shard_spec(sj)
    sensor = sj.sensor
    attrs = shard_attrs(
        role=sj.role,
        split=sj.split,
        sensor=sensor.to_dict(),
        dataset=sj.dataset.name,
        source_dataset=sj.source_dataset,
        target_dataset=sj.target_dataset,
        label_space=sj.dataset.label_space,
        pose_corrected=sj.pose_corrected,
        sequences=[j.sequence for j in sj.jobs],
        parameters={**sj.parameters, "canonical_height_m": sj.stages.pose.corrected_height_m},
    )
    if spec.is_current():
        return cached_stage(spec, lambda g: None, attrs)

    def compute(group: zarr.Group):
        H, W = sensor.shape
        n_total = sum(j.n_scans for j in sj.jobs)
        writer = ShardWriter(
            group, n_total, H, W, sj.stages.shards.scans_per_chunk, with_points=sj.role == "target"
        )
        i = 0
        for s, job in enumerate(sj.jobs):
            for image, mask, sem, inst, frame, points in _images(sj, job):
                writer.write(i, image, mask, sem, inst, frame, s, points)
                i += 1
        writer.close()
        write_channel_coordinate(group)
        return {"n_scans": n_total, "n_sequences": len(sj.jobs)}

    return cached_stage(spec, compute, attrs)


def write_channel_coordinate(group: zarr.Group) -> None:
    """The names of ``range_image``'s channels as a ``channel`` coordinate array.

    xarray makes a 1-d array named after its dimension that dimension's coordinate, so
    ``ds.range_image.sel(channel="z")`` works in a notebook.
    """
    # zarr's variable-length "string" dtype: its fixed-length one (numpy's <U9) has no v3
    # specification yet, and zarr warns whenever it opens one.
    names = group.create_array(
        "channel", shape=(len(CHANNELS),), dtype=str, dimension_names=["channel"], fill_value=""
    )
    names[...] = np.array(CHANNELS, dtype=object)


def _images(sj: ShardJob, job: Job):
    if sj.role == "virtual":
        # Whole parts at a time: one zarr read per array per part, not per scan.
        ray_group = PartReader(open_store(raycast_spec(job).path))
        int_group = PartReader(open_store(intensity_spec(job).path))
        sensor = job.require_virtual_sensor().sensor
        for i in range(job.n_scans):
            vs, poses = virtual_scan_of(ray_group, i)
            image, mask, sem, inst = virtual_image(
                vs, intensity_of(int_group, i), sensor, poses["T_out_virtual"]
            )
            yield image, mask, sem, inst, poses["frame"], None
        return
    T_out = None
    if sj.pose_corrected:
        T_out = open_store(pose_spec(job).path)["T_corrected_sensor"][:]
    labels = sj.role == "source"
    # Real scans need no poses (correction is per scan): a target may come without pose files.
    reader = job.reader(require_poses=labels)
    for i, scan in iter_scans(
        reader, 0, job.n_scans, job.dataset.name, job.sequence, labels=labels
    ):
        T = T_out[i] if T_out is not None else np.eye(4)
        image, mask, sem, inst, points = scan_image(scan, job.dataset.sensor, T)
        yield image, mask, sem, inst, scan.frame, points if sj.role == "target" else None
