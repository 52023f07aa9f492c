"""The paper's invertible global augmentation (flip, scale, rotate) for points and boxes.

Forward order (SS3D++ paper, implementation details):
  1. ``flip_x``: flip along the X axis, ``y -> -y``, ``heading -> -heading``;
  2. ``flip_y``: flip along the Y axis, ``x -> -x``, ``heading -> pi - heading``;
  3. scale xyz (and box sizes) by ``scale``;
  4. rotate about +z by ``rotation``, ``heading += rotation``.
Headings are wrapped to ``[-pi, pi)``. The inverse runs the steps backwards with inverted
parameters. Inputs are never modified; float inputs keep their dtype.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ss3dctl.geometry.boxes import wrap_angle

__all__ = ["GlobalAugment", "AugmentConfig", "sample_augment"]


def _float_copy(arr, min_cols: int, name: str) -> np.ndarray:
    a = np.asarray(arr)
    if a.ndim == 1 and a.shape[0] == 0:
        a = a.reshape(0, min_cols)
    if a.ndim != 2 or a.shape[1] < min_cols:
        raise ValueError(f"{name} must have shape (N, >={min_cols}), got {a.shape}")
    dtype = a.dtype if np.issubdtype(a.dtype, np.floating) else np.float64
    return np.array(a, dtype=dtype, copy=True)


def _rotate_xy(xy: np.ndarray, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    x, y = xy[:, 0].copy(), xy[:, 1].copy()
    return np.stack([c * x - s * y, s * x + c * y], axis=1)


@dataclass(frozen=True)
class GlobalAugment:
    """One sampled global augmentation; see the module docstring for the order of the steps."""

    flip_x: bool
    flip_y: bool
    scale: float
    rotation: float

    def __post_init__(self):
        if not (math.isfinite(self.scale) and self.scale > 0):
            raise ValueError(f"scale must be a positive finite number, got {self.scale}")
        if not math.isfinite(self.rotation):
            raise ValueError(f"rotation must be finite, got {self.rotation}")

    @classmethod
    def identity(cls) -> "GlobalAugment":
        return cls(flip_x=False, flip_y=False, scale=1.0, rotation=0.0)

    # --- points -----------------------------------------------------------------------------
    def _forward_xyz(self, xyz: np.ndarray) -> np.ndarray:
        xyz = xyz.copy()
        if self.flip_x:
            xyz[:, 1] = -xyz[:, 1]
        if self.flip_y:
            xyz[:, 0] = -xyz[:, 0]
        xyz *= self.scale
        xyz[:, :2] = _rotate_xy(xyz, self.rotation)
        return xyz

    def _inverse_xyz(self, xyz: np.ndarray) -> np.ndarray:
        xyz = xyz.copy()
        xyz[:, :2] = _rotate_xy(xyz, -self.rotation)
        xyz /= self.scale
        if self.flip_y:
            xyz[:, 0] = -xyz[:, 0]
        if self.flip_x:
            xyz[:, 1] = -xyz[:, 1]
        return xyz

    def apply_points(self, points) -> np.ndarray:
        """Augment points ``(N, C>=3)`` -> new ``(N, C)``; columns after xyz are unchanged."""
        out = _float_copy(points, 3, "points")
        out[:, :3] = self._forward_xyz(out[:, :3].astype(np.float64))
        return out

    def invert_points(self, points) -> np.ndarray:
        """Undo :meth:`apply_points`: ``(N, C>=3)`` -> new ``(N, C)``."""
        out = _float_copy(points, 3, "points")
        out[:, :3] = self._inverse_xyz(out[:, :3].astype(np.float64))
        return out

    # --- boxes ------------------------------------------------------------------------------
    def apply_boxes(self, boxes) -> np.ndarray:
        """Augment boxes ``(N, 7+)`` -> new array; columns after 7 are unchanged."""
        out = _float_copy(boxes, 7, "boxes")
        b = out[:, :7].astype(np.float64)
        b[:, :3] = self._forward_xyz(b[:, :3])
        heading = b[:, 6]
        if self.flip_x:
            heading = -heading
        if self.flip_y:
            heading = np.pi - heading
        b[:, 3:6] *= self.scale
        b[:, 6] = wrap_angle(heading + self.rotation)
        out[:, :7] = b
        return out

    def invert_boxes(self, boxes) -> np.ndarray:
        """Undo :meth:`apply_boxes`: ``(N, 7+)`` -> new array."""
        out = _float_copy(boxes, 7, "boxes")
        b = out[:, :7].astype(np.float64)
        b[:, :3] = self._inverse_xyz(b[:, :3])
        b[:, 3:6] /= self.scale
        heading = b[:, 6] - self.rotation
        if self.flip_y:
            heading = np.pi - heading
        if self.flip_x:
            heading = -heading
        b[:, 6] = wrap_angle(heading)
        out[:, :7] = b
        return out

    # --- serialisation ----------------------------------------------------------------------
    def to_dict(self) -> dict:
        return {
            "flip_x": bool(self.flip_x),
            "flip_y": bool(self.flip_y),
            "scale": float(self.scale),
            "rotation": float(self.rotation),
        }

    @classmethod
    def from_dict(cls, d: dict) -> "GlobalAugment":
        return cls(
            flip_x=bool(d["flip_x"]),
            flip_y=bool(d["flip_y"]),
            scale=float(d["scale"]),
            rotation=float(d["rotation"]),
        )


def augment_problem(data: dict) -> str | None:
    """What is wrong with a ``predictions.augment`` value (the JSON object of :meth:`GlobalAugment.to_dict`), else None."""
    if not all(isinstance(data.get(k), bool) for k in ("flip_x", "flip_y")):
        return "needs flip_x and flip_y true or false"
    for key in ("scale", "rotation"):
        v = data.get(key)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or (key == "scale" and v <= 0):
            return f"needs a finite {key}" + (" > 0" if key == "scale" else "")
    return None


@dataclass(frozen=True)
class AugmentConfig:
    """Sampling ranges; defaults are the paper's (p = 0.5 flips, scale [0.8, 1.2], rotation +-pi/4)."""

    flip_prob: float = 0.5
    scale_range: tuple[float, float] = (0.8, 1.2)
    rotation_range: tuple[float, float] = (-math.pi / 4, math.pi / 4)

    def __post_init__(self):
        if not 0.0 <= self.flip_prob <= 1.0:
            raise ValueError(f"flip_prob must be in [0, 1], got {self.flip_prob}")
        lo, hi = self.scale_range
        if not (0 < lo <= hi):
            raise ValueError(f"scale_range must satisfy 0 < low <= high, got {self.scale_range}")
        lo, hi = self.rotation_range
        if not lo <= hi:
            raise ValueError(f"rotation_range must satisfy low <= high, got {self.rotation_range}")


def sample_augment(rng: np.random.Generator, config: AugmentConfig = AugmentConfig()) -> GlobalAugment:
    """Draw one :class:`GlobalAugment` from ``config`` using ``rng`` (flip X, flip Y, scale, rotation)."""
    flip_x = bool(rng.random() < config.flip_prob)
    flip_y = bool(rng.random() < config.flip_prob)
    scale = float(rng.uniform(config.scale_range[0], config.scale_range[1]))
    rotation = float(rng.uniform(config.rotation_range[0], config.rotation_range[1]))
    return GlobalAugment(flip_x=flip_x, flip_y=flip_y, scale=scale, rotation=rotation)


def scene_augment(seed: int, scene_id: str, config: AugmentConfig = AugmentConfig(), forward_only: bool = False) -> GlobalAugment:
    """The augmentation A of one scene for an augmented prediction pass.

    It depends only on ``(seed, scene_id)``, so the built-in ``predict --augment-seed`` and
    ``export kitti --augment-seed`` (for an external detector) draw the same A for a scene.
    ``forward_only``: the detector sees only x >= 0 (KITTI-style front range), where a flip of x
    would move the whole scene out of view, so that flip is not applied.
    """
    import hashlib

    scene_key = int.from_bytes(hashlib.sha256(scene_id.encode()).digest()[:8], "little")
    aug = sample_augment(np.random.default_rng([int(seed), scene_key]), config)
    if forward_only and aug.flip_y:
        aug = GlobalAugment(flip_x=aug.flip_x, flip_y=False, scale=aug.scale, rotation=aug.rotation)
    return aug
