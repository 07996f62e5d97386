"""Meshes of dynamic instances (paper III-A.2): Delaunay in (azimuth, elevation), lifted to 3D.

A moving object is seen once, from one pose, so it cannot join the static map; and its points
are too sparse to ray cast as points. Each dynamic instance of a scan is triangulated in the
sensor's (azimuth, elevation) plane, where its points form a 2D height field of ranges, and the
triangles are lifted back to 3D through the points they connect. Triangles that bridge a depth
gap (between the object and what is behind it, or across a hole) are removed. Optionally the
mesh is densified by uniform area sampling; the samples join the source points of the
intensity regression.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import zarr
from scipy.spatial import Delaunay, QhullError

from adaptlps.preprocess import kernels
from adaptlps.preprocess.cache import StageOutput, StageSpec, cached_stage
from adaptlps.preprocess.config import MeshConfig
from adaptlps.preprocess.stages.graph import PART, Stage
from adaptlps.preprocess.stages.job import Job
from adaptlps.preprocess.stages.parts import (
    PartReader,
    assemble,
    run_part,
    scan_slice,
    write_ragged,
    write_scans,
)
from adaptlps.preprocess.stages.scans import dynamic_mask, iter_scans
from adaptlps.shared.geometry import row_norms

# 2: one store: root arrays over scan and flat vertex/triangle/sample dims (stages.parts).
VERSION = 2


@dataclass
class DynamicMeshes:
    """The dynamic-instance meshes of one scan, in its sensor frame.

    Attributes:
        vertices: (V, 3) float32, metres, sensor frame (the instances' points).
        triangles: (T, 3) int32 indices into ``vertices``.
        semantic: (T,) uint8 class of each triangle.
        instance: (T,) uint32 instance of each triangle.
        vertex_intensity: (V,) float32.
        samples: (S, 3) float32 uniform samples on the triangles (densification).
        sample_intensity: (S,) float32, interpolated from the vertices.
    """

    vertices: np.ndarray
    triangles: np.ndarray
    semantic: np.ndarray
    instance: np.ndarray
    vertex_intensity: np.ndarray
    samples: np.ndarray
    sample_intensity: np.ndarray

    @classmethod
    def empty(cls) -> DynamicMeshes:
        """No dynamic instance."""
        f3 = np.zeros((0, 3), np.float32)
        f1 = np.zeros(0, np.float32)
        return cls(
            f3,
            np.zeros((0, 3), np.int32),
            np.zeros(0, np.uint8),
            np.zeros(0, np.uint32),
            f1,
            f3,
            f1,
        )

    def triangle_vertices(self) -> np.ndarray:
        """(T, 3, 3) float32 corner coordinates."""
        return self.vertices[self.triangles]


def _triangulate(points: np.ndarray) -> np.ndarray:
    """Delaunay triangles (local indices) of points in the sensor's (azimuth, elevation) plane."""
    r = row_norms(points)
    az = np.arctan2(points[:, 1], points[:, 0])
    # Unwrap around the instance's mean direction so an object behind the sensor (azimuth
    # +-pi) is not split in two.
    ref = np.arctan2(points[:, 1].mean(), points[:, 0].mean())
    az = (az - ref + np.pi) % (2 * np.pi) - np.pi
    el = np.arcsin(np.clip(points[:, 2] / np.maximum(r, 1e-9), -1.0, 1.0))
    try:
        return Delaunay(np.c_[az, el]).simplices.astype(np.int32)
    except (QhullError, ValueError):
        return np.zeros((0, 3), np.int32)  # collinear (one ring) or duplicate points: no area


def _keep_triangles(points: np.ndarray, tri: np.ndarray, cfg: MeshConfig) -> np.ndarray:
    """(T,) bool: triangles that do not bridge a depth gap (a numba loop over triangles)."""
    if len(tri) == 0:
        return np.zeros(0, bool)
    points = np.ascontiguousarray(points, np.float64)
    return kernels.keep_triangles(
        points,
        row_norms(points),
        np.ascontiguousarray(tri, np.int32),
        cfg.depth_gap_m,
        cfg.depth_gap_ratio,
        cfg.max_edge_m,
        cfg.max_edge_per_m,
    )


def densify(vertices, triangles, vertex_intensity, per_m2: float, seed: int):
    """Uniform samples on triangles: about ``per_m2`` per square metre.

    Returns:
        samples (S, 3) float32, intensity (S,) float32 (barycentric from the vertices), and the
        index (S,) of the triangle each sample lies on.
    """
    if per_m2 <= 0 or len(triangles) == 0:
        return np.zeros((0, 3), np.float32), np.zeros(0, np.float32), np.zeros(0, np.int64)
    rng = np.random.default_rng(seed)
    c = vertices[triangles].astype(np.float64)
    area = 0.5 * np.linalg.norm(np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0]), axis=1)
    expected = area * per_m2
    n = np.floor(expected).astype(np.int64) + (rng.random(len(area)) < expected % 1.0)
    tri_of = np.repeat(np.arange(len(triangles)), n)
    # Uniform barycentric coordinates: (1 - sqrt(u), sqrt(u) (1 - w), sqrt(u) w).
    su = np.sqrt(rng.random(len(tri_of)))
    w = rng.random(len(tri_of))
    bary = np.stack([1 - su, su * (1 - w), su * w], axis=1)
    samples = np.einsum("sk,skj->sj", bary, c[tri_of])
    inten = np.einsum("sk,sk->s", bary, vertex_intensity[triangles[tri_of]])
    return samples.astype(np.float32), inten.astype(np.float32), tri_of


def mesh_instances(
    points: np.ndarray,
    intensity: np.ndarray,
    semantic: np.ndarray,
    instance: np.ndarray,
    dynamic: np.ndarray,
    cfg: MeshConfig,
    frame: int = 0,
) -> DynamicMeshes:
    """Mesh every dynamic instance of one scan.

    Args:
        points: (N, 3) float32, metres, sensor frame.
        intensity: (N,) float32.
        semantic: (N,) uint8.
        instance: (N,) uint32.
        dynamic: (N,) bool, points of dynamic objects.
        cfg: the mesh parameters.
        frame: the scan's frame (seeds the densification).

    Returns:
        The meshes; a group is one (semantic, instance) pair.
    """
    idx = np.flatnonzero(dynamic)
    if len(idx) == 0:
        return DynamicMeshes.empty()
    # Step 1: group the dynamic points by (instance, class); sorting keeps groups contiguous.
    pan = (instance[idx].astype(np.int64) << 8) | semantic[idx].astype(np.int64)
    order = np.argsort(pan, kind="stable")
    idx, pan = idx[order], pan[order]
    starts = np.flatnonzero(np.r_[True, pan[1:] != pan[:-1]])
    bounds = np.r_[starts, len(idx)]
    verts, tris, sem, inst = [], [], [], []
    base = 0
    rng = np.random.default_rng(cfg.seed + int(frame))
    # Step 2: triangulate each group (a loop over instances, not points) and drop gap triangles.
    for s, e in zip(bounds[:-1], bounds[1:], strict=True):
        if e - s < cfg.min_points:
            continue
        group = idx[s:e]
        if len(group) > cfg.max_instance_points:
            # An object right beside the sensor can bring 40k points (Delaunay: ~0.3 s); a
            # seeded subsample keeps its shape at a fraction of the cost.
            group = np.sort(rng.choice(group, cfg.max_instance_points, replace=False))
        p = points[group].astype(np.float64)
        tri = _triangulate(p)
        tri = tri[_keep_triangles(p, tri, cfg)]
        if len(tri) == 0:
            continue
        verts.append(group)
        tris.append(tri + base)
        sem.append(np.full(len(tri), pan[s] & 0xFF, np.uint8))
        inst.append(np.full(len(tri), pan[s] >> 8, np.uint32))
        base += len(group)
    if not tris:
        return DynamicMeshes.empty()
    vidx = np.concatenate(verts)
    vertices = np.asarray(points[vidx], np.float32)
    vint = np.asarray(intensity[vidx], np.float32)
    triangles = np.concatenate(tris).astype(np.int32)
    # Step 3: optional densification.
    samples, sint, _ = densify(vertices, triangles, vint, cfg.densify_per_m2, cfg.seed + int(frame))
    return DynamicMeshes(
        vertices, triangles, np.concatenate(sem), np.concatenate(inst), vint, samples, sint
    )


# --- the cached wrapper --------------------------------------------------------------------------

MESH_FIELDS = (
    # name, dtype, trailing dims, the flat dim it is ragged along
    ("vertices", np.float32, ("xyz",), "vertex"),
    ("vertex_intensity", np.float32, (), "vertex"),
    ("triangles", np.int32, ("corner",), "triangle"),
    ("semantic", np.uint8, (), "triangle"),
    ("instance", np.uint32, (), "triangle"),
    ("samples", np.float32, ("xyz",), "sample"),
    ("sample_intensity", np.float32, (), "sample"),
)


def mesh_parameters(job: Job) -> dict:
    """The mesh stage's own part of its cache key."""
    return {
        "mesh": job.stages.mesh,
        "dynamic": job.stages.map.dynamic,
        # Scans per part (the key's name stays, so caches stay valid).
        "chunk_scans": job.part_scans,
        # The assembled stage holds every part: a sequence that grew needs a new one.
        "n_scans": job.n_scans,
    }


STAGE = Stage("mesh", VERSION, granularity=PART, parameters=mesh_parameters)


def mesh_spec(job: Job) -> StageSpec:
    """The mesh stage's cache spec for a sequence."""
    return STAGE.spec(job)


def _compute_part(job: Job, start: int, stop: int):
    def compute(group: zarr.Group):
        reader = job.reader(rings=False)
        meshes, frames = [], []
        for _, scan in iter_scans(reader, start, stop, job.dataset.name, job.sequence):
            dyn = dynamic_mask(scan, job.stages.map.dynamic, job.dataset.label_space)
            meshes.append(
                mesh_instances(
                    scan.points,
                    scan.intensity,
                    scan.semantic,
                    scan.instance,
                    dyn,
                    job.stages.mesh,
                    scan.frame,
                )
            )
            frames.append(scan.frame)
        write_mesh_arrays(group, meshes, job.part_scans)
        write_scans(group, "frame", np.array(frames, np.int32), ("scan",), job.part_scans)
        return {
            "n_triangles": int(sum(len(m.triangles) for m in meshes)),
            "n_instances": int(sum(len(np.unique(m.instance)) for m in meshes)),
        }

    return compute


def write_mesh_arrays(group: zarr.Group, meshes: list[DynamicMeshes], part_scans: int) -> None:
    """Store a part's meshes as ragged arrays along vertex, triangle and sample.

    Each flat dim gets ``<dim>_offset`` and ``<dim>_count`` [scan]; triangle corners index the
    scan's own vertices (``vertices[scan_slice(..., "vertex", i)]``).
    """
    for item in dict.fromkeys(kind for *_, kind in MESH_FIELDS):
        fields = {
            name: ([getattr(m, name) for m in meshes], dtype, rest)
            for name, dtype, rest, kind in MESH_FIELDS
            if kind == item
        }
        write_ragged(group, item, fields, part_scans)


def read_meshes(arrays, index: int) -> DynamicMeshes:
    """The meshes of scan ``index`` of a mesh store, or of a part's arrays (``PartReader``)."""
    out = {}
    for name, _, _, kind in MESH_FIELDS:
        out[name] = np.asarray(arrays[name][scan_slice(arrays, kind, index)])
    return DynamicMeshes(**out)


def run_mesh_part(job: Job, start: int, stop: int) -> None:
    """Compute (or reuse) the meshes of scans [start, stop) (a part store)."""
    run_part(mesh_spec(job), start, stop, _compute_part(job, start, stop))


def run_mesh(job: Job) -> StageOutput:
    """The mesh stage of a sequence: the parts' ragged arrays, assembled (``stages.parts``).

    Its store holds vertices [vertex, xyz] and vertex_intensity [vertex]; triangles
    [triangle, corner] (indices into the scan's own vertices), semantic and instance
    [triangle]; samples [sample, xyz] and sample_intensity [sample]; for each of vertex,
    triangle and sample ``<item>_offset`` and ``<item>_count`` [scan] (scan i owns items
    offset[i] : offset[i] + count[i]); frame [scan]; part_start, part_stop [part].
    """
    spec = mesh_spec(job)
    if spec.is_current():
        return cached_stage(spec, lambda g: None)

    def fold(stats):
        return {k: int(sum(s.get(k, 0) for s in stats)) for k in ("n_triangles", "n_instances")}

    return assemble(spec, job.parts(), lambda a, b: _compute_part(job, a, b), fold)


def meshes_of_scan(mesh: zarr.Group | PartReader, index: int) -> DynamicMeshes:
    """The meshes of scan ``index`` of an assembled mesh store (or its PartReader)."""
    if isinstance(mesh, PartReader):
        local, arrays = mesh.part(index)
        return read_meshes(arrays, local)
    return read_meshes(mesh, index)
