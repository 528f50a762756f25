"""Scene randomization: every factor recorded and reproducible from the seed, the bin truth checked against
the mesh by ray casting, scenes without a bin, exact labels, sensors and cameras, the CLI. Tiny scans."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

pytest.importorskip("pybullet")
o3d = pytest.importorskip("open3d")
shapely_geometry = pytest.importorskip("shapely.geometry")

from binseg._checks import InputError  # noqa: E402
from binseg.cli import main  # noqa: E402
from binseg.io import layout  # noqa: E402
from binseg.simulation import simulate_dataset, simulate_scene  # noqa: E402
from binseg.simulation.preview import scan_caption  # noqa: E402
from binseg.simulation.procedural import BinShape, procedural_bin  # noqa: E402
from binseg.simulation.randomize import FACTORS, SCENE_FACTORS, check_factors, draw_view, plan_scene  # noqa: E402
from binseg.simulation.sensor import SENSORS, aimed_camera, sensor_intrinsics  # noqa: E402
from binseg.simulation.truth import read_bin_truth  # noqa: E402
from binseg.simulation.workpieces import builtin_workpiece  # noqa: E402
from binseg.types import BACKGROUND, IGNORE, SEMANTIC_CLASSES, WORKPIECE  # noqa: E402

TINY = dict(workpiece="washer", num_parts=3, resolution=40, scans_per_scene=2, views_per_fill=2, randomize=True)
#: A soft, damaged-looking drafted tote on a table: every outline feature at once.
TOTE = dict(scene_kind="bin", bin_style="soft", bin_length=0.4, bin_width=0.3, bin_depth=0.2, draft_deg=12.0,
            corner_radius=0.04, sag=0.015, crush=0.02, notch_depth=0.0, rim_width=0.02, lip_height=0.02,
            num_ribs=3, foot_height=0.02, support="table", support_height=0.75, bin_yaw_deg=17.0)


def _scene_mesh(mesh):
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    return scene


def _cast(scene, origins, directions):
    rays = np.hstack([origins, directions]).astype(np.float32)
    return scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(np.float64)


def _signed_area(polygon):
    x, y = polygon[:, 0], polygon[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


# --- factors: recorded, fixed, reproducible --------------------------------------------------------------

def test_same_seed_gives_identical_scans_and_the_recorded_factors_rebuild_them():
    first = simulate_scene(seed=11, **TINY)
    second = simulate_scene(seed=11, **TINY)
    for a, b in zip(first, second):
        assert json.dumps(a.meta, sort_keys=True) == json.dumps(b.meta, sort_keys=True)
        for name in ("points", "labels", "semantic", "instances"):
            assert getattr(a, name).tobytes() == getattr(b, name).tobytes()
    assert set(first[0].meta["factors"]) >= set(FACTORS)             # every factor is recorded
    assert first[0].meta["factors"]["standoff"] != first[1].meta["factors"]["standoff"]  # a new camera per view
    rebuilt = simulate_scene(seed=11, factors={k: v for k, v in first[1].meta["factors"].items() if k in FACTORS},
                             **TINY)
    assert rebuilt[1].points.tobytes() == first[1].points.tobytes()
    other = simulate_scene(seed=12, **TINY)
    assert other[0].meta["factors"] != first[0].meta["factors"]


def test_fixed_factors_are_used_and_leave_the_others_alone():
    free = plan_scene(seed=5).factors
    fixed = plan_scene(seed=5, fixed={"num_clutter": 9, "bin_yaw_deg": -90.0}).factors
    assert fixed["num_clutter"] == 9 and fixed["bin_yaw_deg"] == -90.0
    assert {k: v for k, v in fixed.items() if k not in ("num_clutter", "bin_yaw_deg")} == \
        {k: v for k, v in free.items() if k not in ("num_clutter", "bin_yaw_deg")}
    plan = plan_scene(seed=3, fixed={"sensor": "realsense", "support": "conveyor", "robot": True})
    assert (plan.factors["sensor"], plan.factors["support"], plan.factors["robot"]) == ("realsense", "conveyor", True)
    camera, view = draw_view(plan, seed=3, scan_index=0, resolution=32, fixed={"tilt_deg": 0.0, "roll_deg": 0.0,
                                                                                "standoff": 1.5})
    assert view["tilt_deg"] == 0.0 and view["standoff"] == 1.5
    np.testing.assert_allclose(camera.T_world_from_cam[:3, 2], [0, 0, -1], atol=1e-12)


def test_random_scenes_cover_the_factor_space():
    plans = [plan_scene(seed=seed) for seed in range(40)]
    factors = [p.factors for p in plans]
    assert {f["support"] for f in factors} == {"floor", "pallet", "table", "conveyor"}
    assert {"box", "drafted", "soft", "damaged", "lattice", "tray"} <= {f["bin_style"] for f in factors}
    assert len({f["sensor"] for f in factors}) >= 3
    assert all(f["draft_deg"] is None or 0 <= f["draft_deg"] <= 20 for f in factors)
    for plan in plans[:8]:
        _, view = draw_view(plan, seed=0, scan_index=0, resolution=64)
        assert 0.5 <= view["standoff"] <= 2.5 and 0 <= view["tilt_deg"] <= 30


def test_bad_factors_are_refused_clearly():
    with pytest.raises(InputError, match="unknown scene factor 'colour'; choose from: scene_kind"):
        check_factors({"colour": 1})
    with pytest.raises(InputError, match=r"--tilt-deg must be a number in 0\.\.60, got 75"):
        check_factors({"tilt_deg": 75})
    with pytest.raises(InputError, match="--sensor must be one of phoxi-s"):
        check_factors({"sensor": "kinect"})
    with pytest.raises(InputError, match="need randomize"):
        simulate_scene(factors={"tilt_deg": 5.0}, resolution=16)
    with pytest.raises(InputError, match="--bin-style mesh needs --bin"):
        plan_scene(seed=0, fixed={"bin_style": "mesh"})


# --- truth against the mesh --------------------------------------------------------------------------------

def test_bin_truth_matches_the_mesh_by_ray_casting():
    plan = plan_scene(seed=2, fixed=TOTE)
    truth = read_bin_truth({"bin_truth": plan.truth})
    bin_mesh = plan.static_meshes[0]
    assert bin_mesh.semantic == 2
    scene = _scene_mesh(bin_mesh)
    centre = plan.T_world_from_bin[:3, 3]
    # floor: a ray straight down through the opening at the centre meets the inner floor at floor_z
    down = _cast(scene, np.array([[centre[0], centre[1], 5.0]]), np.array([[0, 0, -1.0]]))
    assert 5.0 - down[0] == pytest.approx(truth["floor_z"], abs=1e-5)
    a, b, c, d = truth["floor_plane"]
    assert (a, b, c) == pytest.approx((0, 0, 1)) and -d == pytest.approx(truth["floor_z"])
    assert truth["rim_z"] - truth["floor_z"] == pytest.approx(0.2)
    # the bin stands on the table: its lowest point lies on the support plane
    assert bin_mesh.vertices[:, 2].min() == pytest.approx(0.75, abs=1e-9)
    assert truth["support_plane"] == pytest.approx([0, 0, 1, -0.75])
    # outlines: horizontal rays from the centre meet the inside wall where the polygons say
    angles = np.linspace(0, 2 * np.pi, 36, endpoint=False)
    directions = np.column_stack([np.cos(angles), np.sin(angles), np.zeros(36)])
    for key, z, slack in (("inner_rim_polygon_xy", truth["rim_z"] - 1e-4, 1e-4 * math.tan(math.radians(12))),
                          ("inner_floor_polygon_xy", truth["floor_z"] + 1e-4, 1e-4 * math.tan(math.radians(12)))):
        polygon = truth[key]
        assert _signed_area(polygon) > 0                                     # counter-clockwise
        reach = _cast(scene, np.tile([centre[0], centre[1], z], (36, 1)), directions)
        outline = shapely_geometry.Polygon(polygon).exterior
        for direction, distance in zip(directions, reach):
            ray = shapely_geometry.LineString([centre[:2], centre[:2] + 3 * direction[:2]])
            expected = shapely_geometry.Point(centre[:2]).distance(outline.intersection(ray))
            assert distance == pytest.approx(expected, abs=2e-3 + slack)   # the outline's straight chords


def test_drafted_rim_is_wider_than_the_floor_by_depth_times_tan():
    shape = BinShape(length=0.5, width=0.3, depth=0.25, draft_deg=15.0, corner_radius=0.0)
    model = procedural_bin(shape)
    grow = 0.25 * math.tan(math.radians(15.0))
    assert np.abs(model.rim_polygon_xy).max(axis=0) == pytest.approx([0.25 + grow, 0.15 + grow])
    assert np.abs(model.floor_polygon_xy).max(axis=0) == pytest.approx([0.25, 0.15])
    assert model.vertices[:, 2].max() == pytest.approx(0.25)                 # the rim is the top


def test_floor_fillet_curves_the_floor_up_into_the_wall_as_a_quarter_circle():
    fillet = 0.03
    shape = BinShape(length=0.4, width=0.3, depth=0.2, corner_radius=0.05, floor_fillet=fillet)
    model = procedural_bin(shape)
    scene = _scene_mesh(model)
    # Straight down at y = 0, a distance `gap` in from the +x wall (x = 0.2): the circle of radius f tangent
    # to floor and wall is at height f - sqrt(f^2 - (f - gap)^2).
    gaps = np.array([0.001, 0.005, 0.01, 0.02, 0.029, 0.04])
    origins = np.column_stack([0.2 - gaps, np.zeros(len(gaps)), np.full(len(gaps), 1.0)])
    heights = 1.0 - _cast(scene, origins, np.tile([0, 0, -1.0], (len(gaps), 1)))
    expected = np.where(gaps < fillet, fillet - np.sqrt(fillet ** 2 - (fillet - np.minimum(gaps, fillet)) ** 2), 0)
    np.testing.assert_allclose(heights, expected, atol=6e-4)  # six straight segments per quarter circle
    # The flat floor ends where the fillet begins; the rim is unchanged.
    assert np.abs(model.floor_polygon_xy).max(axis=0) == pytest.approx([0.2 - fillet, 0.15 - fillet])
    assert np.abs(model.rim_polygon_xy).max(axis=0) == pytest.approx([0.2, 0.15])
    # Larger than the corner radius: the flat floor's corners become sharp, never folded; 0 keeps the sharp edge.
    wide = procedural_bin(BinShape(length=0.4, width=0.3, depth=0.2, corner_radius=0.01, floor_fillet=0.06))
    assert np.abs(wide.floor_polygon_xy).max(axis=0) == pytest.approx([0.14, 0.09])
    assert _signed_area(wide.floor_polygon_xy) == pytest.approx(0.28 * 0.18)  # the inset rectangle, unfolded
    sharp = procedural_bin(BinShape(length=0.4, width=0.3, depth=0.2, corner_radius=0.05))
    assert np.abs(sharp.floor_polygon_xy).max(axis=0) == pytest.approx([0.2, 0.15])
    with pytest.raises(InputError, match="floor_fillet"):
        BinShape(floor_fillet=-0.01)
    # The randomizer draws fillets for moulded styles and records them.
    drawn = [plan_scene(seed=seed).factors for seed in range(40)]
    fillets = [f["floor_fillet"] for f in drawn if f["bin_style"] in ("drafted", "soft", "tray", "damaged")]
    assert any(v > 0 for v in fillets) and all(0 <= v <= 0.12 for v in fillets)
    assert all(f["floor_fillet"] in (0.0, None) for f in drawn if f["bin_style"] in ("box", "lattice"))


def test_user_bin_meshes_from_shared(shared_dir):
    folder = shared_dir / "cad" / "bins"
    styles = set()
    for seed in range(4):
        plan = plan_scene(seed=seed, bin=folder, fixed={"scene_kind": "bin"})
        styles.add(plan.surroundings["bin_file"])
        truth = plan.truth
        mesh = plan.static_meshes[0]
        low, high = mesh.vertices.min(axis=0), mesh.vertices.max(axis=0)
        assert plan.factors["bin_style"] == "mesh"
        assert truth["rim_z"] == pytest.approx(high[2], abs=1e-6)             # the opening is up
        rim = np.asarray(truth["inner_rim_polygon_xy"])
        assert (rim >= low[:2] - 1e-6).all() and (rim <= high[:2] + 1e-6).all()
        assert truth["floor_z"] > low[2]
    assert len(styles) >= 2


# --- scenes without a bin, labels ----------------------------------------------------------------------------

def test_scene_without_a_bin_is_a_flat_surface():
    scans = simulate_scene(seed=4, factors={"scene_kind": "flat_surface", "support": "table", "support_height": 0.8,
                                            "robot": False, "num_clutter": 0, "num_neighbours": 0},
                           noise="ideal", **{**TINY, "num_parts": 4})
    truth = read_bin_truth(scans[-1])
    assert truth["kind"] == "flat_surface"
    assert truth["floor_plane"] == pytest.approx([0, 0, 1, -0.8]) and truth["rim_z"] == truth["floor_z"] == 0.8
    scan = scans[-1]
    assert not (scan.semantic == 2).any()                                     # no bin anywhere
    parts = scan.labels == WORKPIECE
    assert parts.any()
    assert (scan.points[parts][:, 2] >= 0.8 - 1e-4).all()                    # parts lie on the table
    table = (scan.semantic == 1) & (np.abs(scan.points[..., 2] - 0.8) < 1e-4)
    assert table.sum() > 100


def test_labels_are_exact_in_a_cluttered_randomized_scene():
    fixed = {**TOTE, "robot": True, "num_clutter": 4, "num_neighbours": 2, "tilt_deg": 20.0, "standoff": 1.2}
    scans = simulate_scene(seed=7, factors=fixed, noise="ideal", **{**TINY, "num_parts": 5, "resolution": 64})
    part = builtin_workpiece("washer")
    low, high = part.vertices.min(axis=0) - 1e-4, part.vertices.max(axis=0) + 1e-4
    for scan in scans:
        valid = np.isfinite(scan.points).all(axis=-1)
        assert ((scan.labels == WORKPIECE) == ((scan.semantic == 3) & valid)).all()
        assert (scan.labels[valid & (scan.semantic != 3)] == BACKGROUND).all() and (scan.labels[~valid] == IGNORE).all()
        assert {1, 2, 3} <= set(np.unique(scan.semantic)) <= set(SEMANTIC_CLASSES)
        assert scan.meta["semantic_classes"] == {str(value): name for value, name in SEMANTIC_CLASSES.items()}
        for record in scan.meta["parts"]:
            pose = np.asarray(record["T_world_from_part"])
            pixels = scan.instances == record["instance"]
            local = (scan.points[pixels].astype(np.float64) - pose[:3, 3]) @ pose[:3, :3]
            assert ((local >= low) & (local <= high)).all()                 # each pixel lies on its own part
        inside = shapely_geometry.Polygon(read_bin_truth(scan)["inner_rim_polygon_xy"])
        for record in scan.meta["parts"]:
            assert inside.contains(shapely_geometry.Point(np.asarray(record["T_world_from_part"])[:2, 3]))
    seen = {SEMANTIC_CLASSES[value] for scan in scans for value in np.unique(scan.semantic)}
    assert {"neighbour bin", "clutter", "robot"} <= seen          # the surroundings carry the table's ids


# --- sensors and cameras -------------------------------------------------------------------------------------

def test_sensor_intrinsics_and_camera_geometry():
    for spec in SENSORS.values():
        k = sensor_intrinsics(spec, 100)
        assert math.degrees(2 * math.atan(50 / k.fy)) == pytest.approx(spec.fov_deg[1])
    k = sensor_intrinsics(SENSORS["zivid"], 100)
    target = np.array([0.1, -0.2, 0.5])
    camera = aimed_camera(intrinsics=k, target=target, standoff=1.3, tilt_deg=25.0, azimuth_deg=60.0, roll_deg=30.0)
    axis = camera.T_world_from_cam[:3, 2]
    assert math.degrees(math.acos(-axis[2])) == pytest.approx(25.0)
    assert math.degrees(math.atan2(axis[1], axis[0])) == pytest.approx(60.0)
    assert np.linalg.norm(camera.position - target) == pytest.approx(1.3)
    assert np.linalg.det(camera.T_world_from_cam[:3, :3]) == pytest.approx(1.0)
    flat = aimed_camera(intrinsics=k, target=target, standoff=1.3, tilt_deg=25.0, azimuth_deg=60.0, roll_deg=0.0)
    cos_roll = float(camera.T_world_from_cam[:3, 0] @ flat.T_world_from_cam[:3, 0])
    assert math.degrees(math.acos(cos_roll)) == pytest.approx(30.0)


def test_the_bin_rim_is_in_view_of_drawn_cameras():
    plan = plan_scene(seed=8, fixed=TOTE)
    rim = np.asarray(plan.truth["inner_rim_polygon_xy"])
    for index in range(5):
        camera, view = draw_view(plan, seed=8, scan_index=index, resolution=48)
        assert view["bin_rim_in_view"]
        local = (np.column_stack([rim, np.full(len(rim), plan.truth["rim_z"])]) - camera.position) \
            @ camera.T_world_from_cam[:3, :3]
        u = camera.intrinsics.fx * local[:, 0] / local[:, 2] + camera.intrinsics.cx
        v = camera.intrinsics.fy * local[:, 1] / local[:, 2] + camera.intrinsics.cy
        assert (u > 0).all() and (u < 47).all() and (v > 0).all() and (v < 47).all()


def test_drawn_cameras_see_the_whole_floor_within_the_sensors_range():
    # Scenes whose tilted views put the far side of the floor beyond the working range before the range was
    # checked per view (seeds 23, 49, 57 had 2-4 such views of 4). The depth is computed here from the pose.
    for seed in (23, 49, 57):
        plan = plan_scene(seed=seed, fixed={"scene_kind": "bin"})
        near, far = plan.sensor.working_range
        floor = np.asarray(plan.truth["inner_floor_polygon_xy"])
        rim = np.asarray(plan.truth["inner_rim_polygon_xy"])
        corners = np.vstack([np.column_stack([floor, np.full(len(floor), plan.truth["floor_z"])]),
                             np.column_stack([rim, np.full(len(rim), plan.truth["rim_z"])])])
        for index in range(4):
            camera, view = draw_view(plan, seed=seed, scan_index=index, resolution=48)
            depth = (corners - camera.position) @ camera.T_world_from_cam[:3, 2]
            assert near <= depth.min() and depth.max() <= far, (seed, index, view)


# --- dataset and CLI -----------------------------------------------------------------------------------------

def _scan_files(folder):
    return {p.relative_to(folder): p.read_bytes() for p in sorted(layout.scans_root(folder).rglob("*")) if p.is_file()}


def test_randomized_dataset_is_byte_identical_and_uncropped_by_default(tmp_path):
    options = dict(num_scans=2, workpiece="washer", seed=3, resolution=32, scans_per_scene=2, num_parts=2,
                   progress=False, randomize=True, views_per_fill=2)
    first = simulate_dataset(tmp_path / "a", **options)
    assert _scan_files(first) == _scan_files(simulate_dataset(tmp_path / "b", **options))
    scan = layout.read_scan(layout.scan_dir(first, 1))
    assert "roi_xy" not in scan.meta and len(scan.meta["bin_roi_xy"]) == 4
    assert read_bin_truth(layout.scan_dir(first, 1))["kind"] in ("bin", "flat_surface")
    cropped = simulate_dataset(tmp_path / "c", **{**options, "crop_to_bin": True})
    meta = layout.read_scan(layout.scan_dir(cropped, 0)).meta
    assert meta["roi_xy"] == meta["bin_roi_xy"]
    info = layout.read_dataset_info(first)
    assert info["simulation"]["randomize"] is True and info["semantic_classes"]["6"] == "robot"


def test_cli_randomize_fixes_factors_and_preview_shows_them(tmp_path, capsys):
    out = tmp_path / "data"
    argv = ["simulate", "--out", str(out), "--scans", "2", "--randomize", "--sensor", "zivid", "--tilt-deg", "10",
            "--support", "pallet", "--robot", "no", "--workpiece", "washer", "--parts", "2", "--resolution", "32",
            "--scans-per-scene", "2", "--no-pictures"]
    assert main(argv) == 0
    meta = layout.read_scan(layout.scan_dir(out, 1)).meta
    factors = meta["factors"]
    assert (factors["sensor"], factors["tilt_deg"], factors["support"], factors["robot"]) == ("zivid", 10.0, "pallet", False)
    assert meta["noise"]["name"] == "zivid"
    caption = " ".join(scan_caption(meta))
    assert "zivid" in caption and "pallet" in caption and "tilt 10" in caption
    sheet = tmp_path / "sheet.png"
    assert main(["preview", str(out), "--out", str(sheet)]) == 0 and sheet.stat().st_size > 0
    capsys.readouterr()
    assert main(["simulate", "--out", str(tmp_path / "x"), "--scans", "1", "--tilt-deg", "5"]) == 2
    assert "add --randomize" in capsys.readouterr().err
    assert main(["simulate", "--out", str(tmp_path / "y"), "--scans", "1", "--randomize", "--tilt-deg", "80"]) == 2
    assert "--tilt-deg must be a number in 0..60" in capsys.readouterr().err
    no_bin = tmp_path / "flat"
    assert main(["simulate", "--out", str(no_bin), "--scans", "1", "--randomize", "--no-bin", "--workpiece", "washer",
                 "--parts", "2", "--resolution", "24", "--scans-per-scene", "1", "--no-pictures"]) == 0
    assert read_bin_truth(layout.scan_dir(no_bin, 0))["kind"] == "flat_surface"


def test_randomize_defaults_to_8_scans_per_scene(tmp_path):
    out = tmp_path / "data"
    assert main(["simulate", "--out", str(out), "--scans", "9", "--randomize", "--workpiece", "washer", "--parts", "1",
                 "--resolution", "16", "--no-pictures"]) == 0
    assert layout.read_dataset_info(out)["simulation"]["scans_per_scene"] == 8
    last_of_first, first_of_second = (layout.read_scan(layout.scan_dir(out, i)).meta for i in (7, 8))
    assert (last_of_first["scene"], last_of_first["scan_in_scene"]) == (0, 7)
    assert (first_of_second["scene"], first_of_second["scan_in_scene"]) == (1, 0)
    # without --randomize the default stays 4; an explicit value wins in both
    assert main(["simulate", "--out", str(tmp_path / "fixed"), "--scans", "1", "--bin", "euro_eighth", "--workpiece",
                 "washer", "--parts", "1", "--resolution", "16", "--no-pictures"]) == 0
    assert layout.read_dataset_info(tmp_path / "fixed")["simulation"]["scans_per_scene"] == 4
    assert main(["simulate", "--out", str(tmp_path / "three"), "--scans", "1", "--randomize", "--workpiece", "washer",
                 "--parts", "1", "--resolution", "16", "--no-pictures", "--scans-per-scene", "3"]) == 0
    assert layout.read_dataset_info(tmp_path / "three")["simulation"]["scans_per_scene"] == 3


def test_close_view_moves_the_camera_in_and_draws_nothing():
    """close_view is never drawn (fixed to no, the camera is the default one) and, fixed to yes, puts
    the camera at 45-80 % of the distance the whole rim needs (the least the drawn range allows), recorded."""
    for seed in range(6):
        plan = plan_scene(seed=seed, fixed={"scene_kind": "bin"})
        low = plan.standoff_range[0]
        near = plan.sensor.working_range[0]
        default, view = draw_view(plan, seed=seed, scan_index=0, resolution=64)
        again, _ = draw_view(plan, seed=seed, scan_index=0, resolution=64, fixed={"close_view": False})
        np.testing.assert_array_equal(default.T_world_from_cam, again.T_world_from_cam)
        _, close = draw_view(plan, seed=seed, scan_index=0, resolution=64, fixed={"close_view": True})
        assert view["close_view"] is False and close["close_view"] is True
        assert max(near + 0.01, 0.45 * low) - 1e-6 <= close["standoff"] <= max(near + 0.02, 0.8 * low) + 1e-6
        assert close["standoff"] < view["standoff"]


def test_far_returns_let_the_room_beyond_the_working_range_come_back_and_draw_nothing():
    """far_returns is never drawn (a scene without it equals one fixed to no, point for point) and, fixed to yes,
    lets a RealSense-like sensor (working range 0.3-3 m) return the room beyond 3 m: more points, some deeper than
    3 m along the optical axis, none beyond 10 m, and the factor and range recorded."""
    from binseg.simulation.scene import FAR_RETURN_RANGE

    fixed = {"scene_kind": "bin", "sensor": "realsense", "support": "table", "support_height": 0.9,
             "standoff": 2.4, "tilt_deg": 28.0, "close_view": False}
    common = dict(workpiece="washer", num_parts=3, resolution=64, scans_per_scene=1, randomize=True, seed=11)
    plain, = simulate_scene(**common, factors=fixed)
    same, = simulate_scene(**common, factors={**fixed, "far_returns": False})
    far, = simulate_scene(**common, factors={**fixed, "far_returns": True})
    np.testing.assert_array_equal(plain.points, same.points)
    assert plain.meta["factors"]["far_returns"] is False and far.meta["factors"]["far_returns"] is True
    assert far.meta["noise"]["depth_range"] == [0.3, FAR_RETURN_RANGE] == [0.3, 10.0]
    pose = np.asarray(far.meta["camera"]["T_world_from_cam"])
    # Depth along the optical axis, as the sensor's range counts it.
    depth = {name: (scan.points.reshape(-1, 3) - pose[:3, 3]) @ pose[:3, 2] for name, scan in
             (("plain", plain), ("far", far))}
    seen = {name: np.isfinite(d) for name, d in depth.items()}
    assert seen["far"].sum() > seen["plain"].sum()
    assert depth["plain"][seen["plain"]].max() <= 3.0 + 1e-3
    assert 3.0 < depth["far"][seen["far"]].max() <= FAR_RETURN_RANGE + 1e-3
