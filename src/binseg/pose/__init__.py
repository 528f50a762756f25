"""Pose estimation of one workpiece type in a bin scan: CAD model -> poses T_world_from_part, with scoring.

model.py: CAD file -> PartModel (cached). detect.py: cloud (+ workpiece mask) -> Detections.
score.py: Detections vs ground-truth poses -> symmetry-aware errors, correct / wrong / phantom counts.
"""

from binseg.pose.detect import Detection, PoseEstimator, PoseResult
from binseg.pose.model import PartModel, load_part_model, part_model_from_mesh
from binseg.pose.score import (MSSD_THRESHOLD, SceneScore, mssd, orientation_error, position_error,
                               score_detections)

__all__ = ["PartModel", "load_part_model", "part_model_from_mesh", "PoseEstimator", "PoseResult", "Detection",
           "score_detections", "SceneScore", "position_error", "orientation_error", "mssd", "MSSD_THRESHOLD"]
