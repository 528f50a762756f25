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
def ray_cells(origins, directions, t, origin_x, origin_y, pixel_size, rows, cols, cell):
    """bin._ray_cells into cell (K, T): the cell of origins[k] + t[j] * directions[k] ((K, 2), (T,) float64),
    the product and the sum in float64 as numpy forms them (no fused multiply-add), -1 off the grid."""
    for k in range(origins.shape[0]):
        for j in range(t.shape[0]):
            x = origins[k, 0] + t[j] * directions[k, 0]
            y = origins[k, 1] + t[j] * directions[k, 1]
            cell[k, j] = _cell_of(x, y, origin_x, origin_y, pixel_size, rows, cols)


@_jit
def above_plane(x, y, height, a, b, c, d, out):
    """bin._above into out (rows, cols): ((x a + y b) + height c) + d per cell, in float64 and in numpy's
    order (no fused multiply-add). x (cols,), y (rows,) cell centres; height (rows, cols) float64."""
    for r in range(height.shape[0]):
        for col in range(height.shape[1]):
            out[r, col] = ((x[col] * a + y[r] * b) + height[r, col] * c) + d


@_jit
def neighbour_differences(mean, out):
    """bin._cell_noise's finite differences of horizontally adjacent cells, row by row, into out; returns
    how many."""
    count = 0
    for r in range(mean.shape[0]):
        for c in range(mean.shape[1] - 1):
            difference = mean[r, c + 1] - mean[r, c]
            if np.isfinite(difference):
                out[count] = difference
                count += 1
    return count


@_jit
def height_image(points, origin_x, origin_y, pixel_size, jump, point_cell, top, mean):
    """bin._height_image of the (N, 3) float64 points on the grid of top and mean ((rows, cols) float64,
    filled here): point_cell (N,) as Grid.cells_of; mean z per cell (summed in point order, as
    np.bincount), highest z; NaN for cells without points and for spikes (bin._drop_spikes: more than
    jump above the float32 highest of their 8 neighbours, jump added in float32 as numpy adds a Python
    float to float32, or no measured neighbour)."""
    rows, cols = top.shape
    count = np.zeros(rows * cols, np.int64)
    total = np.zeros(rows * cols, np.float64)
    high = np.full(rows * cols, -np.inf)
    for i in range(points.shape[0]):
        cell = _cell_of(points[i, 0], points[i, 1], origin_x, origin_y, pixel_size, rows, cols)
        point_cell[i] = cell
        if cell >= 0:
            z = points[i, 2]
            count[cell] += 1
            total[cell] += z
            if z > high[cell]:
                high[cell] = z
    # The float32 highest z of each cell in a frame of -inf (no point there), for the 8-neighbour maxima.
    framed = np.full((rows + 2, cols + 2), -np.inf, np.float32)
    for r in range(rows):
        for c in range(cols):
            if count[r * cols + c] > 0:
                framed[r + 1, c + 1] = np.float32(high[r * cols + c])
    jump32 = np.float32(jump)
    for r in range(rows):
        for c in range(cols):
            cell = r * cols + c
            top[r, c] = mean[r, c] = np.nan
            if count[cell] == 0:
                continue
            neighbours = max(max(max(framed[r, c], framed[r, c + 1]), max(framed[r, c + 2], framed[r + 1, c])),
                             max(max(framed[r + 1, c + 2], framed[r + 2, c]), max(framed[r + 2, c + 1], framed[r + 2, c + 2])))
            if high[cell] <= np.float64(neighbours + jump32):
                top[r, c] = high[cell]
                mean[r, c] = total[cell] / np.float64(count[cell])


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


@_jit
def _gather_ring(flat, cell, offsets, around):
    """The 8 neighbours of cell into around, 0 for those without data; returns how many have data."""
    number = 0
    for j in range(8):
        value = flat[cell + offsets[j]]
        finite = np.isfinite(value)
        around[j] = value if finite else np.float32(0.0)
        number += finite
    return number


@_jit
def fill_holes_in_surfaces(padded, steps):
    """bin._fill_holes_in_surfaces in place: padded (rows + 2, cols + 2) float32 is the height image in a
    NaN frame. Each of `steps` passes, the cells without data (inside the frame) that have at least 5 of
    their 8 neighbours measured take their mean, all from the heights before the pass. In the first pass
    (every cell) the sum and the division are float32 as cv2.filter2D and numpy do them (the sum in the
    ring's row-major order); in the later ones (only the cells next to those just filled) as the numpy
    code's: float32 summed pairwise as numpy sums 8, ((a0 + a1) + (a2 + a3)) + ((a4 + a5) + (a6 + a7)),
    divided in float64."""
    rows, width = padded.shape
    flat = padded.ravel()
    offsets = np.array([-width - 1, -width, -width + 1, -1, 1, width - 1, width, width + 1])
    marked = np.zeros(flat.shape[0], np.bool_)
    candidates = np.empty(flat.shape[0], np.int64)
    values = np.empty(flat.shape[0], np.float32)
    around = np.empty(8, np.float32)
    if steps < 1:
        return
    taken = 0
    for r in range(1, rows - 1):
        for c in range(1, width - 1):
            cell = r * width + c
            if np.isfinite(flat[cell]):
                continue
            number = _gather_ring(flat, cell, offsets, around)
            if number >= 5:
                total = np.float32(0.0)
                for j in range(8):
                    total += around[j]
                candidates[taken] = cell
                values[taken] = total / np.float32(number)
                taken += 1
    for k in range(taken):
        flat[candidates[k]] = values[k]
    filled = candidates[:taken].copy()
    for _ in range(steps - 1):
        if filled.shape[0] == 0:
            return
        # The cells without data inside the frame next to a cell just filled, each once.
        num = 0
        for cell in filled:
            for offset in offsets:
                neighbour = cell + offset
                r, c = neighbour // width, neighbour % width
                if 0 < r < rows - 1 and 0 < c < width - 1 and not marked[neighbour] and not np.isfinite(flat[neighbour]):
                    marked[neighbour] = True
                    candidates[num] = neighbour
                    num += 1
        taken = 0
        for k in range(num):
            cell = candidates[k]
            marked[cell] = False
            number = _gather_ring(flat, cell, offsets, around)
            if number >= 5:
                total = (((around[0] + around[1]) + (around[2] + around[3]))
                         + ((around[4] + around[5]) + (around[6] + around[7])))
                candidates[taken] = cell
                values[taken] = np.float32(np.float64(total) / np.float64(number))
                taken += 1
        for k in range(taken):
            flat[candidates[k]] = values[k]
        filled = candidates[:taken].copy()


@_jit
def grow_missing(height, exits, steps):
    """bin._fill_missing's growing, in place: `steps` times, each cell of the (rows, cols) float32 height
    without data and not an exit takes the highest measured height among its 8 neighbours, all from the
    heights before the step (cv2.dilate of the measured cells with a replicated border)."""
    rows, cols = height.shape
    missing = np.empty(rows * cols, np.int64)
    num = 0
    for r in range(rows):
        for c in range(cols):
            if not np.isfinite(height[r, c]) and not exits[r, c]:
                missing[num] = r * cols + c
                num += 1
    values = np.empty(rows * cols, np.float32)
    for _ in range(steps):
        if num == 0:
            return
        for k in range(num):
            r, c = missing[k] // cols, missing[k] % cols
            grown = np.float32(-np.inf)
            for nr in range(max(r - 1, 0), min(r + 2, rows)):
                for nc in range(max(c - 1, 0), min(c + 2, cols)):
                    if np.isfinite(height[nr, nc]):
                        grown = max(grown, height[nr, nc])
            values[k] = grown
        kept = 0
        for k in range(num):
            if values[k] > -np.inf:
                height[missing[k] // cols, missing[k] % cols] = values[k]
            else:
                missing[kept] = missing[k]
                kept += 1
        num = kept


@_jit
def pooled_spill_heights(top, exits, out):
    """bin._pooled_spill_heights into out (rows, cols) float32: top (rows, cols) float32 max-pooled 2 x 2
    over its measured cells that are no exits (-inf for a block without any: a way out), its spill heights
    (spill_heights, the marker started as bin._spill_heights starts it), back at full size."""
    rows, cols = top.shape
    pooled_rows, pooled_cols = (rows + 1) // 2, (cols + 1) // 2
    height = np.full((pooled_rows, pooled_cols), -np.inf, np.float32)
    for r in range(rows):
        for c in range(cols):
            if not exits[r, c] and np.isfinite(top[r, c]):
                height[r // 2, c // 2] = max(height[r // 2, c // 2], top[r, c])
    marker = np.full((pooled_rows, pooled_cols), np.inf, np.float32)
    for r in range(pooled_rows):
        for c in range(pooled_cols):
            if height[r, c] == -np.inf:
                marker[r, c] = -np.inf
            elif r == 0 or r == pooled_rows - 1 or c == 0 or c == pooled_cols - 1:
                marker[r, c] = height[r, c]
    spill_heights(height, marker)
    for r in range(rows):
        for c in range(cols):
            out[r, c] = marker[r // 2, c // 2]


@_jit
def wall_runs(values, exterior, level, wall_start, wall_end, highest):
    """bin._wall_runs into wall_start, wall_end and highest (K,), one ray at a time."""
    num_rays, count = values.shape
    for k in range(num_rays):
        start = count
        for j in range(count):
            if values[k, j] >= level:   # False for NaN
                start = j
                break
        end = count
        for j in range(start + 1, count):
            if exterior[k, j]:
                end = j
                break
        top = -np.inf
        for j in range(start, end):
            if np.isfinite(values[k, j]):
                top = max(top, values[k, j])
        wall_start[k], wall_end[k], highest[k] = start, end, top


@_jit
def run_values_within(values, wall_start, wall_end, low, high, out):
    """bin._run_values_within into out; returns how many."""
    num = 0
    for k in range(values.shape[0]):
        for j in range(wall_start[k], min(wall_end[k], values.shape[1])):
            value = values[k, j]
            if np.isfinite(value) and value >= low and value <= high:
                out[num] = value
                num += 1
    return num


@_jit
def rim_runs(values, wall_start, wall_end, low, high, last_high, at_rim, inner, outer):
    """bin._rim_runs into last_high, inner, outer (K,) and at_rim (K, T), zeros on entry."""
    num_rays, count = values.shape
    for k in range(num_rays):
        end = min(wall_end[k], count)
        last = -1
        for j in range(wall_start[k], end):
            if values[k, j] > high:   # False for NaN
                last = j
        first, final = count, -1
        for j in range(max(wall_start[k], last + 1), end):
            value = values[k, j]
            if value >= low and value <= high:
                at_rim[k, j] = True
                first = min(first, j)
                final = j
        last_high[k], inner[k], outer[k] = last, first, final
