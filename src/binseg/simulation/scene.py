"""One simulated scene: parts dropped into a bin, scanned at several fill levels of the same drop sequence.

simulate_scene(bin=..., workpiece=..., ...) -> list[Scan] (in memory; dataset.py writes them). Each Scan:
points (H, W, 3) float32 world frame (z up, floor top at z = 0), NaN = no return; labels (H, W) uint8
0 / 1 / 255 (no return); semantic (H, W) uint8 by types.SEMANTIC_CLASSES (0 none, 1 floor, 2 bin,
3 workpiece, 4-6 a randomized cell's neighbour bins, clutter, robot); instances (H, W)
uint16 (k = part k, 0 = no part). Semantic and instances describe the surface each pixel looks at, also
where the sensor returned nothing.
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np

from binseg._checks import InputError
from binseg.io.layout import Scan
from binseg.simulation.bins import Bin, resolve_bin
from binseg.simulation.noise import NoiseModel, apply_noise, resolve_noise
from binseg.simulation.sensor import CAMERA_HEIGHT, RESOLUTION, Camera, RayScene, camera_rays, look_down_camera
from binseg.simulation.workpieces import (RANDOM_FLAT_NAME, RANDOM_FLAT_SIZE, RANDOM_NAME, RANDOM_NAMES,
                                          RANDOM_WIRE_NAME, Workpiece, random_flat_workpiece, random_wire_workpiece,
                                          random_workpiece, resolve_workpiece)
from binseg.types import BACKGROUND, IGNORE, SEMANTIC_CLASSES, UNITS, WORKPIECE

_SEMANTIC_ID = {name: value for value, name in SEMANTIC_CLASSES.items()}
SEMANTIC_NONE, SEMANTIC_FLOOR, SEMANTIC_BIN, SEMANTIC_WORKPIECE = (
    _SEMANTIC_ID[name] for name in ("none", "floor", "bin", "workpiece"))
#: The fullest box holds this many parts at most (the paper: 30 to 130 depending on sizes).
MAX_PARTS = 130
MIN_FULL_PARTS = 5
#: Fraction of the bin volume a loose pile of parts fills, counted with each part's bounding box.
PACKING = 0.25
SCANS_PER_SCENE = 4
#: With randomize, physics dominates a scene's time and every scan of a scene shares it: 8 scans per scene
#: reach >= 30 scans/min on one process (docs/SIMULATION.md, "Throughput of randomized scenes").
RANDOMIZED_SCANS_PER_SCENE = 8
#: Bounds of the numbers a user may ask for: beyond them a scene would not fit in memory or never end.
MAX_RESOLUTION, MAX_SCANS_PER_SCENE, MAX_PARTS_ASKED = 4096, 1000, 1000


def _version() -> str:
    from binseg import __version__

    return __version__


#: Floor shown around the bin in the region of interest, metres.
ROI_MARGIN = 0.03
#: Metres out to which a scene with the far_returns factor returns depth (randomize.FACTORS): a RealSense D415 or a
#: time-of-flight camera sees the room's floor and walls far beyond the range it is precise in.
FAR_RETURN_RANGE = 10.0


def bin_roi_xy(bin: Bin, margin: float = ROI_MARGIN) -> list[float]:
    """[x_min, x_max, y_min, y_max] of the bin's outer footprint plus margin, metres, world frame."""
    half_x, half_y = bin.outer_half_xy
    return [round(-half_x - margin, 6), round(half_x + margin, 6), round(-half_y - margin, 6), round(half_y + margin, 6)]


def check_part_fits(bin: Bin, part: Workpiece) -> None:
    """Refuse a part that cannot lie in the bin: its middle extent must fit the bin's shorter side, and
    its longest extent the floor diagonal."""
    extents = np.sort(part.extents)[::-1]
    length, width = sorted(bin.inner_size[:2], reverse=True)
    if extents[1] > width or extents[0] > math.hypot(length, width):
        size = " x ".join(f"{v * 1000:.0f}" for v in part.extents)
        inner = " x ".join(f"{v * 1000:.0f}" for v in bin.inner_size)
        raise InputError(f"workpiece {part.name} ({size} mm) must fit into bin {bin.name} (inside {inner} mm); "
                         "choose a larger bin, or check the CAD units (--units)")


def full_bin_count(bin: Bin, part: Workpiece | None) -> int:
    """Parts in a full bin: bin volume * PACKING / part bounding-box volume, and at most what covers the
    floor about three layers deep for flat parts, clipped to [MIN_FULL_PARTS, MAX_PARTS]."""
    if part is None:
        return MAX_PARTS // 2
    inner = np.asarray(bin.inner_size)
    extents = np.sort(part.extents)[::-1]
    by_volume = inner.prod() * PACKING / max(float(extents.prod()), 1e-9)
    by_area = 3 * inner[0] * inner[1] / max(float(extents[0] * extents[1]), 1e-9)
    return int(np.clip(min(by_volume, by_area), MIN_FULL_PARTS, MAX_PARTS))


def fill_counts(num_parts: int, scans: int, rng: np.random.Generator) -> list[int]:
    """Part counts at which to scan, increasing: one random count in each of the first scans - 1 equal
    slices of 1..num_parts (so a sequence covers low and high fill levels), and num_parts last."""
    if num_parts == 0:
        return [0] * scans
    edges = np.linspace(0, num_parts, scans + 1)
    counts = [int(np.clip(math.ceil(rng.uniform(edges[i], edges[i + 1])), 1, num_parts)) for i in range(scans - 1)]
    return list(np.maximum.accumulate(counts + [num_parts]))


def camera_for_bin(bin: Bin, *, resolution: int = RESOLUTION, height: float = CAMERA_HEIGHT) -> Camera:
    return look_down_camera(half_extent_xy=bin.outer_half_xy, rim_z=bin.rim_z, ground_z=bin.ground_z,
                            resolution=resolution, height=height)


def _ground_mesh(bin: Bin, size: float = 10.0):
    z = bin.ground_z
    vertices = np.array([[-size, -size, z], [size, -size, z], [size, size, z], [-size, size, z]], dtype=np.float64)
    return vertices, np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int64)


def _transform(vertices: np.ndarray, pose: np.ndarray) -> np.ndarray:
    return vertices @ pose[:3, :3].T + pose[:3, 3]


def render_scan(bin: Bin, parts: list[Workpiece], poses: list[np.ndarray], camera: Camera, noise: NoiseModel,
                rng: np.random.Generator) -> dict:
    """Ray cast a bin standing on the ground (the unrandomized scene) and apply the noise model.

    Returns a dict of arrays: points (H, W, 3) float32, labels, semantic (uint8), instances (uint16),
    ideal_depth and depth (H, W) float32 metres along the optical axis (NaN = none).
    """
    from binseg.simulation.surroundings import SceneMesh

    statics = [SceneMesh(bin.vertices, bin.faces, SEMANTIC_BIN, "bin"), SceneMesh(*_ground_mesh(bin), SEMANTIC_FLOOR)]
    return render_meshes(statics, parts, poses, camera, noise, rng)


def render_meshes(statics: list, parts: list[Workpiece], poses: list[np.ndarray], camera: Camera, noise: NoiseModel,
                  rng: np.random.Generator) -> dict:
    """Ray cast static meshes (surroundings.SceneMesh, world frame) and parts (T_world_from_part poses),
    then apply the noise model. Labels: WORKPIECE where the first surface hit is a part, else BACKGROUND,
    IGNORE where the sensor returns nothing. Returns the arrays described in render_scan."""
    scene = RayScene()
    for mesh in statics:                                  # meshes 0 .. S-1: the static scene
        scene.add(mesh.vertices, mesh.faces)
    for part, pose in zip(parts, poses):                 # mesh S + k - 1: part k
        scene.add(_transform(part.vertices, pose), part.faces)
    origin, directions = camera_rays(camera)
    hits = scene.cast(origin, directions)
    num_static = len(statics)
    semantic_of_mesh = np.array([mesh.semantic for mesh in statics] + [SEMANTIC_WORKPIECE] * len(parts), dtype=np.uint8)
    hit = hits.geometry >= 0
    semantic = np.where(hit, semantic_of_mesh[np.maximum(hits.geometry, 0)], SEMANTIC_NONE).astype(np.uint8)
    instances = np.where(hits.geometry >= num_static, hits.geometry - num_static + 1, 0).astype(np.uint16)
    ideal = np.where(hit, hits.t, np.nan).astype(np.float32)
    normals = hits.normal.astype(np.float64)
    # Open3D's normals follow the triangle winding; face them toward the camera.
    flip = np.sum(normals * directions, axis=-1) > 0
    normals = np.where(flip[..., None], -normals, normals)
    depth = apply_noise(noise, depth=ideal, points=hits.points, normals=normals,
                        is_workpiece=semantic == SEMANTIC_WORKPIECE, camera=camera, ray_scene=scene, rng=rng)
    points = (origin + directions * depth[..., None].astype(np.float64)).astype(np.float32)
    labels = np.where(semantic == SEMANTIC_WORKPIECE, WORKPIECE, BACKGROUND).astype(np.uint8)
    labels[~np.isfinite(depth)] = IGNORE
    return {"points": points, "labels": labels, "semantic": semantic, "instances": instances,
            "ideal_depth": ideal, "depth": depth}


def _scene_parts(workpiece, num_parts: int, rng: np.random.Generator, bin: Bin) -> list[Workpiece]:
    if workpiece == RANDOM_NAME:
        return [random_workpiece(rng) for _ in range(num_parts)]
    if workpiece == RANDOM_FLAT_NAME:
        max_size = 0.8 * min(bin.inner_size[:2])
        return [random_flat_workpiece(rng, max_size=max_size) for _ in range(num_parts)]
    if workpiece == RANDOM_WIRE_NAME:
        return [random_wire_workpiece(rng) for _ in range(num_parts)]
    return [workpiece] * num_parts


def _random_flat_count(bin: Bin) -> int:
    """Large flat parts in a full bin: about two layers of parts of the middle size (log scale) of those drawn."""
    low, high = RANDOM_FLAT_SIZE[0], float(np.clip(0.8 * min(bin.inner_size[:2]), *RANDOM_FLAT_SIZE))
    typical = math.sqrt(low * high)
    by_area = 2 * bin.inner_size[0] * bin.inner_size[1] / (typical * typical * 0.68)  # mean width 0.68 x length
    return int(np.clip(by_area, MIN_FULL_PARTS, MAX_PARTS))


def _is_int_in(value, low: int, high: int) -> bool:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer, float, np.floating)):
        return False
    return bool(np.isfinite(value)) and int(value) == value and low <= value <= high


def check_scene_options(*, resolution=RESOLUTION, scans_per_scene=SCANS_PER_SCENE, views_per_fill=1,
                        num_parts=None, seed=0, camera_height=CAMERA_HEIGHT, units="mm", bin_units=None) -> None:
    """Refuse a bad number or unit name of a scene with one InputError (simulate_scene's arguments)."""
    if not _is_int_in(resolution, 8, MAX_RESOLUTION):
        raise InputError(f"resolution must be an integer number of pixels in 8..{MAX_RESOLUTION}, got {resolution!r}")
    if not _is_int_in(scans_per_scene, 1, MAX_SCANS_PER_SCENE):
        raise InputError(f"scans per scene must be an integer in 1..{MAX_SCANS_PER_SCENE}, got {scans_per_scene!r}")
    if not _is_int_in(views_per_fill, 1, MAX_SCANS_PER_SCENE):
        raise InputError(f"views per fill level must be an integer in 1..{MAX_SCANS_PER_SCENE}, got {views_per_fill!r}")
    if num_parts is not None and not _is_int_in(num_parts, 0, MAX_PARTS_ASKED):
        raise InputError(f"number of parts must be an integer in 0..{MAX_PARTS_ASKED}, got {num_parts!r}")
    # numpy seeds (default_rng, SeedSequence) must be non-negative integers.
    if not _is_int_in(seed, 0, 2**63 - 1):
        raise InputError(f"seed must be a non-negative integer, got {seed!r}")
    if isinstance(camera_height, bool) or not isinstance(camera_height, (int, float, np.number)) \
            or not (np.isfinite(camera_height) and 0 < camera_height <= 20):
        raise InputError(f"camera height must be a number of metres in (0, 20], got {camera_height!r}")
    if units not in UNITS:
        raise InputError(f"units must be one of {', '.join(UNITS)}, got {units!r}")
    if bin_units is not None and bin_units not in (*UNITS, "auto"):
        raise InputError(f"bin units must be one of {', '.join(UNITS)}, auto, got {bin_units!r}")


def simulate_scene(*, bin: str | Path | Bin | None = None, workpiece: str | Path | Workpiece = "plate_holes",
                   num_parts: int | None = None, noise: str | NoiseModel | None = None, seed: int = 0,
                   resolution: int = RESOLUTION, scans_per_scene: int = SCANS_PER_SCENE,
                   camera_height: float = CAMERA_HEIGHT, units: str = "mm", bin_units: str | None = None,
                   randomize: bool = False, factors: dict | None = None, views_per_fill: int = 1,
                   crop_to_bin: bool = False) -> list[Scan]:
    """Drop parts into a bin and scan it at increasing fill levels of one drop sequence.

    bin, workpiece : built-in names (list_bins(), list_workpieces()), mesh file paths, or models;
        workpiece "random" draws a different random shape for every part, "random_flat" a different large flat
        part (plate, carton, bent sheet). bin None: "euro_quarter", or with
        randomize a procedural bin (a folder of mesh files: one drawn per scene).
    num_parts : parts in the full bin (0 = empty bin scans); None draws it between 20 % and 100 % of
        full_bin_count().
    noise : "ideal", "phoxi", ... or a NoiseModel; None: "phoxi", or with randomize the sensor's own model.
    seed : everything random (part count, drop spots and orientations, noise, the scene's factors) follows
        from it.
    resolution : camera image side, pixels. units, bin_units : units of CAD files (bin_units None: "m",
        with randomize "auto", guessed from the size).
    randomize : draw the cell (bin shape, support, neighbours, clutter, robot, sensor, camera pose per scan)
        from the seed (randomize.py); factors fixes any of them ({name: value}, randomize.FACTORS).
    views_per_fill : scans of each fill level from different cameras (randomize: new camera draws; the
        physics is shared, so extra views cost only rendering). scans_per_scene counts all scans.
    crop_to_bin : record roi_xy (the bin's outer footprint plus a margin), so that read_scan crops to it.
    Returns scans_per_scene Scans (points (resolution, resolution, 3) float32, world frame, metres), each
    with "factors" and "bin_truth" in its meta.

    Examples
    --------
    >>> scans = simulate_scene(bin="euro_eighth", workpiece="washer", num_parts=2, noise="ideal",
    ...                        resolution=32, scans_per_scene=1)
    >>> scans[0].points.shape, scans[0].meta["num_parts"]
    ((32, 32, 3), 2)
    """
    from binseg.simulation.physics import DropPhysics

    check_scene_options(resolution=resolution, scans_per_scene=scans_per_scene, views_per_fill=views_per_fill,
                        num_parts=num_parts, seed=seed, camera_height=camera_height, units=units,
                        bin_units=bin_units)
    if factors and not randomize:
        raise InputError("scene factors need randomize=True (--randomize)")
    part_model = resolve_workpiece(workpiece, units=units)
    rng = np.random.default_rng(seed)
    if randomize:
        from binseg.simulation.randomize import plan_scene

        plan = plan_scene(seed=seed, fixed=factors, bin=bin, bin_units=bin_units or "auto")
        noise_model = resolve_noise(noise if noise is not None else plan.sensor.name)
        if plan.factors.get("far_returns"):
            noise_model = replace(noise_model, depth_range=(noise_model.depth_range[0], FAR_RETURN_RANGE))
    else:
        plan = _fixed_plan(resolve_bin("euro_quarter" if bin is None else bin, units=bin_units or "m"))
        noise_model = resolve_noise("phoxi" if noise is None else noise)
    bin_model = plan.bin
    if isinstance(part_model, Workpiece):
        check_part_fits(bin_model, part_model)
    if plan.is_flat:
        full = _flat_count(bin_model, part_model)
    elif part_model == RANDOM_FLAT_NAME:
        full = _random_flat_count(bin_model)
    else:
        full = full_bin_count(bin_model, part_model if isinstance(part_model, Workpiece) else None)
    if num_parts is None:
        num_parts = int(rng.integers(max(1, full // 5), full + 1))
    parts = _scene_parts(part_model, int(num_parts), rng, bin_model)
    fixed_camera = None if randomize else camera_for_bin(bin_model, resolution=int(resolution), height=camera_height)
    counts = fill_counts(int(num_parts), math.ceil(int(scans_per_scene) / int(views_per_fill)), rng)
    counts = [int(count) for count in counts for _ in range(int(views_per_fill))][:int(scans_per_scene)]
    scans = []
    with DropPhysics(bin_model, freeze_settled=randomize) as physics:
        dropped = 0
        for index, count in enumerate(counts):
            if count > dropped:
                physics.drop(parts[dropped:count], rng)
                dropped = count
            poses = [plan.T_world_from_bin @ pose for pose in physics.poses()]
            if randomize:
                from binseg.simulation.randomize import draw_view

                camera, view = draw_view(plan, seed=seed, scan_index=index, resolution=int(resolution), fixed=factors)
            else:
                camera, view = fixed_camera, _fixed_view(fixed_camera, plan)
            arrays = render_meshes(list(plan.static_meshes), physics.parts, poses, camera, noise_model, rng)
            meta = _scan_meta(bin_model, part_model, physics.parts, poses, camera, noise_model, seed=seed,
                              index=index, dropped=count, full=full, num_parts=int(num_parts))
            meta.update(_plan_meta(plan, view, randomize=randomize, crop_to_bin=crop_to_bin))
            scans.append(Scan(points=arrays["points"], labels=arrays["labels"], semantic=arrays["semantic"],
                              instances=arrays["instances"], meta=meta, name=f"scene{seed}_{index}"))
    return scans


def _flat_count(area: Bin, part) -> int:
    """Parts on a work surface: about half of one layer over the drop area."""
    if not isinstance(part, Workpiece):
        return 20
    extents = np.sort(part.extents)[::-1]
    by_area = 0.5 * area.inner_size[0] * area.inner_size[1] / max(float(extents[0] * extents[1]), 1e-9)
    return int(np.clip(by_area, MIN_FULL_PARTS, MAX_PARTS))


def _fixed_plan(bin_model: Bin):
    """The unrandomized cell as a ScenePlan: the bin at the origin standing on the ground, nothing else."""
    from binseg.simulation.randomize import ScenePlan
    from binseg.simulation.surroundings import SceneMesh
    from binseg.simulation.truth import bin_truth

    statics = (SceneMesh(bin_model.vertices, bin_model.faces, SEMANTIC_BIN, "bin"),
               SceneMesh(*_ground_mesh(bin_model), SEMANTIC_FLOOR, "ground"))
    factors = {"scene_kind": "bin", "bin_style": "builtin" if "file" not in bin_model.params else "mesh",
               "bin_length": float(bin_model.inner_size[0]), "bin_width": float(bin_model.inner_size[1]),
               "bin_depth": float(bin_model.inner_size[2]), "support": "floor", "support_height": 0.0,
               "num_neighbours": 0, "num_clutter": 0, "robot": False, "sensor": None}
    return ScenePlan(factors=factors, bin=bin_model, T_world_from_bin=np.eye(4), static_meshes=statics,
                     truth=bin_truth(bin_model, np.eye(4), support_z=bin_model.ground_z), sensor=None,
                     standoff_range=(0.0, 0.0), surroundings={})


def _fixed_view(camera: Camera, plan) -> dict:
    distance = float(camera.T_world_from_cam[2, 3] - plan.truth["rim_z"])
    return {"standoff": round(distance, 6), "tilt_deg": 0.0, "azimuth_deg": 0.0, "roll_deg": 0.0,
            "aim_offset_x": 0.0, "aim_offset_y": 0.0, "bin_rim_in_view": True}


def _plan_meta(plan, view: dict, *, randomize: bool, crop_to_bin: bool) -> dict:
    meta = {"randomized": bool(randomize), "factors": {**plan.factors, **view}, "bin_truth": plan.truth,
            "T_world_from_bin": plan.T_world_from_bin.round(9).tolist(),
            "bin_roi_xy": world_roi_xy(plan),
            "semantic_classes": {str(value): name for value, name in SEMANTIC_CLASSES.items()}}
    if plan.sensor is not None:
        meta["sensor"] = plan.sensor.to_json()
    if plan.surroundings:
        meta["surroundings"] = plan.surroundings
    if crop_to_bin:
        # The bin's outer footprint plus a margin: training and evaluation can look only at the bin, as a
        # cell that crops its scans to the bin does.
        meta["roi_xy"] = meta["bin_roi_xy"]
    return meta


def world_roi_xy(plan, margin: float = ROI_MARGIN) -> list[float]:
    """[x_min, x_max, y_min, y_max] world XY box around the bin's outer footprint (or the work area) plus
    margin, metres."""
    half_x, half_y = plan.bin.outer_half_xy
    corners = np.array([[half_x, half_y, 0], [-half_x, half_y, 0], [-half_x, -half_y, 0], [half_x, -half_y, 0]])
    world = corners @ plan.T_world_from_bin[:3, :3].T + plan.T_world_from_bin[:3, 3]
    low, high = world[:, :2].min(axis=0) - margin, world[:, :2].max(axis=0) + margin
    return [round(float(low[0]), 6), round(float(high[0]), 6), round(float(low[1]), 6), round(float(high[1]), 6)]


def simulate_empty_scan(*, bin: str | Path | Bin = "euro_quarter", noise: str | NoiseModel = "phoxi", seed: int = 0,
                        resolution: int = RESOLUTION, camera_height: float = CAMERA_HEIGHT,
                        bin_units: str = "m", crop_to_bin: bool = False) -> Scan:
    """A scan of the empty bin with the same camera and noise model as simulate_scene's scans of it
    (for auto-labelling by difference). The noise differs with the seed; the geometry does not."""
    return simulate_scene(bin=bin, workpiece="washer", num_parts=0, noise=noise, seed=seed, resolution=resolution,
                          scans_per_scene=1, camera_height=camera_height, bin_units=bin_units,
                          crop_to_bin=crop_to_bin)[0]


def _scan_meta(bin: Bin, workpiece, parts: list[Workpiece], poses: list[np.ndarray], camera: Camera,
               noise: NoiseModel, *, seed: int, index: int, dropped: int, full: int, num_parts: int) -> dict:
    part_records = [{"instance": k + 1, "workpiece": part.name, "T_world_from_part": pose.round(9).tolist(),
                     **({"shape": part.params} if workpiece in RANDOM_NAMES else {})}
                    for k, (part, pose) in enumerate(zip(parts, poses))]
    workpiece_name = workpiece if isinstance(workpiece, str) else workpiece.name
    workpiece_params = {} if isinstance(workpiece, str) else workpiece.params
    return {
        "label_source": "sim",
        "source": "sim",
        "camera": camera.to_json(),
        "bin": {"name": bin.name, **bin.params},
        "workpiece": {"name": workpiece_name, **workpiece_params},
        "num_parts": len(parts),
        "num_dropped": dropped,
        "num_parts_full_sequence": num_parts,
        "full_bin_count": full,
        "fill_level": round(len(parts) / full, 4),
        "parts": part_records,
        "noise": noise.to_json(),
        "seed": int(seed),
        "scan_in_scene": index,
        "binseg_version": _version(),
    }
