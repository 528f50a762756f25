"""Stage 3: the networks (extra: torch). Import the submodules: build (create_model, MODELS), checkpoint
(save_checkpoint, load_checkpoint), predict (predict_logits, predict_mask), export (export_onnx, OnnxModel).
Nothing heavy is imported here, so `import binseg.network` stays cheap."""

__all__ = ["build", "checkpoint", "predict", "export", "fcn8s", "unet", "pcnn"]
