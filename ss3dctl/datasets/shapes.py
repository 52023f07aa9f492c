"""Object shapes of the synthetic world: class size distributions and the primitives of a Car,
Pedestrian or Cyclist in its own frame (:func:`class_shape`), see :mod:`ss3dctl.datasets.synth`."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ss3dctl.datasets import raycast as rc
from ss3dctl.errors import ConfigError

__all__ = ["LABEL_PAD", "SIZE_MEAN", "SIZE_MIN", "SIZE_STD", "Shape", "class_shape", "sample_size"]

# Class size distributions: mean and std of (length, width, height), clipped to +-2.5 std.
SIZE_MEAN = {"Car": (3.9, 1.6, 1.55), "Pedestrian": (0.8, 0.6, 1.75), "Cyclist": (1.75, 0.6, 1.75)}
SIZE_STD = {"Car": (0.4, 0.1, 0.1), "Pedestrian": (0.2, 0.1, 0.1), "Cyclist": (0.2, 0.1, 0.1)}
# Smallest box sizes a class shape can be built in (below mean - 2.5 std, which sampling never passes).
SIZE_MIN = {"Car": (2.5, 1.2, 1.2), "Pedestrian": (0.25, 0.3, 1.2), "Cyclist": (1.0, 0.3, 1.2)}

# Ground-truth boxes are the tight box of an object's primitives grown by this much on the sides and
# the top (like a careful annotator's box; 2.5 sigma of the default range noise).
LABEL_PAD = 0.05



@dataclass
class Shape:
    """Primitives of one thing in its own frame (see :mod:`~ss3dctl.datasets.raycast` for params)."""

    kinds: np.ndarray  # (P,) int64
    params: np.ndarray  # (P, 7) [cx, cy, cz, a, b, c, yaw]
    intensity: np.ndarray  # (P,) float64

    @staticmethod
    def build(rows: list[tuple[int, tuple, float]]) -> "Shape":
        kinds = np.array([r[0] for r in rows], np.int64)
        params = np.array([r[1] for r in rows], np.float64).reshape(-1, 7)
        inten = np.array([r[2] for r in rows], np.float64)
        return Shape(kinds, params, inten)

    def placed(self, x: float, y: float, z: float, yaw: float) -> "Shape":
        """This shape moved to pose (x, y, z, yaw)."""
        c, s = np.cos(yaw), np.sin(yaw)
        p = self.params.copy()
        p[:, 0] = c * self.params[:, 0] - s * self.params[:, 1] + x
        p[:, 1] = s * self.params[:, 0] + c * self.params[:, 1] + y
        p[:, 2] = self.params[:, 2] + z
        p[:, 6] = self.params[:, 6] + yaw
        return Shape(self.kinds, p, self.intensity)

    def bounds(self) -> np.ndarray:
        """(6,) [xmin, ymin, zmin, xmax, ymax, zmax] in the shape's frame."""
        b = rc.primitive_bounds_local(self.kinds, self.params)
        return np.concatenate([b[:, :3].min(0), b[:, 3:].max(0)])


def _car_shape(l: float, w: float, h: float, rng: np.random.Generator | None) -> Shape:
    u = (lambda a, b: 0.5 * (a + b)) if rng is None else (lambda a, b: float(rng.uniform(a, b)))
    paint = u(0.2, 0.7)
    clearance = u(0.15, 0.2) * h
    body_top = u(0.5, 0.6) * h
    cabin_len = u(0.45, 0.58) * l
    cabin_x = u(-0.12, 0.0) * l
    cabin_w = u(0.84, 0.92) * w
    wheel_r = min(u(0.19, 0.22) * h, 0.22 * l)
    wheel_x = 0.5 * l - u(0.17, 0.21) * l
    wheel_half = 0.11
    z0 = -0.5 * h
    rows = [
        # Lower body.
        (rc.BOX, (0.0, 0.0, z0 + 0.5 * (clearance + body_top), 0.5 * l, 0.5 * w, 0.5 * (body_top - clearance), 0.0), paint),
        # Cabin (glass: dark).
        (rc.BOX, (cabin_x, 0.0, z0 + 0.5 * (body_top + h), 0.5 * cabin_len, 0.5 * cabin_w, 0.5 * (h - body_top), 0.0), 0.08),
    ]
    for sx in (1.0, -1.0):
        for sy in (1.0, -1.0):
            rows.append((rc.HCYL, (sx * wheel_x, sy * (0.5 * w - wheel_half - 0.01), z0 + wheel_r, wheel_r, wheel_half, 0.0, 0.0), 0.04))
    return Shape.build(rows)


def _pedestrian_shape(l: float, w: float, h: float, rng: np.random.Generator | None) -> Shape:
    u = (lambda a, b: 0.5 * (a + b)) if rng is None else (lambda a, b: float(rng.uniform(a, b)))
    cloth = u(0.15, 0.45)
    skin = u(0.25, 0.4)
    z0 = -0.5 * h
    hl, hw = 0.5 * l, 0.5 * w
    leg_r = min(0.07, 0.3 * hw)
    leg_y = max(min(0.09, hw - leg_r - 0.015), 0.0)
    leg_top = 0.48 * h
    head_r = min(0.11, 0.065 * h, hw)
    stride = max(hl - leg_r, 0.0)
    arm_r = min(0.05, 0.25 * hw)
    torso_z = 0.63 * h
    torso_hz = 0.17 * h
    knee = 0.26 * h
    rows = [
        # Legs in stride: shins at the full stride, thighs half way, a pelvis on top.
        (rc.VCYL, (stride, leg_y, z0 + 0.5 * knee, leg_r, leg_r, 0.5 * knee, 0.0), cloth),
        (rc.VCYL, (-stride, -leg_y, z0 + 0.5 * knee, leg_r, leg_r, 0.5 * knee, 0.0), cloth),
        (rc.VCYL, (0.5 * stride, leg_y, z0 + 0.5 * (knee + leg_top), leg_r + 0.01, leg_r + 0.01, 0.5 * (leg_top - knee), 0.0), cloth),
        (rc.VCYL, (-0.5 * stride, -leg_y, z0 + 0.5 * (knee + leg_top), leg_r + 0.01, leg_r + 0.01, 0.5 * (leg_top - knee), 0.0), cloth),
        (rc.ELLIPSOID, (0.0, 0.0, z0 + leg_top, min(0.5 * stride + leg_r, hl), min(0.16, hw), 0.06 * h, 0.0), cloth),
        (rc.ELLIPSOID, (0.0, 0.0, z0 + torso_z, min(0.15, hl), max(hw - 2 * arm_r, 0.05), torso_hz, 0.0), cloth),
        (rc.VCYL, (0.0, hw - arm_r, z0 + 0.63 * h, arm_r, arm_r, 0.17 * h, 0.0), cloth),
        (rc.VCYL, (0.0, -(hw - arm_r), z0 + 0.63 * h, arm_r, arm_r, 0.17 * h, 0.0), cloth),
        (rc.VCYL, (0.0, 0.0, z0 + 0.5 * (torso_z + torso_hz + h - 2 * head_r), 0.05, 0.05, 0.5 * (h - 2 * head_r - torso_z - torso_hz) + 0.03, 0.0), skin),
        (rc.ELLIPSOID, (0.0, 0.0, z0 + h - head_r, head_r, head_r, head_r, 0.0), skin),
    ]
    return Shape.build(rows)


def _cyclist_shape(l: float, w: float, h: float, rng: np.random.Generator | None) -> Shape:
    u = (lambda a, b: 0.5 * (a + b)) if rng is None else (lambda a, b: float(rng.uniform(a, b)))
    metal = u(0.35, 0.7)
    cloth = u(0.15, 0.45)
    z0 = -0.5 * h
    hw = 0.5 * w
    wheel_r = min(0.34, 0.22 * l)
    wheel_x = 0.5 * l - wheel_r
    head_r = min(0.11, 0.065 * h, hw)
    bar_x = wheel_x - 0.12
    leg_y = max(min(0.12, hw - 0.07), 0.0)
    arm_y = max(min(0.18, hw - 0.045), 0.0)
    rows = [
        # Wheels: thin discs (axis along local y).
        (rc.HCYL, (wheel_x, 0.0, z0 + wheel_r, wheel_r, 0.025, 0.0, 0.0), 0.05),
        (rc.HCYL, (-wheel_x, 0.0, z0 + wheel_r, wheel_r, 0.025, 0.0, 0.0), 0.05),
        # Frame, fork/steerer, handlebar (spans the full width).
        (rc.BOX, (0.0, 0.0, z0 + wheel_r + 0.15, wheel_x, 0.03, 0.12, 0.0), metal),
        (rc.BOX, (bar_x, 0.0, z0 + 0.5 * (wheel_r + 0.58 * h), 0.03, 0.03, 0.5 * (0.58 * h - wheel_r), 0.0), metal),
        (rc.BOX, (bar_x, 0.0, z0 + 0.58 * h, 0.03, 0.5 * w, 0.03, 0.0), metal),
        # Rider: legs, torso (leaning forward: offset ahead), arms to the bar, head on top.
        (rc.VCYL, (-0.12, leg_y, z0 + 0.5 * (0.22 * h + 0.55 * h), 0.06, 0.06, 0.5 * 0.33 * h, 0.0), cloth),
        (rc.VCYL, (-0.12, -leg_y, z0 + 0.5 * (0.22 * h + 0.55 * h), 0.06, 0.06, 0.5 * 0.33 * h, 0.0), cloth),
        (rc.ELLIPSOID, (-0.02, 0.0, z0 + 0.73 * h, 0.22, min(0.17, hw), 0.16 * h, 0.0), cloth),
        (rc.BOX, (0.5 * (bar_x + 0.05), arm_y, z0 + 0.68 * h, 0.5 * (bar_x - 0.05), 0.04, 0.04, 0.0), cloth),
        (rc.BOX, (0.5 * (bar_x + 0.05), -arm_y, z0 + 0.68 * h, 0.5 * (bar_x - 0.05), 0.04, 0.04, 0.0), cloth),
        (rc.ELLIPSOID, (0.1, 0.0, z0 + h - head_r, head_r, head_r, head_r, 0.0), 0.3),
    ]
    return Shape.build(rows)


_SHAPES = {"Car": _car_shape, "Pedestrian": _pedestrian_shape, "Cyclist": _cyclist_shape}


def class_shape(label: str, dims, rng: np.random.Generator | None = None, pad: float | None = None) -> Shape:
    """The primitives of an object of class ``label`` whose ground-truth box has size ``dims = (l, w, h)``,
    in the box's own frame (origin at the box centre). The geometry is the tight box shrunk by ``pad``
    (default :data:`LABEL_PAD`) on the four sides and the top, its bottom on the box bottom (the
    ground), so that range noise does not push surface points out of the label. ``rng`` varies
    proportions and paint; ``None`` = the mean shape."""
    if label not in _SHAPES:
        raise ConfigError(f"synth: no shape for class '{label}' (known: {', '.join(_SHAPES)})")
    pad = LABEL_PAD if pad is None else float(pad)
    l, w, h = (float(v) for v in dims)
    if not all(v >= m for v, m in zip((l, w, h), SIZE_MIN[label])):
        raise ConfigError(f"synth: a {label} box must be at least {SIZE_MIN[label]} (l, w, h), got {(l, w, h)}")
    shape = _SHAPES[label](l - 2.0 * pad, w - 2.0 * pad, h - pad, rng)
    shape.params[:, 2] -= 0.5 * pad
    return shape


def sample_size(label: str, rng: np.random.Generator) -> np.ndarray:
    mean = np.asarray(SIZE_MEAN[label])
    std = np.asarray(SIZE_STD[label])
    z = np.clip(rng.standard_normal(3), -2.5, 2.5)
    return mean + std * z
