"""Pose estimation, stage 2: detections vs ground-truth poses -> symmetry-aware errors and detection counts.

Errors (all symmetry-aware, so a washer turned about its axis scores 0):
- position error: distance between the model centre (its surface centroid, which every symmetry keeps) in
  the found and the true pose, metres;
- orientation error: the smallest rotation angle between found and true pose over the symmetry group
  (a continuous axis: the angle between the two axis directions, and its flip where the part has one);
- MSSD (BOP): the largest distance a model sample moves between the two poses, smallest over the group.
A detection is matched to the part whose centre is nearest (each part at most once, Hungarian on MSSD,
within half a diameter); it is correct when MSSD <= MSSD_THRESHOLD * diameter, wrong when matched but not
correct, and a phantom when no part lies within half a diameter.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from binseg.pose.model import PartModel

#: BOP's MSSD recall averages thresholds of 5-50 % of the diameter; a robot gripper needs the tight end.
MSSD_THRESHOLD = 0.1
#: Discretization of a continuous symmetry for MSSD, degrees.
CONTINUOUS_STEP_DEG = 2.0


def _angle_deg(rotation: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(rotation) - 1) / 2, -1.0, 1.0))))


def _group(model: PartModel) -> np.ndarray:
    """(S, 4, 4) symmetries, a continuous axis discretized at CONTINUOUS_STEP_DEG."""
    if model.symmetry_axis is None:
        return model.symmetries
    from scipy.spatial.transform import Rotation

    angles = np.radians(np.arange(0, 360, CONTINUOUS_STEP_DEG))
    turns = Rotation.from_rotvec(angles[:, None] * model.symmetry_axis[None]).as_matrix()
    group = []
    for turn in turns:
        spin = np.eye(4)
        spin[:3, :3] = turn
        spin[:3, 3] = model.centre - turn @ model.centre
        group.extend(spin @ flip for flip in model.symmetries)
    return np.stack(group)


def position_error(model: PartModel, T_found: np.ndarray, T_true: np.ndarray) -> float:
    """Metres between the model centre in both poses (symmetry-invariant)."""
    found = T_found[:3, :3] @ model.centre + T_found[:3, 3]
    true = T_true[:3, :3] @ model.centre + T_true[:3, 3]
    return float(np.linalg.norm(found - true))


def orientation_error(model: PartModel, T_found: np.ndarray, T_true: np.ndarray) -> float:
    """Degrees: the smallest angle between the found and the true orientation over the part's symmetries.

    >>> from binseg.pose.model import PartModel
    >>> flat = PartModel("d", np.zeros((1, 3), np.float32), np.zeros((1, 3), np.float32), np.zeros((3, 3)),
    ...                  np.zeros((1, 3), np.int64), np.zeros(3), np.eye(4)[None], np.array([0.0, 0, 1]))
    >>> turned = np.eye(4); turned[:2, :2] = [[0, -1], [1, 0]]                   # 90 degrees about z
    >>> round(orientation_error(flat, turned, np.eye(4)), 6)
    0.0
    """
    if model.symmetry_axis is not None:
        axis = model.symmetry_axis
        found, true = T_found[:3, :3] @ axis, T_true[:3, :3] @ axis
        cosine = float(np.clip(found @ true, -1.0, 1.0))
        has_flip = any(S[:3, :3] @ axis @ axis < -0.5 for S in model.symmetries)
        return float(np.degrees(np.arccos(abs(cosine) if has_flip else cosine)))
    relative = T_found[:3, :3].T @ T_true[:3, :3]
    return min(_angle_deg(relative @ S[:3, :3].T) for S in model.symmetries)


def mssd(model: PartModel, T_found: np.ndarray, T_true: np.ndarray, *, num_points: int = 300) -> float:
    """Maximum symmetry-aware surface distance (BOP), metres."""
    step = max(1, len(model.points) // num_points)
    points = model.points[::step].astype(np.float64)
    found = points @ T_found[:3, :3].T + T_found[:3, 3]
    group = _group(model)
    true_group = np.einsum("ij,sjk->sik", T_true, group)                  # (S, 4, 4)
    true = np.einsum("sij,nj->sni", true_group[:, :3, :3], points) + true_group[:, None, :3, 3]
    return float(np.linalg.norm(true - found[None], axis=2).max(axis=1).min())


@dataclass(frozen=True)
class Match:
    detection: int
    part: int | None                 # index into the ground-truth list, None = phantom
    position_error: float            # metres (nan for a phantom)
    orientation_error: float         # degrees
    mssd: float
    is_correct: bool


@dataclass(frozen=True)
class SceneScore:
    matches: tuple
    num_visible: int
    num_correct: int
    num_wrong: int
    num_phantom: int

    @property
    def recall(self) -> float:
        """Correct detections / visible parts."""
        return self.num_correct / self.num_visible if self.num_visible else float("nan")


def score_detections(model: PartModel, found_poses: list, true_poses: list, *, visible: list | None = None,
                     threshold: float = MSSD_THRESHOLD) -> SceneScore:
    """Match found poses to true ones and count correct / wrong / phantom detections.

    found_poses, true_poses : lists of (4, 4) T_world_from_part. visible : one bool per true pose (the part
    shows enough surface to be found; default all) — recall counts visible parts, matching uses all parts.
    """
    from scipy.optimize import linear_sum_assignment

    diameter = model.diameter
    visible = [True] * len(true_poses) if visible is None else list(visible)
    cost = np.full((len(found_poses), len(true_poses)), np.inf)
    for row, found in enumerate(found_poses):
        for col, true in enumerate(true_poses):
            if position_error(model, found, true) <= 0.5 * diameter:
                cost[row, col] = mssd(model, found, true)
    pairs = {}
    if cost.size and np.isfinite(cost).any():
        rows, cols = linear_sum_assignment(np.where(np.isfinite(cost), cost, 1e6))
        pairs = {r: c for r, c in zip(rows, cols) if np.isfinite(cost[r, c])}
    matches = []
    for row, found in enumerate(found_poses):
        col = pairs.get(row)
        if col is None:
            matches.append(Match(row, None, float("nan"), float("nan"), float("nan"), False))
            continue
        distance = float(cost[row, col])
        matches.append(Match(row, int(col), position_error(model, found, true_poses[col]),
                             orientation_error(model, found, true_poses[col]), distance,
                             distance <= threshold * diameter))
    num_correct = sum(m.is_correct for m in matches)
    num_phantom = sum(m.part is None for m in matches)
    return SceneScore(tuple(matches), int(sum(visible)), num_correct, len(matches) - num_correct - num_phantom,
                      num_phantom)
