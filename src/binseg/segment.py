"""Segment a scan end to end: cloud -> stages 1-4 -> network -> mask -> labels on the points, in input order.

The robot-cell API: load once, call many times on arrays, no file I/O.

    segmenter = Segmenter.load()          # the shipped default model
    labels = segmenter(points)            # (N,) or (H, W) uint8, 1 = workpiece

Every path from a cloud to labels (this API, `binseg segment`, `binseg evaluate`, `binseg demo`) runs
binseg.pipeline.segment_cloud; a Segmenter only holds the model and its preprocessing.

Bin tracking: a Segmenter that localizes keeps the last bin it detected and reuses it while a new scan still
shows that bin's rim and wall tops where they were (binseg.localization.track: about 4 ms instead of a 30-50 ms
detection); a moved, swapped or covered bin is detected again. `track_bin=False` (`segment --no-track`) detects
in every scan; evaluation always does, so that each scan is judged on its own.

Thread safety: apart from the tracked bin (behind a lock), a Segmenter is read-only after load(); segment()
allocates its own arrays, PyTorch inference in inference_mode and onnxruntime's InferenceSession.run are safe to
call from several threads. Each call already uses all cores, so threads add latency, not throughput: prefer one
Segmenter per process.

Threads: by default the network uses default_num_threads() (half the available cores, at least one): with
every core, one other busy process makes each parallel step wait for the thread that shares its core
(measured on 2 cores: median 49 -> 160 ms, worst 342 ms; one thread stays at about 60 ms; see README and
benchmarks/segment.py). Loading changes no process-wide setting. With the onnx backend, num_threads is the session's
own. With the torch backend, PyTorch has only a process-wide thread count, so num_threads is applied for
the duration of each segment() call and restored afterwards (do not mix it with other torch work running
in parallel threads of the same process).
"""

from __future__ import annotations

import contextlib
import os
import tempfile
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from binseg._checks import FrameFitError, GridSizeError, InputError
from binseg.config import WIDE_VIEW_MARGIN, PreprocessConfig
from binseg.projection.grid import PIXEL_SIZE_CHOICES
from binseg.pipeline import Segmentation, segment_cloud
from binseg.types import PointCloud

#: A scan with no bin found whose whole view needs pixels coarser than this (metres) is framed on its view centre
#: at CENTRE_PIXEL instead (Segmenter._segment_view_centre).
CENTRE_MIN_PIXEL = 0.005
CENTRE_PIXEL = 0.004

#: The model trained by `make model` and shipped inside the package.
DEFAULT_MODEL = Path(__file__).resolve().parent / "models" / "default.pt"
BACKENDS = ("auto", "torch", "onnx")

__all__ = ["Segmenter", "Segmentation", "DEFAULT_MODEL", "BACKENDS", "default_num_threads"]


def available_cores() -> int:
    """CPUs this process may run on (its affinity mask, e.g. a container's or taskset's share)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def default_num_threads() -> int:
    """binseg's thread policy for the network: half the available cores, at least one, so that up to that
    many other busy processes leave every network thread a core of its own."""
    return max(1, available_cores() // 2)


@contextlib.contextmanager
def _torch_threads(num_threads: int | None):
    """torch.set_num_threads for the duration of one call, restored after it."""
    if not num_threads:
        yield
        return
    import torch

    previous = torch.get_num_threads()
    torch.set_num_threads(num_threads)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


class Segmenter:
    """A loaded model with its preprocessing: call it on points to get labels.

    Build it with Segmenter.load(model=None | path, backend="auto" | "torch" | "onnx").
    """

    def __init__(self, predict_logits, preprocess_config: PreprocessConfig, *, info: dict, backend: str,
                 cell=None, localize: bool | None = False, decision_margin: float | None = None,
                 track_bin: bool = True, refine_edges: bool = True, height_prior: float | None = None,
                 align_grid: bool = True):
        from binseg.localization.track import BinTracker

        self._predict_logits = predict_logits
        self.preprocess_config = preprocess_config
        self.info = info
        self.backend = backend
        self.cell = _as_cell(cell)
        # None: as the model recommends (checkpoint meta "localize", set for models trained to be used so).
        self.localize = bool(info.get("localize", info.get("meta", {}).get("localize", False))
                             if localize is None else localize)
        # None: the margin the model was calibrated with (meta "decision_margin", `binseg calibrate`), else 0.
        self.decision_margin = _check_margin(
            info.get("decision_margin", info.get("meta", {}).get("decision_margin", 0.0))
            if decision_margin is None else decision_margin)
        # None: the prior the model was calibrated with (meta "height_prior_*", `binseg calibrate`), else off.
        from binseg.height_prior import HeightPrior

        self.prior = HeightPrior.from_meta(info if "height_prior_bias" in info else info.get("meta", {}), height_prior)
        self.track_bin = bool(track_bin)
        self.refine_edges = bool(refine_edges)
        self.align_grid = bool(align_grid)
        self._tracker, self._tracker_lock = BinTracker(), threading.Lock()
        from binseg.projection import warm_up

        warm_up()  # load the compiled projection kernels now (about 0.6 s, once a process), not in the first scan
        if self.localize:  # and the bin detection's (about 0.3 s more)
            from binseg.localization.bin import warm_up as warm_up_detection
            warm_up_detection()

    @classmethod
    def load(cls, model: str | os.PathLike | None = None, *, backend: str = "auto",
             num_threads: int | None = None, pixel_size_rule: str | None = None,
             roi: tuple[float, float, float, float] | None = None, cell=None,
             localize: bool | None = None, decision_margin: float | None = None,
             track_bin: bool = True, refine_edges: bool = True,
             grow_frame: tuple[float, int] | None = None, height_prior: float | None = None,
             align_grid: bool = True) -> "Segmenter":
        """Load a binseg checkpoint (.pt) or an exported .onnx model; None = the shipped default model.

        backend : "torch", "onnx" (onnxruntime on the CPU; a .pt is exported once, in memory), or "auto" (the
            default): onnx where onnxruntime is installed and the model runs there (not the patch-wise
            baseline), else torch. Segmenter.backend says which. onnx is about 1.7x faster on the network
            (README, Speed), and its labels agree with torch's on 99.95 % of points (tests/test_default_model.py).
        num_threads : CPU threads of the network (see the module docstring); None = default_num_threads().
        pixel_size_rule : override the model's rule ("auto" lets a larger bin use a coarser pixel size).
        roi : (x_min, x_max, y_min, y_max) metres: project only this box (e.g. the bin) instead of the
            cloud's robust extent; points outside get background.
        cell : the bin interior measured once from empty-bin scans (`binseg cell`): a Cell or the path of its
            cell.json. The grid covers its roi, and every point outside the interior (walls, rim, table) is
            background.
        localize : detect the bin in every scan (binseg.localization.detect_bin) and use it as the cell;
            a scan in which no bin is found is segmented whole. Ignored when a cell or roi is given.
            None (default): as the model recommends (its checkpoint's meta "localize"; the shipped model
            does, docs/MODEL.md), else off.
        decision_margin : a pixel is workpiece where its logit exceeds the background's by more than this
            (pipeline.logits_to_frame_mask). None (default): the model's calibrated margin (`binseg calibrate`),
            else 0 (argmax).
        track_bin : when localizing, reuse the last detected bin while scans still show it where it was (the
            module docstring); False detects the bin in every scan.
        refine_edges : the points of cells on the mask's edges take the label of the neighbouring cells
            nearest them in height and place (binseg.projection.edges); False: every point its cell's label.
        grow_frame : (max pixel size in metres, max frame side) for the model's rule "auto": a bin that fits the
            frame only at coarser pixels is framed at the max pixel size in a larger frame, up to that side
            (PreprocessConfig.max_pixel_size / max_frame_size; docs/MODEL.md, "Frame growth"); e.g.
            (0.004, 416) for bins over 1.15 m with the shipped model, at about 20 % more time there.
            None: the model's own setting.
        height_prior : logits added to the workpiece logit of the cells that stand clear of the located floor
            inside the bin (binseg.height_prior; docs/MODEL.md, "Height prior"); 0 turns the prior off.
            None (default): the bias the model was calibrated with (`binseg calibrate --height-priors`), else 0.
        align_grid : turn each scan about z so that its bin (located, tracked or a cell) lies along the grid's axes
            before projecting (binseg.projection.turn; docs/MODEL.md, "Turned bins"); False: the world's axes,
            as the shipped weights were trained.
        """
        _check_options(backend, num_threads)
        num_threads = num_threads or default_num_threads()
        path = Path(model) if model is not None else DEFAULT_MODEL
        if not path.is_file():
            if model is None:
                raise FileNotFoundError(f"the shipped default model is missing at {path}; reinstall binseg or "
                                        "pass --model, or rebuild it with `make model`")
            raise FileNotFoundError(f"model file not found: {path}")
        if path.suffix.lower() == ".onnx":
            backend = "onnx" if backend == "auto" else backend
            if backend != "onnx":
                raise InputError(f"model {path} is an ONNX file; use --backend onnx, or pass the .pt checkpoint")
            from binseg.network.export import OnnxModel

            runner = OnnxModel(path, num_threads=num_threads)
            if "preprocess" not in runner.info:
                raise InputError(f"ONNX model {path} was not exported by binseg: it carries no preprocessing "
                                 "metadata; export it with `binseg export`")
            config, info = runner.preprocess, dict(runner.info, path=str(path))
            predict = runner.predict_logits
        else:
            from binseg.network.checkpoint import load_checkpoint

            return cls.from_loaded(load_checkpoint(path), backend=backend, num_threads=num_threads,
                                   pixel_size_rule=pixel_size_rule, roi=roi, cell=cell, localize=localize,
                                   decision_margin=decision_margin, track_bin=track_bin,
                                   refine_edges=refine_edges, grow_frame=grow_frame, height_prior=height_prior,
                                   align_grid=align_grid)
        return cls(predict, _override(config, pixel_size_rule, roi, grow_frame), info=info, backend=backend, cell=cell,
                   localize=localize, decision_margin=decision_margin, track_bin=track_bin,
                   refine_edges=refine_edges, height_prior=height_prior, align_grid=align_grid)

    @classmethod
    def from_loaded(cls, loaded, *, backend: str = "auto", num_threads: int | None = None,
                    pixel_size_rule: str | None = None,
                    roi: tuple[float, float, float, float] | None = None, cell=None,
                    localize: bool | None = None, decision_margin: float | None = None,
                    track_bin: bool = True, refine_edges: bool = True,
                    grow_frame: tuple[float, int] | None = None, height_prior: float | None = None,
                    align_grid: bool = True) -> "Segmenter":
        """A Segmenter around a LoadedModel (binseg.network.checkpoint.load_checkpoint); options as load()."""
        _check_options(backend, num_threads)
        num_threads = num_threads or default_num_threads()
        path = loaded.path
        if backend == "auto":
            backend = _auto_backend(loaded)
        if getattr(loaded.model, "is_patchwise", False) and backend == "onnx":
            raise InputError(f"model {path} is the patch-wise baseline, which runs only with --backend torch")
        info = {"path": str(path) if path else None, "arch": loaded.arch, "hyper": loaded.hyper,
                "meta": loaded.meta, "class_names": list(loaded.class_names)}
        if backend == "onnx":
            from binseg.network.export import OnnxModel, export_onnx

            with tempfile.TemporaryDirectory() as folder:
                onnx_path = export_onnx(loaded, Path(folder) / "model.onnx")
                runner = OnnxModel(onnx_path, num_threads=num_threads)
            predict = runner.predict_logits
        else:
            from binseg.network.predict import predict_logits

            network = loaded.model

            def predict(batch):
                with _torch_threads(num_threads):
                    return predict_logits(network, batch)
        return cls(predict, _override(loaded.preprocess, pixel_size_rule, roi, grow_frame), info=info, backend=backend,
                   cell=cell, localize=localize, decision_margin=decision_margin, track_bin=track_bin,
                   refine_edges=refine_edges, height_prior=height_prior, align_grid=align_grid)

    def segment(self, points, *, region=None, track: bool | None = None) -> Segmentation:
        """Segment one cloud.

        points : (N, 3) or organized (H, W, 3) float array — metres, z up (bin floor low); NaN rows are
            missing points. Or a PointCloud.
        region : a bin interior for this scan only (a Cell or BinDetection); default: the Segmenter's cell,
            else a detection when the Segmenter localizes.
        track : reuse the tracked bin for this scan if it still matches (None: the Segmenter's track_bin);
            False detects afresh and leaves the tracked bin as it was.
        Returns a Segmentation whose labels are shaped like the input's leading dimensions ((N,) or (H, W)).
        """
        start = time.perf_counter()
        cloud, leading_shape = _as_cloud(points)
        timings = {}
        if region is None:
            region = self.cell
        config = self.preprocess_config
        imposes_interior = self.localize and config.roi is None
        located, localization = _NOT_TRIED, None
        # A model whose input is the height above the bin floor needs the floor even where the interior is not
        # imposed (--no-localize, a roi).
        if region is None and (imposes_interior or config.height_input == "floor"):
            located, localization = self._locate(cloud, self.track_bin if track is None else track)
            timings["localize"] = (time.perf_counter() - start) * 1e3
            if imposes_interior:
                region = located
        floor_plane = None  # the region's own floor serves when there is a region
        if region is None and located is not _NOT_TRIED and located is not None:
            floor_plane = located.floor_plane
        # No bin in a view too wide for fine pixels: where the camera looks (None: the whole view, as below).
        result = self._segment_view_centre(cloud, config) if imposes_interior and region is None and located is None \
            else None
        if result is None:
            result = self._segment_with(cloud, config, region, located, floor_plane)
        timings = dict(timings, **result.timings_ms, segment_total=(time.perf_counter() - start) * 1e3)
        return replace(result, labels=result.labels.reshape(leading_shape), timings_ms=timings,
                       localization=localization)

    def _segment_with(self, cloud: PointCloud, config: PreprocessConfig, region, located, floor_plane) -> Segmentation:
        """segment_cloud with the region (or the whole view), and the fallbacks of a frame the grid does not fit."""
        try:
            return segment_cloud(cloud, self._predict_logits, config, region=region, floor_plane=floor_plane,
                                 **self._decision())
        except GridSizeError as error:
            raise GridSizeError(_model_frame_message(error, config)) from None
        except FrameFitError as error:
            if region is not None and region is located:
                return self._segment_large_bin(cloud, config, located)
            if region is not None or config.roi is not None:
                raise FrameFitError(_model_frame_message(error, config)) from None
            return self._segment_wide_view(cloud, config, _located_bin(cloud) if located is _NOT_TRIED else located)

    @property
    def height_prior(self) -> float:
        """The height prior's bias in logits (0: off); self.prior holds its thresholds too."""
        return self.prior.bias

    @height_prior.setter
    def height_prior(self, bias: float) -> None:
        self.prior = replace(self.prior, bias=bias)

    def _decision(self) -> dict:
        """segment_cloud's decision options (and its grid's alignment), as this Segmenter was built with."""
        return dict(decision_margin=self.decision_margin, refine_edges=self.refine_edges, height_prior=self.prior,
                    align_grid=self.align_grid)

    def _locate(self, cloud: PointCloud, track: bool):
        """(the bin of this scan or None, "tracked" | "detected")."""
        if not track:
            return _located_bin(cloud), "detected"
        with self._tracker_lock:
            return self._tracker.locate(_as_organized(cloud))

    def forget_bin(self) -> None:
        """Drop the tracked bin (e.g. after changing the bin): the next scan detects it afresh."""
        with self._tracker_lock:
            self._tracker.reset()

    def _segment_large_bin(self, cloud: PointCloud, config: PreprocessConfig, located) -> Segmentation:
        """A located bin larger than the frame holds even at the coarsest pixel size (a detection that took a
        conveyor or a whole pallet for the bin, or a very large bin): its interior still limits the workpiece,
        and the centre of its roi is segmented at that size (the cells beyond the frame are background). Only
        a roi the user gives is refused instead, since the user can change it."""
        largest = max(PIXEL_SIZE_CHOICES)
        result = segment_cloud(cloud, self._predict_logits, replace(config, roi=tuple(located.roi), pixel_size=largest,
                                                                    pixel_size_rule="fixed"),
                               region=located, **self._decision())
        rows, cols = result.prepared.framing.frame_shape
        return replace(result, view=f"the centre {cols * largest:g} x {rows * largest:g} m of the located bin (it does "
                                    "not fit the frame)")

    def _segment_view_centre(self, cloud: PointCloud, config: PreprocessConfig) -> Segmentation | None:
        """A scan in which no bin was found, whose whole view would take pixels coarser than CENTRE_MIN_PIXEL
        (a long-range sensor that sees the room around the cell): the window of the frame's side at
        CENTRE_PIXEL around where the camera looks, where its bin is (cells beyond it are background). The network
        knows bins at 2-4 mm pixels; at 8-10 mm a bin under the room's floor and walls is a few cells across.
        None: the whole view is framed as it is."""
        from binseg.localization.bin import view_centre
        from binseg.projection.grid import fit_grid

        try:
            whole = fit_grid(cloud.points, pixel_size=config.pixel_size, frame_size=config.frame_size,
                             rule=config.pixel_size_rule, finite=cloud.is_valid)
        except (FrameFitError, GridSizeError):
            whole = None
        if whole is not None and whole.pixel_size <= CENTRE_MIN_PIXEL:
            return None
        centre = view_centre(cloud.points if cloud.organized_shape is None
                             else cloud.points.reshape(*cloud.organized_shape, 3))
        # A few cells short of the frame: the grid starts on a whole cell, so a window of exactly the frame's side
        # would need one cell more and take the next pixel size.
        half = (config.frame_size - 4) * CENTRE_PIXEL / 2
        window = (float(centre[0] - half), float(centre[0] + half), float(centre[1] - half), float(centre[1] + half))
        result = segment_cloud(cloud, self._predict_logits, replace(config, roi=window), **self._decision())
        return replace(result, view=f"the {2 * half:g} m around where the camera looks (no bin was found, and the "
                                    "whole view would take pixels coarser than "
                                    f"{CENTRE_MIN_PIXEL * 1000:g} mm)")

    def _segment_wide_view(self, cloud: PointCloud, config: PreprocessConfig, located) -> Segmentation:
        """A view wider than the frame holds (a wide sensor far away): the located bin (a BinDetection, or
        None) and WIDE_VIEW_MARGIN around it, as the model was trained on such views; without a bin, the
        centre of the view at the coarsest pixel size (cells beyond the frame are background)."""
        if located is not None:
            low = np.asarray(located.inner_polygon_xy).min(axis=0) - WIDE_VIEW_MARGIN
            high = np.asarray(located.inner_polygon_xy).max(axis=0) + WIDE_VIEW_MARGIN
            wide_roi = (float(low[0]), float(high[0]), float(low[1]), float(high[1]))
            try:
                result = segment_cloud(cloud, self._predict_logits, replace(config, roi=wide_roi),
                                       floor_plane=located.floor_plane, **self._decision())
                return replace(result, view=f"the located bin + {WIDE_VIEW_MARGIN:g} m (the whole view does not "
                                            "fit the frame)")
            except FrameFitError:
                pass
        largest = max(PIXEL_SIZE_CHOICES)
        # The frame does not grow here: the centre of a binless view is a fallback, not worth a larger network run.
        result = segment_cloud(cloud, self._predict_logits, replace(config, pixel_size=largest, pixel_size_rule="fixed",
                                                                    max_pixel_size=None, max_frame_size=None),
                               **self._decision())
        return replace(result, view=f"the centre {config.frame_size * largest:g} m of the view (it does not fit the "
                                    "frame and no bin was found)")

    def __call__(self, points) -> np.ndarray:
        """Labels only: uint8, shaped like the input's leading dimensions."""
        return self.segment(points).labels


def _as_organized(cloud: PointCloud) -> np.ndarray:
    """(H, W, 3) for an organized cloud (detect_bin then prefers the bin under the image centre), else (N, 3)."""
    if cloud.organized_shape:
        return cloud.points.reshape(tuple(cloud.organized_shape) + (3,))
    return cloud.points


#: Marks "bin localization has not run for this scan" (None means it ran and found no bin).
_NOT_TRIED = object()


def _located_bin(cloud: PointCloud):
    """The bin detected in the cloud (binseg.localization.locate_bin), or None when no bin is in view."""
    from binseg.localization import locate_bin

    return locate_bin(_as_organized(cloud))


def _model_frame_message(error: Exception, config: PreprocessConfig) -> str:
    """The grid's refusal, with what a user of a trained model can change (its own hint names --frame-size and
    --pixel-size, which belong to the model here: only its first clause, what does not fit, is kept)."""
    what = str(error).split("; ")[0]
    grows = f", growing to {config.max_frame_size}" if config.max_frame_size else ""
    return (f"{what}. The model's frame is {config.frame_size} pixels{grows} at {config.pixel_size * 1000:g} mm (rule "
            f"{config.pixel_size_rule}); crop the scan to the bin (--roi or --cell), or use a model trained with a "
            "larger frame")


def add_grow_frame_argument(parser) -> None:
    parser.add_argument("--grow-frame", nargs=2, default=None, metavar=("MAX_MM", "MAX_SIDE"),
                        help="frame growth: a bin that fits the model's frame only at pixels coarser than MAX_MM is "
                             "framed at MAX_MM in a larger frame, up to MAX_SIDE pixels (a multiple of 32), e.g. "
                             "--grow-frame 4 416 for bins over 1.15 m with the shipped model (about 20 %% more time "
                             "there; docs/MODEL.md, \"Frame growth\")")


def grow_frame_from_args(args):
    """(metres, pixels) of --grow-frame MAX_MM MAX_SIDE, or None."""
    if getattr(args, "grow_frame", None) is None:
        return None
    millimetres, side = args.grow_frame
    try:
        return float(millimetres) / 1000, int(side)
    except ValueError:
        raise InputError(f"--grow-frame takes a pixel size in mm and a frame side, got {' '.join(args.grow_frame)}") from None


def add_localize_arguments(parser) -> None:
    """--localize / --no-localize (default: as the model recommends), for segment and evaluate."""
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--localize", dest="localize", action="store_true", default=None,
                       help="detect the bin in each scan and label everything outside its interior background "
                            "(ignored with --cell or --roi; default: as the model recommends, which the shipped "
                            "model does)")
    group.add_argument("--no-localize", dest="localize", action="store_false",
                       help="segment the whole view, even with a model that recommends localization (a model "
                            "whose input is the height above the bin floor still locates the floor)")


#: Decision margins beyond this many logits would make a model call (almost) nothing, or everything, workpiece.
MAX_DECISION_MARGIN = 20.0


def _check_margin(margin) -> float:
    if isinstance(margin, bool) or not isinstance(margin, (int, float, np.integer, np.floating)) \
            or not (np.isfinite(margin) and abs(margin) <= MAX_DECISION_MARGIN):
        raise InputError(f"decision margin must be a number of logits in -{MAX_DECISION_MARGIN:g}.."
                         f"{MAX_DECISION_MARGIN:g}, got {margin!r}; calibrate the model again with `binseg calibrate`")
    return float(margin)


def add_decision_arguments(parser) -> None:
    """--decision-margin (default: the model's calibrated margin), --no-refine-edges, --no-align-grid and
    --height-prior, for segment and evaluate."""
    parser.add_argument("--decision-margin", type=float, default=None, metavar="LOGITS",
                        help="call a pixel workpiece where its logit exceeds the background's by more than this "
                             "(default: the margin the model was calibrated with by `binseg calibrate`, else 0)")
    parser.add_argument("--no-refine-edges", dest="refine_edges", action="store_false",
                        help="give every point its pixel's label, as the paper does (default: the points of "
                             "pixels on the mask's edges take the label of the neighbouring pixels nearest them "
                             "in height)")
    parser.add_argument("--no-align-grid", dest="align_grid", action="store_false",
                        help="project on the world's X and Y axes (default: turned about z so that the bin lies "
                             "along the grid, as a bin the network sees best)")
    parser.add_argument("--height-prior", type=float, default=None, metavar="LOGITS",
                        help="add this to the workpiece logit of pixels that stand clear of the located bin "
                             "floor inside the bin (0: off; default: the bias the model was calibrated with by "
                             "`binseg calibrate --height-priors`, else 0)")


def _auto_backend(loaded) -> str:
    """onnx where onnxruntime is installed and the model runs there (everything but the patch-wise baseline)."""
    if getattr(loaded.model, "is_patchwise", False):
        return "torch"
    try:
        import onnxruntime  # noqa: F401
    except ImportError:
        return "torch"
    return "onnx"


def _check_options(backend: str, num_threads: int | None) -> None:
    if backend not in BACKENDS:
        raise InputError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if num_threads is not None and (isinstance(num_threads, bool) or int(num_threads) != num_threads
                                    or num_threads < 1):
        raise InputError(f"number of threads must be a positive integer, got {num_threads!r}")


def _override(config: PreprocessConfig, pixel_size_rule: str | None, roi, grow_frame=None) -> PreprocessConfig:
    changes = {}
    if grow_frame is not None:
        if len(grow_frame) != 2:
            raise InputError(f"grow_frame must be (max pixel size in metres, max frame side), got {grow_frame!r}")
        changes["max_pixel_size"], changes["max_frame_size"] = grow_frame
    if pixel_size_rule is not None:
        changes["pixel_size_rule"] = pixel_size_rule
    if roi is not None:
        changes["roi"] = tuple(roi)
    return replace(config, **changes) if changes else config


def _as_cell(cell):
    """None, a Cell, or the path of a cell.json -> None or a Cell."""
    if cell is None or hasattr(cell, "interior_mask"):
        return cell
    from binseg.localization.cell import read_cell

    return read_cell(cell)


def _as_cloud(points) -> tuple[PointCloud, tuple[int, ...]]:
    if isinstance(points, PointCloud):
        return points, (points.organized_shape or (points.num_points,))
    array = np.asarray(points)
    if array.ndim == 3 and array.shape[2] == 3:
        return PointCloud(array.reshape(-1, 3), organized_shape=array.shape[:2]), array.shape[:2]
    if array.ndim != 2 or array.shape[1] != 3:
        raise InputError(f"points must have shape (N, 3) or (H, W, 3), got {array.shape}")
    return PointCloud(array), (len(array),)


# --- `binseg segment INPUT... --out DIR`: thin handler over Segmenter --------------------------------------

def segment_file(segmenter: Segmenter, path: Path, out: Path, args) -> dict:
    """Read one cloud file, segment it, write its outputs (binseg.io.outputs) into out; returns the report."""
    from binseg.cli_args import load_input_cloud

    start = time.perf_counter()
    cloud = load_input_cloud(path, args)
    points = cloud.points.reshape(cloud.organized_shape + (3,)) if cloud.organized_shape else cloud.points
    return _segment_points(segmenter, points, out, start, input_name=str(path))[0]


def _segment_points(segmenter: Segmenter, points: np.ndarray, out: Path, start: float, *,
                    input_name: str) -> tuple[dict, np.ndarray]:
    """Segment points loaded since start, write their outputs into out; returns (report, labels)."""
    from binseg.io.layout import SEGMENT_FILES
    from binseg.io.outputs import segmentation_outputs, write_outputs

    load_ms = (time.perf_counter() - start) * 1e3
    result = segmenter.segment(points)
    timings = {"load": load_ms, **{k: v for k, v in result.timings_ms.items() if k != "segment_total"}}
    write_start = time.perf_counter()
    outputs = segmentation_outputs(points, result, input_name=input_name,
                                   model_info=dict(segmenter.info, decision_margin=segmenter.decision_margin,
                                                   refine_edges=segmenter.refine_edges,
                                                   **segmenter.prior.to_meta()),
                                   timings_ms=timings)
    report = outputs.pop(SEGMENT_FILES["report"])
    write_outputs(out, outputs)
    timings["write"] = (time.perf_counter() - write_start) * 1e3
    timings["total"] = (time.perf_counter() - start) * 1e3
    report["timings_ms"] = {k: round(v, 2) for k, v in timings.items()}
    write_outputs(out, {SEGMENT_FILES["report"]: report})
    return report, result.labels


def _run_segment(args) -> int:
    import sys

    from tqdm import tqdm

    from binseg.cli_args import expand_inputs

    recording = _recording_input(args)
    files = expand_inputs(args.inputs) if recording is None else []
    segmenter = Segmenter.load(args.model, backend=args.backend, num_threads=args.num_threads,
                               pixel_size_rule="auto" if args.pixel_size_auto else None,
                               roi=tuple(args.roi) if args.roi is not None else None,
                               cell=args.cell, localize=args.localize, decision_margin=args.decision_margin,
                               track_bin=args.track_bin, refine_edges=args.refine_edges,
                               grow_frame=grow_frame_from_args(args), height_prior=args.height_prior,
                               align_grid=args.align_grid)
    if recording is not None:
        return segment_recording(segmenter, recording, args.out, args)
    # The bin is located in each scan (not given as a cell or a roi, nor tracked away): say when it is unsure.
    localized = segmenter.localize and segmenter.cell is None and args.roi is None
    if len(files) == 1:  # one scan: its error is the command's error (exit 2, nothing written)
        report = segment_file(segmenter, files[0], args.out, args)
        _print_summary(files[0], args.out, report, localized=localized)
        return 0
    names = [f.stem for f in files]
    if len(set(names)) != len(names):
        names = [f"{i:04d}_{f.stem}" for i, f in enumerate(files)]
    failed = []
    for path, name in tqdm(list(zip(files, names)), desc="segment", unit="scan", disable=len(files) < 3):
        try:
            report = segment_file(segmenter, path, args.out / name, args)
        except (InputError, OSError) as error:  # one bad scan must not stop the others
            failed.append(path)
            print(f"binseg segment: error: {path}: {error}", file=sys.stderr)
            continue
        _print_summary(path, args.out / name, report, localized=localized)
    if failed:
        print(f"binseg segment: {len(failed)} of {len(files)} scans failed", file=sys.stderr)
        return 2
    return 0


def _recording_input(args) -> Path | None:
    """The ROS recording to segment, or None for cloud files; --topic / --write-bag name a recording."""
    from binseg.io.rosbag import check_recording, is_recording

    recordings = [item for item in args.inputs if is_recording(item)]
    if not recordings:
        if args.topic is None and args.write_bag is None:
            return None
        if len(args.inputs) == 1:
            return check_recording(args.inputs[0])  # says why it is no recording
        raise InputError(f"--topic and --write-bag apply to one ROS recording (.bag, .db3, .mcap or a ROS 2 bag "
                         f"folder), got {len(args.inputs)} inputs; leave them out to segment cloud files")
    if len(args.inputs) > 1:
        raise InputError(f"give one ROS recording at a time, got {len(args.inputs)} inputs "
                         f"({', '.join(args.inputs[:3])}{', ...' if len(args.inputs) > 3 else ''}); segment the "
                         "others in further runs")
    return check_recording(args.inputs[0])


def segment_recording(segmenter: Segmenter, recording: Path, out: Path, args) -> int:
    """`binseg segment RECORDING [--topic T] --out DIR [--write-bag OUT.mcap]`: every PointCloud2 message of the
    topic is segmented as a file is (--units, --extrinsics, --frame, --roi, --cell apply) into out/<index_stamp>/,
    out/summary.json lists them, and --write-bag writes the labelled clouds (binseg.io.rosbag). A message that
    cannot be segmented is reported and skipped (exit 2); a damaged recording stops the run."""
    import sys

    from binseg.io import rosbag
    from binseg.io.atomic import atomic_write_json
    from binseg.io.outputs import check_output_folder

    check_output_folder(out)
    transform = rosbag.placement_transform(extrinsics=args.extrinsics, frame=args.frame)  # once, before any output
    # --frame level (and auto, for a camera-frame driver cloud) levels on the first cloud that decodes, as files do.
    level_pending = args.extrinsics is None and args.frame in ("level", "auto")
    bag = None
    if args.write_bag is not None:
        if args.write_bag.resolve() == recording.resolve():
            raise InputError(f"--write-bag {args.write_bag} is the input recording; choose another file to write")
        bag = rosbag.LabelledBagWriter(args.write_bag, metadata={"binseg_source": str(recording),
                                                                  "binseg_model": str(segmenter.info.get("path"))})
    start = time.perf_counter()
    summary = {"recording": str(recording), "topic": args.topic, "message_type": rosbag.POINTCLOUD2,
               "model": {k: segmenter.info[k] for k in ("path", "arch") if k in segmenter.info},
               "write_bag": None, "messages": []}
    entries = summary["messages"]
    try:
        messages = rosbag.read_messages(recording, args.topic)
        while True:
            read_start = time.perf_counter()
            recorded = next(messages, None)
            if recorded is None:
                break
            summary["topic"] = recorded.topic
            entry = recorded.to_json()
            entries.append(entry)
            try:
                cloud = rosbag.message_to_cloud(recorded, units=args.units, extrinsics=transform)
                if level_pending:
                    level_pending = False
                    levelled = rosbag.first_cloud_levelling(cloud.points, transform, args.frame)
                    if levelled is not None:
                        if args.frame == "auto":
                            print(f"note: {recording}: its clouds look like camera-frame clouds (their points follow "
                                  "the pixel grid, or lie on a camera's pixel rays): read as --frame level, levelled on "
                                  "the first one's table or floor; give --extrinsics T_world_from_cam, or --frame world "
                                  "to read them as z up", file=sys.stderr)
                        transform = levelled
                        cloud = rosbag.message_to_cloud(recorded, units=args.units, extrinsics=transform)
                report, labels = _segment_points(segmenter, cloud.points, out / recorded.name, read_start,
                                                 input_name=f"{recording} {recorded.topic} message {recorded.index}")
            except (InputError, OSError) as error:  # one bad message must not stop the others
                entry["error"] = " ".join(str(error).split())
                print(f"binseg segment: error: {recording} message {recorded.index}: {entry['error']}",
                      file=sys.stderr)
                continue
            entry.update(labels_shape=report["labels_shape"], counts=report["counts"],
                         timings_ms=report["timings_ms"])
            if bag is not None:  # a failure here is the bag's, not the message's: it stops the run
                bag_start = time.perf_counter()
                bag.write(recorded, labels)
                entry["timings_ms"]["write_bag"] = round((time.perf_counter() - bag_start) * 1e3, 2)
            _print_summary(f"{recorded.topic} #{recorded.index}", out / recorded.name, report)
        if bag is not None and bag.close() is not None:
            summary["write_bag"] = str(args.write_bag)
    except BaseException as error:
        if bag is not None:
            bag.abort()
        if isinstance(error, InputError) and entries:  # stopped part-way: say so beside what was written
            summary["stopped"] = " ".join(str(error).split())
            atomic_write_json(out / rosbag.SUMMARY_FILE, summary)
        raise
    failed = [entry for entry in entries if "error" in entry]
    summary.update(num_messages=len(entries), num_failed=len(failed),
                   timings_ms={"total": round((time.perf_counter() - start) * 1e3, 2)})
    atomic_write_json(out / rosbag.SUMMARY_FILE, summary)
    if failed:
        print(f"binseg segment: {len(failed)} of {len(entries)} messages failed", file=sys.stderr)
        return 2
    return 0


def _print_summary(path: Path, out: Path, report: dict, *, localized: bool = False) -> None:
    import sys

    counts, timings = report["counts"], report["timings_ms"]
    print(f"{path}: {counts['workpiece_points']} workpiece / {counts['background_points']} background points "
          f"({counts['missing_points']} missing, {counts['outside_grid_points']} outside the grid) in "
          f"{timings['total']:.0f} ms (network {timings['network']:.0f} ms) -> {out}")
    note = detection_note(report) if localized else None
    if note:
        print(f"binseg segment: note: {path}: {note}", file=sys.stderr)


CELL_ADVICE = ("measure the empty bin once (binseg cell --empty EMPTY... --out cell.json) and segment with --cell "
               "cell.json")


def detection_note(report: dict) -> str | None:
    """What to tell the user of a scan segmented with the bin located in it: no bin found (a flat work surface),
    or one found unsure; None when the bin was found sure, came from a cell or was tracked. Unsure is below the
    confidence at which the detection itself tries again (docs/LOCALIZATION.md: below 0.8 most detections are far
    off, below 0.5 nearly all)."""
    from binseg.localization.bin import SECOND_TRY_CONFIDENCE

    located = report.get("bin")
    if located is None:
        return ("no bin found: segmented as a flat work surface. If a bin is in view (a full one hides its floor), "
                + CELL_ADVICE)
    if located.get("source") == "detection" and located.get("confidence", 1.0) < SECOND_TRY_CONFIDENCE:
        return (f"the bin found is unsure (confidence {located['confidence']:.2f}). If it is full or the view cuts "
                f"it, {CELL_ADVICE}")
    return None


def register(subparsers) -> None:
    from binseg.cli_args import add_input_arguments, add_roi_argument
    from binseg.io.layout import SEGMENT_FILES

    parser = subparsers.add_parser(
        "segment", help="label every point of a scan workpiece or background",
        description="Segment scans with a trained model (default: the shipped model). Writes per scan "
                    f"{', '.join(SEGMENT_FILES.values())} (labels: uint8 per input point, input order; counts and "
                    "per-stage times in ms in the report).")
    parser.add_argument("inputs", nargs="+", help="cloud files, folders or glob patterns, or one ROS recording "
                                                  "(.bag, .db3, .mcap, or a ROS 2 bag folder)")
    parser.add_argument("--out", type=Path, required=True, help="output folder (one subfolder per scan if several)")
    parser.add_argument("--topic", default=None, help="recording: the sensor_msgs/PointCloud2 topic to segment "
                                                      "(default: the recording's only one)")
    parser.add_argument("--write-bag", type=Path, default=None, metavar="OUT.mcap",
                        help="recording: also write its clouds with a uint8 'label' field, and <topic>/workpiece "
                             "with the workpiece points only, to this ROS 2 MCAP file")
    parser.add_argument("--model", type=Path, default=None, help="binseg checkpoint .pt or exported .onnx "
                                                                 "(default: the shipped model)")
    parser.add_argument("--backend", choices=BACKENDS, default="auto",
                        help="inference engine: onnx = onnxruntime on the CPU, auto (default) = onnx where it is "
                             "installed and runs the model, else torch")
    add_grow_frame_argument(parser)
    parser.add_argument("--pixel-size-auto", action="store_true",
                        help="let a bin larger than the model's frame use a coarser listed pixel size")
    add_roi_argument(parser)
    parser.add_argument("--cell", type=Path, default=None,
                        help="cell.json from `binseg cell`: the bin interior; points outside it are background")
    add_localize_arguments(parser)
    parser.add_argument("--no-track", dest="track_bin", action="store_false",
                        help="detect the bin afresh in every scan; by default a scan of the same cell reuses the bin "
                             "found in an earlier one while it still shows that bin's rim where it was")
    add_decision_arguments(parser)
    parser.add_argument("--num-threads", type=int, default=None, help="CPU threads of the network")
    add_input_arguments(parser)
    parser.set_defaults(handler=_run_segment)
