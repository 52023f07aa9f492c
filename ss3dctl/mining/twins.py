"""A candidate's augmented twin (DCS, SS3D++ Algorithm 2): the teacher's prediction on the globally
augmented scene A(P) that pairs with A(r), the candidate r mapped through the same augmentation, and
the mean of the two views (``mine --fuse-twin``)."""

from __future__ import annotations

import numpy as np


def paired_twins(boxes: np.ndarray, labels: np.ndarray, augment: dict | None, aug_pred) -> tuple[np.ndarray, np.ndarray]:
    """For candidates ``boxes (N, 7)``: the best 3D IoU between A(r) and a same-class prediction on
    A(P) ``(N,)`` (0 where nothing pairs), and that twin mapped back to P's frame, A^-1(r~) ``(N, 7)``
    (the candidate itself where nothing pairs)."""
    from ss3dctl.geometry.augment import GlobalAugment
    from ss3dctl.geometry.iou import iou3d

    out = np.zeros(len(boxes), np.float64)
    twins = np.array(boxes, np.float64)[:, :7].reshape(-1, 7)
    if aug_pred is None or len(aug_pred) == 0 or augment is None or len(boxes) == 0:
        return out, twins
    transform = GlobalAugment.from_dict(augment)
    iou = iou3d(transform.apply_boxes(boxes), aug_pred.boxes)
    same = labels[:, None] == aug_pred.labels[None, :]
    iou = np.where(same, iou, 0.0)
    out = iou.max(axis=1)
    paired = out > 0
    if paired.any():
        twins[paired] = transform.invert_boxes(aug_pred.boxes[iou[paired].argmax(axis=1)])[:, :7]
    return out, twins


def fuse_with_twins(boxes: np.ndarray, twins: np.ndarray) -> np.ndarray:
    """The mean of each box ``(N, 7)`` and its back-mapped augmented twin ``(N, 7)``: centre and size
    averaged, heading half-way (the twin's heading taken modulo pi, so a flipped twin does not turn
    the box). Two views of one object by the same teacher err partly independently, so the mean
    localizes a little better (bench/RESULTS.md, the ``--fuse-twin`` bullet)."""
    from ss3dctl.geometry.boxes import wrap_angle

    boxes = np.asarray(boxes, np.float64)
    fused = boxes[:, :7].copy()
    fused[:, :6] = (boxes[:, :6] + twins[:, :6]) / 2
    turn = (twins[:, 6] - boxes[:, 6] + np.pi / 2) % np.pi - np.pi / 2
    fused[:, 6] = wrap_angle(boxes[:, 6] + turn / 2)
    return fused
