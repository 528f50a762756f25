"""Synthetic training data: physics drops of workpieces into bins, a structured-light sensor model, exact labels.

simulate_scene() -> list[Scan] in memory; simulate_dataset() writes a dataset folder (io/layout.py).
Heavy engines (pybullet, Open3D, trimesh) are imported only when a scene is simulated.
"""

from binseg.simulation.bins import Bin, list_bins, load_bin
from binseg.simulation.noise import NOISE_MODELS, NoiseModel
from binseg.simulation.scene import simulate_empty_scan, simulate_scene
from binseg.simulation.workpieces import Workpiece, list_workpieces, load_workpiece, random_workpiece

__all__ = ["simulate_scene", "simulate_empty_scan", "simulate_dataset", "list_bins", "list_workpieces",
           "load_bin", "load_workpiece", "random_workpiece", "Bin", "Workpiece", "NoiseModel", "NOISE_MODELS"]


def simulate_dataset(*args, **kwargs):
    """See binseg.simulation.dataset.simulate_dataset."""
    from binseg.simulation.dataset import simulate_dataset as _simulate_dataset

    return _simulate_dataset(*args, **kwargs)
