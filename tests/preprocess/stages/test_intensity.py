import numpy as np
import pytest

from adaptlps.preprocess.config import IntensityConfig
from adaptlps.preprocess.stages.intensity import estimate_intensity
from adaptlps.shared.sensors import preset


def test_idw_known_answer_and_fallback():
    src = np.array([[0, 0, 0], [1, 0, 0], [0, 2, 0], [50, 0, 0]], np.float32)
    val = np.array([1.0, 0.0, 0.5, 9.0], np.float32)
    q = np.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [30.0, 30.0, 0.0]], np.float32)
    cfg = IntensityConfig(k=3, max_distance_m=5.0, eps_m=1e-9, neighbours="kdtree")
    out = estimate_intensity(q, src, val, np.array([0.1, 0.2, 0.7], np.float32), cfg)
    assert out[0] == pytest.approx(1.0, abs=1e-6)  # an exact hit dominates
    d = np.array([0.5, 0.5, np.hypot(0.5, 2)])
    w = 1 / d
    assert out[1] == pytest.approx((w * [1.0, 0.0, 0.5]).sum() / w.sum(), rel=1e-5)
    assert out[2] == pytest.approx(0.7)  # nothing within 5 m: the fallback
    assert np.allclose(
        estimate_intensity(q, src[:0], val[:0], np.full(3, 0.4, np.float32), cfg), 0.4
    )


def test_image_search_matches_the_kdtree():
    # A scan of a ground plane and a wall by the hdl64; queries near the surfaces, as a virtual
    # sensor near the source pose would give.
    rng = np.random.default_rng(0)
    s = preset("hdl64")
    dirs = s.ray_directions().reshape(-1, 3).astype(np.float64)
    t_ground = np.where(dirs[:, 2] < -0.01, 1.73 / np.maximum(-dirs[:, 2], 1e-9), np.inf)
    t_wall = np.where(dirs[:, 1] > 0.01, 8.0 / np.maximum(dirs[:, 1], 1e-9), np.inf)
    t = np.minimum(t_ground, t_wall)
    ok = t < 60
    pts = (dirs[ok] * t[ok, None]).astype(np.float32)
    val = (0.5 + 0.5 * np.sin(pts[:, 0])).astype(np.float32)
    q = pts[rng.choice(len(pts), 3000, replace=False)] + rng.normal(0, 0.03, (3000, 3)).astype(
        np.float32
    )
    fb = np.zeros(3000, np.float32)
    exact = estimate_intensity(q, pts, val, fb, IntensityConfig(neighbours="kdtree"))
    fast = estimate_intensity(q, pts, val, fb, IntensityConfig(neighbours="image"), s)
    err = np.abs(exact - fast)
    assert np.median(err) < 1e-6  # the same neighbours for most queries
    assert np.percentile(err, 95) < 0.02


def test_bucket_by_cell_is_a_stable_sort_by_pixel():
    from adaptlps.preprocess import kernels

    rng = np.random.default_rng(3)
    H, W = 8, 32
    row = rng.integers(-1, H, 5000).astype(np.int16)  # -1: a point outside the image
    col = rng.integers(0, W, 5000).astype(np.int16)
    order, start = kernels.bucket_by_cell(row, col, W, H * W)
    cell = row.astype(np.int64) * W + col
    inside = np.flatnonzero(cell >= 0)
    expected = inside[np.argsort(cell[inside], kind="stable")]
    np.testing.assert_array_equal(order, expected)
    np.testing.assert_array_equal(start, np.searchsorted(cell[expected], np.arange(H * W + 1)))
