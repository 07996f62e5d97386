"""nuScenes reader (SPEC-datasets.md 2.2), without the devkit and its whole-database memory.

Layout under ROOT: ``samples/LIDAR_TOP/*.pcd.bin`` (keyframes) and
``sweeps/LIDAR_TOP/*.pcd.bin`` (float32 x, y, z, intensity 0-255, ring 0 = lowest beam),
``lidarseg/<version>/<token>_lidarseg.bin`` (uint8 general class per point),
``panoptic/<version>/<token>_panoptic.npz`` (key ``data``, uint16 = general class * 1000 +
instance), and the tables ``<version>/*.json``. Sequences are
scenes, by name ("scene-0061").

Tables read: scene, sample, sample_data, ego_pose and calibrated_sensor (required); sensor,
category, lidarseg, panoptic, sample_annotation, instance and attribute (optional).
sample_data.json, ego_pose.json and sample_annotation.json (~1 GB, ~0.5 GB and ~0.5 GB for
v1.0-trainval) are streamed: only the LIDAR_TOP rows (keyframes unless ``sweeps``), their ego
poses and the boxes (as compact arrays) are kept. LIDAR_TOP rows are found through sensor.json's
channel; without sensor.json, by "LIDAR_TOP" in the file name.

The index is parsed once per process for all scenes (``lru_cache``); for large tables (over
``DISK_INDEX_MIN_BYTES``) it is also stored as an ``.npz`` (no pickle) in
``$ADAPTLPS_INDEX_CACHE`` (default ``~/.cache/adaptlps/nuscenes-index``; "" or "off": none),
keyed by the tables' path, size and mtime and written atomically, so pool workers and later
runs load it in milliseconds instead of re-parsing.

Conversions at the boundary:
- frame: LIDAR_TOP is x right, y forward, z up; points are rotated into the common frame
  (x forward, y left) by ``T_COMMON_RIGHTFWD``, and T_world_sensor = T_global_ego (ego_pose) @
  T_ego_sensor (calibrated_sensor) @ T_COMMON_RIGHTFWD^-1 (world = nuScenes' global frame);
- intensity / 255; ring -> int16;
- labels: general class -> label space BY NAME through category.json (its ``index`` field), or
  the v1.0 index order when the table is absent; panoptic instances become the full panoptic
  value (class * 1000 + instance), unique per scene. With lidarseg but without the panoptic
  expansion, instances come from the sample's boxes by the devkit's own rule
  (``panoptic/generate_panoptic_labels.py``: a point takes the box's instance when it lies in the
  box and its class is the box's category; points in two such boxes, and thing points in none,
  become ignore); without boxes either, ``instance`` is None (the map stages then refuse the
  scan with a DataError saying so);
- moving (needs sample_annotation.json): a thing point inside a box whose attributes say it moves
  (vehicle.moving, pedestrian.moving; cycle.with_rider when the instance's box moves faster
  than ``CYCLE_MOVING_MPS`` between neighbouring samples, or has no neighbour), made uniform
  per instance by majority; vehicle.parked / stopped, pedestrian.standing / sitting, cycles
  without rider and boxes without attributes (barriers, cones) are static, as PandaSet's
  "Stopped" is. None without sample_annotation.json (and for the bare sample files).
- All points are returned, including the no-returns and ego-body hits within ~2.5 m of the
  origin (lidarseg labels them vehicle.ego -> ignore); dropping them is the pipeline's job.

Splits: ``split="all"`` or a list of scene names always work; "train", "val", "mini_train", ...
come from ``nuscenes.utils.splits`` and need nuscenes-devkit installed.

Without tables (e.g. the bare sample files), the sequence "samples" reads
``ROOT/samples/LIDAR_TOP/*.pcd.bin`` in name order with identity poses and a warning, pairing a
lidarseg file with a scan only when their point counts match one to one (with a warning);
``NuScenesReader.from_files(pcd, lidarseg)`` reads one scan with given label files.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import uuid
import warnings
import zipfile
from array import array
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from adaptlps.preprocess.datasets.base import (
    SequenceReader,
    check_count,
    check_points,
    iter_json_array,
    load_json,
    no_poses,
    read_records,
    things_only,
)
from adaptlps.shared.errors import ConfigError, DataError
from adaptlps.shared.geometry import T_COMMON_RIGHTFWD, inverse, make_pose, quat_to_rot, transform
from adaptlps.shared.labels import label_map, nuscenes_label_map
from adaptlps.shared.scan import Scan

CHANNEL = "LIDAR_TOP"
INDEX_VERSION = 2  # bump when _Index or its parsing changes (invalidates the disk index)
DISK_INDEX_MIN_BYTES = 64 << 20
"""Tables at least this large (in total) have their parsed index stored on disk."""
CYCLE_MOVING_MPS = 0.5
"""A cycle.with_rider box is moving above this speed (m/s, from its neighbouring samples)."""
_MOVING_ATTRIBUTES = ("vehicle.moving", "pedestrian.moving")
_RIDER_ATTRIBUTE = "cycle.with_rider"
_THING_GENERAL_STOP = 24  # general indices 1..23 are things (devkit STUFF_START_CLASS_ID)
TABLES_READ = (
    "scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor", "category",
    "lidarseg", "panoptic", "sample_annotation", "instance", "attribute",
)  # fmt: skip
"""The tables the reader reads (when present): the json part of a scene's input files."""
BOX_DTYPE = np.dtype(
    [
        ("centre", "f8", 3),  # global frame, m
        ("size", "f8", 3),  # width, length, height (m), nuScenes order
        ("rotation", "f8", 4),  # w, x, y, z: box frame (x along the length) -> global
        ("instance", "i4"),  # 1.. per scene, in order of first appearance (as the devkit)
        ("general", "i2"),  # category.json index of the box's category, -1 unknown
        ("moving", "?"),
    ]
)
PSEUDO_SEQUENCE = "samples"
VERSIONS = ("v1.0-trainval", "v1.0-mini", "v1.0-test")
_T_SENSOR_COMMON = inverse(T_COMMON_RIGHTFWD)


@dataclass(frozen=True)
class _Frame:
    pcd: Path
    lidarseg: Path | None
    panoptic: Path | None
    pose: np.ndarray | None
    timestamp: float
    boxes: np.ndarray | None = None  # BOX_DTYPE rows of the frame's sample; None: no table


def _rows(table: object, path: Path, keys: tuple[str, ...]) -> list[dict]:
    if not isinstance(table, list) or not all(isinstance(r, dict) for r in table):
        raise DataError(path, "expected a JSON array of objects")
    for i, row in enumerate(table):
        missing = [k for k in keys if k not in row]
        if missing:
            raise DataError(path, f"row {i} lacks {missing}")
    return table


def _pose(row: dict, path: Path) -> np.ndarray:
    try:
        return make_pose(quat_to_rot(*row["rotation"]), np.asarray(row["translation"], float))
    except (KeyError, TypeError, ValueError) as e:
        raise DataError(path, f"row {row.get('token')!r}: bad rotation/translation ({e})") from None


@dataclass
class _Index:
    """What the readers need of a version's tables, for every scene."""

    scenes: dict[str, str]  # scene name -> scene token
    # scene token -> (timestamp, sd token, filename, pose, sample token) rows, in time order
    frames: dict[str, list[tuple]]
    lidarseg: dict[str, str]
    panoptic: dict[str, str]
    categories: list[dict] | None
    boxes: np.ndarray | None  # BOX_DTYPE, grouped by sample; None: no sample_annotation.json
    box_slices: dict[str, tuple[int, int]]  # sample token -> [start, stop) into boxes

    def sample_boxes(self, sample_token: str) -> np.ndarray | None:
        """The boxes of one sample (empty when it has none); None without the table."""
        if self.boxes is None:
            return None
        a, b = self.box_slices.get(sample_token, (0, 0))
        return self.boxes[a:b]


def _load_boxes(
    table_dir: Path, sample_scene: dict[str, str], sample_time: dict[str, int], categories
) -> tuple[np.ndarray, dict[str, tuple[int, int]]] | None:
    """Stream sample_annotation.json into BOX_DTYPE rows grouped by sample (None: no table)."""
    sa_path = table_dir / "sample_annotation.json"
    if not sa_path.is_file():
        return None
    attr_path, inst_path = table_dir / "attribute.json", table_dir / "instance.json"
    attributes = {
        r["token"]: r["name"]
        for r in (
            _rows(load_json(attr_path), attr_path, ("token", "name")) if attr_path.is_file() else []
        )
    }
    category_of = {}
    if inst_path.is_file():
        inst_rows = _rows(load_json(inst_path), inst_path, ("token", "category_token"))
        category_of = {r["token"]: r["category_token"] for r in inst_rows}
    general_of_token = {
        r["token"]: int(r["index"]) for r in categories or [] if "token" in r and "index" in r
    }
    samples = {t: k for k, t in enumerate(sample_scene)}
    instances: dict[str, int] = {}
    # Compact columns: 1.2 M boxes of v1.0-trainval as Python rows would take ~0.5 GB.
    sample_col, inst_col, code_col, gen_col = array("i"), array("i"), array("b"), array("h")
    geom = array("d")
    keys = ("sample_token", "instance_token", "translation", "size", "rotation")
    for row in iter_json_array(sa_path):
        if not isinstance(row, dict) or any(k not in row for k in keys):
            raise DataError(sa_path, f"a row lacks one of {keys}")
        if row["sample_token"] not in samples:
            raise DataError(
                sa_path, f"row {row.get('token')}: unknown sample {row['sample_token']}"
            )
        try:
            values = [float(v) for v in (*row["translation"], *row["size"], *row["rotation"])]
        except (TypeError, ValueError):
            values = []
        if len(values) != 10:
            raise DataError(sa_path, f"row {row.get('token')}: bad translation/size/rotation")
        names = {attributes.get(a, "") for a in row.get("attribute_tokens") or ()}
        code = 1 if names & set(_MOVING_ATTRIBUTES) else 2 if _RIDER_ATTRIBUTE in names else 0
        inst = row["instance_token"]
        sample_col.append(samples[row["sample_token"]])
        inst_col.append(instances.setdefault(inst, len(instances)))
        code_col.append(code)
        gen_col.append(general_of_token.get(category_of.get(inst, ""), -1))
        geom.extend(values)
    n = len(sample_col)
    sample = np.frombuffer(sample_col, np.int32) if n else np.zeros(0, np.int32)
    inst = np.frombuffer(inst_col, np.int32) if n else np.zeros(0, np.int32)
    code = np.frombuffer(code_col, np.int8) if n else np.zeros(0, np.int8)
    g = np.frombuffer(geom, np.float64).reshape(n, 10) if n else np.zeros((0, 10))
    tokens = list(sample_scene)
    scene_ids = {s: k for k, s in enumerate(dict.fromkeys(sample_scene.values()))}
    scene = np.array([scene_ids[sample_scene[t]] for t in tokens], np.int64)[sample]
    time = np.array([sample_time.get(t, 0) for t in tokens], np.int64)[sample]

    # Instance ids 1.. per scene in order of first appearance (time, then table order).
    order = np.lexsort((np.arange(n), time, scene))
    first_pos = np.full(len(instances), n, np.int64)
    np.minimum.at(first_pos, inst[order], np.arange(n))
    seen = np.flatnonzero(first_pos < n)
    by_first = seen[np.argsort(first_pos[seen])]
    inst_scene = np.zeros(len(instances), np.int64)
    inst_scene[inst[order]] = scene[order]
    ids = np.zeros(len(instances), np.int32)
    if len(by_first):
        sc = inst_scene[by_first]
        starts = np.r_[0, np.flatnonzero(np.diff(sc)) + 1]
        # by_first is in scene order (the sort key starts with the scene), so ranks restart
        rank = np.arange(len(by_first)) - np.repeat(starts, np.diff(np.r_[starts, len(sc)]))
        ids[by_first] = rank + 1

    # cycle.with_rider: moving when its box moves faster than CYCLE_MOVING_MPS (or is alone).
    moving = code == 1
    rider = np.flatnonzero(code == 2)
    if len(rider):
        r = rider[np.lexsort((time[rider], inst[rider]))]
        step = np.linalg.norm(np.diff(g[r, :2], axis=0), axis=1)
        dt = np.diff(time[r]) * 1e-6
        same = np.diff(inst[r]) == 0
        speed = np.where(same & (dt > 0), step / np.maximum(dt, 1e-9), np.nan)
        before, after = np.r_[np.nan, speed], np.r_[speed, np.nan]
        fastest = np.fmax(before, after)
        moving[r] = np.isnan(fastest) | (fastest > CYCLE_MOVING_MPS)

    boxes = np.zeros(n, BOX_DTYPE)
    boxes["centre"], boxes["size"], boxes["rotation"] = g[:, :3], g[:, 3:6], g[:, 6:]
    gen = np.frombuffer(gen_col, np.int16) if n else np.zeros(0, np.int16)
    boxes["instance"], boxes["general"], boxes["moving"] = ids[inst], gen, moving
    by_sample = np.argsort(sample, kind="stable")
    boxes, sample = boxes[by_sample], sample[by_sample]
    cuts = np.flatnonzero(np.diff(sample)) + 1
    starts, stops = np.r_[0, cuts], np.r_[cuts, n]
    slices = {tokens[sample[a]]: (int(a), int(b)) for a, b in zip(starts, stops, strict=True)}
    return boxes, (slices if n else {})


@lru_cache(maxsize=4)
def _load_index(table_dir: Path, sweeps: bool, _stamp: tuple) -> _Index:
    cached = _read_disk_index(table_dir, sweeps, _stamp)
    if cached is not None:
        return cached
    index = _parse_index(table_dir, sweeps)
    _write_disk_index(index, table_dir, sweeps, _stamp)
    return index


def _parse_index(table_dir: Path, sweeps: bool) -> _Index:
    def table(name: str, keys: tuple[str, ...], required: bool = True) -> list[dict] | None:
        path = table_dir / f"{name}.json"
        if not path.is_file() and not required:
            return None
        return _rows(load_json(path), path, keys)

    scene = table("scene", ("token", "name"))
    sample = table("sample", ("token", "scene_token"))
    cs_path = table_dir / "calibrated_sensor.json"
    calib = table("calibrated_sensor", ("token", "sensor_token", "translation", "rotation"))
    sensor = table("sensor", ("token", "channel"), required=False)
    lidar_sensors = None
    if sensor is not None:
        lidar_sensors = {r["token"] for r in sensor if r["channel"] == CHANNEL}
    cs = {
        r["token"]: _pose(r, cs_path)
        for r in calib
        if lidar_sensors is None or r["sensor_token"] in lidar_sensors
    }
    sample_scene = {r["token"]: r["scene_token"] for r in sample}

    # Stream sample_data: keep LIDAR_TOP rows only (keyframes unless sweeps).
    sd_path = table_dir / "sample_data.json"
    kept = []
    sd_keys = ("token", "sample_token", "ego_pose_token", "calibrated_sensor_token", "timestamp")
    for row in iter_json_array(sd_path):
        if not isinstance(row, dict) or any(k not in row for k in sd_keys + ("filename",)):
            raise DataError(sd_path, f"a row lacks one of {sd_keys + ('filename',)}")
        if row["calibrated_sensor_token"] not in cs:
            continue
        if lidar_sensors is None and f"/{CHANNEL}/" not in row["filename"]:
            continue
        if not sweeps and not row.get("is_key_frame", True):
            continue
        kept.append(tuple(row[k] for k in sd_keys) + (row["filename"],))

    # Stream ego_pose: keep only the poses of the kept rows.
    ep_path = table_dir / "ego_pose.json"
    needed = {r[2] for r in kept}
    ego = {}
    for row in iter_json_array(ep_path):
        if isinstance(row, dict) and row.get("token") in needed:
            ego[row["token"]] = _pose(row, ep_path)

    frames: dict[str, list[tuple]] = {}
    for token, sample_token, ego_token, cs_token, stamp, filename in kept:
        if sample_token not in sample_scene:
            raise DataError(sd_path, f"row {token}: unknown sample_token {sample_token}")
        if ego_token not in ego:
            raise DataError(ep_path, f"no ego pose {ego_token} (of sample_data {token})")
        pose = ego[ego_token] @ cs[cs_token] @ _T_SENSOR_COMMON
        frames.setdefault(sample_scene[sample_token], []).append(
            (int(stamp), token, filename, pose, sample_token)
        )
    for rows in frames.values():
        rows.sort(key=lambda r: r[0])

    def files(name: str) -> dict[str, str]:
        rows = table(name, ("sample_data_token", "filename"), required=False) or []
        return {r["sample_data_token"]: r["filename"] for r in rows}

    categories = table("category", ("name",), required=False)
    if categories is not None and not all("index" in r for r in categories):
        categories = None  # the plain v1.0 category.json has no lidarseg index
    sample_time = {r["token"]: int(r.get("timestamp", 0)) for r in sample}
    boxes = _load_boxes(table_dir, sample_scene, sample_time, categories)
    return _Index(
        {r["name"]: r["token"] for r in scene},
        frames,
        files("lidarseg"),
        files("panoptic"),
        categories,
        None if boxes is None else boxes[0],
        {} if boxes is None else boxes[1],
    )


# --- the parsed index on disk (npz, no pickle) ---------------------------------------------------


def index_cache_dir() -> Path | None:
    """Where parsed indices are stored: ``$ADAPTLPS_INDEX_CACHE`` or ~/.cache; None: nowhere."""
    env = os.environ.get("ADAPTLPS_INDEX_CACHE")
    if env is not None:
        return None if env.strip().lower() in ("", "0", "off", "none") else Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "adaptlps" / "nuscenes-index"


def _disk_index_path(table_dir: Path, sweeps: bool, stamp: tuple) -> Path | None:
    folder = index_cache_dir()
    if folder is None or sum(s[2] for s in stamp) < DISK_INDEX_MIN_BYTES:
        return None
    key = json.dumps([INDEX_VERSION, str(table_dir.resolve()), sweeps, list(stamp)])
    name = f"{table_dir.name}-{'sweeps' if sweeps else 'keyframes'}"
    return folder / f"{name}-{hashlib.sha256(key.encode()).hexdigest()[:20]}.npz"


def _read_disk_index(table_dir: Path, sweeps: bool, stamp: tuple) -> _Index | None:
    path = _disk_index_path(table_dir, sweeps, stamp)
    if path is None or not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            a = {k: z[k] for k in z.files}
        frames: dict[str, list[tuple]] = {}
        # tolist() once per column: indexing numpy arrays element by element costs about a
        # microsecond each, over hundreds of thousands of sample_data rows
        columns = zip(
            a["f_scene"].tolist(),
            a["f_stamp"].tolist(),
            a["f_token"].tolist(),
            a["f_file"].tolist(),
            list(a["f_pose"]),
            a["f_sample"].tolist(),
            strict=True,
        )
        for scene, stamp, token, file, pose, sample in columns:
            frames.setdefault(str(scene), []).append(
                (int(stamp), str(token), str(file), pose, str(sample))
            )
        categories = json.loads(str(a["categories"]))
        boxes = a["boxes"] if bool(a["has_boxes"]) else None
        slices = {
            str(t): (int(s0), int(s1))
            for t, s0, s1 in zip(a["b_sample"], a["b_start"], a["b_stop"], strict=True)
        }
        return _Index(
            dict(zip(a["s_name"].tolist(), a["s_token"].tolist(), strict=True)),
            frames,
            dict(zip(a["seg_key"].tolist(), a["seg_file"].tolist(), strict=True)),
            dict(zip(a["pan_key"].tolist(), a["pan_file"].tolist(), strict=True)),
            categories,
            boxes,
            slices,
        )
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, json.JSONDecodeError):
        return None  # a damaged or foreign file: parse the tables again (and rewrite it)


def _write_disk_index(index: _Index, table_dir: Path, sweeps: bool, stamp: tuple) -> None:
    path = _disk_index_path(table_dir, sweeps, stamp)
    if path is None:
        return
    rows = [(scene, r) for scene, rs in index.frames.items() for r in rs]

    def strings(values) -> np.ndarray:
        return np.array(list(values), dtype=str) if values else np.zeros(0, "U1")

    arrays = {
        "s_name": strings(index.scenes),
        "s_token": strings(index.scenes.values()),
        "f_scene": strings(s for s, _ in rows),
        "f_stamp": np.array([r[0] for _, r in rows], np.int64),
        "f_token": strings(r[1] for _, r in rows),
        "f_file": strings(r[2] for _, r in rows),
        "f_pose": np.array([r[3] for _, r in rows], np.float64).reshape(-1, 4, 4),
        "f_sample": strings(r[4] for _, r in rows),
        "seg_key": strings(index.lidarseg),
        "seg_file": strings(index.lidarseg.values()),
        "pan_key": strings(index.panoptic),
        "pan_file": strings(index.panoptic.values()),
        "categories": np.array(json.dumps(index.categories)),
        "has_boxes": np.array(index.boxes is not None),
        "boxes": index.boxes if index.boxes is not None else np.zeros(0, BOX_DTYPE),
        "b_sample": strings(index.box_slices),
        "b_start": np.array([s[0] for s in index.box_slices.values()], np.int64),
        "b_stop": np.array([s[1] for s in index.box_slices.values()], np.int64),
    }
    # Write beside the target and rename: readers in other processes never see a partial file.
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
        os.replace(tmp, path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        warnings.warn(f"{path}: could not store the parsed nuScenes index ({e})", stacklevel=2)


def find_tables(root: Path, version: str | None = None) -> Path | None:
    """The folder of a version's json tables under ``root``, or None when there are none."""
    if version is not None:
        folder = root / version
        if not (folder / "scene.json").is_file():
            raise DataError(folder, "no scene.json (nuScenes tables) here")
        return folder
    found = sorted(p for p in root.glob("v*") if (p / "scene.json").is_file())
    if len(found) <= 1:
        return found[0] if found else None
    for name in VERSIONS:
        if root / name in found:
            return root / name
    raise ConfigError(f"{root}: several nuScenes versions {[p.name for p in found]}; pass version=")


def _index(folder: Path, sweeps: bool) -> _Index:
    stamp = tuple(
        (p.name, p.stat().st_mtime_ns, p.stat().st_size) for p in sorted(folder.glob("*.json"))
    )
    return _load_index(folder, sweeps, stamp)


def _timestamp_from_name(path: Path, fallback: float) -> float:
    m = re.search(r"__(\d{10,})\.pcd\.bin$", path.name)
    return int(m.group(1)) * 1e-6 if m else fallback


class NuScenesReader(SequenceReader):
    """LIDAR_TOP scans of one nuScenes scene, read lazily in time order.

    Args:
        root: the dataset root (holding ``samples/`` and the ``v1.0-*`` table folders).
        sequence: a scene name ("scene-0061"), or "samples" for the bare sample files.
        version: the table folder ("v1.0-trainval"); found automatically when there is one.
        sweeps: also read the 9 unlabeled sweeps between keyframes (20 Hz instead of 2 Hz).
        label_space: "challenge16" or "sem13".
        require_poses: refuse sources without poses (the bare sample files).
        labels: read lidarseg / panoptic labels when they exist.
    """

    sensor = "hdl32"
    # ego_pose comes from a 2-D map localisation: z = 0, and the body's roll and pitch are absent.
    planar_poses = True

    def __init__(
        self,
        root: Path | str,
        sequence: str,
        *,
        version: str | None = None,
        sweeps: bool = False,
        label_space: str = "challenge16",
        require_poses: bool = False,
        labels: bool = True,
        rings: bool = True,
        _frames: list[_Frame] | None = None,
    ):
        del rings  # stored with every point: always given
        self.root, self.sequence, self.labels = Path(root), str(sequence), labels
        self.label_space = label_space
        self._tables: list[Path] = []
        self._extra: list[Path] = []  # other files the frames depend on (pseudo sequence)
        self.map = label_map("nuscenes", label_space)
        if _frames is not None:
            self.frames = _frames
            self.has_poses = False
            no_poses(_frames[0].pcd if _frames else self.root, "single files", require_poses)
            return
        tables = find_tables(self.root, version)
        if tables is None:
            self.frames = self._pseudo_frames(require_poses)
            return
        index = _index(tables, sweeps)
        if self.sequence not in index.scenes:
            raise DataError(tables / "scene.json", f"no scene named {self.sequence!r}")
        if index.categories is not None:
            self.map = nuscenes_label_map(index.categories, label_space)
        rows = index.frames.get(index.scenes[self.sequence], [])
        if not rows:
            raise DataError(tables / "sample_data.json", f"no {CHANNEL} data for {self.sequence}")

        def label_file(table: dict[str, str], token: str) -> Path | None:
            return self.root / table[token] if token in table else None

        self.frames = [
            _Frame(
                self.root / filename,
                label_file(index.lidarseg, token),
                label_file(index.panoptic, token),
                pose,
                stamp * 1e-6,
                index.sample_boxes(sample),
            )
            for stamp, token, filename, pose, sample in rows
        ]
        self._tables = [tables / f"{n}.json" for n in TABLES_READ]

    def _pseudo_frames(self, require_poses: bool) -> list[_Frame]:
        folder = self.root / "samples" / CHANNEL
        if self.sequence != PSEUDO_SEQUENCE:
            raise DataError(
                self.root, f"no nuScenes tables (v1.0-*/scene.json) for {self.sequence!r}"
            )
        pcds = sorted(folder.glob("*.pcd.bin"))
        if not pcds:
            raise DataError(folder, "no .pcd.bin files")
        self.has_poses = False
        no_poses(self.root, "no nuScenes json tables", require_poses)
        # Every lidarseg file takes part in the pairing: all are inputs, labels read or not.
        self._extra = sorted((self.root / "lidarseg").glob("**/*_lidarseg.bin"))
        # Pair lidarseg files with scans by point count, only where that is one to one.
        segs = self._extra if self.labels else []
        by_count: dict[int, list[list[Path]]] = {}
        for i, group in enumerate((pcds, segs)):
            for p in group:
                n = p.stat().st_size // (20 if i == 0 else 1)
                by_count.setdefault(n, [[], []])[i].append(p)
        pairs = {g[0][0]: g[1][0] for g in by_count.values() if len(g[0]) == 1 == len(g[1])}
        if pairs:
            warnings.warn(
                f"{self.root}: no tables; lidarseg paired with scans by point count: "
                + ", ".join(f"{s.name} -> {p.name}" for p, s in pairs.items()),
                stacklevel=3,
            )
        return [
            _Frame(p, pairs.get(p), None, None, _timestamp_from_name(p, 0.05 * i))
            for i, p in enumerate(pcds)
        ]

    @classmethod
    def from_files(
        cls,
        pcd: Path | str,
        lidarseg: Path | str | None = None,
        panoptic: Path | str | None = None,
        *,
        label_space: str = "challenge16",
    ) -> NuScenesReader:
        """A one-scan reader of a bare .pcd.bin (and its label files), with an identity pose."""
        pcd = Path(pcd)
        frame = _Frame(
            pcd,
            None if lidarseg is None else Path(lidarseg),
            None if panoptic is None else Path(panoptic),
            None,
            _timestamp_from_name(pcd, 0.0),
        )
        return cls(pcd.parent, pcd.name, label_space=label_space, _frames=[frame])

    def __len__(self) -> int:
        return len(self.frames)

    def input_files(self) -> list[Path]:
        """Every file this scene's scans are read from (the key of its cached stages).

        The tables the reader reads (those present), and each frame's .pcd.bin, lidarseg and
        panoptic files, whether or not ``labels``. Files elsewhere under the root (cameras, maps,
        other scenes' files) are not.
        """
        files = [p for p in self._tables if p.is_file()] + self._extra
        for f in self.frames:
            files += [p for p in (f.pcd, f.lidarseg, f.panoptic) if p is not None]
        return files

    def _read(self, index: int) -> Scan:
        frame = self.frames[index]
        data = read_records(frame.pcd, np.float32, 5)
        # x right, y forward -> x forward, y left (T_COMMON_RIGHTFWD).
        points = np.stack([data[:, 1], -data[:, 0], data[:, 2]], axis=1)
        check_points(points, frame.pcd)
        intensity = np.clip(data[:, 3] * (1.0 / 255.0), 0.0, 1.0)
        ring = data[:, 4].astype(np.int16)
        pose = np.eye(4) if frame.pose is None else frame.pose.copy()
        semantic = instance = moving = None
        inside = None
        if self.labels and frame.boxes is not None and (frame.panoptic or frame.lidarseg):
            inside = points_in_boxes(transform(pose, points), frame.boxes)
        panoptic, label_path = None, None
        if self.labels and frame.panoptic is not None:
            panoptic, label_path = _load_panoptic(frame.panoptic), frame.panoptic
            check_count(panoptic, len(points), frame.panoptic, frame.pcd)
        elif self.labels and frame.lidarseg is not None:
            raw = read_records(frame.lidarseg, np.uint8, 1)
            check_count(raw, len(points), frame.lidarseg, frame.pcd)
            label_path = frame.lidarseg
            if inside is not None:
                # No panoptic expansion: build its labels from the boxes, as the devkit does.
                panoptic = panoptic_from_boxes(raw, inside, frame.boxes)
            else:
                semantic = self.map(raw, frame.lidarseg)
        if panoptic is not None:
            general, inst = np.divmod(panoptic.astype(np.int64), 1000)
            semantic = self.map(general, label_path)
            ids = np.where(inst > 0, panoptic, 0).astype(np.uint32)
            instance = things_only(ids, semantic, self.map.space)
        if inside is not None:
            things = self.map.space.thing_mask()[semantic]
            moving = moving_points(inside, frame.boxes, things, instance)
        return Scan(
            points,
            intensity,
            semantic,
            instance,
            moving,
            ring,
            pose,
            frame.timestamp,
            index,
            str(frame.pcd),
        )

    @classmethod
    def sequences(
        cls, root: Path | str, split: str | list[str] = "all", version: str | None = None
    ) -> list[str]:
        """Scene names of a split (sorted); "samples" when ``root`` has no tables.

        Args:
            root: the dataset root.
            split: "all", a list of scene names, or a split of ``nuscenes.utils.splits`` (needs
                nuscenes-devkit).
            version: the table folder; found automatically when there is one.
        """
        root = Path(root)
        tables = find_tables(root, version)
        if tables is None:
            if not (root / "samples" / CHANNEL).is_dir():
                raise DataError(root, f"neither nuScenes tables nor samples/{CHANNEL}")
            if split == "all" or split == [PSEUDO_SEQUENCE]:
                return [PSEUDO_SEQUENCE]
            raise DataError(root, f"no nuScenes tables, so no split {split!r}; use split='all'")
        scenes = _rows(load_json(tables / "scene.json"), tables / "scene.json", ("name",))
        present = sorted(r["name"] for r in scenes)
        if not isinstance(split, str):
            missing = [s for s in split if s not in present]
            if missing:
                raise DataError(tables / "scene.json", f"no scene(s) {missing}")
            return list(split)
        if split == "all":
            return present
        try:
            from nuscenes.utils.splits import create_splits_scenes
        except ImportError as e:
            raise ConfigError(
                f"nuScenes split {split!r} needs nuscenes-devkit (pip install nuscenes-devkit) "
                f"and its imports ({e}); or pass split='all' or a list of scene names"
            ) from None
        splits = create_splits_scenes()
        if split not in splits:
            raise ConfigError(f"unknown nuScenes split {split!r}; known: {sorted(splits)}")
        return [s for s in splits[split] if s in set(present)]


def sequence_has_labels(root: Path | str, sequence: str) -> bool:
    """True when every keyframe of a scene has its lidarseg file (listed and on disk).

    Only keyframes are labelled (sweeps never are), so sweeps do not count. A copy without
    nuScenes-lidarseg (v1.0-test, or the plain v1.0 download) has none.
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the bare sample files' "no poses"
        frames = NuScenesReader(root, sequence, labels=True).frames
    return bool(frames) and all(f.lidarseg is not None and f.lidarseg.is_file() for f in frames)


def _load_panoptic(path: Path) -> np.ndarray:
    try:
        with np.load(path) as npz:
            return np.asarray(npz["data"]).reshape(-1)
    except FileNotFoundError:
        raise DataError(path, "file not found") from None
    except KeyError:
        raise DataError(path, "no 'data' array in the panoptic npz") from None
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as e:
        raise DataError(path, f"corrupt npz ({e})") from None


# --- boxes ---------------------------------------------------------------------------------------


def _rotations(q: np.ndarray) -> np.ndarray:
    """(B, 3, 3) rotations of (B, 4) quaternions w, x, y, z (normalised here)."""
    q = np.asarray(q, np.float64)
    q = q / np.maximum(np.linalg.norm(q, axis=1, keepdims=True), 1e-12)
    w, x, y, z = q.T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        1,
    )


def points_in_boxes(points_world: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(N, B) bool: point n lies in box b (the devkit's ``points_in_box``, boundary included).

    Args:
        points_world: (N, 3) points in the global frame.
        boxes: (B,) BOX_DTYPE rows (centre, size = width, length, height, rotation).
    """
    out = np.zeros((len(points_world), len(boxes)), bool)
    if len(boxes) == 0 or len(points_world) == 0:
        return out
    p = np.asarray(points_world, np.float64)
    R = _rotations(boxes["rotation"])
    half = 0.5 * boxes["size"][:, [1, 0, 2]]  # box x along the length, y across
    # Candidates by x first (points sorted once, a binary search per box): most points are
    # far from most boxes, and testing all of them costs ~3 ms per box on a 34k-point sweep.
    radius = np.linalg.norm(half, axis=1)
    order = np.argsort(p[:, 0], kind="stable")
    xs = p[order, 0]
    lo = np.searchsorted(xs, boxes["centre"][:, 0] - radius, side="left")
    hi = np.searchsorted(xs, boxes["centre"][:, 0] + radius, side="right")
    for b in range(len(boxes)):  # a loop over boxes (tens), each vectorised over points
        near = order[lo[b] : hi[b]]
        local = (p[near] - boxes["centre"][b]) @ R[b]  # R^T (p - c): the box frame
        out[near[np.all(np.abs(local) <= half[b], axis=1)], b] = True
    return out


def panoptic_from_boxes(general: np.ndarray, inside: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(N,) uint16 panoptic labels from lidarseg and boxes, by the devkit's rule.

    ``generate_panoptic_labels.py``: a point takes a box's instance when it lies in the box and
    its general class is the box's category; points matched by two or more boxes, and thing
    points (general 1-23) matched by none, become 0 (noise).
    """
    general = np.asarray(general, np.int64)
    match = inside & (general[:, None] == boxes["general"][None, :].astype(np.int64))
    count = match.sum(axis=1)
    inst = np.where(count == 1, boxes["instance"][np.argmax(match, axis=1)], 0) if len(boxes) else 0
    out = general * 1000 + inst
    thing = (general > 0) & (general < _THING_GENERAL_STOP)
    out[(count > 1) | (thing & (count == 0))] = 0
    return out.astype(np.uint16)


def moving_points(
    inside: np.ndarray, boxes: np.ndarray, things: np.ndarray, instance: np.ndarray | None
) -> np.ndarray:
    """(N,) bool: thing points in a moving box, the same for every point of an instance.

    Args:
        inside: (N, B) from ``points_in_boxes``.
        boxes: (B,) BOX_DTYPE rows (their ``moving`` flag).
        things: (N,) bool, points of a thing class.
        instance: (N,) instance ids, or None; with ids, an instance moves when most of its
            points lie in a moving box.
    """
    moving = things & (inside & boxes["moving"][None, :]).any(axis=1)
    if instance is None:
        return moving
    has = instance > 0
    ids, inv = np.unique(instance[has], return_inverse=True)
    votes = np.bincount(inv, weights=moving[has], minlength=len(ids))
    total = np.bincount(inv, minlength=len(ids))
    out = np.zeros(len(moving), bool)
    out[has] = (votes > 0.5 * total)[inv]
    return out
