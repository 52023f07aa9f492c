"""Greedy rotated NMS on BEV IoU (numba)."""

from __future__ import annotations

import numpy as np
from numba import njit

from ss3dctl.geometry.iou import _CLIP_CAPACITY, _SLIVER, _inter_area, _prepare_boxes

__all__ = ["rotated_nms"]


@njit(cache=True)
def _nms_kernel(boxes, iou_thresh, post_max):
    """boxes (K, 7) already sorted by descending score -> kept positions (<= post_max,) int64.

    A box is suppressed when its BEV IoU with an already kept box is > iou_thresh. Invalid boxes
    (NaN/inf, non-positive length/width) overlap nothing and are therefore kept.
    """
    k = boxes.shape[0]
    offsets, ext, area, valid = _prepare_boxes(boxes)
    suppressed = np.zeros(k, np.bool_)
    keep = np.empty(k, np.int64)
    n_keep = 0
    buf_a = np.empty((_CLIP_CAPACITY, 2))
    buf_b = np.empty((_CLIP_CAPACITY, 2))
    for i in range(k):
        if suppressed[i]:
            continue
        keep[n_keep] = i
        n_keep += 1
        if n_keep >= post_max:
            break
        if not valid[i]:
            continue
        for j in range(i + 1, k):
            if suppressed[j] or not valid[j]:
                continue
            shift_x = boxes[j, 0] - boxes[i, 0]
            shift_y = boxes[j, 1] - boxes[i, 1]
            # AABB pre-check: most pairs in a scene are far apart.
            if abs(shift_x) >= ext[i, 0] + ext[j, 0] or abs(shift_y) >= ext[i, 1] + ext[j, 1]:
                continue
            inter = _inter_area(offsets[i], offsets[j], shift_x, shift_y, buf_a, buf_b)
            union = area[i] + area[j] - inter
            # Same sliver rule as bev_iou, so touching boxes have IoU exactly 0 here too.
            if inter > _SLIVER * (area[i] + area[j]) and inter / union > iou_thresh:
                suppressed[j] = True
    return keep[:n_keep].copy()


def rotated_nms(boxes, scores, iou_thresh: float, pre_max: int | None = None, post_max: int | None = None) -> np.ndarray:
    """Greedy NMS: boxes ``(N, 7)``, scores ``(N,)`` -> ``(K,) int64`` indices into the input, sorted by
    descending score (ties: lower index first).

    Only the ``pre_max`` highest-scoring boxes are considered, at most ``post_max`` are kept; a box is
    dropped when its BEV IoU with a kept, higher-scoring box exceeds ``iou_thresh``.
    """
    bx = np.asarray(boxes)
    if bx.ndim == 1 and bx.shape[0] == 0:
        bx = bx.reshape(0, 7)
    if bx.ndim != 2 or bx.shape[1] < 7:
        raise ValueError(f"boxes must have shape (N, 7), got {bx.shape}")
    sc = np.asarray(scores, dtype=np.float64).reshape(-1)
    if sc.shape[0] != bx.shape[0]:
        raise ValueError(f"scores must have shape ({bx.shape[0]},), got {np.shape(scores)}")
    n = bx.shape[0]
    if n == 0 or (post_max is not None and post_max <= 0) or (pre_max is not None and pre_max <= 0):
        return np.zeros(0, np.int64)
    order = np.argsort(-sc, kind="stable")
    if pre_max is not None:
        order = order[:pre_max]
    sorted_boxes = np.ascontiguousarray(bx[order, :7], dtype=np.float64)
    limit = n if post_max is None else int(post_max)
    kept = _nms_kernel(sorted_boxes, float(iou_thresh), limit)
    return order[kept].astype(np.int64)
