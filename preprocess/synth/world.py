"""The procedural driving world: streets, ground, buildings, vegetation, furniture and actors.

``build_world(style, seed, ...)`` draws one world from its own seeded generator:

1. a main road of straight segments and arcs, crossed by straight cross streets (intersections
   and T-junctions), each street with lanes, a curb zone (a parking lane or curbside parking),
   curbs, sidewalks and, on wide urban roads, a raised median (other-flat);
2. a terrain height field around the streets (lawns near them, hills rising behind the blocks),
   sunk below the road and sidewalk surfaces so it never pokes through them;
3. buildings in rows along every street side (footprint, height and setback from the style),
   front fences and hedges, yard and street trees, forests, bushes, street lights and signs;
4. parked cars, motorcycles, bicycles, trailers and standing pedestrians; construction zones
   (barriers, cones, an excavator); moving cars, trucks with trailers, buses, motorcyclists,
   cyclists and walking pedestrians on tracks along the lanes and sidewalks;
5. the ego trajectory along a lane of the main road.

World frame: x, y on the ground, z up; the road surface is the plane z = 0. Every object is a
triangle mesh whose faces carry a fine class and a reflectivity; every object has a unique
instance id (things get the ids 1..n_things, so nuScenes' 3-digit panoptic instances fit) and a
moving flag. Static objects are merged into one mesh (one Embree scene per sequence); moving
objects are re-posed every frame (``World.dynamic_mesh``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from adaptlps.preprocess.synth import assets
from adaptlps.preprocess.synth.classes import FINE, FINE_CLASSES, THING
from adaptlps.preprocess.synth.primitives import Mesh, MeshBuilder, concat_meshes, grid, strip
from adaptlps.preprocess.synth.styles import Style
from adaptlps.preprocess.synth.trajectory import (
    EgoTrajectory,
    Polyline,
    Track,
    ego_trajectory,
    generate_centerline,
    pose_2d,
)

MAX_THINGS = 999  # nuScenes panoptic stores class * 1000 + instance in uint16
HIDDEN_Z = -1.0e4  # where actors outside their track wait (far below every ray's reach)


@dataclass
class Street:
    """One street: its centre line and cross-section.

    Attributes:
        line: centre line.
        lanes_per_direction: driving lanes each way.
        lane_width_m: width of a lane.
        median_m: width of the raised median (0 = none).
        curb_zone_m: width of the curb-side zone (parking lane or curbside parking) per side.
        parking_lane: (right, left): the zone is a marked parking lane (else road surface).
        sidewalk_m: sidewalk width.
        curb_m: curb height (the sidewalk's surface height).
        main: True for the main road.
    """

    line: Polyline
    lanes_per_direction: int
    lane_width_m: float
    median_m: float
    curb_zone_m: float
    parking_lane: tuple[bool, bool]
    sidewalk_m: float
    curb_m: float
    main: bool = False
    tree: cKDTree | None = field(default=None, repr=False)

    @property
    def half_width_m(self) -> float:
        """Centre line to curb."""
        return self.median_m / 2 + self.lanes_per_direction * self.lane_width_m + self.curb_zone_m

    def lane_lateral(self, k: int, forward: bool) -> float:
        """Lateral offset of lane k (0 = innermost) of a direction (forward = along the line)."""
        lat = self.median_m / 2 + (k + 0.5) * self.lane_width_m
        return -lat if forward else lat

    def build_tree(self) -> None:
        """Index dense centre-line samples for distance queries."""
        self.tree = cKDTree(self.line.resampled(0.5))

    def distance(self, xy: np.ndarray) -> np.ndarray:
        """Distance of points (m, 2) to the centre line (to 0.5 m samples: error < 1 cm)."""
        return self.tree.query(xy)[0]


@dataclass
class WorldObject:
    """One object of the world.

    Attributes:
        kind: what it is ("car", "building", "terrain", ...).
        fine: its main fine class (cuboid label, thing or stuff).
        mesh: triangles in the local frame (world frame for ground objects, pose identity).
        pose: (4, 4) T_world_object of a static object, None for a moving one.
        track: the Track of a moving object, or None.
        moving: the moving flag of every point on it.
        motion: PandaSet attributes.object_motion: "Parked", "Stopped", "Moving" or "".
        instance: unique id in the world (assigned by ``build_world``).
    """

    kind: str
    fine: int
    mesh: Mesh
    pose: np.ndarray | None = None
    track: Track | None = None
    moving: bool = False
    motion: str = ""
    instance: int = 0

    @property
    def is_thing(self) -> bool:
        """True for objects of a thing class of the common space."""
        return bool(THING[self.fine])

    def pose_at(self, t: float) -> np.ndarray | None:
        """T_world_object at time t (None: a moving object outside its track)."""
        if self.track is None:
            return self.pose
        return self.track.pose(t)

    def local_box(self) -> tuple[np.ndarray, np.ndarray]:
        """(centre (3,), size (3,)) of the local axis-aligned bounding box."""
        lo, hi = self.mesh.bounds()
        return 0.5 * (lo + hi), hi - lo


@dataclass
class World:
    """A built world.

    Attributes:
        style: the style it was drawn from.
        seed: the seed it was drawn with.
        streets: main road first.
        objects: every object; index = object index used by the ray caster.
        static_mesh: all static objects merged, world frame.
        static_face_object: (F,) int32 object index of each static face.
        actors: indices of the moving objects, in a fixed order.
        ego: the ego trajectory.
        bounds: ((xmin, ymin), (xmax, ymax)) of the terrain.
    """

    style: Style
    seed: int
    streets: list[Street]
    objects: list[WorldObject]
    static_mesh: Mesh
    static_face_object: np.ndarray
    actors: list[int]
    ego: EgoTrajectory
    bounds: tuple[tuple[float, float], tuple[float, float]]
    _dyn: tuple | None = field(default=None, repr=False)

    @property
    def object_instance(self) -> np.ndarray:
        """(O,) uint32 instance id of every object."""
        return np.array([o.instance for o in self.objects], np.uint32)

    @property
    def object_moving(self) -> np.ndarray:
        """(O,) bool moving flag of every object."""
        return np.array([o.moving for o in self.objects], bool)

    def _dynamic_layout(self):
        if self._dyn is None:
            meshes = [self.objects[i].mesh for i in self.actors]
            merged = concat_meshes(meshes)
            counts_v = np.array([len(m.vertices) for m in meshes], np.int64)
            counts_f = np.array([m.n_faces for m in meshes], np.int64)
            face_object = np.repeat(np.asarray(self.actors, np.int32), counts_f)
            vert_actor = np.repeat(np.arange(len(meshes)), counts_v)
            face_actor = np.repeat(np.arange(len(meshes)), counts_f)
            # The actors' tracks as arrays, grouped by the street they follow.
            tracks = [self.objects[i].track for i in self.actors]
            lines = {id(tr.line): tr.line for tr in tracks}
            params = {
                "line": np.array([list(lines).index(id(tr.line)) for tr in tracks], int),
                "lateral": np.array([tr.lateral_m for tr in tracks]),
                "s0": np.array([tr.s0_m for tr in tracks]),
                "speed": np.array([tr.speed_mps for tr in tracks]),
                "lag": np.array([tr.lag_m for tr in tracks]),
                "lo": np.array([tr.s_range[0] for tr in tracks]),
                "hi": np.array([tr.s_range[1] for tr in tracks]),
                "z": np.array([tr.z_m for tr in tracks]),
            }
            self._dyn = (merged, face_object, vert_actor, face_actor, list(lines.values()), params)
        return self._dyn

    def dynamic_mesh(
        self, t: float, centre: np.ndarray | None = None, radius_m: float | None = None
    ) -> tuple[Mesh, np.ndarray]:
        """The moving objects posed at time t.

        Args:
            t: time (s).
            centre, radius_m: keep only the faces of actors within this distance (x-y) of
                ``centre`` (the rest cannot be seen; fewer triangles build faster).

        Returns:
            (mesh in the world frame, (F,) int32 object index per face). Actors outside their
            track are parked far below the world, out of every ray's reach, and their faces
            dropped. Equivalent to posing each actor with ``Track.pose(t)``, vectorised over
            actors and vertices.
        """
        merged, face_object, vert_actor, face_actor, lines, p = self._dynamic_layout()
        n = len(p["s0"])
        direction = np.where(p["speed"] >= 0, 1.0, -1.0)
        s = p["s0"] + p["speed"] * t - direction * p["lag"]
        visible = (s >= p["lo"]) & (s <= p["hi"])
        xy = np.zeros((n, 2))
        heading = np.zeros(n)
        for k, line in enumerate(lines):  # one call per street
            sel = p["line"] == k
            xy[sel], heading[sel] = line.offset_at(s[sel], p["lateral"][sel])
        heading += np.where(direction < 0, np.pi, 0.0)
        c, sn = np.cos(heading)[vert_actor], np.sin(heading)[vert_actor]
        L = merged.vertices
        V = np.empty_like(L)
        V[:, 0] = c * L[:, 0] - sn * L[:, 1] + xy[vert_actor, 0]
        V[:, 1] = sn * L[:, 0] + c * L[:, 1] + xy[vert_actor, 1]
        V[:, 2] = L[:, 2] + np.where(visible, p["z"], HIDDEN_Z)[vert_actor]
        hidden = ~visible[vert_actor]
        V[hidden, :2] = L[hidden, :2]
        keep = visible
        if centre is not None and radius_m is not None:
            reach = np.hypot(*(xy - np.asarray(centre)[:2]).T)
            keep = keep & (reach <= radius_m + 30.0)  # + the size of the largest actor
        f = keep[face_actor]
        mesh = Mesh(V, merged.faces[f], merged.face_class[f], merged.face_reflectivity[f])
        return mesh, face_object[f]

    def things_summary(self) -> dict[str, int]:
        """Number of thing objects per fine class name."""
        out: dict[str, int] = {}
        for o in self.objects:
            if o.is_thing:
                name = FINE_CLASSES[o.fine].name
                out[name] = out.get(name, 0) + 1
        return out


# --- the builder ---------------------------------------------------------------------------------


class _Occupancy:
    """A 1 m raster of the ground already taken by footprints."""

    def __init__(self, lo: np.ndarray, hi: np.ndarray, cell_m: float = 1.0):
        self.lo = lo
        self.cell = cell_m
        self.shape = tuple(np.ceil((hi - lo) / cell_m).astype(int) + 1)
        self.grid = np.zeros(self.shape, bool)

    def _cells(self, centre, heading, length, width):
        r = 0.5 * np.hypot(length, width)
        i0 = np.floor((centre - r - self.lo) / self.cell).astype(int)
        i1 = np.ceil((centre + r - self.lo) / self.cell).astype(int)
        i0 = np.clip(i0, 0, np.array(self.shape) - 1)
        i1 = np.clip(i1, 0, np.array(self.shape) - 1)
        ii, jj = np.meshgrid(
            np.arange(i0[0], i1[0] + 1), np.arange(i0[1], i1[1] + 1), indexing="ij"
        )
        pts = self.lo + (np.stack([ii, jj], -1) + 0.5) * self.cell - centre
        c, s = np.cos(heading), np.sin(heading)
        u = pts[..., 0] * c + pts[..., 1] * s
        v = -pts[..., 0] * s + pts[..., 1] * c
        inside = (np.abs(u) <= length / 2) & (np.abs(v) <= width / 2)
        return ii[inside], jj[inside]

    def free(self, centre, heading, length, width) -> bool:
        ii, jj = self._cells(centre, heading, length, width)
        return not self.grid[ii, jj].any()

    def take(self, centre, heading, length, width) -> None:
        ii, jj = self._cells(centre, heading, length, width)
        self.grid[ii, jj] = True


def _smooth_noise(rng: np.random.Generator, n_waves: int, wavelength: tuple[float, float]):
    """A seeded sum of plane waves: f(xy) in about [-1, 1]."""
    k = 2 * np.pi / rng.uniform(*wavelength, n_waves)
    a = rng.uniform(0, 2 * np.pi, n_waves)
    d = np.stack([np.cos(a), np.sin(a)], 1) * k[:, None]
    phase = rng.uniform(0, 2 * np.pi, n_waves)
    amp = 1.0 / np.sqrt(n_waves)

    def f(xy: np.ndarray) -> np.ndarray:
        return amp * np.sin(xy @ d.T + phase).sum(axis=-1)

    return f


class _Builder:
    def __init__(self, style: Style, seed: int, n_frames: int, dt_s: float, view_m: float):
        self.style = style
        self.seed = seed
        self.rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x5EED]))
        self.n_frames = n_frames
        self.dt = dt_s
        self.view = view_m
        self.objects: list[WorldObject] = []

    # ---- helpers ----
    def u(self, lo_hi) -> float:
        return float(self.rng.uniform(*lo_hi))

    def add(self, obj: WorldObject) -> WorldObject:
        self.objects.append(obj)
        return obj

    def build_distance_field(self) -> None:
        """Distances to every street's centre line on the 2 m terrain grid.

        One bulk KD query per street; queries elsewhere interpolate bilinearly (exact for
        straight streets, ~1 cm on the arcs), far cheaper than thousands of small KD queries.
        """
        (x0, y0), (x1, y1) = self.bounds
        self.gx = np.arange(x0, x1 + 2.0, 2.0)
        self.gy = np.arange(y0, y1 + 2.0, 2.0)
        X, Y = np.meshgrid(self.gx, self.gy, indexing="ij")
        pts = np.stack([X.ravel(), Y.ravel()], 1)
        self.field = np.stack(
            [st.tree.query(pts, workers=-1)[0].reshape(X.shape) for st in self.streets]
        )
        self.street_hw = np.array([st.half_width_m for st in self.streets])
        self.street_sw = np.array([st.sidewalk_m for st in self.streets])

    def _distances(self, xy: np.ndarray) -> np.ndarray:
        """(n_streets, m) distances of points to each centre line (from the field)."""
        fx = (xy[:, 0] - self.gx[0]) / 2.0
        fy = (xy[:, 1] - self.gy[0]) / 2.0
        i = np.clip(np.floor(fx).astype(int), 0, len(self.gx) - 2)
        j = np.clip(np.floor(fy).astype(int), 0, len(self.gy) - 2)
        tx = np.clip(fx - i, 0.0, 1.0)
        ty = np.clip(fy - j, 0.0, 1.0)
        f = self.field
        return (
            f[:, i, j] * (1 - tx) * (1 - ty)
            + f[:, i + 1, j] * tx * (1 - ty)
            + f[:, i, j + 1] * (1 - tx) * ty
            + f[:, i + 1, j + 1] * tx * ty
        )

    def clearance(self, xy: np.ndarray) -> np.ndarray:
        """Distance beyond the sidewalk's outer edge of the nearest street (negative inside)."""
        xy = np.atleast_2d(xy)
        d = self._distances(xy) - (self.street_hw + self.street_sw)[:, None]
        return d.min(axis=0)

    def road_clearance(self, xy: np.ndarray, exclude: Street | None = None) -> np.ndarray:
        """Distance beyond the curb of the nearest street (negative on a road)."""
        xy = np.atleast_2d(xy)
        d = self._distances(xy) - self.street_hw[:, None]
        if exclude is not None:
            d[[k for k, st in enumerate(self.streets) if st is exclude]] = np.inf
        return d.min(axis=0) if len(d) else np.full(len(xy), np.inf)

    def near_ego(self, xy: np.ndarray) -> np.ndarray:
        """Distance of points to the ego trajectory."""
        return self.ego_tree.query(np.atleast_2d(xy))[0]

    def terrain_z(self, xy: np.ndarray) -> np.ndarray:
        """Height of the terrain surface (m) at points (m, 2), world frame."""
        xy = np.atleast_2d(xy)
        clr = self.clearance(xy)
        # Lawns next to sidewalks lie at road level, a curb's height below the sidewalk (so the
        # road plane, not a compromise with the raised sidewalks, is what RANSAC finds); further
        # out a gentle undulation, and hills rising behind the blocks (the far background that
        # real scans see).
        ramp = np.clip((clr - 10.0) / 15.0, 0.0, 1.0)
        z = 0.01 * self.noise_small(xy) + ramp * 0.12 * (1.0 + self.noise_small(xy))
        hill = self.style.terrain_rise * np.maximum(clr - 25.0, 0.0)
        z = z + hill * (0.6 + 0.4 * self.noise_large(xy))
        return np.minimum(z, 30.0)

    # ---- streets ----
    def make_streets(self) -> None:
        st, rng = self.style, self.rng
        traj_len = self.speed * self.dt * max(self.n_frames - 1, 1)
        self.margin = self.view + 20.0
        length = traj_len + 2 * self.margin
        main_line = Polyline(generate_centerline(rng, length, st.curve_prob))
        n_dir = max(1, int(rng.integers(st.lanes[0] // 2, st.lanes[1] // 2 + 1)))
        median = (
            float(rng.uniform(1.5, 3.0)) if (n_dir >= 2 and rng.random() < st.median_prob) else 0.0
        )
        curb_zone = 2.2 if st.parking_lane_prob > 0.5 else 2.0
        parking = (
            bool(rng.random() < st.parking_lane_prob),
            bool(rng.random() < st.parking_lane_prob),
        )
        main = Street(
            main_line,
            n_dir,
            st.lane_width_m,
            median,
            curb_zone,
            parking,
            self.u(st.sidewalk_m),
            self.u(st.curb_m),
            True,
        )
        main.build_tree()
        self.streets = [main]
        self.curb_ref = main.curb_m

        # Cross streets every block, straight, roughly perpendicular, cut where they would run
        # into another street.
        s = float(rng.uniform(20.0, st.block_m[0]))
        reach = self.view + 40.0
        while s < main_line.length - 20.0:
            xy, h = main_line.at(np.array([s]))
            ang = float(h[0]) + np.pi / 2 + np.radians(rng.uniform(-12, 12))
            u = np.arange(-reach, reach + 0.5, 1.0)
            sides = rng.random()
            if sides < 0.15:
                u = u[u >= 0]
            elif sides < 0.3:
                u = u[u <= 0]
            pts = xy[0] + u[:, None] * np.array([np.cos(ang), np.sin(ang)])
            cross = Street(
                Polyline(pts),
                1,
                3.2,
                0.0,
                2.0,
                (
                    bool(rng.random() < st.parking_lane_prob),
                    bool(rng.random() < st.parking_lane_prob),
                ),
                self.u(st.sidewalk_m),
                main.curb_m,
            )
            keep = self._cross_extent(cross, u)
            if keep is not None:
                cross.line = Polyline(pts[keep])
                cross.build_tree()
                self.streets.append(cross)
            s += float(rng.uniform(*st.block_m))

    def _cross_extent(self, cross: Street, u: np.ndarray) -> np.ndarray | None:
        pts = cross.line.points
        bad = np.zeros(len(u), bool)
        main = self.streets[0]
        # Near its own intersection the cross street is of course close to the main road; beyond
        # that zone it must not come back to it (a curving main road can swing back).
        near_main = main.half_width_m + main.sidewalk_m + cross.half_width_m + 4.0
        own = np.abs(u) <= near_main + 10.0
        bad |= ~own & (main.distance(pts) < near_main)
        for other in self.streets[1:]:
            bad |= (
                other.distance(pts)
                < other.half_width_m + other.sidewalk_m + cross.half_width_m + 6.0
            )
        # Keep the run of good samples through the intersection (u = 0).
        i0 = int(np.argmin(np.abs(u)))
        if bad[i0]:
            return None
        lo, hi = i0, i0
        while lo > 0 and not bad[lo - 1]:
            lo -= 1
        while hi < len(u) - 1 and not bad[hi + 1]:
            hi += 1
        if hi - lo < 60:
            return None
        return np.arange(lo, hi + 1)

    # ---- ground: road surfaces, markings, curbs, sidewalks, medians, terrain ----
    def _ribbon(self, st: Street, s, lat0, lat1, z0, z1, keep=None):
        p0, _ = st.line.offset_at(s, lat0)
        p1, _ = st.line.offset_at(s, lat1)
        L = np.column_stack([p0, np.broadcast_to(z0, len(s))])
        R = np.column_stack([p1, np.broadcast_to(z1, len(s))])
        if lat0 > lat1 or (lat0 == lat1 and z0 > z1):
            L, R = R, L
        V, F = strip(L, R)
        if keep is not None and len(F):
            q = keep[:-1] & keep[1:]
            F = F[np.concatenate([q, q])]
        return V, F

    def _outside_others(self, st: Street, s, lat, margin=0.0):
        p, _ = st.line.offset_at(s, lat)
        return self.road_clearance(p, exclude=st) > margin

    def make_ground(self) -> None:
        for st in self.streets:
            # 1 m samples, 0.25 m near other streets, where curbs and sidewalks are cut.
            s = np.arange(0.0, st.line.length + 1e-9, 1.0)
            near = (
                self.road_clearance(st.line.at(s)[0], exclude=st)
                < st.half_width_m + st.sidewalk_m + 4.0
            )
            fine_s = np.arange(0.0, st.line.length, 0.25)
            fine_s = fine_s[np.repeat(near, 4)[: len(fine_s)]] if near.any() else fine_s[:0]
            s = np.unique(np.concatenate([s, fine_s, [st.line.length]]))
            hw, sw, curb = st.half_width_m, st.sidewalk_m, st.curb_m
            road, marks, side, other = MeshBuilder(), MeshBuilder(), MeshBuilder(), MeshBuilder()
            road.add(self._ribbon(st, s, -hw, hw, 0.0, 0.0), FINE["road"], self._asphalt(len(s)))
            # Curb-side zones: marked parking lanes, or plain road where cars park at the curb.
            for k, sign in enumerate((-1.0, 1.0)):
                if st.parking_lane[k]:
                    keep = self._outside_others(st, s, sign * (hw - 1.0), 1.0)
                    lat0, lat1 = sign * (hw - st.curb_zone_m), sign * hw
                    road.add(
                        self._ribbon(st, s, lat0, lat1, 0.003, 0.003, keep), FINE["parking"], 0.14
                    )
                # Curb face and sidewalk, cut where another street's road crosses them.
                keep = self._outside_others(st, s, sign * hw) & self._outside_others(
                    st, s, sign * (hw + sw)
                )
                side.add(
                    self._ribbon(st, s, sign * hw, sign * hw, 0.0, curb, keep),
                    FINE["sidewalk"],
                    0.3,
                )
                side.add(
                    self._ribbon(st, s, sign * hw, sign * (hw + sw), curb, curb, keep),
                    FINE["sidewalk"],
                    float(self.rng.uniform(0.22, 0.32)),
                )
                # The sidewalk's outer edge, down to the lawn at road level.
                side.add(
                    self._ribbon(st, s, sign * (hw + sw), sign * (hw + sw), 0.0, curb, keep),
                    FINE["sidewalk"],
                    0.3,
                )
            # Lane markings: a centre line (or the median's edges), dashed lane separators and
            # edge lines next to the curb zones; none inside intersections.
            keep = self._outside_others(st, s, 0.0, 1.5)
            dash = (s % 9.0) < 3.0
            n, lw, m = st.lanes_per_direction, st.lane_width_m, st.median_m
            lines = [(0.0, keep)] if m == 0 else []
            for sign in (-1.0, 1.0):
                for k in range(1, n):
                    lines.append((sign * (m / 2 + k * lw), keep & dash))
                lines.append((sign * (m / 2 + n * lw), keep))
            for lat, kp in lines:
                marks.add(
                    self._ribbon(st, s, lat - 0.075, lat + 0.075, 0.005, 0.005, kp),
                    FINE["lane_marking"],
                    0.65,
                )
            # Raised traffic islands (other-flat), higher than the curbs so that no tilted plane
            # through road and island points can out-vote the road itself: the median of a wide
            # road, or short pedestrian refuges on the centre line of the main road (one ahead
            # of the ego), so every world has some.
            keep_m, half = None, m / 2
            if m > 0:
                keep_m = self._outside_others(st, s, 0.0, 3.0)
            elif st.main:
                half = 0.6
                starts = [float(self.ego.s_m[0]) + self.u((8.0, 35.0))]
                starts += list(self.rng.uniform(0.0, st.line.length, 2))
                keep_m = np.zeros(len(s), bool)
                for s0 in starts:
                    keep_m |= (s >= s0) & (s <= s0 + self.u((8.0, 15.0)))
                keep_m &= self._outside_others(st, s, 0.0, 3.0)
            if keep_m is not None and keep_m.any():
                top = curb + 0.1
                other.add(
                    self._ribbon(st, s, -half, half, top, top, keep_m), FINE["other_ground"], 0.25
                )
                for sign in (-1.0, 1.0):
                    other.add(
                        self._ribbon(st, s, sign * half, sign * half, 0.0, top, keep_m),
                        FINE["other_ground"],
                        0.3,
                    )
            for kind, b in (
                ("road", road),
                ("lane_marking", marks),
                ("sidewalk", side),
                ("median", other),
            ):
                mesh = b.build()
                if mesh.n_faces:
                    self.add(
                        WorldObject(
                            kind, FINE[{"median": "other_ground"}.get(kind, kind)], mesh, np.eye(4)
                        )
                    )

        # Terrain: a 2 m height field sunk below road surfaces and sidewalks.
        (x0, y0), (x1, y1) = self.bounds
        xs = np.arange(x0, x1 + 2.0, 2.0)
        ys = np.arange(y0, y1 + 2.0, 2.0)
        X, Y = np.meshgrid(xs, ys, indexing="ij")
        xy = np.stack([X.ravel(), Y.ravel()], 1)
        Z = self.terrain_z(xy)
        on_road = self.road_clearance(xy) < 0.0
        under_walk = self.clearance(xy) < 0.0
        # Just below the road and sidewalk surfaces (the lawns lie at road level, so nothing
        # needs to be sunk deeper; gaps where sidewalks are cut show terrain at road level).
        Z = np.where(under_walk, -0.02, Z)
        Z = np.where(on_road, -0.05, Z)
        V, F = grid(xs, ys, Z.reshape(X.shape))
        b = MeshBuilder()
        b.add((V, F), FINE["terrain"], 0.0)
        mesh = b.build()
        centres = V[F].mean(axis=1)[:, :2]
        mesh.face_reflectivity = (0.3 + 0.1 * self.noise_small(centres)).astype(np.float32)
        if self.style.paved_m > 0:
            # City ground next to the sidewalks is paved (forecourts, plazas), not grass.
            paved = self.clearance(centres) < self.style.paved_m
            mesh.face_class = np.where(paved, FINE["sidewalk"], FINE["terrain"]).astype(np.uint8)
            mesh.face_reflectivity = np.where(paved, 0.25, mesh.face_reflectivity).astype(
                np.float32
            )
        self.add(WorldObject("terrain", FINE["terrain"], mesh, np.eye(4)))

    def _asphalt(self, n: int) -> np.ndarray:
        # Per-quad reflectivity variation of the asphalt (patches, wear).
        r = self.rng.uniform(0.09, 0.15, n - 1)
        return np.concatenate([r, r]).astype(np.float32)

    # ---- static placement ----
    def place(
        self,
        kind,
        mesh_size,
        xy,
        heading,
        z=None,
        motion="",
        margin=0.3,
        need_clear=None,
        occupy=True,
    ):
        """Place a static object if its footprint is free; returns it or None."""
        mesh, _ = mesh_size
        lo, hi = mesh.bounds()
        if kind == "tree" and hi[2] > 2.0:
            # A tree claims the ground around its trunk only: its crown may overhang a
            # sidewalk, a fence or a facade (as street trees do).
            lo, hi = np.array([-0.5, -0.5, 0.0]), np.array([0.5, 0.5, 0.0])
        length, width = hi[0] - lo[0] + 2 * margin, hi[1] - lo[1] + 2 * margin
        c_local = 0.5 * (lo[:2] + hi[:2])
        R2 = np.array([[np.cos(heading), -np.sin(heading)], [np.sin(heading), np.cos(heading)]])
        centre = np.asarray(xy) + R2 @ c_local
        if not self.occ.free(centre, heading, length, width):
            return None
        if need_clear is not None:
            # The footprint itself (without the spacing margin) must clear the sidewalks.
            half = [length / 2 - margin, width / 2 - margin]
            corners = (
                centre + (np.array([[-1, -1], [1, -1], [1, 1], [-1, 1], [0, 0]]) * half) @ R2.T
            )
            if (self.clearance(corners) < need_clear).any():
                return None
        if z is None:
            z = float(self.terrain_z(np.asarray(xy)[None])[0])
        if occupy:
            self.occ.take(centre, heading, length, width)
        fine = int(np.bincount(mesh.face_class).argmax())
        if kind == "tree":
            fine = FINE["vegetation"]
        return self.add(WorldObject(kind, fine, mesh, pose_2d(xy, heading, z), motion=motion))

    def make_buildings(self) -> None:
        st_, rng = self.style, self.rng
        for st in self.streets:
            for side in (-1.0, 1.0):
                s = float(rng.uniform(0, 10))
                while s < st.line.length:
                    width = self.u(st_.building_width_m)
                    s_mid = s + width / 2
                    xy_c, h = st.line.offset_at(np.array([s_mid]), 0.0)
                    if self.near_ego(xy_c)[0] > self.view + 10:
                        s += width + self.u(st_.building_gap_m)
                        continue
                    front = st.half_width_m + st.sidewalk_m + self.u(st_.setback_m)
                    heading = float(h[0]) + side * np.pi / 2
                    for row in range(st_.building_rows):
                        depth = self.u(st_.building_depth_m)
                        storeys = int(rng.integers(st_.storeys[0], st_.storeys[1] + 1))
                        if row > 0:
                            storeys += int(rng.integers(0, 3))
                        gable = bool(rng.random() < st_.gable_prob)
                        xy, _ = st.line.offset_at(np.array([s_mid]), side * front)
                        obj = self.place(
                            "building",
                            assets.building(rng, width, depth, storeys, gable),
                            xy[0],
                            heading,
                            z=float(self.terrain_z(xy)[0]) - 0.05,
                            margin=0.5,
                            need_clear=-0.05,
                        )
                        if obj is not None and row == 0:
                            self._yard(st, side, s_mid, width, front, heading)
                        front += (
                            depth + self.u((6.0, 14.0)) if st_.verge else depth + self.u((0.0, 4.0))
                        )
                    s += width + self.u(st_.building_gap_m)

    def _yard(
        self, st: Street, side: float, s_mid: float, width: float, front: float, heading: float
    ):
        rng, sty = self.rng, self.style
        lot_front = st.half_width_m + st.sidewalk_m + 0.6
        if front - lot_front > 2.0 and rng.random() < sty.front_fence_prob:
            L = width + self.u((0.0, 4.0))
            xy, h = st.line.offset_at(np.array([s_mid]), side * lot_front)
            m = assets.hedge(L, rng) if rng.random() < 0.7 else assets.fence(L, rng)
            self.place("fence", m, xy[0], float(h[0]), need_clear=0.0, margin=0.05)
        for _ in range(int(rng.poisson(sty.yard_trees))):
            lat = self.u((lot_front + 1.5, max(lot_front + 1.6, front - 1.0)))
            ds = self.u((-width / 2 - 2, width / 2 + 2))
            xy, _ = st.line.offset_at(np.array([s_mid + ds]), side * lat)
            m = assets.tree(rng, self.u((0.6, 1.0))) if rng.random() < 0.6 else assets.bush(rng)
            self.place("tree", m, xy[0], self.u((0, 2 * np.pi)), need_clear=0.3, margin=0.1)

    def make_furniture(self) -> None:
        rng, sty = self.rng, self.style
        for st in self.streets:
            for side in (-1.0, 1.0):
                hw, sw = st.half_width_m, st.sidewalk_m
                length = st.line.length
                kinds = [
                    ("pole", sty.poles),
                    ("sign", sty.signs),
                    ("street_tree", sty.street_trees),
                    ("bush", sty.sidewalk_bushes),
                ]
                for kind, per100 in kinds:
                    n = int(rng.poisson(per100 * length / 100.0))
                    for s in np.sort(rng.uniform(0, length, n)):
                        xy_c, h = st.line.offset_at(np.array([s]), 0.0)
                        if self.near_ego(xy_c)[0] > self.view:
                            continue
                        if kind == "street_tree":
                            if sty.verge:  # suburban: trees in the verge behind the sidewalk
                                lat, z = hw + sw + 1.2, None
                            else:
                                lat, z = hw + 0.9, st.curb_m
                            m = assets.tree(rng, self.u((0.7, 1.0)), min_trunk_m=2.6)
                            hd = self.u((0, 2 * np.pi))
                        elif kind == "bush":
                            if sty.verge:  # suburban: in the verge
                                lat, z = hw + sw + self.u((0.8, 2.0)), None
                                m = assets.bush(rng, max_radius_m=1.2)
                            else:  # urban: planted in pits near the curb
                                lat, z = hw + 0.7, st.curb_m
                                m = assets.bush(rng, max_radius_m=0.6)
                            hd = self.u((0, 2 * np.pi))
                        elif kind == "pole":
                            # The light's arm (local +y) reaches over the road.
                            lat, z = hw + 0.35, st.curb_m
                            m = assets.street_light(rng)
                            hd = float(h[0]) + (np.pi if side > 0 else 0.0)
                        else:
                            # The plate (local +x) faces the traffic coming towards it.
                            lat, z = hw + 0.35, st.curb_m
                            m = assets.sign(rng)
                            hd = float(h[0]) + (np.pi if side < 0 else 0.0)
                        xy, _ = st.line.offset_at(np.array([s]), side * lat)
                        if self.road_clearance(xy, exclude=st)[0] < 1.0:
                            continue
                        name = {"street_tree": "tree", "bush": "tree"}.get(kind, kind)
                        self.place(name, m, xy[0], hd, z=z, margin=0.1)

    def make_forest(self) -> None:
        rng, sty = self.rng, self.style
        (x0, y0), (x1, y1) = self.bounds
        area_ha = (x1 - x0) * (y1 - y0) / 1e4
        n = int(rng.poisson(sty.forest_density * area_ha))
        pts = np.column_stack([rng.uniform(x0, x1, n), rng.uniform(y0, y1, n)])
        clr = self.clearance(pts)
        ok = (clr > 3.0) & (self.near_ego(pts) < self.view + 20)
        for p in pts[ok]:
            m = assets.tree(rng, self.u((0.8, 1.4))) if rng.random() < 0.8 else assets.bush(rng)
            self.place("tree", m, p, self.u((0, 2 * np.pi)), margin=0.0)

    # ---- vehicles, people, construction zones ----
    def _curb_slots(self, st: Street, side: float, s_lo: float, s_hi: float, per100: float):
        """Arc lengths of parked vehicles along one curb zone (skipping intersections)."""
        out, s = [], s_lo + self.u((0, 8))
        while s < s_hi:
            s += self.u((5.5, 5.5 + 2 * 100.0 / max(per100, 1e-3)))
            out.append(s)
        return [x for x in out if x < s_hi]

    def make_parked(self) -> None:
        rng, sty = self.rng, self.style
        for st in self.streets:
            for side in (-1.0, 1.0):
                lat = side * (st.half_width_m - st.curb_zone_m / 2)
                for s in self._curb_slots(st, side, 0.0, st.line.length, sty.parked_cars):
                    xy, h = st.line.offset_at(np.array([s]), lat)
                    if (
                        self.near_ego(xy)[0] > self.view
                        or self.road_clearance(xy, exclude=st)[0] < 6.0
                    ):
                        continue
                    if any(
                        r[0] is st and r[1] == side and r[2] <= s <= r[3] for r in self.reserved
                    ):
                        continue
                    r = rng.random()
                    if self.near_ego(xy)[0] < 20.0:
                        r = 0.0  # cars only beside the ego path: a truck would hide half a sweep
                    if r < 0.86:
                        m, kind = assets.car(rng), "car"
                    elif r < 0.93:
                        m, kind = assets.truck(rng), "truck"
                    elif r < 0.97:
                        m, kind = assets.motorcycle(rng), "motorcycle"
                    else:
                        m, kind = assets.trailer(rng, self.u((4.0, 7.0))), "trailer"
                    heading = float(h[0]) + (0.0 if side < 0 else np.pi) + rng.normal(0, 0.03)
                    self.place(kind, m, xy[0], heading, z=0.0, motion="Parked", margin=0.4)
                # Bicycles and standing people on the sidewalk.
                n_bike = int(rng.poisson(0.6 * st.line.length / 100))
                for s in rng.uniform(0, st.line.length, n_bike):
                    xy, h = st.line.offset_at(np.array([s]), side * (st.half_width_m + 0.35))
                    if (
                        self.near_ego(xy)[0] < self.view
                        and self.road_clearance(xy, exclude=st)[0] > 2
                    ):
                        self.place(
                            "bicycle",
                            assets.bicycle(rng),
                            xy[0],
                            float(h[0]),
                            z=st.curb_m,
                            motion="Parked",
                            margin=0.1,
                        )
                n_ped = int(rng.poisson(0.3 * sty.pedestrians * st.line.length / 100))
                for s in rng.uniform(0, st.line.length, n_ped):
                    lat = side * (st.half_width_m + st.sidewalk_m * self.u((0.55, 0.85)))
                    xy, _ = st.line.offset_at(np.array([s]), lat)
                    if (
                        self.near_ego(xy)[0] < self.view
                        and self.road_clearance(xy, exclude=st)[0] > 1
                    ):
                        self.place(
                            "pedestrian",
                            assets.pedestrian(rng),
                            xy[0],
                            self.u((0, 2 * np.pi)),
                            z=st.curb_m,
                            motion="Stopped",
                            margin=0.05,
                        )

    def make_construction(self, s_center: float | None, street: Street, side: float) -> bool:
        """A construction site behind the sidewalk, and its closed curb zone.

        The lot holds an excavator and a trailer, barriers line its front; jersey barriers and
        cones close the curb zone before it.

        Tries a few positions along the street (a lot must not reach into another street);
        returns False when none fits.
        """
        rng, st = self.rng, street
        hw, sw = st.half_width_m, st.sidewalk_m
        for attempt in range(10):
            L, D = self.u((22.0, 32.0)), self.u((10.0, 14.0))
            if s_center is None:
                s_mid = self.u((L, max(L + 1.0, st.line.length - L)))
            else:
                s_mid = s_center + (attempt // 2) * 12.0 * (1 if attempt % 2 == 0 else -1)
            if not L / 2 + 5 < s_mid < st.line.length - L / 2 - 5:
                continue
            lat_lot = side * (hw + sw + 1.0 + D / 2)
            c, h = st.line.offset_at(np.array([s_mid]), lat_lot)
            c, heading = c[0], float(h[0])
            R2 = np.array([[np.cos(heading), -np.sin(heading)], [np.sin(heading), np.cos(heading)]])
            corners = c + (np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * [L / 2, D / 2]) @ R2.T
            if (self.clearance(corners) < 0.5).any() or not self.occ.free(c, heading, L, D):
                continue
            if (
                self.road_clearance(
                    st.line.offset_at(np.array([s_mid - L / 2, s_mid + L / 2]), side * hw)[0],
                    exclude=st,
                ).min()
                < 3.0
            ):
                continue
            # Machines inside the lot (placed before the lot is taken as a whole).
            xy, _ = st.line.offset_at(np.array([s_mid - L * 0.2]), lat_lot)
            self.place(
                "construction_vehicle",
                assets.construction_vehicle(rng),
                xy[0],
                heading + self.u((-0.6, 0.6)),
                margin=0.2,
                motion="Parked",
            )
            xy, _ = st.line.offset_at(np.array([s_mid + L * 0.25]), lat_lot)
            self.place(
                "trailer",
                assets.trailer(rng, self.u((3.5, 5.0))),
                xy[0],
                heading + self.u((-0.2, 0.2)),
                margin=0.2,
                motion="Parked",
            )
            self.occ.take(c, heading, L, D)
            # Barriers along the lot's front, with a gate.
            gate = self.u((-L / 4, L / 4))
            for s in np.arange(s_mid - L / 2 + 1.2, s_mid + L / 2 - 1.0, 2.5):
                if abs(s - (s_mid + gate)) < 2.5:
                    continue
                xy, h2 = st.line.offset_at(np.array([s]), side * (hw + sw + 0.5))
                self.place(
                    "barrier", assets.barrier(rng), xy[0], float(h2[0]), margin=0.02, occupy=False
                )
            # The curb zone in front is closed: jersey barriers, cones at its ends.
            self.reserved.append((st, side, s_mid - L / 2 - 6.0, s_mid + L / 2 + 6.0))
            for s in np.arange(s_mid - L / 4, s_mid + L / 4, 2.6):
                xy, h2 = st.line.offset_at(np.array([s]), side * (hw - st.curb_zone_m + 0.6))
                self.place("barrier", assets.barrier(rng), xy[0], float(h2[0]), z=0.0, margin=0.02)
            for s in np.concatenate(
                [s_mid - L / 4 - np.array([1.5, 3.5, 5.5]), s_mid + L / 4 + np.array([1.0, 3.0])]
            ):
                frac = (s_mid - L / 4 - s) / 6.0 if s < s_mid else 0.0
                lat = side * (hw - st.curb_zone_m + 0.6 + 1.2 * min(max(frac, 0.0), 1.0))
                xy, _ = st.line.offset_at(np.array([s]), lat)
                self.place(
                    "traffic_cone",
                    assets.traffic_cone(rng),
                    xy[0],
                    self.u((0, np.pi)),
                    z=0.0,
                    margin=0.02,
                )
            return True
        return False

    def make_moving(self) -> None:
        rng, sty = self.rng, self.style
        main = self.streets[0]
        t_mid = 0.5 * self.dt * max(self.n_frames - 1, 0)
        s_ego_mid = float(np.interp(t_mid, self.ego.times_s, self.ego.s_m))
        for st in self.streets:
            n = st.lanes_per_direction
            for forward in (True, False):
                for k in range(n):
                    lat = st.lane_lateral(k, forward)
                    if not st.main:
                        # Cross traffic leaves the intersection; the other lane queues, stopped.
                        self._cross_queue(st, forward, lat)
                        continue
                    if forward and k == self.ego_lane:
                        self._ego_lane_traffic(st)
                        continue
                    count = int(rng.poisson(sty.moving_vehicles * st.line.length / 100.0))
                    if not forward and k == 0:
                        # Showcase: a bus, a truck with its trailer and a motorcyclist pass the
                        # ego mid-sequence in the first oncoming lane (all at one speed, so no
                        # vehicle of the lane runs into another).
                        v = -10.0
                        s_show = s_ego_mid + self.u((35.0, 60.0)) - v * t_mid
                        self._lane_vehicle("bus", assets.bus(rng), st, lat, s_show, v)
                        self._semi(st, lat, s_show + 28.0, v)
                        moto = assets.motorcycle(rng, True)
                        self._lane_vehicle("motorcyclist", moto, st, lat, s_show + 56.0, v)
                        taken = (s_show - 15.0, s_show + 75.0)
                        self._lane_vehicles(st, lat, v, 0.0, st.line.length, count, taken)
                    elif forward:
                        # The ego's other lanes: cars only, none alongside the ego at the start
                        # (a truck beside the sensor would hide half of every sweep).
                        speed = self.u((7.0, 13.0))
                        s0 = float(self.ego.s_m[0])
                        self._lane_vehicles(
                            st,
                            lat,
                            speed,
                            0.0,
                            st.line.length,
                            count,
                            (s0 - 25.0, s0 + 25.0),
                            cars_only=True,
                        )
                    else:
                        speed = -self.u((7.0, 13.0))
                        self._lane_vehicles(st, lat, speed, 0.0, st.line.length, count)
            # Cyclists: on the outer edge of the oncoming lanes, and on cross streets.
            n_cyc = int(rng.poisson(sty.cyclists * st.line.length / 100.0))
            for _ in range(n_cyc):
                forward = (not st.main) and bool(rng.random() < 0.5)
                edge = (-1 if forward else 1) * (st.lane_width_m / 2 - 0.4)
                lat = st.lane_lateral(n - 1, forward) + edge
                speed = self.u((3.5, 6.5)) * (1 if forward else -1)
                s0 = self.u((0, st.line.length))
                self._track_actor("cyclist", assets.cyclist(rng), st, lat, s0, speed, 0.0)
            # Walking pedestrians on both sidewalks.
            n_ped = int(rng.poisson(sty.pedestrians * st.line.length / 100.0))
            for _ in range(n_ped):
                side = rng.choice([-1.0, 1.0])
                lat = side * (st.half_width_m + st.sidewalk_m * self.u((0.55, 0.85)))
                speed = self.u((0.9, 1.6)) * rng.choice([-1.0, 1.0])
                s0 = self.u((0, st.line.length))
                self._track_actor(
                    "pedestrian", assets.pedestrian(rng), st, lat, s0, speed, st.curb_m
                )
        # A cyclist near the ego in every sequence (oncoming edge of the main road).
        lat = main.lane_lateral(main.lanes_per_direction - 1, False) + main.lane_width_m / 2 - 0.4
        s0 = s_ego_mid + self.u((10.0, 30.0)) + 5.0 * t_mid
        self._track_actor("cyclist", assets.cyclist(rng), main, lat, s0, -5.0, 0.0)

    def _ego_lane_traffic(self, st: Street) -> None:
        # A leader ahead of the ego (and a follower behind), both at the ego's mean speed, so the
        # gaps stay open whatever the ego's speed wobble.
        lat = st.lane_lateral(self.ego_lane, True)
        s0 = float(self.ego.s_m[0])
        v = self.speed
        self._lane_vehicle("car", assets.car(self.rng), st, lat, s0 + self.u((14.0, 30.0)), v)
        if self.rng.random() < 0.7:
            self._lane_vehicle("car", assets.car(self.rng), st, lat, s0 - self.u((14.0, 30.0)), v)

    def _lane_vehicles(
        self, st, lat, speed, s_lo, s_hi, count, taken=None, cars_only=False
    ) -> None:
        rng, sty = self.rng, self.style
        pos = np.sort(rng.uniform(s_lo, s_hi, count))
        last = -np.inf
        for s in pos:
            if s - last < 14.0 or (taken is not None and taken[0] <= s <= taken[1]):
                continue
            r = rng.random()
            if cars_only:
                r = 1.0
            if r < sty.heavy_share * 0.4:
                self._lane_vehicle("bus", assets.bus(rng), st, lat, s, speed)
            elif r < sty.heavy_share * 0.7:
                self._lane_vehicle("truck", assets.truck(rng), st, lat, s, speed)
            elif r < sty.heavy_share:
                self._semi(st, lat, s, speed)
            elif r < sty.heavy_share + 0.05:
                self._lane_vehicle("motorcyclist", assets.motorcycle(rng, True), st, lat, s, speed)
            else:
                self._lane_vehicle("car", assets.car(rng), st, lat, s, speed)
            last = s + 20.0

    def _lane_vehicle(self, kind, mesh_size, st, lat, s0, speed, lag=0.0):
        return self._track_actor(kind, mesh_size, st, lat, s0, speed, 0.0, lag)

    def _semi(self, st, lat, s0, speed) -> None:
        tractor = assets.semi_tractor(self.rng)
        tr = assets.trailer(self.rng)
        lag = tractor[1][0] / 2 + 0.8 + tr[1][0] / 2
        self._lane_vehicle("truck", tractor, st, lat, s0, speed)
        self._lane_vehicle("trailer", tr, st, lat, s0, speed, lag)

    def _track_actor(self, kind, mesh_size, st, lat, s0, speed, z, lag=0.0):
        mesh, _ = mesh_size
        track = Track(st.line, float(lat), float(s0), float(speed), (0.0, st.line.length), z, lag)
        fine = int(np.bincount(mesh.face_class).argmax())
        return self.add(WorldObject(kind, fine, mesh, None, track, True, "Moving"))

    def _cross_queue(self, st: Street, forward: bool, lat: float) -> None:
        rng = self.rng
        main = self.streets[0]
        # Where the cross street meets the main road (the sample closest to it).
        d = main.distance(st.line.points)
        s_int = float(st.line.s[int(np.argmin(d))])
        stop = main.half_width_m + 3.0
        if forward:
            # Leaving the intersection, along the line.
            for k in range(int(rng.integers(0, 3))):
                s0 = s_int + stop + 8.0 + 25.0 * k + self.u((0, 10))
                self._track_actor("car", assets.car(rng), st, lat, s0, self.u((6.0, 11.0)), 0.0)
            for k in range(int(rng.integers(0, 3))):
                s = s_int - stop - 3.0 - 7.0 * k
                if s > 3:
                    xy, h = st.line.offset_at(np.array([s]), lat)
                    self.place(
                        "car",
                        assets.car(rng),
                        xy[0],
                        float(h[0]),
                        z=0.0,
                        motion="Stopped",
                        margin=0.3,
                    )
        else:
            for k in range(int(rng.integers(0, 3))):
                s0 = s_int - stop - 8.0 - 25.0 * k - self.u((0, 10))
                self._track_actor("car", assets.car(rng), st, lat, s0, -self.u((6.0, 11.0)), 0.0)
            for k in range(int(rng.integers(0, 3))):
                s = s_int + stop + 3.0 + 7.0 * k
                if s < st.line.length - 3:
                    xy, h = st.line.offset_at(np.array([s]), lat)
                    self.place(
                        "car",
                        assets.car(rng),
                        xy[0],
                        float(h[0]) + np.pi,
                        z=0.0,
                        motion="Stopped",
                        margin=0.3,
                    )

    # ---- everything ----
    def build(self) -> World:
        rng, sty = self.rng, self.style
        self.speed = self.u(sty.speed_mps)
        self.noise_small = _smooth_noise(rng, 6, (8.0, 30.0))
        self.noise_large = _smooth_noise(rng, 5, (80.0, 250.0))
        self.make_streets()
        main = self.streets[0]
        # The ego drives in a random forward lane; next to a raised median it keeps to the outer
        # lane (an island right beside the sensor would fill a third of its ground returns).
        self.ego_lane = int(rng.integers(0, main.lanes_per_direction))
        if main.median_m > 0:
            self.ego_lane = main.lanes_per_direction - 1
        self.ego = ego_trajectory(
            main.line,
            self.margin,
            main.lane_lateral(self.ego_lane, True),
            self.n_frames,
            self.dt,
            self.speed,
            rng,
            sty.body,
            # Its own stream: the world's other draws stay as they were without it.
            np.random.default_rng(np.random.SeedSequence([int(self.seed), 0xB0D7])),
        )
        ego_xy = self.ego.T_world_ego[:, :2, 3]
        dense = Polyline(ego_xy).resampled(1.0) if len(ego_xy) > 1 else ego_xy
        self.ego_tree = cKDTree(dense)
        lo = ego_xy.min(axis=0) - self.view - 30.0
        hi = ego_xy.max(axis=0) + self.view + 30.0
        self.bounds = ((float(lo[0]), float(lo[1])), (float(hi[0]), float(hi[1])))
        self.occ = _Occupancy(lo, hi)
        self.reserved = []
        self.build_distance_field()

        self.make_ground()
        # Construction zones first (they claim their curb stretch), one within the ego's view.
        n_zones = int(rng.integers(sty.construction_zones[0], sty.construction_zones[1] + 1))
        s_view = float(self.ego.s_m[-1]) + self.u((15.0, 35.0))
        for z in range(n_zones):
            if z == 0:
                side = rng.choice([-1.0, 1.0])
                if not self.make_construction(s_view, main, side):
                    self.make_construction(s_view, main, -side)
            else:
                long = [st for st in self.streets if st.line.length > 100.0]
                st = long[int(rng.integers(0, len(long)))]
                self.make_construction(None, st, rng.choice([-1.0, 1.0]))
        # Buildings before the furniture and parked objects, so the frontages stay closed.
        self.make_buildings()
        self.make_furniture()
        self.make_moving()
        self.make_parked()
        self.make_forest()
        return self.finish()

    def finish(self) -> World:
        # Things get the ids 1..n (nuScenes panoptic instance < 1000); beyond the cap, the last
        # placed (far) things are dropped.
        things = [o for o in self.objects if o.is_thing]
        if len(things) > MAX_THINGS:
            drop = {id(o) for o in things[MAX_THINGS:]}
            self.objects = [o for o in self.objects if id(o) not in drop]
        # Order: ground and statics keep their order; ids: things first.
        next_id = 1
        for o in self.objects:
            if o.is_thing:
                o.instance = next_id
                next_id += 1
        for o in self.objects:
            if not o.is_thing:
                o.instance = next_id
                next_id += 1
        static_meshes, face_obj, actors = [], [], []
        for i, o in enumerate(self.objects):
            if o.track is not None:
                actors.append(i)
                continue
            m = o.mesh.transformed(o.pose) if o.pose is not None else o.mesh
            static_meshes.append(m)
            face_obj.append(np.full(m.n_faces, i, np.int32))
        static = concat_meshes(static_meshes)
        return World(
            self.style,
            self.seed,
            self.streets,
            self.objects,
            static,
            np.concatenate(face_obj),
            actors,
            self.ego,
            self.bounds,
        )


def build_world(
    style: Style, seed: int, n_frames: int, dt_s: float, view_m: float = 120.0
) -> World:
    """Draw one world and its ego trajectory.

    Args:
        style: the scene statistics.
        seed: the world's seed (one per sequence); the same seed gives the same world.
        n_frames: frames of the ego trajectory.
        dt_s: time between frames (s).
        view_m: how far the sensors see; the world extends this far around the trajectory.

    Returns:
        The World.
    """
    return _Builder(style, seed, n_frames, dt_s, view_m).build()
