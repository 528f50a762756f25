"""binseg: workpiece vs background segmentation of bin-picking point clouds.

Pipeline (one module per stage): projection -> filling -> framing -> network -> back to points.
"""

from binseg.types import BACKGROUND, IGNORE, WORKPIECE, DepthMap, Framing, Grid, PointCloud

__version__ = "0.1.0"
__all__ = ["PointCloud", "Grid", "DepthMap", "Framing", "BACKGROUND", "WORKPIECE", "IGNORE", "__version__"]
