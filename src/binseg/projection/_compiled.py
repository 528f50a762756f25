"""The numba kernels behind projection/_kernels.py. Imported only through _kernels.get(), so that numba is
imported on first use and not with binseg; module-level functions, so that numba can cache them on disk.

Each kernel repeats the numpy path's operations in the same order and precision (see _kernels.py).

The points come in as the flat (3 N,) view of a C-ordered (N, 3) array: indexing it as flat[3 i + k] lets
LLVM load x, y and z of several points at once and vectorize the arithmetic (indexing points[i, k] does
not), which makes the per-point arithmetic three times faster. What cannot be vectorized, a cell keeping its
highest point, runs as a second, scalar loop over each chunk of CHUNK points while they are in L1."""

import numpy as np

try:
    import numba
except ImportError:  # _kernels.get() does not import this module then; only a doctest collection would
    numba = None

#: Points per chunk: the chunk's cells (8 kB) and points (12-24 kB) stay in L1 between the two loops.
CHUNK = 1024


def _jit(function):
    if numba is None:
        return function
    options = dict(nopython=True, nogil=True, error_model="numpy")
    try:
        return numba.jit(cache=True, **options)(function)
    except RuntimeError:  # no writable cache folder anywhere: compile in every process instead
        return numba.jit(**options)(function)


@_jit
def _cells_of(flat, origin_x, origin_y, pixel_size, rows, cols, out):
    """Grid.cells_of of the (len(out), 3) points in flat, in float64; -1 also for a row that is not finite
    (x + y + z, as finite_rows). Branch-free, so that LLVM vectorizes it."""
    rows_f, cols_f = np.float64(rows), np.float64(cols)
    for i in range(out.shape[0]):
        x, y, z = flat[3 * i], flat[3 * i + 1], flat[3 * i + 2]
        col = np.floor((np.float64(x) - origin_x) / pixel_size + 0.5)
        row = np.floor((np.float64(y) - origin_y) / pixel_size + 0.5)
        inside = np.isfinite(x + y + z) & (row >= 0) & (row < rows_f) & (col >= 0) & (col < cols_f)
        # Only in-range values are converted to integers (converting NaN or 1e30 is undefined).
        out[i] = np.int64(row if inside else 0.0) * cols + np.int64(col if inside else -1.0)


@_jit
def _keep_highest(flat, point_cell, first_index, top, winner):
    """Each cell keeps its highest point, point by point in index order: a point at least as high as its
    cell's top takes the cell, so a tie goes to the larger index, and top is the winner's height (bit for
    bit: of 0.0 and -0.0, the winner's). Heights compared in float32."""
    for i in range(point_cell.shape[0]):
        cell = point_cell[i]
        if cell >= 0:
            height = np.float32(flat[3 * i + 2])
            if height >= top[cell]:
                top[cell] = height
                winner[cell] = first_index + i


@_jit
def project(flat, origin_x, origin_y, pixel_size, rows, cols, top, winner, point_cell, first_index):
    """cloud_to_depth in one pass over flat (the (3 N,) view of the (N, 3) points), a chunk at a time:
    the chunk's cells (vectorized), then its points' heights into their cells (scalar). first_index : the
    index of flat's first point in the whole cloud (a part of it projected on its own thread)."""
    num_points = point_cell.shape[0]
    for start in range(0, num_points, CHUNK):
        stop = min(start + CHUNK, num_points)
        # Slices, not index offsets: LLVM vectorizes a loop that starts at 0 (see the module docstring).
        _cells_of(flat[3 * start:3 * stop], origin_x, origin_y, pixel_size, rows, cols, point_cell[start:stop])
        _keep_highest(flat[3 * start:3 * stop], point_cell[start:stop], first_index + start, top, winner)


@_jit
def merge_parts(tops, winners, top, winner, start, stop):
    """Cells start..stop of the parts' maps (tops, winners: (P, num_cells), parts in index order) into top and
    winner, as one pass over the whole cloud would have left them: the highest point wins, and a tie goes to
    the later part, whose points have the larger indices."""
    for cell in range(start, stop):
        for part in range(tops.shape[0]):
            if winners[part, cell] >= 0 and tops[part, cell] >= top[cell]:
                top[cell] = tops[part, cell]
                winner[cell] = winners[part, cell]


@_jit
def finite_rows(flat, out):
    """types.finite_rows into out (x + y + z finite, in the points' dtype); returns the count."""
    count = 0
    for i in range(out.shape[0]):
        finite = np.isfinite(flat[3 * i] + flat[3 * i + 1] + flat[3 * i + 2])
        out[i] = finite
        count += finite
    return count


@_jit
def every_nth_true(mask, step, out):
    """np.flatnonzero(mask)[::step] into out; returns how many. mask : (N,) bool (bytes 0 / 1).

    Eight bools at a time: a word whose Trues are all skipped costs one multiply (its byte sum)."""
    num_words = mask.shape[0] // 8
    words = mask[:8 * num_words].view(np.uint64)
    taken = 0
    skip = 0  # Trues still to pass before the next one taken
    for word_index in range(num_words):
        count = np.int64((words[word_index] * np.uint64(0x0101010101010101)) >> np.uint64(56))
        if skip >= count:
            skip -= count
            continue
        for i in range(8 * word_index, 8 * word_index + 8):
            if mask[i]:
                if skip == 0:
                    out[taken] = i
                    taken += 1
                    skip = step
                skip -= 1
    for i in range(8 * num_words, mask.shape[0]):
        if mask[i]:
            if skip == 0:
                out[taken] = i
                taken += 1
                skip = step
            skip -= 1
    return taken


@_jit
def _store_run(counts, bounds, cell, count, x_low, x_high, y_low, y_high):
    if counts[cell] == 0:
        bounds[cell, 0], bounds[cell, 1], bounds[cell, 2], bounds[cell, 3] = x_low, x_high, y_low, y_high
    else:
        bounds[cell, 0] = min(bounds[cell, 0], x_low)
        bounds[cell, 1] = max(bounds[cell, 1], x_high)
        bounds[cell, 2] = min(bounds[cell, 2], y_low)
        bounds[cell, 3] = max(bounds[cell, 3], y_high)
    counts[cell] += count


@_jit
def _coarse_cells(flat, x0, y0, scale, cells_f, zero, minus_one, num_cells, out):
    """robust_extent's coarse cell of the (len(out), 3) points in flat, in their own dtype (x0, y0, scale,
    cells_f = num_cells, zero and minus_one have it too: no conversion to float64); -1 for rows that are not
    finite or outside. Branch-free, so that LLVM vectorizes it; int32 cells, twice the lanes of int64."""
    for i in range(out.shape[0]):
        x, y = flat[3 * i], flat[3 * i + 1]
        col = np.floor((x - x0) * scale)
        row = np.floor((y - y0) * scale)
        inside = (np.isfinite(x + y + flat[3 * i + 2]) & (col >= zero) & (col < cells_f) & (row >= zero)
                  & (row < cells_f))
        out[i] = (np.int32(row if inside else zero) * np.int32(num_cells)
                  + np.int32(col if inside else minus_one))


@_jit
def coarse_bounds(flat, x0, y0, scale, cells_f, zero, minus_one, num_cells, counts, bounds):
    """robust_extent's coarse occupancy (counts) of the finite rows of flat, and per coarse cell the bounding
    box of its points (bounds: x min, x max, y min, y max), so that the extent of the scene groups needs no
    second pass. x0, y0, scale, cells_f (= num_cells), zero and minus_one are in the points' dtype.

    A scan's consecutive points mostly share a coarse cell: the current cell's figures stay in registers
    until the cell changes."""
    num_points = flat.shape[0] // 3
    chunk = np.empty(CHUNK, np.int32)
    run_cell = -1
    run_count = 0
    x_low = x_high = y_low = y_high = x0
    for start in range(0, num_points, CHUNK):
        stop = min(start + CHUNK, num_points)
        _coarse_cells(flat[3 * start:3 * stop], x0, y0, scale, cells_f, zero, minus_one, num_cells,
                      chunk[:stop - start])
        for i in range(start, stop):
            cell = chunk[i - start]
            if cell < 0:
                continue
            x, y = flat[3 * i], flat[3 * i + 1]
            if cell == run_cell:
                run_count += 1
                x_low, x_high = min(x_low, x), max(x_high, x)
                y_low, y_high = min(y_low, y), max(y_high, y)
                continue
            if run_cell >= 0:
                _store_run(counts, bounds, run_cell, run_count, x_low, x_high, y_low, y_high)
            run_cell, run_count = cell, 1
            x_low = x_high = x
            y_low = y_high = y
    if run_cell >= 0:
        _store_run(counts, bounds, run_cell, run_count, x_low, x_high, y_low, y_high)


@_jit
def cells_to_labels(table, point_cell, out):
    """ortho.cells_to_labels into out. table : (num_cells + 1,) uint8, the cells' labels and last the label
    of points without a cell. Returns the largest cell (the caller raises IndexError, as numpy indexing
    would, when it has no label).

    Branch-free: as unsigned numbers, the negative cells (no cell) are the largest, so min(cell, num_cells)
    picks the last entry for them."""
    num_cells = np.uint64(table.shape[0] - 1)
    largest = -1
    for i in range(point_cell.shape[0]):
        cell = point_cell[i]
        largest = max(largest, cell)
        out[i] = table[min(np.uint64(cell), num_cells)]
    return largest
