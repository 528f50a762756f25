"""Bin tracking (binseg.localization.track): a detection is reused while scans show the same bin where it was,
and detected again when the bin moves, turns or is swapped."""

import json
from dataclasses import replace

import numpy as np
import pytest

from binseg.localization import detect_bin, locate_bin
from binseg.localization.scenes import ToteScene, make_tote_scene
from binseg.localization.track import BinTracker, bin_signature, check_signature

# No blobs of missing points: scans of one cell differ by their parts and noise (a blob over the rim is a
# test of its own).
SCENE = ToteScene(num_parts=4, spacing=0.003, seed=1, hole_fraction=0.0)


def _scene(**changes):
    return make_tote_scene(replace(SCENE, **changes))


@pytest.fixture(scope="module")
def signature():
    points = _scene()
    return bin_signature(points, detect_bin(points))


def test_the_same_bin_with_another_fill_and_other_noise_matches(signature):
    check = check_signature(signature, _scene(num_parts=12, seed=2))
    assert check.matches
    assert max(check.gains_m) <= 0.001 and min(check.compared_share) >= 0.5


@pytest.mark.parametrize("changes", [dict(centre_xy=(0.012, 0.0)), dict(centre_xy=(0.0, -0.012)),
                                     dict(yaw_deg=2.0), dict(centre_xy=(0.006, 0.0)), dict(inner_half_xy=(0.25, 0.18))],
                         ids=["moved_x_12mm", "moved_y_12mm", "turned_2deg", "moved_x_6mm", "another_bin"])
def test_a_moved_turned_or_swapped_bin_does_not_match(signature, changes):
    assert not check_signature(signature, _scene(**changes)).matches


def test_a_shift_within_the_sensor_noise_still_matches(signature):
    points = _scene(seed=3).copy()
    points[:, 0] += 0.001
    assert check_signature(signature, points).matches


def test_a_rim_mostly_unseen_is_detected_afresh(signature):
    points = _scene(seed=3).copy()
    points[(points[:, 0] > 0.2) & (points[:, 1] > 0.0)] = np.nan  # a shadow over a quarter of the rim
    check = check_signature(signature, points)
    assert not check.matches and min(check.compared_share) < 0.5


def test_the_band_lies_outside_the_interior_within_its_width(signature):
    from binseg.localization.track import BAND_WIDTH

    rows, cols = signature.rows, signature.cols  # cell centres (grid origin = cell 0)
    x = signature.grid.origin_xy[0] + cols * signature.grid.pixel_size
    y = signature.grid.origin_xy[1] + rows * signature.grid.pixel_size
    # The scene's interior outline at rim level is the box (+-0.28, +-0.18) with rounded corners.
    outside = (np.abs(x) > 0.28 - 0.01) | (np.abs(y) > 0.18 - 0.01)
    assert outside.mean() > 0.97
    assert np.all((np.abs(x) < 0.28 + BAND_WIDTH + 0.02) & (np.abs(y) < 0.18 + BAND_WIDTH + 0.02))
    # Its heights are the rim (0.2 m above the floor at z = 0) or the drop beyond it, never the floor inside.
    assert np.all(signature.heights > 0.05)


class _CountingDetect:
    def __init__(self):
        self.calls = 0

    def __call__(self, points):
        self.calls += 1
        return locate_bin(points)


def test_tracker_detects_once_while_the_bin_stays_and_again_when_it_moves():
    detect = _CountingDetect()
    tracker = BinTracker(detect)
    first, how = tracker.locate(_scene())
    assert how == "detected" and detect.calls == 1
    same, how = tracker.locate(_scene(num_parts=10, seed=5))
    assert how == "tracked" and same is first and detect.calls == 1
    moved, how = tracker.locate(_scene(centre_xy=(0.03, 0.0)))
    assert how == "detected" and detect.calls == 2
    def centre_x(detection):
        return (detection.inner_polygon_xy[:, 0].min() + detection.inner_polygon_xy[:, 0].max()) / 2

    assert centre_x(moved) == pytest.approx(centre_x(first) + 0.03, abs=0.005)
    tracker.reset()
    assert tracker.locate(_scene(centre_xy=(0.03, 0.0)))[1] == "detected" and detect.calls == 3


def test_tracker_detects_afresh_after_max_tracked_scans():
    detect = _CountingDetect()
    tracker = BinTracker(detect, max_tracked_scans=2)
    points = _scene()
    hows = [tracker.locate(points)[1] for _ in range(5)]
    assert hows == ["detected", "tracked", "tracked", "detected", "tracked"]
    assert detect.calls == 2


def test_tracker_does_not_keep_a_scan_without_a_bin():
    detect = _CountingDetect()
    tracker = BinTracker(detect)
    flat = _scene(has_bin=False)
    assert tracker.locate(flat) == (None, "detected")
    assert tracker.locate(flat) == (None, "detected")
    assert detect.calls == 2


@pytest.fixture(scope="module")
def segmenters():
    from binseg.segment import Segmenter

    return Segmenter.load(localize=True), Segmenter.load(localize=True, track_bin=False)


def test_segmenter_tracks_the_bin_and_labels_as_a_fresh_detection_of_the_same_bin_does(segmenters):
    tracking, detecting = segmenters
    tracking.forget_bin()
    first = tracking.segment(_scene())
    assert first.localization == "detected"
    fuller = _scene(num_parts=10, seed=7)
    tracked = tracking.segment(fuller)
    assert tracked.localization == "tracked" and tracked.region is first.region
    # The tracked bin is the first scan's detection: labels as a Segmenter given that detection as the region.
    np.testing.assert_array_equal(tracked.labels, detecting.segment(fuller, region=first.region).labels)
    assert detecting.segment(fuller).localization == "detected"
    # track=False for one call detects afresh and leaves the tracked bin alone.
    assert tracking.segment(fuller, track=False).localization == "detected"
    assert tracking.segment(fuller).localization == "tracked"
    moved = tracking.segment(_scene(centre_xy=(0.05, 0.02)))
    assert moved.localization == "detected"
    np.testing.assert_array_equal(moved.labels, detecting.segment(_scene(centre_xy=(0.05, 0.02))).labels)


def test_segment_command_reports_a_tracked_bin(tmp_path):
    from binseg.cli import main

    for name, scene in (("a", _scene()), ("b", _scene(num_parts=9, seed=4))):
        np.save(tmp_path / f"{name}.npy", scene)
    assert main(["segment", str(tmp_path / "a.npy"), str(tmp_path / "b.npy"), "--out", str(tmp_path / "out")]) == 0
    sources = [json.loads((tmp_path / "out" / n / "report.json").read_text())["bin"]["source"] for n in "ab"]
    assert sources == ["detection", "tracked"]
    assert main(["segment", str(tmp_path / "a.npy"), str(tmp_path / "b.npy"), "--out", str(tmp_path / "out2"),
                 "--no-track"]) == 0
    sources = [json.loads((tmp_path / "out2" / n / "report.json").read_text())["bin"]["source"] for n in "ab"]
    assert sources == ["detection", "detection"]
