"""``generate_dataset``: worlds -> simulated sweeps -> a native-layout dataset + ground truth."""

from __future__ import annotations

import json
import time
import tomllib
import zlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from adaptlps.preprocess.synth.classes import COMMON, THING
from adaptlps.preprocess.synth.groundtruth import CONVENTIONS, GT_SCHEMA, GroundTruthWriter
from adaptlps.preprocess.synth.lidar import (
    SYNTH_KEYS,
    LidarSpec,
    SceneCaster,
    SimScan,
    lidar_spec,
    sensor_pose,
    simulate_pair,
    simulate_scan,
)
from adaptlps.preprocess.synth.styles import get_style
from adaptlps.preprocess.synth.world import World, build_world
from adaptlps.preprocess.synth.writers import (
    FRAME_INTERVAL_S,
    WRITERS,
    FrameRecord,
    SequenceInfo,
)
from adaptlps.shared.errors import ConfigError
from adaptlps.shared.jsonio import to_jsonable
from adaptlps.shared.sensors import PRESETS, SensorModel, load_sensor, sensor_from_table
from adaptlps.shared.store import atomic_store

GT_STORE = "groundtruth.zarr"
MANIFEST = "synth.json"


def resolve_sensor(spec: str | Path | dict | SensorModel) -> LidarSpec:
    """A sensor and its simulation parameters from a preset name, a TOML file or a table.

    A TOML file may carry, next to the SensorModel keys, a ``[synth]`` table with simulation
    parameters (``azimuth_steps``, ``rotation_hz``, ``random_drop``, ``range_at_10pct_m``,
    ``grazing_cos``, ``vegetation_scatter_m`` and an ``[synth.intensity]`` table).

    Raises:
        ConfigError: unknown preset, unreadable TOML, unknown keys.
    """
    if isinstance(spec, SensorModel):
        return lidar_spec(spec)
    if isinstance(spec, str | Path) and str(spec).endswith(".toml"):
        path = Path(spec)
        if not path.is_file():
            raise ConfigError(f"{path}: sensor file not found")
        try:
            data = tomllib.loads(path.read_text())
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"{path}: not valid TOML ({e})") from None
        if "sensors" in data:
            if len(data["sensors"]) != 1:
                raise ConfigError(f"{path}: holds {len(data['sensors'])} sensors; name one")
            ((name, table),) = data["sensors"].items()
        else:
            name, table = data.get("name", path.stem), data
        table = dict(table)
        synth = dict(table.pop("synth", {}))
        unknown = set(synth) - set(SYNTH_KEYS) - {"intensity"}
        if unknown:
            raise ConfigError(f"{path}: unknown [synth] keys {sorted(unknown)}")
        return lidar_spec(sensor_from_table(name, table), **synth)
    return lidar_spec(load_sensor(spec))


def _world_seed(seed: int, sequence: int) -> int:
    return int(np.random.SeedSequence([int(seed), int(sequence)]).generate_state(1)[0])


def _rng(seed: int, sequence: int, stream: str) -> np.random.Generator:
    # Independent streams per purpose (and per ground-truth sensor), so that asking for more
    # ground truth never changes the bytes of the dataset itself.
    return np.random.default_rng([int(seed), int(sequence), zlib.crc32(stream.encode())])


def scan_labels(world: World, scan: SimScan) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Common-space labels of a simulated scan.

    Returns:
        semantic (H, N) uint8 CHALLENGE16, instance (H, N) uint32 (things only), moving (H, N)
        bool.
    """
    obj = scan.obj
    hit = obj >= 0
    inst_table = world.object_instance
    mov_table = world.object_moving
    safe = np.where(hit, obj, 0)
    instance = np.where(hit & THING[scan.fine], inst_table[safe], 0).astype(np.uint32)
    moving = hit & mov_table[safe]
    return COMMON[scan.fine], instance, moving


def frame_cuboids(
    world: World, t: float, T_world_sensor: np.ndarray, max_range_m: float
) -> list[dict]:
    """Boxes of the thing objects within range at time t (PandaSet cuboids).

    Each box is the object's local bounding box grown by 0.1 m on every side (so range noise
    keeps its points inside), as a dict: instance, fine, centre (3,) world, heading (rad, the
    object's +x in the world), size (length, width, height), moving, motion.
    """
    origin = T_world_sensor[:3, 3]
    out = []
    for o in world.objects:
        if not o.is_thing:
            continue
        T = o.pose_at(t)
        if T is None:
            continue
        c_local, size = o.local_box()
        centre = T[:3, :3] @ c_local + T[:3, 3]
        if np.linalg.norm(centre[:2] - origin[:2]) > max_range_m:
            continue
        out.append(
            {
                "instance": int(o.instance),
                "fine": int(o.fine),
                "centre": centre,
                "heading": float(np.arctan2(T[1, 0], T[0, 0])),
                "size": tuple(float(s) + 0.2 for s in size),
                "moving": bool(o.moving),
                "motion": o.motion or ("Moving" if o.moving else "Parked"),
            }
        )
    return out


@dataclass
class GenerationSummary:
    """What ``generate_dataset`` wrote.

    Attributes:
        root: the dataset folder.
        format: dataset layout.
        sequences: sequence names.
        frames: frames per sequence.
        points_per_scan: mean recorded returns per sweep.
        groundtruth: path of the ground-truth store (None when not written).
        gt_sensors: names of the ground-truth sensors.
        seconds: wall time.
        timing: seconds per phase (world, simulate, write, groundtruth).
    """

    root: Path
    format: str
    sequences: list[str]
    frames: int
    points_per_scan: float
    groundtruth: Path | None
    gt_sensors: list[str]
    seconds: float
    timing: dict = field(default_factory=dict)


def generate_dataset(
    out: str | Path,
    style: str = "suburban",
    sensor: str | Path | dict | SensorModel = "hdl64",
    format: str = "semantickitti",
    sequences: int = 1,
    frames: int = 10,
    seed: int = 0,
    gt_sensors: Sequence[str | Path | dict | SensorModel] | None = None,
    extra_gt_sensors: Sequence[str | Path | dict | SensorModel] = (),
    frame_interval_s: float | None = None,
    groundtruth: bool = True,
    progress: bool = False,
    view_m: float | None = None,
) -> GenerationSummary:
    """Generate a synthetic dataset in a native layout, with its ground-truth store beside it.

    Args:
        out: dataset folder (created; existing files of the same names are overwritten).
        style: world style ("suburban", "urban").
        sensor: the recording sensor: preset name, TOML file, table or SensorModel.
        format: "semantickitti", "nuscenes" or "pandaset".
        sequences: number of sequences (each its own world).
        frames: frames per sequence.
        seed: the master seed; the same arguments give the same bytes (except the
            ground-truth store's provenance time).
        gt_sensors: ground-truth sensors; default every preset other than ``sensor``.
        extra_gt_sensors: more ground-truth sensors (custom ones) added to the default.
        frame_interval_s: time between frames; default 0.1 s (KITTI, PandaSet), 0.5 s (nuScenes
            keyframes).
        groundtruth: write ``groundtruth.zarr``.
        progress: print one line per sequence.
        view_m: how far the world extends around the trajectory; default the sensors' longest
            range, at most 150 m. Smaller worlds build faster but lose the far returns.

    Returns:
        The GenerationSummary.
    """
    t_start = time.perf_counter()
    if format not in WRITERS:
        raise ConfigError(f"unknown format {format!r}; formats: {sorted(WRITERS)}")
    if sequences < 1 or frames < 1:
        raise ConfigError("need at least one sequence and one frame")
    out = Path(out)
    world_style = get_style(style)
    spec = resolve_sensor(sensor)
    dt = FRAME_INTERVAL_S[format] if frame_interval_s is None else float(frame_interval_s)
    if gt_sensors is None:
        gt_specs = [lidar_spec(p) for name, p in PRESETS.items() if name != spec.sensor.name]
    else:
        gt_specs = [resolve_sensor(g) for g in gt_sensors]
    gt_specs += [resolve_sensor(g) for g in extra_gt_sensors]
    gt_by_name: dict[str, LidarSpec] = {}
    for g in gt_specs:
        if g.sensor.name in gt_by_name:
            raise ConfigError(f"two ground-truth sensors named {g.sensor.name!r}")
        gt_by_name[g.sensor.name] = g
    if not groundtruth:
        gt_by_name = {}
    if view_m is None:
        ranges = [spec.sensor.max_range_m] + [g.sensor.max_range_m for g in gt_by_name.values()]
        view_m = min(150.0, max(ranges))
    view = float(view_m)

    writer = WRITERS[format](out, spec, style)
    names = writer.sequence_names(sequences)
    out.mkdir(parents=True, exist_ok=True)
    n_scans = sequences * frames
    timing = {"world": 0.0, "simulate": 0.0, "write": 0.0, "groundtruth": 0.0}
    counts = []
    manifest = {
        "generator": "adaptlps.preprocess.synth",
        "style": world_style.to_dict(),
        "sensor": spec.to_dict(),
        "format": format,
        "sequences": names,
        "frames": frames,
        "seed": int(seed),
        "frame_interval_s": dt,
        "view_m": view,
        "groundtruth": GT_STORE if gt_by_name else None,
        "gt_sensors": sorted(gt_by_name),
        "ego_motion_within_sweep": "ignored",
    }
    attrs = {
        "schema": GT_SCHEMA,
        "format": format,
        "dataset_root": "..",
        "style": style,
        "seed": int(seed),
        "sequences": names,
        "frames": frames,
        "source_sensor": spec.sensor.to_dict(),
        "sensors": sorted(gt_by_name),
        "conventions": CONVENTIONS,
    }

    def run(gt: GroundTruthWriter | None):
        i = 0
        for k, name in enumerate(names):
            t0 = time.perf_counter()
            world = build_world(world_style, _world_seed(seed, k), frames, dt, view)
            caster = SceneCaster(world)
            timing["world"] += time.perf_counter() - t0
            info = SequenceInfo(k, name, style, int(seed))
            writer.begin_sequence(info)
            rng = _rng(seed, k, "record")
            gt_rngs = {g: _rng(seed, k, f"gt/{g}") for g in gt_by_name}
            gt_dirs = {g: s.sensor.ray_directions() for g, s in gt_by_name.items()}
            native_dirs = spec.ray_directions()
            # Every ray of the frame, ground truth included, ends within this reach.
            reach = max(
                [spec.sensor.max_range_m] + [g.sensor.max_range_m for g in gt_by_name.values()]
            )
            for f in range(frames):
                t = float(world.ego.times_s[f])
                T_ego = world.ego.T_world_ego[f]
                # The recording sensor rides on the body (pitch, roll); the ground-truth
                # sensors sit on the level ego frame, at their nominal mounting.
                T_body = world.ego.body(f)
                t0 = time.perf_counter()
                caster.set_time(t, T_ego[:3, 3], reach)
                T_sensor = sensor_pose(spec.sensor, T_body)
                scan = simulate_scan(caster, spec, T_sensor, rng, native_dirs)
                _, inst, mov = scan_labels(world, scan)
                counts.append(int(scan.valid.sum()))
                t1 = time.perf_counter()
                # nuScenes: boxes out to the range plus the largest half-diagonal, so every
                # recorded thing point has its object's box.
                reach_m = spec.sensor.max_range_m + (10.0 if format == "nuscenes" else 0.0)
                cuboids = (
                    frame_cuboids(world, t, T_sensor, reach_m)
                    if format in ("pandaset", "nuscenes")
                    else []
                )
                writer.write_frame(FrameRecord(f, t, T_ego, scan, inst, mov, cuboids))
                t2 = time.perf_counter()
                timing["simulate"] += t1 - t0
                timing["write"] += t2 - t1
                if gt is not None:
                    pairs = {}
                    for g, gspec in gt_by_name.items():
                        T_g = sensor_pose(gspec.sensor, T_ego)
                        ideal, rec = simulate_pair(caster, gspec, T_g, gt_rngs[g], gt_dirs[g])
                        pairs[g] = (
                            (ideal, scan_labels(world, ideal)),
                            (rec, scan_labels(world, rec)),
                        )
                    gt.write_frame(i, k, f, t, T_ego, T_sensor, pairs, spec.sensor.T_level_sensor())
                    timing["groundtruth"] += time.perf_counter() - t2
                i += 1
            writer.end_sequence()
            if gt is not None:
                gt.write_dataset_world(k, writer.dataset_world())
            if progress:
                print(
                    f"[adaptlps-synth] {format} {name}: {frames} frames, "
                    f"{np.mean(counts[-frames:]):.0f} points/scan, things {world.things_summary()}",
                    flush=True,
                )
        writer.close()

    gt_path = None
    if gt_by_name:
        gt_path = out / GT_STORE
        with atomic_store(gt_path, attrs) as group:
            gt = GroundTruthWriter(group, gt_by_name, n_scans, sequences)
            run(gt)
            gt.close()
            group.attrs["sensor_attrs"] = to_jsonable(gt.sensor_attrs())
    else:
        run(None)
    (out / MANIFEST).write_text(json.dumps(to_jsonable(manifest), indent=1, sort_keys=True) + "\n")
    return GenerationSummary(
        root=out,
        format=format,
        sequences=names,
        frames=frames,
        points_per_scan=float(np.mean(counts)),
        groundtruth=gt_path,
        gt_sensors=sorted(gt_by_name),
        seconds=time.perf_counter() - t_start,
        timing=timing,
    )
