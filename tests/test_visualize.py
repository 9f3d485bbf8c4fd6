"""Pictures: colour mapping with invalid pixels, robust ranges, labelled panel grids."""

import numpy as np
import pytest

from ctmvs_jax import visualize


def test_colorize_marks_invalid_pixels_and_clips_to_the_range():
    values = np.array([[0.0, 5.0, 10.0, 20.0], [np.nan, 1.0, 2.0, 3.0]])
    mask = np.ones_like(values, bool)
    mask[1, 1] = False
    rgb = visualize.colorize(values, 0.0, 10.0, mask=mask)
    invalid = np.round(np.asarray(visualize.INVALID_COLOR) * 255).astype(np.uint8)
    assert rgb.shape == (2, 4, 3) and rgb.dtype == np.uint8
    np.testing.assert_array_equal(rgb[1, 0], invalid)  # NaN
    np.testing.assert_array_equal(rgb[1, 1], invalid)  # outside the mask
    np.testing.assert_array_equal(rgb[0, 2], rgb[0, 3])  # 20 clips to the top of [0, 10]
    assert not np.array_equal(rgb[0, 0], rgb[0, 2])


def test_robust_range_ignores_outliers_and_masked_values():
    values = np.concatenate([np.linspace(400, 500, 1000), [1e6]])
    lo, hi = visualize.robust_range(values)
    assert 400 <= lo < 402 and 498 < hi < 1e5
    assert visualize.robust_range(values, np.zeros(values.shape, bool)) == (0.0, 1.0)


def test_panel_grid_places_each_panel_below_its_label():
    red = np.zeros((10, 20, 3), np.uint8)
    red[..., 0] = 255
    blue = np.zeros((10, 20, 3), np.uint8)
    blue[..., 2] = 255
    grid = np.asarray(visualize.panel_grid([[(red, "a"), (blue, "b")], [(blue, "c")]], gap=4,
                                           label_height=8))
    assert grid.shape == (2 * (10 + 8) + 4, 2 * 20 + 4, 3)
    np.testing.assert_array_equal(grid[8 + 5, 10], [255, 0, 0])  # row 0, panel 0
    np.testing.assert_array_equal(grid[8 + 5, 24 + 10], [0, 0, 255])  # row 0, panel 1
    np.testing.assert_array_equal(grid[18 + 4 + 8 + 5, 10], [0, 0, 255])  # row 1, panel 0
    np.testing.assert_array_equal(grid[18 + 4 + 8 + 5, 24 + 10], [255, 255, 255])  # empty
    with pytest.raises(ValueError, match="'c' is"):
        visualize.panel_grid([[(red, "a")], [(red[:5], "c")]])
