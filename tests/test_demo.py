"""`binseg demo`, seeded: its printed mean IoU is the one an independent count gives from the labels it wrote
and the simulator's exact labels of the same seeded scene."""

import json
import re

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("pybullet")

from binseg.cli import main  # noqa: E402
from binseg.demo import _fresh_scan  # noqa: E402
from binseg.segment import DEFAULT_MODEL  # noqa: E402
from binseg.types import IGNORE  # noqa: E402

SEED = 3


def _mean_iou_by_hand(predicted: np.ndarray, truth: np.ndarray) -> float:
    ious = []
    for value in (0, 1):
        intersection = np.sum((predicted == value) & (truth == value))
        union = np.sum((predicted == value) | (truth == value))
        ious.append(intersection / union)
    return float(np.mean(ious))


@pytest.mark.skipif(not DEFAULT_MODEL.is_file(), reason="the shipped model is not built")
def test_demo_prints_the_true_mean_iou(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--seed", str(SEED), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    match = re.search(r"mean IoU against the simulator's exact labels: ([\d.]+)% .* over (\d+) measured points",
                      printed)
    assert match, printed
    scan, _, _ = _fresh_scan(SEED)  # the same seeded scene, simulated again
    truth = scan.labels.reshape(-1)
    labels = np.load(out / "labels.npy").reshape(-1)
    assert labels.shape == truth.shape
    measured = truth != IGNORE
    expected = _mean_iou_by_hand(labels[measured], truth[measured])
    assert float(match.group(1)) == pytest.approx(100 * expected, abs=0.005)
    assert int(match.group(2)) == int(measured.sum())
    report = json.loads((out / "report.json").read_text())
    assert report["ground_truth"]["point_mean_iou"] == pytest.approx(expected)
    assert report["ground_truth"]["seed"] == SEED
    # The shipped model on a fresh randomized scene: far above calling every point background.
    chance = _mean_iou_by_hand(np.zeros(int(measured.sum()), np.uint8), truth[measured])
    assert expected > chance + 0.25
    assert (out / "truth_vs_prediction.png").is_file()


def test_demo_refuses_a_negative_seed(tmp_path, capsys):
    assert main(["demo", "--seed", "-1", "--out", str(tmp_path / "d")]) == 2
    err = capsys.readouterr().err
    assert "--seed must be" in err and "Traceback" not in err and not (tmp_path / "d").exists()
