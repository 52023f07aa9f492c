"""Box helpers in plain numpy: angle wrapping, corners, box-frame transforms, validation.

Box convention (see ARCHITECTURE.md): a row ``(7,) [x, y, z, dx, dy, dz, heading]`` with ``z`` the
geometric centre, ``dx, dy, dz`` = length, width, height and ``heading`` = yaw about +z,
counter-clockwise from +x, wrapped to ``[-pi, pi)``.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "wrap_angle",
    "box_corners",
    "bev_corners",
    "points_to_box_frame",
    "points_from_box_frame",
    "validate_boxes",
]

_TWO_PI = 2.0 * np.pi

# Corner signs in the box frame (+x along heading, +y to the left, +z up).
# Order: bottom face 0-3 then top face 4-7; each face counter-clockwise seen from above, starting at
# front-left: (+x,+y), (-x,+y), (-x,-y), (+x,-y). Corner k + 4 is directly above corner k.
_CORNER_SIGNS = np.array(
    [
        [1.0, 1.0, -1.0],
        [-1.0, 1.0, -1.0],
        [-1.0, -1.0, -1.0],
        [1.0, -1.0, -1.0],
        [1.0, 1.0, 1.0],
        [-1.0, 1.0, 1.0],
        [-1.0, -1.0, 1.0],
        [1.0, -1.0, 1.0],
    ]
)


def wrap_angle(a):
    """Wrap angle(s) in radians to ``[-pi, pi)``; returns a float for scalar input, else an array."""
    arr = np.asarray(a, dtype=np.float64)
    wrapped = np.mod(arr + np.pi, _TWO_PI) - np.pi
    # np.mod can round up to exactly 2*pi for tiny negative inputs, which would give +pi.
    wrapped = np.where(wrapped >= np.pi, wrapped - _TWO_PI, wrapped)
    # Angles already in range are returned bit-exact (the +pi/-pi round trip would round them).
    wrapped = np.where((arr >= -np.pi) & (arr < np.pi), arr, wrapped)
    if wrapped.ndim == 0:
        return float(wrapped)
    return wrapped


def _as_boxes(boxes) -> np.ndarray:
    arr = np.asarray(boxes, dtype=np.float64)
    if arr.ndim == 1 and arr.shape[0] >= 7:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] < 7:
        raise ValueError(f"boxes must have shape (N, 7), got {arr.shape}")
    return arr


def box_corners(boxes) -> np.ndarray:
    """Corners of boxes ``(N, 7)`` -> ``(N, 8, 3)`` float64.

    Order: bottom face 0-3 then top face 4-7, each counter-clockwise seen from above starting at
    front-left (box frame signs ``(+,+), (-,+), (-,-), (+,-)``); corner ``k + 4`` is above corner ``k``.
    """
    b = _as_boxes(boxes)
    local = _CORNER_SIGNS[None, :, :] * (0.5 * b[:, None, 3:6])  # (N, 8, 3)
    cos_h = np.cos(b[:, 6])[:, None]
    sin_h = np.sin(b[:, 6])[:, None]
    out = np.empty_like(local)
    out[..., 0] = local[..., 0] * cos_h - local[..., 1] * sin_h + b[:, None, 0]
    out[..., 1] = local[..., 0] * sin_h + local[..., 1] * cos_h + b[:, None, 1]
    out[..., 2] = local[..., 2] + b[:, None, 2]
    return out


def bev_corners(boxes) -> np.ndarray:
    """BEV corners of boxes ``(N, 7)`` -> ``(N, 4, 2)`` float64, counter-clockwise from front-left."""
    b = _as_boxes(boxes)
    signs = _CORNER_SIGNS[:4, :2]
    local = signs[None, :, :] * (0.5 * b[:, None, 3:5])  # (N, 4, 2)
    cos_h = np.cos(b[:, 6])[:, None]
    sin_h = np.sin(b[:, 6])[:, None]
    out = np.empty_like(local)
    out[..., 0] = local[..., 0] * cos_h - local[..., 1] * sin_h + b[:, None, 0]
    out[..., 1] = local[..., 0] * sin_h + local[..., 1] * cos_h + b[:, None, 1]
    return out


def _result_dtype(points: np.ndarray):
    return points.dtype if np.issubdtype(points.dtype, np.floating) else np.float64


def _check_points_box(points, box) -> tuple[np.ndarray, np.ndarray]:
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"points must have shape (N, C>=3), got {pts.shape}")
    b = np.asarray(box, dtype=np.float64).reshape(-1)
    if b.shape[0] < 7:
        raise ValueError(f"box must have shape (7,), got {np.shape(box)}")
    return pts, b


def points_to_box_frame(points, box) -> np.ndarray:
    """Points ``(N, C)`` -> ``(N, C)`` in the frame of ``box (7,)``: origin at the box centre, +x along
    heading. Columns after xyz are copied unchanged. Returns a new array (float input keeps its dtype)."""
    pts, b = _check_points_box(points, box)
    out = np.array(pts, dtype=_result_dtype(pts), copy=True)
    cos_h, sin_h = np.cos(b[6]), np.sin(b[6])
    dx = pts[:, 0].astype(np.float64) - b[0]
    dy = pts[:, 1].astype(np.float64) - b[1]
    out[:, 0] = dx * cos_h + dy * sin_h
    out[:, 1] = -dx * sin_h + dy * cos_h
    out[:, 2] = pts[:, 2].astype(np.float64) - b[2]
    return out


def points_from_box_frame(points, box) -> np.ndarray:
    """Inverse of :func:`points_to_box_frame`: box-frame points ``(N, C)`` -> LiDAR-frame ``(N, C)``."""
    pts, b = _check_points_box(points, box)
    out = np.array(pts, dtype=_result_dtype(pts), copy=True)
    cos_h, sin_h = np.cos(b[6]), np.sin(b[6])
    lx = pts[:, 0].astype(np.float64)
    ly = pts[:, 1].astype(np.float64)
    out[:, 0] = lx * cos_h - ly * sin_h + b[0]
    out[:, 1] = lx * sin_h + ly * cos_h + b[1]
    out[:, 2] = pts[:, 2].astype(np.float64) + b[2]
    return out


def validate_boxes(boxes) -> str | None:
    """Return a short reason if ``boxes (N, 7)`` is malformed, has NaN/inf values or a non-positive
    size; ``None`` when every box is fine (an empty array is fine)."""
    arr = np.asarray(boxes)
    if arr.ndim != 2 or arr.shape[1] != 7:
        return f"boxes must have shape (N, 7), got {arr.shape}"
    if arr.shape[0] == 0:
        return None
    if not np.issubdtype(arr.dtype, np.number):
        return f"boxes must be numeric, got dtype {arr.dtype}"
    arr = arr.astype(np.float64, copy=False)
    finite = np.isfinite(arr).all(axis=1)
    if not finite.all():
        i = int(np.flatnonzero(~finite)[0])
        return f"box {i} has NaN/inf values"
    positive = (arr[:, 3:6] > 0).all(axis=1)
    if not positive.all():
        i = int(np.flatnonzero(~positive)[0])
        return f"box {i} has non-positive size {arr[i, 3:6].tolist()}"
    return None
