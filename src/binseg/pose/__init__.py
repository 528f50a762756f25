"""Pose estimation of one workpiece type in a bin scan: CAD model -> poses T_world_from_part, with scoring.

model.py: CAD file -> PartModel (cached). detect.py: cloud (+ workpiece mask) -> Detections.
score.py: Detections vs ground-truth poses -> errors, correct / wrong / phantom counts.
"""

from binseg.pose.model import PartModel, load_part_model, part_model_from_mesh

__all__ = ["PartModel", "load_part_model", "part_model_from_mesh"]
