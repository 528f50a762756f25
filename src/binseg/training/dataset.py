"""Training data: dataset folders (binseg layout or the PhoXi example folder) -> scans -> core
preprocess() -> standardized frame + frame labels, cached on disk as npz so that epochs after the first
(and later runs with the same preprocessing) do not redo projection and filling; then per-sample
augmentation (rotation, scaling, flips, crops, depth noise, dropout) on the frames.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from binseg._checks import FrameFitError, InputError
from binseg.config import WIDE_VIEW_MARGIN, PreprocessConfig
from binseg.io import layout
from binseg.io.atomic import atomic_write_npz
from binseg.types import IGNORE, PointCloud

log = logging.getLogger(__name__)

#: Bump when the cached arrays change meaning, so that old caches are not reused (2: padding_value added,
#: spike removal before filling; 3: bin-view frames turned along the bin, as segment frames them).
CACHE_VERSION = 3


@dataclass(frozen=True, eq=False)
class ScanSource:
    """One scan of one dataset, read lazily. key : "<dataset folder name>/<scan name>"."""

    key: str
    identity: str
    read: Callable[[], layout.Scan]
    folder: Path | None = None  # the scan folder of a binseg dataset; None for scans read at listing time


def list_scan_sources(datasets: list[Path]) -> list[ScanSource]:
    """Every complete scan of the given dataset folders, in order; raises InputError for an empty one."""
    if not datasets:
        raise InputError("data must name at least one dataset folder, got none")
    sources: list[ScanSource] = []
    for dataset in (Path(d) for d in datasets):
        if not dataset.exists():
            raise FileNotFoundError(f"dataset not found: {dataset}")
        if layout.is_phoxi_folder(dataset) and not layout.dataset_json_path(dataset).is_file():
            for scan in layout.read_phoxi_scans(dataset):  # three small scans: read now
                digest = hashlib.sha256(scan.points.tobytes())
                digest.update(b"" if scan.labels is None else scan.labels.tobytes())
                sources.append(ScanSource(f"{dataset.name}/{scan.name}", digest.hexdigest(),
                                          (lambda scan=scan: scan)))
            continue
        layout.read_dataset_info(dataset)
        folders = layout.list_scan_dirs(dataset)
        if not folders:
            raise InputError(f"dataset {dataset} holds no complete scan (scans/NNNNNN/scan.json); "
                             "simulate or record scans first")
        for folder in folders:
            stat = layout.cloud_path(folder).stat()
            identity = f"{folder.resolve()}:{stat.st_size}:{stat.st_mtime_ns}"
            sources.append(ScanSource(f"{dataset.name}/{folder.name}", identity,
                                      (lambda folder=folder: layout.read_scan(folder)), folder))
    return sources


#: Floor shown around the bin in training scans, metres beyond the scan's roi_xy (None: the whole view).
#: Half the scans keep the roi itself, as validation and evaluation do; the rest teach the network that a
#: wide floor around the bin (a table, the cell floor) is background too, as in uncropped real scans.
CONTEXT_MARGINS = (0.0, 0.0, 0.15, None)
#: The same for uncropped scans (no roi_xy) of a simulated bin, around the bin's outer footprint
#: (bin_roi_xy): half keep the whole view, as the sensor gives it; the rest a located bin's surroundings.
UNCROPPED_CONTEXT_MARGINS = (None, None, 0.05, 0.3)


def vary_context(sources: list[ScanSource], *, seed: int = 0, margins: tuple = CONTEXT_MARGINS,
                 uncropped_margins: tuple = UNCROPPED_CONTEXT_MARGINS) -> list[ScanSource]:
    """The same scans, each cropped to its roi_xy grown by a margin drawn (seeded) from margins; an uncropped
    scan of a simulated bin (bin_roi_xy but no roi_xy) draws from uncropped_margins around its bin."""
    rng = np.random.default_rng(seed)
    varied = []
    for source in sources:
        draw = int(rng.integers(len(margins)))  # the same draws as before uncropped scans existed
        if source.folder is None:
            varied.append(source)
            continue
        meta = layout.read_scan_meta(source.folder)
        uncropped = layout.scan_roi(meta) is None and layout.bin_roi(meta) is not None
        choices = uncropped_margins if uncropped else margins
        margin = choices[draw % len(choices)]
        if (margin == 0.0 and not uncropped) or (margin is None and uncropped):
            varied.append(source)
            continue

        def read(folder=source.folder, margin=margin, uncropped=uncropped):
            scan = layout.read_scan(folder, apply_roi=False)
            if margin is None:
                return scan
            return layout.crop_to_roi(scan, margin=margin, roi=layout.bin_roi(scan.meta) if uncropped else None)

        varied.append(ScanSource(source.key, f"{source.identity}:context={margin}", read, source.folder))
    return varied


def split_sources(sources: list[ScanSource], *, val_fraction: float = 0.1, seed: int = 0,
                  split_file: Path | None = None) -> tuple[list[ScanSource], list[ScanSource]]:
    """(train, val): a seeded random val_fraction of the scans (at least one), or the scans listed in
    split_file (one "<dataset>/<scan>" or "<scan>" per line) as validation."""
    if len(sources) < 2:
        raise InputError(f"training needs at least 2 scans (one for validation), got {len(sources)}")
    if split_file is not None:
        split_file = Path(split_file)
        if not split_file.is_file():
            raise FileNotFoundError(f"split file not found: {split_file}")
        wanted = {line.strip() for line in split_file.read_text().splitlines() if line.strip()}
        is_val = [s.key in wanted or s.key.split("/", 1)[1] in wanted for s in sources]
        if not any(is_val) or all(is_val):
            raise InputError(f"split file {split_file} must name some but not all of the {len(sources)} scans "
                             f"as validation, got {sum(is_val)} (e.g. write '{sources[0].key}')")
    else:
        if not 0 < val_fraction < 1:
            raise InputError(f"validation fraction must be between 0 and 1, got {val_fraction}")
        num_val = min(len(sources) - 1, max(1, round(val_fraction * len(sources))))
        chosen = set(np.random.default_rng(seed).permutation(len(sources))[:num_val].tolist())
        is_val = [index in chosen for index in range(len(sources))]
    train = [s for s, v in zip(sources, is_val) if not v]
    val = [s for s, v in zip(sources, is_val) if v]
    return train, val


def default_cache_dir() -> Path:
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "binseg" / "frames"


#: What a training frame shows: "bin", as `segment` frames the scan (the bin located in it: its roi, its floor,
#: the loss on its interior only); "whole", the whole view (too wide: the simulated bin's roi + WIDE_VIEW_MARGIN).
VIEWS = ("bin", "whole")


def cache_key(source: ScanSource, config: PreprocessConfig, view: str = "whole", prior=None) -> str:
    # The cached frame is the height channel; the slope is computed per sample after augmentation, so both
    # arms of a with/without-slope comparison share one cache.
    preprocess = config.to_json()
    preprocess.pop("input_channels", None)
    record = {"version": CACHE_VERSION, "scan": source.identity, "preprocess": preprocess}
    if view != "whole":  # "whole" keeps the keys of caches written before views existed
        record["view"] = view
    if uses_detection(config, view):
        # The frame follows the bin detection (its roi, interior and floor): a detection that changes makes
        # new frames, not stale ones found under the old key.
        from binseg.localization.bin import DETECTION_VERSION

        record["detection"] = DETECTION_VERSION
    if prior is not None:  # the frame then carries the prior's cells (bias aside: it is not in the frame)
        record["prior"] = [prior.min_height, prior.noise_sigmas]
    return hashlib.sha256(json.dumps(record, sort_keys=True).encode()).hexdigest()[:32]


def uses_detection(config: PreprocessConfig, view: str) -> bool:
    """Whether a training frame depends on the scan's bin detection: the bin view, and the floor input."""
    return view == "bin" or config.height_input == "floor"


def prepare_frame(source: ScanSource, config: PreprocessConfig, cache_dir: Path, *, view: str = "whole",
                  prior=None) -> Path:
    """The cached npz (frame (s, s) float32, labels (s, s) uint8, is_grid (s, s) bool, padding_value () float32:
    the frame's value on padding; pixel_size and scale_m () float64: the grid's metres per pixel and the frame's
    metres per unit, which the slope channel needs) of one scan, framed as view says (VIEWS). With prior (a
    binseg.height_prior.HeightPrior, view "bin"), also prior (s, s) bool: its cells in the frame, as segment
    finds them (none where no bin was located)."""
    if view not in VIEWS:
        raise InputError(f"training view must be one of {', '.join(VIEWS)}, got {view!r}")
    if prior is not None and view != "bin":
        raise InputError("training with the height prior's vote needs the bin view (--view bin): the prior lives "
                         "inside the located bin")
    path = Path(cache_dir) / f"{cache_key(source, config, view, prior)}.npz"
    if path.is_file():
        validity = _frame_file_validity(path, config.frame_size, with_prior=prior is not None)
        if validity == "valid" or (validity == "without scales" and config.input_channels == ("height",)):
            return path
        if validity == "without scales":
            # Written before the slope channel existed: the frame is right, but its pixel size is not stored.
            log.info("frame cache entry %s lacks the pixel size the slope channel needs; rebuilding it", path)
        else:
            # A torn or foreign cache entry (disk full, another tool, a bit flip) is rebuilt, never trusted:
            # the cache must not turn one bad write into a failure of every later run.
            log.warning("frame cache entry %s is damaged; rebuilding it from %s", path, source.key)
        path.unlink(missing_ok=True)
    scan = source.read()
    if scan.labels is None:
        raise InputError(f"scan {source.key} has no labels; training needs labelled scans "
                         "(simulated, auto-labelled or corrected)")
    detection = locate_bin_of(scan) if uses_detection(config, view) else None
    framed = _preprocess_bin_view(scan, config, detection) if view == "bin" and detection is not None else None
    if framed is None:
        prepared = _preprocess_whole_view(scan, config, None if detection is None else detection.floor_plane)
    else:
        prepared, detection = framed  # the detection in the frame's own (turned) coordinates
    if not (prepared.frame_labels != IGNORE).any():
        raise InputError(f"scan {source.key} has no labelled pixel in its frame (all labels unknown)")
    extra = {}
    if prior is not None:
        from binseg.pipeline import frame_height_prior

        cells = frame_height_prior(prepared, detection, prior) if framed is not None else None
        extra["prior"] = np.zeros(prepared.is_grid.shape, bool) if cells is None else cells
    atomic_write_npz(path, compress=False, frame=prepared.network_input, labels=prepared.frame_labels,
                     is_grid=prepared.is_grid, padding_value=np.float32(prepared.padding_value),
                     pixel_size=np.float64(prepared.depth_map.grid.pixel_size),
                     scale_m=np.float64(prepared.height_reference["scale_m"]), **extra)
    return path


def _preprocess_whole_view(scan: layout.Scan, config: PreprocessConfig, floor_plane: np.ndarray | None):
    """The whole view (too wide for the frame: the simulated bin's roi + WIDE_VIEW_MARGIN), heights from
    floor_plane for the "floor" input."""
    from binseg.pipeline import preprocess

    try:
        return preprocess(PointCloud(scan.flat_points, labels=scan.flat_labels), config, floor_plane=floor_plane)
    except FrameFitError:
        if layout.bin_roi(scan.meta) is None:
            raise
        scan = layout.crop_to_roi(scan, margin=WIDE_VIEW_MARGIN, roi=layout.bin_roi(scan.meta))
        return preprocess(PointCloud(scan.flat_points, labels=scan.flat_labels), config, floor_plane=floor_plane)


def _preprocess_bin_view(scan: layout.Scan, config: PreprocessConfig, detection):
    """The scan framed as `segment` frames it (binseg.pipeline.segment_cloud with the located bin, `detection`, as
    region): the grid covers the bin's roi, the heights are measured from its floor, and every point outside its
    interior is IGNORE, since segment labels those background whatever the network says (training on them
    taught the network that what is high or wide is background, the table and walls around the bin), the scan turned
    so that the bin lies along the grid (binseg.projection.turn). (Preprocessed, the detection in its turned frame),
    or None when its roi does not fit the frame: the caller frames the whole view then."""
    from dataclasses import replace

    from binseg.pipeline import preprocess
    from binseg.projection.turn import bin_turn

    labels, points = scan.flat_labels, scan.flat_points
    if labels is not None:
        outside = ~detection.interior_mask(points)
        labels = np.where(outside, np.uint8(IGNORE), labels).astype(labels.dtype)
    turn = bin_turn(detection)  # segment turns the scan so that the bin lies along the grid (projection.turn)
    if turn is not None:
        points, detection = turn.points(points), turn.region(detection)
    try:
        return preprocess(PointCloud(points, labels=labels), replace(config, roi=tuple(detection.roi)),
                          floor_plane=detection.floor_plane), detection
    except FrameFitError:
        return None


def locate_bin_of(scan):
    """The bin that `segment` would locate in this scan (the same detector on the same points, so that training
    sees the frame and the floor input as inference does, errors included), or None when no bin is found."""
    from binseg.localization import locate_bin

    return locate_bin(scan.points)



#: The arrays of a frame cache entry and their dtypes; _SCALES joined them with the slope channel (entries
#: written before lack them and serve the height channel alone).
_FRAME_ARRAYS = {"frame": np.float32, "labels": np.uint8, "is_grid": np.bool_, "padding_value": np.float32}
_SCALES = {"pixel_size": np.float64, "scale_m": np.float64}


def _frame_file_validity(path: Path, frame_size: int, *, with_prior: bool = False) -> str:
    """"valid", "without scales" (whole, but written before _SCALES were stored) or "damaged": whether a cache
    entry holds whole frame / labels / is_grid arrays of the configured frame size (it is read fully, so the
    zip's CRC checks every byte)."""
    from binseg.io.npz import DamagedFileError, read_npz

    try:
        arrays = read_npz(path)
    except DamagedFileError:
        return "damaged"
    prior = {"prior": np.bool_} if with_prior else {}
    planes = ("frame", "labels", "is_grid", "prior")
    for expected, validity in (({**_FRAME_ARRAYS, **_SCALES, **prior}, "valid"),
                               ({**_FRAME_ARRAYS, **prior}, "without scales")):
        if set(arrays) == set(expected) and all(
                arrays[name].shape == ((frame_size, frame_size) if name in planes else ())
                and arrays[name].dtype == dtype for name, dtype in expected.items()):
            return validity
    return "damaged"


def prepare_frames(sources: list[ScanSource], config: PreprocessConfig, cache_dir: Path | None = None, *,
                   progress: bool = True, description: str = "frames", view: str = "whole", prior=None) -> list[Path]:
    """Cached frames of all sources (computed once, with a progress bar), framed as view says (VIEWS); with
    prior, each holds its cells too (prepare_frame)."""
    from tqdm import tqdm

    cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    return [prepare_frame(source, config, cache_dir, view=view, prior=prior)
            for source in tqdm(sources, desc=f"preprocessing {description}", unit="scan", disable=not progress)]


@dataclass(frozen=True)
class Augmentation:
    """Random changes per sample (all off: identity). Angles in degrees; noise in standardized units
    (1 = one standard deviation of the scan's heights); dropout is the largest fraction of pixels replaced
    by their 5x5 median, the look of a hole that blur-k filling closed."""

    rotate: bool = True
    scale: float = 0.1
    flip: bool = True
    noise_std: float = 0.02
    dropout: float = 0.02
    #: heights times a log-uniform factor in [1 / (1 + gain), 1 + gain]: a real cell's walls, table and
    #: parts give another height spread than the simulated bins, so standardization differs.
    gain: float = 0.0
    #: a plane added to the heights, at most this many standardized units from frame centre to edge: real
    #: bins stand tilted in the world frame (the PhoXi scans: 2.4 %, about 0.2 std across the bin).
    tilt: float = 0.0


NO_AUGMENTATION = Augmentation(rotate=False, scale=0.0, flip=False, noise_std=0.0, dropout=0.0, gain=0.0, tilt=0.0)


def augment_frame(frame: np.ndarray, labels: np.ndarray, is_grid: np.ndarray, rng: np.random.Generator,
                  augmentation: Augmentation, *, padding_value: float = 0.0,
                  padding_label: int = IGNORE) -> tuple[np.ndarray, np.ndarray]:
    """(s, s) float32 frame, (s, s) uint8 labels, (s, s) bool grid -> augmented (frame, labels).

    Padding, and whatever a rotation or scaling brings in from beyond the frame, is exactly padding_value
    (the frame's value on padding, as at inference) with padding_label.
    """
    frame, labels, _, _ = _augment(frame, labels, is_grid, rng, augmentation, padding_value=padding_value,
                                   padding_label=padding_label, with_slope_mask=False)
    return frame, labels


def augment_frame_and_grid(frame: np.ndarray, labels: np.ndarray, is_grid: np.ndarray, rng: np.random.Generator,
                           augmentation: Augmentation, *, padding_value: float = 0.0,
                           padding_label: int = IGNORE, extra: np.ndarray | None = None):
    """augment_frame (the same draws, the same frame and labels), the slope channel's (s, s) bool mask: the
    grid pixels moved as the frame was, less those a rotation or scaling interpolated from padding too (the slope
    would call that blend a wall), and the zoom drawn: an augmented pixel spans pixel_size / zoom metres. With
    extra ((s, s) bool, e.g. the height prior's cells), it is moved as the labels are and returned fifth."""
    return _augment(frame, labels, is_grid, rng, augmentation, padding_value=padding_value,
                    padding_label=padding_label, with_slope_mask=True, extra=extra)


def _augment(frame, labels, is_grid, rng, augmentation, *, padding_value, padding_label, with_slope_mask,
             extra=None):
    """augment_frame's work; the slope mask (None unless asked: it costs one more warp) comes third, the zoom
    fourth, and `extra` moved as the labels are (False where padding came in) fifth when given. The random draws
    do not depend on `extra`."""
    size = frame.shape[0]
    frame = frame.copy()
    if augmentation.dropout > 0:
        fraction = rng.uniform(0, augmentation.dropout)
        holes = (rng.random(frame.shape) < fraction) & is_grid
        frame[holes] = cv2.medianBlur(frame, 5)[holes]
    if augmentation.noise_std > 0:
        frame += (rng.normal(0, rng.uniform(0, augmentation.noise_std), frame.shape) * is_grid).astype(np.float32)
    if augmentation.gain > 0:
        frame = np.where(is_grid, frame * np.float32(np.exp(rng.uniform(-1, 1) * np.log1p(augmentation.gain))),
                         frame).astype(np.float32)
    if augmentation.tilt > 0:
        ramp = (np.arange(size, dtype=np.float32) - (size - 1) / 2) / (size / 2)
        slope_row, slope_col = rng.uniform(-augmentation.tilt, augmentation.tilt, size=2).astype(np.float32)
        frame += (slope_row * ramp[:, None] + slope_col * ramp[None, :]) * is_grid
    angle = rng.uniform(-180, 180) if augmentation.rotate else 0.0
    scale = rng.uniform(1 - augmentation.scale, 1 + augmentation.scale) if augmentation.scale > 0 else 1.0
    if angle != 0.0 or scale != 1.0:
        matrix = cv2.getRotationMatrix2D(((size - 1) / 2, (size - 1) / 2), angle, scale)
        frame = cv2.warpAffine(frame, matrix, (size, size), flags=cv2.INTER_LINEAR, borderValue=0)
        labels = cv2.warpAffine(labels, matrix, (size, size), flags=cv2.INTER_NEAREST, borderValue=IGNORE)
        inside = cv2.warpAffine(is_grid.astype(np.float32), matrix, (size, size), flags=cv2.INTER_LINEAR,
                                borderValue=0) if with_slope_mask else None
        is_grid = cv2.warpAffine(is_grid.astype(np.uint8), matrix, (size, size), flags=cv2.INTER_NEAREST,
                                 borderValue=0).astype(bool)
        if extra is not None:
            extra = cv2.warpAffine(extra.astype(np.uint8), matrix, (size, size), flags=cv2.INTER_NEAREST,
                                   borderValue=0).astype(bool) & is_grid
        frame = np.where(is_grid, frame, np.float32(padding_value)).astype(np.float32)
        labels = np.where(is_grid, labels, padding_label).astype(np.uint8)
        if with_slope_mask:
            is_grid = is_grid & (inside > 1 - 1e-3)
    if augmentation.flip:
        if rng.random() < 0.5:
            frame, labels, is_grid = frame[:, ::-1], labels[:, ::-1], is_grid[:, ::-1]
            extra = None if extra is None else extra[:, ::-1]
        if rng.random() < 0.5:
            frame, labels, is_grid = frame[::-1], labels[::-1], is_grid[::-1]
            extra = None if extra is None else extra[::-1]
    slope_mask = np.ascontiguousarray(is_grid) if with_slope_mask else None
    if extra is not None:
        return (np.ascontiguousarray(frame), np.ascontiguousarray(labels), slope_mask, float(scale),
                np.ascontiguousarray(extra))
    return np.ascontiguousarray(frame), np.ascontiguousarray(labels), slope_mask, float(scale)


def random_crop(frame: np.ndarray, labels: np.ndarray, crop_size: int, rng: np.random.Generator,
                tries: int = 4, extra: np.ndarray | None = None):
    """A crop_size x crop_size window of a (s, s) or (C, s, s) frame and its (s, s) labels, redrawn (a few times)
    while it holds no labelled pixel; with extra ((s, s)), its window comes third."""
    size = labels.shape[0]
    for _ in range(tries):
        row, col = rng.integers(0, size - crop_size + 1, size=2)
        window = labels[row:row + crop_size, col:col + crop_size]
        if (window != IGNORE).any():
            break
    if extra is not None:
        return (frame[..., row:row + crop_size, col:col + crop_size], window,
                extra[row:row + crop_size, col:col + crop_size])
    return frame[..., row:row + crop_size, col:col + crop_size], window


class FrameDataset:
    """A torch-style dataset over cached frames: item -> ((C, c, c) float32 tensor, (c, c) int64 tensor).

    Each item draws its randomness from (seed, epoch, index) so runs are reproducible and workers differ.
    padding_label : the label of the padding: IGNORE (left out of the loss) or BACKGROUND (the paper).
    input_channels : PreprocessConfig.input_channels; the slope is computed from the augmented heights (a
        tilt or gain changes it as it would change a real scan's) with the scan's own pixel size.
    with_prior : the frames hold the height prior's cells (prepare_frame(prior=)); items then carry a third
        tensor, (c, c) float32, 1 on those cells, moved with the labels.
    """

    def __init__(self, paths: list[Path], *, augmentation: Augmentation = NO_AUGMENTATION,
                 crop_size: int | None = None, seed: int = 0, padding_label: int = IGNORE,
                 input_channels: tuple[str, ...] = ("height",), with_prior: bool = False):
        from binseg.framing import check_input_channels

        self.input_channels = check_input_channels(input_channels)
        self.paths = list(paths)
        self.augmentation = augmentation
        self.crop_size = crop_size
        self.seed = seed
        self.padding_label = padding_label
        self.with_prior = bool(with_prior)
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.paths)

    def __getitem__(self, index: int):
        import torch

        from binseg.framing import frame_channels

        with_slope = self.input_channels != ("height",)
        with np.load(self.paths[index]) as archive:
            frame, labels, is_grid = archive["frame"], archive["labels"], archive["is_grid"]
            prior = archive["prior"] if self.with_prior else None
            padding_value = float(archive["padding_value"])
            scales = {"pixel_size": float(archive["pixel_size"]), "metres_per_unit": float(archive["scale_m"])} \
                if with_slope else {"pixel_size": 1.0, "metres_per_unit": 1.0}
        rng = np.random.default_rng((self.seed, self.epoch, index))
        if self.padding_label != IGNORE:
            labels = np.where(is_grid, labels, self.padding_label).astype(np.uint8)
        if self.augmentation != NO_AUGMENTATION and (with_slope or prior is not None):
            frame, labels, is_grid, zoom, *moved = augment_frame_and_grid(
                frame, labels, is_grid, rng, self.augmentation, padding_value=padding_value,
                padding_label=self.padding_label, extra=prior)
            prior = moved[0] if moved else None
            # A zoomed frame's pixels span less ground: the slope must be taken over the metres they now span.
            scales["pixel_size"] /= zoom
        elif self.augmentation != NO_AUGMENTATION:
            frame, labels = augment_frame(frame, labels, is_grid, rng, self.augmentation, padding_value=padding_value,
                                          padding_label=self.padding_label)
        channels = frame_channels(frame, is_grid, self.input_channels, **scales)
        if self.crop_size and self.crop_size < frame.shape[0]:
            channels, labels, *cropped = random_crop(channels, labels, self.crop_size, rng, extra=prior)
            prior = cropped[0] if cropped else None
        item = (torch.from_numpy(np.ascontiguousarray(channels)),
                torch.from_numpy(np.ascontiguousarray(labels).astype(np.int64)))
        if prior is None:
            return item
        return item + (torch.from_numpy(np.ascontiguousarray(prior).astype(np.float32)),)


def summarize_sources(sources: list[ScanSource]) -> dict:
    """{"num_scans": n, "datasets": {name: count}} for the checkpoint's training summary."""
    counts: dict[str, int] = {}
    for source in sources:
        name = source.key.split("/", 1)[0]
        counts[name] = counts.get(name, 0) + 1
    return {"num_scans": len(sources), "datasets": counts}
