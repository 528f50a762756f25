"""The dataset folder spec (BOP-like), shared by the simulator, auto-labelling, training and evaluation.

    <dataset>/
      dataset.json            {"format": "binseg-dataset", "format_version": 1, "name", "source": "sim"|"real",
                               "classes": ["background", "workpiece"], "semantic_classes": {...}, ...}
      scans/000000/           6-digit zero-padded scan ids
        cloud.npz             points (H, W, 3) organized or (N, 3) float32, metres, world frame (z up),
                              NaN = no return; labels same leading shape uint8 (0 background, 1 workpiece,
                              255 unknown); optional semantic uint8 (0 none, 1 floor, 2 bin, 3 workpiece)
                              and instances uint16 (0 = no part, k = part k)
        scan.json             label_source "sim"|"auto"|"manual", camera intrinsics + T_world_from_cam,
                              part poses T_world_from_part, scene metadata, optional roi_xy [x_min, x_max,
                              y_min, y_max] (metres: the bin; read_scan treats points outside as missing,
                              so training and evaluation see the bin only). Written LAST: a scan folder
                              without scan.json is incomplete and is redone or ignored.
        depth.png, labels.png optional pictures (uint16 camera depth in mm; labels 0/1/255)
        label_map_auto.npz    auto-labelling's labelled depth map; label_map_manual.npz the corrected one
      empty_bins/<bin_id>/cloud.npz   merged empty-bin reference of auto-labelling
      splits/train.txt ...    optional, one scan id per line

Also reads the gqcnn/Dex-Net PhoXi example layout (depth_i.npy, segmask_i.png, phoxi.intr, *.tf) as a
dataset of organized scans with automatic labels, so `evaluate` runs on real scans unchanged.
All path building lives here.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from binseg._checks import InputError
from binseg.io.atomic import atomic_write_json, atomic_write_npz
from binseg.io.npz import read_npz
from binseg.types import BACKGROUND, CLASS_NAMES, IGNORE, SEMANTIC_CLASSES, WORKPIECE, PointCloud

FORMAT_NAME = "binseg-dataset"
FORMAT_VERSION = 1
LABEL_SOURCES = ("sim", "auto", "manual")
SCANS_FOLDER = "scans"
SPLITS_FOLDER = "splits"
EMPTY_BINS_FOLDER = "empty_bins"

#: What `binseg project` writes into its --out folder.
PROJECT_FILES = {"depth": "depth.png", "preview": "preview.png", "frame": "frame.npy", "summary": "projection.json",
                 "slope": "slope.npy"}  # slope.npy only with --input-channels height,slope
#: What `binseg segment` writes per scan (and `binseg demo` into its folder, with DEMO_TRUTH_FILE).
SEGMENT_FILES = {"workpiece": "workpiece.ply", "background": "background.ply", "labels": "labels.npy",
                 "mask": "mask.png", "overlay": "overlay.png", "report": "report.json"}
DEMO_TRUTH_FILE = "truth_vs_prediction.png"


def dataset_json_path(dataset: Path) -> Path:
    return Path(dataset) / "dataset.json"


def scans_root(dataset: Path) -> Path:
    return Path(dataset) / SCANS_FOLDER


def scan_dir(dataset: Path, scan_id: int) -> Path:
    return scans_root(dataset) / f"{int(scan_id):06d}"


def cloud_path(scan_folder: Path) -> Path:
    return Path(scan_folder) / "cloud.npz"


def depth_png_path(scan_folder: Path) -> Path:
    return Path(scan_folder) / "depth.png"


def labels_png_path(scan_folder: Path) -> Path:
    return Path(scan_folder) / "labels.png"


LABEL_MAP_SOURCES = ("auto", "manual")


def empty_bin_cloud_path(dataset: Path, bin_id: str) -> Path:
    """The merged empty-bin reference of auto-labelling: points (M, 3) float32."""
    return cloud_path(Path(dataset) / EMPTY_BINS_FOLDER / bin_id)


def label_map_path(scan_folder: Path, source: str) -> Path:
    """A scan's labelled depth map: 'auto' (auto-labelling, kept when corrected) or 'manual' (label editor)."""
    if source not in LABEL_MAP_SOURCES:
        raise InputError(f"label map source must be one of {', '.join(LABEL_MAP_SOURCES)}, got {source!r}")
    return Path(scan_folder) / f"label_map_{source}.npz"


def scan_json_path(scan_folder: Path) -> Path:
    return Path(scan_folder) / "scan.json"


def split_path(dataset: Path, split: str) -> Path:
    return Path(dataset) / SPLITS_FOLDER / f"{split}.txt"


@dataclass(eq=False)
class Scan:
    """One labelled scan as it travels from disk to training/evaluation.

    points : (H, W, 3) or (N, 3) float32, metres, world frame (z up); NaN = no return.
    labels : same leading shape, uint8 BACKGROUND / WORKPIECE / IGNORE, or None.
    """

    points: np.ndarray
    labels: np.ndarray | None = None
    semantic: np.ndarray | None = None
    instances: np.ndarray | None = None
    meta: dict = field(default_factory=dict)
    name: str = ""

    @property
    def flat_points(self) -> np.ndarray:
        return self.points.reshape(-1, 3)

    @property
    def flat_labels(self) -> np.ndarray | None:
        return None if self.labels is None else self.labels.reshape(-1)

    @property
    def organized_shape(self) -> tuple[int, int] | None:
        return tuple(self.points.shape[:2]) if self.points.ndim == 3 else None

    def to_cloud(self) -> PointCloud:
        """The scan's points and labels as the pipeline's PointCloud (flat, organized shape kept)."""
        return PointCloud(self.flat_points, organized_shape=self.organized_shape, labels=self.flat_labels)


def write_dataset_info(dataset: Path, info: dict) -> Path:
    record = {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, "classes": list(CLASS_NAMES),
              "label_values": {"background": BACKGROUND, "workpiece": WORKPIECE, "ignore": IGNORE},
              "semantic_classes": {str(k): v for k, v in SEMANTIC_CLASSES.items()}}
    record.update(info)
    return atomic_write_json(dataset_json_path(dataset), record)


def read_dataset_info(dataset: Path) -> dict:
    path = dataset_json_path(dataset)
    if not path.is_file():
        raise InputError(f"{dataset} is not a binseg dataset: it has no dataset.json; give a folder written by "
                         "`binseg simulate` or `binseg autolabel`")
    try:
        info = json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise InputError(f"{path} is not valid JSON ({error}); the dataset is damaged")
    if info.get("format") != FORMAT_NAME:
        raise InputError(f"{path} must declare format '{FORMAT_NAME}', got {info.get('format')!r}")
    return info


def write_scan(dataset: Path, scan_id: int, scan: Scan, *, compress: bool = True) -> Path:
    """Write one scan atomically, file by file, scan.json last (the completion marker)."""
    folder = scan_dir(dataset, scan_id)
    arrays = {"points": scan.points.astype(np.float32)}
    for name in ("labels", "semantic", "instances"):
        value = getattr(scan, name)
        if value is not None:
            if value.shape != scan.points.shape[:-1]:
                raise InputError(f"scan {name} shape {value.shape} does not match points {scan.points.shape[:-1]}")
            arrays[name] = value
    atomic_write_npz(cloud_path(folder), compress=compress, **arrays)
    atomic_write_json(scan_json_path(folder), scan.meta)
    return folder


def is_scan_complete(dataset: Path, scan_id: int) -> bool:
    folder = scan_dir(dataset, scan_id)
    return scan_json_path(folder).is_file() and cloud_path(folder).is_file()


def scan_roi(meta: dict) -> tuple[float, float, float, float] | None:
    """The scan's region of interest (x_min, x_max, y_min, y_max), metres, world frame, or None."""
    roi = meta.get("roi_xy")
    if roi is None:
        return None
    if len(roi) != 4 or not (roi[1] > roi[0] and roi[3] > roi[2]):
        raise InputError(f"scan roi_xy must be [x_min, x_max, y_min, y_max] with max > min, got {roi}")
    return tuple(float(v) for v in roi)


def bin_roi(meta: dict) -> tuple[float, float, float, float] | None:
    """The simulated bin's outer footprint (x_min, x_max, y_min, y_max), metres, which the simulator records
    (bin_roi_xy) also in uncropped scans; None for other scans."""
    roi = meta.get("bin_roi_xy")
    if roi is None or len(roi) != 4 or not (roi[1] > roi[0] and roi[3] > roi[2]):
        return None
    return tuple(float(v) for v in roi)


def crop_to_roi(scan: Scan, *, margin: float = 0.0, roi: tuple[float, float, float, float] | None = None) -> Scan:
    """Points outside the scan's roi_xy (or the roi given) grown by margin metres become missing (NaN) with
    label IGNORE; a scan without roi_xy (and no roi given) is unchanged."""
    roi = scan_roi(scan.meta) if roi is None else roi
    if roi is None:
        return scan
    roi = (roi[0] - margin, roi[1] + margin, roi[2] - margin, roi[3] + margin)
    x, y = scan.points[..., 0], scan.points[..., 1]
    with np.errstate(invalid="ignore"):
        outside = ~((x >= roi[0]) & (x <= roi[1]) & (y >= roi[2]) & (y <= roi[3]))
    if not outside.any():
        return scan
    points = scan.points.copy()
    points[outside] = np.nan
    labels = None
    if scan.labels is not None:
        labels = scan.labels.copy()
        labels[outside] = IGNORE
    return Scan(points=points, labels=labels, semantic=scan.semantic, instances=scan.instances, meta=scan.meta,
                name=scan.name)


def read_scan_meta(scan_folder: Path) -> dict:
    """The scan.json of one scan folder (a damaged one is refused as read_scan refuses it)."""
    path = scan_json_path(Path(scan_folder))
    try:
        meta = json.loads(path.read_text())
    except (ValueError, OSError) as error:
        raise InputError(f"scan {scan_folder} is damaged: {path.name} is not JSON ({error}); delete the "
                         "scan folder and regenerate it")
    if not isinstance(meta, dict):
        raise InputError(f"scan {scan_folder} is damaged: {path.name} must hold a JSON object, got "
                         f"{type(meta).__name__}; delete the scan folder and regenerate it")
    return meta


def read_scan(scan_folder: Path, *, apply_roi: bool = True) -> Scan:
    """One scan. With apply_roi (the default for training and evaluation), points outside the scan's
    roi_xy are missing; apply_roi=False gives the file's content unchanged (for tools that rewrite it)."""
    scan_folder = Path(scan_folder)
    meta_path, npz_path = scan_json_path(scan_folder), cloud_path(scan_folder)
    if not meta_path.is_file() or not npz_path.is_file():
        raise InputError(f"scan {scan_folder} is incomplete: it needs cloud.npz and scan.json")
    meta = read_scan_meta(scan_folder)
    arrays = read_npz(npz_path, what="scan file", hint="delete the scan folder and regenerate it")
    if "points" not in arrays:
        raise InputError(f"{npz_path} must hold an array 'points'")
    scan = Scan(points=arrays["points"], labels=arrays.get("labels"), semantic=arrays.get("semantic"),
                instances=arrays.get("instances"), meta=meta, name=scan_folder.name)
    return crop_to_roi(scan) if apply_roi else scan


def list_scan_dirs(dataset: Path) -> list[Path]:
    """Complete scan folders of a binseg dataset, in id order."""
    root = scans_root(dataset)
    if not root.is_dir():
        return []
    return sorted(p for p in root.iterdir() if p.is_dir() and re.fullmatch(r"\d{6}", p.name)
                  and scan_json_path(p).is_file())


def read_split(dataset: Path, split: str) -> list[str] | None:
    path = split_path(dataset, split)
    if not path.is_file():
        return None
    return [line.strip() for line in path.read_text().splitlines() if line.strip()]


# --- the gqcnn / Dex-Net PhoXi example layout --------------------------------------------------------

def is_phoxi_folder(folder: Path) -> bool:
    folder = Path(folder)
    return folder.is_dir() and any(folder.glob("depth_*.npy")) and any(folder.glob("*.intr"))


def read_phoxi_scans(folder: Path) -> list[Scan]:
    """Organized world-frame scans with labels from segmask_i.png (255 = object), label_source "auto"."""
    import cv2

    from binseg.io.camera import depth_to_points, read_extrinsics, read_intrinsics
    from binseg.io.clouds import check_image_size

    folder = Path(folder)
    intrinsics = read_intrinsics(next(iter(sorted(folder.glob("*.intr")))))
    transforms = sorted(folder.glob("*.tf"))
    if not transforms:
        raise InputError(f"PhoXi folder {folder} needs a camera-to-world .tf file")
    T_world_from_cam = read_extrinsics(transforms[0])
    scans = []
    for depth_file in sorted(folder.glob("depth_*.npy"), key=lambda p: int(re.sub(r"\D", "", p.stem) or 0)):
        index = depth_file.stem.split("_", 1)[1]
        depth = np.load(depth_file, allow_pickle=False).astype(np.float32)
        depth = depth[:, :, 0] if depth.ndim == 3 else depth
        points = depth_to_points(depth, intrinsics)
        points = points.astype(np.float64) @ T_world_from_cam[:3, :3].T + T_world_from_cam[:3, 3]
        points = points.astype(np.float32).reshape(depth.shape + (3,))
        labels = None
        mask_file = folder / f"segmask_{index}.png"
        if mask_file.is_file():
            check_image_size(mask_file)
            mask = cv2.imread(str(mask_file), cv2.IMREAD_UNCHANGED)
            if mask is None or mask.shape[:2] != depth.shape:
                raise InputError(f"mask {mask_file} must be an image of the depth size {depth.shape}")
            mask = mask if mask.ndim == 2 else mask[:, :, 0]
            labels = np.where(mask > 127, WORKPIECE, BACKGROUND).astype(np.uint8)
            labels[~np.isfinite(points).all(axis=-1)] = IGNORE
        meta = {"label_source": "auto", "source": "real", "sensor": "phoxi",
                "camera": {"intrinsics": intrinsics.to_json(), "T_world_from_cam": T_world_from_cam.tolist()}}
        scans.append(Scan(points=points, labels=labels, meta=meta, name=f"phoxi_{index}"))
    return scans


def read_dataset_scans(dataset: Path, split: str | None = None) -> list[Scan]:
    """Every scan of a binseg dataset (optionally one split) or of a PhoXi example folder."""
    dataset = Path(dataset)
    if not dataset.exists():
        raise FileNotFoundError(f"dataset not found: {dataset}")
    if is_phoxi_folder(dataset) and not dataset_json_path(dataset).is_file():
        return read_phoxi_scans(dataset)
    read_dataset_info(dataset)
    folders = list_scan_dirs(dataset)
    if split is not None:
        wanted = read_split(dataset, split)
        if wanted is None:
            raise InputError(f"dataset {dataset} has no split file {split_path(dataset, split)}")
        folders = [f for f in folders if f.name in set(wanted)]
    if not folders:
        raise InputError(f"dataset {dataset} holds no complete scan (scans/NNNNNN/scan.json)")
    return [read_scan(folder) for folder in folders]
