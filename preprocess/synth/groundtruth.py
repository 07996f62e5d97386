"""The ground-truth store: the true scan of other sensors at every frame of a generated dataset.

For every frame and every ground-truth sensor, the world is scanned once more from the same ego
pose, with the sensor at its own mounting height and tilt, one ray per pixel of its range image
(``SensorModel.ray_directions``: H x W, row 0 = top beam, columns as in
``adaptlps.shared.sensors``). Two versions are kept: **ideal** (every ray that hits a surface
within the range limits, exact range, noiseless intensity) and **recorded** (range noise and
every ray drop of the sensor's simulation, as the real sensor would record it).

Layout (zarr v3 group ``groundtruth.zarr`` beside the dataset, named dimensions)::

    sequence        int32   [scan]              index into attrs["sequences"]
    frame           int32   [scan]              frame index inside its sequence
    time_s          float64 [scan]              since the sequence start
    T_world_ego     float64 [scan, 4, 4]        ego pose (origin on the road, x forward, level)
    T_world_source  float64 [scan, 4, 4]        the dataset's own sensor (on the tilting body)
    T_dataset_world float64 [sequence, 4, 4]    world -> the frame of the dataset's poses
    <sensor>/T_world_sensor            float64 [scan, 4, 4]
    <sensor>/{ideal,recorded}/range    float32 [scan, row, col]   m, 0 = no return
    <sensor>/{ideal,recorded}/intensity float32 [scan, row, col]  normalised [0, 1]
    <sensor>/{ideal,recorded}/mask     bool    [scan, row, col]
    <sensor>/{ideal,recorded}/semantic uint8   [scan, row, col]   CHALLENGE16
    <sensor>/{ideal,recorded}/instance uint32  [scan, row, col]   0 = none / stuff
    <sensor>/{ideal,recorded}/moving   bool    [scan, row, col]

The conventions are spelled out in ``attrs["conventions"]`` (see ``CONVENTIONS``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import zarr

from adaptlps.preprocess.synth.lidar import LidarSpec, SimScan
from adaptlps.shared.geometry import inverse
from adaptlps.shared.store import create_array

GT_SCHEMA = "adaptlps.synth.groundtruth/1"
FLUSH_SCANS = 16  # scans buffered per zarr write (chunks are one scan; writes run in parallel)

CONVENTIONS = {
    "world": "the synthetic world frame: x, y on the ground, z up; the road surface is z = 0",
    "sensor_frame": "every sensor frame is adaptlps' common frame: x forward, y left, z up "
    "(nuScenes / PandaSet files store x right, y forward; their readers rotate into it)",
    "T_a_b": "maps b-frame points into frame a (4x4, float64)",
    "T_world_ego": "ego frame: origin on the road surface below the sensors, x forward, z up, "
    "level (the roads are flat): the road-following frame the ground-truth sensors sit on",
    "T_world_sensor": "T_world_ego @ T_ego_sensor, with T_ego_sensor = "
    "SensorModel.T_level_sensor() = translation (0, 0, mounting_height_m) @ Ry(pitch_deg) "
    "Rx(roll_deg); all sensors sit straight above the ego origin (no lever arm), so two "
    "sensors of a frame differ only in height and tilt; stored per sensor and scan",
    "T_world_source": "the recording sensor rides on the ego's sprung body: T_world_ego @ "
    "Ry(pitch) Rx(roll) @ T_ego_source, the body's pitch and roll from its accelerations and "
    "the road's unevenness (adaptlps.preprocess.synth.trajectory.body_motion)",
    "T_source_sensor": "the nominal pose of a ground-truth sensor in the dataset's own sensor "
    "frame (inverse(T_ego_source) @ T_ego_sensor, both on a level body), in each sensor's attrs",
    "T_dataset_world": "maps world points into the frame of the poses a reader returns for "
    "this dataset: SemanticKITTI = the first scan's velodyne frame of the sequence (poses.txt "
    "is relative to scan 0); nuScenes = the global frame of ego_pose = world; PandaSet = world. "
    "So reader pose = T_dataset_world @ T_world_source, except for nuScenes, whose ego_pose is "
    "2-D (x, y, yaw; z = 0) as the real one: its reader pose is T_dataset_world @ T_world_ego "
    "@ T_ego_source, without the body's pitch and roll",
    "range": "metres along the pixel's ray, 0 where mask is false; the point of a pixel in its "
    "sensor's frame is range * SensorModel.ray_directions()[row, col] (exact: one ray per "
    "pixel), so x, y, z are not stored",
    "intensity": "the sensor's own intensity model (adaptlps.preprocess.synth.lidar), "
    "normalised to [0, 1] (raw / intensity_scale), quantised as the sensor quantises",
    "pixels": "row r = the sensor's elevations_deg[r] (row 0 = top beam); column c centred on "
    "azimuth pi (1 - 2 (c + 0.5) / W) (adaptlps.shared.sensors); one ray per pixel",
    "ideal": "every ray hitting a surface within [min_range_m, max_range_m] returns, exact "
    "range, noiseless intensity",
    "recorded": "range noise, vegetation penetration and every ray drop (random, grazing "
    "incidence, weak return) of the sensor's simulation (adaptlps.preprocess.synth.lidar)",
    "labels": "semantic in CHALLENGE16 (0 = ignore / no return); instance = the world's "
    "object id on thing classes (the same ids as the dataset's instance labels), 0 on stuff",
    "ego_motion": "ignored within a sweep: all rays of a scan leave from the frame's pose",
}


class GroundTruthWriter:
    """Fills a ground-truth group frame by frame.

    Args:
        group: an empty zarr group (usually the one ``atomic_store`` yields).
        specs: the ground-truth sensors' simulation parameters, by store name.
        n_scans: total frames over all sequences.
        n_sequences: number of sequences.
    """

    def __init__(
        self, group: zarr.Group, specs: dict[str, LidarSpec], n_scans: int, n_sequences: int
    ):
        self.group = group
        self.specs = specs
        c = max(n_scans, 1)
        self.sequence = create_array(group, "sequence", (n_scans,), np.int32, ("scan",), (c,))
        self.frame = create_array(group, "frame", (n_scans,), np.int32, ("scan",), (c,))
        self.time_s = create_array(group, "time_s", (n_scans,), np.float64, ("scan",), (c,))
        pose_dims = ("scan", "pose_row", "pose_col")
        self.T_world_ego = create_array(
            group, "T_world_ego", (n_scans, 4, 4), np.float64, pose_dims, (c, 4, 4)
        )
        self.T_world_source = create_array(
            group, "T_world_source", (n_scans, 4, 4), np.float64, pose_dims, (c, 4, 4)
        )
        self.T_dataset_world = create_array(
            group,
            "T_dataset_world",
            (n_sequences, 4, 4),
            np.float64,
            ("sequence", "pose_row", "pose_col"),
            (max(n_sequences, 1), 4, 4),
        )
        self.arrays: dict[str, dict] = {}
        for name, spec in specs.items():
            g = group.create_group(name)
            H, W = spec.sensor.shape
            d3 = ("scan", "row", "col")
            a = {
                "T_world_sensor": create_array(
                    g, "T_world_sensor", (n_scans, 4, 4), np.float64, pose_dims, (c, 4, 4)
                )
            }
            for kind in ("ideal", "recorded"):
                k = g.create_group(kind)
                shape, chunk = (n_scans, H, W), (1, H, W)
                a[kind] = {
                    "range": create_array(k, "range", shape, np.float32, d3, chunk),
                    "intensity": create_array(k, "intensity", shape, np.float32, d3, chunk),
                    "mask": create_array(k, "mask", shape, bool, d3, chunk, False),
                    "semantic": create_array(k, "semantic", shape, np.uint8, d3, chunk),
                    "instance": create_array(k, "instance", shape, np.uint32, d3, chunk),
                    "moving": create_array(k, "moving", shape, bool, d3, chunk, False),
                }
            self.arrays[name] = a
        self._poses: dict[str, np.ndarray] = {}
        self.n_scans, self.n_sequences = n_scans, n_sequences
        self._meta: list[tuple] = []
        self._buffer: dict[str, list] = {}
        self._dataset_world: dict[int, np.ndarray] = {}
        self._next = 0
        self._flushed = 0

    def write_frame(
        self,
        i: int,
        sequence: int,
        frame: int,
        time_s: float,
        T_world_ego: np.ndarray,
        T_world_source: np.ndarray,
        scans: dict[str, tuple[tuple[SimScan, tuple], tuple[SimScan, tuple]]],
        T_ego_source: np.ndarray | None = None,
    ) -> None:
        """Add scan ``i`` (scans must come in order).

        ``scans`` holds per sensor (ideal, recorded), each as (SimScan, labels), labels =
        (semantic (H, W) uint8, instance (H, W) uint32, moving (H, W) bool). Frames are buffered
        and written in blocks of ``FLUSH_SCANS``. ``T_ego_source`` is the source's nominal
        mounting (default: its pose relative to T_world_ego at this frame).
        """
        if i != self._next:
            raise ValueError(
                f"ground-truth scans must be written in order (got {i}, expected {self._next})"
            )
        self._next += 1
        self._meta.append((sequence, frame, time_s, T_world_ego, T_world_source))
        if T_ego_source is None:
            T_ego_source = inverse(T_world_ego) @ T_world_source
        # World -> the source's nominal frame (on the level ego).
        T_source_world = inverse(T_world_ego @ T_ego_source)
        for name, pair in scans.items():
            T = pair[0][0].T_world_sensor
            self._poses.setdefault(name, T_source_world @ T)
            entry = [T]
            for scan, (sem, inst, mov) in pair:
                entry.append((scan.range_m, scan.intensity, scan.valid, sem, inst, mov))
            self._buffer.setdefault(name, []).append(entry)
        if self._next - self._flushed >= FLUSH_SCANS:
            self.flush()

    def flush(self) -> None:
        """Write the buffered scans (one zarr write per array)."""
        lo, hi = self._flushed, self._next
        if hi == lo:
            return
        for name, entries in self._buffer.items():
            a = self.arrays[name]
            a["T_world_sensor"][lo:hi] = np.stack([e[0] for e in entries])
            for k, kind in enumerate(("ideal", "recorded")):
                parts = [e[1 + k] for e in entries]
                for j, key in enumerate(
                    ("range", "intensity", "mask", "semantic", "instance", "moving")
                ):
                    a[kind][key][lo:hi] = np.stack([p[j] for p in parts])
        self._buffer = {}
        self._flushed = hi

    def write_dataset_world(self, sequence: int, T: np.ndarray) -> None:
        """T_dataset_world of one sequence."""
        self._dataset_world[sequence] = np.asarray(T, np.float64)

    def close(self) -> None:
        """Flush the last scans and write the per-scan tables."""
        self.flush()
        if self._next != self.n_scans:
            raise RuntimeError(f"ground truth closed after {self._next} of {self.n_scans} scans")
        if self._meta:
            seq, frame, t, ego, src = zip(*self._meta, strict=True)
            self.sequence[...] = np.asarray(seq, np.int32)
            self.frame[...] = np.asarray(frame, np.int32)
            self.time_s[...] = np.asarray(t, np.float64)
            self.T_world_ego[...] = np.stack(ego)
            self.T_world_source[...] = np.stack(src)
        if self._dataset_world:
            self.T_dataset_world[...] = np.stack(
                [self._dataset_world.get(k, np.eye(4)) for k in range(self.n_sequences)]
            )

    def sensor_attrs(self) -> dict:
        """Per-sensor attrs (the SensorModel, simulation parameters, mounting poses)."""
        out = {}
        for name, spec in self.specs.items():
            attrs = {
                "sensor": spec.sensor.to_dict(),
                "simulation": spec.to_dict(),
                "T_ego_sensor": spec.sensor.T_level_sensor().tolist(),
            }
            if name in self._poses:
                attrs["T_source_sensor"] = np.round(self._poses[name], 12).tolist()
            self.group[name].attrs.update(attrs)
            out[name] = attrs
        return out


def open_groundtruth(path: str | Path) -> zarr.Group:
    """Open a finished ground-truth store read-only (plain zarr; no adaptlps needed to read it)."""
    from adaptlps.shared.store import open_store

    return open_store(path)
