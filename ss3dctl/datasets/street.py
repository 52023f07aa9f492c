"""The harder synthetic street (``ss3dctl synth --world street``; counts in :data:`~ss3dctl.datasets.world.WORLDS`).

On top of the kind world's layout, buildings and large clutter (:mod:`ss3dctl.datasets.synth`), a
street sequence holds:

- Car, Pedestrian and Cyclist as in the kind world; a share ``far`` of them placed far ahead (few
  points), and in a share ``crowded`` of sequences many more of them (about 30 objects a scene).
- Parked rows: a side with a parking strip is lined (chance ``parked_row``) with cars and vans
  bumper to bumper, which hide much of the sidewalk behind them.
- Ignored road users Van, Truck and Bus with their own shapes, written as labels of their own name;
  synth gives every label outside the classes difficulty -1 (KITTI's ignored classes).
- Unlabeled confusers, each with its own shape: parked bicycles (alone or in racks, no rider: KITTI
  labels no parked bike), bicycles walked or held by a pedestrian (the person is a labelled
  Pedestrian, the bicycle is not), and pedestrian-sized clutter: short poles and parking meters, sign
  posts, tree trunks, bins, mailboxes.

Unlabeled things are ``_Object`` s in ``_Street.unlabeled`` (label = the confuser kind), scanned as
clutter (owner -1); synth's summary counts those in the evaluated field of view per kind.
"""

from __future__ import annotations

import numpy as np

from ss3dctl.datasets import raycast as rc
from ss3dctl.datasets.kind_street import _footprint, _Layout, _Object, _Placer, _sample_object, _track
from ss3dctl.datasets.shapes import LABEL_PAD, Shape, class_shape, sample_size
from ss3dctl.tables.common import CLASSES

__all__ = ["CONFUSER_KINDS", "IGNORED_LABELS", "SMALL_CLUTTER_KINDS", "bicycle_shape", "small_clutter_shape", "street_objects", "vehicle_shape"]

IGNORED_LABELS = ("Van", "Truck", "Bus")
SMALL_CLUTTER_KINDS = ("pole", "sign_post", "tree_trunk", "bin", "mailbox")
SMALL_CLUTTER_P = (0.25, 0.2, 0.2, 0.2, 0.15)
CONFUSER_KINDS = ("parked_bicycle", "walked_bicycle") + SMALL_CLUTTER_KINDS
# Sizes of the ignored road users: mean and std of (length, width, height), clipped to +-2.5 std.
VEHICLE_MEAN = {"Van": (5.0, 2.0, 2.2), "Truck": (8.0, 2.45, 3.2), "Bus": (11.5, 2.55, 3.1)}
VEHICLE_STD = {"Van": (0.4, 0.08, 0.2), "Truck": (1.2, 0.08, 0.25), "Bus": (0.8, 0.04, 0.1)}
# Where a far object starts along the road (road frame x): beyond most of the labelled objects,
# still inside the evaluated range (KITTI's moderate needs > 25 px of image height).
FAR_X = {"Car": (35.0, 48.0), "Pedestrian": (26.0, 40.0), "Cyclist": (28.0, 42.0)}
# Road-frame x where sidewalk things stand: clutter along the whole scanned street, people (with
# their bicycles) where they can still be labelled.
CLUTTER_X = (-10.0, 75.0)
WALKER_X = (0.0, 42.0)
_P_RACK_ACROSS = 0.6  # parked bicycles stand across the sidewalk (a rack) rather than along it
_P_VAN_IN_ROW = 0.12
_P_ROW_GAP = 0.12


def _u(rng: np.random.Generator, a: float, b: float) -> float:
    return float(rng.uniform(a, b))


# ---------------------------------------------------------------- shapes


def _vehicle_rows(label: str, l: float, w: float, h: float, rng: np.random.Generator) -> list:
    paint = _u(rng, 0.25, 0.7)
    z0 = -0.5 * h
    rows = []
    if label == "Van":
        clear = _u(rng, 0.16, 0.22)
        wheel_r = min(_u(rng, 0.3, 0.36), 0.45 * clear + 0.2)
        hood = _u(rng, 0.12, 0.2) * l
        belt = _u(rng, 0.48, 0.56) * h
        rows += [(rc.BOX, (0.0, 0.0, z0 + 0.5 * (clear + belt), 0.5 * l, 0.5 * w, 0.5 * (belt - clear), 0.0), paint),
                 (rc.BOX, (-0.5 * hood, 0.0, z0 + 0.5 * (belt + h), 0.5 * (l - hood), 0.5 * w, 0.5 * (h - belt), 0.0), paint),
                 # Windscreen: a dark strip at the front of the upper body.
                 (rc.BOX, (0.5 * l - hood - 0.05, 0.0, z0 + 0.5 * (belt + 0.85 * h), 0.05, 0.45 * w, 0.5 * (0.85 * h - belt), 0.0), 0.08)]
        axles = (0.5 * l - 0.18 * l, -(0.5 * l - 0.2 * l))
    elif label == "Truck":
        clear = _u(rng, 0.35, 0.5)
        wheel_r = _u(rng, 0.45, 0.52)
        cab = _u(rng, 1.9, 2.4)
        cab_h = _u(rng, 0.78, 0.92) * h
        rows += [(rc.BOX, (0.5 * l - 0.5 * cab, 0.0, z0 + 0.5 * (clear + cab_h), 0.5 * cab, 0.5 * w, 0.5 * (cab_h - clear), 0.0), paint),
                 (rc.BOX, (-0.5 * cab - 0.15, 0.0, z0 + 0.5 * (clear + 0.35 + h), 0.5 * (l - cab - 0.3), 0.5 * w, 0.5 * (h - clear - 0.35), 0.0),
                  _u(rng, 0.3, 0.8)),
                 (rc.BOX, (0.0, 0.0, z0 + clear + 0.15, 0.5 * l - 0.1, 0.3, 0.15, 0.0), 0.1)]  # chassis
        axles = (0.5 * l - 0.55 * cab, -(0.5 * l - 1.2), -(0.5 * l - 2.4))
    else:  # Bus
        clear = _u(rng, 0.28, 0.36)
        wheel_r = _u(rng, 0.46, 0.52)
        rows += [(rc.BOX, (0.0, 0.0, z0 + 0.5 * (clear + h), 0.5 * l, 0.5 * w - 0.03, 0.5 * (h - clear), 0.0), paint),
                 # Window band (full width: it is what the rays meet between 1.1 m and 2.6 m).
                 (rc.BOX, (0.05, 0.0, z0 + 0.5 * (0.38 * h + 0.84 * h), 0.5 * l - 0.1, 0.5 * w, 0.5 * (0.84 - 0.38) * h, 0.0), 0.07)]
        axles = (0.5 * l - 2.6, -(0.5 * l - 3.2))
    wheel_r = min(wheel_r, 0.5 * h)
    for ax in axles:
        for sy in (1.0, -1.0):
            rows.append((rc.HCYL, (ax, sy * (0.5 * w - 0.15), z0 + wheel_r, wheel_r, 0.14, 0.0, 0.0), 0.04))
    return rows


def vehicle_shape(label: str, dims, rng: np.random.Generator) -> Shape:
    """A Van, Truck or Bus whose label box has size ``dims``: the geometry fills the box less
    :data:`~ss3dctl.datasets.shapes.LABEL_PAD`, as :func:`~ss3dctl.datasets.shapes.class_shape`."""
    l, w, h = (float(v) for v in dims)
    shape = Shape.build(_vehicle_rows(label, l - 2 * LABEL_PAD, w - 2 * LABEL_PAD, h - LABEL_PAD, rng))
    shape.params[:, 2] -= 0.5 * LABEL_PAD
    return shape


def vehicle_size(label: str, rng: np.random.Generator) -> np.ndarray:
    z = np.clip(rng.standard_normal(3), -2.5, 2.5)
    return np.asarray(VEHICLE_MEAN[label]) + np.asarray(VEHICLE_STD[label]) * z


def _grounded(rows: list) -> tuple[Shape, np.ndarray]:
    """A shape given with its ground at z = 0, recentred to half its height: (shape, dims (l, w, h))."""
    shape = Shape.build(rows)
    b = shape.bounds()
    shape.params[:, 2] -= 0.5 * b[5]
    return shape, np.array([b[3] - b[0], b[4] - b[1], b[5]])


def bicycle_shape(rng: np.random.Generator) -> tuple[Shape, np.ndarray]:
    """A bicycle without rider (own frame, +x forward): two thin wheel discs, frame tubes, seat post
    and saddle, stem and handlebar, sometimes a basket or a rear rack. Returns (shape, dims)."""
    metal = _u(rng, 0.35, 0.75)
    l = _u(rng, 1.6, 1.8)
    bar_w = _u(rng, 0.45, 0.62)
    top = _u(rng, 0.95, 1.1)
    wheel_r = _u(rng, 0.3, 0.35)
    wx = 0.5 * l - wheel_r
    seat_x, stem_x = -0.15 * l, wx - 0.12
    rows = [
        (rc.HCYL, (wx, 0.0, wheel_r, wheel_r, 0.02, 0.0, 0.0), 0.05),
        (rc.HCYL, (-wx, 0.0, wheel_r, wheel_r, 0.02, 0.0, 0.0), 0.05),
        (rc.BOX, (0.5 * (seat_x + stem_x), 0.0, wheel_r + 0.32, 0.5 * (stem_x - seat_x), 0.02, 0.02, 0.0), metal),  # top tube
        (rc.BOX, (0.0, 0.0, wheel_r + 0.08, 0.55 * wx, 0.025, 0.03, 0.0), metal),  # down tube / chain stay
        (rc.VCYL, (seat_x, 0.0, 0.5 * (wheel_r + top - 0.08), 0.018, 0.018, 0.5 * (top - 0.08 - wheel_r), 0.0), metal),
        (rc.BOX, (seat_x - 0.03, 0.0, top - 0.06, 0.13, 0.07, 0.03, 0.0), 0.1),  # saddle
        (rc.VCYL, (stem_x, 0.0, 0.5 * (wheel_r + top), 0.02, 0.02, 0.5 * (top - wheel_r), 0.0), metal),
        (rc.BOX, (stem_x, 0.0, top - 0.02, 0.025, 0.5 * bar_w, 0.02, 0.0), metal),  # handlebar
    ]
    extra = rng.random()
    if extra < 0.25:
        rows.append((rc.BOX, (wx, 0.0, wheel_r + 0.5, 0.16, 0.17, 0.12, 0.0), _u(rng, 0.2, 0.5)))  # basket
    elif extra < 0.45:
        rows.append((rc.BOX, (-wx + 0.05, 0.0, 2 * wheel_r + 0.08, 0.22, 0.09, 0.02, 0.0), metal))  # rear rack
    return _grounded(rows)


def small_clutter_shape(kind: str, rng: np.random.Generator) -> tuple[Shape, np.ndarray]:
    """Pedestrian-sized unlabeled clutter of ``kind`` (one of :data:`SMALL_CLUTTER_KINDS`), ground at
    the box bottom: (shape, dims)."""
    rows: list = []
    if kind == "pole":  # bollard, short pole or parking meter
        r, h = _u(rng, 0.05, 0.12), _u(rng, 0.9, 2.2)
        rows.append((rc.VCYL, (0.0, 0.0, 0.5 * h, r, r, 0.5 * h, 0.0), _u(rng, 0.3, 0.8)))
        if rng.random() < 0.35:
            rows.append((rc.BOX, (0.0, 0.0, h + 0.18, 0.1, 0.08, 0.18, 0.0), _u(rng, 0.3, 0.6)))
    elif kind == "sign_post":
        h = _u(rng, 1.8, 2.5)
        a, b = _u(rng, 0.18, 0.35), _u(rng, 0.18, 0.35)
        rows.append((rc.VCYL, (0.0, 0.0, 0.5 * h, 0.035, 0.035, 0.5 * h, 0.0), 0.5))
        rows.append((rc.BOX, (0.04, 0.0, h - b, 0.012, a, b, 0.0), 0.9))
        if rng.random() < 0.3:
            rows.append((rc.BOX, (0.04, 0.0, h - 2.5 * b - 0.05, 0.012, a, 0.5 * b, 0.0), 0.85))
    elif kind == "tree_trunk":
        r, h = _u(rng, 0.1, 0.25), _u(rng, 2.0, 3.2)
        rows.append((rc.VCYL, (0.0, 0.0, 0.5 * h, r, r, 0.5 * h, 0.0), 0.25))
        if rng.random() < 0.5:  # a crown well above head height
            c = _u(rng, 0.8, 1.6)
            rows.append((rc.ELLIPSOID, (0.0, 0.0, h + 0.7 * c, c, c, c, 0.0), 0.18))
    elif kind == "bin":
        h = _u(rng, 0.85, 1.25)
        if rng.random() < 0.5:
            r = _u(rng, 0.22, 0.35)
            rows += [(rc.VCYL, (0.0, 0.0, 0.5 * h, r, r, 0.5 * h, 0.0), _u(rng, 0.2, 0.5)),
                     (rc.ELLIPSOID, (0.0, 0.0, h, r + 0.02, r + 0.02, 0.08, 0.0), 0.3)]
        else:  # wheelie bin
            a, b = _u(rng, 0.25, 0.38), _u(rng, 0.25, 0.35)
            rows += [(rc.BOX, (0.0, 0.0, 0.5 * h, a, b, 0.5 * h, 0.0), _u(rng, 0.2, 0.5)),
                     (rc.BOX, (0.02, 0.0, h + 0.02, a + 0.03, b + 0.02, 0.02, 0.0), 0.3)]
    elif kind == "mailbox":
        if rng.random() < 0.5:  # pillar box
            r, h = _u(rng, 0.22, 0.3), _u(rng, 1.2, 1.6)
            rows += [(rc.VCYL, (0.0, 0.0, 0.5 * h, r, r, 0.5 * h, 0.0), _u(rng, 0.4, 0.7)),
                     (rc.ELLIPSOID, (0.0, 0.0, h, r + 0.02, r + 0.02, 0.12, 0.0), 0.5)]
        else:  # box on a post
            post = _u(rng, 0.9, 1.1)
            rows += [(rc.VCYL, (0.0, 0.0, 0.5 * post, 0.04, 0.04, 0.5 * post, 0.0), 0.4),
                     (rc.BOX, (0.0, 0.0, post + 0.15, 0.25, 0.14, 0.15, 0.0), _u(rng, 0.3, 0.7))]
    else:
        raise AssertionError(kind)
    return _grounded(rows)


# ---------------------------------------------------------------- placement


def _static(x: float, y: float, heading: float, frames: int) -> np.ndarray:
    return _track(x, y, heading, 0.0, frames)


def _fits(placer: _Placer, tracks_dims, margin: float) -> bool:
    """All of several things (tracks (F, 3) with footprint sizes) fit; on success they are placed."""
    fps = [np.stack([_footprint(t[0], t[1], l, w, t[2]) for t in track]) for track, (l, w) in tracks_dims]
    if not all(placer.fits(fp, margin) for fp in fps):
        return False
    for fp in fps:
        placer.add(fp)
    return True


def _parked_rows(world, layout: _Layout, rng, placer, frames: int, always: bool) -> list[_Object]:
    """Cars and vans bumper to bumper along the parking strips."""
    out: list[_Object] = []
    for side, s in enumerate((-1, 1)):
        if not layout.parking[side] or not (always or rng.random() < world.parked_row):
            continue
        edge, curb, _ = layout.side(s)
        x, end = _u(rng, -8.0, 8.0), _u(rng, 30.0, 50.0)
        facing = 0.0 if rng.random() < 0.5 else np.pi
        while x < end:
            if rng.random() < _P_ROW_GAP:
                x += _u(rng, 2.0, 6.0)
                continue
            label = "Van" if rng.random() < _P_VAN_IN_ROW else "Car"
            dims = vehicle_size(label, rng) if label == "Van" else sample_size(label, rng)
            track = _static(x + 0.5 * dims[0], 0.5 * (edge + curb) + float(rng.normal(0.0, 0.08)),
                            facing + float(rng.normal(0.0, 0.03)), frames)
            if _fits(placer, [(track, dims[:2])], 0.1):
                shape = vehicle_shape(label, dims, rng) if label == "Van" else class_shape(label, dims, rng)
                out.append(_Object(label, dims, shape, track))
            x += float(dims[0]) + _u(rng, 0.5, 1.8)
    return out


def _road_users(label: str, n: int, world, layout, config, rng, placer) -> list[_Object]:
    """``n`` objects of ``label`` (a class or an ignored road user), placed as synth places its
    classes; a share ``world.far`` of the classes far ahead."""
    out: list[_Object] = []
    base = label if label in CLASSES else "Car"
    for _ in range(n):
        dims = sample_size(label, rng) if label in CLASSES else vehicle_size(label, rng)
        for _attempt in range(20):
            track, headway = _sample_object(base, layout, config, rng)
            if label in CLASSES and rng.random() < world.far:
                track = track.copy()
                track[:, 0] += _u(rng, *FAR_X[label]) - track[0, 0]
            if _fits(placer, [(track, (dims[0] + 2.0 * headway, dims[1]))], 0.25 if base == "Car" else 0.15):
                shape = class_shape(label, dims, rng) if label in CLASSES else vehicle_shape(label, dims, rng)
                out.append(_Object(label, dims, shape, track))
                break
    return out


def _sidewalk_spot(layout: _Layout, rng, near_curb: bool, x_range=CLUTTER_X):
    s = int(rng.choice([-1, 1]))
    _, curb, walk = layout.side(s)
    width = abs(walk[1] - walk[0])
    y = curb + s * (_u(rng, 0.3, 0.9) if near_curb else _u(rng, 0.4, max(0.5, width - 0.4)))
    return s, _u(rng, *x_range), y


def _parked_bicycles(n: int, layout, rng, placer, frames: int) -> list[_Object]:
    out: list[_Object] = []
    while len(out) < n:
        group = int(min(rng.integers(1, 5), n - len(out)))
        s, x, y = _sidewalk_spot(layout, rng, near_curb=rng.random() < 0.6)
        across = rng.random() < _P_RACK_ACROSS
        heading = (s * np.pi / 2 if across else 0.0) + (np.pi if rng.random() < 0.5 else 0.0)
        step = _u(rng, 0.6, 0.8) if across else _u(rng, 1.9, 2.3)
        placed = 0
        for k in range(group):
            shape, dims = bicycle_shape(rng)
            track = _static(x + k * step, y, heading + float(rng.normal(0.0, 0.08)), frames)
            if _fits(placer, [(track, dims[:2])], 0.05):
                out.append(_Object("parked_bicycle", dims, shape, track))
                placed += 1
        if placed == 0 and rng.random() < 0.3:  # a crowded street: give up on the rest
            break
    return out


def _bike_walkers(n: int, layout, rng, placer, frames: int) -> tuple[list[_Object], list[_Object]]:
    """Pedestrians walking a bicycle or standing beside one: (pedestrians, their bicycles)."""
    people, bikes = [], []
    for _ in range(n):
        dims = sample_size("Pedestrian", rng)
        bike, bike_dims = bicycle_shape(rng)
        for _attempt in range(10):
            s, x, y = _sidewalk_spot(layout, rng, near_curb=False, x_range=WALKER_X)
            if rng.random() < 0.6:  # walking along the sidewalk, the bicycle at the hand
                heading = (0.0 if rng.random() < 0.5 else np.pi) + float(rng.normal(0.0, 0.1))
                speed = _u(rng, 0.08, 0.14)
            else:
                heading, speed = _u(rng, -np.pi, np.pi), 0.0
            side = 1.0 if rng.random() < 0.5 else -1.0
            lateral = side * (0.5 * dims[1] + 0.5 * bike_dims[1] + _u(rng, 0.05, 0.2))
            ahead = _u(rng, -0.2, 0.4)
            c, si = np.cos(heading), np.sin(heading)
            person = _track(x, y, heading, speed, frames)
            cycle = _track(x + ahead * c - lateral * si, y + ahead * si + lateral * c, heading, speed, frames)
            if _fits(placer, [(person, dims[:2]), (cycle, bike_dims[:2])], 0.15):
                people.append(_Object("Pedestrian", dims, class_shape("Pedestrian", dims, rng), person))
                bikes.append(_Object("walked_bicycle", bike_dims, bike, cycle))
                break
    return people, bikes


def _small_clutter(n: int, layout, rng, placer, frames: int) -> list[_Object]:
    out: list[_Object] = []
    for k in rng.choice(len(SMALL_CLUTTER_KINDS), size=n, p=SMALL_CLUTTER_P):
        kind = SMALL_CLUTTER_KINDS[int(k)]
        shape, dims = small_clutter_shape(kind, rng)
        for _attempt in range(8):
            s, x, y = _sidewalk_spot(layout, rng, near_curb=kind != "bin")
            track = _static(x, y, -s * np.pi / 2 + float(rng.normal(0.0, 0.1)), frames)
            if _fits(placer, [(track, dims[:2])], 0.2):
                out.append(_Object(kind, dims, shape, track))
                break
    return out


def _count(rng, pair) -> int:
    return int(rng.integers(int(pair[0]), int(pair[1]) + 1))


def street_objects(config, layout: _Layout, rng: np.random.Generator, placer: _Placer):
    """The objects of one street sequence after synth has laid out the road, buildings and large
    clutter: (labelled objects incl. ignored road users, unlabeled confusers, crowded)."""
    world = config.world
    frames = int(config.frames_per_sequence)
    crowded = bool(rng.random() < world.crowded)
    objects = _parked_rows(world, layout, rng, placer, frames, always=crowded)
    ranges = {"Car": world.crowded_cars, "Pedestrian": world.crowded_pedestrians, "Cyclist": world.crowded_cyclists} if crowded else \
        {"Car": world.cars, "Pedestrian": world.pedestrians, "Cyclist": world.cyclists}
    for label in CLASSES:
        objects += _road_users(label, _count(rng, ranges[label]), world, layout, config, rng, placer)
    for label, pair in zip(IGNORED_LABELS, (world.vans, world.trucks, world.buses)):
        objects += _road_users(label, _count(rng, pair), world, layout, config, rng, placer)
    people, walked = _bike_walkers(_count(rng, world.bike_walkers), layout, rng, placer, frames)
    objects += people
    unlabeled = _parked_bicycles(_count(rng, world.parked_bicycles), layout, rng, placer, frames)
    unlabeled += walked + _small_clutter(_count(rng, world.small_clutter), layout, rng, placer, frames)
    return objects, unlabeled, crowded
