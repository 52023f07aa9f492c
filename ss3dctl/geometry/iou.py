"""Rotated-box IoU kernels (numba, float64).

The BEV intersection of two rotated rectangles is computed exactly by Sutherland-Hodgman clipping
of one rectangle by the four edges of the other, then the shoelace area. Corners are taken relative
to the first box's centre so large coordinates lose no precision. Boxes with NaN/inf values or a
non-positive length/width (or height, for 3D) have IoU 0 with everything; touching boxes give 0 and
identical boxes give 1, never NaN.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["bev_iou", "iou3d", "bev_iou_pairs", "iou3d_pairs", "bev_overlap_any"]

# Clipping a k-gon by one half-plane yields at most 2k vertices even with rounding noise, so 4 clips
# of a rectangle stay within 4 * 2**4 = 64.
_CLIP_CAPACITY = 64
# Relative intersection size below which boxes count as merely touching (IoU 0).
_SLIVER = 1e-12


@njit(cache=True)
def _prepare_boxes(boxes):
    """boxes (N, 7) -> offsets (N, 4, 2) CCW corners relative to the centre, ext (N, 2) AABB
    half-extents, area (N,) BEV area, valid (N,) bool (finite, dx > 0, dy > 0)."""
    n = boxes.shape[0]
    offsets = np.zeros((n, 4, 2))
    ext = np.zeros((n, 2))
    area = np.zeros(n)
    valid = np.zeros(n, np.bool_)
    for i in range(n):
        ok = True
        for k in range(7):
            if not np.isfinite(boxes[i, k]):
                ok = False
        if not ok or not (boxes[i, 3] > 0.0 and boxes[i, 4] > 0.0):
            continue
        hx = 0.5 * boxes[i, 3]
        hy = 0.5 * boxes[i, 4]
        c = np.cos(boxes[i, 6])
        s = np.sin(boxes[i, 6])
        # Front-left, rear-left, rear-right, front-right: counter-clockwise.
        sx = (1.0, -1.0, -1.0, 1.0)
        sy = (1.0, 1.0, -1.0, -1.0)
        for k in range(4):
            lx = sx[k] * hx
            ly = sy[k] * hy
            offsets[i, k, 0] = lx * c - ly * s
            offsets[i, k, 1] = lx * s + ly * c
        ext[i, 0] = abs(c) * hx + abs(s) * hy
        ext[i, 1] = abs(s) * hx + abs(c) * hy
        area[i] = boxes[i, 3] * boxes[i, 4]
        valid[i] = True
    return offsets, ext, area, valid


# inline="always" on the per-pair helpers: real calls pay reference counting on every array
# argument, and these run once per box pair.
@njit(cache=True, inline="always")
def _inter_area(off_a, off_b, shift_x, shift_y, buf_a, buf_b):
    """Intersection area of rectangle A (corners ``off_a (4, 2)``) and rectangle B (corners
    ``off_b + shift``), both CCW. ``buf_a``/``buf_b`` are (_CLIP_CAPACITY, 2) scratch buffers."""
    for k in range(4):
        buf_a[k, 0] = off_a[k, 0]
        buf_a[k, 1] = off_a[k, 1]
    src = buf_a
    dst = buf_b
    n = 4
    for e in range(4):
        ax = off_b[e, 0] + shift_x
        ay = off_b[e, 1] + shift_y
        e_next = (e + 1) % 4
        ex = off_b[e_next, 0] + shift_x - ax
        ey = off_b[e_next, 1] + shift_y - ay
        # Keep the half-plane left of edge a -> a + e (the interior of a CCW polygon), boundary included.
        px = src[n - 1, 0]
        py = src[n - 1, 1]
        dp = ex * (py - ay) - ey * (px - ax)
        m = 0
        for k in range(n):
            cx = src[k, 0]
            cy = src[k, 1]
            dc = ex * (cy - ay) - ey * (cx - ax)
            if dc >= 0.0:
                if dp < 0.0:
                    # Signs differ strictly, so dp - dc < 0 and t in [0, 1]: no division by zero.
                    t = dp / (dp - dc)
                    dst[m, 0] = px + t * (cx - px)
                    dst[m, 1] = py + t * (cy - py)
                    m += 1
                dst[m, 0] = cx
                dst[m, 1] = cy
                m += 1
            elif dp >= 0.0:
                t = dp / (dp - dc)
                dst[m, 0] = px + t * (cx - px)
                dst[m, 1] = py + t * (cy - py)
                m += 1
            px = cx
            py = cy
            dp = dc
        n = m
        if n < 3:
            return 0.0
        tmp = src
        src = dst
        dst = tmp
    twice_area = 0.0
    for k in range(n):
        k_next = (k + 1) % n
        twice_area += src[k, 0] * src[k_next, 1] - src[k_next, 0] * src[k, 1]
    return max(0.5 * twice_area, 0.0)


@njit(cache=True)
def _aabb_apart(a, i, b, j, ext_a, ext_b):
    """True when the BEV AABBs of a[i] and b[j] do not overlap (cheap reject before clipping)."""
    return (
        abs(b[j, 0] - a[i, 0]) >= ext_a[i, 0] + ext_b[j, 0]
        or abs(b[j, 1] - a[i, 1]) >= ext_a[i, 1] + ext_b[j, 1]
    )


@njit(cache=True, inline="always")
def _pair_iou(a, i, b, j, off_a, area_a, off_b, area_b, three_d, buf_a, buf_b):
    """IoU of prepared, valid boxes a[i] and b[j] whose AABBs overlap."""
    shift_x = b[j, 0] - a[i, 0]
    shift_y = b[j, 1] - a[i, 1]
    height = 1.0
    vol_a = area_a[i]
    vol_b = area_b[j]
    if three_d:
        if not (a[i, 5] > 0.0 and b[j, 5] > 0.0):
            return 0.0
        lo = max(a[i, 2] - 0.5 * a[i, 5], b[j, 2] - 0.5 * b[j, 5])
        hi = min(a[i, 2] + 0.5 * a[i, 5], b[j, 2] + 0.5 * b[j, 5])
        height = hi - lo
        if height <= 0.0:
            return 0.0
        vol_a = area_a[i] * a[i, 5]
        vol_b = area_b[j] * b[j, 5]
    inter = _inter_area(off_a[i], off_b[j], shift_x, shift_y, buf_a, buf_b) * height
    union = vol_a + vol_b - inter
    # Rounding leaves ~1e-16 slivers between touching boxes: snap them to exactly 0.
    if union <= 0.0 or inter <= _SLIVER * (vol_a + vol_b):
        return 0.0
    return min(inter / union, 1.0)


@njit(cache=True)
def _iou_matrix_kernel(a, b, three_d):
    off_a, ext_a, area_a, valid_a = _prepare_boxes(a)
    off_b, ext_b, area_b, valid_b = _prepare_boxes(b)
    out = np.zeros((a.shape[0], b.shape[0]))
    buf_a = np.empty((_CLIP_CAPACITY, 2))
    buf_b = np.empty((_CLIP_CAPACITY, 2))
    for i in range(a.shape[0]):
        if not valid_a[i]:
            continue
        for j in range(b.shape[0]):
            # The AABB reject stays in this loop: calling a function with many array arguments
            # costs ~100 ns of reference counting per pair, far more than the test itself.
            if not valid_b[j] or (
                abs(b[j, 0] - a[i, 0]) >= ext_a[i, 0] + ext_b[j, 0]
                or abs(b[j, 1] - a[i, 1]) >= ext_a[i, 1] + ext_b[j, 1]
            ):
                continue
            out[i, j] = _pair_iou(a, i, b, j, off_a, area_a, off_b, area_b, three_d, buf_a, buf_b)
    return out


@njit(cache=True)
def _iou_pairs_kernel(a, b, three_d):
    off_a, ext_a, area_a, valid_a = _prepare_boxes(a)
    off_b, ext_b, area_b, valid_b = _prepare_boxes(b)
    out = np.zeros(a.shape[0])
    buf_a = np.empty((_CLIP_CAPACITY, 2))
    buf_b = np.empty((_CLIP_CAPACITY, 2))
    for i in range(a.shape[0]):
        if valid_a[i] and valid_b[i] and not _aabb_apart(a, i, b, i, ext_a, ext_b):
            out[i] = _pair_iou(a, i, b, i, off_a, area_a, off_b, area_b, three_d, buf_a, buf_b)
    return out


@njit(cache=True)
def _overlap_any_kernel(a, b, tol):
    """Separating-axis test on the 4 edge normals: rectangles share positive area iff their
    projections overlap by more than ``tol`` on every axis."""
    off_a, ext_a, area_a, valid_a = _prepare_boxes(a)
    off_b, ext_b, area_b, valid_b = _prepare_boxes(b)
    out = np.zeros(a.shape[0], np.bool_)
    for i in range(a.shape[0]):
        if not valid_a[i]:
            continue
        ca = np.cos(a[i, 6])
        sa = np.sin(a[i, 6])
        for j in range(b.shape[0]):
            if not valid_b[j]:
                continue
            dx = b[j, 0] - a[i, 0]
            dy = b[j, 1] - a[i, 1]
            if abs(dx) >= ext_a[i, 0] + ext_b[j, 0] - tol or abs(dy) >= ext_a[i, 1] + ext_b[j, 1] - tol:
                continue
            cb = np.cos(b[j, 6])
            sb = np.sin(b[j, 6])
            separated = False
            for axis in range(4):
                if axis == 0:
                    ux, uy = ca, sa
                elif axis == 1:
                    ux, uy = -sa, ca
                elif axis == 2:
                    ux, uy = cb, sb
                else:
                    ux, uy = -sb, cb
                # Half-length of each rectangle's projection on the unit axis u.
                ra = 0.5 * a[i, 3] * abs(ux * ca + uy * sa) + 0.5 * a[i, 4] * abs(-ux * sa + uy * ca)
                rb = 0.5 * b[j, 3] * abs(ux * cb + uy * sb) + 0.5 * b[j, 4] * abs(-ux * sb + uy * cb)
                if abs(ux * dx + uy * dy) >= ra + rb - tol:
                    separated = True
                    break
            if not separated:
                out[i] = True
                break
    return out


def _as_boxes(boxes, name: str) -> np.ndarray:
    arr = np.asarray(boxes)
    if arr.ndim == 1 and arr.shape[0] == 0:
        arr = arr.reshape(0, 7)
    if arr.ndim != 2 or arr.shape[1] < 7:
        raise ValueError(f"{name} must have shape (N, 7), got {arr.shape}")
    return np.ascontiguousarray(arr[:, :7], dtype=np.float64)


def _matrix(a, b, three_d: bool) -> np.ndarray:
    a = _as_boxes(a, "a")
    b = _as_boxes(b, "b")
    if a.shape[0] == 0 or b.shape[0] == 0:
        return np.zeros((a.shape[0], b.shape[0]), np.float64)
    return _iou_matrix_kernel(a, b, three_d)


def _pairs(a, b, three_d: bool) -> np.ndarray:
    a = _as_boxes(a, "a")
    b = _as_boxes(b, "b")
    if a.shape[0] != b.shape[0]:
        raise ValueError(f"row-aligned pairs need equal lengths, got {a.shape[0]} and {b.shape[0]}")
    if a.shape[0] == 0:
        return np.zeros(0, np.float64)
    return _iou_pairs_kernel(a, b, three_d)


def bev_iou(a, b) -> np.ndarray:
    """Rotated BEV IoU of every pair: a ``(N, 7)``, b ``(M, 7)`` -> ``(N, M)`` float64."""
    return _matrix(a, b, False)


def iou3d(a, b) -> np.ndarray:
    """3D IoU of every pair (BEV intersection area * z-overlap / union volume): ``(N, M)`` float64."""
    return _matrix(a, b, True)


def bev_iou_pairs(a, b) -> np.ndarray:
    """BEV IoU of row-aligned pairs: a ``(N, 7)``, b ``(N, 7)`` -> ``(N,)`` float64."""
    return _pairs(a, b, False)


def iou3d_pairs(a, b) -> np.ndarray:
    """3D IoU of row-aligned pairs: a ``(N, 7)``, b ``(N, 7)`` -> ``(N,)`` float64."""
    return _pairs(a, b, True)


def bev_overlap_any(a, b, tol: float = 1e-6) -> np.ndarray:
    """Whether each box of a ``(N, 7)`` overlaps any box of b ``(M, 7)`` with positive BEV area:
    ``(N,) bool``. Penetration depths up to ``tol`` metres (touching, rounding) do not count."""
    a = _as_boxes(a, "a")
    b = _as_boxes(b, "b")
    if a.shape[0] == 0 or b.shape[0] == 0:
        return np.zeros(a.shape[0], np.bool_)
    return _overlap_any_kernel(a, b, float(tol))
