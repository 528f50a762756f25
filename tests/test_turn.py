"""The grid along the bin (binseg.projection.turn, pipeline.segment_cloud's align_grid): a turn found from a bin's
outline, points and regions turned consistently, and a Segmenter whose answer does not depend on the bin's angle to
the world's axes."""

import json
import math

import numpy as np
import pytest

from binseg.localization import detect_bin
from binseg.localization.scenes import ToteScene, make_tote_scene
from binseg.projection.turn import GridTurn, bin_turn


def _rectangle(yaw_deg: float, half=(0.3, 0.2), centre=(0.4, -0.1)) -> np.ndarray:
    t = math.radians(yaw_deg)
    corners = np.array([[half[0], half[1]], [-half[0], half[1]], [-half[0], -half[1]], [half[0], -half[1]]])
    return corners @ np.array([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]]).T + centre


class _Region:
    """A stand-in region with a BinDetection's fields (bin_turn reads kind and the outline)."""

    def __init__(self, outline, kind="bin"):
        self.kind, self.inner_polygon_xy = kind, outline


@pytest.mark.parametrize("yaw, expected", [(30.0, -30.0), (-20.0, 20.0), (60.0, 30.0), (137.0, -47.0 + 90.0),
                                           (90.0, None), (0.0, None)])
def test_bin_turn_is_the_smallest_turn_that_lays_the_outline_along_the_axes(yaw, expected):
    turn = bin_turn(_Region(_rectangle(yaw)))
    if expected is None:
        assert turn is None or abs(turn.yaw_deg) < 1e-3
    else:
        assert turn.yaw_deg == pytest.approx(expected, abs=1e-3)
        turned = _rectangle(yaw) @ turn.rotation[:2, :2].T
        edges = np.diff(np.vstack([turned, turned[:1]]), axis=0)
        assert np.all(np.min(np.abs(edges), axis=1) < 1e-6)  # every side along x or y
    assert bin_turn(_Region(_rectangle(yaw), kind="flat_surface")) is None and bin_turn(None) is None


def test_a_turned_region_holds_the_turned_points_it_held():
    """A detected tote and 20,000 points around it: the region's interior test, turned with the points by 25 degrees,
    says the same of every point (but those within its 1 mm raster of the outline); the turned roi holds the turned outline with the detection's 2 cm margin; a turn
    and its reverse give the points back."""
    detection = detect_bin(make_tote_scene(ToteScene(yaw_deg=10.0, num_parts=3, spacing=0.006)))
    rng = np.random.default_rng(0)
    points = np.column_stack([rng.uniform(-0.5, 0.5, (20_000, 2)), rng.uniform(-0.05, 0.3, 20_000)])
    turn = GridTurn(math.radians(25.0))
    turned = turn.region(detection)
    from scipy.spatial import cKDTree

    from binseg.localization.scenes import _densify

    differs = turned.interior_mask(turn.points(points)) != detection.interior_mask(points)
    # interior_mask rasterizes the outline on a 1 mm grid: only points that close to it may change sides.
    to_outline = cKDTree(_densify(detection.inner_polygon_xy, 0.0002)).query(points[:, :2])[0]
    assert differs.sum() < 20 and np.all(to_outline[differs] < 0.002)
    outline = turned.inner_polygon_xy
    low, high = outline.min(axis=0), outline.max(axis=0)
    np.testing.assert_allclose(turned.roi, [low[0] - 0.02, high[0] + 0.02, low[1] - 0.02, high[1] + 0.02], atol=1e-9)
    np.testing.assert_allclose(GridTurn(-turn.yaw).points(turn.points(points)), points, atol=1e-12)
    assert turn.points(points.astype(np.float32)).dtype == np.float32


torch = pytest.importorskip("torch")


def test_the_answer_does_not_depend_on_the_bin_angle_to_the_world_axes(tmp_path):
    """One tote scene, and the same points turned 30 degrees about z: with the grid along the bin both are
    segmented on the same picture, so their labels agree on 99 % of the points or more, and each report records the
    turn; on the world's axes (--no-align-grid) they agree less, and the report says 0."""
    from dataclasses import replace

    from binseg.cli import main
    from binseg.segment import Segmenter
    from height_rule import PREPROCESS, save_height_rule_checkpoint

    model = save_height_rule_checkpoint(tmp_path / "rule256.pt", replace(PREPROCESS, frame_size=256,
                                                                           pixel_size_rule="auto"))
    points = make_tote_scene(ToteScene(num_parts=8, spacing=0.004, yaw_deg=8.0, seed=4))
    t = math.radians(30.0)
    turned = (points.astype(np.float64) @ np.array([[math.cos(t), -math.sin(t), 0], [math.sin(t), math.cos(t), 0],
                                                    [0, 0, 1.0]]).T).astype(np.float32)
    agree = {}
    for align in (True, False):
        segmenter = Segmenter.load(model, localize=True, track_bin=False, align_grid=align)
        first, second = segmenter.segment(points), segmenter.segment(turned)
        assert (first.turn is not None) == align and (second.turn is not None) == align
        finite = np.isfinite(points).all(axis=1)
        agree[align] = float(np.mean(first.labels[finite] == second.labels[finite]))
        assert first.labels.any()
    assert agree[True] >= 0.99 and agree[True] > agree[False]
    np.save(tmp_path / "turned.npy", turned)
    for flag, expected in (([], -38.0), (["--no-align-grid"], 0.0)):
        out = tmp_path / ("plain" if flag else "aligned")
        assert main(["segment", str(tmp_path / "turned.npy"), "--model", str(model), "--localize", "--no-track",
                     "--out", str(out), *flag]) == 0
        assert json.loads((out / "report.json").read_text())["grid_yaw_deg"] == pytest.approx(expected, abs=1.0)
