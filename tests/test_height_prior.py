"""The height prior (binseg.height_prior) against hand-computed answers: its cells cell by cell with an
independent point-in-polygon test (matplotlib) and the plane formula; its bias in the decision with the
height-rule stand-in model (tests/height_rule.py: workpiece minus background logit = standardized height),
where a low box below the margin is tipped to workpiece exactly when bias + its value exceeds the margin and
it lies over the floor outline; and `binseg calibrate --height-priors` choosing that smallest bias."""

import importlib.util
import json
from types import SimpleNamespace

import numpy as np
import pytest
from matplotlib.path import Path as PolygonPath

from binseg.height_prior import MIN_HEIGHT, NOISE_SIGMAS, floor_outline_cells, height_prior_cells
from binseg.localization.cell import Cell
from binseg.types import WORKPIECE, Grid, PointCloud


def _star(rng, centre=(0.0, 0.0), radius=0.3, vertices=40):
    angles = np.sort(rng.uniform(0, 2 * np.pi, vertices))
    radii = radius * rng.uniform(0.6, 1.0, vertices)
    return np.column_stack([centre[0] + radii * np.cos(angles), centre[1] + radii * np.sin(angles)])


def _centres(grid):
    xs, ys = grid.cell_centres()
    x, y = np.meshgrid(xs, ys)
    return x, y


def test_floor_outline_cells_are_the_cells_whose_centre_is_inside():
    rng = np.random.default_rng(3)
    for trial in range(20):
        grid = Grid(origin_xy=(-0.35 + rng.uniform(0, 0.01), -0.3), pixel_size=rng.uniform(0.002, 0.01),
                    shape=(int(rng.integers(50, 200)), int(rng.integers(50, 200))))
        polygon = _star(rng, vertices=int(rng.integers(3, 150)))
        x, y = _centres(grid)
        expected = PolygonPath(polygon).contains_points(np.column_stack([x.ravel(), y.ravel()])).reshape(x.shape)
        got = floor_outline_cells(polygon, grid)
        assert np.array_equal(got, expected), trial
    # By hand: a 2 x 2 square of 1 m cells, a triangle holding the centres (0, 0), (1, 0) and (0, 1).
    grid = Grid(origin_xy=(0.0, 0.0), pixel_size=1.0, shape=(2, 2))
    triangle = np.array([[-0.5, -0.5], [1.7, -0.5], [-0.5, 1.7]])
    assert floor_outline_cells(triangle, grid).tolist() == [[True, True], [True, False]]


def test_prior_cells_by_hand():
    rng = np.random.default_rng(5)
    grid = Grid(origin_xy=(-0.2, -0.15), pixel_size=0.005, shape=(60, 80))
    x, y = _centres(grid)
    plane = np.array([0.02, -0.01, 1.0, -0.9])
    plane /= np.linalg.norm(plane[:3])
    floor = -(plane[0] * x + plane[1] * y + plane[3]) / plane[2]
    filled = (floor + rng.uniform(-0.01, 0.2, x.shape)).astype(np.float32)
    polygon = _star(rng, radius=0.14)
    region = SimpleNamespace(floor_polygon_xy=polygon, floor_plane=plane, floor_z=0.9, rim_z=1.05, noise=0.0)
    inside = PolygonPath(polygon).contains_points(np.column_stack([x.ravel(), y.ravel()])).reshape(x.shape)
    for noise, threshold in ((0.0, MIN_HEIGHT), (0.004, NOISE_SIGMAS * 0.004)):
        region.noise = noise
        height = plane[0] * x + plane[1] * y + plane[2] * filled.astype(np.float64) + plane[3]
        expected = inside & (height > threshold) & (height < 0.15)
        assert np.array_equal(height_prior_cells(region, grid, filled), expected), noise
        assert 0 < expected.sum() < inside.sum()
    # A measured cell carries its empty scans' noise, and the threshold follows it as a detection's does.
    cell = Cell(kind="bin", floor_plane=plane, support_plane=None, inner_polygon_xy=polygon, floor_polygon_xy=polygon,
                rim_z=1.05, floor_z=0.9, roi=(-0.2, 0.2, -0.15, 0.15), noise=0.004)
    assert np.array_equal(height_prior_cells(cell, grid, filled), height_prior_cells(region, grid, filled))
    # A flat work surface (rim = floor) has no prior; a region without a floor outline has none to give.
    assert not height_prior_cells(SimpleNamespace(**{**vars(region), "rim_z": 0.9}), grid, filled).any()
    too_few = SimpleNamespace(**{**vars(region), "floor_polygon_xy": polygon[:2]})
    assert height_prior_cells(too_few, grid, filled) is None
    assert height_prior_cells(None, grid, filled) is None


pytest.importorskip("torch")

from binseg.cli import main  # noqa: E402
from binseg.io import layout  # noqa: E402
from binseg.io.layout import Scan  # noqa: E402
from binseg.network.checkpoint import load_checkpoint  # noqa: E402
from binseg.segment import Segmenter  # noqa: E402
from height_rule import box_scene, save_height_rule_checkpoint  # noqa: E402

TALL, LOW = (0.010, 0.040, 0.050, 0.076), (0.060, 0.084, 0.010, 0.030)
SCENE = (0.0, 0.1, 0.0, 0.08)


@pytest.fixture(scope="module")
def rule_model(tmp_path_factory):
    return save_height_rule_checkpoint(tmp_path_factory.mktemp("rule") / "rule.pt")


def _scene(low_is_workpiece=True, low_height=0.008):
    """The floor (z = 0) with a 20 mm box and a low one (8 mm); both workpiece (or the tall one only)."""
    cloud = box_scene(boxes=(TALL, LOW))
    x, y = cloud.points[:, 0], cloud.points[:, 1]
    on_low = (x >= LOW[0]) & (x <= LOW[1]) & (y >= LOW[2]) & (y <= LOW[3])
    points = cloud.points.copy()
    points[on_low, 2] = low_height
    labels = cloud.labels.copy() if low_is_workpiece else np.where(on_low, 0, cloud.labels).astype(np.uint8)
    return PointCloud(points, labels=labels), on_low


def _values(z):
    """The rule model's logit difference: the standardized height (one point per cell, no holes)."""
    z = z.astype(np.float64)
    return (z - z.mean()) / z.std()


def _cell(floor_polygon):
    return Cell(kind="bin", floor_plane=np.array([0.0, 0.0, 1.0, 0.0]), support_plane=None,
                inner_polygon_xy=np.array([[-0.01, -0.01], [0.11, -0.01], [0.11, 0.09], [-0.01, 0.09]]),
                floor_polygon_xy=np.asarray(floor_polygon, np.float64), rim_z=0.05, floor_z=0.0, roi=SCENE)


WHOLE_FLOOR = [[-0.005, -0.005], [0.105, -0.005], [0.105, 0.085], [-0.005, 0.085]]
LEFT_FLOOR = [[-0.005, -0.005], [0.05, -0.005], [0.05, 0.085], [-0.005, 0.085]]  # the low box lies right of it


def test_the_bias_tips_cells_over_the_floor_by_the_margin(rule_model):
    cloud, on_low = _scene()
    value = _values(cloud.points[:, 2])
    low, tall = value[on_low][0], value[(cloud.labels == WORKPIECE) & ~on_low][0]
    margin = (low + tall) / 2
    needed = margin - low  # the low box is workpiece iff low + bias > margin
    for floor, bias, low_flips in ((WHOLE_FLOOR, 0.0, False), (WHOLE_FLOOR, needed - 0.05, False),
                                   (WHOLE_FLOOR, needed + 0.05, True), (WHOLE_FLOOR, 100.0, True),
                                   (LEFT_FLOOR, 100.0, False)):
        segmenter = Segmenter.load(rule_model, decision_margin=margin, height_prior=bias, cell=_cell(floor))
        result = segmenter.segment(cloud.points)
        expected = (value > margin) | (on_low & low_flips)
        assert np.array_equal(result.labels == WORKPIECE, expected), (floor is LEFT_FLOOR, bias)
        # The floor itself (0 mm) never is prior: only the boxes, over the outline; with the prior off, none.
        if bias == 0.0:
            assert result.frame_prior is None
            continue
        prior_cells = result.prepared.framing.from_frame(result.frame_prior, fill_value=False)
        assert prior_cells.sum() == (np.count_nonzero(value > 0) if floor is WHOLE_FLOOR else
                                     np.count_nonzero((value > 0) & ~on_low))
    with pytest.raises(Exception, match="height prior bias must be a number"):
        Segmenter.load(rule_model, height_prior=-1.0)


def _calibration_case(tmp_path, low_height):
    """(cloud, the low box's value, a candidate margin between the boxes' values, dataset, cell.json) for
    `binseg calibrate`: the two-box scene, both boxes workpiece, the whole floor under the outline."""
    cloud, on_low = _scene(low_height=low_height)
    value = _values(cloud.points[:, 2])
    low, tall = value[on_low][0], value[(cloud.labels == WORKPIECE) & ~on_low][0]
    margin = 0.25 * np.floor(4 * (low + tall) / 2)
    assert low < margin < tall
    data = tmp_path / "data"
    layout.write_dataset_info(data, {"source": "test"})
    layout.write_scan(data, 0, Scan(name="boxes", points=cloud.points, labels=cloud.labels, meta={}))
    cell = tmp_path / "cell.json"
    cell.write_text(json.dumps(_cell(WHOLE_FLOOR).to_json()))
    return cloud, value, low, margin, data, cell


def test_calibrate_measures_the_smallest_bias_that_tips_the_low_box(rule_model, tmp_path):
    cloud, value, low, margin, data, cell = _calibration_case(tmp_path, 0.008)
    biases = (0.0, 0.25, 0.5, 1.0, 2.0, 4.0)
    expected = min(b for b in biases if low + b > margin)
    out = tmp_path / "prior.pt"
    assert main(["calibrate", "--model", str(rule_model), "--data", str(data), "--out", str(out), "--all-scans",
                 "--cell", str(cell), "--margins", str(margin), "--height-priors", *map(str, biases),
                 "--no-progress"]) == 0
    meta = load_checkpoint(out).meta
    assert meta["decision_margin"] == margin and meta["height_prior_bias"] == expected
    # Every threshold candidate (2, 3, 5 mm; a cell has no noise) lets the 8 mm box through: of equals, the
    # highest is kept.
    assert meta["height_prior_min_height"] == 0.005 and meta["height_prior_noise_sigmas"] == 4.0
    assert meta["prior_calibration"]["table"][0]["point_mean_iou"] < 1.0  # bias 0 misses the low box
    backends = ("torch", "onnx") if importlib.util.find_spec("onnxruntime") else ("torch",)
    for backend in backends:
        segmenter = Segmenter.load(out, backend=backend, cell=cell)
        assert segmenter.height_prior == expected, backend
        assert np.array_equal(segmenter(cloud.points), cloud.labels), backend
    if "onnx" in backends:
        from binseg.network.export import export_onnx

        onnx_path = export_onnx(load_checkpoint(out), tmp_path / "prior.onnx")
        assert Segmenter.load(onnx_path, backend="onnx").height_prior == expected
    # segment records the bias, and --height-prior 0 turns the prior off (the low box is background again).
    npy = tmp_path / "scan.npy"
    np.save(npy, cloud.points)
    for option, workpiece in (([], int(cloud.labels.sum())), (["--height-prior", "0"], int((value > margin).sum()))):
        folder = tmp_path / f"seg{len(option)}"
        assert main(["segment", str(npy), "--model", str(out), "--cell", str(cell), "--out", str(folder),
                     *option]) == 0
        report = json.loads((folder / "report.json").read_text())
        assert report["counts"]["workpiece_points"] == workpiece, option
        assert report["model"]["height_prior_bias"] == (expected if not option else 0.0)
    # Calibrating the margin alone writes the prior off: a bias measured at another margin does not carry over.
    again = tmp_path / "again.pt"
    assert main(["calibrate", "--model", str(out), "--data", str(data), "--out", str(again), "--all-scans",
                 "--cell", str(cell), "--margins", str(margin), "--no-progress"]) == 0
    assert "height_prior_bias" not in load_checkpoint(again).meta
    assert main(["calibrate", "--model", str(rule_model), "--data", str(data), "--out", str(tmp_path / "bad.pt"),
                 "--all-scans", "--height-priors", "-1", "--no-progress"]) == 2
    assert not (tmp_path / "bad.pt").exists()


def test_calibrate_lowers_the_height_threshold_for_a_4_mm_box(rule_model, tmp_path):
    # A 4 mm box: the 5 mm threshold cannot tip it, 2 and 3 mm can, and of those equals 3 mm is kept.
    cloud, value, low, margin, data, cell = _calibration_case(tmp_path, 0.004)
    out = tmp_path / "prior.pt"
    assert main(["calibrate", "--model", str(rule_model), "--data", str(data), "--out", str(out), "--all-scans",
                 "--cell", str(cell), "--margins", str(margin), "--height-priors", "0", "1", "2", "4", "8",
                 "--no-progress"]) == 0
    meta = load_checkpoint(out).meta
    assert meta["height_prior_min_height"] == 0.003
    assert meta["height_prior_bias"] == min(b for b in (1, 2, 4, 8) if low + b > margin)
    rows = {(r["min_height"], r["bias"]): r["point_mean_iou"] for r in meta["prior_calibration"]["table"]}
    assert rows[(0.005, 8.0)] < rows[(0.003, 8.0)] == pytest.approx(1.0)
    assert np.array_equal(Segmenter.load(out, cell=cell)(cloud.points), cloud.labels)
    # Bad candidates are refused before anything runs.
    assert main(["calibrate", "--model", str(rule_model), "--data", str(data), "--out", str(tmp_path / "bad.pt"),
                 "--all-scans", "--height-priors", "--prior-min-heights", "500", "--no-progress"]) == 2
    assert not (tmp_path / "bad.pt").exists()


def test_training_frames_carry_the_prior_moved_with_the_labels(tmp_path):
    # A frame whose labels are its prior cells: after any augmentation and crop, the item's prior tensor must
    # still be 1 exactly where the labels are workpiece.
    from binseg.io.atomic import atomic_write_npz
    from binseg.training.dataset import Augmentation, FrameDataset
    from binseg.types import IGNORE

    rng = np.random.default_rng(0)
    prior = np.zeros((64, 64), bool)
    prior[10:30, 5:20] = prior[40:60, 30:62] = True
    is_grid = np.zeros((64, 64), bool)
    is_grid[2:62, 0:60] = True
    prior &= is_grid
    labels = np.where(is_grid, prior.astype(np.uint8), IGNORE).astype(np.uint8)
    frame = np.where(is_grid, rng.normal(0, 1, (64, 64)), 0).astype(np.float32)
    path = atomic_write_npz(tmp_path / "f.npz", compress=False, frame=frame, labels=labels, is_grid=is_grid,
                            padding_value=np.float32(0), pixel_size=np.float64(0.002), scale_m=np.float64(0.1),
                            prior=prior)
    for channels in (("height",), ("height", "slope")):
        dataset = FrameDataset([path] * 6, augmentation=Augmentation(scale=0.2), crop_size=32, seed=3,
                               input_channels=channels, with_prior=True)
        for index in range(6):
            x, y, p = dataset[index]
            assert x.shape == (len(channels), 32, 32) and p.shape == (32, 32)
            y, p = y.numpy(), p.numpy()
            assert np.array_equal(p[y != IGNORE] == 1, y[y != IGNORE] == 1), (channels, index)
        # The frames and labels are those of the same dataset without the prior (the draws do not depend on it).
        plain = FrameDataset([path] * 6, augmentation=Augmentation(scale=0.2), crop_size=32, seed=3,
                             input_channels=channels)
        assert all(np.array_equal(plain[i][1].numpy(), dataset[i][1].numpy()) for i in range(6))


def test_the_loss_sees_the_prior_vote():
    import torch

    from binseg.training.module import SegmentationModule

    torch.manual_seed(0)
    module = SegmentationModule(arch="unet", hyper={"base_channels": 2, "levels": 1}, learning_rate=1e-3,
                                in_channels=1, prior_bias=1.5)
    frames = torch.randn(2, 1, 32, 32)
    labels = torch.randint(0, 2, (2, 32, 32))
    prior = (torch.rand(2, 32, 32) > 0.5).float()
    logits, _ = module._logits_and_targets(frames, labels, prior)
    plain = module.model(frames)
    assert torch.allclose(logits[:, WORKPIECE], plain[:, WORKPIECE] + 1.5 * prior)
    assert torch.allclose(logits[:, 1 - WORKPIECE], plain[:, 1 - WORKPIECE])
    assert torch.allclose(module._logits_and_targets(frames, labels)[0], plain)


def test_bin_view_frames_hold_the_prior_segment_finds(tmp_path):
    from binseg.io.layout import write_dataset_info, write_scan
    from binseg.localization import locate_bin
    from binseg.localization.scenes import make_tote_scene, random_tote_scene
    from binseg.config import PreprocessConfig
    from binseg.height_prior import HeightPrior
    from binseg.pipeline import segment_cloud
    from binseg.training.dataset import list_scan_sources, prepare_frame

    points = make_tote_scene(random_tote_scene(3, num_parts=8))
    write_dataset_info(tmp_path / "d", {"name": "tote"})
    write_scan(tmp_path / "d", 0, Scan(points=points, labels=np.zeros(len(points), np.uint8), meta={}))
    (source,) = list_scan_sources([tmp_path / "d"])
    config = PreprocessConfig(frame_size=256, pixel_size=0.002, pixel_size_rule="auto", fill_kernel=3,
                              height_input="floor")
    prior = HeightPrior(bias=1.5, min_height=0.002, noise_sigmas=2.0)
    with np.load(prepare_frame(source, config, tmp_path / "cache", view="bin", prior=prior)) as archive:
        stored = archive["prior"]
    located = locate_bin(points)
    result = segment_cloud(PointCloud(points), lambda x: np.zeros((1, 2) + x.shape[2:], np.float32), config,
                           region=located, height_prior=prior)
    assert stored.any() and np.array_equal(stored, result.frame_prior)
    with pytest.raises(Exception, match="needs the bin view"):
        prepare_frame(source, config, tmp_path / "cache", view="whole", prior=prior)
