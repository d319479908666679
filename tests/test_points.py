"""The points policy (:mod:`tadp.core.points`): which points reach a backend, and how drops are counted."""

from __future__ import annotations

import numpy as np
import pytest

from tadp.core.points import InputError, as_points, prepare_points


@pytest.mark.parametrize("column", [0, 1, 2, 3, 4])
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_a_non_finite_value_in_any_read_column_drops_the_point(column, bad):
    cloud = np.arange(40, dtype=np.float32).reshape(8, 5)
    cloud[[1, 6], column] = bad
    kept, dropped = prepare_points(cloud, columns=5)
    assert dropped == 2
    np.testing.assert_array_equal(kept, cloud[[0, 2, 3, 4, 5, 7]])


def test_columns_the_model_does_not_read_are_cut_before_the_check():
    """A ring or timestamp column past the model's own is dropped first: its NaN loses no point."""
    cloud = np.ones((6, 6), np.float64)
    cloud[:, 4:] = np.nan
    kept, dropped = prepare_points(cloud, columns=4)
    assert dropped == 0 and kept.shape == (6, 4) and kept.dtype == np.float32 and kept.flags.c_contiguous


def test_values_beyond_float32_become_infinite_and_are_dropped():
    cloud = np.array([[1e39, 0, 0, 0], [1, 2, 3, 0.5]], np.float64)
    kept, dropped = prepare_points(cloud)
    assert dropped == 1
    np.testing.assert_array_equal(kept, [[1, 2, 3, 0.5]])


def test_integers_are_points_and_empty_is_no_points():
    kept, dropped = prepare_points(np.array([[1, 2, 3, 4]], np.int16))
    assert kept.dtype == np.float32 and dropped == 0 and kept.tolist() == [[1, 2, 3, 4]]
    kept, dropped = prepare_points(np.zeros((0, 4), np.float32))
    assert kept.shape == (0, 4) and dropped == 0


@pytest.mark.parametrize("bad", [np.zeros(4), np.zeros((3, 3)), np.zeros((2, 4, 1)), np.array([["a"] * 4])])
def test_what_is_not_a_cloud_is_an_input_error(bad):
    with pytest.raises(InputError):
        as_points(bad)
