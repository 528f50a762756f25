"""Pictures for people: colour-mapped depth, label overlays, side-by-side sheets, PNG written atomically.
Images are (rows, cols, 3) uint8 RGB; row 0 is drawn at the top, so +y points down the picture... unless
flip_y=True (the default), which draws +y up, as a person looking down into the bin sees it."""

from __future__ import annotations

import os

import cv2
import numpy as np

from binseg.io.atomic import atomic_write_bytes

WORKPIECE_RGB = (230, 40, 40)
BACKGROUND_RGB = (40, 90, 230)


def depth_to_rgb(depth: np.ndarray, *, low: float | None = None, high: float | None = None,
                 flip_y: bool = True) -> np.ndarray:
    """(rows, cols) float heights (NaN = hole, drawn black) -> (rows, cols, 3) uint8 RGB, turbo colour map."""
    depth = np.asarray(depth, dtype=np.float32)
    finite = np.isfinite(depth)
    if finite.any():
        low = float(np.percentile(depth[finite], 1)) if low is None else low
        high = float(np.percentile(depth[finite], 99)) if high is None else high
    else:
        low, high = 0.0, 1.0
    scaled = np.clip((np.where(finite, depth, low) - low) / max(high - low, 1e-9), 0, 1)
    bgr = cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    rgb = bgr[:, :, ::-1].copy()
    rgb[~finite] = 0
    return rgb[::-1].copy() if flip_y else rgb


def gray_depth(depth: np.ndarray, *, flip_y: bool = True) -> np.ndarray:
    depth = np.asarray(depth, dtype=np.float32)
    finite = np.isfinite(depth)
    low, high = (np.percentile(depth[finite], [1, 99]) if finite.any() else (0.0, 1.0))
    gray = (np.clip((np.where(finite, depth, low) - low) / max(high - low, 1e-9), 0, 1) * 200 + 30).astype(np.uint8)
    gray[~finite] = 0
    rgb = np.repeat(gray[:, :, None], 3, axis=2)
    return rgb[::-1].copy() if flip_y else rgb


def overlay_labels(depth: np.ndarray, labels: np.ndarray, *, alpha: float = 0.45, flip_y: bool = True,
                   tint_background: bool = False) -> np.ndarray:
    """Grey depth with workpiece cells tinted red (and background blue if tint_background), as the paper."""
    base = gray_depth(depth, flip_y=False).astype(np.float32)
    labels = np.asarray(labels)
    for value, colour, on in ((1, WORKPIECE_RGB, True), (0, BACKGROUND_RGB, tint_background)):
        if on:
            sel = labels == value
            base[sel] = (1 - alpha) * base[sel] + alpha * np.asarray(colour, np.float32)
    out = base.astype(np.uint8)
    return out[::-1].copy() if flip_y else out


def for_display(image: np.ndarray, *, min_side: int = 600) -> np.ndarray:
    """Enlarge a small picture by a whole factor (nearest neighbour: every cell stays a crisp square)."""
    factor = max(1, int(np.ceil(min_side / max(image.shape[:2]))))
    if factor == 1:
        return image
    return cv2.resize(image, (image.shape[1] * factor, image.shape[0] * factor), interpolation=cv2.INTER_NEAREST)


def side_by_side(images: list[np.ndarray], *, gap: int = 4) -> np.ndarray:
    height = max(image.shape[0] for image in images)
    padded = [np.pad(image, ((0, height - image.shape[0]), (0, gap), (0, 0))) for image in images]
    return np.concatenate(padded, axis=1)[:, :-gap] if gap else np.concatenate(padded, axis=1)


def encode_png(image: np.ndarray) -> bytes:
    """uint8 RGB / gray or uint16 gray array -> PNG bytes (RGB converted to OpenCV's BGR order)."""
    array = image[:, :, ::-1] if image.ndim == 3 else image
    ok, data = cv2.imencode(".png", np.ascontiguousarray(array))
    if not ok:  # pragma: no cover - only for unsupported dtypes
        raise ValueError(f"cannot encode an image of dtype {image.dtype} and shape {image.shape} as PNG")
    return data.tobytes()


def write_png(path: str | os.PathLike, image: np.ndarray):
    return atomic_write_bytes(path, encode_png(image))
