"""The static map: a sequence's static points in world coordinates, voxelised, in tiles.

Points of stuff classes and static instances (dynamic ones are meshed per scan instead) within
``max_range_m`` of their sensor are accumulated into voxels of ``voxel_m``: per voxel the mean
position, the mean intensity, the point count and the majority (semantic, instance) label; the
normal comes from PCA over the nearest voxel centres when the voxel's tile is finished.

Memory stays bounded however long the sequence is: voxels live in per-tile hash tables
(``kernels.hash_accumulate``), and the whole trajectory is known up front, so a tile is
finished and emitted as soon as the last scan that can reach it has passed. A tile that will
not be reached again for a while (a loop that comes back later) is parked in a spill store
(by default in memory; the cached wrapper parks on disk). Peak memory is set by the tiles in
reach of one scan, not by the number of scans.

The map frame is the world frame shifted by ``origin`` (the first sensor position), so float32
map coordinates keep millimetre precision far from the world origin.
"""

from __future__ import annotations

import shutil
import uuid
from collections import OrderedDict, deque
from collections.abc import Iterable, Iterator, MutableMapping
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zarr
from scipy.spatial import cKDTree

from adaptlps.preprocess import kernels
from adaptlps.preprocess.cache import StageOutput, StageSpec, cached_stage
from adaptlps.preprocess.config import MapConfig
from adaptlps.preprocess.executor import SerialExecutor
from adaptlps.preprocess.stages.graph import SEQUENCE, Stage
from adaptlps.preprocess.stages.job import Job
from adaptlps.preprocess.stages.poses import STAGE as POSE_STAGE
from adaptlps.preprocess.stages.poses import pose_spec
from adaptlps.preprocess.stages.scans import dynamic_mask, iter_scans, read_ahead
from adaptlps.shared.errors import DataError
from adaptlps.shared.geometry import row_norms
from adaptlps.shared.sensors import SensorModel
from adaptlps.shared.store import TMP_MARK, create_array, open_store, write_array

VERSION = 3
# Per-point values summed in a voxel: x, y, z offset from the voxel corner (metres), intensity.
_F = 4
# A tile not needed for this many scans is parked in the spill store.
PARK_AFTER_SCANS = 50


@dataclass
class MapTile:
    """One finished tile of the static map.

    Attributes:
        ij: (tile_x, tile_y) index; the tile covers [i, i+1) * tile_m in x (likewise y).
        points: (M, 3) float32 mean voxel positions, map frame.
        normal: (M, 3) float32 unit normals, oriented towards the nearest sensor position.
        intensity: (M,) float32 mean intensity.
        semantic: (M,) uint8 majority class.
        instance: (M,) uint32 instance of the majority label.
        count: (M,) uint32 points aggregated.
        spacing: (M,) float32 local voxel spacing (median distance to the nearest voxels).
        gap: (M,) float32 the largest gap around the voxel that its surfel must bridge (across
            the source's rings on a sparse map; see ``kernels.voxel_normals``), or None (maps
            written before it: the spacing).
    """

    ij: tuple[int, int]
    points: np.ndarray
    normal: np.ndarray
    intensity: np.ndarray
    semantic: np.ndarray
    instance: np.ndarray
    count: np.ndarray
    spacing: np.ndarray
    gap: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.points)


@dataclass
class StaticPoints:
    """The static points of one scan, as the map needs them.

    Attributes:
        points: (N, 3) float32, sensor frame.
        intensity: (N,) float32.
        semantic: (N,) uint8.
        instance: (N,) uint32.
        T_map_sensor: (4, 4) float64 pose in the map frame.
    """

    points: np.ndarray
    intensity: np.ndarray
    semantic: np.ndarray
    instance: np.ndarray
    T_map_sensor: np.ndarray


class _Table:
    """A growable open-addressing hash table of (voxel key, panoptic id) entries."""

    def __init__(self, capacity: int = 1 << 12):
        self.kv = np.full(capacity, -1, np.int64)
        self.kp = np.zeros(capacity, np.int64)
        self.count = np.zeros(capacity, np.uint32)
        self.sums = np.zeros((capacity, _F), np.float64)
        self.n = 0

    def reserve(self, extra: int) -> None:
        need = 2 * (self.n + extra)
        cap = len(self.kv)
        if need <= cap:
            return
        while cap < need:
            cap *= 2
        kv, kp, count, sums = self.entries()
        self.__init__(cap)
        self.n = kernels.hash_merge(self.kv, self.kp, self.count, self.sums, 0, kv, kp, count, sums)

    def add(self, kv: np.ndarray, kp: np.ndarray, values: np.ndarray) -> None:
        self.reserve(len(kv))
        self.n = kernels.hash_accumulate(
            self.kv, self.kp, self.count, self.sums, self.n, kv, kp, values
        )

    def merge(self, kv, kp, count, sums) -> None:
        self.reserve(len(kv))
        self.n = kernels.hash_merge(
            self.kv, self.kp, self.count, self.sums, self.n, kv, kp, count, sums
        )

    def entries(self):
        used = self.kv != -1
        return self.kv[used], self.kp[used], self.count[used], self.sums[used]

    @property
    def nbytes(self) -> int:
        return self.kv.nbytes + self.kp.nbytes + self.count.nbytes + self.sums.nbytes


def tile_cover(positions_xy: np.ndarray, reach_m: float, tile_m: float) -> list[np.ndarray]:
    """The tiles each scan can reach: (K_i, 2) int64 tile indices per scan."""
    lo = np.floor((positions_xy - reach_m) / tile_m).astype(np.int64)
    hi = np.floor((positions_xy + reach_m) / tile_m).astype(np.int64)
    cover = []
    for (x0, y0), (x1, y1), p in zip(lo, hi, positions_xy, strict=True):
        ii, jj = np.meshgrid(np.arange(x0, x1 + 1), np.arange(y0, y1 + 1), indexing="ij")
        ij = np.stack([ii.ravel(), jj.ravel()], axis=1)
        # Keep tiles whose rectangle lies within reach of the sensor (not just its bbox).
        nearest = np.clip(p, ij * tile_m, (ij + 1) * tile_m)
        cover.append(ij[np.hypot(*(nearest - p).T) <= reach_m])
    return cover


def aggregate_static_map(
    scans: Iterable[StaticPoints],
    positions: np.ndarray,
    cfg: MapConfig,
    min_range_m: float = 0.0,
    spill: MutableMapping | None = None,
    stats: dict | None = None,
    source_sensor: SensorModel | None = None,
    finish_threads: int = 2,
) -> Iterator[MapTile]:
    """Voxelise the static points of a sequence into tiles, yielding each finished tile.

    A finished tile's voxels (their reduction, normals and gaps: about half the stage's CPU)
    are computed on ``finish_threads`` helper threads while this one goes on voxelising the
    next scans; the kernels release the GIL, so on a sequence that the pipeline maps alone the
    stage uses a second core. The tiles come out in the same order, with the same values.

    Args:
        scans: the sequence's scans in order (static points only), one per row of positions.
        positions: (S, 3) float64 sensor positions in the map frame (the whole trajectory, known
            up front: it decides when a tile is finished).
        cfg: the map parameters.
        min_range_m: points closer to their sensor are left out (ego returns).
        spill: where idle tiles are parked (a dict by default).
        stats: filled with counts (scans, points, voxels, tiles, parked tiles, peak entries).
        source_sensor: the sensor that recorded the scans: its beam table sizes the surfels of
            voxels whose neighbourhood leaves the gap to the next ring open (None: spacing).
        finish_threads: helper threads that finish tiles (0: in this thread). At most one
            tile more than that is being finished or waits to be yielded (memory: a tile's
            records and its voxels).

    Yields:
        MapTile, each once, in a deterministic order.
    """
    spill = {} if spill is None else spill
    stats = {} if stats is None else stats
    v = cfg.voxel_m
    vpt = max(1, int(round(cfg.tile_m / v)))  # voxels per tile edge: tiles align with voxels
    tile_m = vpt * v
    positions = np.asarray(positions, np.float64)
    # A margin of two voxels covers points whose voxel rounds across a tile edge.
    cover = tile_cover(positions[:, :2], cfg.max_range_m + 2 * v, tile_m)
    # Scan indices that reach each tile, in order: when the last has passed the tile is done.
    uses: dict[tuple[int, int], list[int]] = {}
    for i, tiles in enumerate(cover):
        for a, b in tiles.tolist():
            uses.setdefault((a, b), []).append(i)
    open_tiles: dict[tuple[int, int], _Table] = {}
    done: set[tuple[int, int]] = set()
    n_points = peak = parked = 0

    def next_use(tile, i):
        u = uses.get(tile, [])
        k = int(np.searchsorted(u, i, side="right"))
        return u[k] if k < len(u) else None

    pool = (
        ThreadPoolExecutor(finish_threads, thread_name_prefix="map-tiles")
        if finish_threads > 0
        else SerialExecutor()
    )
    # Tiles being finished, in the order they are yielded.
    pending: deque[Future] = deque()
    max_pending = finish_threads + 1

    def finish(tile) -> None:
        table = open_tiles.pop(tile, None) or _Table(16)
        if tile in spill:
            table.merge(*spill.pop(tile))
        done.add(tile)
        if table.n:
            entries = table.entries()
            pending.append(
                pool.submit(_finalize_tile, tile, entries, cfg, positions, source_sensor)
            )

    def finished(wait_above: int) -> Iterator[MapTile]:
        # The finished tiles at the head of the queue; waits while more than wait_above wait.
        while pending and (pending[0].done() or len(pending) > wait_above):
            yield pending.popleft().result()

    try:
        for i, scan in enumerate(scans):
            if i >= len(positions):
                raise ValueError("more scans than positions")
            # Step 1: static points within range -> voxel records grouped by tile (float64
            # before subtracting the voxel corner, so the per-voxel offsets are exact).
            kv, kp, values, tiles, bounds = kernels.voxelize_scan(
                np.asarray(scan.T_map_sensor, np.float64),
                np.asarray(scan.points, np.float32),
                np.asarray(scan.intensity, np.float32),
                np.asarray(scan.semantic, np.uint8),
                np.asarray(scan.instance, np.uint32),
                v,
                vpt,
                min_range_m**2,
                cfg.max_range_m**2,
            )
            n_points += len(kv)
            # Step 2: add each tile's records to its table (records keep the input order within
            # a tile, so the sums depend on nothing but the input).
            for t in range(len(tiles)):
                tile = (int(tiles[t, 0]), int(tiles[t, 1]))
                if tile in done:
                    # Only reachable through a pose outside the precomputed cover (cannot happen
                    # with points within max_range_m): refuse rather than silently drop points.
                    raise RuntimeError(f"map tile {tile} received points after it was finished")
                table = open_tiles.get(tile)
                if table is None:
                    table = open_tiles[tile] = _Table()
                    if tile in spill:
                        table.merge(*spill.pop(tile))
                a, b = bounds[t], bounds[t + 1]
                table.add(kv[a:b], kp[a:b], values[a:b])
            peak = max(peak, sum(t.n for t in open_tiles.values()))
            # Step 3: finish tiles no later scan reaches; park tiles idle for a while.
            for tile in sorted(open_tiles):
                nxt = next_use(tile, i)
                if nxt is None:
                    finish(tile)
                elif nxt > i + PARK_AFTER_SCANS:
                    spill[tile] = open_tiles.pop(tile).entries()
                    parked += 1
            yield from finished(max_pending)
        # Tiles still open or parked: finish them in tile order.
        for tile in sorted(set(open_tiles) | set(spill)):
            finish(tile)
            yield from finished(max_pending)
        yield from finished(0)
    finally:
        # A consumer that stops early (or an error) leaves no thread running.
        pool.shutdown(wait=True, cancel_futures=True)
    stats.update(
        n_scans=len(positions),
        n_points=n_points,
        peak_entries=peak,
        parked_tiles=parked,
        tile_m=tile_m,
    )


def _finalize_tile(
    tile, entries, cfg: MapConfig, positions: np.ndarray, source_sensor=None
) -> MapTile:
    kv, kp, count, sums = entries
    # Step 1: one voxel per key; the label is the panoptic id with most points.
    order = np.lexsort((kp, kv))
    keys, pan, cnt, total = kernels.reduce_voxel_runs(
        kv[order], kp[order], count[order], sums[order]
    )
    order = np.argsort(keys, kind="stable")  # already sorted; keeps the contract explicit
    ijk = kernels.unpack_voxels(keys[order])
    c = cnt[order].astype(np.float64)
    pts = ijk * cfg.voxel_m + total[order, :3] / c[:, None]
    intensity = (total[order, 3] / c).astype(np.float32)
    pan = pan[order]
    normal, spacing, gap = _normals(ijk, pts, cfg, positions, source_sensor)
    return MapTile(
        tile,
        pts.astype(np.float32),
        normal,
        intensity,
        (pan & 0xFF).astype(np.uint8),
        (pan >> 8).astype(np.uint32),
        cnt[order],
        spacing,
        gap,
    )


# Largest neighbourhood of the normals, in voxels (0.5 m at 10 cm voxels).
NORMAL_RADIUS = 5
# The smallest |cos(incidence)| the across-beam footprint divides by (grazing: ~84 deg).
MIN_FOOTPRINT_COS = 0.1


def beam_gap_rad(elevation_rad: np.ndarray, elevations_deg) -> np.ndarray:
    """The source sensor's angle between neighbouring beams at each elevation (radians).

    Args:
        elevation_rad: (M,) elevations of the rays, sensor frame.
        elevations_deg: the sensor's beam table (top first).

    Returns:
        (M,) float64: the gap of the beam pair around each elevation (the nearest pair's
        outside the table; a one-beam sensor: 2 degrees).
    """
    el = np.radians(np.sort(np.asarray(elevations_deg, np.float64)))
    if len(el) < 2:
        return np.full(len(elevation_rad), np.radians(2.0))
    gaps = np.diff(el)
    mids = 0.5 * (el[1:] + el[:-1])
    return np.interp(np.asarray(elevation_rad, np.float64), mids, gaps)


def _normals(
    ijk: np.ndarray, pts: np.ndarray, cfg: MapConfig, positions: np.ndarray, source_sensor=None
):
    """PCA normals, spacing and covering gap of the voxels; normals face the nearest sensor.

    Where the neighbourhood says nothing about the surface (fewer than 3 voxels, or one line
    of voxels: a ring of a sparse map with the next ring out of reach) the surfel faces the
    nearest sensor position instead (a splat: it covers the same solid angle whatever the
    surface's tilt), and its gap is the across-beam footprint of the source sensor there:
    ``r * beam_gap / |cos(incidence)|``, the distance between two of the sensor's rings on the
    surface. Voxels whose sectors are not filled (``kernels.voxel_normals``) take that
    footprint too; without a source sensor they keep the spacing.
    """
    normal, spacing, count, gap, linear = kernels.voxel_normals(
        ijk, pts, cfg.normal_neighbours, NORMAL_RADIUS
    )
    spacing = np.where(np.isfinite(spacing), spacing, NORMAL_RADIUS * cfg.voxel_m)
    # The sensor position nearest each voxel: the view that saw it best (likely, not surely:
    # occlusion is not known here). Sign only for oriented normals (surfels are two-sided).
    _, nearest = cKDTree(positions).query(pts)
    view = positions[nearest] - pts
    rng = np.maximum(row_norms(view), 1e-9)
    view /= rng[:, None]
    normal[linear] = view[linear]
    flip = (normal * view).sum(axis=1) < 0
    normal[flip] *= -1
    open_gap = ~np.isfinite(gap)
    if source_sensor is not None:
        # Elevation of the ray from the sensor to the voxel (level sensor frame: tilts of a few
        # degrees move the beam table by less than a beam gap).
        el = np.arcsin(np.clip(-view[:, 2], -1.0, 1.0))
        cos_i = np.maximum(np.abs((normal * view).sum(axis=1)), MIN_FOOTPRINT_COS)
        footprint = rng * beam_gap_rad(el, source_sensor.elevations_deg) / cos_i
        gap = np.where(open_gap, footprint, gap)
    else:
        gap = np.where(open_gap, spacing, gap)
    gap = np.maximum(gap, spacing)
    return normal.astype(np.float32), spacing.astype(np.float32), gap.astype(np.float32)


# --- the cached wrapper --------------------------------------------------------------------------


class DiskSpill(MutableMapping):
    """Parked tiles as .npz files in a folder (deleted with ``close``)."""

    def __init__(self, folder: Path):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self._keys: set = set()

    def _file(self, tile) -> Path:
        return self.folder / f"{tile[0]}_{tile[1]}.npz"

    def __setitem__(self, tile, entries):
        kv, kp, count, sums = entries
        np.savez(self._file(tile), kv=kv, kp=kp, count=count, sums=sums)
        self._keys.add(tile)

    def __getitem__(self, tile):
        if tile not in self._keys:
            raise KeyError(tile)
        with np.load(self._file(tile)) as f:
            return f["kv"], f["kp"], f["count"], f["sums"]

    def __delitem__(self, tile):
        self._keys.remove(tile)
        self._file(tile).unlink()

    def __iter__(self):
        return iter(sorted(self._keys))

    def __len__(self):
        return len(self._keys)

    def __contains__(self, tile):
        return tile in self._keys

    def close(self):
        """Delete the folder and everything parked in it."""
        shutil.rmtree(self.folder, ignore_errors=True)


def check_poses(job: Job, T_world: np.ndarray, frame: np.ndarray) -> None:
    """Refuse a sequence whose poses cannot place its scans in one world."""
    # A reader without pose files gives identity poses; a sequence whose every pose is the
    # identity has, in effect, no poses (the static map would pile every scan onto one spot).
    if len(T_world) > 1 and np.allclose(T_world, np.eye(4)[None], atol=1e-9):
        raise DataError(job.where(), "sequence has no poses (every pose is the identity)")
    bad = ~np.isfinite(T_world).all(axis=(1, 2))
    if bad.any():
        raise DataError(job.where(int(frame[np.argmax(bad)])), "pose is not finite")


def map_parameters(job: Job) -> dict:
    """The map stage's own part of its cache key."""
    return {
        "map": job.stages.map,
        "min_range_m": _min_range(job),
        # Its beam table sizes the surfels of sparse stretches (the voxels' ``gap``).
        "source_sensor": job.dataset.sensor.to_dict(),
    }


STAGE = Stage(
    "map", VERSION, upstream=(POSE_STAGE,), granularity=SEQUENCE, parameters=map_parameters
)


def map_spec(job: Job) -> StageSpec:
    """The map stage's cache spec for a sequence."""
    return STAGE.spec(job)


def _min_range(job: Job) -> float:
    m = job.stages.map.min_range_m
    return float(job.dataset.sensor.min_range_m if m is None else m)


TILE_FIELDS = (
    ("points", np.float32, 3),
    ("normal", np.float32, 3),
    ("intensity", np.float32, None),
    ("semantic", np.uint8, None),
    ("instance", np.uint32, None),
    ("count", np.uint32, None),
    ("spacing", np.float32, None),
    ("gap", np.float32, None),
)
_ROWS_PER_CHUNK = 1 << 17
# Most voxels ``StaticMap.tiles`` reads at once (~45 MB over every tile field).
READ_VOXELS = 1 << 20


def write_static_map(
    group: zarr.Group,
    scans: Iterable[StaticPoints],
    positions: np.ndarray,
    origin: np.ndarray,
    cfg: MapConfig,
    min_range_m: float,
    spill_dir: Path,
    source_sensor: SensorModel | None = None,
) -> dict:
    """Aggregate a sequence's static points and write the map's arrays into ``group``.

    Idle tiles are parked in ``spill_dir`` (deleted at the end). Returns the map statistics.
    """
    arrays = {
        name: create_array(
            group,
            name,
            (0, width) if width else (0,),
            dtype,
            ("voxel", "xyz") if width else ("voxel",),
            (_ROWS_PER_CHUNK, width) if width else (_ROWS_PER_CHUNK,),
        )
        for name, dtype, width in TILE_FIELDS
    }
    tiles, counts, lo, hi = [], [], [], []
    stats: dict = {}
    spill = DiskSpill(spill_dir)
    # Tiles are buffered and appended in blocks: every append rewrites a partial chunk.
    buffer: list[MapTile] = []

    def flush():
        for name, _, _ in TILE_FIELDS:
            arrays[name].append(np.concatenate([getattr(t, name) for t in buffer]), axis=0)
        buffer.clear()

    try:
        for tile in aggregate_static_map(
            scans, positions, cfg, min_range_m, spill, stats, source_sensor
        ):
            buffer.append(tile)
            tiles.append(tile.ij)
            counts.append(len(tile))
            lo.append(tile.points.min(axis=0))
            hi.append(tile.points.max(axis=0))
            if sum(len(t) for t in buffer) >= 8 * _ROWS_PER_CHUNK:
                flush()
        if buffer:
            flush()
    finally:
        spill.close()
    write_array(group, "tile_ij", np.array(tiles, np.int64).reshape(-1, 2), ("tile", "ij"))
    write_array(group, "tile_offset", np.r_[0, np.cumsum(counts)].astype(np.int64), ("tile_edge",))
    write_array(group, "tile_lo", np.array(lo, np.float32).reshape(-1, 3), ("tile", "xyz"))
    write_array(group, "tile_hi", np.array(hi, np.float32).reshape(-1, 3), ("tile", "xyz"))
    write_array(group, "positions", np.asarray(positions, np.float64), ("scan", "xyz"))
    group.attrs.update(
        {"origin": np.asarray(origin).tolist(), "voxel_m": cfg.voxel_m, "tile_m": stats["tile_m"]}
    )
    return {**stats, "n_voxels": int(sum(counts)), "n_tiles": len(tiles)}


def run_map(job: Job) -> StageOutput:
    """The static map of a sequence (needs the pose stage).

    Arrays (voxels sorted by tile): points, normal, intensity, semantic, instance, count,
    spacing [voxel...]; tile_ij [tile, 2], tile_offset [tile_edge], tile_lo / tile_hi [tile, 3]
    (bounds of the voxel centres), positions [scan, 3] (sensor positions, map frame). Attrs:
    origin (world position of the map frame's origin), voxel_m, tile_m.
    """
    spec = map_spec(job)
    if spec.is_current():
        return cached_stage(spec, lambda g: None)
    pose = open_store(pose_spec(job).path)
    T_world = pose["T_world_sensor"][:]
    check_poses(job, T_world, pose["frame"][:])
    origin = T_world[0, :3, 3].copy()
    T_map = T_world.copy()
    T_map[:, :3, 3] -= origin
    cfg = job.stages.map
    space = job.dataset.label_space

    def scans():
        reader = job.reader(rings=False)
        for i, scan in iter_scans(reader, 0, job.n_scans, job.dataset.name, job.sequence):
            static = ~dynamic_mask(scan, cfg.dynamic, space)
            yield StaticPoints(
                scan.points[static],
                scan.intensity[static],
                scan.semantic[static],
                scan.instance[static],
                T_map[i],
            )

    def compute(group: zarr.Group):
        spill = Path(group.store.root).with_name(
            f"{spec.path.name}{TMP_MARK}spill-{uuid.uuid4().hex[:8]}"
        )
        return write_static_map(
            group,
            read_ahead(scans()),
            T_map[:, :3, 3],
            origin,
            cfg,
            _min_range(job),
            spill,
            job.dataset.sensor,
        )

    return cached_stage(spec, compute)


class StaticMap:
    """A finished map store, read tile by tile (the last ``cache_tiles`` tiles kept decoded)."""

    def __init__(self, group: zarr.Group, cache_tiles: int = 64):
        self.group = group
        self._offset = group["tile_offset"][:]
        self._ij = group["tile_ij"][:]
        self._cache: OrderedDict = OrderedDict()
        self.cache_tiles = cache_tiles

    @property
    def n_voxels(self) -> int:
        """Voxels in the whole map."""
        return int(self._offset[-1]) if len(self._offset) else 0

    @property
    def origin(self) -> np.ndarray:
        """(3,) world position of the map frame's origin."""
        return np.asarray(self.group.attrs["origin"], np.float64)

    @property
    def tile_ij(self) -> np.ndarray:
        """(T, 2) tile indices."""
        return self._ij

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(T, 3) lower and upper corners of each tile's voxel centres."""
        return self.group["tile_lo"][:], self.group["tile_hi"][:]

    def tile(self, k: int) -> MapTile:
        """Tile number ``k`` (in storage order)."""
        return self.tiles([k])[0]

    def tiles(self, ids) -> list[MapTile]:
        """Tiles ``ids`` (storage order numbers), in that order.

        Consecutive tiles not decoded yet are read together, one zarr read per array for up
        to ``READ_VOXELS`` voxels: read one by one, each tile decoded its chunks again (a
        chunk holds 131k voxels, a tile of a single scan ~70k), and a block scene's 20-odd
        tiles took a tenth of a second each.
        """
        ids = [int(k) for k in ids]
        out = {k: self._cache[k] for k in ids if k in self._cache}
        todo = sorted(set(ids) - set(out))
        runs: list[list[int]] = []
        for k in todo:
            if (
                runs
                and runs[-1][-1] == k - 1
                and int(self._offset[k + 1] - self._offset[runs[-1][0]]) <= READ_VOXELS
            ):
                runs[-1].append(k)
            else:
                runs.append([k])
        for run in runs:
            a, b = int(self._offset[run[0]]), int(self._offset[run[-1] + 1])
            data = [self.group[name][a:b] for name, _, _ in TILE_FIELDS]
            for k in run:
                lo, hi = int(self._offset[k]) - a, int(self._offset[k + 1]) - a
                ij = (int(self._ij[k, 0]), int(self._ij[k, 1]))
                # Copies: a cached tile must not keep its whole run's arrays alive.
                one = len(run) == 1
                out[k] = MapTile(ij, *(x if one else x[lo:hi].copy() for x in data))
        for k in ids:
            self._cache[k] = out[k]
            self._cache.move_to_end(k)
        while len(self._cache) > self.cache_tiles:
            self._cache.popitem(last=False)
        return [out[k] for k in ids]
