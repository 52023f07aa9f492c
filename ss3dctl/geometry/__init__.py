"""Geometry kernels: boxes, points-in-boxes, rotated IoU, rotated NMS, global augmentation.

Box convention: ``(N, 7) [x, y, z, dx, dy, dz, heading]`` (see ARCHITECTURE.md).
"""

from ss3dctl.geometry.augment import AugmentConfig, GlobalAugment, sample_augment
from ss3dctl.geometry.boxes import (
    bev_corners,
    box_corners,
    points_from_box_frame,
    points_to_box_frame,
    validate_boxes,
    wrap_angle,
)
from ss3dctl.geometry.inside import count_points_in_boxes, points_in_boxes, points_in_boxes_mask
from ss3dctl.geometry.iou import bev_iou, bev_iou_pairs, bev_overlap_any, iou3d, iou3d_pairs
from ss3dctl.geometry.nms import rotated_nms

__all__ = [
    "AugmentConfig",
    "GlobalAugment",
    "sample_augment",
    "bev_corners",
    "box_corners",
    "points_from_box_frame",
    "points_to_box_frame",
    "validate_boxes",
    "wrap_angle",
    "count_points_in_boxes",
    "points_in_boxes",
    "points_in_boxes_mask",
    "bev_iou",
    "bev_iou_pairs",
    "bev_overlap_any",
    "iou3d",
    "iou3d_pairs",
    "rotated_nms",
]
