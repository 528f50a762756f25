"""Compiled kernels of stage 1 and its inverse (numba), for clouds of millions of points.

numpy needs about ten passes over the points to project them (float64 casts of the x and y columns, floor,
range checks, flat index, np.maximum.at for the heights and again for the tie-break), and np.maximum.at
alone costs about 15 ns a point. The kernels read the points once for the grid's robust extent and once
for the projection (benchmarks/scale.py: the project stage 6-13x faster than numpy at 1-5 M points on the
2-core development machine, in CPU time). Their arithmetic is vectorized (see _compiled.py); what is left
is the scalar step of a cell keeping its highest point, and memory traffic.

Every kernel does what the numpy path in ortho.py / grid.py / types.py does, operation by operation, in the
same precision (the cell of a point in float64 as Grid.cells_of, heights compared in float32, the coarse
occupancy cells of robust_extent in the points' own dtype, a row finite when x + y + z is, as
types.finite_rows), so both paths give identical results; tests/test_projection_fast.py checks them
against each other and against an independent lexsort reference.

numba is optional: without it (or with BINSEG_NUMBA=0 in the environment when binseg first projects) get()
returns None and the numpy path runs. It is imported on first use, not with binseg, so that commands that
never project pay nothing for it. Kernels are compiled once (about 3 s) and cached on disk (cache=True, in
the package's __pycache__, or numba's user-wide cache folder where that is read-only); loading them from
the cache takes about 0.6 s a process, which warm_up() (called by Segmenter) spends before the first scan.
"""

from __future__ import annotations

import os
import threading

import numpy as np

_LOCK = threading.Lock()
_STATE: dict = {}


def _build():
    import numba  # noqa: F401  (ImportError: no numba, the numpy path)

    from binseg.projection import _compiled

    return {name: getattr(_compiled, name)
            for name in ("project", "merge_parts", "finite_rows", "every_nth_true", "coarse_bounds",
                         "cells_to_labels")}


def get() -> dict | None:
    """The compiled kernels by name, or None where numba is not installed or BINSEG_NUMBA=0."""
    if "kernels" not in _STATE:
        with _LOCK:
            if "kernels" not in _STATE:
                kernels = None
                if os.environ.get("BINSEG_NUMBA", "1") != "0":
                    try:
                        kernels = _build()
                    except ImportError:
                        kernels = None
                _STATE["kernels"] = kernels
    return _STATE["kernels"]


#: A cloud is split over threads only from this many points a thread (below, starting threads costs more than
#: it saves), and only when it has several points a cell (each thread keeps a map of the whole grid).
MIN_POINTS_PER_THREAD = 1_500_000
MIN_POINTS_PER_CELL = 4


def num_parts(num_points: int, num_cells: int = 0) -> int:
    """How many threads the kernels split num_points over: one per core (at most 4), fewer for small clouds,
    1 with BINSEG_THREADS=1."""
    # The CPUs this process may run on, as binseg.segment.available_cores (not imported: projection sits
    # below segment).
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    limit = int(os.environ.get("BINSEG_THREADS") or 0) or min(4, cores)
    parts = min(limit, num_points // MIN_POINTS_PER_THREAD)
    if num_cells and MIN_POINTS_PER_CELL:
        parts = min(parts, num_points // (MIN_POINTS_PER_CELL * num_cells))
    return max(1, parts)


def run_parts(function, bounds) -> list:
    """function(part, start, stop) for each consecutive pair of bounds, on threads (the kernels release the
    GIL); the results in part order."""
    pairs = list(zip(bounds[:-1], bounds[1:]))
    if len(pairs) == 1:
        return [function(0, int(pairs[0][0]), int(pairs[0][1]))]
    from concurrent.futures import ThreadPoolExecutor

    with _LOCK:
        if _STATE.get("pool_size", 0) < len(pairs):
            if "pool" in _STATE:
                _STATE["pool"].shutdown(wait=False)
            _STATE["pool"] = ThreadPoolExecutor(max_workers=len(pairs), thread_name_prefix="binseg-projection")
            _STATE["pool_size"] = len(pairs)
        pool = _STATE["pool"]
    futures = [pool.submit(function, part, int(a), int(b)) for part, (a, b) in enumerate(pairs)]
    return [future.result() for future in futures]


def part_bounds(num_items: int, parts: int) -> np.ndarray:
    """parts + 1 increasing bounds from 0 to num_items, splitting it as evenly as whole chunks allow."""
    return np.linspace(0, num_items, parts + 1).astype(np.int64)


def warm_up() -> bool:
    """Compile (or load from the disk cache) the kernels for float32 clouds now, so that the first scan
    does not pay for it; True when the compiled kernels are in use."""
    kernels = get()
    if kernels is None:
        return False
    from binseg.projection.grid import robust_extent
    from binseg.projection.ortho import cloud_to_depth, cells_to_labels
    from binseg.types import Grid

    points = np.array([[0.0, 0.0, 0.0], [0.01, 0.01, 0.01], [np.nan, 0.0, 0.0]], np.float32)
    depth_map = cloud_to_depth(points, Grid(origin_xy=(0.0, 0.0), pixel_size=0.01, shape=(2, 2)))
    cells_to_labels(np.zeros(4, np.uint8), depth_map.point_cell)
    robust_extent(points)  # finite_rows, every_nth_true and coarse_bounds
    return True
