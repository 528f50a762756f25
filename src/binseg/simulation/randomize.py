"""Scene randomization: every factor of a simulated cell (bin, support, surroundings, sensor, camera) drawn
from the scene seed, or fixed by the caller.

plan_scene(seed=..., fixed={...}) -> ScenePlan (the bin in its world pose, the static surroundings, the bin's
ground truth, the scene's factors); draw_view(plan, ...) -> (Camera, the scan's camera factors). Each group
of factors draws from its own stream of the seed, and every factor is drawn even when fixed, so fixing
one factor never changes the others (FACTORS lists them with their ranges).
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from binseg._checks import InputError
from binseg.simulation.bins import Bin
from binseg.simulation.procedural import BinShape, procedural_bin
from binseg.simulation.sensor import SENSORS, Camera, aimed_camera, project_points, sensor_intrinsics
from binseg.simulation.surroundings import (SUPPORTS, PALLET_HEIGHT, SceneMesh, Support, build_support,
                                            place_clutter, place_neighbours, robot_gripper, room_floor, yaw_pose)
from binseg.simulation.truth import bin_truth, flat_surface_truth

BIN_STYLES = ("box", "drafted", "tray", "soft", "lattice", "damaged", "builtin", "mesh")
_RANDOM_STYLES = {"box": 0.15, "drafted": 0.35, "tray": 0.1, "soft": 0.15, "lattice": 0.1, "damaged": 0.15}
_RANDOM_SUPPORTS = {"floor": 0.25, "pallet": 0.25, "table": 0.3, "conveyor": 0.2}
#: Share of randomized scenes without a bin (parts on the work surface).
FLAT_SURFACE_SHARE = 0.05
MESH_SUFFIXES = (".stl", ".obj", ".ply")


@dataclass(frozen=True)
class Factor:
    """kind : "choice" | "float" | "int" | "bool"; allowed : choices, or the (low, high) a fixed value
    must lie in; random : what a randomized scene draws (words, for --list and the docs); per_scan :
    drawn again for every scan (the camera), else once per scene."""

    kind: str
    allowed: tuple
    random: str
    help: str
    per_scan: bool = False


FACTORS = {
    "scene_kind": Factor("choice", ("bin", "flat_surface"), f"bin, {FLAT_SURFACE_SHARE:.0%} flat_surface",
                         "a bin, or parts lying on the work surface without one"),
    "bin_style": Factor("choice", BIN_STYLES, "box, drafted, tray, soft, lattice, damaged",
                        "procedural style (builtin / mesh: --bin NAME / FILE / FOLDER)"),
    "bin_length": Factor("float", (0.1, 2.0), "0.3-1.0 m log-uniform (trays 0.3-0.8)", "inner floor length, m"),
    "bin_width": Factor("float", (0.1, 2.0), "0.55-1.0 x length", "inner floor width, m"),
    "bin_depth": Factor("float", (0.02, 1.0), "0.12-0.45 m (trays 0.03-0.09)", "inner depth, m"),
    "draft_deg": Factor("float", (0.0, 30.0), "0 (box, lattice), else 2-20", "wall draft, degrees"),
    "corner_radius": Factor("float", (0.0, 0.5), "0-10 mm (box), else 5-80 mm", "floor corner radius, m"),
    "floor_fillet": Factor("float", (0.0, 0.2), "0 (box, lattice; 30 %), else 5-120 mm, at most 0.4 x depth",
                           "rounded floor-to-wall edge, m"),
    "wall": Factor("float", (0.005, 0.1), "4-25 mm", "wall thickness, m"),
    "rim_width": Factor("float", (0.0, 0.1), "0-30 mm", "flat rim beyond the wall, m"),
    "lip_height": Factor("float", (0.0, 0.2), "0 (40 %), else up to 50 mm", "skirt under the rim, m"),
    "num_ribs": Factor("int", (0, 12), "0 (40 %), else 2-6", "stacking ribs per long side"),
    "foot_height": Factor("float", (0.0, 0.2), "0 (60 %), else 10-60 mm", "feet under the corners, m"),
    "sag": Factor("float", (0.0, 0.1), "soft: 5-30 mm, else 0", "soft tote wall lean at the rim, m"),
    "crush": Factor("float", (0.0, 0.1), "damaged: 10-40 mm, else 0", "damaged corner pushed in, m"),
    "notch_depth": Factor("float", (0.0, 0.2), "damaged: 10-60 mm (70 %), else 0", "broken rim piece, m"),
    "bin_yaw_deg": Factor("float", (-180.0, 180.0), "-25..25", "bin rotation about z, degrees"),
    "support": Factor("choice", SUPPORTS, "floor 25 %, pallet 25 %, table 30 %, conveyor 20 %",
                      "what the bin stands on"),
    "support_height": Factor("float", (0.0, 2.0), "pallet 0.144 (x2 30 %), table 0.6-0.95, conveyor 0.5-0.9",
                             "top of the support above the room floor, m"),
    "num_neighbours": Factor("int", (0, 3), "0-3", "bins beside the bin"),
    "num_clutter": Factor("int", (0, 12), "0-6", "boxes and cylinders on the support"),
    "robot": Factor("bool", (False, True), "40 %", "a robot gripper and forearm over the bin"),
    "sensor": Factor("choice", tuple(SENSORS), "one whose working range fits the bin",
                     "sensor model: field of view, range, noise"),
    "far_returns": Factor("bool", (False, True), "no (never drawn)",
                          "the sensor also returns depth beyond its working range, out to 10 m (scene.FAR_RETURN_RANGE: a "
                          "long-range stereo or time-of-flight camera that sees the room around the cell)"),
    "standoff": Factor("float", (0.2, 4.0), "0.5-2.5 m within the sensor's range, bin in view",
                       "distance from the camera to the aim point, m", per_scan=True),
    "tilt_deg": Factor("float", (0.0, 60.0), "0-30", "optical axis from straight down, degrees", per_scan=True),
    "azimuth_deg": Factor("float", (-180.0, 180.0), "-180..180", "direction of the tilt, degrees", per_scan=True),
    "roll_deg": Factor("float", (-180.0, 180.0), "-180..180", "rotation about the optical axis, degrees",
                       per_scan=True),
    "aim_offset_x": Factor("float", (-2.0, 2.0), "+-25 % of the bin's half length",
                           "aim point off the bin centre (bin x), m", per_scan=True),
    "aim_offset_y": Factor("float", (-2.0, 2.0), "+-25 % of the bin's half width",
                           "aim point off the bin centre (bin y), m", per_scan=True),
    "close_view": Factor("bool", (False, True), "no (never drawn)",
                         "the camera at 0.45-0.8 times the distance the whole rim needs: the bin fills the view and its rim "
                         "leaves it, as in a close-up cell", per_scan=True),
}
SCENE_FACTORS = tuple(name for name, factor in FACTORS.items() if not factor.per_scan)
VIEW_FACTORS = tuple(name for name, factor in FACTORS.items() if factor.per_scan)


def check_factors(fixed: dict | None) -> dict:
    """Validate fixed factor values (names and ranges); returns a clean copy."""
    clean = {}
    for name, value in (fixed or {}).items():
        if name not in FACTORS:
            raise InputError(f"unknown scene factor {name!r}; choose from: {', '.join(FACTORS)}")
        factor = FACTORS[name]
        flag = "--" + name.replace("_", "-")
        if value is None:
            continue
        if factor.kind == "choice":
            if value not in factor.allowed:
                raise InputError(f"{flag} must be one of {', '.join(factor.allowed)}, got {value!r}")
        elif factor.kind == "bool":
            if not isinstance(value, (bool, np.bool_)):
                raise InputError(f"{flag} must be true or false, got {value!r}")
            value = bool(value)
        else:
            low, high = factor.allowed
            number = float(value) if factor.kind == "float" else value
            if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) \
                    or (factor.kind == "int" and int(value) != value) or not low <= number <= high:
                raise InputError(f"{flag} must be a{'n integer' if factor.kind == 'int' else ' number'} in "
                                 f"{low:g}..{high:g}, got {value!r}")
            value = int(value) if factor.kind == "int" else float(value)
        clean[name] = value
    return clean


def _stream(seed: int, name: str, *extra: int) -> np.random.Generator:
    """An independent generator per factor group (crc32 of its name), the same on every machine."""
    return np.random.default_rng([int(seed), zlib.crc32(name.encode()), *[int(v) for v in extra]])


class _Picker:
    """Draws a factor, then lets a fixed value override it (the stream advances either way)."""

    def __init__(self, fixed: dict):
        self.fixed, self.values = fixed, {}

    def __call__(self, name: str, drawn):
        value = self.fixed.get(name, drawn)
        if isinstance(value, (np.floating, float)):
            value = round(float(value), 6)
        elif isinstance(value, (np.integer,)):
            value = int(value)
        elif isinstance(value, np.bool_):
            value = bool(value)
        elif isinstance(value, np.str_):
            value = str(value)
        self.values[name] = value
        return value


def _weighted(rng: np.random.Generator, weights: dict) -> str:
    names = list(weights)
    p = np.asarray([weights[n] for n in names], dtype=np.float64)
    return str(names[int(rng.choice(len(names), p=p / p.sum()))])


def _draw_shape(pick: _Picker, rng: np.random.Generator, style: str) -> BinShape:
    """The procedural bin's dimensions and features for `style` (every draw happens for every style)."""
    tray = style == "tray"
    length = pick("bin_length", math.exp(rng.uniform(math.log(0.3), math.log(0.8 if tray else 1.0))))
    width = pick("bin_width", length * rng.uniform(0.55, 1.0))
    depth_draw = rng.uniform(0.03, 0.09) if tray else rng.uniform(0.12, min(0.45, max(0.9 * width, 0.13)))
    depth = pick("bin_depth", depth_draw)
    sloped = style in ("drafted", "tray", "soft", "damaged")
    draft = pick("draft_deg", rng.uniform(2.0, 20.0) if sloped else 0.0)
    radius_draw = rng.uniform(0.0, 0.01) if style == "box" else rng.uniform(0.005, min(0.08, 0.2 * width))
    radius = pick("corner_radius", 0.0 if style == "lattice" else radius_draw)
    wall = pick("wall", rng.uniform(0.01, 0.02) if style == "lattice" else rng.uniform(0.004, 0.025))
    rim = pick("rim_width", rng.uniform(0.0, 0.03))
    lip_draw = rng.uniform(0.005, min(0.05, 0.3 * depth))
    lip = pick("lip_height", lip_draw if rng.random() < 0.6 else 0.0)
    ribs_draw = int(rng.integers(2, 7))
    ribs = pick("num_ribs", ribs_draw if rng.random() < 0.6 and style != "soft" else 0)
    foot_draw = rng.uniform(0.01, 0.06)
    feet = pick("foot_height", foot_draw if rng.random() < 0.4 else 0.0)
    sag = pick("sag", rng.uniform(0.005, 0.03) if style == "soft" else 0.0)
    crush = pick("crush", rng.uniform(0.01, 0.04) if style == "damaged" else 0.0)
    notch_draw = rng.uniform(0.01, min(0.06, 0.4 * depth))
    notch = pick("notch_depth", notch_draw if style == "damaged" and rng.random() < 0.7 else 0.0)
    shape_seed = int(rng.integers(2 ** 31))
    fillet_draw = rng.uniform(0.005, 0.12)  # drawn after everything above, so older factors keep their values
    has_fillet = style not in ("box", "lattice") and rng.random() < 0.7
    fillet = pick("floor_fillet", min(fillet_draw, 0.4 * depth) if has_fillet else 0.0)
    return BinShape(length=length, width=width, depth=depth, draft_deg=draft, corner_radius=min(radius, width / 2),
                    floor_fillet=fillet,
                    wall=wall, rim_width=rim, lip_height=lip, num_ribs=ribs, foot_height=feet, sag=sag, crush=crush,
                    notch_depth=notch, shape_seed=shape_seed, style="lattice" if style == "lattice" else "solid",
                    name=f"procedural_{style}")


@dataclass(frozen=True, eq=False)
class ScenePlan:
    """One randomized cell.

    factors : the scene's factors (FACTORS names -> JSON values). bin : the container pybullet drops into,
    in the bin frame (flat_surface: an invisible work area on the surface). T_world_from_bin : (4, 4).
    static_meshes : SceneMesh tuple, world frame, the bin first (absent for flat_surface). truth : the
    "bin_truth" record. sensor : sensor.SensorSpec. standoff_range : (low, high) metres where the bin fits
    the view within the sensor's range. surroundings : what was placed, for the scan's metadata.
    """

    factors: dict
    bin: Bin
    T_world_from_bin: np.ndarray
    static_meshes: tuple
    truth: dict
    sensor: object
    standoff_range: tuple
    surroundings: dict
    avoid_boxes: tuple = ()

    @property
    def is_flat(self) -> bool:
        return self.factors["scene_kind"] == "flat_surface"


def _mesh_files(folder: Path) -> list[Path]:
    files = sorted(p for p in Path(folder).iterdir() if p.suffix.lower() in MESH_SUFFIXES)
    if not files:
        raise InputError(f"bin folder {folder} holds no mesh file ({', '.join(MESH_SUFFIXES)})")
    return files


def load_mesh_bin(path: Path, units: str) -> Bin:
    """A user's bin mesh; units "auto" takes the first of m, mm, cm, inch that gives a plausible size."""
    from binseg.simulation.bins import load_bin

    if units != "auto":
        return load_bin(path, units=units)
    for candidate in ("m", "mm", "cm", "inch"):
        try:
            return load_bin(path, units=candidate)
        except InputError as error:
            if "plausible bin size" not in str(error):
                raise
    raise InputError(f"bin {path} has no plausible size in m, mm, cm or inch; give --bin-units")


def _resolve_bin_choice(pick: _Picker, rng: np.random.Generator, bin_spec, bin_units: str):
    """(style, Bin or None): a given bin (built-in name, mesh file, or folder of meshes) or a procedural one."""
    from binseg.simulation.bins import Bin as BinType, resolve_bin

    style_draw = _weighted(rng, _RANDOM_STYLES)
    file_draw = rng.random()
    if bin_spec is None:
        style = pick("bin_style", style_draw)
        if style in ("builtin", "mesh"):
            raise InputError(f"--bin-style {style} needs --bin NAME, FILE or FOLDER")
        return style, None, None
    if isinstance(bin_spec, BinType):
        pick("bin_style", "builtin")
        return "builtin", bin_spec, None
    path = Path(str(bin_spec))
    if path.is_dir():
        files = _mesh_files(path)
        chosen = files[int(file_draw * len(files))]
        pick("bin_style", "mesh")
        return "mesh", load_mesh_bin(chosen, bin_units), str(chosen)
    if path.suffix.lower() in MESH_SUFFIXES or path.exists():
        pick("bin_style", "mesh")
        return "mesh", load_mesh_bin(path, bin_units), str(path)
    pick("bin_style", "builtin")
    return "builtin", resolve_bin(str(bin_spec)), None


def plan_scene(*, seed: int, fixed: dict | None = None, bin=None, bin_units: str = "auto") -> ScenePlan:
    """Draw (or take from `fixed`) every scene factor and build the cell.

    bin : None (a procedural bin), a built-in name, a mesh file, a folder of mesh files (one drawn per
    scene) or a bins.Bin. bin_units : units of mesh files, "auto" to guess from the size.
    """
    fixed = check_factors(fixed)
    pick = _Picker(fixed)
    rng = _stream(seed, "scene")
    kind = pick("scene_kind", "flat_surface" if rng.random() < FLAT_SURFACE_SHARE else "bin")
    bin_rng = _stream(seed, "bin")
    style, given, mesh_file = _resolve_bin_choice(pick, bin_rng, bin, bin_units)
    shape = _draw_shape(pick, bin_rng, style if style not in ("builtin", "mesh") else "box")
    if kind == "flat_surface":
        main = None
    elif given is not None:
        main = given
        for name in ("bin_length", "bin_width", "bin_depth"):
            pick.values[name] = round(float(main.inner_size[("bin_length", "bin_width", "bin_depth").index(name)]), 6)
    else:
        main = procedural_bin(shape)
    place_rng = _stream(seed, "placement")
    yaw = pick("bin_yaw_deg", place_rng.uniform(-25, 25))
    support_kind = pick("support", _weighted(place_rng, _RANDOM_SUPPORTS))
    heights = {"floor": 0.0, "pallet": PALLET_HEIGHT * (2 if place_rng.random() < 0.3 else 1),
               "table": place_rng.uniform(0.6, 0.95), "conveyor": place_rng.uniform(0.5, 0.9)}
    height = pick("support_height", heights[support_kind])
    if kind == "flat_surface":
        area_half = place_rng.uniform([0.15, 0.12], [0.4, 0.3])
        footprint = tuple(area_half)
    else:
        footprint = tuple(main.outer_half_xy)
        area_half = None
    support = build_support(support_kind, height=height, bin_half_xy=footprint, yaw_deg=yaw, rng=place_rng)
    room = np.maximum(np.asarray(support.half_xy) - np.asarray(footprint) - 0.01, 0.0)
    if support_kind == "floor":
        room = np.minimum(room, 0.3)
    offset_local = place_rng.uniform(-0.8, 0.8, 2) * room
    offset_world = support.to_world(offset_local[None])[0]
    statics = [room_floor()] + list(support.meshes)
    if kind == "flat_surface":
        T_world_from_bin = yaw_pose(yaw, (offset_world[0], offset_world[1], support.top_z))
        container = _work_area(area_half, support, offset_local)
        truth = flat_surface_truth(support.top_outline_xy(), surface_z=support.top_z)
    else:
        T_world_from_bin = yaw_pose(yaw, (offset_world[0], offset_world[1], support.top_z - main.ground_z))
        container = main
        statics.insert(0, SceneMesh(main.vertices @ T_world_from_bin[:3, :3].T + T_world_from_bin[:3, 3], main.faces,
                                    2, "bin"))
        truth = bin_truth(main, T_world_from_bin, support_z=support.top_z)
    surround_rng = _stream(seed, "surroundings")
    num_neighbours = pick("num_neighbours", int(surround_rng.choice(4, p=[0.4, 0.25, 0.2, 0.15])))
    neighbour_shapes = [_draw_shape(_Picker({}), surround_rng, _weighted(surround_rng, {"box": 1, "drafted": 1}))
                        for _ in range(3)]
    neighbours = [procedural_bin(BinShape(**{**s.__dict__, "length": min(s.length, 0.7), "width": min(s.width, 0.6),
                                             "name": "neighbour"}))
                  for s in neighbour_shapes[:num_neighbours]]
    main_half = np.abs(offset_local) + np.asarray(footprint)
    neighbour_meshes, neighbour_records = place_neighbours(neighbours, main_half_xy=main_half, support=support,
                                                           rng=surround_rng)
    statics += neighbour_meshes
    keep_out = [(offset_world, float(np.hypot(*footprint)))]
    keep_out += [(np.asarray(r["T_world_from_bin"])[:2, 3], float(np.hypot(*n.outer_half_xy)))
                 for r, n in zip(neighbour_records, neighbours)]
    num_clutter = pick("num_clutter", int(surround_rng.integers(0, 7)))
    clutter = place_clutter(num_clutter, support=support, keep_out=keep_out, rng=surround_rng)
    statics += clutter
    robot_rng = _stream(seed, "robot")
    has_robot = pick("robot", bool(robot_rng.random() < 0.4))
    inner_half = np.asarray(container.interior_half_xy)
    tip_local = robot_rng.uniform(-0.6, 0.6, 2) * inner_half
    tip = (T_world_from_bin[:3, :3] @ np.array([*tip_local, 0.0]) + T_world_from_bin[:3, 3])
    tip[2] = truth["rim_z"] + robot_rng.uniform(0.1, 0.35)
    robot = robot_gripper(tip_xyz=tip, azimuth_deg=robot_rng.uniform(0, 360), elevation_deg=robot_rng.uniform(10, 40),
                          rng=robot_rng)
    avoid = ()
    if has_robot:
        statics.append(robot)
        avoid = ((robot.vertices.min(axis=0) - 0.15, robot.vertices.max(axis=0) + 0.15),)
    sensor_rng = _stream(seed, "sensor")
    ranges = {name: _standoff_range(spec, truth, container) for name, spec in SENSORS.items()}
    feasible = [name for name, (low, high) in ranges.items() if low <= high]
    sensor_draw = str(feasible[int(sensor_rng.integers(len(feasible)))]) if feasible else \
        max(ranges, key=lambda name: ranges[name][1])
    sensor_name = pick("sensor", sensor_draw)
    pick("far_returns", False)  # never drawn: seeds keep their scenes (scene.simulate_scene applies it)
    low, high = ranges[sensor_name]
    standoff_range = (min(low, high), high)
    surroundings = {"support": {"kind": support.kind, "top_z": round(support.top_z, 6),
                                "half_xy": [round(float(v), 6) for v in support.half_xy]},
                    "neighbours": neighbour_records, "num_clutter_placed": len(clutter),
                    "robot_tip": [round(float(v), 6) for v in tip] if has_robot else None,
                    "bin_file": mesh_file}
    factors = {name: pick.values[name] for name in SCENE_FACTORS if name in pick.values}
    if kind == "flat_surface":
        factors.update(bin_style=None, bin_length=None, bin_width=None, bin_depth=None)
    for name, value in zip(("draft_deg", "corner_radius", "floor_fillet", "wall", "rim_width", "lip_height",
                            "num_ribs", "foot_height", "sag", "crush", "notch_depth"),
                           (shape.draft_deg, shape.corner_radius, shape.floor_fillet, shape.wall, shape.rim_width,
                            shape.lip_height, shape.num_ribs, shape.foot_height, shape.sag, shape.crush,
                            shape.notch_depth)):
        if style in ("builtin", "mesh") or kind == "flat_surface":
            factors[name] = None                  # not a procedural bin: these do not apply
        else:
            factors[name] = round(float(value), 6) if isinstance(value, float) else value
    return ScenePlan(factors=factors, bin=container, T_world_from_bin=T_world_from_bin, static_meshes=tuple(statics),
                     truth=truth, sensor=SENSORS[sensor_name], standoff_range=standoff_range,
                     surroundings=surroundings, avoid_boxes=avoid)


def _work_area(area_half, support: Support, offset_local) -> Bin:
    """An invisible container for a scene without a bin: a floor box the size of the support's top
    (parts that slide off it fall and are removed), parts dropped over area_half around its centre."""
    hx, hy = support.half_xy
    box = ((0.0, 0.0, -0.05), (hx + abs(offset_local[0]), hy + abs(offset_local[1]), 0.05))
    half = np.asarray(area_half, dtype=np.float64)
    rectangle = np.array([[half[0], half[1]], [-half[0], half[1]], [-half[0], -half[1]], [half[0], -half[1]]])
    return Bin(name="flat_surface", inner_size=(2 * half[0], 2 * half[1], 0.0), vertices=np.zeros((0, 3)),
               faces=np.zeros((0, 3), np.int64), collision_boxes=(box,), ground_z=0.0,
               outer_half_xy=(float(half[0]), float(half[1])), params={"style": "flat_surface"},
               rim_polygon_xy=rectangle, floor_polygon_xy=rectangle)


def _standoff_range(sensor, truth: dict, container: Bin) -> tuple[float, float]:
    """(low, high) stand-off, metres: 0.5-2.5 m, inside the sensor's working range down to the floor,
    and far enough that the bin's rim (plus the largest aim offset) fits the square view."""
    near, far = sensor.working_range
    half = np.asarray(container.outer_half_xy)
    radius = float(np.hypot(*half)) * 1.1 + 0.25 * float(half.max())
    fit = radius / math.tan(math.radians(sensor.fov_deg[1]) / 2) * 1.05
    depth = truth["rim_z"] - truth["floor_z"]
    return max(0.5, near + 0.01, fit), min(2.5, far - depth - 0.03)


def draw_view(plan: ScenePlan, *, seed: int, scan_index: int, resolution: int, fixed: dict | None = None,
              tries: int = 25) -> tuple[Camera, dict]:
    """The camera of one scan: stand-off, tilt, azimuth, roll and aim offset drawn (or fixed) until the
    bin's rim lies inside the image, its rim and floor within the sensor's working range, and the camera
    clears the robot. Returns (Camera, camera factors,
    with "bin_rim_in_view" saying whether the whole rim is seen)."""
    fixed = check_factors(fixed)
    rng = _stream(seed, "view", scan_index)
    principal = rng.uniform(-0.02, 0.02, 2) * resolution
    intrinsics = sensor_intrinsics(plan.sensor, resolution, principal_offset=principal)
    rim = np.asarray(plan.truth["inner_rim_polygon_xy"])
    rim_points = np.column_stack([rim, np.full(len(rim), plan.truth["rim_z"])])
    floor = np.asarray(plan.truth["inner_floor_polygon_xy"])
    floor_points = np.column_stack([floor, np.full(len(floor), plan.truth["floor_z"])])
    near, far = plan.sensor.working_range
    half = np.asarray(plan.bin.outer_half_xy)
    low, high = plan.standoff_range
    best = None
    for _ in range(tries):
        pick = _Picker(fixed)
        # Never drawn, so that the draws of every other factor stay as they were; a fixed value only moves the camera in.
        close = pick("close_view", False)
        standoff = pick("standoff", rng.uniform(max(near + 0.01, 0.45 * low), max(near + 0.02, 0.8 * low)) if close
                        else rng.uniform(low, high))
        tilt = pick("tilt_deg", rng.uniform(0.0, 30.0))
        azimuth = pick("azimuth_deg", rng.uniform(-180.0, 180.0))
        roll = pick("roll_deg", rng.uniform(-180.0, 180.0))
        offset = rng.uniform(-0.25, 0.25, 2) * half
        offset_x, offset_y = pick("aim_offset_x", offset[0]), pick("aim_offset_y", offset[1])
        target = plan.T_world_from_bin[:3, :3] @ np.array([offset_x, offset_y, 0.0]) + plan.T_world_from_bin[:3, 3]
        target[2] = plan.truth["rim_z"]
        camera = aimed_camera(intrinsics=intrinsics, target=target, standoff=standoff, tilt_deg=tilt,
                              azimuth_deg=azimuth, roll_deg=roll)
        pixels, depth = project_points(camera, rim_points)
        margin = 2.0
        in_view = bool((depth > 0).all() and (pixels >= -0.5 + margin).all()
                       and (pixels[:, 0] <= resolution - 0.5 - margin).all()
                       and (pixels[:, 1] <= resolution - 0.5 - margin).all())
        # The stand-off range assumes a level camera: tilted, the far side of the floor lies deeper along the
        # axis and can leave the working range, which leaves an interior without data (no real cell does that).
        _, floor_depth = project_points(camera, floor_points)
        in_range = bool(depth.min() >= near and floor_depth.max() <= far - 0.01)
        clear = all(not ((camera.position >= lo) & (camera.position <= hi)).all() for lo, hi in plan.avoid_boxes)
        best = (camera, {**pick.values, "principal_offset_px": [round(float(v), 4) for v in principal],
                         "bin_rim_in_view": in_view})
        if (in_view or close) and in_range and clear:
            break
    return best
