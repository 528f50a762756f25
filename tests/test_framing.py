"""Stages 3-4: pad or crop to the frame (centred, no interpolation), its exact inverse, standardization."""

import numpy as np
import pytest

from binseg._checks import InputError
from binseg.framing import HEIGHT_UNIT_M, encode_heights, fit_frame, standardize
from binseg.types import Framing


def test_small_map_is_centred_with_zero_padding_and_restored_exactly():
    grid_map = np.arange(3 * 5, dtype=np.float32).reshape(3, 5) + 1
    framing = fit_frame((3, 5), 32)
    assert framing.offset == (14, 13)
    frame = framing.to_frame(grid_map)
    assert frame.shape == (32, 32)
    assert np.array_equal(frame[14:17, 13:18], grid_map)
    assert frame.sum() == grid_map.sum()  # everything else is zero padding
    assert np.array_equal(framing.from_frame(frame), grid_map)
    assert framing.grid_in_frame().sum() == 15


def test_map_larger_than_frame_is_cropped_centrally():
    grid_map = np.arange(40 * 70).reshape(40, 70)
    framing = fit_frame((40, 70), 32)
    assert framing.offset == (-4, -19)
    frame = framing.to_frame(grid_map)
    assert np.array_equal(frame, grid_map[4:36, 19:51])
    back = framing.from_frame(frame, fill_value=-1)
    assert np.array_equal(back[4:36, 19:51], grid_map[4:36, 19:51])
    assert (back[:4] == -1).all() and (back[:, :19] == -1).all() and (back[36:] == -1).all()
    assert framing.grid_in_frame().all()


def test_mixed_pad_and_crop():
    framing = Framing(grid_shape=(10, 40), frame_size=32, offset=(11, -4))
    grid_map = np.random.default_rng(0).random((10, 40))
    frame = framing.to_frame(grid_map)
    assert np.array_equal(frame[11:21], grid_map[:, 4:36])
    assert np.array_equal(framing.from_frame(frame)[:, 4:36], grid_map[:, 4:36])


def test_standardize_excludes_padding():
    framing = fit_frame((2, 2), 32)
    frame = framing.to_frame(np.array([[1.0, 2.0], [3.0, 4.0]], np.float32))
    out, mean, std = standardize(frame, framing.grid_in_frame())
    assert mean == pytest.approx(2.5) and std == pytest.approx(np.sqrt(1.25))
    inside = out[framing.grid_in_frame()]
    assert inside.mean() == pytest.approx(0, abs=1e-6) and inside.std() == pytest.approx(1, abs=1e-6)
    assert (out[~framing.grid_in_frame()] == 0).all()


def test_standardize_flat_map_and_bad_input():
    out, _, std = standardize(np.full((2, 2), 0.7, np.float32), np.ones((2, 2), bool))
    assert std == 1.0 and (out == 0).all()
    with pytest.raises(InputError, match="hole-free"):
        standardize(np.array([[np.nan, 1]], np.float32), np.ones((1, 2), bool))
    with pytest.raises(InputError, match="not a multiple of 32"):
        fit_frame((3, 3), 100)
    with pytest.raises(InputError, match="does not match grid shape"):
        fit_frame((3, 3), 32).to_frame(np.zeros((4, 4)))
    with pytest.raises(InputError, match="does not match the frame 32x32"):
        fit_frame((3, 3), 32).from_frame(np.zeros((4, 4)))


def _tilted_floor_with_a_box(size=40, pixel=0.005):
    """A floor z = 0.3 + 0.05 x (metres, x = column * pixel) with a 5 cm box on its middle 10 x 10 pixels."""
    rows, cols = np.indices((size, size))
    heights = (0.3 + 0.05 * cols * pixel).astype(np.float32)
    box = (rows >= 15) & (rows < 25) & (cols >= 15) & (cols < 25)
    heights[box] += 0.05
    return heights, box


def test_support_heights_are_metres_above_the_tilted_floor_in_tenths_of_a_metre():
    heights, box = _tilted_floor_with_a_box()
    is_grid = np.ones(heights.shape, bool)
    is_grid[:, :2] = False  # a little padding: it stays 0
    frame = np.where(is_grid, heights, 0).astype(np.float32)
    out, reference = encode_heights(frame, is_grid, "support", pixel_size=0.005)
    assert HEIGHT_UNIT_M == 0.1 and reference["mode"] == "support"
    np.testing.assert_allclose(reference["plane"], [0.05, 0.0, 0.3], atol=1e-4)
    np.testing.assert_allclose(out[is_grid & ~box], 0.0, atol=1e-3)  # the floor, tilt and all
    np.testing.assert_allclose(out[box], 0.5, atol=1e-3)  # 5 cm above it
    assert np.all(out[~is_grid] == 0)
    # "relative": the same map above its median (the floor's median height), untilted.
    relative, ref = encode_heights(frame, is_grid, "relative")
    np.testing.assert_allclose(relative[is_grid], (frame[is_grid] - np.median(frame[is_grid])) / 0.1, atol=1e-5)
    # Standardized inputs change with what else is in view; metric ones do not (a tall object elsewhere).
    taller = frame.copy()
    taller[2:6, 30:34] += 0.4
    again, _ = encode_heights(taller, is_grid, "support", pixel_size=0.005)
    np.testing.assert_allclose(again[box], out[box], atol=1e-3)
    assert not np.allclose(standardize(taller, is_grid)[0][box], standardize(frame, is_grid)[0][box], atol=0.05)


def test_support_falls_back_to_the_median_without_a_horizontal_plane_and_bad_modes_are_refused():
    rows, cols = np.indices((30, 30))
    ramp = (cols * 0.005).astype(np.float32)  # 45 degrees at 5 mm pixels: no near-horizontal plane
    is_grid = np.ones(ramp.shape, bool)
    out, reference = encode_heights(ramp, is_grid, "support", pixel_size=0.005)
    assert reference["plane"] is None
    np.testing.assert_allclose(out, encode_heights(ramp, is_grid, "relative")[0])
    with pytest.raises(InputError, match="height input must be one of"):
        encode_heights(ramp, is_grid, "normals")
    from binseg.config import PreprocessConfig

    with pytest.raises(InputError, match="height input"):
        PreprocessConfig(height_input="metres")
    # A checkpoint written before height inputs existed has no such key: it is the paper's standardization.
    assert PreprocessConfig.from_json({"frame_size": 64}).height_input == "standardized"


def test_floor_heights_are_metres_above_the_given_floor_and_without_one_above_the_support_plane():
    heights, box = _tilted_floor_with_a_box()
    is_grid = np.ones(heights.shape, bool)
    is_grid[:, :2] = False
    frame = np.where(is_grid, heights, 0).astype(np.float32)
    # The located floor 1 cm below the floor the map shows: every floor pixel is 0.1 units above it.
    cols = np.indices(frame.shape)[1]
    floor = (0.29 + 0.05 * cols * 0.005).astype(np.float32)
    out, reference = encode_heights(frame, is_grid, "floor", pixel_size=0.005, floor=floor)
    assert reference["floor"] == "located"
    np.testing.assert_allclose(out[is_grid & ~box], 0.1, atol=1e-4)
    np.testing.assert_allclose(out[box], 0.6, atol=1e-4)
    assert np.all(out[~is_grid] == 0)
    # No floor located: the map's own support plane, exactly as the "support" input.
    fallback, reference = encode_heights(frame, is_grid, "floor", pixel_size=0.005)
    assert reference["floor"].startswith("support plane")
    np.testing.assert_array_equal(fallback, encode_heights(frame, is_grid, "support", pixel_size=0.005)[0])
    with pytest.raises(InputError, match="floor heights shape"):
        encode_heights(frame, is_grid, "floor", floor=floor[:-1])


def test_floor_heights_of_a_plane_at_the_grid_cell_centres():
    from binseg.pipeline import floor_heights
    from binseg.types import Grid

    grid = Grid(origin_xy=(1.0, -2.0), pixel_size=0.5, shape=(2, 3))
    # 0.1 x + 0.2 y + 2 z - 1 = 0  <=>  z = (1 - 0.1 x - 0.2 y) / 2; cell (row 1, col 2) is at x = 2, y = -1.5.
    heights = floor_heights(grid, (0.1, 0.2, 2.0, -1.0))
    assert heights.shape == (2, 3) and heights.dtype == np.float32
    assert heights[1, 2] == pytest.approx((1 - 0.2 + 0.3) / 2)
    assert heights[0, 0] == pytest.approx((1 - 0.1 + 0.4) / 2)
    with pytest.raises(InputError, match="vertical"):
        floor_heights(grid, (1.0, 0.0, 0.0, 0.0))


def test_frame_grows_in_steps_of_32_up_to_its_limit():
    # A map too large for 288 gets the smallest frame of multiples of 32 that holds it: 301 x 251 cells take a
    # 320 x 256 frame; 430 rows would need 448, more than 416: cropped at 416. A map that fits keeps the square.
    grown = fit_frame((301, 251), 288, max_frame_size=416)
    assert grown.frame_shape == (320, 256) and grown.offset == ((320 - 301) // 2, (256 - 251) // 2)
    assert fit_frame((288, 200), 288, max_frame_size=416).frame_shape == (288, 288)
    assert fit_frame((301, 251), 288).frame_shape == (288, 288)  # no growth without a limit: cropped, as before
    capped = fit_frame((430, 100), 288, max_frame_size=416)
    assert capped.frame_shape == (416, 128) and capped.offset == ((416 - 430) // 2, 14)
    assert capped.cells_in_frame().sum() == 416 * 100
    grid_map = np.arange(301 * 251, dtype=np.float32).reshape(301, 251)
    frame = grown.to_frame(grid_map, fill_value=-1)
    assert frame.shape == (320, 256) and frame[9, 2] == 0 and frame[9 + 300, 2 + 250] == grid_map[-1, -1]
    assert (frame == -1).sum() == 320 * 256 - 301 * 251
    assert np.array_equal(grown.from_frame(frame), grid_map)
    with pytest.raises(InputError, match="does not match the frame 320x256"):
        grown.from_frame(np.zeros((288, 288)))
