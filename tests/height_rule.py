"""A stand-in model whose answer is known: a real binseg U-Net checkpoint (arch "unet", one level, two
channels) whose weights compute `workpiece logit - background logit = standardized height`, so it labels a
cell workpiece exactly when its filled height is above the mean height of the grid. Because it is an
ordinary checkpoint it runs through every real path (torch, ONNX export, onnxruntime, segment, evaluate).

And a scene whose answer is known by hand: one point at the centre of every 2 mm cell of a floor at z = 0,
with two boxes 20 mm high that cover less than half of it, placed asymmetrically in x and y (so a mask
flipped in x or y, or labels out of input order, are wrong)."""

from __future__ import annotations

import numpy as np
import torch

from binseg.config import PreprocessConfig
from binseg.network.build import create_model
from binseg.network.checkpoint import save_checkpoint
from binseg.types import BACKGROUND, WORKPIECE, PointCloud

HYPER = {"base_channels": 2, "levels": 1}
PIXEL = 0.002
PREPROCESS = PreprocessConfig(pixel_size=PIXEL, pixel_size_rule="fixed", frame_size=64, fill_kernel=3)
#: (x_min, x_max, y_min, y_max) of the boxes, metres: one near the low-x high-y corner, one small and low.
BOXES = ((0.010, 0.040, 0.050, 0.076), (0.070, 0.084, 0.010, 0.020))
BOX_HEIGHT = 0.02


def height_rule_model() -> torch.nn.Module:
    model = create_model("unet", **HYPER)
    with torch.no_grad():
        for parameter in model.parameters():
            parameter.zero_()
        for module in model.modules():
            if isinstance(module, torch.nn.BatchNorm2d):  # identity in eval mode
                module.weight.fill_(1.0)
                module.running_mean.zero_()
                module.running_var.fill_(1.0 - module.eps)
        model.stem[0].weight[0, 0, 1, 1] = 1.0    # channel 0: relu(h)
        model.stem[0].weight[1, 0, 1, 1] = -1.0   # channel 1: relu(-h)
        block = model.down[0][1][0]               # the level's second conv: identity per channel
        block.weight[0, 0, 1, 1] = 1.0
        block.weight[1, 1, 1, 1] = 1.0
        model.head.weight[WORKPIECE, 0, 0, 0] = 1.0   # relu(h) - relu(-h) = h
        model.head.weight[WORKPIECE, 1, 0, 0] = -1.0
    return model.eval()


def save_height_rule_checkpoint(path, preprocess: PreprocessConfig = PREPROCESS):
    return save_checkpoint(path, height_rule_model(), arch="unet", hyper=HYPER, preprocess=preprocess,
                           meta={"note": "height rule: workpiece where the filled height is above the grid mean"})


def box_scene(size=(0.100, 0.080), boxes=BOXES, origin=(0.0, 0.0)) -> PointCloud:
    """One point at the centre of each PIXEL cell of `size` metres; labels WORKPIECE on the boxes."""
    cols, rows = (int(round(side / PIXEL)) + 1 for side in size)
    x, y = np.meshgrid(origin[0] + PIXEL * np.arange(cols), origin[1] + PIXEL * np.arange(rows))
    x, y = x.ravel(), y.ravel()
    on_box = np.zeros(x.size, bool)
    for x_min, x_max, y_min, y_max in boxes:
        on_box |= ((x >= origin[0] + x_min) & (x <= origin[0] + x_max)
                   & (y >= origin[1] + y_min) & (y <= origin[1] + y_max))
    z = np.where(on_box, BOX_HEIGHT, 0.0)
    labels = np.where(on_box, WORKPIECE, BACKGROUND).astype(np.uint8)
    return PointCloud(np.stack([x, y, z], axis=1).astype(np.float32), labels=labels)
