"""The numba kernels behind bin detection (binseg.localization.bin). Imported only through plane.compiled_kernels(),
so that numba is imported on first use and not with binseg; module-level functions, so that numba caches
them on disk (as binseg.projection._compiled).

Each kernel does what the numpy code it replaces in bin.py does, in the same order and precision, so both
give identical results (tests/test_localization_fast.py checks them against each other): cells in float64 as
Grid.cells_of, sums in point order as np.bincount, heights compared and taken, never recomputed. numpy
spent most of detection's time in passes over the points (a mask per comparison, a copy per selection);
each kernel is one pass."""

import numpy as np

from binseg.projection._compiled import _jit


@_jit
def subsample(flat, step, out):
    """bin._subsample into out: every step-th row of flat (the (3 N,) view of (N, 3) points) whose
    x + y + z is finite (types.finite_rows, in the points' dtype), as float64. Returns how many."""
    count = 0
    for i in range(0, flat.shape[0] // 3, step):
        x, y, z = flat[3 * i], flat[3 * i + 1], flat[3 * i + 2]
        if np.isfinite(x + y + z):
            out[count, 0], out[count, 1], out[count, 2] = np.float64(x), np.float64(y), np.float64(z)
            count += 1
    return count


@_jit
def _in_box(x, y, x_low, y_low, x_high, y_high):
    return x >= x_low and x <= x_high and y >= y_low and y <= y_high


@_jit
def count_inside(xy, x_low, y_low, x_high, y_high):
    """How many of the (N, >=2) points lie inside the box, bounds included (extent._histogram)."""
    count = 0
    for i in range(xy.shape[0]):
        count += _in_box(xy[i, 0], xy[i, 1], x_low, y_low, x_high, y_high)
    return count


@_jit
def histogram_inside(xy, x_low, y_low, x_high, y_high, x_size, y_size, num_cells, counts):
    """extent._histogram's bincount of the points inside the box: cell (x - low) / size truncated (as
    astype(int64)) and clipped to the histogram, flat index x cell * num_cells + y cell."""
    for i in range(xy.shape[0]):
        x, y = xy[i, 0], xy[i, 1]
        if _in_box(x, y, x_low, y_low, x_high, y_high):
            col = min(max(np.int64((x - x_low) / x_size), 0), num_cells - 1)
            row = min(max(np.int64((y - y_low) / y_size), 0), num_cells - 1)
            counts[col * num_cells + row] += 1


@_jit
def _cell_of(x, y, origin_x, origin_y, pixel_size, rows, cols):
    """Grid.cells_of of one point (float64): row * cols + col, or -1 outside the grid or not finite."""
    col = np.floor((x - origin_x) / pixel_size + 0.5)
    row = np.floor((y - origin_y) / pixel_size + 0.5)
    if row >= 0 and row < rows and col >= 0 and col < cols:
        return np.int64(row) * cols + np.int64(col)
    return -1


@_jit
def occupied_cells(points, origin_x, origin_y, pixel_size, rows, cols):
    """How many cells of the grid hold at least one of the (N, >=2) float64 points (np.count_nonzero of
    np.bincount over Grid.cells_of)."""
    seen = np.zeros(rows * cols, np.bool_)
    count = 0
    for i in range(points.shape[0]):
        cell = _cell_of(points[i, 0], points[i, 1], origin_x, origin_y, pixel_size, rows, cols)
        if cell >= 0 and not seen[cell]:
            seen[cell] = True
            count += 1
    return count


@_jit
def bin_points(points, origin_x, origin_y, pixel_size, rows, cols, point_cell, count, total, top):
    """bin._height_image's binning of the (N, 3) float64 points, into point_cell (N,) (Grid.cells_of),
    count, total (z summed in point order, as np.bincount) and top (np.maximum.at; start it at -inf)."""
    for i in range(points.shape[0]):
        cell = _cell_of(points[i, 0], points[i, 1], origin_x, origin_y, pixel_size, rows, cols)
        point_cell[i] = cell
        if cell >= 0:
            z = points[i, 2]
            count[cell] += 1
            total[cell] += z
            if z > top[cell]:
                top[cell] = z


@_jit
def near_points(flat, stride, x_low, y_low, x_high, y_high, max_points):
    """bin._near_points: of every stride-th row of flat (the (3 N,) view of (N, 3) points), those inside the
    box (compared in float64) with a finite z; of them every k-th, k = max(1, their count // max_points),
    as (M, 3) float64. One pass over the points; the second over the indices of those inside."""
    num = (flat.shape[0] // 3 + stride - 1) // stride
    index = np.empty(num, np.int64)
    hits = 0
    for j in range(num):
        i = 3 * j * stride
        x, y = np.float64(flat[i]), np.float64(flat[i + 1])
        near = (x >= x_low) & (x <= x_high) & (y >= y_low) & (y <= y_high) & np.isfinite(flat[i + 2])
        index[hits] = i  # branch-free: written always, kept when near
        hits += near
    every = max(1, hits // max_points)
    out = np.empty(((hits + every - 1) // every, 3), np.float64)
    for k in range(out.shape[0]):
        i = index[k * every]
        out[k, 0], out[k, 1], out[k, 2] = flat[i], flat[i + 1], flat[i + 2]
    return out


@_jit
def _lowered(marker, height, r, c, dr, dc):
    """Whether the cell (r + dr, c + dc), on the image, would take a lower level from (r, c); the level."""
    rows, cols = marker.shape
    nr, nc = r + dr, c + dc
    if nr < 0 or nr >= rows or nc < 0 or nc >= cols:
        return False, np.float32(0.0)
    level = max(marker[r, c], height[nr, nc])
    return level < marker[nr, nc], level


@_jit
def spill_heights(height, marker):
    """bin._spill_heights' reconstruction by erosion, to its fixed point: marker (rows, cols) float32 comes
    in as the numpy code starts it (the edge cells at their height, -inf at the ways out, +inf elsewhere)
    and leaves as the lowest level at which a 4-connected path leads from each cell to a way out. Every
    level is one of the heights (min and max, no arithmetic), and the fixed point is unique, so the result
    is the erosion's exactly. Vincent's hybrid algorithm (1993): a raster scan down and one back up carry
    levels along most paths; a queue then carries them round the remaining bends."""
    rows, cols = height.shape
    for r in range(rows):
        for c in range(cols):
            level = marker[r, c]
            if r > 0:
                level = min(level, marker[r - 1, c])
            if c > 0:
                level = min(level, marker[r, c - 1])
            marker[r, c] = max(level, height[r, c])
    # A circular queue; a cell is on it at most once at a time.
    size = rows * cols
    queue = np.empty(size, np.int64)
    queued = np.zeros(size, np.bool_)
    tail = 0
    for r in range(rows - 1, -1, -1):
        for c in range(cols - 1, -1, -1):
            level = marker[r, c]
            if r < rows - 1:
                level = min(level, marker[r + 1, c])
            if c < cols - 1:
                level = min(level, marker[r, c + 1])
            marker[r, c] = max(level, height[r, c])
            # A cell already passed on this scan that this one could still lower: carry on from here.
            down, _ = _lowered(marker, height, r, c, 1, 0)
            right, _ = _lowered(marker, height, r, c, 0, 1)
            if down or right:
                queue[tail] = r * cols + c
                queued[r * cols + c] = True
                tail += 1
    head, length = 0, tail
    tail %= size
    while length > 0:
        cell = queue[head]
        head = (head + 1) % size
        length -= 1
        queued[cell] = False
        r, c = cell // cols, cell % cols
        for k in range(4):
            dr = (k == 1) - (k == 0)
            dc = (k == 3) - (k == 2)
            lower, level = _lowered(marker, height, r, c, dr, dc)
            if lower:
                neighbour = (r + dr) * cols + c + dc
                marker[r + dr, c + dc] = level
                if not queued[neighbour]:
                    queued[neighbour] = True
                    queue[tail] = neighbour
                    tail = (tail + 1) % size
                    length += 1


@_jit
def inlier_counts(heights, offsets, threshold, counts):
    """plane._inlier_counts into counts (H,): per column h of the (P, H) float64 heights, how many rows have
    abs(heights[p, h] + offsets[h]) < threshold (the same float64 sum, so the same counts)."""
    for p in range(heights.shape[0]):
        for h in range(heights.shape[1]):
            counts[h] += abs(heights[p, h] + offsets[h]) < threshold
