"""Shared validators. Every public stage entry validates once and raises InputError with the form
'<argument> must <expectation>, got <actual>[; <how to fix>]'. The CLI turns InputError into exit code 2."""

from __future__ import annotations

import numpy as np


class InputError(ValueError):
    """Bad input from a user (a file, an array, an option): the message says what and how to fix it."""


class FrameFitError(InputError):
    """The cloud (or roi) cannot fit the network frame at any allowed pixel size."""


class GridSizeError(InputError):
    """The projection grid would need more cells than binseg allocates (the cloud or roi is too large for
    the pixel size)."""


class UnitsError(InputError):
    """The cloud's size says its coordinates are not metres (e.g. millimetres read as metres)."""


class NetworkMemoryError(InputError):
    """The network ran out of memory on a frame."""


def check_frame_size(frame_size: int, stride: int = 32) -> int:
    """
    >>> check_frame_size(512)
    512
    """
    if isinstance(frame_size, bool) or int(frame_size) != frame_size or frame_size <= 0:
        raise InputError(f"frame size must be a positive integer, got {frame_size!r}")
    frame_size = int(frame_size)
    if frame_size % stride:
        lower = max(stride, frame_size // stride * stride)
        raise InputError(
            f"frame size {frame_size} is not a multiple of {stride}; choose e.g. {lower} or {lower + stride}"
        )
    return frame_size


def check_kernel(kernel: int) -> int:
    if isinstance(kernel, bool) or int(kernel) != kernel or kernel < 3 or kernel % 2 == 0:
        raise InputError(f"fill kernel must be an odd integer >= 3, got {kernel!r}")
    return int(kernel)


def check_depth_image(depth: np.ndarray, name: str = "depth") -> np.ndarray:
    depth = np.asarray(depth)
    if depth.ndim == 3 and depth.shape[2] == 1:
        depth = depth[:, :, 0]
    if depth.ndim != 2:
        raise InputError(f"{name} must be a (rows, cols) array, got shape {depth.shape}")
    if not np.issubdtype(depth.dtype, np.number):
        raise InputError(f"{name} must be numeric, got dtype {depth.dtype}")
    return depth
