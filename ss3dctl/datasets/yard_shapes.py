"""Shapes of the yard world (:mod:`ss3dctl.datasets.yard`): its class variants and its clutter.

Every shape is built from the ray caster's primitives (:mod:`ss3dctl.datasets.raycast`) with its
ground at ``z = 0`` and then recentred. A labelled shape's box is its tight box grown by
:data:`~ss3dctl.datasets.shapes.LABEL_PAD` on the sides and the top (:func:`labelled`), as the other
worlds' boxes; primitives of labelled shapes have yaw 0 in the object's frame, so the tight box is exact.

Class variants (other proportions than the street world's one shape per class):

- Car: sedan, hatchback (short, the cabin reaching the tail), SUV (high clearance, tall cabin, big
  wheels, roof rails), estate (long cabin); retro-reflective number plates front and rear.
- Pedestrian: adults, children (0.95-1.4 m), people with an umbrella (its canopy is in the box: it
  moves with the person), a backpack or shopping bags; some in high-visibility vests (near-saturated
  intensity). Person_sitting (ignored) is a seated person.
- Cyclist: ordinary bicycles, long-john cargo bikes (a cargo box ahead of the rider, about 2.5 m
  long) and children's bikes (small wheels, a small rider).

Clutter (unlabeled, :data:`FURNITURE_KINDS` pedestrian-sized, :data:`LARGE_KINDS` car-sized or
larger), and the plants: shrubs and tree canopies are clusters of small ellipsoids, so rays pass
through the gaps and the returns scatter in depth, at low intensity.
"""

from __future__ import annotations

import numpy as np

from ss3dctl.datasets import raycast as rc
from ss3dctl.datasets.shapes import LABEL_PAD, Shape
from ss3dctl.datasets.street import vehicle_shape, vehicle_size

__all__ = ["CAR_VARIANTS", "CYCLIST_VARIANTS", "FURNITURE_KINDS", "LARGE_KINDS", "PEDESTRIAN_VARIANTS",
           "clutter_shape", "grounded", "labelled", "object_shape", "plant_rows", "sitting_shape"]

CAR_VARIANTS = {"sedan": 0.35, "hatchback": 0.3, "suv": 0.25, "estate": 0.1}
PEDESTRIAN_VARIANTS = {"adult": 0.45, "child": 0.2, "bags": 0.2, "umbrella": 0.15}
CYCLIST_VARIANTS = {"bike": 0.55, "cargo": 0.2, "child": 0.25}
# Car sizes per variant before the plates: mean and std of (length, width, height), clipped to +-2.5 std.
_CAR_SIZE = {"sedan": ((4.6, 1.8, 1.45), (0.25, 0.06, 0.05)), "hatchback": ((3.9, 1.72, 1.48), (0.22, 0.06, 0.05)),
             "suv": ((4.65, 1.9, 1.72), (0.25, 0.06, 0.07)), "estate": ((4.75, 1.82, 1.5), (0.2, 0.05, 0.05))}
FURNITURE_KINDS = ("bollard", "trolley", "bench", "cone", "a_frame", "reflective_sign", "hoop")
FURNITURE_P = (0.26, 0.14, 0.12, 0.18, 0.08, 0.14, 0.08)
LARGE_KINDS = ("utility_trailer", "caravan", "skip_bin", "container", "trampoline")
LARGE_P = (0.3, 0.2, 0.2, 0.12, 0.18)
REFLECTIVE = 1.0  # retro-reflective sheeting saturates the return


def _u(rng: np.random.Generator, a: float, b: float) -> float:
    return float(rng.uniform(a, b))


def _pick(rng: np.random.Generator, table: dict) -> str:
    names = list(table)
    return names[int(rng.choice(len(names), p=list(table.values())))]


def _box(x, y, z0, z1, hx, hy, inten, yaw=0.0):
    """A box row from z0 to z1 (ground z = 0)."""
    return (rc.BOX, (x, y, 0.5 * (z0 + z1), hx, hy, 0.5 * (z1 - z0), yaw), inten)


def _vcyl(x, y, z0, z1, r, inten):
    return (rc.VCYL, (x, y, 0.5 * (z0 + z1), r, r, 0.5 * (z1 - z0), 0.0), inten)


def _blob(x, y, z, a, b, c, inten):
    return (rc.ELLIPSOID, (x, y, z, a, b, c, 0.0), inten)


def _centred(rows: list, pad: float, keep_xy: bool = False) -> tuple[Shape, np.ndarray, np.ndarray]:
    shape = Shape.build(rows)
    b = shape.bounds()
    dims = np.array([b[3] - b[0] + 2 * pad, b[4] - b[1] + 2 * pad, b[5] + pad])
    centre = np.zeros(2) if keep_xy else 0.5 * (b[:2] + b[3:5])
    shape.params[:, :2] -= centre
    shape.params[:, 2] -= 0.5 * dims[2]
    return shape, dims, centre


def labelled(rows: list) -> tuple[Shape, np.ndarray]:
    """A labelled shape given with its ground at z = 0: (shape in its box frame, box dims (l, w, h)) -
    the box is the tight box grown by LABEL_PAD on the four sides and the top, its bottom on the ground."""
    return _centred(rows, LABEL_PAD)[:2]


def grounded(rows: list, keep_xy: bool = False) -> tuple[Shape, np.ndarray]:
    """An unlabeled shape given with its ground at z = 0, centred on its tight box (or, ``keep_xy``,
    on its own origin: a tree on its trunk): (shape, dims (l, w, h))."""
    return _centred(rows, 0.0, keep_xy)[:2]


def sitting_shape(rng: np.random.Generator) -> tuple[Shape, np.ndarray, np.ndarray]:
    """A Person_sitting on a seat whose front edge is at x = 0.22 (the bench's own frame): (shape
    in its box frame, dims, the box centre's (x, y) in the bench's frame)."""
    return _centred(_sitting_rows(rng), LABEL_PAD)


# ---------------------------------------------------------------- classes


def _car_rows(variant: str, rng: np.random.Generator) -> list:
    mean, std = _CAR_SIZE[variant]
    l, w, h = np.asarray(mean) + np.asarray(std) * np.clip(rng.standard_normal(3), -2.5, 2.5)
    paint = _u(rng, 0.15, 0.8)
    glass = _u(rng, 0.05, 0.1)
    if variant == "suv":
        clear, belt, cab_len, cab_rear, wheel_r = _u(rng, 0.2, 0.26), _u(rng, 0.52, 0.58) * h, _u(rng, 0.62, 0.7) * l, _u(rng, 0.04, 0.08) * l, _u(rng, 0.34, 0.39)
    elif variant == "hatchback":
        clear, belt, cab_len, cab_rear, wheel_r = _u(rng, 0.13, 0.17), _u(rng, 0.5, 0.56) * h, _u(rng, 0.58, 0.66) * l, _u(rng, 0.03, 0.07) * l, _u(rng, 0.28, 0.31)
    elif variant == "estate":
        clear, belt, cab_len, cab_rear, wheel_r = _u(rng, 0.13, 0.17), _u(rng, 0.5, 0.55) * h, _u(rng, 0.62, 0.7) * l, _u(rng, 0.02, 0.05) * l, _u(rng, 0.3, 0.33)
    else:  # sedan: the cabin in the middle, a boot behind it
        clear, belt, cab_len, cab_rear, wheel_r = _u(rng, 0.14, 0.18), _u(rng, 0.52, 0.58) * h, _u(rng, 0.45, 0.52) * l, _u(rng, 0.18, 0.24) * l, _u(rng, 0.3, 0.33)
    cab_w = _u(rng, 0.82, 0.9) * w
    x0 = -0.5 * l + cab_rear
    rows = [_box(0.0, 0.0, clear, belt, 0.5 * l, 0.5 * w, paint),
            _box(x0 + 0.5 * cab_len, 0.0, belt, h - 0.04, 0.5 * cab_len, 0.5 * cab_w, glass),
            _box(x0 + 0.5 * cab_len, 0.0, h - 0.04, h, 0.47 * cab_len, 0.48 * cab_w, paint)]  # roof
    if variant == "suv" and rng.random() < 0.5:
        rows += [_box(x0 + 0.5 * cab_len, sy * 0.4 * cab_w, h, h + 0.05, 0.42 * cab_len, 0.02, 0.5) for sy in (1.0, -1.0)]
    for sx in (1.0, -1.0):  # number plates, standing 1.5 cm proud of the body
        rows.append(_box(sx * (0.5 * l + 0.005), 0.0, clear + 0.12, clear + 0.24, 0.01, 0.26, REFLECTIVE))
    off = max(_u(rng, 0.16, 0.2) * l, wheel_r + 0.05)
    for sx in (1.0, -1.0):
        for sy in (1.0, -1.0):
            rows.append((rc.HCYL, (sx * (0.5 * l - off), sy * (0.5 * w - 0.12), wheel_r, wheel_r, 0.11, 0.0, 0.0), 0.04))
    return rows


def _person_rows(h: float, rng: np.random.Generator, vest: bool, stride: float) -> list:
    """A standing person ``h`` tall (ground at 0, facing +x); limbs scale with ``h / 1.75``."""
    s = h / 1.75
    cloth = REFLECTIVE * 0.95 if vest else _u(rng, 0.08, 0.5)
    legs, skin = _u(rng, 0.08, 0.45), _u(rng, 0.25, 0.4)
    head_r = 0.11 * np.sqrt(s)
    hip = 0.47 * h
    rows = [_vcyl(sx * 0.5 * stride, sy * 0.09 * s, 0.0, hip, 0.065 * s, legs) for sx, sy in ((1.0, 1.0), (-1.0, -1.0))]
    rows += [_blob(0.0, 0.0, 0.64 * h, 0.13 * s, 0.19 * s, 0.17 * h, cloth),
             _vcyl(0.0, 0.0, 0.8 * h, h - 1.8 * head_r, 0.045 * s, skin),
             _blob(0.0, 0.0, h - head_r, head_r, head_r, head_r, skin)]
    rows += [_vcyl(0.0, sy * (0.19 * s + 0.05 * s), 0.47 * h, 0.79 * h, 0.045 * s, cloth) for sy in (1.0, -1.0)]
    return rows


def _pedestrian_rows(variant: str, rng: np.random.Generator) -> list:
    child = variant == "child"
    h = _u(rng, 0.95, 1.4) if child else float(np.clip(rng.normal(1.72, 0.08), 1.5, 1.95))
    stride = _u(rng, 0.0, 0.45) * h / 1.75
    rows = _person_rows(h, rng, vest=not child and rng.random() < 0.08, stride=stride)
    s = h / 1.75
    if variant == "umbrella":
        r = _u(rng, 0.45, 0.55)
        rows += [_vcyl(0.06, 0.12, 0.9 * h, h + 0.12, 0.012, 0.4), _blob(0.06, 0.12, h + 0.12, r, r, 0.13, _u(rng, 0.08, 0.6))]
    elif variant == "bags":
        if rng.random() < 0.5:  # backpack
            rows.append(_box(-(0.13 * s + 0.1), 0.0, 0.48 * h, 0.8 * h, 0.1, 0.15, _u(rng, 0.1, 0.5)))
        else:  # shopping bags in one or both hands
            for sy in ((1.0,) if rng.random() < 0.5 else (1.0, -1.0)):
                rows.append(_box(0.0, sy * (0.3 * s + 0.06), 0.2 * h, 0.5 * h, _u(rng, 0.12, 0.2), 0.06, _u(rng, 0.2, 0.7)))
    return rows


def _sitting_rows(rng: np.random.Generator) -> list:
    """A person sitting (facing +x) on a seat 0.45 m high; the seat itself is the bench's."""
    s = _u(rng, 0.9, 1.05)
    cloth, skin = _u(rng, 0.08, 0.5), _u(rng, 0.25, 0.4)
    seat = 0.47
    rows = []
    for sy in (1.0, -1.0):
        rows.append(_box(0.18 * s, sy * 0.1 * s, seat, seat + 0.13 * s, 0.22 * s, 0.07 * s, cloth))  # thigh
        rows.append(_vcyl(0.42 * s, sy * 0.1 * s, 0.0, seat, 0.06 * s, cloth))  # shin
    rows += [_blob(0.0, 0.0, seat + 0.33 * s, 0.13 * s, 0.19 * s, 0.28 * s, cloth),
             _blob(0.02, 0.0, seat + 0.72 * s, 0.11 * s, 0.11 * s, 0.11 * s, skin)]
    return rows


def _cyclist_rows(variant: str, rng: np.random.Generator) -> list:
    metal, cloth = _u(rng, 0.3, 0.75), REFLECTIVE * 0.95 if rng.random() < 0.08 else _u(rng, 0.08, 0.5)
    if variant == "child":
        s, r_front, r_rear, base, seat_z = _u(rng, 0.6, 0.72), _u(rng, 0.2, 0.25), 0.0, _u(rng, 0.68, 0.8), _u(rng, 0.55, 0.66)
    elif variant == "cargo":
        s, r_front, r_rear, base, seat_z = _u(rng, 0.92, 1.05), _u(rng, 0.24, 0.27), _u(rng, 0.32, 0.35), _u(rng, 1.75, 1.95), _u(rng, 0.92, 1.0)
    else:
        s, r_front, r_rear, base, seat_z = _u(rng, 0.92, 1.05), _u(rng, 0.33, 0.36), 0.0, _u(rng, 1.0, 1.1), _u(rng, 0.9, 1.0)
    r_rear = r_rear or r_front
    xf, xr = 0.5 * base, -0.5 * base
    seat_x = xr + 0.25
    bar_z = seat_z + 0.05
    bar_x = seat_x + 0.55 if variant == "cargo" else xf - 0.12  # a cargo bike steers the front wheel by a rod
    fork_top = r_front + 0.35 if variant == "cargo" else bar_z
    rows = [(rc.HCYL, (xf, 0.0, r_front, r_front, 0.022, 0.0, 0.0), 0.05), (rc.HCYL, (xr, 0.0, r_rear, r_rear, 0.022, 0.0, 0.0), 0.05),
            _box(0.5 * (seat_x + xf - 0.12), 0.0, r_rear + 0.05, r_rear + 0.2, 0.5 * (xf - 0.12 - seat_x), 0.025, metal),  # frame
            _box(xf - 0.12, 0.0, r_front, fork_top, 0.025, 0.025, metal),
            _box(bar_x, 0.0, bar_z - 0.02, bar_z + 0.02, 0.025, _u(rng, 0.25, 0.32) * max(s, 0.8), metal)]
    if variant == "cargo":  # the box sits low between the front wheel and the rider, the bar's column behind it
        rows.append(_box(0.5 * (xf - r_front - 0.05 + seat_x + 0.65), 0.0, 0.2, _u(rng, 0.6, 0.75), 0.5 * (xf - r_front - 0.05 - seat_x - 0.65),
                         _u(rng, 0.27, 0.32), _u(rng, 0.15, 0.6)))
        rows.append(_box(bar_x, 0.0, r_rear + 0.1, bar_z, 0.02, 0.02, metal))
    hips = seat_x + 0.05
    rows += [_vcyl(hips + 0.1 * s, sy * 0.11 * s, r_rear, seat_z, 0.06 * s, cloth) for sy in (1.0, -1.0)]
    rows.append(_blob(hips + 0.12 * s, 0.0, seat_z + 0.3 * s, 0.2 * s, 0.17 * s, 0.27 * s, cloth))
    reach = 0.5 * (bar_x - hips - 0.2 * s)
    if reach > 0.03:
        rows += [_box(hips + 0.2 * s + reach, sy * 0.17 * s, seat_z + 0.26 * s, seat_z + 0.34 * s, reach, 0.035, cloth) for sy in (1.0, -1.0)]
    head = 0.11 * np.sqrt(s)
    rows.append(_blob(hips + 0.22 * s, 0.0, seat_z + 0.62 * s, head, head, head, 0.6 if rng.random() < 0.5 else 0.3))
    return rows


def object_shape(label: str, rng: np.random.Generator) -> tuple[Shape, np.ndarray, str]:
    """A labelled road user of the yard world: (shape in its box frame, box dims, variant). ``label`` is a
    class or ``Van`` (Person_sitting: :func:`sitting_shape`, it needs a bench)."""
    if label == "Van":
        dims = vehicle_size("Van", rng)
        return vehicle_shape("Van", dims, rng), dims, "van"
    table, build = {"Car": (CAR_VARIANTS, _car_rows), "Pedestrian": (PEDESTRIAN_VARIANTS, _pedestrian_rows),
                    "Cyclist": (CYCLIST_VARIANTS, _cyclist_rows)}[label]
    variant = _pick(rng, table)
    return (*labelled(build(variant, rng)), variant)


# ---------------------------------------------------------------- clutter


def plant_rows(x, y, z0, rx, ry, rz, n, rng, radius=(0.15, 0.35), inten=(0.04, 0.1)) -> list:
    """A porous plant: ``n`` small ellipsoids scattered through the ellipsoid of semi-axes
    (rx, ry, rz) centred ``rz`` above ``z0`` - shrubs, hedges' surfaces and tree canopies."""
    rows = []
    for _ in range(int(n)):
        d = rng.normal(size=3)
        d *= rng.uniform(0.0, 1.0) ** (1 / 3) / max(np.linalg.norm(d), 1e-9)
        r = _u(rng, *radius)
        b, c = r * _u(rng, 0.7, 1.0), r * _u(rng, 0.6, 1.0)
        rows.append(_blob(x + d[0] * rx, y + d[1] * ry, max(z0 + rz + d[2] * rz, c), r, b, c, _u(rng, *inten)))  # not below the ground
    return rows


def _furniture(kind: str, rng: np.random.Generator) -> list:
    if kind == "bollard":
        r, h = _u(rng, 0.07, 0.11), _u(rng, 0.8, 1.05)
        return [_vcyl(0.0, 0.0, 0.0, h, r, _u(rng, 0.3, 0.5)), _vcyl(0.0, 0.0, h - 0.2, h - 0.12, r + 0.006, REFLECTIVE)]
    if kind == "trolley":  # a wire basket: rails, so rays pass between them
        L, W, top = _u(rng, 0.85, 1.0), _u(rng, 0.5, 0.6), _u(rng, 0.95, 1.05)
        chrome = _u(rng, 0.5, 0.7)
        rows = [_box(0.0, 0.0, 0.08, 0.12, 0.45 * L, 0.4 * W, chrome), _box(-0.5 * L, 0.0, top, top + 0.03, 0.02, 0.5 * W, 0.3)]
        rows += [_vcyl(sx * 0.42 * L, sy * 0.4 * W, 0.0, 0.1, 0.05, 0.1) for sx in (1, -1) for sy in (1, -1)]
        for z in np.linspace(0.45, top - 0.05, 5):
            rows += [_box(0.0, sy * 0.5 * W, z, z + 0.015, 0.5 * L - 0.02, 0.008, chrome) for sy in (1, -1)]
            rows += [_box(sx * 0.5 * L, 0.0, z, z + 0.015, 0.008, 0.5 * W - 0.02, chrome) for sx in (1, -1)]
        rows += [_box(sx * 0.48 * L, sy * 0.48 * W, 0.12, top, 0.012, 0.012, chrome) for sx in (1, -1) for sy in (1, -1)]
        return rows
    if kind == "bench":  # facing +x, the seat along y
        L, wood = _u(rng, 1.5, 1.9), _u(rng, 0.2, 0.45)
        rows = [_box(0.0, 0.0, 0.42, 0.46, 0.22, 0.5 * L, wood), _box(-0.25, 0.0, 0.52, 0.9, 0.02, 0.5 * L, wood)]
        return rows + [_box(0.0, sy * (0.5 * L - 0.1), 0.0, 0.42, 0.24, 0.03, 0.35) for sy in (1, -1)]
    if kind == "cone":
        h = _u(rng, 0.5, 0.75)
        orange = _u(rng, 0.35, 0.5)
        return [_box(0.0, 0.0, 0.0, 0.03, 0.18, 0.18, 0.2), _vcyl(0.0, 0.0, 0.03, 0.4 * h, 0.13, orange),
                _vcyl(0.0, 0.0, 0.4 * h, 0.7 * h, 0.095, REFLECTIVE), _vcyl(0.0, 0.0, 0.7 * h, h, 0.06, orange)]
    if kind == "a_frame":  # two boards leaning together, stepped
        h = _u(rng, 0.9, 1.1)
        rows = []
        for k in range(4):
            off = 0.3 * (1 - k / 4)
            rows += [_box(sx * off, 0.0, k * h / 4, (k + 1) * h / 4, 0.012, 0.3, REFLECTIVE if sx > 0 else 0.5) for sx in (1, -1)]
        return rows
    if kind == "reflective_sign":  # a street-name plate or a round sign facing the road (+x)
        h = _u(rng, 2.2, 2.7)
        rows = [_vcyl(0.0, 0.0, 0.0, h, 0.035, 0.45)]
        if rng.random() < 0.5:
            rows.append(_box(0.05, 0.0, h - 0.22, h, 0.012, _u(rng, 0.35, 0.5), REFLECTIVE))
        else:
            r = _u(rng, 0.28, 0.35)
            rows.append((rc.HCYL, (0.05, 0.0, h - r, r, 0.012, 0.0, np.pi / 2), REFLECTIVE))
        return rows
    if kind == "hoop":  # a basketball hoop on a post
        h = _u(rng, 2.9, 3.1)
        return [_vcyl(0.0, 0.0, 0.0, h + 0.5, 0.06, 0.4), _box(0.1, 0.0, h, h + 0.8, 0.03, 0.55, 0.75),
                _box(0.45, 0.0, h + 0.02, h + 0.05, 0.23, 0.23, 0.5)]
    raise AssertionError(kind)


def _large(kind: str, rng: np.random.Generator) -> list:
    if kind == "utility_trailer":  # a low open bed on two wheels and a drawbar (heading +x)
        L, W, bed = _u(rng, 2.0, 2.7), _u(rng, 1.25, 1.6), _u(rng, 0.45, 0.55)
        paint = _u(rng, 0.2, 0.6)
        rows = [_box(0.0, 0.0, bed, bed + 0.05, 0.5 * L, 0.5 * W, paint), _box(0.5 * L + 0.55, 0.0, bed - 0.05, bed + 0.03, 0.55, 0.04, 0.3)]
        rows += [_box(0.0, sy * (0.5 * W - 0.02), bed, bed + 0.35, 0.5 * L, 0.02, paint) for sy in (1, -1)]
        rows += [_box(sx * (0.5 * L - 0.02), 0.0, bed, bed + 0.35, 0.02, 0.5 * W, paint) for sx in (1, -1)]
        return rows + [(rc.HCYL, (0.0, sy * (0.5 * W + 0.1), 0.26, 0.26, 0.08, 0.0, 0.0), 0.04) for sy in (1, -1)]
    if kind == "caravan":
        L, W, H = _u(rng, 4.0, 6.0), _u(rng, 2.1, 2.3), _u(rng, 2.3, 2.7)
        rows = [_box(0.0, 0.0, 0.4, H, 0.5 * L, 0.5 * W, _u(rng, 0.7, 0.85)), _box(0.5 * L + 0.6, 0.0, 0.35, 0.45, 0.6, 0.05, 0.3)]
        rows += [_box(_u(rng, -0.3, 0.3) * L, sy * (0.5 * W + 0.01), 1.2, 1.8, 0.5, 0.01, 0.06) for sy in (1, -1)]  # windows
        return rows + [(rc.HCYL, (0.0, sy * (0.5 * W - 0.15), 0.3, 0.3, 0.1, 0.0, 0.0), 0.04) for sy in (1, -1)]
    if kind == "skip_bin":
        L, W, H = _u(rng, 3.0, 3.8), _u(rng, 1.6, 1.8), _u(rng, 1.0, 1.3)
        paint = _u(rng, 0.3, 0.55)
        rows = [_box(0.0, 0.0, 0.0, H, 0.5 * L - 0.2, 0.5 * W, paint), _box(0.0, 0.0, H - 0.08, H, 0.5 * L, 0.5 * W + 0.04, paint)]
        return rows + plant_rows(0.0, 0.0, H - 0.3, 0.35 * L, 0.3 * W, 0.2, 6, rng, (0.2, 0.4), (0.15, 0.35))  # rubble
    if kind == "container":  # a corrugated shipping container
        L, W, H = 6.06, 2.44, 2.59
        paint = _u(rng, 0.35, 0.7)
        rows = [_box(0.0, 0.0, 0.0, H, 0.5 * L, 0.5 * W - 0.03, paint)]
        for x in np.linspace(-0.5 * L + 0.15, 0.5 * L - 0.15, 20):
            rows += [_box(x, sy * (0.5 * W - 0.015), 0.05, H - 0.05, 0.05, 0.015, paint) for sy in (1, -1)]
        return rows
    if kind == "trampoline":  # a dark mat on legs in a ring of net poles
        r, mat = _u(rng, 1.5, 2.2), _u(rng, 0.75, 0.9)
        rows = [_vcyl(0.0, 0.0, mat - 0.03, mat, r, 0.05)]
        for a in np.linspace(0.0, 2 * np.pi, 7)[:-1]:
            rows.append(_vcyl(r * np.cos(a), r * np.sin(a), 0.0, mat + 1.8, 0.025, 0.5))
        return rows
    raise AssertionError(kind)


def clutter_shape(kind: str, rng: np.random.Generator) -> tuple[Shape, np.ndarray]:
    """Unlabeled clutter of ``kind`` (:data:`FURNITURE_KINDS`, :data:`LARGE_KINDS`, ``shrub`` or
    ``tree``), ground at the bottom of its dims: (shape, dims)."""
    if kind in FURNITURE_KINDS:
        return grounded(_furniture(kind, rng))
    if kind in LARGE_KINDS:
        return grounded(_large(kind, rng))
    if kind == "shrub":
        rx, rz = _u(rng, 0.4, 0.9), _u(rng, 0.4, 0.75)
        return grounded(plant_rows(0.0, 0.0, 0.0, rx, rx * _u(rng, 0.7, 1.0), rz, int(12 * rx + 6), rng))
    if kind == "tree":  # the trunk, and a porous canopy well above the pavement (it overhangs)
        trunk, cr = _u(rng, 2.6, 4.0), _u(rng, 2.2, 4.2)
        rows = [_vcyl(0.0, 0.0, 0.0, trunk + 0.8, _u(rng, 0.12, 0.3), 0.25)]
        rows += plant_rows(0.0, 0.0, trunk, cr, cr * _u(rng, 0.8, 1.0), 0.7 * cr, int(6 * cr + 10), rng, (0.45, 1.0), (0.05, 0.12))
        return grounded(rows, keep_xy=True)
    raise AssertionError(kind)
