"""Contact sheet of a dataset for people: per scan, height (turbo, holes black) beside the labels
(workpiece red over grey height) and a caption of the scene's factors, tiles in a grid, one PNG written
atomically."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from binseg._checks import InputError

TILE = 192
CAPTION_LINE = 14


def scan_caption(meta: dict) -> list[str]:
    """Short lines naming a scan's scene factors (bin, support, surroundings, sensor and camera), for the
    contact sheet; scans without factors (older or real ones) get their bin and noise model."""
    factors = meta.get("factors")
    title = f"{meta.get('scan_id', '')} {meta.get('num_parts', '?')} parts".strip()
    if not factors:
        return [title, f"bin {meta.get('bin', {}).get('name', '?')}, noise {meta.get('noise', {}).get('name', '?')}"]
    if factors.get("scene_kind") == "flat_surface":
        bin_text = "no bin (flat surface)"
    else:
        size = "x".join(f"{1000 * factors[k]:.0f}" for k in ("bin_length", "bin_width", "bin_depth")
                        if factors.get(k) is not None)
        bin_text = f"{factors.get('bin_style')} {size}"
        extras = [f"draft {factors['draft_deg']:.0f}" if factors.get("draft_deg") else "",
                  "ribs" if factors.get("num_ribs") else "", "feet" if factors.get("foot_height") else "",
                  "lip" if factors.get("lip_height") else "", "sag" if factors.get("sag") else "",
                  "notch" if factors.get("notch_depth") else ""]
        bin_text += " " + " ".join(e for e in extras if e)
    support = f"{factors.get('support')} {factors.get('support_height', 0):.2f} m"
    around = f"{factors.get('num_neighbours', 0)} nb, {factors.get('num_clutter', 0)} clutter" + \
        (", robot" if factors.get("robot") else "")
    sensor = factors.get("sensor") or meta.get("noise", {}).get("name", "?")
    camera = (f"{sensor} {factors.get('standoff', 0):.2f} m tilt {factors.get('tilt_deg', 0):.0f} "
              f"roll {factors.get('roll_deg', 0):.0f}")
    return [f"{title}; {bin_text.strip()}", f"{support}; {around}", camera]


def _caption_image(lines: list[str], width: int) -> np.ndarray:
    import cv2

    image = np.full((CAPTION_LINE * len(lines) + 4, width, 3), 255, np.uint8)
    for k, line in enumerate(lines):
        cv2.putText(image, line, (2, CAPTION_LINE * (k + 1)), cv2.FONT_HERSHEY_SIMPLEX, 0.36, (0, 0, 0), 1,
                    cv2.LINE_AA)
    return image


def scan_tile(points: np.ndarray, labels: np.ndarray, *, tile: int = TILE) -> np.ndarray:
    """(H, W, 3) world points and (H, W) labels -> (tile, 2 * tile + 4, 3) uint8 RGB, image rows as the camera."""
    import cv2

    from binseg.pictures import depth_to_rgb, overlay_labels, side_by_side

    height = points[..., 2]
    depth = depth_to_rgb(height, flip_y=False)
    overlay = overlay_labels(np.where(np.isfinite(height), height, np.nan), labels, flip_y=False)
    overlay[~np.isfinite(height)] = 0
    size = (tile, int(round(tile * height.shape[0] / height.shape[1])))
    images = [cv2.resize(image, size, interpolation=cv2.INTER_NEAREST) for image in (depth, overlay)]
    return side_by_side(images)


def write_contact_sheet(dataset: str | Path, out: str | Path, *, max_scans: int = 12, columns: int = 3):
    """Draw up to max_scans scans (evenly spread over the dataset) into the PNG `out`; returns (path, count)."""
    from binseg.io.layout import list_scan_dirs, read_dataset_info, read_scan
    from binseg.pictures import write_png
    from binseg.types import IGNORE

    dataset = Path(dataset)
    if not dataset.is_dir():
        raise FileNotFoundError(f"dataset folder not found: {dataset}")
    read_dataset_info(dataset)
    if isinstance(max_scans, bool) or int(max_scans) != max_scans or max_scans < 1:
        raise InputError(f"max scans must be a positive integer, got {max_scans!r}")
    folders = list_scan_dirs(dataset)
    if not folders:
        raise InputError(f"dataset {dataset} holds no complete scan yet")
    picks = sorted({int(i) for i in np.linspace(0, len(folders) - 1, min(max_scans, len(folders)))})
    tiles = []
    for index in picks:
        scan = read_scan(folders[index])
        points = scan.points if scan.points.ndim == 3 else scan.points.reshape(1, -1, 3)
        labels = scan.labels if scan.labels is not None else np.full(points.shape[:2], IGNORE, np.uint8)
        tile = scan_tile(points, labels.reshape(points.shape[:2]))
        tiles.append(np.concatenate([tile, _caption_image(scan_caption(scan.meta), tile.shape[1])]))
    height = max(t.shape[0] for t in tiles)
    width = max(t.shape[1] for t in tiles)
    rows = -(-len(tiles) // columns)
    sheet = np.full((rows * (height + 8), min(columns, len(tiles)) * (width + 8), 3), 255, np.uint8)
    for k, tile in enumerate(tiles):
        row, col = divmod(k, columns)
        sheet[row * (height + 8):row * (height + 8) + tile.shape[0], col * (width + 8):col * (width + 8) + tile.shape[1]] = tile
    path = Path(out)
    if path.suffix.lower() != ".png":
        raise InputError(f"--out must name a .png file, got {path}")
    write_png(path, sheet)
    return path, len(tiles)
