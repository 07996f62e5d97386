"""Sensor parameters estimated from unlabeled scans.

- Mounting height and tilt: RANSAC on the road plane, using points below the sensor and plane
  normals within a set angle of +Z (AdaptLPS pose correction, paper section III-A.1).
- Beam elevations: per-ring medians from ring-indexed points (nuScenes), or rings recovered by
  scan unfolding of SemanticKITTI's point order (SPEC-datasets.md 1.3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from adaptlps.shared.geometry import make_pose, rotation_aligning, row_norms


@dataclass(frozen=True)
class RoadPlane:
    """A plane n . p + d = 0 in the sensor frame with n pointing up (n_z > 0).

    Attributes:
        normal: (3,) unit normal.
        offset: d; the sensor (origin) lies ``offset`` metres above the plane.
        inlier_ratio: share of the candidate (below-sensor) points within the threshold.
        n_inliers: number of inliers.
        ok: False when no plausible plane was found.
    """

    normal: np.ndarray
    offset: float
    inlier_ratio: float
    n_inliers: int
    ok: bool = True

    @property
    def height_m(self) -> float:
        """Height of the sensor's origin above the plane."""
        return float(self.offset)

    @property
    def tilt_deg(self) -> float:
        """Angle between the plane normal and the sensor's +Z."""
        return float(np.degrees(np.arccos(np.clip(self.normal[2], -1.0, 1.0))))

    @property
    def roll_pitch_deg(self) -> tuple[float, float]:
        """(roll, pitch) of the sensor relative to the road, in the convention of SensorModel.

        A sensor mounted as ``R = Ry(pitch) Rx(roll)`` (``SensorModel.T_level_sensor``) sees the
        road normal ``R^T e_z = (-sin p, sin r cos p, cos r cos p)``.
        """
        n = self.normal
        pitch = math.degrees(math.asin(float(np.clip(-n[0], -1.0, 1.0))))
        roll = math.degrees(math.atan2(n[1], n[2]))
        return roll, pitch

    def correction(self, target_height_m: float = 1.75) -> np.ndarray:
        """The pose correction of AdaptLPS: level the sensor, ``target_height_m`` above the road.

        Returns:
            (4, 4) ``T_corrected_sensor``: maps sensor-frame points into the corrected sensor
            frame, which is level (the road normal is +Z) and in which the road plane lies at
            z = -``target_height_m``. The corrected sensor sits at its origin.
        """
        R = rotation_aligning(self.normal, np.array([0.0, 0.0, 1.0]))
        # After the rotation the road is the plane z = -offset; shift it to z = -target.
        return make_pose(R, np.array([0.0, 0.0, self.offset - target_height_m]))


def road_candidates(points: np.ndarray, below_m: float, max_radius_m: float) -> np.ndarray:
    """The road-plane candidates of a scan, (M, 3) float64, in their order.

    They are the finite points at least ``below_m`` below the sensor and within ``max_radius_m``
    of it horizontally (one compiled pass over the scan, which also writes them out).
    """
    pts = np.asarray(points)
    if pts.dtype not in (np.float32, np.float64):
        pts = pts.astype(np.float64)
    return _candidates(pts, float(below_m), float(max_radius_m))


@numba.njit(cache=True, nogil=True)
def _candidates(pts, below_m, max_radius_m):
    out = np.empty((pts.shape[0], 3), np.float64)
    k = 0
    for i in range(pts.shape[0]):
        x, y, z = float(pts[i, 0]), float(pts[i, 1]), float(pts[i, 2])
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
            continue
        if z < -below_m and math.hypot(x, y) < max_radius_m:
            out[k, 0], out[k, 1], out[k, 2] = x, y, z
            k += 1
    return out[:k].copy()


@numba.njit(cache=True, nogil=True)
def _score_planes(cand, normals, offsets, threshold):
    # Per hypothesis: candidates within the threshold of the plane, and those below it.
    k = normals.shape[0]
    within = np.zeros(k, np.int64)
    under = np.zeros(k, np.int64)
    for h in range(k):
        a, b, c, d = normals[h, 0], normals[h, 1], normals[h, 2], offsets[h]
        n_in = 0
        n_under = 0
        for i in range(cand.shape[0]):
            signed = cand[i, 0] * a + cand[i, 1] * b + cand[i, 2] * c + d
            n_in += abs(signed) < threshold
            n_under += signed < -threshold
        within[h] = n_in
        under[h] = n_under
    return within, under


def fit_road_plane(
    points: np.ndarray,
    max_normal_angle_deg: float = 10.0,
    distance_threshold_m: float = 0.1,
    iterations: int = 200,
    max_points: int = 20000,
    below_m: float = 0.3,
    max_radius_m: float = 40.0,
    min_inliers: int = 50,
    seed: int = 0,
    below_weight: float = 1.0,
    candidates: np.ndarray | None = None,
) -> RoadPlane:
    """RANSAC road plane.

    Candidates are points below the sensor (z < -``below_m``) within ``max_radius_m``; every
    hypothesis is a plane through three of them whose normal lies within
    ``max_normal_angle_deg`` of +Z. All hypotheses are scored at once (vectorised), the best is
    refined by least squares (SVD) on its inliers.

    A hypothesis scores its inliers less ``below_weight`` times the candidates lying more than
    ``distance_threshold_m`` below it. The road is the lowest extensive surface: next to nothing
    lies below it, while a level slice through car roofs, bonnets, walls and hedges, or a
    sidewalk, has the road beneath it. Counting inliers alone, that slice often wins: on the
    real PandaSet fixture (seq 002) the parked cars' roofs 0.3-0.7 m below the lidar beat the
    road in 20-25 % of the seeds, and on synthetic scans with an ego body (which hides the
    near road behind the car) a sidewalk beat it in 3 of 6 scans of a sequence.

    Args:
        points: (N, 3) float32/64 sensor-frame points.
        max_normal_angle_deg: largest allowed angle between the normal and +Z.
        distance_threshold_m: inlier distance.
        iterations: number of hypotheses.
        max_points: candidates are subsampled to this many (seeded) for speed.
        below_m: only points at least this far below the sensor are candidates.
        max_radius_m: only points within this horizontal radius are candidates.
        min_inliers: fewer inliers means no plausible plane (``ok`` False).
        seed: RNG seed (the result is deterministic for a given seed).
        below_weight: weight of the candidates below a hypothesis in its score (0: inliers
            only).
        candidates: ``road_candidates(points, below_m, max_radius_m)`` when the caller has
            them already (None: found here).

    Returns:
        The RoadPlane; when no plausible plane exists, ``ok`` is False, the normal +Z and the
        offset NaN.
    """
    rng = np.random.default_rng(seed)
    cand = road_candidates(points, below_m, max_radius_m) if candidates is None else candidates
    failed = RoadPlane(np.array([0.0, 0.0, 1.0]), float("nan"), 0.0, 0, ok=False)
    if len(cand) < max(3, min_inliers):
        return failed
    if len(cand) > max_points:
        cand = cand[rng.choice(len(cand), max_points, replace=False)]

    # Hypotheses: normals of random triplets, oriented up, filtered by angle to +Z.
    tri = cand[rng.integers(0, len(cand), size=(iterations, 3))]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norms = np.linalg.norm(normals, axis=1)
    good = norms > 1e-9
    normals = normals[good] / norms[good, None]
    normals *= np.sign(normals[:, 2:3] + 1e-12)
    tri = tri[good]
    cos_max = math.cos(math.radians(max_normal_angle_deg))
    keep = normals[:, 2] >= cos_max
    normals, tri = normals[keep], tri[keep]
    if len(normals) == 0:
        return failed
    offsets = -np.einsum("ij,ij->i", normals, tri[:, 0])

    # Every hypothesis against every candidate, in one compiled pass (no (M, K) temporaries).
    counts, under = _score_planes(cand, normals, offsets, float(distance_threshold_m))
    best = int(np.argmax(counts - below_weight * under))

    # Least-squares refinement: two rounds of SVD on the inliers of a tighter band, so that
    # curb faces and low objects next to the road do not tilt the fit (with the full threshold a
    # curb beside the sensor biased the height by 4-6 cm on synthetic suburban scans).
    normal, offset = normals[best], offsets[best]
    refine_m = 0.5 * distance_threshold_m
    inliers = cand[np.abs(cand @ normal + offset) < refine_m]
    for _ in range(2):
        if len(inliers) < 3:
            break
        centroid = inliers.mean(axis=0)
        _, _, vt = np.linalg.svd(inliers - centroid, full_matrices=False)
        n = vt[-1] * np.sign(vt[-1][2] + 1e-12)
        if n[2] < cos_max:
            break
        normal, offset = n, -float(n @ centroid)
        inliers = cand[np.abs(cand @ normal + offset) < refine_m]
    n_in = int((np.abs(cand @ normal + offset) < distance_threshold_m).sum())
    return RoadPlane(normal, float(offset), n_in / len(cand), n_in, ok=n_in >= min_inliers)


def beam_elevations_from_rings(points: np.ndarray, ring: np.ndarray, min_range_m: float = 2.5):
    """Median elevation of each ring of ring-indexed points (nuScenes).

    Args:
        points: (N, 3) sensor-frame points.
        ring: (N,) ring index, 0 = lowest beam.
        min_range_m: points closer than this (no-returns, ego body) are ignored.

    Returns:
        (R,) float64 degrees ordered by ring index (ring 0 first); NaN for rings with no point.
    """
    ring = np.asarray(ring).astype(np.int64)
    r = row_norms(points)
    ok = r >= min_range_m
    el = np.degrees(np.arcsin(np.clip(points[ok, 2] / r[ok], -1, 1)))
    return _group_medians(ring[ok], el, int(ring.max()) + 1 if ring.size else 0)


def unfold_scan_rows(points: np.ndarray, min_ring_points: int = 64) -> np.ndarray:
    """Ring index of every point of a scan stored ring by ring (SemanticKITTI), by unfolding.

    SemanticKITTI stores each beam's sweep in turn, top beam first; within a sweep the azimuth
    runs from ~0 (straight ahead) through +-180 back to ~0, so a new ring starts where the
    azimuth, taken in [0, 360), drops by more than 300 degrees. (Counting wraps at +-180 instead
    would split every ring at the back.) Single-point fragments (noise) do not start rings: a
    ring must hold ``min_ring_points`` points, shorter runs join the ring before.

    Args:
        points: (N, 3) in file order.
        min_ring_points: shortest run counted as a ring.

    Returns:
        (N,) int32 ring index, 0 = the top beam.
    """
    az = np.degrees(np.arctan2(points[:, 1], points[:, 0]))
    # In [0, 360): what `% 360.0` gives (fmod keeps |az| < 360 as it is, then 360 is added to a
    # negative one), without its division: a third of the unfolding's time.
    az = np.where(az < 0, az + 360.0, az)
    starts = np.flatnonzero(np.diff(az) < -300.0) + 1
    bounds = np.concatenate([[0], starts, [len(points)]])
    long_enough = np.diff(bounds) >= min_ring_points
    long_enough[0] = True
    starts = bounds[:-1][long_enough][1:]
    ring = np.zeros(len(points), np.int32)
    ring[starts] = 1
    return np.cumsum(ring, dtype=np.int32)


def beam_elevations_from_order(points: np.ndarray, min_range_m: float = 1.0) -> np.ndarray:
    """Per-ring median elevations of a ring-ordered scan (SemanticKITTI), top beam first.

    Returns:
        (R,) float64 degrees, R = the number of rings found by ``unfold_scan_rows``.
    """
    ring = unfold_scan_rows(points)
    r = row_norms(points)
    ok = r >= min_range_m
    el = np.degrees(np.arcsin(np.clip(points[ok, 2] / r[ok], -1, 1)))
    return _group_medians(ring[ok], el, int(ring.max()) + 1 if ring.size else 0)


def _group_medians(groups: np.ndarray, values: np.ndarray, n_groups: int) -> np.ndarray:
    # Median per group without a Python loop over points: sort by (group, value) and pick the
    # middle element of each group's run.
    out = np.full(n_groups, np.nan)
    if values.size == 0:
        return out
    order = np.lexsort((values, groups))
    g, v = groups[order], values[order]
    counts = np.bincount(g, minlength=n_groups)
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])
    has = counts > 0
    lo = first[has] + (counts[has] - 1) // 2
    hi = first[has] + counts[has] // 2
    out[has] = 0.5 * (v[lo] + v[hi])
    return out


def count_beams(points: np.ndarray, ring: np.ndarray | None = None) -> int:
    """The number of beams of a scan: distinct rings, or rings found by unfolding."""
    if ring is not None:
        return int(np.unique(np.asarray(ring)).size)
    return int(unfold_scan_rows(points).max()) + 1 if len(points) else 0


@dataclass(frozen=True)
class CentreFit:
    """The height of a scan's optical centre above the origin of its points' frame.

    Attributes:
        offset_m: height of the optical centre above the origin (along the frame's z, metres).
        residual: mean soft distance (0 = on a beam, 1 = far off) of the returns' elevations
            to the nearest beam, seen from the fitted centre.
        residual_at_origin: the same, seen from the origin.
        n_points: returns the fit used.
    """

    offset_m: float
    residual: float
    residual_at_origin: float
    n_points: int


def _beam_residuals(
    points: np.ndarray, offsets_m: np.ndarray, beams_rad: np.ndarray, sigma_rad: float
) -> np.ndarray:
    """(K,) mean soft distance to the nearest beam of the points seen from each height."""
    out = np.empty(len(offsets_m))
    rho = np.hypot(points[:, 0], points[:, 1])
    for i in range(0, len(offsets_m), 16):  # 16 candidates at a time bound the memory
        el = np.arctan2(points[None, :, 2] - offsets_m[i : i + 16, None], rho[None, :])
        k = np.clip(np.searchsorted(beams_rad, el), 1, len(beams_rad) - 1)
        d = np.minimum(np.abs(el - beams_rad[k - 1]), np.abs(el - beams_rad[k]))
        out[i : i + 16] = (-np.expm1(-0.5 * (d / sigma_rad) ** 2)).mean(axis=1)
    return out


def fit_optical_centre(
    points: np.ndarray,
    elevations_deg: np.ndarray | tuple[float, ...],
    search_m: tuple[float, float] = (-3.0, 3.0),
    min_range_m: float = 2.0,
    max_range_m: float = 40.0,
    max_points: int = 60000,
    seed: int = 0,
) -> CentreFit:
    """The height of a scan's optical centre above its points' origin, fitted to the beam table.

    Seen from the optical centre every return lies on one beam's cone, so its elevation is one
    of the table's; seen from a point ``dz`` below it, a return at horizontal distance ``rho``
    appears ``~dz / rho`` radians higher. Candidate heights are scored by the mean soft distance
    ``1 - exp(-d^2 / 2 sigma^2)`` of the elevations to the nearest beam: a 5 cm grid over
    ``search_m`` at sigma = 0.2 deg (wide enough that the dense middle beams of a Pandar64 do
    not make every height look good), then a 5 mm grid around its minimum at sigma = 0.1 deg.
    All candidates are scored at once (no loop over points).

    Only returns within ``min_range_m``..``max_range_m`` are used: near ones carry the signal
    (the shift falls with range); the nearest are often the ego body.

    Args:
        points: (N, 3) float32/64, metres, in a frame with the sensor's axes (z along the spin
            axis) whose origin may lie off the optical centre along z.
        elevations_deg: the sensor's beam elevations (any order).
        search_m: the range of heights searched.
        min_range_m: nearer returns are ignored.
        max_range_m: farther returns are ignored.
        max_points: returns are subsampled (seeded) to this many.
        seed: RNG seed of the subsample.

    Returns:
        The CentreFit; ``offset_m`` 0 when fewer than 100 returns are usable.
    """
    pts = np.asarray(points, np.float64)
    r = row_norms(pts)
    pts = pts[(r >= min_range_m) & (r <= max_range_m)]
    if len(pts) > max_points:
        rng = np.random.default_rng(seed)
        pts = pts[np.sort(rng.choice(len(pts), max_points, replace=False))]
    if len(pts) < 100:
        return CentreFit(0.0, float("nan"), float("nan"), len(pts))
    beams = np.sort(np.radians(np.asarray(elevations_deg, np.float64)))
    coarse = np.arange(search_m[0], search_m[1] + 0.025, 0.05)
    best = coarse[int(np.argmin(_beam_residuals(pts, coarse, beams, math.radians(0.2))))]
    fine = best + np.arange(-0.1, 0.1025, 0.005)
    sigma = math.radians(0.1)
    scores = _beam_residuals(pts, fine, beams, sigma)
    i = int(np.argmin(scores))
    at_origin = float(_beam_residuals(pts, np.zeros(1), beams, sigma)[0])
    return CentreFit(round(float(fine[i]), 4), float(scores[i]), at_origin, len(pts))
