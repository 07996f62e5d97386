"""Virtual scans (paper III-A.2): the target sensor ray cast into the source's world.

At each source pose the *target* sensor (its beam table, width, range limits, and its mounting
height and tilt: by default those estimated from the target dataset) casts one ray per target
pixel into

- the static map, as small oriented square surfels (one quad each with the direct Embree
  backend, two triangles with the others) centred on the voxels, perpendicular to their
  normals, sized by the local voxel spacing;
- the scan's dynamic-instance meshes (a small scene per scan).

The nearest hit wins and carries the semantic and instance label (and the surface intensity) of
what it hit. With the target's return model (``VirtualSensor.return_keep``, see ``stages.returns``)
the returns its sensor would not record (ego body, dark road) are then dropped, seeded per
frame.

Scans share a scene: the trajectory is cut into ``scene_block_m`` squares, and the scans whose
sensor lies in one square cast into one scene made of every map tile within the sensor's
maximum range of that square (built once per process, LRU-cached). One scene per stretch is
~10x faster than one per tile (a ray would enter several tiles' bounding boxes and pay a cast
in each). With the direct Embree backend a block's scene is a two-level one: an instance of
each tile's own scene, kept while the next blocks still reach the tile, so consecutive blocks
(which share most of their tiles) build only the tiles they newly reach (``block_scene``).
On the dense 4,500-scan world of bench_pipeline.py's memory benchmark the block next to the
densest one then takes 1.4 s instead of 14.5 s; a 200-scan sequence cast in 20 m blocks costs
56 instead of 163 CPU-ms a scan (Open3D). Casts into a two-level scene are ~19% slower.

Three backends give the same hits (up to ties between coincident surfels), all Embree:
``"embree"`` (the default: Embree called directly, ``adaptlps.preprocess.embree``), Open3D's
RaycastingScene and embreex; benchmarks/bench_raycast.py compares them (the direct one builds
and casts fastest; embreex copies vertices element by element in Python).
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
import zarr

from adaptlps.preprocess import kernels
from adaptlps.preprocess.cache import StageOutput, StageSpec, cached_stage
from adaptlps.preprocess.config import RaycastConfig
from adaptlps.preprocess.stages.aggregate import STAGE as MAP_STAGE
from adaptlps.preprocess.stages.aggregate import MapTile, StaticMap, map_spec
from adaptlps.preprocess.stages.graph import PART, Stage
from adaptlps.preprocess.stages.job import Job
from adaptlps.preprocess.stages.mesh import STAGE as MESH_STAGE
from adaptlps.preprocess.stages.mesh import DynamicMeshes, mesh_spec, meshes_of_scan
from adaptlps.preprocess.stages.parts import PartReader, assemble, run_part, write_scans
from adaptlps.preprocess.stages.poses import STAGE as POSE_STAGE
from adaptlps.preprocess.stages.poses import pose_spec
from adaptlps.preprocess.stages.returns import apply_return_model
from adaptlps.shared.labels import label_space
from adaptlps.shared.sensors import SensorModel
from adaptlps.shared.store import open_store

# 3: one store: root arrays over scan (stages.parts), not a group per part.
VERSION = 3

MISS, STATIC, DYNAMIC = 0, 1, 2


# --- ray-casting backends ------------------------------------------------------------------------


class Open3DScene:
    """A triangle scene in Open3D's RaycastingScene (Embree inside; no build options)."""

    def __init__(self, vertices: np.ndarray, triangles: np.ndarray, fast_build: bool = False):
        import open3d as o3d

        self._o3d = o3d
        self.scene = o3d.t.geometry.RaycastingScene()
        if len(triangles):
            self.scene.add_triangles(
                o3d.core.Tensor(np.ascontiguousarray(vertices, np.float32)),
                o3d.core.Tensor(np.ascontiguousarray(triangles, np.uint32)),
            )
        self.n_faces = len(triangles)

    def cast(self, origins: np.ndarray, dirs: np.ndarray):
        """Nearest hits: t (R,) float32 (inf: miss), prim (R,) int64 (-1: miss), uv (R, 2)."""
        if self.n_faces == 0 or len(dirs) == 0:
            return _misses(len(dirs))
        rays = np.concatenate([origins, dirs], axis=1).astype(np.float32)
        out = self.scene.cast_rays(self._o3d.core.Tensor(rays), nthreads=1)
        t = out["t_hit"].numpy()
        prim = out["primitive_ids"].numpy().astype(np.int64)
        hit = np.isfinite(t)
        prim[~hit] = -1
        return t, prim, out["primitive_uvs"].numpy()


class EmbreexScene:
    """A triangle scene in embreex (no build options)."""

    def __init__(self, vertices: np.ndarray, triangles: np.ndarray, fast_build: bool = False):
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        self.scene = rtcore_scene.EmbreeScene()
        self.n_faces = len(triangles)
        if len(triangles):
            TriangleMesh(
                self.scene,
                np.ascontiguousarray(vertices, np.float32),
                np.ascontiguousarray(triangles, np.int32),
            )

    def cast(self, origins: np.ndarray, dirs: np.ndarray):
        """Nearest hits, as ``Open3DScene.cast``."""
        if self.n_faces == 0 or len(dirs) == 0:
            return _misses(len(dirs))
        out = self.scene.run(
            np.ascontiguousarray(origins, np.float32),
            np.ascontiguousarray(dirs, np.float32),
            output=1,
        )
        prim = out["primID"].astype(np.int64)
        hit = prim >= 0
        t = np.where(hit, out["tfar"], np.inf).astype(np.float32)
        return t, prim, np.stack([out["u"], out["v"]], axis=1)


def _embree_scene(vertices: np.ndarray, triangles: np.ndarray, fast_build: bool = False):
    from adaptlps.preprocess.embree import EmbreeScene

    return EmbreeScene(vertices, triangles, fast_build)


BACKENDS = {"embree": _embree_scene, "open3d": Open3DScene, "embreex": EmbreexScene}


def _misses(n: int):
    return np.full(n, np.inf, np.float32), np.full(n, -1, np.int64), np.zeros((n, 2), np.float32)


def build_scene(
    vertices: np.ndarray, triangles: np.ndarray, backend: str = "embree", small: bool = False
):
    """A ray-casting scene of a triangle mesh with the chosen backend.

    ``small``: a small scene cast into once (a scan's dynamic meshes), which a backend may build
    faster at a lower BVH quality (the direct Embree one does; the wrappers have no such option).
    """
    return BACKENDS[backend](vertices, triangles, fast_build=small)


# --- surfels -------------------------------------------------------------------------------------


def surfel_mesh(
    points: np.ndarray,
    normals: np.ndarray,
    half_size: np.ndarray,
    shape: str = "square",
    quads: bool = False,
):
    """Oriented surfels perpendicular to their normals.

    Args:
        points: (M, 3) float32 centres.
        normals: (M, 3) float32 unit normals.
        half_size: (M,) float32 radius of the disc each surfel covers.
        shape: "square" (two triangles, half edge = half_size) or "triangle" (one equilateral
            triangle whose inscribed circle has radius half_size: half the primitives, so half
            the BVH build time, for more overhang at its corners).
        quads: a square surfel as one quad (for the direct Embree backend) instead of two
            triangles.

    Returns:
        vertices (4M or 3M, 3) float32 and faces int32: triangles (2M or M, 3), face f
        belonging to surfel f // (2 or 1), or with ``quads`` (square only) quads (M, 4).
    """
    n = np.asarray(normals, np.float32)
    # A tangent basis: any vector not parallel to n, crossed with n.
    helper = np.where(np.abs(n[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]]).astype(
        np.float32
    )
    u = np.cross(n, helper)
    u /= np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-12)
    w = np.cross(n, u)
    h = np.asarray(half_size, np.float32)[:, None]
    p = np.asarray(points, np.float32)
    if shape == "triangle":
        # Circumradius 2h; corners at 90, 210 and 330 degrees in the (u, w) plane.
        c, s = np.float32(np.sqrt(3.0)), np.float32(1.0)
        corners = np.stack(
            [p + 2 * h * w, p - h * (c * u + s * w), p + h * (c * u - s * w)], axis=1
        )
        tri = np.arange(3 * len(p), dtype=np.int32).reshape(-1, 3)
        return corners.reshape(-1, 3), tri
    corners = np.stack(
        [p - h * u - h * w, p + h * u - h * w, p + h * u + h * w, p - h * u + h * w], axis=1
    )
    base = 4 * np.arange(len(p), dtype=np.int32)[:, None]
    if quads:
        return corners.reshape(-1, 3), base + np.arange(4, dtype=np.int32)
    tri = np.concatenate([base + [0, 1, 2], base + [0, 2, 3]], axis=1).reshape(-1, 3)
    return corners.reshape(-1, 3), tri.astype(np.int32)


def surfel_half_size(
    tile: MapTile, cfg: RaycastConfig, voxel_m: float, space: str = "challenge16"
) -> np.ndarray:
    """Half edge of each surfel of a tile.

    ``surfel_scale * max(spacing, gap)`` within [surfel_min_m, surfel_max_m]: ``gap`` is the
    largest gap around the voxel (across the source's rings where the map is one scan deep, see
    ``aggregate._normals``), which the surfel must bridge; ``spacing`` (the nearest voxels,
    along a ring) alone left 28-36 % of a single KITTI scan's HDL-32E pixels empty. Times
    ``thing_surfel_factor`` on thing classes of the map's label space ``space``: a surfel
    overhangs a silhouette by up to its half size, and objects, near and densely sampled, are
    where that costs the most pixels. (Shrinking boundary surfels instead, found by one-sided
    neighbourhoods, opened more holes in sparse surfaces than it closed silhouettes: IoU -0.025
    on the demo world.)
    """
    lo = cfg.surfel_min_m if cfg.surfel_min_m is not None else 0.75 * voxel_m
    size = np.asarray(tile.spacing, np.float32)
    if tile.gap is not None:
        size = np.maximum(size, np.asarray(tile.gap, np.float32))
    h = np.clip(cfg.surfel_scale * size, lo, cfg.surfel_max_m)
    things = label_space(space).thing_mask()[np.asarray(tile.semantic)]
    return np.where(things, h * np.float32(cfg.thing_surfel_factor), h).astype(np.float32)


@dataclass
class StaticScene:
    """The static map around a stretch of trajectory, ready for ray casting.

    Attributes:
        scene: the surfel scene (``faces_per_surfel`` faces each: face f is surfel
            f // faces_per_surfel).
        semantic, instance, intensity: (M,) per surfel.
        tiles: the map tiles it holds.
        faces_per_surfel: 2 (square surfels as two triangles), 1 (as one quad: the direct
            Embree backend; or triangle surfels).
    """

    scene: object
    semantic: np.ndarray
    instance: np.ndarray
    intensity: np.ndarray
    tiles: tuple[int, ...]
    faces_per_surfel: int = 2

    @classmethod
    def from_tiles(
        cls,
        tiles: list[MapTile],
        cfg: RaycastConfig,
        voxel_m: float,
        ids=(),
        space: str = "challenge16",
        tile_scenes: TileScenes | None = None,
        map_key: str = "",
    ) -> StaticScene:
        """Build one surfel scene of several map tiles (``space``: the map's label space).

        The surfels are written into one vertex and one index array as they are made (no
        per-tile pieces concatenated): a block scene's arrays take GBs, and the direct Embree
        backend builds its BVH over them in place. With ``tile_scenes`` (direct Embree only)
        the scene instead instances one scene per tile, kept there under ``map_key`` and the
        tile's id while the next blocks still reach it: the next block builds only the tiles it
        newly reaches.
        """
        from adaptlps.preprocess.embree import vertex_buffer

        quads = quad_surfels(cfg)
        # Per surfel: vertices, faces, and the indices of a face.
        if cfg.surfel_shape == "triangle":
            n_verts, n_faces, corners = 3, 1, 3
        else:
            n_verts, n_faces, corners = (4, 1, 4) if quads else (4, 2, 3)
        if tile_scenes is None:
            n = sum(len(tile) for tile in tiles)
            verts = vertex_buffer(n_verts * n)
            faces = np.empty((n_faces * n, corners), np.int32)
            v0 = f0 = 0
            for tile in tiles:
                v, f = _surfels(tile, cfg, voxel_m, space, quads)
                verts[v0 : v0 + len(v)] = v
                np.add(f, v0, out=faces[f0 : f0 + len(f)])
                v0, f0 = v0 + len(v), f0 + len(f)
            scene = build_scene(verts, faces, cfg.backend)
        else:
            from adaptlps.preprocess.embree import EmbreeScene, InstancedScene

            def build(k):  # EmbreeScene copies the vertices into its padded layout
                return EmbreeScene(*_surfels(tiles[k], cfg, voxel_m, space, quads))

            keys = [(map_key, cfg, voxel_m, space, i) for i in ids]
            scene = InstancedScene(tile_scenes.scenes(keys, build))
        return cls(
            scene,
            _concat(tiles, "semantic", np.uint8),
            _concat(tiles, "instance", np.uint32),
            _concat(tiles, "intensity", np.float32),
            tuple(ids),
            n_faces,
        )


def quad_surfels(cfg: RaycastConfig) -> bool:
    """Square surfels are cast as one quad each: the direct Embree backend takes quads."""
    return cfg.backend == "embree" and cfg.surfel_shape == "square"


def _surfels(tile: MapTile, cfg: RaycastConfig, voxel_m: float, space: str, quads: bool):
    """A tile's surfels: vertices and faces (``surfel_mesh``), sized for the map."""
    half = surfel_half_size(tile, cfg, voxel_m, space)
    return surfel_mesh(tile.points, tile.normal, half, cfg.surfel_shape, quads)


def _concat(tiles, name: str, dtype) -> np.ndarray:
    parts = [np.asarray(getattr(tile, name)) for tile in tiles]
    return np.concatenate(parts).astype(dtype, copy=False) if parts else np.zeros(0, dtype)


class TileScenes:
    """Embree scenes of single map tiles, kept while the scene blocks being cast need them.

    ``scenes`` drops every kept tile the new block does not use before it builds the missing
    ones, so a process holds at most one block's tiles (as ``SceneCache(1)`` holds one block).
    ``built`` counts the tile scenes built.
    """

    def __init__(self):
        self._scenes: dict = {}
        self.built = 0

    def scenes(self, keys: list, build) -> list:
        """The scene of each key, ``build(index)`` for those not kept; the rest are dropped."""
        wanted = set(keys)
        for key in [k for k in self._scenes if k not in wanted]:
            del self._scenes[key]
        out = []
        for k, key in enumerate(keys):
            if key not in self._scenes:
                self._scenes[key] = build(k)
                self.built += 1
            out.append(self._scenes[key])
        return out

    def clear(self) -> None:
        """Drop every tile scene."""
        self._scenes.clear()


# --- the stage -----------------------------------------------------------------------------------


@dataclass
class VirtualScan:
    """A ray-cast scan of the target sensor.

    Attributes:
        range_m: (H, W) float32 hit distance along each ray, 0 where no return.
        mask: (H, W) bool, a return within the sensor's range limits.
        semantic: (H, W) uint8 class of what each ray hit.
        instance: (H, W) uint32 instance of what each ray hit.
        surface_intensity: (H, W) float32 intensity of the hit surfel (voxel mean) or mesh
            (interpolated from its vertices).
        hit_kind: (H, W) uint8: 0 miss, 1 static map, 2 dynamic mesh.
    """

    range_m: np.ndarray
    mask: np.ndarray
    semantic: np.ndarray
    instance: np.ndarray
    surface_intensity: np.ndarray
    hit_kind: np.ndarray

    def points(self, sensor: SensorModel) -> np.ndarray:
        """(H, W, 3) float32 hit points in the virtual sensor's frame (zeros where no return)."""
        return sensor.ray_directions() * self.range_m[..., None]


def raycast_scan(
    static: StaticScene | None,
    meshes: DynamicMeshes,
    sensor: SensorModel,
    T_map_virtual: np.ndarray,
    T_map_source: np.ndarray,
    backend: str = "embree",
) -> VirtualScan:
    """Ray cast one virtual scan.

    Args:
        static: the static map's surfel scene around this pose (None: no static map).
        meshes: the scan's dynamic meshes, in the source sensor frame.
        sensor: the target sensor model (its rays, range limits).
        T_map_virtual: (4, 4) float64 pose of the virtual sensor in the map frame.
        T_map_source: (4, 4) float64 pose of the source sensor in the map frame (for meshes).
        backend: ray-casting backend of the dynamic scene.

    Returns:
        The VirtualScan.
    """
    H, W = sensor.shape
    # Step 1: one ray per target pixel, in the map frame.
    dirs = kernels.rotate_f32(
        np.asarray(T_map_virtual[:3, :3], np.float32), sensor.ray_directions().reshape(-1, 3)
    )
    origins = np.broadcast_to(np.asarray(T_map_virtual[:3, 3], np.float32), dirs.shape)
    R = len(dirs)
    best_t = np.full(R, np.inf, np.float32)
    kind = np.zeros(R, np.uint8)
    semantic = np.zeros(R, np.uint8)
    instance = np.zeros(R, np.uint32)
    surf_int = np.zeros(R, np.float32)

    # Step 2: the static map: every ray into the surfel scene.
    if static is not None and len(static.semantic):
        t, prim, _ = static.scene.cast(origins, dirs)
        hit = prim >= 0
        surfel = prim[hit] // static.faces_per_surfel
        best_t[hit] = t[hit]
        kind[hit] = STATIC
        semantic[hit] = static.semantic[surfel]
        instance[hit] = static.instance[surfel]
        surf_int[hit] = static.intensity[surfel]

    # Step 3: the dynamic meshes (a small scene per scan), only along the rays that can reach
    # them (a cast costs ~0.5 us per ray even when the ray misses everything); the nearer hit
    # wins.
    if len(meshes.triangles):
        verts = kernels.transform_f64(np.asarray(T_map_source, np.float64), meshes.vertices).astype(
            np.float32
        )
        T_vs = np.linalg.inv(T_map_virtual) @ T_map_source
        rays = np.flatnonzero(_rays_near_meshes(meshes, T_vs, sensor).reshape(-1))
        scene = build_scene(verts, meshes.triangles, backend, small=True)
        t, prim, uv = scene.cast(origins[rays], dirs[rays])
        sub = t < best_t[rays]
        hit = rays[sub]
        t, prim, uv = t[sub], prim[sub], uv[sub]
        best_t[hit] = t
        kind[hit] = DYNAMIC
        semantic[hit] = meshes.semantic[prim]
        instance[hit] = meshes.instance[prim]
        # Intensity: barycentric from the triangle's vertices (u, v weight vertices 1 and 2).
        vi = meshes.vertex_intensity[meshes.triangles[prim]]
        u, v = uv[:, 0], uv[:, 1]
        surf_int[hit] = (1 - u - v) * vi[:, 0] + u * vi[:, 1] + v * vi[:, 2]

    # Step 4: returns only within the sensor's range limits.
    valid = (best_t >= sensor.min_range_m) & (best_t <= sensor.max_range_m)
    rng = np.where(valid, best_t, 0.0).astype(np.float32)
    kind[~valid] = MISS
    semantic[~valid] = 0
    instance[~valid] = 0
    surf_int[~valid] = 0
    return VirtualScan(
        rng.reshape(H, W),
        valid.reshape(H, W),
        semantic.reshape(H, W),
        instance.reshape(H, W),
        surf_int.reshape(H, W),
        kind.reshape(H, W),
    )


def _rays_near_meshes(
    meshes: DynamicMeshes, T_virtual_source: np.ndarray, sensor: SensorModel
) -> np.ndarray:
    """(H, W) bool: pixels whose rays can hit a dynamic mesh.

    Each instance's vertices, seen from the virtual sensor, span a range of rows and columns;
    its rectangle, grown by one pixel (a triangle between two vertices can cross a pixel
    neither vertex falls in), bounds the rays that can hit it.
    """
    H, W = sensor.shape
    mask = np.zeros((H, W), bool)
    p = kernels.transform_f64(np.asarray(T_virtual_source, np.float64), meshes.vertices)
    row, col, _ = sensor.project(p)
    row = row.astype(np.int64)
    col = col.astype(np.int64)
    tri_inst = meshes.instance.astype(np.int64) << 8 | meshes.semantic
    vert_inst = np.zeros(len(p), np.int64)
    vert_inst[meshes.triangles.ravel()] = np.repeat(tri_inst, 3)
    for inst in np.unique(tri_inst):
        sel = vert_inst == inst
        r, c = row[sel], col[sel]
        r0, r1 = max(int(r.min()) - 1, 0), min(int(r.max()) + 1, H - 1)
        # Columns wrap: measure them from the instance's first column.
        rel = (c - c[0] + W // 2) % W - W // 2
        c0, c1 = int(rel.min()) - 1 + int(c[0]), int(rel.max()) + 1 + int(c[0])
        cols = np.arange(c0, c1 + 1) % W
        mask[r0 : r1 + 1, cols] = True
    return mask


class SceneCache:
    """Tile scenes of one map kept built (per process), least recently used evicted."""

    def __init__(self, max_tiles: int):
        self.max_tiles = max_tiles
        self._scenes: OrderedDict = OrderedDict()

    def get(self, key, build):
        """The scene under ``key``, built by ``build()`` on a miss."""
        if key in self._scenes:
            self._scenes.move_to_end(key)
            return self._scenes[key]
        # Evict before building: a block scene takes up to a few GB, and building the new one
        # while the old one is still held doubled a worker's peak. (The caller must not hold
        # the old scene either: ``_compute_part`` drops its reference before asking.)
        while self._scenes and len(self._scenes) >= self.max_tiles:
            self._scenes.popitem(last=False)
        scene = build()
        self._scenes[key] = scene
        return scene

    def clear(self) -> None:
        """Drop every scene."""
        self._scenes.clear()


# One scene per process: the trajectory moves on, and a block scene can hold ~5M triangles
# (~110 bytes each in Embree with its vertex and index copies).
_SCENES = SceneCache(1)
# The direct Embree backend's block scenes are instances of per-tile scenes, kept here.
_TILE_SCENES = TileScenes()


def clear_scenes() -> None:
    """Drop every scene this process keeps (block scenes and per-tile scenes)."""
    _SCENES.clear()
    _TILE_SCENES.clear()


WHOLE_MAP = "all"


def scene_block(position: np.ndarray, block_m: float) -> tuple[int, int]:
    """The block of the trajectory a sensor position falls in (scans of a block share a scene).

    Blocks are centred on the map frame's origin (the first sensor position), so a sequence
    does not start on a block corner.
    """
    return int(np.floor(position[0] / block_m + 0.5)), int(np.floor(position[1] / block_m + 0.5))


def tiles_for_block(
    static_map: StaticMap, block: tuple[int, int], block_m: float, reach_m: float
) -> list[int]:
    """The map tiles any ray from within ``block`` can reach (bounds within ``reach_m``)."""
    lo, hi = static_map.bounds()
    if len(lo) == 0:
        return []
    if block == WHOLE_MAP:
        return list(range(len(lo)))
    b_lo = (np.array(block, np.float64) - 0.5) * block_m
    b_hi = b_lo + block_m
    # Horizontal distance between the block's square and each tile's bounds.
    gap = np.maximum(0.0, np.maximum(lo[:, :2] - b_hi, b_lo - hi[:, :2]))
    return np.flatnonzero(np.hypot(gap[:, 0], gap[:, 1]) <= reach_m).tolist()


def block_scene(
    static_map: StaticMap,
    block,
    cfg: RaycastConfig,
    max_range_m: float,
    space: str,
    map_key: str,
) -> StaticScene:
    """The static scene of a block (or ``WHOLE_MAP``): every tile a ray from it can reach.

    With the direct Embree backend a block's scene instances per-tile scenes, kept in this
    process while the next block still reaches them (blocks of a trajectory overlap), so each
    tile is built about once instead of once per block; a whole map is one plain scene.
    """
    ids = tiles_for_block(static_map, block, cfg.scene_block_m, max_range_m + cfg.surfel_max_m)
    per_tile = cfg.backend == "embree" and block != WHOLE_MAP
    if not per_tile:
        _TILE_SCENES.clear()  # a previous map's block tiles (GBs) are not held meanwhile
    return StaticScene.from_tiles(
        static_map.tiles(ids),
        cfg,
        float(static_map.group.attrs["voxel_m"]),
        ids,
        space,
        _TILE_SCENES if per_tile else None,
        map_key,
    )


# --- the cached wrapper --------------------------------------------------------------------------


def raycast_parameters(job: Job) -> dict:
    """The raycast stage's own part of its cache key (the virtual sensor included)."""
    params = {
        "raycast": job.stages.raycast,
        "target": job.require_virtual_sensor().parameters(),
        # Scans per part (the key's name stays, so caches stay valid).
        "chunk_scans": job.part_scans,
    }
    if quad_surfels(job.stages.raycast):
        # The direct backend casts a square surfel as one quad (it was two triangles: a few
        # rays in a million hit another surfel), so its earlier stores are recomputed; the
        # other backends' keys stay as they were.
        params["surfel_faces"] = "quads"
    return params


# The scans reach it through the map and the meshes: the data key is not an input of its own.
STAGE = Stage(
    "raycast",
    VERSION,
    upstream=(POSE_STAGE, MAP_STAGE, MESH_STAGE),
    granularity=PART,
    per_target=True,
    reads_data=False,
    parameters=raycast_parameters,
)


def raycast_spec(job: Job) -> StageSpec:
    """The raycast stage's cache spec (per target) for a sequence."""
    return STAGE.spec(job)


def virtual_poses(job: Job, pose: zarr.Group) -> tuple[np.ndarray, np.ndarray]:
    """Per scan: T_world_virtual (N, 4, 4) and T_out_virtual (N, 4, 4).

    T_out_virtual maps virtual-sensor points into the frame the shards use: the source's
    corrected frame (pose-corrected), or the virtual sensor's own frame (without correction,
    where the virtual sensor sits exactly at the source pose).
    """
    target = job.require_virtual_sensor()
    n = pose["T_world_sensor"].shape[0]
    if target.pose_corrected:
        T_cv = target.T_corrected_virtual()
        return pose["T_world_corrected"][:] @ T_cv, np.repeat(T_cv[None], n, axis=0)
    return pose["T_world_sensor"][:], np.repeat(np.eye(4)[None], n, axis=0)


def _compute_part(job: Job, start: int, stop: int):
    def compute(group: zarr.Group):
        cfg = job.stages.raycast
        sensor = job.require_virtual_sensor().sensor
        H, W = sensor.shape
        pose = open_store(pose_spec(job).path)
        static_map = StaticMap(open_store(map_spec(job).path))
        meshes = PartReader(open_store(mesh_spec(job).path))
        T_world_virtual, T_out_virtual = virtual_poses(job, pose)
        T_world_source = pose["T_world_sensor"][:]
        origin = static_map.origin
        map_key = map_spec(job).key
        n = stop - start
        target = job.require_virtual_sensor()
        keep = None if target.return_keep is None else np.asarray(target.return_keep)
        frames = pose["frame"][:]
        # The part's images are kept in memory and written once (one zarr call per array).
        out = {
            "range": np.zeros((n, H, W), np.float32),
            "semantic": np.zeros((n, H, W), np.uint8),
            "instance": np.zeros((n, H, W), np.uint32),
            "surface_intensity": np.zeros((n, H, W), np.float32),
            "hit_kind": np.zeros((n, H, W), np.uint8),
        }
        for k, i in enumerate(range(start, stop)):
            T_mv = T_world_virtual[i].copy()
            T_mv[:3, 3] -= origin
            T_ms = T_world_source[i].copy()
            T_ms[:3, 3] -= origin
            # Small maps (short sequences) make one scene for the whole sequence.
            small = static_map.n_voxels <= cfg.whole_map_voxels
            block = WHOLE_MAP if small else scene_block(T_mv[:3, 3], cfg.scene_block_m)

            def build(block=block):
                return block_scene(
                    static_map, block, cfg, sensor.max_range_m, job.dataset.label_space, map_key
                )

            static = None  # no reference to the previous scene while the cache may evict it
            static = _SCENES.get((map_key, cfg, sensor.max_range_m, block), build)
            vs = raycast_scan(static, meshes_of_scan(meshes, i), sensor, T_mv, T_ms, cfg.backend)
            if keep is not None:
                vs = apply_return_model(vs, keep, cfg.seed, int(frames[i]))
            out["range"][k] = vs.range_m
            out["semantic"][k] = vs.semantic
            out["instance"][k] = vs.instance
            out["surface_intensity"][k] = vs.surface_intensity
            out["hit_kind"][k] = vs.hit_kind
        # One zarr chunk per part: its readers take whole parts (PartReader), and a chunk per
        # scan costs three times the CPU to write (~1 ms of zarr overhead per chunk).
        c = job.part_scans
        for name, data in out.items():
            write_scans(group, name, data, ("scan", "row", "col"), c)
        T_sv = np.linalg.inv(T_world_source[start:stop]) @ T_world_virtual[start:stop]
        for name, data in (
            ("T_world_virtual", T_world_virtual[start:stop]),
            ("T_source_virtual", T_sv),
            ("T_out_virtual", T_out_virtual[start:stop]),
        ):
            write_scans(group, name, data, ("scan", "i", "j"), c)
        write_scans(group, "frame", pose["frame"][start:stop], ("scan",), c)
        return {"hits": int((out["range"] > 0).sum()), "rays": n * H * W}

    return compute


def run_raycast_part(job: Job, start: int, stop: int) -> None:
    """Compute (or reuse) the virtual scans [start, stop) (a part store)."""
    run_part(raycast_spec(job), start, stop, _compute_part(job, start, stop))


def run_raycast_parts(job: Job, ranges: tuple[tuple[int, int], ...]) -> None:
    """Consecutive parts of a sequence in one process, one after the other.

    Their scans then share this process's scene cache: handed to workers one part at a time,
    parts of one block alternate between workers and each worker builds every block's scene
    (measured on 200 scans with block scenes: 9 builds instead of 5, +48% raycast CPU). Each
    part is written (or skipped) as ``run_raycast_part`` does, so a task killed half-way keeps
    the parts it finished.
    """
    for a, b in ranges:
        run_raycast_part(job, a, b)


def run_raycast(job: Job) -> StageOutput:
    """The raycast stage of a sequence for ``job.virtual_sensor``.

    Its store holds range, semantic, instance, surface_intensity, hit_kind [scan, row, col],
    T_world_virtual, T_source_virtual, T_out_virtual [scan, i, j], frame [scan] and the parts'
    ranges part_start, part_stop [part].
    """
    spec = raycast_spec(job)
    if spec.is_current():
        return cached_stage(spec, lambda g: None)

    def fold(stats):
        hits, rays = sum(s.get("hits", 0) for s in stats), sum(s.get("rays", 0) for s in stats)
        return {"hits": hits, "rays": rays, "hit_ratio": hits / max(rays, 1)}

    return assemble(spec, job.parts(), lambda a, b: _compute_part(job, a, b), fold)


def virtual_scan_of(group: zarr.Group | PartReader, index: int) -> tuple[VirtualScan, dict]:
    """Scan ``index`` of an assembled raycast store (or its PartReader), and its poses."""
    if isinstance(group, PartReader):
        k, chunk = group.part(index)
    else:
        k, chunk = index, group
    rng = chunk["range"][k]
    vs = VirtualScan(
        rng,
        rng > 0,
        chunk["semantic"][k],
        chunk["instance"][k],
        chunk["surface_intensity"][k],
        chunk["hit_kind"][k],
    )
    poses = {
        name: chunk[name][k] for name in ("T_world_virtual", "T_source_virtual", "T_out_virtual")
    }
    poses["frame"] = int(chunk["frame"][k])
    return vs, poses
