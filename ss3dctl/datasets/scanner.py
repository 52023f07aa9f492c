"""Scanning a synthetic scene: the ray caster over placed shapes, the clutter and the ground, and the
KITTI fields (points per box, occlusion, truncation, difficulty) of what it saw."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ss3dctl.datasets import raycast as rc
from ss3dctl.datasets.sensors import apply_sensor
from ss3dctl.datasets.shapes import Shape, class_shape
from ss3dctl.datasets.synth_config import SynthConfig
from ss3dctl.geometry.inside import count_points_in_boxes

__all__ = ["ScanResult", "difficulty_from", "scan", "truncation_of"]

_GROUND_INTENSITY = 0.12
_LANE_MARK_INTENSITY = 0.55
_INTENSITY_NOISE = 0.04



@dataclass
class ScanResult:
    """One sweep. ``hit[i]`` = index of the object point ``i`` lies on, -1 clutter, -2 ground."""

    points: np.ndarray  # (N, 4) float32
    hit: np.ndarray  # (N,) int32
    visible: np.ndarray  # (M,) rays whose closest hit is object m (before dropout)
    expected: np.ndarray  # (M,) rays that would hit object m alone
    num_points: np.ndarray  # (M,) points inside each box
    truncation: np.ndarray  # (M,)
    occlusion: np.ndarray  # (M,) fraction
    difficulty: np.ndarray  # (M,) int8
    bbox_2d: np.ndarray  # (M, 4) image box of the synthetic camera


def _sensor_draws(config: SynthConfig, rng: np.random.Generator):
    """(az0, daz, seed of the caster's noise): the first column starts at a random sub-step offset."""
    daz = np.deg2rad(config.azimuth_resolution_deg)
    az0 = -0.5 * np.deg2rad(config.azimuth_fov_deg) + float(rng.uniform(0.0, daz))
    return az0, daz, int(rng.integers(0, 2**31 - 1))


def truncation_of(boxes: np.ndarray) -> np.ndarray:
    """Share of each box outside the synthetic camera's image (KITTI truncation, rounded to 0.01)."""
    from ss3dctl.kitti.fields import image_extent

    return image_extent(boxes)[1]


def difficulty_from(bbox_2d, occlusion_level, truncation) -> np.ndarray:
    """KITTI difficulty of image boxes ``(M, 4)``, occlusion levels and truncations: (M,) int8."""
    from ss3dctl.kitti.fields import difficulty_of

    return difficulty_of(["Car"] * len(np.asarray(truncation).reshape(-1)), bbox_2d, occlusion_level, truncation)


def _occlusion_level(occ: np.ndarray, expected: np.ndarray) -> np.ndarray:
    from ss3dctl.kitti.fields import occlusion_level

    return occlusion_level(np.where(expected > 0, occ, np.nan))


def scan(
    labels,
    boxes,
    config: SynthConfig = SynthConfig(),
    seed: int = 0,
    clutter: Shape | None = None,
    shapes: list[Shape] | None = None,
) -> ScanResult:
    """Scan a hand-built scene: objects of ``labels`` with tight ``boxes (M, 7)`` in the LiDAR frame
    (mean class shapes unless ``shapes`` gives each one's primitives in its own frame), optional
    ``clutter`` primitives in the LiDAR frame, the ground plane at ``-sensor_height``."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 7)
    labels = list(labels)
    placed = []
    for m, (label, box) in enumerate(zip(labels, boxes)):
        shape = shapes[m] if shapes is not None else class_shape(label, box[3:6])
        placed.append(shape.placed(box[0], box[1], box[2], box[6]))
    return _scan_shapes(placed, boxes, clutter, config, np.random.default_rng(seed))


def _scan_shapes(
    placed: list[Shape],
    boxes: np.ndarray,
    clutter: Shape | None,
    config: SynthConfig,
    rng: np.random.Generator,
    stripes: np.ndarray | None = None,
    road_pose=(0.0, 0.0, 0.0),
) -> ScanResult:
    kinds = [s.kinds for s in placed]
    params = [s.params for s in placed]
    inten = [s.intensity for s in placed]
    owners = [np.full(len(s.kinds), m, np.int64) for m, s in enumerate(placed)]
    if clutter is not None and len(clutter.kinds):
        kinds.append(clutter.kinds)
        params.append(clutter.params)
        inten.append(clutter.intensity)
        owners.append(np.full(len(clutter.kinds), -1, np.int64))
    if kinds:
        kinds_a = np.concatenate(kinds)
        params_a = np.concatenate(params)
        inten_a = np.concatenate(inten)
        owners_a = np.concatenate(owners)
    else:
        kinds_a, params_a, inten_a, owners_a = np.zeros(0, np.int64), np.zeros((0, 7)), np.zeros(0), np.zeros(0, np.int64)
    # Cull what lies beyond the range entirely.
    b = rc.primitive_bounds_local(kinds_a, params_a)
    near_x = np.clip(0.0, b[:, 0], b[:, 3])
    near_y = np.clip(0.0, b[:, 1], b[:, 4])
    keep = np.hypot(near_x, near_y) < float(config.max_range)
    az0, daz, seed = _sensor_draws(config, rng)
    pts, hit, visible, expected = rc.cast(
        params_a[keep],
        kinds_a[keep],
        owners_a[keep],
        inten_a[keep],
        len(placed),
        config.elevations(),
        az0,
        daz,
        config.n_columns,
        float(config.max_range),
        -float(config.sensor_height),
        ground_intensity=_GROUND_INTENSITY,
        seed=seed,
        range_sigma=float(config.range_noise),
        intensity_sigma=_INTENSITY_NOISE,
        dropout=float(config.dropout),
        stripes=stripes,
        road_pose=road_pose,
        stripe_intensity=_LANE_MARK_INTENSITY,
    )
    sensor = config.sensor_pattern()
    if sensor is not None:  # a named beam pattern's range dropout and intensity response
        pts, hit = apply_sensor(sensor, pts, hit, float(config.max_range), rng)
    owner_of_prim = owners_a[keep]
    obj_hit = hit.astype(np.int32)  # GROUND stays -2
    on_prim = hit >= 0
    obj_hit[on_prim] = owner_of_prim[hit[on_prim]]  # object index, or -1 for clutter
    num_points = count_points_in_boxes(pts, boxes) if len(boxes) else np.zeros(0, np.int32)
    from ss3dctl.kitti.fields import image_extent

    bbox, trunc = image_extent(boxes)
    occ = np.where(expected > 0, 1.0 - visible / np.maximum(expected, 1), 1.0)
    diff = difficulty_from(bbox, _occlusion_level(occ, expected), trunc)
    return ScanResult(pts, obj_hit, visible, expected, num_points, trunc, occ, diff, bbox)
