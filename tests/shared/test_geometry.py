import numpy as np
import pytest

from adaptlps.shared.geometry import row_norms


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_row_norms_equal_numpys_bit_for_bit(dtype):
    rng = np.random.default_rng(3)
    p = (
        rng.standard_normal((50_000, 3))
        * rng.choice([1e-20, 1e-3, 1.0, 80.0, 1e15], 50_000)[:, None]
    ).astype(dtype)
    p[:5] = [[0, 0, 0], [-0.0, 0, 0], [np.inf, 1, 1], [np.nan, 0, 0], [3, 4, 12]]
    a, b = row_norms(p), np.linalg.norm(p, axis=1)
    assert a.dtype == b.dtype == dtype
    np.testing.assert_array_equal(a, b)  # NaN equals NaN here, every other value exactly
    assert a[4] == 13
    # Strided rows (a column slice of a wider array) too.
    wide = rng.standard_normal((1000, 5)).astype(dtype)
    np.testing.assert_array_equal(row_norms(wide[:, 1:4]), np.linalg.norm(wide[:, 1:4], axis=1))


def test_row_norms_of_integers_and_other_shapes_are_numpys():
    ints = np.array([[3, 4, 0], [1, 2, 2]], np.int16)
    np.testing.assert_array_equal(row_norms(ints), [5.0, 3.0])
    assert row_norms(ints).dtype == np.float64
    flat = np.arange(8.0).reshape(2, 4)
    np.testing.assert_array_equal(row_norms(flat), np.linalg.norm(flat, axis=-1))
    assert row_norms(np.zeros((0, 3), np.float32)).shape == (0,)
