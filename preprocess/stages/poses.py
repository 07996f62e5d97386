"""Pose correction (paper section III-A.1): level every scan and put it 1.75 m above the road.

Per scan, RANSAC fits the road plane to points below the sensor with the normal within
``max_normal_angle_deg`` of +Z (``adaptlps.shared.estimation.fit_road_plane``). The correction
``T_corrected_sensor`` rotates the sensor parallel to the plane and shifts it so the plane lies
``corrected_height_m`` below it. Scans without a plausible plane (too few inliers, an implausible
height, or a height far from the sequence's median: a sidewalk, a car roof) take the sequence's
median plane instead; how many did is stored in the stage's attributes.

The stage's statistics (median height and road normal) are also the *estimated mounting* of a
dataset's sensor, used to mount the virtual target sensor (see ``mounting_estimate``).

Formats whose poses are 2-D (nuScenes: ego_pose has z = 0 and no roll or pitch) get their
height, roll and pitch from the same road planes (``refine_planar_poses``): the stage's
``T_world_sensor``, which the map and the ray casting use, is then the refined pose, and the
reader's own is kept as ``T_world_sensor_reader``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import zarr

from adaptlps.preprocess.cache import StageOutput, StageSpec, cached_stage, remove_parts
from adaptlps.preprocess.config import PoseConfig
from adaptlps.preprocess.datasets import reader_class
from adaptlps.preprocess.stages.graph import PART, Stage
from adaptlps.preprocess.stages.job import Job
from adaptlps.preprocess.stages.parts import parts_dir, run_part
from adaptlps.preprocess.stages.scans import iter_scans
from adaptlps.shared.errors import DataError
from adaptlps.shared.estimation import RoadPlane, fit_road_plane, road_candidates
from adaptlps.shared.store import write_array

VERSION = 4
REFINE_POINTS = 20000


def estimate_road_plane(points: np.ndarray, cfg: PoseConfig, frame: int = 0) -> RoadPlane:
    """The RANSAC road plane of one scan, refined with a tighter inlier band.

    Args:
        points: (N, 3) float32, metres, sensor frame.
        cfg: the pose parameters.
        frame: the scan's frame index (seeds RANSAC, so results do not depend on the parts).
    """
    cand = road_candidates(points, cfg.below_m, cfg.max_radius_m)  # RANSAC's and the refit's
    plane = fit_road_plane(
        points,
        max_normal_angle_deg=cfg.max_normal_angle_deg,
        distance_threshold_m=cfg.distance_threshold_m,
        iterations=cfg.iterations,
        max_points=cfg.max_points,
        below_m=cfg.below_m,
        max_radius_m=cfg.max_radius_m,
        min_inliers=cfg.min_inliers,
        seed=cfg.seed + int(frame),
        below_weight=cfg.below_weight,
        candidates=cand,
    )
    if not plane.ok or cfg.refine_threshold_m >= cfg.distance_threshold_m:
        return plane
    # RANSAC's inlier band (10 cm) takes in curb and sidewalk edges, which tilt the least-squares
    # plane by a few tenths of a degree: enough to put a virtual beam 15 cm off at 30 m. Refit
    # on the points within a tighter band around it, twice.
    if len(cand) > REFINE_POINTS:
        # A seeded subsample: the refit needs thousands of points, not a hundred thousand.
        rng = np.random.default_rng(cfg.seed + int(frame))
        cand = cand[np.sort(rng.choice(len(cand), REFINE_POINTS, replace=False))]
    normal, offset = plane.normal, plane.offset
    cos_max = math.cos(math.radians(cfg.max_normal_angle_deg))
    for _ in range(2):
        inl = cand[np.abs(cand @ normal + offset) < cfg.refine_threshold_m]
        if len(inl) < max(3, cfg.min_inliers):
            return plane
        centroid = inl.mean(axis=0)
        _, _, vt = np.linalg.svd(inl - centroid, full_matrices=False)
        n = vt[-1] * np.sign(vt[-1][2] + 1e-12)
        if n[2] < cos_max:
            return plane
        normal, offset = n, -float(n @ centroid)
    # Support: the candidates in RANSAC's band less those in the equally thick band just above
    # it. A road is a peak of the height profile, a level slice through walls is not (it holds
    # as many points as the slab above it: 0.18 of a walls-only scan in the band, 0 in
    # excess). The tight band's share, used before, told them apart too but holds only
    # 0.12-0.15 of a real street's candidates (cambered, sloping: PandaSet 002 lies 2 deg off
    # level over 40 m), under min_inlier_ratio.
    d = cand @ normal + offset
    t = cfg.distance_threshold_m
    n_in = int((np.abs(d) < t).sum())
    n_above = int(((d >= t) & (d < 3 * t)).sum())
    return RoadPlane(normal, float(offset), max(n_in - n_above, 0) / max(len(cand), 1), n_in)


@dataclass
class PoseCorrection:
    """The pose stage's result for a sequence.

    Attributes:
        T_corrected_sensor: (N, 4, 4) float64; maps sensor-frame points into the corrected
            frame (level, road plane at z = -corrected_height_m).
        normal: (N, 3) float64 road normal used per scan (sensor frame, n_z > 0).
        height_m: (N,) float64 sensor height above the road plane used per scan.
        plausible: (N,) bool, the scan's own plane was plausible.
        median_normal: (3,) float64, the sequence's median plane normal.
        median_height_m: the sequence's median height.
    """

    T_corrected_sensor: np.ndarray
    normal: np.ndarray
    height_m: np.ndarray
    plausible: np.ndarray
    median_normal: np.ndarray
    median_height_m: float

    @property
    def n_fallback(self) -> int:
        """Scans that took the sequence's median plane."""
        return int((~self.plausible).sum())


def correct_poses(
    normals: np.ndarray,
    heights_m: np.ndarray,
    ok: np.ndarray,
    cfg: PoseConfig,
    where: str = "sequence",
    inlier_ratio: np.ndarray | None = None,
) -> PoseCorrection:
    """Pose corrections of a sequence from its per-scan road planes.

    Args:
        normals: (N, 3) plane normals (sensor frame, pointing up).
        heights_m: (N,) sensor height above each plane (NaN where RANSAC failed).
        ok: (N,) bool, RANSAC found enough inliers.
        cfg: the pose parameters.
        where: named in errors ("dataset/sequence").
        inlier_ratio: (N,) share of the candidate points on each plane (None: not checked).

    Returns:
        The PoseCorrection; implausible scans use the median plane of the plausible ones.

    Raises:
        DataError: no scan of the sequence has a plausible road plane.
    """
    normals = np.asarray(normals, np.float64).reshape(-1, 3)
    heights = np.asarray(heights_m, np.float64).reshape(-1)
    n = len(heights)
    # Step 1: planes at a plausible height below the sensor.
    plausible = np.asarray(ok, bool) & np.isfinite(heights)
    plausible &= (heights >= cfg.min_height_m) & (heights <= cfg.max_height_m)
    if inlier_ratio is not None:
        # A horizontal slice through walls also gathers inliers, but no more than the slab
        # above it: its support is 0, a road's is positive (see min_inlier_ratio).
        plausible &= np.asarray(inlier_ratio) >= cfg.min_inlier_ratio
    if not plausible.any():
        raise DataError(
            where,
            f"no scan of {n} has a plausible road plane (normal within "
            f"{cfg.max_normal_angle_deg} deg of +Z, {cfg.min_height_m}-{cfg.max_height_m} m below "
            "the sensor): scans with no ground",
        )
    # Step 2: drop planes far from the sequence's median height (they fitted something else).
    plausible &= np.abs(heights - np.median(heights[plausible])) <= cfg.max_height_deviation_m
    if not plausible.any():  # pragma: no cover - the median itself always survives
        raise DataError(where, "no scan has a road plane near the sequence's median height")
    median_height = float(np.median(heights[plausible]))
    median_normal = np.median(normals[plausible], axis=0)
    median_normal /= np.linalg.norm(median_normal)
    # Step 3: fallback scans take the median plane; then one correction per scan.
    used_n = np.where(plausible[:, None], normals, median_normal)
    used_h = np.where(plausible, heights, median_height)
    T = (
        np.stack(
            [
                RoadPlane(used_n[i], float(used_h[i]), 1.0, 0).correction(cfg.corrected_height_m)
                for i in range(n)
            ]
        )
        if n
        else np.zeros((0, 4, 4))
    )
    return PoseCorrection(T, used_n, used_h, plausible, median_normal, median_height)


def refine_planar_poses(
    T_world_sensor: np.ndarray, T_corrected_sensor: np.ndarray, height_m: np.ndarray
) -> np.ndarray:
    """Sensor poses with the height, roll and pitch that 2-D poses lack, from the road planes.

    2-D poses (x, y, yaw) put every sensor at its nominal mounting on a level body, while the
    body pitches, rolls and heaves on its suspension: 0.5 deg of pitch puts a wall 30 m away
    0.26 m off in the static map. Each scan's road plane measures the sensor's tilt and height
    relative to the road. The refined pose keeps the reader's horizontal position and heading
    and sets the rest so that every scan's road plane lies level at one height in the world:
    the road-following frame (the road's own grade is not observable from the planes, and on a
    grade of constant slope this frame is exact up to that slope).

    Args:
        T_world_sensor: (N, 4, 4) the reader's poses (2-D).
        T_corrected_sensor: (N, 4, 4) the pose stage's corrections (level, road below).
        height_m: (N,) the sensor's height above its road plane, per scan.

    Returns:
        (N, 4, 4) refined T_world_sensor. The road lies at the reader poses' median sensor
        height less the median measured height, so an average scan keeps its height.
    """
    T_raw = np.asarray(T_world_sensor, np.float64)
    T_c = np.asarray(T_corrected_sensor, np.float64)
    h = np.asarray(height_m, np.float64)
    n = len(T_raw)
    if n == 0:
        return T_raw.copy()

    def heading(R):
        return np.arctan2(R[:, 1, 0], R[:, 0, 0])

    # T_road_sensor: the sensor in a level frame on the road below it (road at z = 0).
    T_road = T_c.copy()
    T_road[:, 2, 3] = h
    R_c = T_c[:, :3, :3]
    # Keep the sensor's heading: the level frame's yaw is the reader's less the correction's.
    yaw = heading(T_raw[:, :3, :3]) - heading(R_c)
    c, s = np.cos(yaw), np.sin(yaw)
    Y = np.zeros((n, 4, 4))
    Y[:, 0, 0], Y[:, 0, 1], Y[:, 1, 0], Y[:, 1, 1] = c, -s, s, c
    Y[:, 2, 2] = Y[:, 3, 3] = 1.0
    road_z = float(np.median(T_raw[:, 2, 3]) - np.median(h))
    Y[:, 2, 3] = road_z
    T = Y @ T_road
    # The sensor's horizontal position is the reader's (the localisation measures it).
    T[:, :2, 3] = T_raw[:, :2, 3]
    return T


def tilt_from_normal(normal: np.ndarray) -> tuple[float, float]:
    """(roll_deg, pitch_deg) of a sensor, in SensorModel's convention, from its road normal.

    SensorModel rotates the sensor frame by Ry(pitch) Rx(roll) relative to a level frame, so the
    level +Z seen from the sensor is R^T z = (-sin p, sin r cos p, cos r cos p).
    """
    n = np.asarray(normal, np.float64) / np.linalg.norm(normal)
    roll = math.degrees(math.atan2(n[1], n[2]))
    pitch = math.degrees(math.atan2(-n[0], math.hypot(n[1], n[2])))
    return roll, pitch


# --- the cached wrapper --------------------------------------------------------------------------


def pose_parameters(job: Job) -> dict:
    """The pose stage's own part of its cache key."""
    # "chunk_scans" names the scans per part: the key's name stays, so caches stay valid.
    return {"pose": job.stages.pose, "chunk_scans": job.part_scans, "n_scans": job.n_scans}


STAGE = Stage("pose", VERSION, granularity=PART, parameters=pose_parameters)


def pose_spec(job: Job) -> StageSpec:
    """The pose stage's cache spec for a sequence."""
    return STAGE.spec(job)


def _compute_part(job: Job, start: int, stop: int):
    def compute(group: zarr.Group):
        cfg = job.stages.pose
        reader = job.reader(labels=False, require_poses=False, rings=False)
        rows = []
        for _, scan in iter_scans(
            reader, start, stop, job.dataset.name, job.sequence, labels=False
        ):
            plane = estimate_road_plane(scan.points, cfg, scan.frame)
            rows.append((scan.frame, plane, scan.T_world_sensor, scan.timestamp))
        write_array(group, "frame", np.array([r[0] for r in rows], np.int32), ("scan",))
        write_array(
            group, "normal", np.array([r[1].normal for r in rows]).reshape(-1, 3), ("scan", "xyz")
        )
        write_array(group, "offset", np.array([r[1].offset for r in rows], np.float64), ("scan",))
        write_array(group, "ok", np.array([r[1].ok for r in rows], bool), ("scan",))
        write_array(group, "inlier_ratio", np.array([r[1].inlier_ratio for r in rows]), ("scan",))
        write_array(
            group,
            "T_world_sensor",
            np.array([r[2] for r in rows]).reshape(-1, 4, 4),
            ("scan", "i", "j"),
        )
        write_array(group, "timestamp", np.array([r[3] for r in rows], np.float64), ("scan",))
        return None

    return compute


def run_pose_part(job: Job, start: int, stop: int) -> None:
    """Compute (or reuse) the road planes of scans [start, stop) (a part store)."""
    run_part(pose_spec(job), start, stop, _compute_part(job, start, stop))


def run_pose(job: Job) -> StageOutput:
    """The pose stage of a sequence: planes of every scan (parts), then the corrections.

    Arrays: frame, timestamp, T_world_sensor (refined where the format's poses are 2-D),
    T_world_sensor_reader (the reader's), normal and offset (RANSAC), ok, inlier_ratio,
    plausible, used_normal, used_height_m, T_corrected_sensor, T_world_corrected. Stats: n_scans,
    n_fallback, fallback_frames, median_height_m, median_normal, roll_deg, pitch_deg,
    planar_poses_refined.
    """
    spec = pose_spec(job)
    if spec.is_current():
        return cached_stage(spec, lambda g: None)
    if job.n_scans == 0:
        raise DataError(job.where(), "sequence has no scans")

    def compute(group: zarr.Group):
        parts = [run_part(spec, a, b, _compute_part(job, a, b)).group for a, b in job.parts()]

        def cat(name):
            return np.concatenate([p[name][:] for p in parts])

        frame, T_reader = cat("frame"), cat("T_world_sensor")
        normal, offset, ok = cat("normal"), cat("offset"), cat("ok")
        ratio = cat("inlier_ratio")
        cfg = job.stages.pose
        result = correct_poses(normal, offset, ok, cfg, job.where(), ratio)
        refined = cfg.refine_planar_poses and reader_class(job.dataset.format).planar_poses
        T_world = T_reader
        if refined:
            T_world = refine_planar_poses(T_reader, result.T_corrected_sensor, result.height_m)
        T_world_corrected = T_world @ np.linalg.inv(result.T_corrected_sensor)
        for name, data, dims in (
            ("frame", frame, ("scan",)),
            ("timestamp", cat("timestamp"), ("scan",)),
            ("T_world_sensor", T_world, ("scan", "i", "j")),
            ("T_world_sensor_reader", T_reader, ("scan", "i", "j")),
            ("normal", normal, ("scan", "xyz")),
            ("offset", offset, ("scan",)),
            ("ok", ok, ("scan",)),
            ("inlier_ratio", ratio, ("scan",)),
            ("plausible", result.plausible, ("scan",)),
            ("used_normal", result.normal, ("scan", "xyz")),
            ("used_height_m", result.height_m, ("scan",)),
            ("T_corrected_sensor", result.T_corrected_sensor, ("scan", "i", "j")),
            ("T_world_corrected", T_world_corrected, ("scan", "i", "j")),
        ):
            write_array(group, name, data, dims)
        roll, pitch = tilt_from_normal(result.median_normal)
        return {
            "n_scans": len(frame),
            "n_fallback": result.n_fallback,
            "fallback_frames": frame[~result.plausible][:1000].tolist(),
            "median_height_m": result.median_height_m,
            "median_normal": result.median_normal.tolist(),
            "roll_deg": roll,
            "pitch_deg": pitch,
            "planar_poses_refined": bool(refined),
        }

    out = cached_stage(spec, compute)
    remove_parts(parts_dir(spec.path))
    return out


def mounting_estimate(pose_groups: list[zarr.Group]) -> dict:
    """A dataset's estimated sensor mounting from the pose stage of its sequences.

    Returns:
        {"height_m", "normal" (3,), "roll_deg", "pitch_deg", "n_scans"}: medians over the
        plausible scans of every sequence.
    """
    heights, normals = [], []
    for g in pose_groups:
        keep = g["plausible"][:]
        heights.append(g["offset"][:][keep])
        normals.append(g["normal"][:][keep])
    h = np.concatenate(heights) if heights else np.zeros(0)
    if h.size == 0:
        raise DataError("mounting estimate", "no plausible road plane in any sequence")
    n = np.median(np.concatenate(normals), axis=0)
    n /= np.linalg.norm(n)
    roll, pitch = tilt_from_normal(n)
    return {
        "height_m": float(np.median(h)),
        "normal": n.tolist(),
        "roll_deg": roll,
        "pitch_deg": pitch,
        "n_scans": int(h.size),
    }
