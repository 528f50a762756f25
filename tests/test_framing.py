"""Stages 3-4: pad or crop to the frame (centred, no interpolation), its exact inverse, standardization."""

import numpy as np
import pytest

from binseg._checks import InputError
from binseg.framing import fit_frame, standardize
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
    with pytest.raises(InputError, match="does not match frame size"):
        fit_frame((3, 3), 32).from_frame(np.zeros((4, 4)))
