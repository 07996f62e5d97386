"""LiDAR simulation with Embree: native scans and ideal range images of any sensor.

A scan is one ray per (beam, azimuth step), all from the sensor's optical centre, cast into the
static scene of the sequence (built once) and the frame's moving objects (a small scene rebuilt
per frame, see ``benchmarks/bench_synth.py`` for why); the nearer hit wins. What the sensor
records then depends on:

- geometry: the beam table (``SensorModel.elevations_deg``), the native azimuth steps per sweep
  (``LidarSpec.azimuth_steps``; Pandar64 also has per-channel azimuth offsets), the mounting
  height and tilt (``SensorModel.T_level_sensor``) and the range limits;
- range noise: Gaussian with ``SensorModel.range_noise_m``; vegetation adds an exponential
  penetration depth (leaves are not solid);
- ray drop: random (``random_drop``), at grazing incidence, and for weak returns: a return is
  detected with probability sigmoid(ln(snr) / 0.3), snr = rho cos(i)^0.3 / 0.1 (R10 / r)^2,
  where R10 is the range at which a 10 % Lambertian target is detected half the time;
- intensity: rho cos(i)^a times a range falloff 1 / (1 + (r / r_f)^p), through the sensor's
  calibration curve gain * x^gamma, with multiplicative noise and quantisation (KITTI floats in
  steps of 0.01, nuScenes and PandaSet integers 0-255). Recorded returns also carry a material
  spread: the intensity times exp(s z - s^2 / 2), z ~ N(0, 1), s = the sensor's
  ``material_spread`` times the class's ``MATERIAL_SPREAD`` (mean-preserving; real surfaces of
  one class differ in paint, wear, wetness far more than one reflectivity per object says);
- the ego body: a box (``EgoBody``) below the sensor, the vehicle's roof and bonnet, blocks the
  rays that meet it: no return, in ideal and recorded scans alike (the real nuScenes keyframe
  fills its lowest ring to 18 %).

Ego motion within one sweep is ignored: every ray of a sweep leaves from the pose of the frame
(a rolling-shutter skew of up to v / f, e.g. 0.8 m at 8 m/s and 10 Hz, is not simulated).

"Ideal" scans (ground truth) keep every ray that hits a surface within the range limits, at the
exact range, with the noiseless intensity; "recorded" scans apply noise and all ray drops.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace

import numba
import numpy as np
from embreex import mesh_construction, rtcore_scene

from adaptlps.preprocess.synth.classes import FINE, FINE_CLASSES
from adaptlps.shared.errors import ConfigError
from adaptlps.shared.sensors import PRESETS, SensorModel


@dataclass(frozen=True)
class IntensityModel:
    """A sensor's intensity: physics, then its calibration curve and quantisation.

    Attributes:
        incidence_exponent: a in cos(i)^a.
        falloff_range_m, falloff_power: the range falloff 1 / (1 + (r / r_f)^p) that the
            sensor's own compensation leaves in the data.
        gain, gamma: calibration curve gain * x^gamma.
        noise: relative 1-sigma noise.
        step: quantisation step of the normalised [0, 1] value (0.01 for KITTI's remission,
            1 / 255 for 8-bit sensors).
    """

    incidence_exponent: float = 0.7
    falloff_range_m: float = 40.0
    falloff_power: float = 2.0
    gain: float = 0.6
    gamma: float = 0.6
    noise: float = 0.06
    step: float = 0.01

    def __call__(
        self, reflectivity: np.ndarray, cos_incidence: np.ndarray, range_m: np.ndarray
    ) -> np.ndarray:
        """Noiseless normalised intensity in [0, 1] (float32), quantised to ``step``.

        The simulation evaluates the same formula inside its kernel (``_finish``), with the
        noise of a recorded scan.
        """
        x = reflectivity * np.maximum(cos_incidence, 0.0) ** self.incidence_exponent
        x = x / (1.0 + (range_m / self.falloff_range_m) ** self.falloff_power)
        value = np.clip(self.gain * np.power(np.maximum(x, 0.0), self.gamma), 0.0, 1.0)
        return (np.floor(value / self.step + 0.5) * self.step).astype(np.float32)


@dataclass(frozen=True)
class EgoBody:
    """The vehicle below a roof sensor: a box in the (level) sensor frame, down to the ground.

    The sensor sits above the box's top face: a ray that reaches the top face within the box's
    footprint is blocked. Only the top face matters (a ray that passes its edge goes on outside
    the footprint), so the box is given by it.

    Attributes:
        front_m, back_m: extent of the footprint ahead of (+x) and behind (-x) the sensor.
        half_width_m: half its width (y).
        drop_m: depth of the top face below the sensor's optical centre.
    """

    front_m: float
    back_m: float
    half_width_m: float
    drop_m: float

    def entry_distance(self, directions: np.ndarray, ground_m: float) -> np.ndarray:
        """(N,) float32 distance along each ray (sensor frame) to the box, inf where it misses.

        Args:
            directions: (N, 3) unit rays from the optical centre, sensor frame.
            ground_m: the box reaches down to this depth below the sensor.
        """
        d = np.asarray(directions, np.float32)
        lo = np.array([-self.back_m, -self.half_width_m, -ground_m], np.float32)
        hi = np.array([self.front_m, self.half_width_m, -self.drop_m], np.float32)
        with np.errstate(divide="ignore", invalid="ignore"):
            t0, t1 = lo / d, hi / d
        t_near = np.nanmax(np.minimum(t0, t1), axis=1)
        t_far = np.nanmin(np.maximum(t0, t1), axis=1)
        # The origin lies outside the box (above it), so a hit enters at t_near > 0.
        hit = (t_near <= t_far) & (t_near > 0)
        return np.where(hit, t_near, np.inf).astype(np.float32)


# Material spread per fine class (log-space std of a recorded return's intensity, before the
# sensor's factor): fitted to the real SemanticKITTI scan (seq 00 frame 0), whose per-class
# coefficient of variation is road 0.53, sidewalk 0.27, terrain 0.37, building+fence+pole
# (manmade) 0.38, vegetation 0.40, car 1.26, against 0.19, 0.12, 0.14, 0.23, 0.15, 0.47 of the
# world without it: the spread adds the difference in quadrature. Classes not listed: 0.3.
MATERIAL_SPREAD = {
    "road": 0.5,
    "lane_marking": 0.3,
    "parking": 0.5,
    "sidewalk": 0.25,
    "other_ground": 0.3,
    "terrain": 0.35,
    "building": 0.3,
    "fence": 0.35,
    "wall": 0.3,
    "pole": 0.3,
    "sign_pole": 0.3,
    "traffic_sign": 0.2,
    "vegetation": 0.37,
    "trunk": 0.3,
    "car": 0.6,
    "truck": 0.5,
    "bus": 0.5,
    "trailer": 0.5,
    "construction_vehicle": 0.5,
}


def material_spread_table(factor: float) -> np.ndarray:
    """(fine classes,) float32: the log-space intensity spread of each fine class."""
    return np.array([factor * MATERIAL_SPREAD.get(c.name, 0.3) for c in FINE_CLASSES], np.float32)


@dataclass(frozen=True)
class LidarSpec:
    """Everything the simulation needs to know about a sensor beyond its SensorModel.

    Attributes:
        sensor: geometry (beams, range limits, mounting, range noise).
        azimuth_steps: native columns per sweep (HDL-64E ~2000, HDL-32E 1084, Pandar64 1800).
        rotation_hz: spin rate (per-point times of PandaSet).
        beam_azimuth_offsets_deg: per beam (top first) azimuth offset, or None.
        random_drop: probability that a return is lost at random.
        range_at_10pct_m: R10 of the detection model (see the module docstring).
        grazing_cos: below this cos(incidence) returns fade out linearly to 0 at 0.2 of it.
        vegetation_scatter_m: mean penetration depth of returns from vegetation.
        intensity: the intensity model.
        material_spread: the sensor's factor on ``MATERIAL_SPREAD`` (0: none).
        ego_body: the vehicle below the sensor (None: nothing blocks the rays).
    """

    sensor: SensorModel
    azimuth_steps: int
    rotation_hz: float = 10.0
    beam_azimuth_offsets_deg: tuple[float, ...] | None = None
    random_drop: float = 0.01
    range_at_10pct_m: float = 50.0
    grazing_cos: float = 0.02
    vegetation_scatter_m: float = 0.12
    intensity: IntensityModel = field(default_factory=IntensityModel)
    material_spread: float = 0.0
    ego_body: EgoBody | None = None

    def __post_init__(self):
        if isinstance(self.ego_body, dict | list | tuple):
            # From a [synth] table: {front_m, back_m, half_width_m, drop_m} or the four numbers.
            body = self.ego_body
            body = EgoBody(**body) if isinstance(body, dict) else EgoBody(*map(float, body))
            object.__setattr__(self, "ego_body", body)
        if self.material_spread < 0:
            raise ConfigError(f"sensor {self.sensor.name!r}: material_spread must be >= 0")
        if self.azimuth_steps < 8:
            raise ConfigError(f"sensor {self.sensor.name!r}: azimuth_steps must be >= 8")
        offs = self.beam_azimuth_offsets_deg
        if offs is not None and len(offs) != self.sensor.height:
            raise ConfigError(
                f"sensor {self.sensor.name!r}: {len(offs)} azimuth offsets for "
                f"{self.sensor.height} beams"
            )

    @property
    def shape(self) -> tuple[int, int]:
        """(beams, azimuth steps) of a native scan."""
        return self.sensor.height, self.azimuth_steps

    def to_dict(self) -> dict:
        """All parameters as JSON values."""
        d = asdict(self)
        d["sensor"] = self.sensor.to_dict()
        return d

    def column_azimuths_rad(self) -> np.ndarray:
        """(N,) azimuth of each native column: counter-clockwise from straight ahead."""
        return 2 * np.pi * (np.arange(self.azimuth_steps) + 0.5) / self.azimuth_steps

    def ray_directions(self) -> np.ndarray:
        """(H, N, 3) float32 unit rays of a native scan in the sensor frame, top beam first."""
        el = self.sensor.elevations_rad()[:, None]
        az = self.column_azimuths_rad()[None, :]
        if self.beam_azimuth_offsets_deg is not None:
            az = az + np.radians(np.asarray(self.beam_azimuth_offsets_deg))[:, None]
        d = np.stack(
            np.broadcast_arrays(np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)), -1
        )
        return d.astype(np.float32)


# Pandar64 channel azimuth offsets (channel 1 = top), pandaset-devkit
# tutorials/raw_depth_projection/pandar64_channel_distribution.csv (SPEC-datasets.md 1.4).
_PANDAR64_H_OFF = (
    -1.042, -1.042, -1.042, -1.042, -1.042, -1.042, 1.042, 3.125, 5.208, -5.208, -3.125, -1.042,
    1.042, 3.125, 5.208, -5.208, -3.125, -1.042, 1.042, 3.125, 5.208, -5.208, -3.125, -1.042,
    1.042, 3.125, 5.208, -5.208, -3.125, -1.042, 1.042, 3.125, 5.208, -5.208, -3.125, -1.042,
    1.042, 3.125, 5.208, -5.208, -3.125, -1.042, 1.042, 3.125, 5.208, -5.208, -3.125, -1.042,
    1.042, 3.125, 5.208, -5.208, -3.125, -1.042, -1.042, -1.042, -1.042, -1.042, -1.042,
    -1.042, -1.042, -1.042, -1.042, -1.042,
)  # fmt: skip

# The native parameters of each preset. Intensity curves were fitted by eye to the class
# medians of the real sample scans in ../shared/data/real (KITTI: road ~0.25, building ~0.42,
# car ~0.09; nuScenes: median ~12 of 255 with a long tail; PandaSet: road ~7, building ~22).
_NATIVE: dict[str, dict] = {
    "hdl64": dict(
        azimuth_steps=2000,  # 0.18 deg per step in SemanticKITTI seq 00 (SPEC 1.1)
        rotation_hz=10.0,
        random_drop=0.01,
        range_at_10pct_m=50.0,  # HDL-64E S2: 50 m on pavement, 120 m on cars / foliage
        intensity=IntensityModel(0.3, 45.0, 3.0, 0.64, 0.35, 0.08, 0.01),
        material_spread=0.9,
        # Fitted to the lowest rows' fill of the real scan (seq 00 frame 0, nearest-beam rows:
        # 0.39-0.6 filled): the Passat's roof 0.5 m below the sensor. [approximate]
        ego_body=EgoBody(front_m=0.6, back_m=1.3, half_width_m=1.1, drop_m=0.5),
    ),
    "hdl32": dict(
        azimuth_steps=1084,  # nuScenes: 1,084 columns of 32 points per sweep (20 Hz)
        rotation_hz=20.0,
        random_drop=0.02,
        range_at_10pct_m=40.0,
        intensity=IntensityModel(0.5, 30.0, 1.5, 0.3, 0.7, 0.10, 1.0 / 255.0),
        # The real keyframe's intensity std is 0.080 (mean 0.074); without the spread 0.034.
        material_spread=2.4,
        # Fitted to the fill of rings 0-8 of the real keyframe (0.18, 0.29, 0.40, 0.48, 0.52,
        # 0.61, 0.69, 0.85, 0.95), less the world's own misses: the Zoe's roof 0.5 m below
        # LIDAR_TOP, 1.5 m wide.
        ego_body=EgoBody(front_m=0.9, back_m=1.2, half_width_m=0.75, drop_m=0.5),
    ),
    "pandar64": dict(
        azimuth_steps=1800,  # 0.2 deg at 10 Hz
        rotation_hz=10.0,
        beam_azimuth_offsets_deg=_PANDAR64_H_OFF,
        random_drop=0.01,
        range_at_10pct_m=110.0,  # spec: 200 m at 10 %; derated for the whole field of view
        intensity=IntensityModel(0.8, 60.0, 2.0, 0.17, 0.55, 0.10, 1.0 / 255.0),
        # PandaSet 002/00: per-class coefficient of variation road 0.82, manmade 0.97,
        # vegetation 0.67.
        material_spread=2.0,
        # The Pacifica's roof below the Pandar64 mast. [unsure: not fitted; the fixture's rows
        # are off while its pose origin is not the optical centre]
        ego_body=EgoBody(front_m=1.0, back_m=1.6, half_width_m=0.9, drop_m=0.45),
    ),
}

SYNTH_KEYS = (
    "azimuth_steps",
    "rotation_hz",
    "random_drop",
    "range_at_10pct_m",
    "grazing_cos",
    "vegetation_scatter_m",
    "material_spread",
    "ego_body",
)


def lidar_spec(sensor: SensorModel, **overrides) -> LidarSpec:
    """The simulation parameters of a sensor: its preset's, or defaults for a custom sensor.

    A custom sensor gets ``azimuth_steps = 2 * width`` unless given, and the intensity model of
    the preset with the same intensity scale (8-bit sensors: hdl32's; float: hdl64's).

    Args:
        sensor: the SensorModel.
        **overrides: any LidarSpec field (e.g. ``azimuth_steps``), or ``intensity`` as a dict.
    """
    if sensor.name in _NATIVE and sensor == _preset_geometry(sensor.name):
        base = dict(_NATIVE[sensor.name])
    elif sensor.name in _NATIVE:
        base = dict(_NATIVE[sensor.name])
        if (
            base.get("beam_azimuth_offsets_deg")
            and len(base["beam_azimuth_offsets_deg"]) != sensor.height
        ):
            base.pop("beam_azimuth_offsets_deg")
    else:
        like = "hdl32" if sensor.intensity_scale > 1.0 else "hdl64"
        # A custom sensor sits on another vehicle: no ego body unless its [synth] table has one.
        base = {
            k: v
            for k, v in _NATIVE[like].items()
            if k not in ("beam_azimuth_offsets_deg", "ego_body")
        }
        base["azimuth_steps"] = 2 * sensor.width
    unknown = set(overrides) - {f for f in LidarSpec.__dataclass_fields__ if f != "sensor"}
    if unknown:
        raise ConfigError(f"sensor {sensor.name!r}: unknown simulation keys {sorted(unknown)}")
    if isinstance(overrides.get("intensity"), dict):
        overrides["intensity"] = replace(
            base.get("intensity", IntensityModel()), **overrides["intensity"]
        )
    base.update(overrides)
    return LidarSpec(sensor=sensor, **base)


def _preset_geometry(name: str) -> SensorModel:
    return PRESETS[name]


# --- ray casting ----------------------------------------------------------------------------------


@dataclass
class Hits:
    """Per-ray results of a cast (flat arrays of N rays).

    Attributes:
        range_m: (N,) float32 distance to the hit, inf for a miss.
        fine: (N,) uint8 fine class of the hit face (0 for a miss).
        reflectivity: (N,) float32.
        obj: (N,) int32 object index, -1 for a miss.
        cos_incidence: (N,) float32 |cos| of the angle between the ray and the face normal.
    """

    range_m: np.ndarray
    fine: np.ndarray
    reflectivity: np.ndarray
    obj: np.ndarray
    cos_incidence: np.ndarray


class _EmbreeMesh:
    """An Embree scene over one Mesh with its per-face attribute tables."""

    def __init__(self, vertices, faces, face_class, face_refl, face_obj):
        self.scene = rtcore_scene.EmbreeScene()
        self.n_faces = len(faces)
        if self.n_faces:
            mesh_construction.TriangleMesh(
                self.scene,
                np.ascontiguousarray(vertices, np.float32),
                np.ascontiguousarray(faces, np.int32),
            )
        self.face_class = np.ascontiguousarray(face_class, np.uint8)
        self.face_refl = np.ascontiguousarray(face_refl, np.float32)
        self.face_obj = np.ascontiguousarray(face_obj, np.int32)

    def intersect(self, origins, dirs, tmax):
        """(primID, tfar, Ng) of Embree's batched query; tmax bounds every ray."""
        n = len(dirs)
        if self.n_faces == 0 or n == 0:
            return np.full(n, -1, np.int32), tmax, np.zeros((n, 3), np.float32)
        out = self.scene.run(origins, dirs, dists=tmax.copy(), output=1)
        return out["primID"], out["tfar"], out["Ng"]


@numba.njit(cache=True, nogil=True)
def _merge_hits(prim_s, t_s, ng_s, prim_d, t_d, ng_d, dirs, tables_s, tables_d, out):
    # Per ray: the nearer of the static and the dynamic hit (the dynamic query was bounded by
    # the static hit, so any dynamic hit is nearer), its attributes and |cos(incidence)|.
    s_class, s_refl, s_obj = tables_s
    d_class, d_refl, d_obj = tables_d
    rng_m, fine, refl, obj, cos = out
    for i in range(dirs.shape[0]):
        if prim_d[i] >= 0:
            p = prim_d[i]
            rng_m[i] = t_d[i]
            fine[i], refl[i], obj[i] = d_class[p], d_refl[p], d_obj[p]
            nx, ny, nz = ng_d[i, 0], ng_d[i, 1], ng_d[i, 2]
        elif prim_s[i] >= 0:
            p = prim_s[i]
            rng_m[i] = t_s[i]
            fine[i], refl[i], obj[i] = s_class[p], s_refl[p], s_obj[p]
            nx, ny, nz = ng_s[i, 0], ng_s[i, 1], ng_s[i, 2]
        else:
            rng_m[i] = np.inf
            fine[i], refl[i], obj[i] = 0, 0.0, -1
            cos[i] = 0.0
            continue
        norm = math.sqrt(nx * nx + ny * ny + nz * nz)
        dot = nx * dirs[i, 0] + ny * dirs[i, 1] + nz * dirs[i, 2]
        cos[i] = abs(dot) / norm if norm > 0 else 0.0


class SceneCaster:
    """Casts rays into a world: its static scene (built once) plus moving objects per frame.

    Args:
        world: the World (``adaptlps.preprocess.synth.world``).
    """

    def __init__(self, world):
        self.world = world
        m = world.static_mesh
        self.static = _EmbreeMesh(
            m.vertices, m.faces, m.face_class, m.face_reflectivity, world.static_face_object
        )
        self._frame_t: float | None = None
        self._dynamic: _EmbreeMesh | None = None

    def set_time(
        self, t: float, centre: np.ndarray | None = None, radius_m: float | None = None
    ) -> None:
        """Pose the moving objects at time t (rebuilds the small dynamic scene).

        ``centre`` and ``radius_m`` leave out the actors no ray from around ``centre`` can
        reach (every sensor of the frame must lie within ``radius_m`` of its reach).
        """
        if self._frame_t == t and self._dynamic is not None:
            return
        mesh, face_obj = self.world.dynamic_mesh(t, centre, radius_m)
        self._dynamic = _EmbreeMesh(
            mesh.vertices, mesh.faces, mesh.face_class, mesh.face_reflectivity, face_obj
        )
        self._frame_t = t

    def cast(self, origin: np.ndarray, dirs: np.ndarray, max_range_m: float) -> Hits:
        """Cast rays from one origin.

        Args:
            origin: (3,) world-frame ray origin.
            dirs: (N, 3) float32 unit directions, world frame.
            max_range_m: rays end here.

        Returns:
            The Hits (misses have range inf).
        """
        dirs = np.ascontiguousarray(dirs, np.float32)
        n = len(dirs)
        origins = np.broadcast_to(np.asarray(origin, np.float32), (n, 3)).copy()
        tmax = np.full(n, max_range_m, np.float32)
        prim_s, t_s, ng_s = self.static.intersect(origins, dirs, tmax)
        t_limit = np.where(prim_s >= 0, t_s, np.float32(max_range_m)).astype(np.float32)
        dyn = self._dynamic if self._dynamic is not None else _EmbreeMesh(*_EMPTY)
        prim_d, t_d, ng_d = dyn.intersect(origins, dirs, t_limit)
        out = (
            np.empty(n, np.float32),
            np.empty(n, np.uint8),
            np.empty(n, np.float32),
            np.empty(n, np.int32),
            np.empty(n, np.float32),
        )
        _merge_hits(
            prim_s,
            t_s,
            ng_s,
            prim_d,
            t_d,
            ng_d,
            dirs,
            (self.static.face_class, self.static.face_refl, self.static.face_obj),
            (dyn.face_class, dyn.face_refl, dyn.face_obj),
            out,
        )
        return Hits(*out)


_EMPTY = (
    np.zeros((0, 3), np.float32),
    np.zeros((0, 3), np.int32),
    np.zeros(1, np.uint8),
    np.zeros(1, np.float32),
    np.zeros(1, np.int32),
)


# --- scans ----------------------------------------------------------------------------------------


@dataclass
class SimScan:
    """One simulated sweep on its (beam, column) grid.

    Attributes:
        range_m: (H, N) float32, 0 where there is no return.
        valid: (H, N) bool, True where the sensor records a return.
        points: (H, N, 3) float32 sensor frame (zeros without return).
        intensity: (H, N) float32 normalised [0, 1], quantised.
        fine: (H, N) uint8 fine class of the return (0 without).
        obj: (H, N) int32 object index (-1 without).
        directions: (H, N, 3) float32 ray directions, sensor frame.
        T_world_sensor: (4, 4) float64 pose of the sensor.
    """

    range_m: np.ndarray
    valid: np.ndarray
    points: np.ndarray
    intensity: np.ndarray
    fine: np.ndarray
    obj: np.ndarray
    directions: np.ndarray
    T_world_sensor: np.ndarray


def detection_probability(
    reflectivity: np.ndarray, cos_incidence: np.ndarray, range_m: np.ndarray, spec: LidarSpec
) -> np.ndarray:
    """Probability that a return is detected (weak-return and grazing-incidence drop).

    Args:
        reflectivity, cos_incidence, range_m: (N,) per return.
        spec: the sensor's simulation parameters.

    Returns:
        (N,) float32 in [0, 1].
    """
    out = np.empty(len(range_m), np.float32)
    _detect(
        np.asarray(reflectivity, np.float32),
        np.asarray(cos_incidence, np.float32),
        np.asarray(range_m, np.float32),
        spec.range_at_10pct_m,
        spec.grazing_cos,
        out,
    )
    return out


@numba.njit(cache=True, nogil=True, inline="always")
def _p_detect(refl, cos, r, r10, graze):
    # snr = rho cos^0.3 / 0.1 (R10 / r)^2; p = sigmoid(ln(snr) / 0.3) = 1 / (1 + snr^(-1/0.3)),
    # evaluated in logs (one exp instead of three powers).
    r = max(r, 1e-3)
    log_snr = (
        math.log(max(refl, 1e-6) * 10.0) + 0.3 * math.log(max(cos, 1e-6)) + 2.0 * math.log(r10 / r)
    )
    p = 1.0 / (1.0 + math.exp(min(-log_snr / 0.3, 80.0)))
    g = min(max((cos - 0.2 * graze) / (0.8 * graze), 0.0), 1.0)
    return p * g


@numba.njit(cache=True, nogil=True)
def _detect(refl, cos, r, r10, graze, out):
    for i in range(r.shape[0]):
        out[i] = _p_detect(refl[i], cos[i], r[i], r10, graze)


@numba.njit(cache=True, nogil=True)
def _finish(hits, limits, rand, drop, intensity, veg_class, spread, out):
    # One pass per ray: range limits, (recorded only) noise, vegetation penetration and the ray
    # drops, then the intensity model and quantisation. ``rand`` is empty for an ideal scan.
    rng_m, fine, refl, obj, cos = hits
    min_r, max_r = limits
    random_drop, r10, graze = drop
    ia, fr, fp, gain, gamma, step = intensity
    noise, depth, u_drop, u_det, i_noise, m_noise = rand
    o_range, o_valid, o_int, o_fine, o_obj = out
    recorded = noise.shape[0] > 0
    for i in range(rng_m.shape[0]):
        r = rng_m[i]
        ok = r >= min_r and r <= max_r  # False for misses (inf)
        if ok and recorded:
            r = r + noise[i]
            if fine[i] == veg_class:
                r += depth[i]
            ok = r >= min_r and r <= max_r and u_drop[i] >= random_drop
            if ok:
                ok = u_det[i] < _p_detect(refl[i], cos[i], r, r10, graze)
        if not ok:
            o_range[i], o_valid[i], o_int[i], o_fine[i], o_obj[i] = 0.0, False, 0.0, 0, -1
            continue
        # rho cos^a / (1 + (r / r_f)^p), then gain x^gamma, through logs.
        c = max(cos[i], 1e-6)
        x = refl[i] * math.exp(ia * math.log(c)) / (1.0 + math.exp(fp * math.log(r / fr)))
        v = gain * math.exp(gamma * math.log(max(x, 1e-12)))
        if recorded:
            # Material spread, mean-preserving (lognormal), then the sensor's own noise.
            sd = spread[fine[i]]
            v *= math.exp(sd * m_noise[i] - 0.5 * sd * sd) * (1.0 + i_noise[i])
        v = min(max(v, 0.0), 1.0)
        o_range[i], o_valid[i] = r, True
        o_int[i] = np.floor(v / step + 0.5) * step
        o_fine[i], o_obj[i] = fine[i], obj[i]


@numba.njit(cache=True, nogil=True)
def _rotate(dirs, R):
    # (N, 3) @ R.T without BLAS (whose threads fight for the cores when the machine is busy).
    out = np.empty_like(dirs)
    for i in range(dirs.shape[0]):
        x, y, z = dirs[i, 0], dirs[i, 1], dirs[i, 2]
        for k in range(3):
            out[i, k] = R[k, 0] * x + R[k, 1] * y + R[k, 2] * z
    return out


def cast_scan(
    caster: SceneCaster, spec: LidarSpec, T_world_sensor: np.ndarray, directions: np.ndarray
) -> Hits:
    """Cast a grid of sensor-frame rays from a sensor pose (flat Hits of H * N rays).

    Rays that meet the sensor's ego body first end there: no return (real sensors drop their
    vehicle's returns below the minimum range; nuScenes labels the few beyond it ignore).
    """
    flat = np.ascontiguousarray(directions.reshape(-1, 3), np.float32)
    R = np.ascontiguousarray(T_world_sensor[:3, :3], np.float32)
    hits = caster.cast(T_world_sensor[:3, 3], _rotate(flat, R), spec.sensor.max_range_m)
    if spec.ego_body is not None:
        # In the sensor frame: the mounting tilt (a degree or two) moves the box by centimetres.
        t = spec.ego_body.entry_distance(flat, spec.sensor.mounting_height_m)
        body = t < hits.range_m
        hits.range_m[body] = np.inf
        hits.fine[body] = FINE["none"]
        hits.reflectivity[body] = 0.1
        hits.obj[body] = -1
        hits.cos_incidence[body] = 1.0
    return hits


def finish_scan(
    hits: Hits,
    spec: LidarSpec,
    T_world_sensor: np.ndarray,
    directions: np.ndarray,
    rng: np.random.Generator | None,
) -> SimScan:
    """Turn the hits of a cast into what the sensor records (rng) or the ideal scan (None)."""
    H, N = directions.shape[:2]
    n = H * N
    sensor = spec.sensor
    if rng is not None:
        rand = (
            rng.standard_normal(n, np.float32) * np.float32(sensor.range_noise_m),
            rng.exponential(spec.vegetation_scatter_m, n).astype(np.float32),
            rng.random(n, np.float32),
            rng.random(n, np.float32),
            rng.standard_normal(n, np.float32) * np.float32(spec.intensity.noise),
            rng.standard_normal(n, np.float32),
        )
    else:
        rand = tuple(np.zeros(0, np.float32) for _ in range(6))
    out = (
        np.empty(n, np.float32),
        np.empty(n, np.bool_),
        np.empty(n, np.float32),
        np.empty(n, np.uint8),
        np.empty(n, np.int32),
    )
    im = spec.intensity
    _finish(
        (hits.range_m, hits.fine, hits.reflectivity, hits.obj, hits.cos_incidence),
        (float(sensor.min_range_m), float(sensor.max_range_m)),
        rand,
        (float(spec.random_drop), float(spec.range_at_10pct_m), float(spec.grazing_cos)),
        (
            float(im.incidence_exponent),
            float(im.falloff_range_m),
            float(im.falloff_power),
            float(im.gain),
            float(im.gamma),
            float(im.step),
        ),
        FINE["vegetation"],
        material_spread_table(spec.material_spread),
        out,
    )
    rr, valid, inten, fine, obj = out
    flat = directions.reshape(-1, 3)
    return SimScan(
        range_m=rr.reshape(H, N),
        valid=valid.reshape(H, N),
        points=(flat * rr[:, None]).reshape(H, N, 3),
        intensity=inten.reshape(H, N),
        fine=fine.reshape(H, N),
        obj=obj.reshape(H, N),
        directions=directions,
        T_world_sensor=np.asarray(T_world_sensor, np.float64),
    )


def simulate_scan(
    caster: SceneCaster,
    spec: LidarSpec,
    T_world_sensor: np.ndarray,
    rng: np.random.Generator | None,
    directions: np.ndarray | None = None,
) -> SimScan:
    """Scan the world from one sensor pose.

    Args:
        caster: the SceneCaster, already posed at the frame's time (``set_time``).
        spec: the sensor's simulation parameters.
        T_world_sensor: (4, 4) pose of the sensor's optical centre in the world.
        rng: the generator for noise and drops; None gives the ideal scan (exact ranges, no ray
            drop, noiseless intensity).
        directions: (H, N, 3) sensor-frame rays; default the native scan's
            (``spec.ray_directions()``); pass ``sensor.ray_directions()`` for range images.

    Returns:
        The SimScan on the rays' (H, N) grid.
    """
    dirs = spec.ray_directions() if directions is None else directions
    hits = cast_scan(caster, spec, T_world_sensor, dirs)
    return finish_scan(hits, spec, T_world_sensor, dirs, rng)


def simulate_pair(
    caster: SceneCaster,
    spec: LidarSpec,
    T_world_sensor: np.ndarray,
    rng: np.random.Generator,
    directions: np.ndarray | None = None,
) -> tuple[SimScan, SimScan]:
    """The ideal and the recorded scan of one pose from a single cast: (ideal, recorded)."""
    dirs = spec.ray_directions() if directions is None else directions
    hits = cast_scan(caster, spec, T_world_sensor, dirs)
    return (
        finish_scan(hits, spec, T_world_sensor, dirs, None),
        finish_scan(hits, spec, T_world_sensor, dirs, rng),
    )


def sensor_pose(sensor: SensorModel, T_world_ego: np.ndarray) -> np.ndarray:
    """T_world_sensor of a sensor mounted on the ego: its height and tilt above the ego origin.

    Every sensor sits straight above the ego frame's origin (no lever arm), so sensors on the
    same ego pose differ only in mounting height and tilt.
    """
    return np.asarray(T_world_ego, np.float64) @ sensor.T_level_sensor()


def expected_points(spec: LidarSpec) -> int:
    """Native slots per sweep (beams x azimuth steps)."""
    return int(math.prod(spec.shape))
