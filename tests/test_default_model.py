"""The shipped default model, checked for real: it segments a fresh simulated scan far above chance."""

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("pybullet")

from binseg.evaluation.metrics import confusion_matrix, mean_iou  # noqa: E402
from binseg.io.layout import crop_to_roi  # noqa: E402
from binseg.segment import DEFAULT_MODEL, Segmenter  # noqa: E402
from binseg.types import IGNORE  # noqa: E402

#: This old-style scan (a built-in box bin cropped to its footprint, 384 pixels, one seed) measured 94.6 %
#: with the stage-1 model and 84.3 % with the randomized-scene model that replaced it (docs/MODEL.md: it
#: trades old-style boxes for real cells); the threshold guards against a broken model, not a tuned figure.
MIN_MEAN_IOU = 0.80


@pytest.fixture(scope="module")
def scan():
    from binseg.simulation import simulate_scene

    scans = simulate_scene(bin="euro_quarter", workpiece="plate_holes", num_parts=25, noise="phoxi", seed=2024,
                           scans_per_scene=1, resolution=384, crop_to_bin=True)
    return crop_to_roi(scans[-1])


def test_default_model_is_shipped_and_self_describing():
    assert DEFAULT_MODEL.is_file(), "the default model must ship inside the package (make model)"
    segmenter = Segmenter.load()
    assert segmenter.info["arch"] in ("unet", "fcn8s")
    assert segmenter.preprocess_config.frame_size % 32 == 0


def test_default_model_segments_a_fresh_simulated_scan(scan):
    labels = Segmenter.load()(scan.points)
    truth = scan.labels.reshape(-1)
    measured = truth != IGNORE
    score = mean_iou(confusion_matrix(labels.reshape(-1)[measured], truth[measured]))
    chance = mean_iou(confusion_matrix(np.zeros(measured.sum(), np.uint8), truth[measured]))
    assert score > MIN_MEAN_IOU > chance + 0.3


def test_backends_agree_on_the_shipped_model(scan):
    pytest.importorskip("onnxruntime")
    torch_labels = Segmenter.load(backend="torch")(scan.points)
    onnx_labels = Segmenter.load(backend="onnx")(scan.points)
    assert (torch_labels == onnx_labels).mean() > 0.9995


@pytest.mark.shared
def test_default_model_on_the_real_phoxi_scans_full_view(phoxi_dir):
    # The whole sensor view, no box given, as a user first runs it. docs/MODEL.md measures 78.2 % point mean
    # IoU over the three scans (benchmarks/real.py); the stage-1 model it replaced measured 45.9 %.
    from binseg.io.layout import read_phoxi_scans

    segmenter = Segmenter.load()
    total = np.zeros((2, 2), dtype=np.int64)
    for scan in read_phoxi_scans(phoxi_dir):
        labels, truth = segmenter(scan.points).reshape(-1), scan.labels.reshape(-1)
        measured = truth != IGNORE
        total += confusion_matrix(labels[measured], truth[measured])
    assert mean_iou(total) > 0.70
