"""ONNX export of a loaded checkpoint, and an onnxruntime runner with the same outputs as predict_logits:
(B, C, s, s) float32 network inputs -> (B, 2, s, s) float32 logits (C = len(PreprocessConfig.input_channels)). The preprocessing config travels in
the ONNX metadata (key "binseg"), so a runtime without torch still knows how to build the input."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np

from binseg._checks import InputError, check_frame_size
from binseg.height_prior import HeightPrior
from binseg.io.atomic import atomic_write_bytes

INPUT_NAME = "frames"
OUTPUT_NAME = "logits"
#: ONNX opset: 17 is supported by every onnxruntime released since 2022.
OPSET = 17


def export_onnx(loaded, path: Path, frame_size: int | None = None) -> Path:
    """Write loaded.model as ONNX with dynamic batch and frame axes (frame growth runs larger frames; onnxruntime
    is as fast on them); frame_size, the example traced, defaults to the checkpoint's.

    loaded : a LoadedModel (see binseg.network.checkpoint.load_checkpoint).
    """
    import torch

    if getattr(loaded.model, "is_patchwise", False):
        raise InputError(f"arch {loaded.arch!r} classifies patches in a Python loop and cannot be exported; "
                         "export a fully convolutional model (unet or fcn8s)")
    frame_size = check_frame_size(frame_size or loaded.preprocess.frame_size)
    model = loaded.model.eval()
    example = torch.zeros((1, len(loaded.preprocess.input_channels), frame_size, frame_size), dtype=torch.float32)
    with tempfile.TemporaryDirectory() as folder:
        temp = os.path.join(folder, "model.onnx")
        # dynamo=False: the TorchScript exporter needs no onnxscript, which is not in this environment.
        torch.onnx.export(model, (example,), temp, input_names=[INPUT_NAME], output_names=[OUTPUT_NAME],
                          dynamic_axes={name: {0: "batch", 2: "rows", 3: "cols"} for name in (INPUT_NAME, OUTPUT_NAME)},
                          opset_version=OPSET, dynamo=False)
        import onnx

        proto = onnx.load(temp)
    entry = proto.metadata_props.add()
    entry.key = "binseg"
    entry.value = json.dumps({"arch": loaded.arch, "hyper": loaded.hyper, "frame_size": frame_size,
                              "preprocess": loaded.preprocess.to_json(), "class_names": list(loaded.class_names),
                              "localize": bool(loaded.meta.get("localize", False)),
                              "decision_margin": float(loaded.meta.get("decision_margin", 0.0)),
                              **HeightPrior.from_meta(loaded.meta).to_meta()})
    return atomic_write_bytes(path, proto.SerializeToString())


class OnnxModel:
    """onnxruntime inference on an exported model: .predict_logits(batch) like binseg.network.predict."""

    def __init__(self, path: Path, *, num_threads: int | None = None):
        import onnxruntime

        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"ONNX model not found: {path}")
        options = onnxruntime.SessionOptions()
        if num_threads:
            options.intra_op_num_threads = num_threads
        try:
            self.session = onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        except Exception as error:  # onnxruntime raises its own Fail/InvalidProtobuf types
            raise InputError(f"{path} is not a readable ONNX model ({str(error).splitlines()[0][:200]}); pass an "
                             "ONNX file written by `binseg export`, or the .pt checkpoint with --backend torch") from None
        self.path = path
        self.info = _read_metadata(path, self.session.get_modelmeta().custom_metadata_map.get("binseg"))
        channels = self.session.get_inputs()[0].shape[1]
        self.in_channels = channels if isinstance(channels, int) else 1

    @property
    def preprocess(self):
        """The PreprocessConfig the model was trained with (InputError if the metadata holds none)."""
        from binseg.config import PreprocessConfig

        record = self.info.get("preprocess")
        if not isinstance(record, dict):
            raise InputError(f"ONNX model {self.path} carries no binseg preprocessing metadata; export it with "
                             "`binseg export`")
        record = dict(record)
        if isinstance(record.get("roi"), list):
            record["roi"] = tuple(record["roi"])
        try:
            return PreprocessConfig.from_json(record)
        except (InputError, TypeError, ValueError) as error:
            raise InputError(f"ONNX model {self.path} has damaged preprocessing metadata ({error}); export it "
                             "again with `binseg export`") from None

    def predict_logits(self, batch) -> np.ndarray:
        """(B, C, s, s) or, for C = 1, (s, s) float32 -> (B, 2, s, s) or (2, s, s) float32 logits."""
        array = np.asarray(batch, dtype=np.float32)
        single = array.ndim == 2 and self.in_channels == 1
        array = array[None, None] if single else array
        if array.ndim != 4 or array.shape[1] != self.in_channels:
            shapes = "(B, 1, s, s) or (s, s)" if self.in_channels == 1 else f"(B, {self.in_channels}, s, s)"
            raise InputError(f"network input must have shape {shapes}, got {array.shape}")
        (logits,) = self.session.run([OUTPUT_NAME], {INPUT_NAME: np.ascontiguousarray(array)})
        return logits[0] if single else logits


def _read_metadata(path: Path, text: str | None) -> dict:
    """The "binseg" metadata entry of an exported model as a dict ({} when absent)."""
    if text is None:
        return {}
    try:
        record = json.loads(text)
    except json.JSONDecodeError as error:
        raise InputError(f"ONNX model {path} has binseg metadata that is not JSON ({error.msg} at character "
                         f"{error.pos}); export it again with `binseg export`") from None
    if not isinstance(record, dict):
        raise InputError(f"ONNX model {path} must carry its binseg metadata as a JSON object, got "
                         f"{type(record).__name__}; export it again with `binseg export`")
    return record
