"""Automatic labels from empty-bin scans (the paper's Sections III-B and III-C).

difference.py: equation 2 on points; closing.py: labelled depth map and morphological closing;
dataset.py: a labelled dataset in the project layout; command.py: `binseg autolabel`.
"""

from binseg.autolabel.difference import (EmptyReference, build_reference, check_alignment, label_by_difference,
                                         merge_clouds, remove_isolated, smooth_heights, unreferenced_fraction,
                                         xy_overlap)

__all__ = ["EmptyReference", "build_reference", "check_alignment", "label_by_difference", "merge_clouds", "remove_isolated", "smooth_heights",
           "unreferenced_fraction", "xy_overlap"]
