"""Bin localization: find the bin (interior outline, floor plane, roi) or the flat work surface in a scan,
and the measured Cell of a work cell. (N, 3) points in metres, z up, in; frozen dataclasses out."""

from binseg.localization.bin import BinDetection, detect_bin, interior_mask, locate_bin
from binseg.localization.cell import Cell, read_cell, write_cell
from binseg.localization.extent import robust_extent
from binseg.localization.overlay import detection_picture, draw_detection

__all__ = ["BinDetection", "Cell", "detect_bin", "detection_picture", "draw_detection", "interior_mask", "locate_bin",
           "read_cell", "robust_extent", "write_cell"]
