"""Noise model statistics against their parameters: depth std on a flat floor at a known distance, the shadow
behind a box of known height from a projector at a known baseline, quantization, grazing dropouts."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("open3d")
trimesh = pytest.importorskip("trimesh")

from binseg.simulation.bins import builtin_bin  # noqa: E402
from binseg.simulation.noise import NOISE_MODELS, NoiseModel, resolve_noise  # noqa: E402
from binseg.simulation.scene import camera_for_bin, render_scan  # noqa: E402
from binseg.simulation.workpieces import workpiece_from_mesh  # noqa: E402
from binseg._checks import InputError  # noqa: E402

BIN = builtin_bin("euro_eighth")


def _box(extents):
    mesh = trimesh.creation.box(extents=extents)
    return workpiece_from_mesh("box", mesh.vertices, mesh.faces)


def test_depth_noise_std_on_a_flat_floor_matches_sigma():
    model = NoiseModel(name="test", sigma_at_1m=0.001)
    camera = camera_for_bin(BIN, resolution=64)
    arrays = render_scan(BIN, [], [], camera, model, np.random.default_rng(0))
    floor = np.isfinite(arrays["ideal_depth"]) & (np.abs(arrays["points"][..., 2]) < 0.05)
    floor &= arrays["semantic"] == 2
    distance = camera.T_world_from_cam[2, 3]               # the bin floor top is at z = 0
    error = (arrays["depth"] - arrays["ideal_depth"])[floor]
    assert floor.sum() > 1500
    assert error.std() == pytest.approx(0.001 * distance ** 2, rel=0.06)
    assert abs(error.mean()) < 3 * 0.001 * distance ** 2 / np.sqrt(floor.sum())


def test_quantization_step():
    model = NoiseModel(name="test", sigma_at_1m=0.001, quantization=0.0005)
    arrays = render_scan(BIN, [], [], camera_for_bin(BIN, resolution=32), model, np.random.default_rng(0))
    depth = arrays["depth"][np.isfinite(arrays["depth"])].astype(np.float64)
    np.testing.assert_allclose(depth / 0.0005, np.round(depth / 0.0005), atol=2e-3)


def test_shadow_behind_a_box_has_the_width_of_the_projector_geometry():
    """Projector 0.5 m to the -x side of the camera: a box of height h with its +x face at x1 hides the floor
    from x1 to x1 + (x1 + b) * h / (Zc - h) (similar triangles), and only there."""
    baseline, height = 0.5, 0.15
    model = NoiseModel(name="shadow", baseline=(-baseline, 0.0, 0.0))
    part = _box((0.06, 0.1, height))
    pose = np.eye(4)
    pose[:3, 3] = [-0.08, 0.0, height / 2]                 # box spans x in [-0.11, -0.05]
    camera = camera_for_bin(BIN, resolution=96)
    arrays = render_scan(BIN, [part], [pose], camera, model, np.random.default_rng(0))
    ideal = render_scan(BIN, [part], [pose], camera, NoiseModel(), np.random.default_rng(0))
    cam_z, x1 = camera.T_world_from_cam[2, 3], -0.05
    shadow_end = -baseline + (x1 + baseline) * cam_z / (cam_z - height)
    points = ideal["points"]
    on_floor = (ideal["semantic"] == 2) & (np.abs(points[..., 2]) < 1e-4) & (np.abs(points[..., 1]) < 0.04)
    hole = ~np.isfinite(arrays["depth"])
    inside = on_floor & (points[..., 0] > x1 + 0.003) & (points[..., 0] < shadow_end - 0.003)
    # beyond the shadow, and before the box (but clear of the -x bin wall's own shadow, which ends at -0.151)
    outside = on_floor & ((points[..., 0] > shadow_end + 0.003) | ((points[..., 0] < -0.115) & (points[..., 0] > -0.145)))
    assert inside.sum() >= 20 and outside.sum() > 100
    assert hole[inside].mean() == 1.0
    assert hole[outside].mean() == 0.0
    top = (ideal["instances"] == 1) & (points[..., 2] > height - 1e-4)
    assert top.sum() > 50 and not hole[top].any()          # the box top is lit (its +x face is not)


def test_grazing_surfaces_drop_out():
    model = NoiseModel(name="grazing", grazing_start_deg=60.0, grazing_end_deg=70.0)
    camera = camera_for_bin(BIN, resolution=64)
    ideal = render_scan(BIN, [], [], camera, NoiseModel(), np.random.default_rng(0))
    arrays = render_scan(BIN, [], [], camera, model, np.random.default_rng(0))
    hole = ~np.isfinite(arrays["depth"])
    inner_wall = (ideal["semantic"] == 2) & (ideal["points"][..., 2] > 0.01) & (ideal["points"][..., 2] < 0.19)
    floor = (ideal["semantic"] == 2) & (np.abs(ideal["points"][..., 2]) < 1e-4)
    assert inner_wall.sum() > 10
    assert hole[inner_wall].mean() == 1.0 and hole[floor].mean() == 0.0


def test_flying_pixels_lie_between_the_surfaces():
    model = NoiseModel(name="flying", flying_pixel_prob=1.0, edge_jump=0.02)
    part = _box((0.1, 0.1, 0.08))
    pose = np.eye(4)
    pose[:3, 3] = [0.0, 0.0, 0.04]
    camera = camera_for_bin(BIN, resolution=64)
    ideal = render_scan(BIN, [part], [pose], camera, NoiseModel(), np.random.default_rng(0))
    arrays = render_scan(BIN, [part], [pose], camera, model, np.random.default_rng(0))
    moved = np.abs(arrays["depth"] - ideal["depth"]) > 1e-6
    assert moved.sum() > 20
    # each flying pixel lies between its own surface and a 4-neighbour's (here: box top, floor, rim, ground)
    padded = np.pad(ideal["depth"], 1, mode="edge")
    stack = np.stack([padded[1:-1, 1:-1], padded[:-2, 1:-1], padded[2:, 1:-1], padded[1:-1, :-2], padded[1:-1, 2:]])
    low, high = stack.min(axis=0), stack.max(axis=0)
    depth = arrays["depth"]
    assert ((depth[moved] >= low[moved] - 1e-5) & (depth[moved] <= high[moved] + 1e-5)).all()


def test_phoxi_model_is_realistic_and_reproducible():
    camera = camera_for_bin(BIN, resolution=48)
    first = render_scan(BIN, [], [], camera, NOISE_MODELS["phoxi"], np.random.default_rng(4))
    second = render_scan(BIN, [], [], camera, NOISE_MODELS["phoxi"], np.random.default_rng(4))
    np.testing.assert_array_equal(first["depth"], second["depth"])
    holes = ~np.isfinite(first["depth"])
    assert 0.01 < holes.mean() < 0.5
    assert NOISE_MODELS["ideal"].is_ideal and not NOISE_MODELS["phoxi"].is_ideal
    assert NOISE_MODELS["phoxi"].to_json()["baseline"] == [-0.2, 0.0, 0.0]
    with pytest.raises(InputError, match="unknown noise model"):
        resolve_noise("tof")
