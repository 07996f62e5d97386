"""Intensity of virtual points (paper III-A.2): 3-NN inverse-distance regression.

Each virtual hit takes the mean intensity of its k nearest source points (of the same scan, plus
the densified mesh samples), weighted by the inverse of their distances. Neighbours farther than
``max_distance_m`` are ignored; a hit with none (a surface the source scan did not see from this
pose, but the map holds) keeps the intensity of the surfel or mesh it hit.

Two neighbour searches:

- ``"image"`` (default): the source points are bucketed by pixel of the source sensor's own
  image, and each hit searches the cells around its pixel (``kernels.image_knn_idw``). The
  virtual sensor sits at the source pose, so a hit's nearest source points are its angular
  neighbours; ~30x faster than a k-d tree (a cKDTree query of 32k points among 120k costs
  ~85 ms here, the whole stage's budget);
- ``"kdtree"``: exact k-NN with scipy's cKDTree, the reference the tests compare against.
"""

from __future__ import annotations

import numpy as np
import zarr
from scipy.spatial import cKDTree

from adaptlps.preprocess import kernels
from adaptlps.preprocess.cache import StageOutput, StageSpec, cached_stage
from adaptlps.preprocess.config import IntensityConfig
from adaptlps.preprocess.stages.graph import PART, Stage
from adaptlps.preprocess.stages.job import Job
from adaptlps.preprocess.stages.mesh import STAGE as MESH_STAGE
from adaptlps.preprocess.stages.mesh import mesh_spec, meshes_of_scan
from adaptlps.preprocess.stages.parts import (
    PartReader,
    assemble,
    part_arrays,
    run_part,
    write_scans,
)
from adaptlps.preprocess.stages.raycast import STAGE as RAYCAST_STAGE
from adaptlps.preprocess.stages.raycast import raycast_spec
from adaptlps.preprocess.stages.scans import iter_scans
from adaptlps.shared.sensors import SensorModel
from adaptlps.shared.store import open_store

# 2: one store: root arrays over scan (stages.parts), not a group per part.
VERSION = 2


def estimate_intensity(
    query: np.ndarray,
    source_points: np.ndarray,
    source_intensity: np.ndarray,
    fallback: np.ndarray,
    cfg: IntensityConfig,
    source_sensor: SensorModel | None = None,
) -> np.ndarray:
    """k-NN inverse-distance intensity.

    Args:
        query: (Q, 3) float32 points, source sensor frame.
        source_points: (N, 3) float32, source sensor frame.
        source_intensity: (N,) float32.
        fallback: (Q,) float32 intensity for queries without a neighbour within range.
        cfg: k, max_distance_m, eps_m, neighbours ("image" needs ``source_sensor``).
        source_sensor: the source's sensor model (for the "image" search).

    Returns:
        (Q,) float32.
    """
    q = len(query)
    fallback = np.asarray(fallback, np.float32)
    if q == 0:
        return np.zeros(0, np.float32)
    if len(source_points) == 0:
        return fallback.copy()
    values = np.asarray(source_intensity, np.float32)
    if cfg.neighbours == "kdtree" or source_sensor is None:
        k = min(cfg.k, len(source_points))
        tree = cKDTree(source_points, balanced_tree=False, compact_nodes=False)
        dist, idx = tree.query(query, k=k, distance_upper_bound=cfg.max_distance_m)
        dist = np.asarray(dist, np.float64).reshape(q, k)
        idx = np.asarray(idx, np.int64).reshape(q, k)
        return kernels.idw(dist, idx, values, len(source_points), cfg.eps_m, fallback)
    # Bucket the source points by their pixel (CSR: points sorted by cell).
    H, W = source_sensor.shape
    row, col, _ = source_sensor.project(source_points)
    order, start = kernels.bucket_by_cell(row, col, W, H * W)
    q_row, q_col, _ = source_sensor.project(query)
    return kernels.image_knn_idw(
        q_row.astype(np.int64),
        q_col.astype(np.int64),
        np.asarray(query, np.float32),
        start,
        np.ascontiguousarray(source_points[order], np.float32),
        values[order],
        H,
        W,
        cfg.window_rows,
        cfg.window_cols,
        cfg.k,
        cfg.max_distance_m,
        cfg.eps_m,
        fallback,
    )


# --- the cached wrapper --------------------------------------------------------------------------


def intensity_parameters(job: Job) -> dict:
    """The intensity stage's own part of its cache key."""
    return {
        "intensity": job.stages.intensity,
        # Scans per part (the key's name stays, so caches stay valid).
        "chunk_scans": job.part_scans,
        "source_sensor": job.dataset.sensor.to_dict(),
    }


# A part reads the same part of the raycast stage (``parts.part_arrays``), before it is assembled.
STAGE = Stage(
    "intensity",
    VERSION,
    upstream=(RAYCAST_STAGE, MESH_STAGE),
    granularity=PART,
    per_target=True,
    part_upstream=(RAYCAST_STAGE,),
    parameters=intensity_parameters,
)


def intensity_spec(job: Job) -> StageSpec:
    """The intensity stage's cache spec (per target) for a sequence."""
    return STAGE.spec(job)


def _compute_part(job: Job, start: int, stop: int):
    def compute(group: zarr.Group):
        cfg = job.stages.intensity
        sensor = job.require_virtual_sensor().sensor
        H, W = sensor.shape
        rays = sensor.ray_directions().reshape(-1, 3)
        # The raycast part of these scans (from its part store if not assembled yet).
        rays_part = part_arrays(raycast_spec(job), start, stop)
        meshes = PartReader(open_store(mesh_spec(job).path))
        # Points and intensities only: no labels, no rings (the mesh stage checked the labels).
        reader = job.reader(labels=False, rings=False)
        out = np.zeros((stop - start, H, W), np.float32)
        frames = []
        for k, (i, scan) in enumerate(
            iter_scans(reader, start, stop, job.dataset.name, job.sequence, labels=False)
        ):
            j = i - start
            rng = rays_part["range"][j].reshape(-1)
            hit = np.flatnonzero(rng > 0)
            # Virtual hits into the source sensor's frame, where the source points are.
            p = kernels.transform_f64(rays_part["T_source_virtual"][j], rays[hit] * rng[hit, None])
            scan_meshes = meshes_of_scan(meshes, i)
            src = np.concatenate([scan.points, scan_meshes.samples]).astype(np.float32)
            src_int = np.concatenate([scan.intensity, scan_meshes.sample_intensity]).astype(
                np.float32
            )
            fallback = rays_part["surface_intensity"][j].reshape(-1)[hit]
            image = out[k].reshape(-1)
            image[hit] = estimate_intensity(
                p.astype(np.float32), src, src_int, fallback, cfg, job.dataset.sensor
            )
            frames.append(scan.frame)
        c = job.part_scans
        write_scans(group, "intensity", out, ("scan", "row", "col"), c)  # a chunk per part
        write_scans(group, "frame", np.array(frames, np.int32), ("scan",), c)
        return None

    return compute


def run_intensity_part(job: Job, start: int, stop: int) -> None:
    """Compute (or reuse) the intensities of virtual scans [start, stop) (a part store)."""
    run_part(intensity_spec(job), start, stop, _compute_part(job, start, stop))


def run_intensity(job: Job) -> StageOutput:
    """The intensity stage of a sequence for ``job.virtual_sensor``.

    Its store holds intensity [scan, row, col], frame [scan] and part_start, part_stop [part].
    """
    spec = intensity_spec(job)
    if spec.is_current():
        return cached_stage(spec, lambda g: None)
    return assemble(spec, job.parts(), lambda a, b: _compute_part(job, a, b))


def intensity_of(group: zarr.Group | PartReader, index: int) -> np.ndarray:
    """(H, W) intensity of virtual scan ``index`` of an assembled intensity store (or reader)."""
    if isinstance(group, PartReader):
        k, part = group.part(index)
        return part["intensity"][k]
    return group["intensity"][index]
