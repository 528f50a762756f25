"""The real PhoXi scans of ../shared end to end (skipped when ../shared is absent)."""

import numpy as np
import pytest

from binseg.config import PreprocessConfig
from binseg.io.clouds import read_cloud
from binseg.io.layout import read_dataset_scans
from binseg.pipeline import frame_mask_to_labels, preprocess
from binseg.types import IGNORE, WORKPIECE, PointCloud


@pytest.mark.parametrize("index", [0, 1, 2])
def test_phoxi_scan_projects_fills_and_fits(phoxi_dir, index):
    cloud = read_cloud(phoxi_dir / f"depth_{index}.npy", intrinsics=phoxi_dir / "phoxi.intr",
                       extrinsics=phoxi_dir / "phoxi_to_world.tf")
    assert cloud.organized_shape == (386, 516)
    assert 0.25 < (~cloud.is_valid).mean() < 0.40  # the README: about 32 % missing
    prepared = preprocess(cloud, PreprocessConfig())
    assert np.isfinite(prepared.filled).all()
    rows, cols = prepared.depth_map.grid.shape
    assert rows <= 800 and cols <= 800 and prepared.is_grid.sum() == rows * cols  # the bin fits the frame
    # World z is up: the bin floor is low, parts are higher.
    assert np.nanpercentile(cloud.points[:, 2], 95) > np.nanpercentile(cloud.points[:, 2], 20) + 0.01


def test_phoxi_folder_reads_as_a_labelled_dataset(phoxi_dir):
    scans = read_dataset_scans(phoxi_dir)
    assert [scan.name for scan in scans] == ["phoxi_0", "phoxi_1", "phoxi_2"]
    scan = scans[0]
    assert scan.points.shape == (386, 516, 3) and scan.labels.shape == (386, 516)
    assert 0.05 < (scan.labels == WORKPIECE).mean() < 0.5
    # The mask survives projection and back-mapping for nearly every measured point.
    cloud = PointCloud(scan.flat_points, labels=scan.flat_labels)
    prepared = preprocess(cloud, PreprocessConfig())
    back = frame_mask_to_labels(prepared.frame_labels == WORKPIECE, prepared)
    measured = scan.flat_labels != IGNORE
    assert (back[measured] == scan.flat_labels[measured]).mean() > 0.97
