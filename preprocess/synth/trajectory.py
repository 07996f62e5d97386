"""Street centre lines, the ego trajectory and the trajectories of moving actors.

Everything lives on the flat world plane z = 0 (the road surface); headings are yaw angles about
+z, 0 along +x, counter-clockwise. A pose ``T_world_object`` maps an object's local frame (x
forward, y left, z up, origin on the ground) into the world.

The ego's body moves on its suspension (``body_motion``): it pitches when it speeds up or slows
down, rolls in curves and wobbles on the road's unevenness, so its sensors are not level. Real
recordings show this, and it is what pose correction (paper III-A.1) and the nuScenes pose
refinement (nuScenes' ego_pose is 2-D) have to undo.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from adaptlps.shared.geometry import rot_x, rot_y


class Polyline:
    """A 2-D polyline parametrised by arc length.

    Args:
        points: (n, 2) float64 vertices (n >= 2), metres.
    """

    def __init__(self, points: np.ndarray):
        self.points = np.asarray(points, np.float64)
        seg = np.diff(self.points, axis=0)
        self.seg_len = np.hypot(seg[:, 0], seg[:, 1])
        self.s = np.concatenate([[0.0], np.cumsum(self.seg_len)])
        self.seg_heading = np.arctan2(seg[:, 1], seg[:, 0])
        # Headings are interpolated between segment centres, unwrapped once here.
        self._heading_unwrapped = np.unwrap(self.seg_heading)
        self._seg_centre = 0.5 * (self.s[:-1] + self.s[1:])

    @property
    def length(self) -> float:
        """Total arc length."""
        return float(self.s[-1])

    def at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions (m, 2) and headings (m,) at arc lengths ``s`` (clamped to the polyline)."""
        s = np.clip(np.asarray(s, np.float64), 0.0, self.length)
        k = np.clip(np.searchsorted(self.s, s, side="right") - 1, 0, len(self.seg_len) - 1)
        frac = (s - self.s[k]) / np.maximum(self.seg_len[k], 1e-12)
        xy = self.points[k] + frac[..., None] * (self.points[k + 1] - self.points[k])
        # Headings interpolated between segment headings so curves turn smoothly.
        heading = np.interp(s, self._seg_centre, self._heading_unwrapped)
        return xy, heading

    def offset_at(
        self, s: np.ndarray, lateral: np.ndarray | float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Positions ``lateral`` metres to the left of the line at ``s``, and the headings."""
        xy, h = self.at(s)
        lat = np.asarray(lateral, np.float64)
        left = np.stack([-np.sin(h), np.cos(h)], axis=-1)
        return xy + lat[..., None] * left, h

    def resampled(self, step_m: float) -> np.ndarray:
        """(n, 2) points every ``step_m`` metres (both ends included)."""
        n = max(2, int(np.ceil(self.length / step_m)) + 1)
        return self.at(np.linspace(0.0, self.length, n))[0]


def pose_2d(xy: np.ndarray, heading: float, z: float = 0.0) -> np.ndarray:
    """(4, 4) float64 pose at a 2-D position and yaw, lifted to height z."""
    c, s = np.cos(heading), np.sin(heading)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[0, 3], T[1, 3], T[2, 3] = xy[0], xy[1], z
    return T


def generate_centerline(
    rng: np.random.Generator,
    length_m: float,
    curve_prob: float,
    step_m: float = 1.0,
    heading0: float = 0.0,
) -> np.ndarray:
    """A road centre line of straight segments and circular arcs, starting at the origin.

    Args:
        rng: the world's generator.
        length_m: total length.
        curve_prob: share of segments that are arcs (radius 45-140 m, 15-60 degrees).
        step_m: sample spacing.
        heading0: initial heading.

    Returns:
        (n, 2) float64 points every ``step_m`` metres.
    """
    curvature = []
    total = 0.0
    first = True
    while total < length_m:
        if not first and rng.random() < curve_prob:
            radius = rng.uniform(45.0, 140.0)
            angle = np.radians(rng.uniform(15.0, 60.0))
            seg = radius * angle
            k = rng.choice([-1.0, 1.0]) / radius
        else:
            seg = rng.uniform(60.0, 160.0)
            k = 0.0
        first = False
        n = max(1, int(round(seg / step_m)))
        curvature += [k] * n
        total += n * step_m
    curvature = np.asarray(curvature[: int(np.ceil(length_m / step_m))])
    heading = heading0 + np.concatenate([[0.0], np.cumsum(curvature * step_m)])
    mid = 0.5 * (heading[1:] + heading[:-1])
    steps = step_m * np.stack([np.cos(mid), np.sin(mid)], axis=1)
    return np.concatenate([[[0.0, 0.0]], np.cumsum(steps, axis=0)])


@dataclass
class Track:
    """An actor moving along a street lane at constant speed.

    Attributes:
        line: the street's centre line.
        lateral_m: offset to the left of the centre line (negative: right side).
        s0_m: arc length at t = 0.
        speed_mps: speed along the line; negative drives against the line's direction.
        s_range: (lo, hi) arc lengths where the actor exists; outside it is hidden.
        z_m: height of the actor's ground point (the road 0, a sidewalk its curb height).
        lag_m: distance behind the reference point (a trailer follows its truck).
    """

    line: Polyline
    lateral_m: float
    s0_m: float
    speed_mps: float
    s_range: tuple[float, float]
    z_m: float = 0.0
    lag_m: float = 0.0

    def s_at(self, t: float) -> float:
        """Arc length of the actor's reference point at time t (s)."""
        direction = 1.0 if self.speed_mps >= 0 else -1.0
        return self.s0_m + self.speed_mps * t - direction * self.lag_m

    def pose(self, t: float) -> np.ndarray | None:
        """(4, 4) T_world_actor at time t, or None when the actor is outside its range."""
        s = self.s_at(t)
        if not self.s_range[0] <= s <= self.s_range[1]:
            return None
        xy, h = self.line.offset_at(np.array([s]), self.lateral_m)
        heading = float(h[0]) + (0.0 if self.speed_mps >= 0 else np.pi)
        return pose_2d(xy[0], heading, self.z_m)

    def velocity(self) -> float:
        """Absolute speed (m/s)."""
        return abs(self.speed_mps)


@dataclass
class EgoTrajectory:
    """The ego vehicle's path: poses of its frame (origin on the road, x forward, level).

    Attributes:
        times_s: (n,) float64 frame times from 0.
        T_world_ego: (n, 4, 4) float64 poses: the level, road-following frame.
        lateral_m: the ego's lane offset from the centre line.
        s_m: (n,) arc lengths along the main road.
        T_world_body: (n, 4, 4) float64 poses of the sprung body, which carries the sensors:
            T_world_ego tilted by the body's pitch and roll (``body_motion``); None: level.
    """

    times_s: np.ndarray
    T_world_ego: np.ndarray
    lateral_m: float
    s_m: np.ndarray
    T_world_body: np.ndarray | None = None

    def body(self, f: int) -> np.ndarray:
        """(4, 4) pose of the body (the sensors' mount) at frame f."""
        return self.T_world_ego[f] if self.T_world_body is None else self.T_world_body[f]


@dataclass(frozen=True)
class BodyMotion:
    """How the ego's body moves on its suspension.

    Attributes:
        pitch_deg_per_mps2: nose-down pitch per m/s^2 of braking (a car's pitch gradient,
            ~3 deg/g).
        roll_deg_per_mps2: outward roll per m/s^2 of lateral acceleration (roll gradient,
            ~5 deg/g).
        wobble_deg: standard deviation of the road-induced pitch and roll, each.
        wobble_period_s: (min, max) periods of the wobble's components.
    """

    pitch_deg_per_mps2: float = 0.3
    roll_deg_per_mps2: float = 0.5
    wobble_deg: float = 0.25
    wobble_period_s: tuple[float, float] = (1.0, 4.0)


def body_motion(
    times_s: np.ndarray,
    speed_mps: np.ndarray,
    heading: np.ndarray,
    motion: BodyMotion,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """(pitch, roll) in radians per frame, in ``SensorModel``'s convention (Ry(pitch) Rx(roll)).

    Pitch is positive nose down (braking: Ry(+) turns +x down); roll is positive left side up
    (Rx(+) turns +y up), the outward roll of a left-hand curve.

    Args:
        times_s: (n,) frame times.
        speed_mps: (n,) speed at each frame.
        heading: (n,) yaw at each frame (unwrapped or not).
        motion: the suspension's parameters.
        rng: a generator of its own (the wobble's phases and periods).
    """
    n = len(times_s)
    if n < 2:
        return np.zeros(n), np.zeros(n)
    accel = np.gradient(speed_mps, times_s)
    yaw_rate = np.gradient(np.unwrap(heading), times_s)
    lateral = speed_mps * yaw_rate  # v^2 kappa: positive in a left-hand curve
    pitch = -np.radians(motion.pitch_deg_per_mps2) * accel
    roll = np.radians(motion.roll_deg_per_mps2) * lateral
    k = 3  # sines per wobble
    for out in (pitch, roll):
        periods = rng.uniform(*motion.wobble_period_s, size=k)
        phases = rng.uniform(0.0, 2.0 * np.pi, size=k)
        wave = np.sin(2.0 * np.pi * times_s[:, None] / periods + phases).sum(axis=1)
        # k unit sines have variance k / 2.
        out += np.radians(motion.wobble_deg) * wave / np.sqrt(k / 2.0)
    return pitch, roll


def ego_trajectory(
    line: Polyline,
    s_start_m: float,
    lateral_m: float,
    n_frames: int,
    dt_s: float,
    speed_mps: float,
    rng: np.random.Generator,
    motion: BodyMotion | None = None,
    body_rng: np.random.Generator | None = None,
) -> EgoTrajectory:
    """Ego poses along a lane with a smoothly varying speed (+-10 %).

    Args:
        line: the main road's centre line.
        s_start_m: arc length of the first frame.
        lateral_m: lane offset (negative = right of the centre line).
        n_frames: number of frames.
        dt_s: time between frames.
        speed_mps: mean speed.
        rng: the world's generator.
        motion: the body's motion on its suspension (None: a level body).
        body_rng: the body motion's own generator (so that adding it leaves the world's draws
            as they were); default a fixed seed.
    """
    t = np.arange(n_frames, dtype=np.float64) * dt_s
    phase, period = rng.uniform(0, 2 * np.pi), rng.uniform(6.0, 14.0)
    speed = speed_mps * (1.0 + 0.1 * np.sin(2 * np.pi * t / period + phase))
    s = s_start_m + np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * dt_s)])
    xy, heading = line.offset_at(s, lateral_m)
    poses = np.stack([pose_2d(xy[i], heading[i]) for i in range(n_frames)])
    if motion is None:
        return EgoTrajectory(t, poses, lateral_m, s)
    pitch, roll = body_motion(
        t, speed, heading, motion, body_rng if body_rng is not None else np.random.default_rng(0)
    )
    tilt = np.zeros((n_frames, 4, 4))
    tilt[:, 3, 3] = 1.0
    tilt[:, :3, :3] = [rot_y(p) @ rot_x(r) for p, r in zip(pitch, roll, strict=True)]
    return EgoTrajectory(t, poses, lateral_m, s, poses @ tilt)
