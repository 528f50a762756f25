"""Segment a scan end to end: cloud -> stages 1-4 -> network -> mask -> labels on the points, in input order.

The robot-cell API: load once, call many times on arrays, no file I/O.

    segmenter = Segmenter.load()          # the shipped default model
    labels = segmenter(points)            # (N,) or (H, W) uint8, 1 = workpiece

Thread safety: a Segmenter is read-only after load(); segment() allocates its own arrays, PyTorch inference
in inference_mode and onnxruntime's InferenceSession.run are safe to call from several threads. Each call
already uses all cores, so threads add latency, not throughput: prefer one Segmenter per process.
"""

from __future__ import annotations

import os
import tempfile
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from binseg._checks import InputError
from binseg.config import PreprocessConfig
from binseg.pipeline import Preprocessed, preprocess
from binseg.projection import mask_to_labels
from binseg.types import BACKGROUND, WORKPIECE, PointCloud

#: The model trained by `make model` and shipped inside the package.
DEFAULT_MODEL = Path(__file__).resolve().parent / "models" / "default.pt"
BACKENDS = ("torch", "onnx")


@dataclass(frozen=True, eq=False)
class Segmentation:
    """The answer for one scan.

    labels : uint8 BACKGROUND / WORKPIECE, one per input point in input order, shaped like the input's leading
        dimensions ((N,) or (H, W) for an organized cloud). Missing points (NaN) are BACKGROUND.
    cell_mask : (rows, cols) bool workpiece mask on the projection grid.
    prepared : the network input and the grid <-> point correspondence.
    """

    labels: np.ndarray
    cell_mask: np.ndarray
    prepared: Preprocessed
    num_missing: int
    timings_ms: dict = field(default_factory=dict)

    @property
    def num_workpiece(self) -> int:
        return int((self.labels == WORKPIECE).sum())


class Segmenter:
    """A loaded model with its preprocessing: call it on points to get labels.

    Build it with Segmenter.load(model=None | path, backend="torch" | "onnx").
    """

    def __init__(self, predict_logits, preprocess_config: PreprocessConfig, *, info: dict, backend: str):
        self._predict_logits = predict_logits
        self.preprocess_config = preprocess_config
        self.info = info
        self.backend = backend

    @classmethod
    def load(cls, model: str | os.PathLike | None = None, *, backend: str = "torch",
             num_threads: int | None = None, pixel_size_rule: str | None = None) -> "Segmenter":
        """Load a binseg checkpoint (.pt) or an exported .onnx model; None = the shipped default model.

        backend : "torch", or "onnx" (onnxruntime on the CPU; a .pt is exported once, in memory).
        pixel_size_rule : override the model's rule ("auto" lets a larger bin use a coarser pixel size).
        """
        if backend not in BACKENDS:
            raise InputError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
        path = Path(model) if model is not None else DEFAULT_MODEL
        if not path.is_file():
            if model is None:
                raise FileNotFoundError(f"the shipped default model is missing at {path}; reinstall binseg or "
                                        "pass --model, or rebuild it with `make model`")
            raise FileNotFoundError(f"model file not found: {path}")
        if num_threads:
            import torch

            torch.set_num_threads(num_threads)
        if path.suffix.lower() == ".onnx":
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

            loaded = load_checkpoint(path)
            if getattr(loaded.model, "is_patchwise", False) and backend == "onnx":
                raise InputError(f"model {path} is the patch-wise baseline, which runs only with --backend torch")
            config = loaded.preprocess
            info = {"path": str(path), "arch": loaded.arch, "hyper": loaded.hyper, "meta": loaded.meta}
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
                    return predict_logits(network, batch)
        if pixel_size_rule is not None:
            config = replace(config, pixel_size_rule=pixel_size_rule)
        return cls(predict, config, info=info, backend=backend)

    def segment(self, points) -> Segmentation:
        """Segment one cloud.

        points : (N, 3) or organized (H, W, 3) float array — metres, z up (bin floor low); NaN rows are
            missing points. Or a PointCloud.
        """
        start = time.perf_counter()
        cloud, leading_shape = _as_cloud(points)
        try:
            prepared = preprocess(cloud, self.preprocess_config)
        except InputError as error:
            if "does not fit" in str(error):
                raise InputError(f"{error}. The model's frame is {self.preprocess_config.frame_size} pixels; "
                                 "crop the scan to the bin (--roi) or use a model trained with a larger frame") from None
            raise
        network_start = time.perf_counter()
        logits = self._predict_logits(prepared.network_input[None, None])[0]
        frame_mask = logits[WORKPIECE] > logits[BACKGROUND]
        back_start = time.perf_counter()
        cell_mask = prepared.framing.from_frame(frame_mask, fill_value=False)
        labels = mask_to_labels(cell_mask, prepared.depth_map)
        end = time.perf_counter()
        timings = {"project": prepared.timings_ms["project"],
                   "fill": prepared.timings_ms["fill"],
                   "frame": prepared.timings_ms["frame"],
                   "network": (back_start - network_start) * 1e3,
                   "back_map": (end - back_start) * 1e3,
                   "segment_total": (end - start) * 1e3}
        num_missing = int((~cloud.is_valid).sum())
        return Segmentation(labels=labels.reshape(leading_shape), cell_mask=cell_mask, prepared=prepared,
                            num_missing=num_missing, timings_ms=timings)

    def __call__(self, points) -> np.ndarray:
        """Labels only: uint8, shaped like the input's leading dimensions."""
        return self.segment(points).labels


def _as_cloud(points) -> tuple[PointCloud, tuple[int, ...]]:
    if isinstance(points, PointCloud):
        return points, (points.organized_shape or (points.num_points,))
    array = np.asarray(points)
    if array.ndim == 3 and array.shape[2] == 3:
        return PointCloud(array.reshape(-1, 3), organized_shape=array.shape[:2]), array.shape[:2]
    if array.ndim != 2 or array.shape[1] != 3:
        raise InputError(f"points must have shape (N, 3) or (H, W, 3), got {array.shape}")
    return PointCloud(array), (len(array),)
