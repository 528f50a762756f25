"""Point-cloud files in, PLY out.

read_cloud: PLY (ascii/binary), PCD (organized kept), NPY/NPZ ((N, 3), (H, W, 3) organized, or a depth
image with intrinsics), XYZ/CSV/TXT text, depth PNG (16-bit, with intrinsics), TIFF (a depth map with
intrinsics, or three float channels X, Y, Z: an organized cloud, as industrial sensors export them)
-> PointCloud in a z-up frame.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from binseg._checks import InputError, check_depth_image
from binseg.io.atomic import atomic_write_bytes
from binseg.io.npz import DAMAGED_FILE_ERRORS, read_npz
from binseg.io.camera import Intrinsics, check_transform, depth_to_points, level_transform, read_extrinsics, read_intrinsics
from binseg.types import UNITS, PointCloud

FRAMES = ("auto", "world", "camera", "level")
CLOUD_SUFFIXES = (".ply", ".pcd", ".npy", ".npz", ".xyz", ".xyzn", ".pts", ".txt", ".csv", ".png", ".tif", ".tiff")
#: Rotation by 180 degrees about the camera x axis: camera (x right, y down, z forward) -> a z-up frame
#: whose height is minus the distance along the optical axis.
T_UP_FROM_CAM = np.diag([1.0, -1.0, -1.0, 1.0])


def _unit_scale(units: str) -> float:
    if units not in UNITS:
        raise InputError(f"units must be one of {', '.join(UNITS)}, got {units!r}")
    return UNITS[units]


def _read_with_open3d(path: Path) -> tuple[np.ndarray, tuple[int, int] | None]:
    try:
        import open3d as o3d
    except ImportError as error:  # pragma: no cover - open3d is in the pinned requirements
        raise InputError(f"reading {path.suffix} files needs open3d: pip install binseg[io] ({error})")
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    if path.suffix.lower() == ".ply":
        _check_ply_complete(path)
    cloud = o3d.io.read_point_cloud(str(path), remove_nan_points=False, remove_infinite_points=False)
    points = np.asarray(cloud.points, dtype=np.float32)
    organized = None
    if path.suffix.lower() == ".pcd":
        organized = _pcd_organized_shape(path, len(points))
    if len(points) == 0 and path.stat().st_size > 0 and not _declares_zero_points(path):
        raise InputError(
            f"could not read points from {path}: the file is truncated, corrupt or not a point cloud"
        )
    return points, organized


_PLY_SIZES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2, "int16": 2, "uint16": 2,
              "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8}


def _check_ply_complete(path: Path) -> None:
    """Open3D's reader returns garbage points for a truncated PLY, so compare the declared size first."""
    with open(path, "rb") as file:
        head = file.read(65536)
    end = head.find(b"end_header")
    if not head.startswith(b"ply") or end < 0:
        raise InputError(f"{path} is not a PLY file: it has no 'ply ... end_header' header; give a PLY file, "
                         "or name the file after its real format")
    body_start = head.index(b"\n", end) + 1
    header = head[:end].decode("latin-1").splitlines()
    fmt = next((line.split()[1] for line in header if line.startswith("format ") and len(line.split()) > 1), "ascii")
    elements: list[list] = []
    for line in header:
        fields = line.split()
        if fields[:1] == ["element"]:
            if len(fields) != 3 or not fields[2].isdigit():
                raise InputError(f"{path} has a damaged PLY header: '{line.strip()}' must read 'element <name> "
                                 "<count>' with a whole-number count; re-export the file")
            elements.append([fields[1], int(fields[2]), 0])
        elif fields[:1] == ["property"] and len(fields) < 3:
            raise InputError(f"{path} has a damaged PLY header: '{line.strip()}' must read 'property <type> "
                             "<name>'; re-export the file")
        elif fields[:1] == ["property"] and elements:
            elements[-1][2] = None if fields[1] == "list" or elements[-1][2] is None else \
                elements[-1][2] + _PLY_SIZES.get(fields[1], 0)
    size = path.stat().st_size - body_start
    if fmt == "ascii":
        with open(path, "rb") as file:
            file.seek(body_start)
            lines = sum(1 for line in file if line.strip())
        needed = sum(count for _, count, _ in elements)
        vertices = next((count for name, count, _ in elements if name == "vertex"), 0)
        if lines < min(needed, vertices) or (lines < needed and elements[-1][0] == "vertex"):
            raise InputError(f"{path} is truncated: it declares {needed} rows but holds {lines}; copy or "
                             "export the file again")
        return
    expected = 0
    for name, count, row_size in elements:
        if row_size is None:
            return  # list properties (faces): sizes vary, leave it to the reader
        expected += count * row_size
    if size < expected:
        raise InputError(f"{path} is truncated: its header needs {expected} bytes of data but it holds {size}; "
                         "copy or export the file again")


def _header_text(path: Path, limit: int = 4096) -> str:
    with open(path, "rb") as file:
        return file.read(limit).decode("latin-1")


def _declares_zero_points(path: Path) -> bool:
    header = _header_text(path)
    match = re.search(r"element vertex (\d+)", header) or re.search(r"\nPOINTS (\d+)", header)
    return bool(match) and int(match.group(1)) == 0


def _pcd_organized_shape(path: Path, num_points: int) -> tuple[int, int] | None:
    header = _header_text(path)
    width = re.search(r"\nWIDTH (\d+)", header)
    height = re.search(r"\nHEIGHT (\d+)", header)
    if width and height and int(height.group(1)) > 1:
        rows, cols = int(height.group(1)), int(width.group(1))
        if rows * cols == num_points:
            return rows, cols
    return None


def _read_text(path: Path) -> np.ndarray:
    with open(path, "r", errors="replace") as file:
        sample = file.read(4096)
    delimiter = "," if sample.count(",") > sample.count(";") and "," in sample else (";" if ";" in sample else None)
    try:
        first = sample.splitlines()[0] if sample else ""
        has_header = bool(re.search(r"[A-DF-Za-df-z]", first))
        table = np.loadtxt(path, delimiter=delimiter, skiprows=int(has_header), ndmin=2, dtype=np.float64,
                           comments="#")
    except ValueError as error:
        raise InputError(f"could not read {path} as an XYZ text table ({error}); give numeric x, y, z columns "
                         "(one header line and # comments are allowed)") from None
    if table.size == 0:
        return np.zeros((0, 3), dtype=np.float32)
    if table.shape[1] < 3:
        raise InputError(f"{path} must have at least 3 columns (x, y, z), got {table.shape[1]}")
    return table[:, :3].astype(np.float32)


def _read_array_file(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """(points or depth array, per-point labels or None); a dataset scan's cloud.npz carries labels."""
    if path.suffix.lower() == ".npy":
        try:
            return np.load(path, allow_pickle=False), None
        except DAMAGED_FILE_ERRORS as error:
            raise InputError(f"could not read {path}: the file is truncated or not a NumPy file ({error}); "
                             "save the points again with numpy.save") from None
    arrays = read_npz(path, what="point-cloud file", hint="save the points again with numpy.savez")
    labels = arrays.get("labels")
    for key in ("points", "xyz", "cloud", "depth"):
        if key in arrays:
            return arrays[key], labels
    if len(arrays) == 1:
        return next(iter(arrays.values())), None
    raise InputError(f"{path} must hold an array named 'points' (or a single array), got {', '.join(arrays)}")


#: Largest image (pixels) read as a depth map or organized cloud: ten times a 5-megapixel sensor. A compressed PNG
#: or TIFF of a few kilobytes can claim gigapixels, which OpenCV would allocate before decoding.
MAX_IMAGE_PIXELS = 50_000_000


def check_image_size(path: Path) -> None:
    """Refuse a PNG or TIFF whose header claims more than MAX_IMAGE_PIXELS, before anything decodes it. The
    size is read from the header itself (PNG IHDR, the first TIFF or BigTIFF directory's ImageWidth and
    ImageLength): imaging libraries allocate the claimed size first. A header this cannot parse is left to the
    decoder, whose own error then applies."""
    with open(path, "rb") as file:
        head = file.read(16)
        size = _png_size(head, file) if head[:8] == b"\x89PNG\r\n\x1a\n" else \
            _tiff_size(head, file) if head[:2] in (b"II", b"MM") else None
    if size is not None and size[0] * size[1] > MAX_IMAGE_PIXELS:
        raise InputError(f"{path} claims a {size[0]} x {size[1]} image, more than the {MAX_IMAGE_PIXELS:,} pixels "
                         "of any depth sensor; the file is corrupt or not a scan")


def _png_size(head: bytes, file) -> tuple[int, int] | None:
    """(width, height) from a PNG's IHDR chunk, which follows the signature (head: the first 16 bytes)."""
    import struct

    chunk = head[8:16] + file.read(8)
    return struct.unpack(">II", chunk[8:16]) if chunk[4:8] == b"IHDR" and len(chunk) == 16 else None


#: TIFF field types that ImageWidth and ImageLength come in: SHORT, LONG, LONG8 (BigTIFF), as struct formats.
_TIFF_INTEGERS = {3: "H", 4: "I", 16: "Q"}


def _tiff_size(head: bytes, file) -> tuple[int, int] | None:
    """(ImageWidth, ImageLength) from the first directory of a classic (42) or BigTIFF (43) file."""
    import struct

    order = "<" if head[:2] == b"II" else ">"
    version = struct.unpack(order + "H", head[2:4])[0]
    if version not in (42, 43):
        return None
    big = version == 43
    file.seek(struct.unpack(order + "Q", head[8:16])[0] if big else struct.unpack(order + "I", head[4:8])[0])
    count_format, entry_size, value_at = (order + "Q", 20, 12) if big else (order + "H", 12, 8)
    count_bytes = file.read(struct.calcsize(count_format))
    if len(count_bytes) != struct.calcsize(count_format):
        return None
    count = min(struct.unpack(count_format, count_bytes)[0], 4096)
    entries = file.read(count * entry_size)
    found = {}
    for start in range(0, len(entries) - entry_size + 1, entry_size):
        tag, kind = struct.unpack(order + "HH", entries[start:start + 4])
        if tag in (256, 257) and kind in _TIFF_INTEGERS:
            value = entries[start + value_at:start + entry_size]
            found[tag] = struct.unpack(order + _TIFF_INTEGERS[kind], value[:struct.calcsize(_TIFF_INTEGERS[kind])])[0]
    return (found[256], found[257]) if 256 in found and 257 in found else None


def _read_tiff(path: Path, depth_scale: float) -> np.ndarray:
    """A TIFF as industrial sensors export them: a depth map (one channel: float in the file's units, or 16-bit
    counts of depth_scale) -> (H, W) float32; or an organized point cloud (three float channels X, Y, Z) ->
    (H, W, 3) float32."""
    import cv2

    check_image_size(path)
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise InputError(f"could not read {path} as a TIFF image: the file is truncated, compressed in a way OpenCV "
                         "cannot read, or not a TIFF")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim == 2 and image.dtype == np.uint16:
        return image.astype(np.float32) * np.float32(depth_scale)
    if image.ndim == 2 and np.issubdtype(image.dtype, np.floating):
        return image.astype(np.float32)
    if image.ndim == 3 and image.shape[2] == 3 and np.issubdtype(image.dtype, np.floating):
        return np.ascontiguousarray(image[:, :, ::-1], dtype=np.float32)  # OpenCV hands colour channels back BGR
    raise InputError(f"TIFF {path} must be a depth map (one float or 16-bit channel) or an organized point cloud "
                     f"(three float channels X, Y, Z), got {image.dtype} with shape {image.shape}")


def _read_depth_png(path: Path, depth_scale: float) -> np.ndarray:
    import cv2

    check_image_size(path)
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise InputError(f"could not read {path} as an image: the file is truncated or not a PNG")
    if image.dtype != np.uint16 or image.ndim != 2:
        raise InputError(
            f"depth image {path} must be a single-channel 16-bit PNG, got {image.dtype} with shape {image.shape}"
        )
    return image.astype(np.float32) * np.float32(depth_scale)


def read_cloud(
    path: str | os.PathLike,
    *,
    intrinsics: Intrinsics | str | os.PathLike | None = None,
    extrinsics: np.ndarray | str | os.PathLike | None = None,
    units: str = "m",
    frame: str = "auto",
    depth_scale: float = 0.001,
) -> PointCloud:
    """Read a point cloud or depth image and bring it into a z-up frame, metres.

    intrinsics : pinhole intrinsics (or a JSON path); needed for depth images (2-D arrays, 16-bit PNG).
    extrinsics : 4x4 camera-to-world transform T_world_from_cam (or a file path), translation in metres,
        applied after the units conversion.
    units : units of the file's coordinates (depth PNGs: of depth_scale * counts): m, cm, mm or inch.
    frame : "world" (already z up), "camera" (a camera-frame cloud looking down: distance to the sensor
        becomes height), "level" (a camera-frame cloud from a tilted sensor: as "camera", then turned so that
        the largest plane facing up is level, camera.level_transform), or "auto" (camera for depth images
        without extrinsics, world otherwise).
    depth_scale : metres per count in a 16-bit depth PNG (before units are applied use units="m").
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"input cloud not found: {path}")
    if path.is_dir():
        raise InputError(f"input {path} is a folder; give a point-cloud file ({', '.join(CLOUD_SUFFIXES)})")
    if frame not in FRAMES:
        raise InputError(f"frame must be one of {', '.join(FRAMES)}, got {frame!r}")
    scale = _unit_scale(units)
    if not (np.isfinite(depth_scale) and depth_scale > 0):
        raise InputError(f"--depth-scale must be a positive number of metres per count, got {depth_scale}; "
                         "e.g. 0.001 for millimetre depth PNGs")
    suffix = path.suffix.lower()
    if suffix not in CLOUD_SUFFIXES:
        raise InputError(
            f"unknown point-cloud file type {path.suffix or '(none)'} for {path}; "
            f"use one of {', '.join(CLOUD_SUFFIXES)}"
        )
    if path.stat().st_size == 0:
        raise InputError(f"input cloud {path} is an empty file; give a point-cloud file that holds points")
    if isinstance(intrinsics, (str, os.PathLike)):
        intrinsics = read_intrinsics(intrinsics)
    is_depth_image = False
    organized: tuple[int, int] | None = None
    labels = None
    if suffix in (".ply", ".pcd"):
        points, organized = _read_with_open3d(path)
    elif suffix in (".npy", ".npz"):
        array, labels = _read_array_file(path)
        if not np.issubdtype(array.dtype, np.number):
            raise InputError(f"{path} must hold a numeric array, got dtype {array.dtype}")
        if array.ndim == 3 and array.shape[2] == 3:
            organized = array.shape[:2]
            points = array.reshape(-1, 3)
        elif array.ndim == 2 and array.shape[1] == 3 and intrinsics is None:
            points = array
        elif array.ndim == 2 or (array.ndim == 3 and array.shape[2] == 1):
            if intrinsics is None:
                raise InputError(
                    f"{path} holds a {array.shape} array, which reads as a depth image; "
                    "give --intrinsics K.json, or save points as an (N, 3) or (H, W, 3) array"
                )
            depth = check_depth_image(array, name=str(path))
            points, organized, is_depth_image = depth_to_points(depth, intrinsics), depth.shape, True
        else:
            raise InputError(f"{path} must hold an (N, 3) or (H, W, 3) array or a depth image, got shape {array.shape}")
    elif suffix == ".png":
        if intrinsics is None:
            raise InputError(f"depth image {path} needs pinhole intrinsics: give --intrinsics K.json")
        depth = _read_depth_png(path, depth_scale)
        points, organized, is_depth_image = depth_to_points(depth, intrinsics), depth.shape, True
    elif suffix in (".tif", ".tiff"):
        image = _read_tiff(path, depth_scale)
        if image.ndim == 3:
            points, organized = image.reshape(-1, 3), image.shape[:2]
        elif intrinsics is None:
            raise InputError(f"depth image {path} needs pinhole intrinsics: give --intrinsics K.json")
        else:
            points, organized, is_depth_image = depth_to_points(image, intrinsics), image.shape, True
    else:
        points = _read_text(path)

    points = np.asarray(points, dtype=np.float32).reshape(-1, 3) * np.float32(scale)
    if organized is not None:
        # Organized sensor clouds mark missing returns with NaN or with all-zero points.
        missing = ~np.isfinite(points).all(axis=1) | (points == 0).all(axis=1)
        points[missing] = np.nan
    if len(points) == 0:
        raise InputError(f"input cloud {path} has no points; give a scan that holds points")
    valid = np.isfinite(points).all(axis=1)
    if not valid.any():
        raise InputError(f"input cloud {path} has no valid points: all {len(points)} are NaN, inf or zero; check "
                         "the scan (a frame without returns?) and give one with measured points")

    if extrinsics is not None and not isinstance(extrinsics, np.ndarray):
        extrinsics = read_extrinsics(extrinsics)
    if extrinsics is not None:
        transform = check_transform(extrinsics, "extrinsics")
        if frame in ("camera", "level"):
            raise InputError(f"give either --extrinsics (camera-to-world) or --frame {frame}, not both")
    elif frame == "camera" or (frame == "auto" and is_depth_image):
        transform = T_UP_FROM_CAM
    elif frame == "level":
        transform = level_transform(points @ T_UP_FROM_CAM[:3, :3].T) @ T_UP_FROM_CAM
    else:
        transform = None
    if transform is not None:
        points = (points.astype(np.float64) @ transform[:3, :3].T + transform[:3, 3]).astype(np.float32)
    if labels is not None:
        labels = np.asarray(labels)
        if labels.size != len(points) or labels.ndim not in (1, 2):
            raise InputError(f"{path}: labels must have one value per point ({len(points)}), got shape {labels.shape}")
        labels = labels.reshape(-1).astype(np.uint8)
    return PointCloud(points=points, organized_shape=organized, labels=labels)


def write_ply(path: str | os.PathLike, points: np.ndarray, colors: np.ndarray | None = None) -> Path:
    """Binary little-endian PLY, written atomically. points : (N, 3) float32, metres. colors : (N, 3) uint8."""
    return atomic_write_bytes(path, ply_bytes(points, colors))


def ply_bytes(points: np.ndarray, colors: np.ndarray | None = None) -> bytes:
    """Binary little-endian PLY file content.

    Hand-written (a header and one tobytes) so that the segmentation path needs no Open3D import.
    """
    points = np.ascontiguousarray(points, dtype="<f4").reshape(-1, 3)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(points)}",
              "property float x", "property float y", "property float z"]
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
        header += ["property uchar red", "property uchar green", "property uchar blue"]
    header.append("end_header")
    record = np.empty(len(points), dtype=fields)
    record["x"], record["y"], record["z"] = points[:, 0], points[:, 1], points[:, 2]
    if colors is not None:
        colors = np.asarray(colors, dtype=np.uint8).reshape(-1, 3)
        record["red"], record["green"], record["blue"] = colors[:, 0], colors[:, 1], colors[:, 2]
    return ("\n".join(header) + "\n").encode() + record.tobytes()
