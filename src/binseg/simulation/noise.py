"""Sensor noise models: ideal depth -> the depth a structured-light sensor (PhoXi / Ensenso-like) returns.

In: per-pixel ideal depth (H, W) metres, hit points and normals (world frame), the camera and the ray
scene (to cast from the projector). Out: (H, W) float32 depth along the optical axis, NaN = no return.
Every effect has one parameter with a physical meaning; `ideal` turns them all off.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np

from binseg._checks import InputError


@dataclass(frozen=True)
class NoiseModel:
    """Parameters of a structured-light sensor (all lengths in metres, angles in degrees).

    name : model name recorded in scan.json.
    baseline : (x, y, z) projector position in the camera frame. A surface lit by the projector but
        hidden from it (or the reverse) returns nothing: the shadow beside every object edge.
    sigma_at_1m : depth noise standard deviation at 1 m; triangulation error grows with depth squared.
    grazing_start_deg, grazing_end_deg : incidence angle (to the camera or the projector, whichever is
        worse) where dropouts start, and where every pixel drops out; the probability ramps between.
    specular_deg, specular_dropout : on workpieces (bare metal), pixels whose normal lies within
        specular_deg of the camera-projector half vector saturate and drop with this probability.
    dark_spot_fraction, dark_spot_size_px : fraction of the image covered by dark or shiny blotches
        (oil, rust, labels) that return nothing, and their typical size in pixels.
    speckle_dropout : probability that any other pixel drops (decoding failures).
    flying_pixel_prob, edge_jump : at depth jumps larger than edge_jump, the probability that a pixel
        reports a depth mixed between the near and the far surface (a "flying pixel").
    quantization : depth step of the sensor's output.
    depth_range : (near, far) working range; nothing is returned outside it.
    """

    name: str = "ideal"
    baseline: tuple[float, float, float] = (0.0, 0.0, 0.0)
    sigma_at_1m: float = 0.0
    grazing_start_deg: float = 90.0
    grazing_end_deg: float = 90.0
    specular_deg: float = 0.0
    specular_dropout: float = 0.0
    dark_spot_fraction: float = 0.0
    dark_spot_size_px: float = 12.0
    speckle_dropout: float = 0.0
    flying_pixel_prob: float = 0.0
    edge_jump: float = 0.01
    quantization: float = 0.0
    depth_range: tuple[float, float] = (0.0, np.inf)

    def to_json(self) -> dict:
        record = asdict(self)
        record["baseline"] = list(self.baseline)
        record["depth_range"] = [float(v) if np.isfinite(v) else None for v in self.depth_range]
        return record

    @property
    def is_ideal(self) -> bool:
        return replace(self, name="ideal") == NoiseModel()


#: Tuned against the PhoXi scans in ../shared/real/phoxi (see docs/SIMULATION.md for the comparison).
PHOXI = NoiseModel(
    name="phoxi",
    baseline=(-0.2, 0.0, 0.0),
    sigma_at_1m=0.0002,
    grazing_start_deg=65.0,
    grazing_end_deg=85.0,
    specular_deg=3.0,
    specular_dropout=0.15,
    dark_spot_fraction=0.005,
    dark_spot_size_px=10.0,
    speckle_dropout=0.001,
    flying_pixel_prob=0.3,
    edge_jump=0.01,
    quantization=0.0001,
    depth_range=(0.5, 3.5),
)

#: Parameter sets of the sensors scene randomization draws from (sensor.SENSORS). The structured-light
#: sets scale the PhoXi model (tuned on real scans) by each sensor's baseline and published precision;
#: the stereo sets (Ensenso-like, RealSense-like active stereo) have a second camera where the projector
#: is (its occlusion is the shadow), noise an order of magnitude higher, larger dark blotches where the
#: matcher fails, and more flying pixels at edges (the matching window straddles them). Not tuned on
#: real scans of those sensors: they widen the training distribution, they do not replicate a sensor.
SENSOR_NOISE = {
    "phoxi-s": replace(PHOXI, name="phoxi-s", baseline=(-0.1, 0.0, 0.0), sigma_at_1m=0.00025, depth_range=(0.38, 0.53)),
    "phoxi-m": replace(PHOXI, name="phoxi-m", depth_range=(0.45, 1.12)),
    "phoxi-l": replace(PHOXI, name="phoxi-l", baseline=(-0.55, 0.0, 0.0), sigma_at_1m=0.00015, depth_range=(0.87, 2.16)),
    "zivid": replace(PHOXI, name="zivid", baseline=(-0.14, 0.0, 0.0), sigma_at_1m=0.00015, specular_deg=5.0,
                     specular_dropout=0.3, dark_spot_fraction=0.003, depth_range=(0.3, 1.7)),
    "ensenso": NoiseModel(name="ensenso", baseline=(0.1, 0.0, 0.0), sigma_at_1m=0.0006, grazing_start_deg=55.0,
                          grazing_end_deg=80.0, specular_deg=4.0, specular_dropout=0.3, dark_spot_fraction=0.01,
                          dark_spot_size_px=15.0, speckle_dropout=0.005, flying_pixel_prob=0.5, edge_jump=0.01,
                          quantization=0.0002, depth_range=(0.3, 3.0)),
    "realsense": NoiseModel(name="realsense", baseline=(0.055, 0.0, 0.0), sigma_at_1m=0.002, grazing_start_deg=50.0,
                            grazing_end_deg=75.0, specular_deg=5.0, specular_dropout=0.4, dark_spot_fraction=0.03,
                            dark_spot_size_px=20.0, speckle_dropout=0.01, flying_pixel_prob=0.7, edge_jump=0.02,
                            quantization=0.001, depth_range=(0.3, 3.0)),
}

NOISE_MODELS = {"ideal": NoiseModel(), "phoxi": PHOXI, "structured-light": replace(PHOXI, name="structured-light"),
                **SENSOR_NOISE}


def resolve_noise(spec: str | NoiseModel) -> NoiseModel:
    if isinstance(spec, NoiseModel):
        return spec
    if spec not in NOISE_MODELS:
        raise InputError(f"unknown noise model {spec!r}; choose from: {', '.join(NOISE_MODELS)}")
    return NOISE_MODELS[spec]


def projector_position(camera, model: NoiseModel) -> np.ndarray:
    """(3,) world position of the projector (camera frame offset `baseline`)."""
    pose = camera.T_world_from_cam
    return pose[:3, :3] @ np.asarray(model.baseline, dtype=np.float64) + pose[:3, 3]


def _incidence_cos(normals: np.ndarray, points: np.ndarray, viewer: np.ndarray) -> np.ndarray:
    to_viewer = viewer - points
    to_viewer /= np.linalg.norm(to_viewer, axis=-1, keepdims=True)
    return np.abs(np.sum(normals * to_viewer, axis=-1)), to_viewer


def _smooth_field(shape, size_px: float, rng: np.random.Generator) -> np.ndarray:
    """A smooth random field with unit spread and blotches about size_px across."""
    import cv2

    field = rng.standard_normal(shape).astype(np.float32)
    field = cv2.GaussianBlur(field, (0, 0), sigmaX=max(size_px / 2, 0.5), borderType=cv2.BORDER_REFLECT)
    return field / max(float(field.std()), 1e-9)


def _edge_partner(depth: np.ndarray, jump: float) -> np.ndarray:
    """(H, W) depth of the farthest 4-neighbour where it differs by more than `jump` (NaN elsewhere)."""
    padded = np.pad(depth, 1, mode="edge")
    neighbours = np.stack([padded[:-2, 1:-1], padded[2:, 1:-1], padded[1:-1, :-2], padded[1:-1, 2:]])
    neighbours = np.where(np.isfinite(neighbours), neighbours, -np.inf)
    far = neighbours.max(axis=0)
    near = np.where(np.isfinite(neighbours), neighbours, np.inf).min(axis=0)
    partner = np.where(far - depth > jump, far, np.where(depth - near > jump, near, np.nan))
    return np.where(np.isfinite(depth), partner, np.nan)


def apply_noise(model: NoiseModel, *, depth: np.ndarray, points: np.ndarray, normals: np.ndarray,
                is_workpiece: np.ndarray, camera, ray_scene, rng: np.random.Generator) -> np.ndarray:
    """The depth the sensor returns.

    depth : (H, W) float ideal depth along the optical axis, metres; inf or NaN = ray missed.
    points, normals : (H, W, 3) world-frame hit points and unit normals.
    is_workpiece : (H, W) bool, pixels that see a part (specular metal).
    camera : sensor.Camera; ray_scene : sensor.RayScene holding the same meshes (for projector shadows).
    Returns (H, W) float32 depth, metres, NaN = no return.
    """
    depth = np.where(np.isfinite(depth), depth, np.nan).astype(np.float64)
    if model.is_ideal:
        return depth.astype(np.float32)
    valid = np.isfinite(depth)
    drop = np.zeros(depth.shape, dtype=bool)
    safe_points = np.where(valid[..., None], points, 0.0)
    projector = projector_position(camera, model)
    cos_camera, to_camera = _incidence_cos(normals, safe_points, camera.position)
    cos_projector, to_projector = _incidence_cos(normals, safe_points, projector)
    if np.any(model.baseline):
        drop |= ray_scene.occluded(projector, safe_points) & valid
    angle = np.degrees(np.arccos(np.clip(np.minimum(cos_camera, cos_projector), 0, 1)))
    span = max(model.grazing_end_deg - model.grazing_start_deg, 1e-6)
    p_grazing = np.clip((angle - model.grazing_start_deg) / span, 0, 1)
    drop |= rng.random(depth.shape) < p_grazing
    if model.specular_dropout > 0 and model.specular_deg > 0:
        half = to_camera + to_projector
        half /= np.maximum(np.linalg.norm(half, axis=-1, keepdims=True), 1e-12)
        glint = np.abs(np.sum(normals * half, axis=-1)) > np.cos(np.radians(model.specular_deg))
        drop |= glint & is_workpiece & (rng.random(depth.shape) < model.specular_dropout)
    if model.dark_spot_fraction > 0:
        field = _smooth_field(depth.shape, model.dark_spot_size_px, rng)
        drop |= field > np.quantile(field, 1 - model.dark_spot_fraction)
    if model.speckle_dropout > 0:
        drop |= rng.random(depth.shape) < model.speckle_dropout
    noisy = depth.copy()
    if model.flying_pixel_prob > 0:
        partner = _edge_partner(depth, model.edge_jump)
        flies = np.isfinite(partner) & (rng.random(depth.shape) < model.flying_pixel_prob)
        mix = rng.random(depth.shape)
        noisy = np.where(flies, depth + mix * (np.where(flies, partner, depth) - depth), noisy)
    if model.sigma_at_1m > 0:
        noisy = noisy + rng.standard_normal(depth.shape) * model.sigma_at_1m * noisy ** 2
    if model.quantization > 0:
        noisy = np.round(noisy / model.quantization) * model.quantization
    near, far = model.depth_range
    with np.errstate(invalid="ignore"):
        drop |= (noisy < near) | (noisy > far)
    return np.where(valid & ~drop, noisy, np.nan).astype(np.float32)
