"""Points-in-boxes kernels (numba).

A point is inside a box when every local coordinate satisfies ``|local| <= half size + margin``
(inclusive). Boxes with NaN/inf values, or whose enlarged size is negative, contain nothing.

Speed: points are binned once into a coarse BEV grid spanning the union of the boxes' axis-aligned
bounding boxes, so each box only tests the points in the grid cells its AABB covers; the cost is
``O(N + points near boxes)`` instead of ``O(N * M)``.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["points_in_boxes", "points_in_boxes_mask", "count_points_in_boxes"]

# Grid resolution: cells per side of the boxes' union extent (bounded memory, coarse enough to bin fast).
_GRID_CELLS = 256
# AABB padding so rounding in the AABB can never drop a point lying exactly on a rotated boundary.
_AABB_PAD = 1e-6


@njit(cache=True)
def _box_params(boxes, margin):
    """boxes (M, 7) -> params (M, 8) [cx, cy, cz, hx, hy, hz, cos, sin], aabb (M, 4)
    [xmin, xmax, ymin, ymax], valid (M,) bool."""
    m = boxes.shape[0]
    params = np.zeros((m, 8))
    aabb = np.zeros((m, 4))
    valid = np.zeros(m, np.bool_)
    for j in range(m):
        ok = True
        for k in range(7):
            if not np.isfinite(boxes[j, k]):
                ok = False
        if not ok:
            continue
        hx = 0.5 * boxes[j, 3] + margin
        hy = 0.5 * boxes[j, 4] + margin
        hz = 0.5 * boxes[j, 5] + margin
        if hx < 0.0 or hy < 0.0 or hz < 0.0:
            continue
        c = np.cos(boxes[j, 6])
        s = np.sin(boxes[j, 6])
        params[j, 0] = boxes[j, 0]
        params[j, 1] = boxes[j, 1]
        params[j, 2] = boxes[j, 2]
        params[j, 3] = hx
        params[j, 4] = hy
        params[j, 5] = hz
        params[j, 6] = c
        params[j, 7] = s
        ex = abs(c) * hx + abs(s) * hy + _AABB_PAD
        ey = abs(s) * hx + abs(c) * hy + _AABB_PAD
        aabb[j, 0] = boxes[j, 0] - ex
        aabb[j, 1] = boxes[j, 0] + ex
        aabb[j, 2] = boxes[j, 1] - ey
        aabb[j, 3] = boxes[j, 1] + ey
        valid[j] = True
    return params, aabb, valid


# Inlined: it runs once per candidate (point, box) pair, where call overhead would dominate.
@njit(cache=True, inline="always")
def _inside(points, i, params, j):
    dx = points[i, 0] - params[j, 0]
    dy = points[i, 1] - params[j, 1]
    lx = dx * params[j, 6] + dy * params[j, 7]
    ly = -dx * params[j, 7] + dy * params[j, 6]
    lz = points[i, 2] - params[j, 2]
    return abs(lx) <= params[j, 3] and abs(ly) <= params[j, 4] and abs(lz) <= params[j, 5]


@njit(cache=True)
def _build_grid(points, aabb, valid):
    """Bin points into a BEV grid over the union of valid box AABBs (counting sort).

    Returns (grid (4,) [x0, y0, cell, nx as float], ny, cell_start (nx*ny+1,), order (K,)):
    points of cell c are ``order[cell_start[c]:cell_start[c + 1]]``; points outside the grid are dropped.
    """
    x0 = np.inf
    x1 = -np.inf
    y0 = np.inf
    y1 = -np.inf
    for j in range(aabb.shape[0]):
        if valid[j]:
            x0 = min(x0, aabb[j, 0])
            x1 = max(x1, aabb[j, 1])
            y0 = min(y0, aabb[j, 2])
            y1 = max(y1, aabb[j, 3])
    extent = max(x1 - x0, y1 - y0)
    cell = max(extent / _GRID_CELLS, 1e-6)
    nx = int((x1 - x0) / cell) + 1
    ny = int((y1 - y0) / cell) + 1
    n = points.shape[0]
    cell_of = np.empty(n, np.int64)
    cell_start = np.zeros(nx * ny + 1, np.int64)
    for i in range(n):
        fx = (points[i, 0] - x0) / cell
        fy = (points[i, 1] - y0) / cell
        # Written so NaN coordinates fall outside.
        if fx >= 0.0 and fx < nx and fy >= 0.0 and fy < ny:
            c = int(fy) * nx + int(fx)
            cell_of[i] = c
            cell_start[c + 1] += 1
        else:
            cell_of[i] = -1
    for c in range(nx * ny):
        cell_start[c + 1] += cell_start[c]
    fill = cell_start[:-1].copy()
    order = np.empty(cell_start[nx * ny], np.int64)
    for i in range(n):
        c = cell_of[i]
        if c >= 0:
            order[fill[c]] = i
            fill[c] += 1
    grid = np.array([x0, y0, cell, float(nx)])
    return grid, ny, cell_start, order


@njit(cache=True)
def _cell_range(aabb, j, grid, ny):
    """Inclusive grid cell range (ix0, ix1, iy0, iy1) covered by box j's AABB."""
    x0, y0, cell, nx = grid[0], grid[1], grid[2], int(grid[3])
    ix0 = max(int((aabb[j, 0] - x0) / cell), 0)
    ix1 = min(int((aabb[j, 1] - x0) / cell), nx - 1)
    iy0 = max(int((aabb[j, 2] - y0) / cell), 0)
    iy1 = min(int((aabb[j, 3] - y0) / cell), ny - 1)
    return ix0, ix1, iy0, iy1


@njit(cache=True)
def _first_box_kernel(points, boxes, margin):
    n = points.shape[0]
    out = np.full(n, -1, np.int32)
    params, aabb, valid = _box_params(boxes, margin)
    if not valid.any():
        return out
    grid, ny, cell_start, order = _build_grid(points, aabb, valid)
    nx = int(grid[3])
    # Boxes in index order, never overwriting: each point keeps the lowest box index containing it.
    for j in range(boxes.shape[0]):
        if not valid[j]:
            continue
        ix0, ix1, iy0, iy1 = _cell_range(aabb, j, grid, ny)
        for iy in range(iy0, iy1 + 1):
            for ix in range(ix0, ix1 + 1):
                c = iy * nx + ix
                for k in range(cell_start[c], cell_start[c + 1]):
                    i = order[k]
                    if out[i] == -1 and _inside(points, i, params, j):
                        out[i] = j
    return out


@njit(cache=True)
def _mask_kernel(points, boxes, margin):
    n = points.shape[0]
    m = boxes.shape[0]
    out = np.zeros((n, m), np.bool_)
    params, aabb, valid = _box_params(boxes, margin)
    if not valid.any():
        return out
    grid, ny, cell_start, order = _build_grid(points, aabb, valid)
    nx = int(grid[3])
    for j in range(m):
        if not valid[j]:
            continue
        ix0, ix1, iy0, iy1 = _cell_range(aabb, j, grid, ny)
        for iy in range(iy0, iy1 + 1):
            for ix in range(ix0, ix1 + 1):
                c = iy * nx + ix
                for k in range(cell_start[c], cell_start[c + 1]):
                    i = order[k]
                    if _inside(points, i, params, j):
                        out[i, j] = True
    return out


@njit(cache=True)
def _count_kernel(points, boxes, margin):
    m = boxes.shape[0]
    out = np.zeros(m, np.int32)
    params, aabb, valid = _box_params(boxes, margin)
    if not valid.any():
        return out
    grid, ny, cell_start, order = _build_grid(points, aabb, valid)
    nx = int(grid[3])
    for j in range(m):
        if not valid[j]:
            continue
        ix0, ix1, iy0, iy1 = _cell_range(aabb, j, grid, ny)
        count = 0
        for iy in range(iy0, iy1 + 1):
            for ix in range(ix0, ix1 + 1):
                c = iy * nx + ix
                for k in range(cell_start[c], cell_start[c + 1]):
                    if _inside(points, order[k], params, j):
                        count += 1
        out[j] = count
    return out


def _prepare(points, boxes) -> tuple[np.ndarray, np.ndarray]:
    pts = np.asarray(points)
    if pts.ndim == 1 and pts.shape[0] == 0:
        pts = pts.reshape(0, 3)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"points must have shape (N, C>=3), got {pts.shape}")
    bx = np.asarray(boxes)
    if bx.ndim == 1 and bx.shape[0] == 0:
        bx = bx.reshape(0, 7)
    if bx.ndim != 2 or bx.shape[1] < 7:
        raise ValueError(f"boxes must have shape (M, 7), got {bx.shape}")
    pts = np.ascontiguousarray(pts[:, :3], dtype=np.float64)
    bx = np.ascontiguousarray(bx[:, :7], dtype=np.float64)
    return pts, bx


def _check_margin(margin) -> float:
    margin = float(margin)
    if not np.isfinite(margin):
        raise ValueError(f"margin must be finite, got {margin}")
    return margin


def points_in_boxes(points, boxes, margin: float = 0.0) -> np.ndarray:
    """Index of the first box containing each point: points ``(N, C>=3)``, boxes ``(M, 7)`` ->
    ``(N,) int32``, -1 where none. ``margin`` (m) enlarges every box on each side of all three axes."""
    pts, bx = _prepare(points, boxes)
    margin = _check_margin(margin)
    if pts.shape[0] == 0 or bx.shape[0] == 0:
        return np.full(pts.shape[0], -1, np.int32)
    return _first_box_kernel(pts, bx, margin)


def points_in_boxes_mask(points, boxes, margin: float = 0.0) -> np.ndarray:
    """Membership mask: points ``(N, C>=3)``, boxes ``(M, 7)`` -> ``(N, M) bool``."""
    pts, bx = _prepare(points, boxes)
    margin = _check_margin(margin)
    if pts.shape[0] == 0 or bx.shape[0] == 0:
        return np.zeros((pts.shape[0], bx.shape[0]), np.bool_)
    return _mask_kernel(pts, bx, margin)


def count_points_in_boxes(points, boxes, margin: float = 0.0) -> np.ndarray:
    """Points per box: points ``(N, C>=3)``, boxes ``(M, 7)`` -> ``(M,) int32``; a point inside two
    boxes counts for both."""
    pts, bx = _prepare(points, boxes)
    margin = _check_margin(margin)
    if pts.shape[0] == 0 or bx.shape[0] == 0:
        return np.zeros(bx.shape[0], np.int32)
    return _count_kernel(pts, bx, margin)
