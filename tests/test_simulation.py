"""Simulator: physics sanity, exact sensor geometry, labels vs instances vs poses, dataset determinism and
resume, bad input, CLI. Small bins, few parts, 32-96 pixel images."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pybullet")
pytest.importorskip("open3d")
trimesh = pytest.importorskip("trimesh")

from binseg._checks import InputError  # noqa: E402
from binseg.cli import main  # noqa: E402
from binseg.io import layout  # noqa: E402
from binseg.simulation import list_bins, list_workpieces, simulate_dataset, simulate_scene  # noqa: E402
from binseg.simulation.bins import builtin_bin, load_bin  # noqa: E402
from binseg.simulation.dataset import parse_shard  # noqa: E402
from binseg.simulation.noise import NoiseModel  # noqa: E402
from binseg.simulation.physics import DropPhysics  # noqa: E402
from binseg.simulation.scene import camera_for_bin, fill_counts, render_scan  # noqa: E402
from binseg.simulation.workpieces import (builtin_workpiece, load_workpiece, random_flat_workpiece,  # noqa: E402
                                         random_workpiece, workpiece_from_mesh)
from binseg.types import IGNORE, WORKPIECE  # noqa: E402

IDEAL = NoiseModel()


def _plate(extents=(0.1, 0.08, 0.01)):
    box = trimesh.creation.box(extents=extents)
    return workpiece_from_mesh("plate", box.vertices, box.faces)


def _pose(x=0.0, y=0.0, z=0.005):
    pose = np.eye(4)
    pose[:3, 3] = [x, y, z]
    return pose


# --- models -------------------------------------------------------------------------------------------

def test_builtins_are_listed_and_build():
    assert len(list_bins()) >= 7 and {"paper_small", "paper_large", "lattice_box"} <= set(list_bins())
    names = [n for n in list_workpieces() if not n.startswith("random")]
    assert len(names) == 12
    for name in names:
        part = builtin_workpiece(name)
        assert np.abs(part.vertices.mean(axis=0)).max() < part.radius  # centred near the centre of mass
        assert 0.0015 <= part.extents.min() and part.extents.max() <= 0.2 and part.mass > 0
    for name in list_bins():
        model = builtin_bin(name)
        assert model.vertices[:, 2].max() == pytest.approx(model.inner_size[2], abs=1e-9)


def test_random_shapes_cover_every_kind():
    rng = np.random.default_rng(0)
    for kind in ("box", "cylinder", "ring", "bent_plate", "blob"):
        part = random_workpiece(rng, kind)
        assert part.name == f"random:{kind}" and 0.0015 <= part.extents.min() and part.extents.max() <= 0.21
    with pytest.raises(InputError, match="random shape kind must be one of"):
        random_workpiece(rng, "torus")


def test_random_flat_parts_are_large_flat_and_bounded_by_the_bin():
    rng = np.random.default_rng(4)
    for kind in ("plate", "carton", "bent_sheet"):
        for _ in range(5):
            part = random_flat_workpiece(rng, kind, max_size=0.2)
            length, width, thin = np.sort(part.extents)[::-1]
            assert part.name == f"random_flat:{kind}" and 0.08 - 1e-9 <= length <= 0.2 + 1e-6
            assert thin <= 0.09 + 1e-9 and part.params["kind"] == kind and part.mass > 0
            if kind == "plate":  # a sheet: its thickness is the smallest extent, 1.5-10 mm
                assert 0.0015 - 1e-9 <= thin <= 0.01 + 1e-9 and thin == pytest.approx(part.params["size"][2])
    # The same stream draws the same parts; max_size never lifts the floor of the sizes.
    first = random_flat_workpiece(np.random.default_rng(9))
    assert np.array_equal(first.vertices, random_flat_workpiece(np.random.default_rng(9)).vertices)
    assert np.sort(random_flat_workpiece(np.random.default_rng(9), max_size=0.01).extents)[-1] == pytest.approx(0.08)
    with pytest.raises(InputError, match="random flat part kind must be one of"):
        random_flat_workpiece(rng, "sphere")


def test_random_flat_scene_fits_the_bin_and_records_each_part():
    scans = simulate_scene(bin="euro_eighth", workpiece="random_flat", num_parts=3, noise="ideal", seed=2,
                           resolution=48, scans_per_scene=1)
    parts = scans[0].meta["parts"]
    assert len(parts) == 3 and all(p["workpiece"].startswith("random_flat:") and "shape" in p for p in parts)
    narrow = min(builtin_bin("euro_eighth").inner_size[:2])
    for record in parts:  # every longest side within 80 % of the bin's narrow side (or the 80 mm floor)
        size = record["shape"].get("size", record["shape"].get("extents"))
        assert max(size[:2]) <= max(0.8 * narrow, 0.08) + 1e-6
    assert (scans[0].labels == 1).any()


def test_random_wire_parts_are_thin_wires_whose_pieces_leave_their_openings_open():
    """Each kind's wire radius is drawn in RANDOM_WIRE_RADIUS (a torus lies as thin as its wire), and the
    collision pieces follow the wire: a bent wire's straight stretches, a ring's and a coil's arcs together
    hold a small share of the part's convex hull, where one hull would fill the ring or the coil's core (and
    the parts would stack like discs)."""
    import trimesh

    from binseg.simulation.workpieces import RANDOM_WIRE_RADIUS, random_wire_workpiece

    rng = np.random.default_rng(7)
    for kind in ("torus", "bent_wire", "coil"):
        for _ in range(4):
            part = random_wire_workpiece(rng, kind)
            wire = part.params["wire_radius"]
            assert part.name == f"random_wire:{kind}" and RANDOM_WIRE_RADIUS[0] <= wire <= RANDOM_WIRE_RADIUS[1]
            assert part.extents.max() <= 0.15 + 2 * wire + 1e-6 and part.mass > 0
            if kind == "torus":
                assert np.sort(part.extents)[0] == pytest.approx(2 * wire, rel=1e-3)
            if kind == "bent_wire":   # a piece per straight stretch
                assert len(part.convex_pieces) == len(part.params["lengths"])
                continue
            whole = trimesh.convex.convex_hull(part.vertices).volume
            pieces = sum(trimesh.convex.convex_hull(piece).volume for piece in part.convex_pieces)
            assert pieces < 0.6 * whole
    first = random_wire_workpiece(np.random.default_rng(3))
    assert np.array_equal(first.vertices, random_wire_workpiece(np.random.default_rng(3)).vertices)
    with pytest.raises(InputError, match="random wire part kind must be one of"):
        random_wire_workpiece(rng, "plate")


def test_random_wire_parts_come_to_rest_on_the_bins_floor():
    """Thin pieces must not fall through the floor in the drop: every part's centre ends inside the bin's inner
    box, no higher than its rim, and some of them show in the labels."""
    bin_model = builtin_bin("euro_eighth")
    scan = simulate_scene(bin=bin_model, workpiece="random_wire", num_parts=4, noise="ideal", seed=2,
                          resolution=64, scans_per_scene=1)[0]
    centres = np.array([np.asarray(p["T_world_from_part"])[:3, 3] for p in scan.meta["parts"]])
    names = {p["workpiece"].split(":")[0] for p in scan.meta["parts"]}
    half = np.asarray(bin_model.inner_size[:2]) / 2
    assert len(centres) == 4 and names == {"random_wire"}
    assert (np.abs(centres[:, :2]) <= half).all()
    assert (centres[:, 2] >= 0.0).all() and (centres[:, 2] <= bin_model.rim_z).all()   # the floor is z = 0
    assert (scan.labels == 1).any()


def test_fill_counts_rise_and_end_full():
    counts = fill_counts(40, 4, np.random.default_rng(3))
    assert counts == sorted(counts) and counts[-1] == 40 and counts[0] >= 1
    assert fill_counts(0, 3, np.random.default_rng(3)) == [0, 0, 0]


# --- physics --------------------------------------------------------------------------------------------

def test_dropped_parts_end_inside_the_bin_and_settle():
    bin_model = builtin_bin("euro_eighth")
    part = builtin_workpiece("l_bracket")
    with DropPhysics(bin_model) as physics:
        physics.drop([part] * 6, np.random.default_rng(5))
        assert len(physics.poses()) == 6
        assert physics.max_speed() < 0.05
        half = np.asarray(bin_model.inner_size[:2]) / 2
        for pose in physics.poses():
            corners = part.vertices @ pose[:3, :3].T + pose[:3, 3]
            assert (np.abs(corners[:, :2]) <= half + 1e-3).all()
            assert corners[:, 2].min() >= -2e-3  # resting on (not through) the floor top at z = 0


def test_single_plate_depth_and_mask_by_hand():
    """One 100 x 80 x 10 mm plate dropped on the floor: it lies flat, its pixels see z = 10 mm exactly, and the
    mask is the set of pixels whose ray meets the plate's top rectangle (computed here with the pose)."""
    bin_model = builtin_bin("euro_eighth")
    plate = _plate()
    with DropPhysics(bin_model) as physics:
        physics.drop([plate], np.random.default_rng(1))
        (pose,) = physics.poses()
    assert abs(pose[2, 2]) == pytest.approx(1.0, abs=1e-3)        # lies on its large face
    assert pose[2, 3] == pytest.approx(0.005, abs=1e-3)
    camera = camera_for_bin(bin_model, resolution=64)
    arrays = render_scan(bin_model, [plate], [pose], camera, IDEAL, np.random.default_rng(0))
    # by hand: pixel (row, col) looks along ((col - cx) / f, -(row - cy) / f, -1) from the camera centre
    k = camera.intrinsics
    cam_z = camera.T_world_from_cam[2, 3]
    assert cam_z == pytest.approx(2.4 + bin_model.ground_z)
    top_z = pose[2, 3] + 0.005
    col, row = np.meshgrid(np.arange(64), np.arange(64))
    x = (col - k.cx) / k.fx * (cam_z - top_z)
    y = -(row - k.cy) / k.fy * (cam_z - top_z)
    local = (np.stack([x, y, np.full_like(x, top_z)], -1) - pose[:3, 3]) @ pose[:3, :3]
    expected = (np.abs(local[..., 0]) < 0.05) & (np.abs(local[..., 1]) < 0.04)
    mask = arrays["labels"] == WORKPIECE
    assert expected.sum() > 20
    assert (mask != expected).sum() <= 2  # at most rounding on an edge pixel
    np.testing.assert_allclose(arrays["points"][mask][:, 2], top_z, atol=1e-5)
    np.testing.assert_allclose(arrays["depth"][mask], cam_z - top_z, atol=1e-5)
    assert (arrays["instances"][mask] == 1).all() and (arrays["semantic"][mask] == 3).all()


# --- labels, instances and poses of a full scene -------------------------------------------------------

@pytest.fixture(scope="module")
def small_scene():
    return simulate_scene(bin="euro_eighth", workpiece="ring_screw", num_parts=5, noise="ideal", seed=3,
                          resolution=96, scans_per_scene=2)


def test_labels_agree_with_instances_and_semantics(small_scene):
    for scan in small_scene:
        valid = np.isfinite(scan.points).all(axis=-1)
        assert ((scan.labels == WORKPIECE) == ((scan.instances > 0) & valid)).all()
        assert ((scan.semantic == 3) == (scan.instances > 0)).all()
        assert (scan.labels[~valid] == IGNORE).all()
        assert scan.instances.max() <= scan.meta["num_parts"]
    assert small_scene[-1].meta["num_parts"] == 5


def test_gt_poses_reproject_onto_their_own_pixels(small_scene):
    part = builtin_workpiece("ring_screw")
    scan = small_scene[-1]
    low, high = part.vertices.min(axis=0) - 1e-3, part.vertices.max(axis=0) + 1e-3
    for record in scan.meta["parts"]:
        pose = np.asarray(record["T_world_from_part"])
        pixels = scan.instances == record["instance"]
        if not pixels.any():
            continue  # buried under other parts
        local = (scan.points[pixels].astype(np.float64) - pose[:3, 3]) @ pose[:3, :3]
        assert ((local >= low) & (local <= high)).all()


def test_scan_meta_records_the_scene(small_scene):
    meta = small_scene[0].meta
    assert meta["label_source"] == "sim" and meta["noise"]["name"] == "ideal"
    assert set(meta["camera"]["intrinsics"]) >= {"fx", "fy", "cx", "cy", "width", "height"}
    assert np.asarray(meta["camera"]["T_world_from_cam"]).shape == (4, 4)
    assert meta["bin"]["name"] == "euro_eighth" and meta["workpiece"]["name"] == "ring_screw"
    assert 0 < meta["fill_level"] <= 1 and "binseg_version" in meta


def test_empty_bin_scan_matches_filled_geometry():
    from binseg.simulation import simulate_empty_scan

    empty = simulate_empty_scan(bin="euro_eighth", noise="ideal", resolution=32)
    filled = simulate_scene(bin="euro_eighth", workpiece="washer", num_parts=2, noise="ideal", resolution=32,
                            scans_per_scene=1)[0]
    assert empty.meta["num_parts"] == 0 and (empty.labels != WORKPIECE).all()
    background = filled.instances == 0
    np.testing.assert_allclose(empty.points[background], filled.points[background], atol=1e-6)


# --- dataset: determinism, resume, shards -------------------------------------------------------------

OPTIONS = dict(num_scans=3, bin="euro_eighth", workpiece="washer", noise="phoxi", seed=7, resolution=32,
               scans_per_scene=2, num_parts=3, progress=False)


def _files(folder):
    return {p.relative_to(folder): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_dataset_is_deterministic_and_readable(tmp_path):
    first = simulate_dataset(tmp_path / "a", **OPTIONS)
    second = simulate_dataset(tmp_path / "b", **OPTIONS)
    files_a, files_b = _files(first), _files(second)
    assert set(files_a) == set(files_b)
    differing = [name for name in files_a if files_a[name] != files_b[name]]
    assert differing == [layout.dataset_json_path(first).relative_to(first)]  # only the "name" field
    scans = layout.read_dataset_scans(first)
    assert [s.name for s in scans] == ["000000", "000001", "000002"]
    assert scans[0].points.shape == (32, 32, 3) and scans[0].points.dtype == np.float32
    assert scans[2].meta["scene"] == 1 and scans[2].meta["scan_in_scene"] == 0
    info = layout.read_dataset_info(first)
    assert info["source"] == "sim" and info["simulation"]["noise"]["name"] == "phoxi"


def test_resume_redoes_only_incomplete_scans(tmp_path):
    out = simulate_dataset(tmp_path / "d", **OPTIONS)
    before = _files(out)
    kept = layout.scan_json_path(layout.scan_dir(out, 0))
    stamp = kept.stat().st_mtime_ns
    layout.scan_json_path(layout.scan_dir(out, 1)).unlink()   # scan 1 interrupted before its marker
    assert len(layout.list_scan_dirs(out)) == 2
    simulate_dataset(out, **OPTIONS)
    assert _files(out) == before
    assert kept.stat().st_mtime_ns == stamp


def _plant_temp(folder, target_name):
    from binseg.io.atomic import _create_temp

    descriptor, temp = _create_temp(folder, target_name)  # the very names a killed atomic write leaves
    os.write(descriptor, b"half a file")
    os.close(descriptor)
    return Path(temp)


def test_resume_removes_stale_temp_files_of_this_dataset_only(tmp_path):
    out = simulate_dataset(tmp_path / "d", **OPTIONS)
    before = _files(out)
    scan0, scan1 = layout.scan_dir(out, 0), layout.scan_dir(out, 1)
    stale = [_plant_temp(scan0, "depth.png"), _plant_temp(scan1, "cloud.npz"), _plant_temp(out, "dataset.json")]
    layout.scan_json_path(scan1).unlink()   # scan 1 killed mid-write: its temp file and no marker
    keep = [scan0 / "notes.tmp", scan0 / ".depth.png.not-hex.tmp", out / "README.tmp", scan0 / ".depth.png.tmp"]
    for path in keep:
        path.write_text("a user's file")
    outside = _plant_temp(tmp_path, "depth.png")   # beside the dataset, not in it
    simulate_dataset(out, **OPTIONS)
    assert not any(path.exists() for path in stale)
    assert all(path.read_text() == "a user's file" for path in keep) and outside.exists()
    assert {k: v for k, v in _files(out).items() if out / k not in keep} == before


def test_temp_files_are_left_while_another_simulate_writes_into_the_folder(tmp_path):
    fcntl = pytest.importorskip("fcntl")
    out = simulate_dataset(tmp_path / "d", **OPTIONS)
    live = _plant_temp(layout.scan_dir(out, 0), "depth.png")
    descriptor = os.open(out, os.O_RDONLY)
    try:
        fcntl.flock(descriptor, fcntl.LOCK_SH)   # as a running simulate (another shard) holds it
        simulate_dataset(out, **OPTIONS)
        assert live.exists()
    finally:
        os.close(descriptor)
    simulate_dataset(out, **OPTIONS)
    assert not live.exists()


def test_shards_are_disjoint_and_merge_to_the_whole(tmp_path):
    whole = _files(simulate_dataset(tmp_path / "whole", **OPTIONS))
    merged = {}
    for index in range(2):
        part = _files(simulate_dataset(tmp_path / f"shard{index}", shard=f"{index}/2", **OPTIONS))
        scans = {k: v for k, v in part.items() if k.parts[0] == "scans"}
        assert not set(scans) & set(merged)
        merged.update(scans)
    assert merged == {k: v for k, v in whole.items() if k.parts[0] == "scans"}


# --- bad input -----------------------------------------------------------------------------------------

def test_unknown_names_list_the_choices():
    with pytest.raises(InputError, match="unknown bin 'crate'; choose from: .*euro_quarter"):
        simulate_scene(bin="crate", resolution=16)
    with pytest.raises(InputError, match="unknown workpiece 'sprocket'; choose from: .*washer"):
        simulate_scene(workpiece="sprocket", resolution=16)
    with pytest.raises(InputError, match="unknown noise model 'kinect'; choose from: ideal"):
        simulate_scene(noise="kinect", resolution=16)


def test_bad_cad_files_are_refused_clearly(tmp_path):
    empty = tmp_path / "empty.stl"
    empty.write_bytes(b"")
    with pytest.raises(InputError, match="empty.stl"):
        load_workpiece(empty)
    garbage = tmp_path / "notes.obj"
    garbage.write_text("this is not a mesh\n")
    with pytest.raises(InputError, match="notes.obj"):
        load_workpiece(garbage)
    text_file = tmp_path / "part.txt"
    text_file.write_text("x")
    with pytest.raises(InputError, match="must be a mesh"):
        load_workpiece(text_file)
    with pytest.raises(FileNotFoundError):
        load_workpiece(tmp_path / "missing.stl")
    big = tmp_path / "plate_mm.stl"
    trimesh.creation.box(extents=(120, 80, 4)).export(big)
    with pytest.raises(InputError, match=r"read as 120 m across in m.*try --units .*mm"):
        load_workpiece(big, units="m")
    assert load_workpiece(big, units="mm").extents.max() == pytest.approx(0.12)


def test_cad_units_scale_by_hand(tmp_path):
    for units, side, metres in (("m", 0.1, 0.1), ("cm", 10, 0.1), ("mm", 100, 0.1), ("inch", 4, 0.1016)):
        path = tmp_path / f"cube_{units}.stl"
        trimesh.creation.box(extents=(side, side, side / 4)).export(path)
        assert load_workpiece(path, units=units).extents.max() == pytest.approx(metres)
    with pytest.raises(InputError, match="units must be one of m, cm, mm, inch, got 'furlong'"):
        load_workpiece(tmp_path / "cube_mm.stl", units="furlong")


def test_part_larger_than_bin_is_refused(tmp_path):
    big = tmp_path / "beam.stl"
    trimesh.creation.box(extents=(600, 400, 20)).export(big)
    with pytest.raises(InputError, match="must fit into bin euro_eighth"):
        simulate_scene(bin="euro_eighth", workpiece=str(big), resolution=16)


def test_bad_numbers_and_shards():
    with pytest.raises(InputError, match="resolution must be"):
        simulate_scene(resolution=3)
    with pytest.raises(InputError, match="scans per scene must be"):
        simulate_scene(scans_per_scene=0)
    with pytest.raises(InputError, match="number of parts must be"):
        simulate_scene(num_parts=-1)
    assert parse_shard("2/3") == (2, 3)
    for text in ("3/3", "a/b", "1"):
        with pytest.raises(InputError, match="shard must be I/N"):
            parse_shard(text)
    with pytest.raises(InputError, match="number of scans must be"):
        simulate_dataset("/nonexistent/never", num_scans=0)
    with pytest.raises(InputError, match="workers must be"):
        simulate_dataset("/nonexistent/never", num_scans=1, workers=0)


def test_output_folder_with_other_files_is_not_touched(tmp_path, capsys):
    other = tmp_path / "other"
    other.mkdir()
    (other / "model.ckpt").write_bytes(b"weights")
    argv = ["simulate", "--out", str(other), "--scans", "1", "--resolution", "16", "--bin", "euro_eighth"]
    assert main(argv) == 2
    assert "holds other files (model.ckpt)" in capsys.readouterr().err
    assert sorted(p.name for p in other.iterdir()) == ["model.ckpt"]
    real = tmp_path / "real"
    layout.write_dataset_info(real, {"source": "real"})
    assert main(["simulate", "--out", str(real), "--scans", "1", "--resolution", "16"]) == 2
    assert "holds another dataset" in capsys.readouterr().err
    simulate_dataset(tmp_path / "sim", **OPTIONS)
    changed = dict(OPTIONS, workpiece="gusset")
    with pytest.raises(InputError, match="made with other settings .*workpiece: 'washer' there, 'gusset' now"):
        simulate_dataset(tmp_path / "sim", **changed)


# --- CLI ---------------------------------------------------------------------------------------------------

_TINY = ["--scans", "1", "--bin", "euro_eighth", "--workpiece", "washer", "--parts", "1", "--resolution", "16",
         "--no-pictures"]


@pytest.mark.parametrize("bad, message", [
    (["--scans-per-scene", "-2"], "scans per scene must be an integer in 1..1000, got -2"),
    (["--scans-per-scene", "0"], "scans per scene must be an integer in 1..1000, got 0"),
    (["--scans-per-scene", "1001"], "scans per scene must be"),
    (["--scans", "0"], "number of scans must be an integer in 1..1000000, got 0"),
    (["--scans", "-5"], "number of scans must be"),
    (["--scans", "1000001"], "number of scans must be"),
    (["--resolution", "3"], "resolution must be an integer number of pixels in 8..4096, got 3"),
    (["--resolution", "5000"], "resolution must be"),
    (["--parts", "-1"], "number of parts must be an integer in 0..1000, got -1"),
    (["--parts", "100000"], "number of parts must be"),
    (["--seed", "-1"], "seed must be a non-negative integer, got -1"),
    (["--workers", "0"], "workers must be an integer in 1..1024, got 0"),
    (["--workers", "-3"], "workers must be"),
    (["--shard", "2/2"], "shard must be I/N with 0 <= I < N, got 2/2"),
    (["--shard", "a/b"], "shard must be I/N with integers"),
    (["--views-per-fill", "0"], "views per fill level must be an integer in 1..1000, got 0"),
    (["--bin", "crate"], "unknown bin 'crate'"),
    (["--workpiece", "sprocket"], "unknown workpiece 'sprocket'"),
    (["--tilt-deg", "5"], "--tilt-deg fix factors of randomized scenes; add --randomize"),
    (["--randomize", "--tilt-deg", "80"], "--tilt-deg must be a number in"),
    (["--randomize", "--bin-style", "builtin", "--bin", "EMPTY_FOLDER"], "holds no mesh file"),
])
def test_every_bad_option_exits_2_with_one_line_and_writes_nothing(tmp_path, capsys, bad, message):
    empty = tmp_path / "empty"
    empty.mkdir()
    out = tmp_path / "data"
    argv = ["simulate", "--out", str(out), *_TINY, *[str(empty) if a == "EMPTY_FOLDER" else a for a in bad]]
    # later occurrences of a flag win in argparse, so the bad value overrides _TINY's
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err and "Traceback" not in err
    assert not out.exists()


def test_a_corrected_rerun_is_not_refused(tmp_path, capsys):
    out, empty = tmp_path / "data", tmp_path / "empty"
    out.mkdir()
    empty.mkdir()
    assert main(["simulate", "--out", str(out), *_TINY, "--scans-per-scene", "-2"]) == 2
    assert main(["simulate", "--out", str(out), *_TINY, "--randomize", "--bin", str(empty)]) == 2
    assert list(out.iterdir()) == []
    assert main(["simulate", "--out", str(out), *_TINY, "--scans-per-scene", "1"]) == 0
    assert len(layout.list_scan_dirs(out)) == 1


def test_camera_height_and_units_are_checked_before_writing(tmp_path):
    for options, message in ((dict(camera_height=0.0), "camera height must be"),
                             (dict(camera_height=float("nan")), "camera height must be"),
                             (dict(units="furlong"), "units must be one of m, cm, mm, inch"),
                             (dict(bin_units="yard"), "bin units must be one of"),
                             (dict(num_scans=2.5), "number of scans must be"),
                             (dict(num_scans=True), "number of scans must be")):
        with pytest.raises(InputError, match=message):
            simulate_dataset(tmp_path / "d", **{**OPTIONS, **options})
    assert not (tmp_path / "d").exists()



def test_cli_list_simulate_and_preview(tmp_path, capsys):
    assert main(["simulate", "--list"]) == 0
    text = capsys.readouterr().out
    assert "lattice_box" in text and "ring_screw" in text and "random" in text and "phoxi" in text
    out = tmp_path / "data"
    assert main(["simulate", "--out", str(out), "--scans", "2", "--bin", "euro_eighth", "--workpiece", "random",
                 "--parts", "3", "--resolution", "32", "--scans-per-scene", "2"]) == 0
    assert len(layout.list_scan_dirs(out)) == 2
    assert (layout.scan_dir(out, 0) / "depth.png").is_file()
    meta = json.loads(layout.scan_json_path(layout.scan_dir(out, 1)).read_text())
    assert meta["workpiece"]["name"] == "random" and meta["parts"][0]["workpiece"].startswith("random:")
    sheet = tmp_path / "sheet.png"
    assert main(["preview", str(out), "--out", str(sheet)]) == 0 and sheet.stat().st_size > 0
    assert main(["simulate", "--out", str(out)]) == 2
    assert main(["preview", str(tmp_path / "nothing"), "--out", str(sheet)]) == 2


# --- users' CAD from ../shared --------------------------------------------------------------------------

def test_user_bins_and_parts_from_shared(shared_dir):
    bins = shared_dir / "cad" / "bins"
    klt = load_bin(bins / "klt3147.stl")
    assert 0.2 < klt.inner_size[0] < 0.297 and 0.12 < klt.inner_size[1] < 0.197 and 0.1 < klt.inner_size[2] < 0.147
    sd = load_bin(bins / "sdmaskrcnn_bin.obj")
    assert sd.inner_size[0] > sd.inner_size[1] > sd.inner_size[2]
    part = load_workpiece(shared_dir / "cad" / "parts" / "sensor_mount.stl", units="mm")
    assert sorted(part.extents.round(3)) == pytest.approx([0.018, 0.114, 0.116], abs=0.002)
    with pytest.raises(InputError, match="try --units"):
        load_workpiece(shared_dir / "cad" / "parts" / "octagonal_pocket.stl", units="mm")
    scans = simulate_scene(bin=bins / "materialbox.stl", workpiece=shared_dir / "cad" / "parts" / "hexnut_TN06_0.obj",
                           num_parts=4, noise="ideal", resolution=48, scans_per_scene=1)
    assert scans[0].meta["num_parts"] == 4 and (scans[0].labels == WORKPIECE).any()
