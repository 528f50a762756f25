"""Stages 3 and 4: place the filled map in the square network frame (zero-pad or crop, centred, never
interpolate) and encode its heights for the network (standardized as in the paper, or metric heights
relative to the map); the Framing's inverse cuts the predicted mask back to the grid exactly."""

from __future__ import annotations

import numpy as np

from binseg._checks import InputError, check_frame_size
from binseg.types import Framing


def fit_frame(grid_shape: tuple[int, int], frame_size: int, max_frame_size: int | None = None) -> Framing:
    """Centre a (rows, cols) map in a frame_size x frame_size frame. With max_frame_size, a map larger than
    frame_size gets the smallest frame that holds it instead: each side the next multiple of 32 of the map's,
    at most max_frame_size (a rectangle, so a 1.2 x 1.0 m bin at 4 mm costs what a 288 square does).

    >>> fit_frame((3, 7), 32).offset, fit_frame((40, 32), 32).offset
    ((14, 12), (-4, 0))
    >>> fit_frame((301, 251), 288, max_frame_size=416).frame_shape
    (320, 256)
    """
    frame_size = check_frame_size(frame_size)
    rows, cols = (int(v) for v in grid_shape)
    shape = (frame_size, frame_size)
    if max_frame_size is not None and max(rows, cols) > frame_size:
        limit = check_frame_size(max_frame_size)
        shape = tuple(min(limit, -(-side // 32) * 32) for side in (rows, cols))
    return Framing(grid_shape=(rows, cols), frame_size=frame_size, offset=((shape[0] - rows) // 2, (shape[1] - cols) // 2),
                   frame_shape=shape)


def _heights_to_encode(frame: np.ndarray, is_grid: np.ndarray, *, include_padding: bool = False) -> np.ndarray:
    """The heights the statistics of an input encoding are taken over (the grid pixels, or the whole frame),
    refused when the mask does not match, when there are none, or when holes are left."""
    if frame.shape != is_grid.shape:
        raise InputError(f"frame shape {frame.shape} does not match mask shape {is_grid.shape}")
    values = frame if include_padding else frame[is_grid]
    if values.size == 0:
        raise InputError("frame holds no grid pixel to encode")
    if not np.isfinite(values).all():
        raise InputError("frame must be hole-free before its heights are encoded; fill holes first")
    return values


def standardize(frame: np.ndarray, is_grid: np.ndarray, *, include_padding: bool = False
                ) -> tuple[np.ndarray, float, float]:
    """Zero mean, unit standard deviation over the grid pixels of the frame; padding becomes 0 (the mean).

    Padding is left out of the statistics so that the same bin gives the same input whatever the frame
    size. include_padding : the paper's way instead: the statistics of the whole frame, padding (height 0 in
    the frame given) included and standardized like every other pixel, to -mean / std.
    frame : (s, s) float32, metres. is_grid : (s, s) bool. Returns (standardized, mean, std).

    >>> out, mean, std = standardize(np.array([[1.0, 3.0], [0.0, 0.0]], np.float32), np.array([[1, 1], [0, 0]], bool))
    >>> out.tolist(), mean, std
    ([[-1.0, 1.0], [0.0, 0.0]], 2.0, 1.0)
    >>> out, mean, std = standardize(np.array([[1.0, 3.0], [0.0, 0.0]], np.float32), np.array([[1, 1], [0, 0]], bool),
    ...                              include_padding=True)
    >>> [round(float(v), 3) for v in out.ravel()], mean, round(std, 4)
    ([0.0, 1.633, -0.816, -0.816], 1.0, 1.2247)
    """
    values = _heights_to_encode(frame, is_grid, include_padding=include_padding).astype(np.float64)
    mean, std = float(values.mean()), float(values.std())
    std = std if std > 1e-9 else 1.0  # a perfectly flat map: keep it at zero rather than divide by 0
    out = ((frame - mean) / std if include_padding else np.where(is_grid, (frame - mean) / std, 0)).astype(np.float32)
    return out, mean, std


#: How the heights of the frame become the network input (PreprocessConfig.height_input):
#: "standardized" : the paper's zero mean, unit standard deviation over the grid pixels.
#: "relative" : metres above the median grid height, in units of HEIGHT_UNIT_M. A part is as tall in the input
#:     whatever else is in view (a table, a robot, a tall neighbouring bin), which standardization changes.
#: "support" : metres above the map's dominant near-horizontal plane (RANSAC: a table, the bin floor), in units
#:     of HEIGHT_UNIT_M; it also takes out a tilted support or camera.
#: "floor" : metres above the located bin floor (binseg.localization's floor plane, found in the scan itself or
#:     measured once with `binseg cell`), in units of HEIGHT_UNIT_M: the floor is 0 in every scene, whatever
#:     fills the bin or stands around it. Without a located floor, as "support".
HEIGHT_INPUTS = ("standardized", "relative", "support", "floor")

#: The unit of the metric inputs: 10 cm, so that parts (a few mm to 20 cm) span about the range of values a
#: standardized bin has.
HEIGHT_UNIT_M = 0.1


def encode_heights(frame: np.ndarray, is_grid: np.ndarray, mode: str = "standardized", *,
                   pixel_size: float = 0.001, include_padding: bool = False,
                   floor: np.ndarray | None = None) -> tuple[np.ndarray, dict]:
    """(s, s) hole-free heights in metres -> (network input (s, s) float32, reference).

    floor : "floor" only: (s, s) heights of the located floor plane under each pixel, metres (None: no floor
        was located, and the input falls back to "support"; reference["floor"] says which was used).

    Padding becomes 0 (with include_padding, "standardized" only: the paper's statistics over the whole
    padded frame, see standardize). reference records what was subtracted and the scale: {"mode", "offset_m", "scale_m"},
    plus "plane" [a, b, c] (height a * x + b * y + c over frame metres x = column * pixel_size,
    y = row * pixel_size) for "support".

    >>> frame = np.array([[0.1, 0.3], [0.2, 0.0]], np.float32)
    >>> out, ref = encode_heights(frame, np.array([[1, 1], [1, 0]], bool), "relative")
    >>> np.round(out, 6).tolist(), round(ref["offset_m"], 6)
    ([[-1.0, 1.0], [0.0, 0.0]], 0.2)
    """
    if mode not in HEIGHT_INPUTS:
        raise InputError(f"height input must be one of {', '.join(HEIGHT_INPUTS)}, got {mode!r}")
    if mode == "standardized":
        out, mean, std = standardize(frame, is_grid, include_padding=include_padding)
        return out, {"mode": mode, "offset_m": mean, "scale_m": std}
    if include_padding:
        raise InputError(f"padding is standardized with the heights only for the standardized input, not {mode!r}")
    values = _heights_to_encode(frame, is_grid)
    reference = {"mode": mode, "offset_m": float(np.median(values)), "scale_m": HEIGHT_UNIT_M}
    base = np.float32(reference["offset_m"])
    if mode == "floor" and floor is not None:
        if floor.shape != frame.shape:
            raise InputError(f"floor heights shape {floor.shape} does not match frame shape {frame.shape}")
        base = floor.astype(np.float32)
        reference.update(offset_m=float(np.median(floor[is_grid])), floor="located")
    elif mode in ("support", "floor"):
        if mode == "floor":
            reference["floor"] = "support plane (no floor located)"
        plane = support_plane(frame, is_grid, pixel_size=pixel_size)
        if plane is not None:
            rows, cols = np.indices(frame.shape, dtype=np.float32)
            a, b, c = plane
            base = (np.float32(a * pixel_size) * cols + np.float32(b * pixel_size) * rows + np.float32(c))
            reference.update(offset_m=float(c), plane=[float(a), float(b), float(c)])
        else:
            reference["plane"] = None  # no near-horizontal plane: fall back to the median, as "relative"
    out = np.where(is_grid, (frame - base) / np.float32(HEIGHT_UNIT_M), 0).astype(np.float32)
    return out, reference


def support_plane(frame: np.ndarray, is_grid: np.ndarray, *, pixel_size: float, max_samples: int = 4000,
                  threshold: float = 0.005, max_tilt_deg: float = 12.0) -> tuple[float, float, float] | None:
    """(a, b, c): height = a x + b y + c of the largest near-horizontal plane among the grid pixels (x, y in
    frame metres), or None when there is none; seeded, so the same map always gives the same plane."""
    from binseg.localization.plane import upward_planes

    rows, cols = np.nonzero(is_grid)
    step = max(1, len(rows) // max_samples)
    rows, cols = rows[::step], cols[::step]
    samples = np.column_stack([cols * pixel_size, rows * pixel_size, frame[rows, cols]]).astype(np.float64)
    planes = upward_planes(samples, threshold=threshold, max_planes=1, max_tilt_deg=max_tilt_deg,
                           min_inliers=max(30, len(samples) // 20), max_points=max_samples)
    if not planes:
        return None
    a, b, c, d = planes[0][0]
    return -a / c, -b / c, -d / c


#: The network's input channels (PreprocessConfig.input_channels): the encoded heights alone (every model
#: before issue 10), or with the local slope beside them (slope_channel).
INPUT_CHANNELS = (("height",), ("height", "slope"))

#: Where the slope channel saturates, metres per metre (tan 71.6 deg): across a wall or a part's edge the finite
#: difference only says "steep", whatever the step's height, so all steps read the same.
SLOPE_CLIP = 3.0


def check_input_channels(channels) -> tuple[str, ...]:
    """("height",) or ("height", "slope") from a tuple, a list or a comma-separated text; InputError otherwise."""
    if isinstance(channels, str):
        channels = [name.strip() for name in channels.split(",")]
    if not isinstance(channels, (tuple, list)) or not all(isinstance(name, str) for name in channels):
        raise InputError(f"input channels must be a list of channel names, got {channels!r}")
    channels = tuple(channels)
    if channels not in INPUT_CHANNELS:
        choices = " or ".join(",".join(option) for option in INPUT_CHANNELS)
        raise InputError(f"input channels must be {choices}, got {','.join(channels) or 'none'}")
    return channels


def _grid_derivative(values: np.ndarray, is_grid: np.ndarray, axis: int) -> np.ndarray:
    """d values / d index along axis from grid neighbours only: the central difference where both neighbours
    are grid pixels, the one-sided difference where one is, 0 where neither is (padding never enters)."""
    values, is_grid = np.moveaxis(values, axis, 0), np.moveaxis(is_grid, axis, 0)
    step = np.zeros_like(values)  # step[i] = values[i + 1] - values[i], where both are grid pixels
    step[:-1] = np.where(is_grid[1:] & is_grid[:-1], values[1:] - values[:-1], 0)
    has_step = np.zeros_like(is_grid)
    has_step[:-1] = is_grid[1:] & is_grid[:-1]
    after, before = step, np.zeros_like(step)
    before[1:] = step[:-1]
    has_after, has_before = has_step, np.zeros_like(has_step)
    has_before[1:] = has_step[:-1]
    count = has_after.astype(np.float32) + has_before
    derivative = np.divide(after + before, count, out=np.zeros_like(values), where=count > 0)
    return np.moveaxis(derivative, 0, axis)


def slope_channel(encoded: np.ndarray, is_grid: np.ndarray, *, metres_per_unit: float,
                  pixel_size: float) -> np.ndarray:
    """(s, s) encoded heights -> (s, s) float32 local slope |grad h|, metres per metre (tan of the slope angle),
    clipped to [0, SLOPE_CLIP]; 0 on padding.

    The gradient is that of the encoded heights, so it is measured against the base the encoding subtracted
    ("support", "floor": a plane, so a tilted bin floor reads 0). Central differences (numpy.gradient's, edge
    order 1) between grid pixels; at the grid's edge one-sided, so the step to the padding never shows.
    Its magnitude is the same under flips and quarter turns of the frame.
    encoded : (s, s) float32, in units of metres_per_unit (encode_heights' reference["scale_m"]: HEIGHT_UNIT_M
        for the metric inputs, the scan's standard deviation for "standardized"). is_grid : (s, s) bool.
    pixel_size : metres per pixel.

    >>> ramp = np.tile(np.arange(4, dtype=np.float32), (3, 1))  # 1 unit per pixel along the columns
    >>> slope_channel(ramp, np.ones((3, 4), bool), metres_per_unit=0.1, pixel_size=0.2).tolist()[0]
    [0.5, 0.5, 0.5, 0.5]
    """
    if encoded.shape != is_grid.shape:
        raise InputError(f"frame shape {encoded.shape} does not match mask shape {is_grid.shape}")
    if not (metres_per_unit > 0 and pixel_size > 0):
        raise InputError(f"metres per unit and pixel size must be positive, got {metres_per_unit} and {pixel_size}")
    encoded = np.asarray(encoded, np.float32)
    d_row, d_col = (_grid_derivative(encoded, is_grid, axis) for axis in (0, 1))
    slope = np.hypot(d_row, d_col) * np.float32(metres_per_unit / pixel_size)
    return np.where(is_grid, np.minimum(slope, np.float32(SLOPE_CLIP)), 0).astype(np.float32)


def frame_channels(encoded: np.ndarray, is_grid: np.ndarray, channels: tuple[str, ...] = ("height",), *,
                   metres_per_unit: float, pixel_size: float) -> np.ndarray:
    """(s, s) encoded heights -> (C, s, s) float32 network input, C = len(channels): the heights, then the slope
    (slope_channel) when asked. Training (after its augmentation) and inference both build the input here.
    ("height",) computes nothing: the heights themselves, as a (1, s, s) view."""
    if tuple(channels) == ("height",):
        return encoded[None]
    check_input_channels(channels)
    return np.stack([encoded, slope_channel(encoded, is_grid, metres_per_unit=metres_per_unit,
                                            pixel_size=pixel_size)])
