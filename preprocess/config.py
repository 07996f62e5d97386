"""The pipeline's configuration: a frozen dataclass per stage, read from ``pipelines.toml``.

``pipelines.toml`` declares datasets (format, root, sensor, split), custom sensors, source ->
target pairs and the parameters of each stage::

    default_pair = "kitti-to-nuscenes"
    [run]           cache_dir, shards_dir, workers, part_scans
    [datasets.NAME] format, root, sensor, split = {train = [...], val = [...]}, options = {...},
                    ground_truth (synthetic worlds), label_space
    [sensors.NAME]  a custom sensor (see adaptlps.shared.sensors.sensor_from_table)
    [pairs.NAME]    source, target, and optional per-pair stage tables ([pairs.NAME.raycast])
    [pose] [map] [mesh] [raycast] [intensity] [shards]   stage parameters

Unknown keys, wrong types and settings that contradict each other raise ConfigError naming the
file, the table and the key (tables are read by ``adaptlps.shared.config.from_table``). Relative
paths are relative to the TOML file's folder. Renamed keys still work under their old names, with
a warning: ``[run] chunk_scans`` is ``part_scans``, ``[pose] target_height_m`` is
``corrected_height_m``.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, ClassVar

from adaptlps.preprocess.datasets import READERS
from adaptlps.shared import labels
from adaptlps.shared.config import check_keys, from_table, read_toml
from adaptlps.shared.errors import ConfigError
from adaptlps.shared.sensors import SensorModel, load_sensor

# Derived from their registries: a new reader or label space is one line there, not here.
FORMATS = tuple(READERS)
LABEL_SPACES = tuple(labels.LABEL_SPACES)


def _positive(table: str, **values: float) -> None:
    for name, value in values.items():
        if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
            raise ConfigError(f"[{table}] {name} must be a positive number, got {value!r}")


def _choice(table: str, name: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ConfigError(f"[{table}] {name} must be one of {list(choices)}, got {value!r}")


def _renamed_attribute(cls, old: str, new: str) -> None:
    # Code that still reads the old attribute name keeps working while it is being updated.
    def getter(self):
        warnings.warn(
            f"{cls.__name__}.{old} is deprecated; use {cls.__name__}.{new}",
            DeprecationWarning,
            stacklevel=2,
        )
        return getattr(self, new)

    setattr(cls, old, property(getter, doc=f"Deprecated name of ``{new}``."))


@dataclass(frozen=True)
class PoseConfig:
    """Pose correction (paper III-A.1): RANSAC road plane, level the sensor, fixed height.

    Attributes:
        corrected_height_m: height of the corrected sensor above the road plane (the canonical
            frame every corrected scan is expressed in). Formerly ``target_height_m``, a name
            that clashed with ``[raycast] target_height_m``, the virtual sensor's mount height.
        max_normal_angle_deg: largest angle between the plane normal and the sensor's +Z.
        distance_threshold_m: RANSAC inlier distance.
        refine_threshold_m: inlier distance of the final least-squares refits (tighter, so
            curbs and sidewalks do not tilt the plane); >= distance_threshold_m: no refit.
        iterations: RANSAC hypotheses per scan.
        max_points: candidate points are subsampled to this many.
        below_m: only points at least this far below the sensor are candidates.
        max_radius_m: only points within this horizontal radius are candidates.
        min_inliers: fewer inliers: no plausible plane.
        below_weight: a RANSAC hypothesis scores its inliers less this many times the points
            below it (the road is the lowest extensive surface; see
            ``adaptlps.shared.estimation.fit_road_plane``); 0: inliers only.
        min_inlier_ratio: a plane whose support (``estimate_road_plane``: the share of the
            candidate points in its band, less those in the band above it) is smaller is
            implausible: a horizontal slice through walls has 0, real streets 0.19-0.58
            (PandaSet 002, SemanticKITTI 00), the synthetic urban PandaSet street 0.04-0.21.
        min_height_m, max_height_m: a plane outside this height below the sensor is implausible.
        max_height_deviation_m: a plane more than this far from the sequence's median height is
            implausible (it fitted a sidewalk, a car roof, ...).
        seed: RANSAC seed; scan ``frame`` uses ``seed + frame``.
        refine_planar_poses: where a format's poses are 2-D (nuScenes' ego_pose: z = 0, no roll
            or pitch), give each scan the height, roll and pitch its road plane measures
            (``poses.refine_planar_poses``): the static map is then built from scans whose
            body motion is undone instead of smeared in.
    """

    DEPRECATED_KEYS: ClassVar[dict[str, str]] = {"target_height_m": "corrected_height_m"}

    # Serialised under its old name, so that pose cache keys (and every key downstream) and the
    # stores' parameters attrs stay as they were: existing caches stay valid.
    corrected_height_m: float = field(default=1.75, metadata={"json_name": "target_height_m"})
    max_normal_angle_deg: float = 10.0
    distance_threshold_m: float = 0.1
    refine_threshold_m: float = 0.04
    iterations: int = 200
    max_points: int = 3000
    below_m: float = 0.3
    max_radius_m: float = 40.0
    min_inliers: int = 50
    below_weight: float = 1.0
    min_inlier_ratio: float = 0.02
    min_height_m: float = 0.3
    max_height_m: float = 5.0
    max_height_deviation_m: float = 0.3
    seed: int = 0
    refine_planar_poses: bool = True

    def __post_init__(self):
        _positive(
            "pose",
            corrected_height_m=self.corrected_height_m,
            max_normal_angle_deg=self.max_normal_angle_deg,
            distance_threshold_m=self.distance_threshold_m,
            refine_threshold_m=self.refine_threshold_m,
            iterations=self.iterations,
            max_points=self.max_points,
            max_radius_m=self.max_radius_m,
            min_inliers=self.min_inliers,
            max_height_m=self.max_height_m,
            max_height_deviation_m=self.max_height_deviation_m,
        )
        if not 0 <= self.min_inlier_ratio < 1:
            raise ConfigError("[pose] min_inlier_ratio must lie in [0, 1)")
        if self.below_weight < 0:
            raise ConfigError("[pose] below_weight must be >= 0")
        if self.max_normal_angle_deg >= 90:
            raise ConfigError("[pose] max_normal_angle_deg must be below 90")
        if not 0 <= self.min_height_m < self.max_height_m:
            raise ConfigError("[pose] need 0 <= min_height_m < max_height_m")


@dataclass(frozen=True)
class MapConfig:
    """The static map: stuff and static instances of a sequence, voxelised in tiles.

    Attributes:
        voxel_m: voxel edge length.
        tile_m: tile edge length (x and y); tiles are the unit of storage and of ray casting.
        max_range_m: points farther from their sensor are left out (sparse, noisy).
        min_range_m: points closer are left out (ego-vehicle returns); None: the sensor's.
        normal_neighbours: voxels used for each normal (PCA of the nearest voxel centres).
        dynamic: which instances are dynamic (meshed per scan, kept out of the map):
            "moving" uses the moving flag (scans without one: every thing instance),
            "things" every thing instance.
    """

    voxel_m: float = 0.1
    tile_m: float = 50.0
    max_range_m: float = 80.0
    min_range_m: float | None = None
    normal_neighbours: int = 8
    dynamic: str = "moving"

    def __post_init__(self):
        _positive(
            "map",
            voxel_m=self.voxel_m,
            tile_m=self.tile_m,
            max_range_m=self.max_range_m,
            normal_neighbours=self.normal_neighbours,
        )
        _choice("map", "dynamic", self.dynamic, ("moving", "things"))
        if self.tile_m < 10 * self.voxel_m:
            raise ConfigError("[map] tile_m must be at least 10 voxels (tile_m >= 10 * voxel_m)")
        if self.normal_neighbours < 3:
            raise ConfigError("[map] normal_neighbours must be at least 3")
        if self.min_range_m is not None and not 0 <= self.min_range_m < self.max_range_m:
            raise ConfigError("[map] need 0 <= min_range_m < max_range_m")


@dataclass(frozen=True)
class MeshConfig:
    """Meshes of dynamic instances: 2D Delaunay in (azimuth, elevation), lifted to 3D.

    A triangle is removed when it bridges a depth gap: its vertex ranges differ by more than
    ``max(depth_gap_m, depth_gap_ratio * range)``, or an edge is longer than
    ``max_edge_m + max_edge_per_m * range``.

    Attributes:
        depth_gap_m, depth_gap_ratio: the depth-gap limit.
        max_edge_m, max_edge_per_m: the edge-length limit.
        min_points: instances with fewer points get no mesh.
        max_instance_points: larger instances are meshed from a seeded subsample of this many
            points (an object beside the sensor brings tens of thousands).
        densify_per_m2: uniform samples per square metre of mesh (0 = no densification); the
            samples join the source points of the intensity regression.
        seed: sampling seed; scan ``frame`` uses ``seed + frame``.
    """

    depth_gap_m: float = 0.3
    depth_gap_ratio: float = 0.05
    max_edge_m: float = 0.4
    max_edge_per_m: float = 0.03
    min_points: int = 3
    max_instance_points: int = 8000
    densify_per_m2: float = 0.0
    seed: int = 0

    def __post_init__(self):
        _positive(
            "mesh",
            depth_gap_m=self.depth_gap_m,
            max_edge_m=self.max_edge_m,
            min_points=self.min_points,
            max_instance_points=self.max_instance_points,
        )
        if self.depth_gap_ratio < 0 or self.max_edge_per_m < 0 or self.densify_per_m2 < 0:
            raise ConfigError("[mesh] depth_gap_ratio, max_edge_per_m, densify_per_m2 must be >= 0")
        if self.min_points < 3:
            raise ConfigError("[mesh] min_points must be at least 3 (a triangle)")


RETURN_MODELS = ("estimated", "ego", "off")  # [raycast] return_model


@dataclass(frozen=True)
class RaycastConfig:
    """Ray casting of the target sensor into the static map (surfels) and dynamic meshes.

    Attributes:
        backend: "embree" (Embree called directly, the fastest), "open3d" (its
            RaycastingScene) or "embreex"; the same hits up to ties between coincident surfels.
        surfel_shape: "square" (two triangles; one quad with the direct Embree backend) or
            "triangle" (one triangle: half the scene build of two, more overhang).
        target_height_m: the virtual sensor's mounting height above the road: "estimated" (from
            the target dataset's pose stage), "sensor" (the sensor's nominal mounting height) or
            a number of metres. Not ``[pose] corrected_height_m``, the corrected frame's height.
        target_tilt: "estimated" (median road normal of the target dataset), "sensor" (the
            sensor's roll_deg/pitch_deg) or "level".
        surfel_scale: a surfel's half-size is ``surfel_scale`` times the local spacing of the
            map's voxels (distance to the neighbours), clamped to [surfel_min_m, surfel_max_m].
        surfel_min_m: smallest half-size; None: 0.75 * map.voxel_m.
        surfel_max_m: largest half-size.
        thing_surfel_factor: surfels of thing classes are this much smaller (sharper object
            silhouettes; objects are near and densely sampled).
        scene_block_m: scans whose sensor lies in one square of this size share one scene (of
            every map tile within the sensor's range of the square).
        whole_map_voxels: maps with at most this many voxels (short sequences) make a single
            scene for the whole sequence instead.
        return_model: "estimated": drop virtual returns where the target sensor does not
            return (its ego body, dark road), with the per-pixel keep probability estimated
            from the target's training scans (``stages.returns``); "ego": drop only where the
            target (nearly) never returns, its ego-body hole; "off": ideal virtual scans.
        return_model_bins: column bins of the return model (per row).
        return_model_scans: the target scans it is estimated from (at most; evenly spaced).
        seed: the return model's draws; scan ``frame`` uses ``(seed, frame)``.
    """

    backend: str = "embree"
    surfel_shape: str = "square"
    target_height_m: float | str = "estimated"
    target_tilt: str = "estimated"
    surfel_scale: float = 0.6
    surfel_min_m: float | None = None
    surfel_max_m: float = 0.4
    thing_surfel_factor: float = 0.7
    scene_block_m: float = 40.0
    whole_map_voxels: int = 3_000_000
    return_model: str = "estimated"
    return_model_bins: int = 64
    return_model_scans: int = 200
    seed: int = 0

    def __post_init__(self):
        _choice("raycast", "backend", self.backend, ("embree", "open3d", "embreex"))
        _choice("raycast", "return_model", self.return_model, RETURN_MODELS)
        _positive(
            "raycast",
            return_model_bins=self.return_model_bins,
            return_model_scans=self.return_model_scans,
        )
        _choice("raycast", "surfel_shape", self.surfel_shape, ("square", "triangle"))
        _choice("raycast", "target_tilt", self.target_tilt, ("estimated", "sensor", "level"))
        if isinstance(self.target_height_m, str):
            _choice("raycast", "target_height_m", self.target_height_m, ("estimated", "sensor"))
        else:
            _positive("raycast", target_height_m=self.target_height_m)
        _positive(
            "raycast",
            surfel_scale=self.surfel_scale,
            surfel_max_m=self.surfel_max_m,
            thing_surfel_factor=self.thing_surfel_factor,
            scene_block_m=self.scene_block_m,
            whole_map_voxels=self.whole_map_voxels,
        )
        if self.surfel_min_m is not None:
            _positive("raycast", surfel_min_m=self.surfel_min_m)
            if self.surfel_min_m > self.surfel_max_m:
                raise ConfigError("[raycast] surfel_min_m exceeds surfel_max_m")


@dataclass(frozen=True)
class IntensityConfig:
    """Intensity of virtual points: k-NN inverse-distance regression over the source points.

    Attributes:
        k: neighbours (3 in the paper).
        max_distance_m: neighbours farther away are ignored; a hit without any takes the
            intensity of the map surfel (or mesh) it hit.
        eps_m: added to distances (an exact hit does not divide by zero).
        neighbours: "image" (search the source image's cells around each hit: fast) or
            "kdtree" (exact k-NN, scipy cKDTree).
        window_rows, window_cols: half-size of the "image" search window in source pixels.
    """

    k: int = 3
    max_distance_m: float = 0.5
    eps_m: float = 1e-3
    neighbours: str = "image"
    window_rows: int = 1
    window_cols: int = 1

    def __post_init__(self):
        _positive("intensity", k=self.k, max_distance_m=self.max_distance_m, eps_m=self.eps_m)
        _choice("intensity", "neighbours", self.neighbours, ("image", "kdtree"))
        if self.window_rows < 0 or self.window_cols < 0:
            raise ConfigError("[intensity] window_rows and window_cols must be >= 0")


@dataclass(frozen=True)
class ShardsConfig:
    """Shard stores (DESIGN.md section 5).

    Attributes:
        scans_per_chunk: scans per zarr chunk.
        uncorrected: also write every store without pose correction (for the ablation).
    """

    scans_per_chunk: int = 1
    uncorrected: bool = False

    def __post_init__(self):
        _positive("shards", scans_per_chunk=self.scans_per_chunk)


@dataclass(frozen=True)
class RunConfig:
    """Where results go and how work fans out.

    Attributes:
        cache_dir: stage outputs, ``cache/<dataset>/<sequence>/<stage>.zarr``.
        shards_dir: shard stores.
        workers: processes of the local pool (1: run in this process).
        part_scans: scans per part, the task of the per-scan stages (mesh, raycast, intensity).
            Formerly ``chunk_scans`` ("chunk" is a zarr chunk: ``[shards] scans_per_chunk``).
    """

    DEPRECATED_KEYS: ClassVar[dict[str, str]] = {"chunk_scans": "part_scans"}

    cache_dir: Path = Path("cache")
    shards_dir: Path = Path("shards")
    workers: int = 2
    part_scans: int = 25

    def __post_init__(self):
        _positive("run", workers=self.workers, part_scans=self.part_scans)


_renamed_attribute(PoseConfig, "target_height_m", "corrected_height_m")
_renamed_attribute(RunConfig, "chunk_scans", "part_scans")


@dataclass(frozen=True)
class DatasetConfig:
    """One dataset entry.

    Attributes:
        name: the entry's name (``[datasets.NAME]``), used in cache and shard paths.
        format: reader format (a key of ``adaptlps.preprocess.datasets.READERS``).
        root: dataset root folder.
        sensor: its sensor model.
        splits: split name -> sequence names (a tuple), or a string: "all", "last" (the last
            sequence, when there are at least two), "rest" (what no other split takes), or a
            split name of the reader ("train", "valid"); empty (no ``split`` key): the reader's
            official splits. Sequences without labels only ever go to a split named "test"
            (``adaptlps.preprocess.datasets.resolve_splits``).
        options: extra keyword arguments of the reader.
        ground_truth: the synthetic world's ground-truth store, if any.
        label_space: a label space of ``adaptlps.shared.labels.LABEL_SPACES``.
    """

    name: str
    format: str
    root: Path
    sensor: SensorModel
    splits: dict[str, tuple[str, ...] | str] = field(default_factory=dict)
    options: dict[str, Any] = field(default_factory=dict)
    ground_truth: Path | None = None
    label_space: str = "challenge16"

    def __hash__(self) -> int:
        return hash((self.name, self.format, str(self.root)))


@dataclass(frozen=True)
class PairConfig:
    """A source -> target pair and its (possibly overridden) stage parameters."""

    name: str
    source: str
    target: str
    stages: StageConfigs


@dataclass(frozen=True)
class StageConfigs:
    """The parameters of every stage."""

    pose: PoseConfig = field(default_factory=PoseConfig)
    map: MapConfig = field(default_factory=MapConfig)
    mesh: MeshConfig = field(default_factory=MeshConfig)
    raycast: RaycastConfig = field(default_factory=RaycastConfig)
    intensity: IntensityConfig = field(default_factory=IntensityConfig)
    shards: ShardsConfig = field(default_factory=ShardsConfig)


# Stage table name -> its config class ([pose] -> PoseConfig, ...), from StageConfigs' fields.
STAGE_TABLES = {f.name: type(f.default_factory()) for f in fields(StageConfigs)}


@dataclass(frozen=True)
class PipelineConfig:
    """Everything ``pipelines.toml`` declares.

    Attributes:
        path: the TOML file (None when built in code).
        run: output folders and parallelism.
        datasets: by name.
        pairs: by name.
        stages: the default stage parameters.
        default_pair: the pair ``virtual-scans`` uses without arguments.
        sensors: custom sensor tables by name.
    """

    path: Path | None
    run: RunConfig
    datasets: dict[str, DatasetConfig]
    pairs: dict[str, PairConfig]
    stages: StageConfigs
    default_pair: str | None = None
    sensors: dict[str, dict] = field(default_factory=dict)

    def dataset(self, name: str) -> DatasetConfig:
        """A dataset entry by name; ConfigError listing the known ones."""
        try:
            return self.datasets[name]
        except KeyError:
            raise ConfigError(
                f"unknown dataset {name!r}"
                + (f" in {self.path}" if self.path else "")
                + f"; known: {sorted(self.datasets)}"
            ) from None

    def pair(self, name: str | None = None) -> PairConfig:
        """A pair by name (default: ``default_pair``)."""
        name = name or self.default_pair
        if name is None:
            raise ConfigError("no pair given and no default_pair in the configuration")
        try:
            return self.pairs[name]
        except KeyError:
            raise ConfigError(f"unknown pair {name!r}; known: {sorted(self.pairs)}") from None

    def pair_for(self, source: str, target: str) -> PairConfig:
        """The declared pair source -> target, or an ad-hoc one with the default parameters."""
        self.dataset(source)
        self.dataset(target)
        for pair in self.pairs.values():
            if pair.source == source and pair.target == target:
                return pair
        return _make_pair(f"{source}-to-{target}", source, target, self.stages)

    def with_run(self, **changes) -> PipelineConfig:
        """A copy with some [run] settings changed (e.g. from the command line)."""
        return replace(self, run=replace(self.run, **changes))


def _make_pair(name: str, source: str, target: str, stages: StageConfigs) -> PairConfig:
    if source == target:
        raise ConfigError(f"pair {name!r}: source and target are the same dataset {source!r}")
    return PairConfig(name, source, target, stages)


# --- reading -------------------------------------------------------------------------------------


def _stage_configs(tables: dict, where: str, base: StageConfigs, file) -> StageConfigs:
    # The stage tables of the top level (where "") or of a pair (where "pairs.NAME").
    present = {name: tables[name] for name in STAGE_TABLES if name in tables}
    stages = from_table(StageConfigs, present, where=where, file=file, base=base)
    _check_stages(stages, f"{where}." if where else "")
    return stages


def _check_stages(stages: StageConfigs, where: str) -> None:
    # Settings that are each valid but contradict each other.
    if (
        stages.raycast.surfel_min_m is None
        and 0.75 * stages.map.voxel_m > stages.raycast.surfel_max_m
    ):
        raise ConfigError(
            f"[{where}raycast] surfel_max_m {stages.raycast.surfel_max_m} is smaller than the "
            f"smallest surfel (0.75 * map.voxel_m = {0.75 * stages.map.voxel_m})"
        )
    if stages.map.min_range_m is not None and stages.map.min_range_m >= stages.map.max_range_m:
        raise ConfigError(f"[{where}map] min_range_m must be below max_range_m")


# [benchmark] belongs to adaptlps.bench (make benchmark), which checks it itself.
_TOP_KEYS = {"default_pair", "run", "datasets", "sensors", "pairs", "benchmark", *STAGE_TABLES}
_DATASET_KEYS = {"format", "root", "sensor", "split", "options", "ground_truth", "label_space"}
_PAIR_KEYS = {"source", "target", *STAGE_TABLES}


def load_config(path: str | Path | None = None) -> PipelineConfig:
    """Read ``pipelines.toml``.

    Args:
        path: the file; None: ``pipelines.toml`` in the current folder, else the packaged
            checkout's.

    Raises:
        ConfigError: a missing or invalid file, unknown keys, wrong types, contradictions.
    """
    path = _find_config(path)
    return parse_config(read_toml(path), path)


def _find_config(path: str | Path | None) -> Path:
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"{path}: configuration file not found")
        return path
    for candidate in (
        Path.cwd() / "pipelines.toml",
        Path(__file__).resolve().parents[1] / "pipelines.toml",
    ):
        if candidate.is_file():
            return candidate
    raise ConfigError("no pipelines.toml in the current folder; pass --config FILE")


def parse_config(data: dict, path: Path | None = None) -> PipelineConfig:
    """Build the configuration from parsed TOML (``path`` anchors relative paths).

    Raises:
        ConfigError: one line naming the file (when ``path`` is given), the table and the key.
    """
    try:
        return _parse(data, path)
    except ConfigError as err:
        text = str(err)
        if path is not None and not text.startswith(f"{path}:"):
            raise ConfigError(f"{path}: {text}") from None
        raise


def _parse(data: dict, path: Path | None) -> PipelineConfig:
    base_dir = path.resolve().parent if path is not None else Path.cwd()
    unknown = sorted(set(data) - _TOP_KEYS)
    if unknown:
        raise ConfigError(f"{path or 'config'}: unknown top-level key(s) {unknown}")

    run = from_table(RunConfig, data.get("run", {}), where="run", file=path)
    run = replace(
        run,
        cache_dir=_anchor(base_dir, run.cache_dir),
        shards_dir=_anchor(base_dir, run.shards_dir),
    )
    sensors = data.get("sensors", {})
    for name, table in sensors.items():
        if not isinstance(table, dict):
            raise ConfigError(f"[sensors.{name}] must be a table")
        load_sensor(name, sensors)  # validate now: a sensor with no beams fails here

    datasets = {
        name: _dataset(name, table, sensors, base_dir)
        for name, table in data.get("datasets", {}).items()
    }
    stages = _stage_configs(data, "", StageConfigs(), path)

    pairs = {}
    for name, table in data.get("pairs", {}).items():
        where = f"pairs.{name}"
        if not isinstance(table, dict):
            raise ConfigError(f"[{where}] must be a table")
        check_keys(table, _PAIR_KEYS, where=where)
        for key in ("source", "target"):
            if key not in table:
                raise ConfigError(f"[{where}] needs {key!r}")
            if table[key] not in datasets:
                raise ConfigError(
                    f"[{where}] {key} {table[key]!r} is not a dataset; known: {sorted(datasets)}"
                )
        pair_stages = _stage_configs(table, where, stages, path)
        pairs[name] = _make_pair(name, table["source"], table["target"], pair_stages)

    default_pair = data.get("default_pair")
    if default_pair is not None and default_pair not in pairs:
        raise ConfigError(f"default_pair {default_pair!r} is not a pair; known: {sorted(pairs)}")
    return PipelineConfig(path, run, datasets, pairs, stages, default_pair, sensors)


def _anchor(base_dir: Path, p: Path) -> Path:
    return p if p.is_absolute() else base_dir / p


def _dataset(name: str, table: dict, sensors: dict, base_dir: Path) -> DatasetConfig:
    where = f"datasets.{name}"
    if not isinstance(table, dict):
        raise ConfigError(f"[{where}] must be a table")
    check_keys(table, _DATASET_KEYS, where=where)
    for key in ("format", "root", "sensor"):
        if key not in table:
            raise ConfigError(f"[{where}] needs {key!r}")
    if table["format"] not in FORMATS:
        raise ConfigError(
            f"[{where}] format must be one of {list(FORMATS)}, got {table['format']!r}"
        )
    if "/" in name or name.startswith("."):
        raise ConfigError(f"[{where}] a dataset name must not contain '/' or start with '.'")
    try:
        sensor = load_sensor(table["sensor"], sensors)
    except ConfigError as e:
        raise ConfigError(f"[{where}] sensor: {e}") from None
    splits = _splits(where, table["split"]) if "split" in table else {}
    label_space = table.get("label_space", "challenge16")
    if label_space not in LABEL_SPACES:
        raise ConfigError(f"[{where}] label_space must be one of {list(LABEL_SPACES)}")
    options = table.get("options", {})
    if not isinstance(options, dict):
        raise ConfigError(f"[{where}] options must be a table")
    gt = table.get("ground_truth")
    return DatasetConfig(
        name=name,
        format=table["format"],
        root=_anchor(base_dir, Path(table["root"])),
        sensor=sensor,
        splits=splits,
        options=dict(options),
        ground_truth=_anchor(base_dir, Path(gt)) if gt else None,
        label_space=label_space,
    )


def _splits(where: str, table) -> dict[str, tuple[str, ...] | str]:
    if not isinstance(table, dict) or not table:
        raise ConfigError(f"[{where}] split must be a table of split name -> sequences")
    splits: dict[str, tuple[str, ...] | str] = {}
    seen: dict[str, str] = {}
    if sum(1 for v in table.values() if v == "rest") > 1:
        raise ConfigError(f'[{where}.split] only one split can be "rest"')
    for split, value in table.items():
        if isinstance(value, str):
            splits[split] = value
            continue
        if not isinstance(value, list) or not all(isinstance(s, str | int) for s in value):
            raise ConfigError(
                f"[{where}.split] {split} must be a list of sequence names or a split name"
            )
        names = tuple(str(s) for s in value)
        if len(set(names)) != len(names):
            raise ConfigError(f"[{where}.split] {split} lists a sequence twice")
        for s in names:
            if s in seen:
                raise ConfigError(
                    f"[{where}.split] sequence {s!r} is in both {seen[s]!r} and {split!r}"
                )
            seen[s] = split
        splits[split] = names
    return splits
