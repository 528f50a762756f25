"""The defaults of auto-labelling, in one place (chosen by benchmarks/autolabel.py; see docs/LABELLING.md)."""

from __future__ import annotations

from dataclasses import asdict, dataclass

from binseg._checks import InputError


@dataclass(frozen=True)
class AutolabelConfig:
    """Settings of `binseg autolabel`.

    cell_size : s_gc, edge of the XY grid cells of equation 2, metres.
    d_max : largest 3-D distance from a filled point to an empty-bin point of its cell for it to be
        background, metres.
    check_neighbours : also look for empty-bin points in the 8 neighbouring cells.
    smoothing : cell size of the per-cell median of heights applied to the merged empty-bin scans before
        equation 2, metres; 0 = the paper's rule on raw points.
    isolated_radius, min_neighbours : a workpiece point with fewer than min_neighbours workpiece points
        within isolated_radius (metres) becomes background (flying pixels); min_neighbours 0 = off.
    closing_kernel : side of the square of the morphological closing of the labelled depth map, cells
        (odd; 1 = no closing). opening_kernel : the same for the opening that follows (not in the paper).
    bin_id : name of the bin position the empty scans show (folder under empty_bins/).
    """

    cell_size: float = 0.003
    d_max: float = 0.0025
    check_neighbours: bool = True
    smoothing: float = 0.003
    isolated_radius: float = 0.005
    min_neighbours: int = 3
    closing_kernel: int = 3
    opening_kernel: int = 3
    bin_id: str = "bin0"

    def __post_init__(self) -> None:
        import re

        if not re.fullmatch(r"[A-Za-z0-9_.-]{1,64}", self.bin_id) or self.bin_id in (".", ".."):
            raise InputError(f"bin id must be 1-64 letters, digits, '_', '-' or '.', got {self.bin_id!r}")

    def to_json(self) -> dict:
        return asdict(self)
