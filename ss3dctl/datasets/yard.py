"""The yard world (``ss3dctl synth --world yard | yard-crowded``): a suburban street, made to differ
from the street world (:mod:`ss3dctl.datasets.street`) where a detector or a miner could notice.

Layout (road frame: +x along the road, the ego lane centred at y = 0, right-hand traffic): one lane
a direction (sometimes two), a dashed centre line or none, kerbside parking, a grass verge with
street trees whose canopies overhang the road, a sidewalk, then lots: front yards behind a hedge
(porous: a core and scattered leaves), a picket fence, a low wall or nothing, a driveway through
each boundary, and a house (stepped roof, dark windows, sometimes a garage); some lots are
building sites with a container.

Objects (shapes in :mod:`ss3dctl.datasets.yard_shapes`): Car, Pedestrian and Cyclist in their own
variants, placed in lanes, along the kerb (rows bumper to bumper in a share ``parked_row`` of
sides), in driveways, on sidewalks and verges, crossing anywhere, in front yards (children);
pedestrians pushing shopping trolleys (``pushers``; the trolley is unlabeled); Van (difficulty -1,
KITTI's neighbour of Car) in traffic and parked; Person_sitting (difficulty -1, the neighbour of
Pedestrian) on benches (``sitting``); a share ``far`` of the classes far ahead. A crowded sequence
(share ``crowded``) draws the ``crowded_*`` counts. Each class object drawn gets up to
:data:`_ATTEMPTS` placements (other modes, other spots), so a scene holds the drawn count unless
the street is full; up to half the Cars drawn go into the parked rows.

Unlabeled (scanned as clutter, counted per kind in synth's summary): street furniture
(``small_clutter``: bollards with reflective bands, shopping trolleys, benches, traffic cones,
A-frame boards, reflective signs, basketball hoops), large clutter (``clutter``: utility trailers,
caravans, skip bins, containers, trampolines), shrubs and trees. Where the street world places
objects ahead in bands fitted to the KITTI split of difficulties, this world has its own bands
(:data:`_X_BANDS`); nothing here was chosen by looking at what the mining steps do.
"""

from __future__ import annotations

import numpy as np

from ss3dctl.datasets.kind_street import _ego_track, _footprint, _Object, _Placer, _Street, _street_end, _track
from ss3dctl.datasets.street import _count, _fits, _static
from ss3dctl.datasets.yard_shapes import (FURNITURE_KINDS, FURNITURE_P, LARGE_KINDS, LARGE_P, _blob, _box, _u, clutter_shape,
                                          object_shape, sitting_shape)
from ss3dctl.tables.common import CLASSES

__all__ = ["IGNORED_LABELS", "UNLABELED_KINDS", "yard_street"]

IGNORED_LABELS = ("Van", "Person_sitting")
UNLABELED_KINDS = FURNITURE_KINDS + LARGE_KINDS + ("shrub", "tree")
_ATTEMPTS = 40
_P_BEHIND = 0.03
_X_BANDS = {"Car": ((4.0, 25.0, 0.45), (25.0, 45.0, 0.4), (45.0, 60.0, 0.15)),
            "Pedestrian": ((5.0, 18.0, 0.45), (18.0, 32.0, 0.4), (32.0, 42.0, 0.15)),
            "Cyclist": ((5.0, 20.0, 0.45), (20.0, 35.0, 0.4), (35.0, 45.0, 0.15))}
_FAR_X = {"Car": (42.0, 58.0), "Pedestrian": (30.0, 42.0), "Cyclist": (32.0, 45.0)}
_MODES = {"Car": {"lane": 0.45, "kerb": 0.35, "driveway": 0.2},
          "Pedestrian": {"walk": 0.38, "stand": 0.17, "cross": 0.12, "road": 0.1, "yard": 0.13, "driveway": 0.1},
          "Cyclist": {"lane": 0.6, "sidewalk": 0.2, "cross": 0.1, "driveway": 0.1}}
_MARGIN = {"Car": 0.25, "Pedestrian": 0.12, "Cyclist": 0.15, "Van": 0.25}
_STREET_X = (-45.0, 110.0)  # where lots, trees and clutter stand along the road


class _YardLayout:
    """Lateral layout of a suburban street; ``side`` as the street world's layout."""

    def __init__(self, rng: np.random.Generator):
        self.lane_w = _u(rng, 2.9, 3.4)
        self.lanes = 1 if rng.random() < 0.8 else 2
        self.ego_lane = 0
        self.divider = 0.5 * self.lane_w
        self.right_edge = self.divider - self.lanes * self.lane_w
        self.left_edge = self.divider + self.lanes * self.lane_w
        self.parking = (bool(rng.random() < 0.85), bool(rng.random() < 0.85))
        self.park_w = 2.2
        self.verge_w = _u(rng, 0.0, 2.5)
        self.walk_w = _u(rng, 1.4, 2.2)
        self.yard_d = (_u(rng, 4.0, 10.0), _u(rng, 4.0, 10.0))
        self.centre_line = bool(rng.random() < 0.5)

    def side(self, s: int):
        """(road edge y, kerb y, sidewalk (inner y, outer y)) of side ``s`` (-1 right, +1 left)."""
        edge = self.right_edge if s < 0 else self.left_edge
        curb = edge + s * (self.park_w if self.parking[0 if s < 0 else 1] else 0.0)
        inner = curb + s * self.verge_w
        return edge, curb, (inner, inner + s * self.walk_w)

    def facade(self, s: int) -> float:
        return self.side(s)[2][1] + s * self.yard_d[0 if s < 0 else 1]

    def lane_centre(self, s: int, k: int) -> float:
        return self.divider + s * (k + 0.5) * self.lane_w

    def stripes(self) -> np.ndarray:
        return np.array([[self.divider, 0.06, 6.0, 2.0]]) if self.centre_line else np.zeros((0, 4))


# ---------------------------------------------------------------- lots


def _hedge(rows, x0, x1, y, thick, h, rng):
    """A dense core and leaves scattered over it: rays reach into it by different depths."""
    rows.append(_box(0.5 * (x0 + x1), y, 0.0, h - 0.15, 0.5 * (x1 - x0) - 0.1, 0.5 * thick - 0.15, _u(rng, 0.04, 0.08)))
    for _ in range(int(5 * (x1 - x0) * h)):
        r = _u(rng, 0.15, 0.28)
        rows.append(_blob(_u(rng, x0, x1), y + _u(rng, -0.5, 0.5) * (thick - r), _u(rng, 0.1, h - 2 * r) + r, r, r * _u(rng, 0.7, 1.0), r,
                          _u(rng, 0.04, 0.1)))


def _boundary(rows, kind, x0, x1, y, s, rng):
    """A lot's front boundary from x0 to x1 at y; returns its footprint depth (0 for none)."""
    if kind == "hedge":
        thick, h = _u(rng, 0.6, 1.1), _u(rng, 0.8, 2.0)
        _hedge(rows, x0, x1, y + s * 0.5 * thick, thick, h, rng)
        return thick
    if kind == "picket":
        h, paint = _u(rng, 0.9, 1.2), _u(rng, 0.55, 0.75)
        for x in np.arange(x0 + 0.05, x1 - 0.05, _u(rng, 0.13, 0.16)):
            rows.append(_box(x, y, 0.0, h, 0.01, 0.04, paint))
        rows += [_box(0.5 * (x0 + x1), y + s * 0.06, z, z + 0.08, 0.5 * (x1 - x0), 0.015, paint) for z in (0.2, h - 0.3)]
        return 0.1
    if kind == "wall":
        h, brick = _u(rng, 0.4, 0.9), _u(rng, 0.25, 0.45)
        rows += [_box(0.5 * (x0 + x1), y + s * 0.15, 0.0, h, 0.5 * (x1 - x0), 0.125, brick),
                 _box(0.5 * (x0 + x1), y + s * 0.15, h, h + 0.05, 0.5 * (x1 - x0), 0.16, 0.5)]
        return 0.32
    return 0.0


def _house(rows, x0, x1, y, s, rng, placer):
    depth, h = _u(rng, 8.0, 12.0), _u(rng, 2.8, 6.5)
    wall, roof = _u(rng, 0.25, 0.55), _u(rng, 0.1, 0.3)
    yc = y + s * 0.5 * depth
    rows.append(_box(0.5 * (x0 + x1), yc, 0.0, h, 0.5 * (x1 - x0), 0.5 * depth, wall))
    for k in range(3):  # a stepped pitched roof, the ridge along the road
        rows.append(_box(0.5 * (x0 + x1), yc, h + 0.6 * k, h + 0.6 * (k + 1), 0.5 * (x1 - x0) + 0.3, 0.5 * depth + 0.3 - 1.4 * k, roof))
    for x in np.arange(x0 + 1.5, x1 - 1.5, _u(rng, 2.5, 4.0)):
        rows.append(_box(x, y - s * 0.02, 1.0, 2.2, 0.6, 0.03, 0.06))
    placer.add(_footprint(0.5 * (x0 + x1), yc, x1 - x0, depth, 0.0))


def _lots(layout: _YardLayout, rng, placer, rows) -> list[tuple[int, float]]:
    """Houses, boundaries and building sites along both sides: the driveways (side, x centre)."""
    driveways = []
    for s in (-1, 1):
        line, facade = layout.side(s)[2][1], layout.facade(s)
        x = _STREET_X[0] + _u(rng, 0.0, 10.0)
        while x < _STREET_X[1]:
            w = _u(rng, 12.0, 24.0)
            kind = str(rng.choice(["hedge", "picket", "wall", "none"], p=[0.35, 0.2, 0.2, 0.25]))
            dx = x + _u(rng, 1.5, w - 4.5)
            for a, b in ((x, dx), (dx + 3.0, x + w)):
                if b - a > 0.5:
                    d = _boundary(rows, kind, a, b, line, s, rng)
                    if d:
                        placer.add(_footprint(0.5 * (a + b), line + s * 0.5 * d, b - a, d, 0.0))
            if rng.random() < 0.85:
                _house(rows, x + _u(rng, 0.5, 2.0), x + w - _u(rng, 0.5, 2.0), facade, s, rng, placer)
            driveways.append((s, dx + 1.5))
            x += w
    return driveways


# ---------------------------------------------------------------- placement


def _pick(rng, table: dict) -> str:
    names = list(table)
    return names[int(rng.choice(len(names), p=list(table.values())))]


def _along(label: str, rng, far: float) -> float:
    if rng.random() < _P_BEHIND:
        return _u(rng, -12.0, 0.0)
    if label in _FAR_X and rng.random() < far:
        return _u(rng, *_FAR_X[label])
    lo, hi, _ = _X_BANDS[label][int(rng.choice(3, p=[b[2] for b in _X_BANDS[label]]))]
    return _u(rng, lo, hi)


def _pose(label: str, mode: str, layout: _YardLayout, driveways, rng, far: float):
    """(x, y, heading, speed, headway) of a road user of ``label`` in ``mode``."""
    s = int(rng.choice([-1, 1]))
    edge, curb, walk = layout.side(s)
    x = _along(label, rng, far)
    direction = 0.0 if s < 0 else np.pi
    either = lambda: (0.0 if rng.random() < 0.5 else np.pi) + float(rng.normal(0.0, 0.08))  # noqa: E731
    if mode == "lane":
        if label == "Cyclist":
            return x, edge - s * _u(rng, 0.5, 1.0), direction + float(rng.normal(0.0, 0.05)), _u(rng, 0.15, 0.5), 0.0
        y = layout.lane_centre(s, int(rng.integers(0, layout.lanes))) + float(rng.normal(0.0, 0.15))
        speed = _u(rng, 0.0, 1.2) if rng.random() < 0.75 else 0.0
        return x, y, direction + float(rng.normal(0.0, 0.03)), speed, _u(rng, 2.5, 8.0)
    if mode == "kerb":
        y = 0.5 * (edge + curb) if layout.parking[0 if s < 0 else 1] else edge - s * 1.0
        return x, y, either(), 0.0, 0.0
    if mode == "driveway" and driveways:
        near = [d for d in driveways if abs(d[1] - x) < 12.0] or driveways
        s, x = near[int(rng.integers(0, len(near)))]
        line, facade = layout.side(s)[2][1], layout.facade(s)
        depth = 2.6 if label == "Car" else _u(rng, 0.6, 3.0)
        y = facade - s * (depth + _u(rng, 0.2, 1.0)) if abs(facade - line) > depth + 1.5 else line + s * 0.5 * abs(facade - line)
        return x + float(rng.normal(0.0, 0.2)), y, s * np.pi / 2 + (0.0 if rng.random() < 0.5 else np.pi) + float(rng.normal(0.0, 0.1)), 0.0, 0.0
    if mode in ("walk", "stand", "sidewalk", "driveway"):
        y = walk[0] + s * _u(rng, 0.35, max(0.4, layout.walk_w - 0.35))
        moving = mode != "stand" and rng.random() < 0.8
        speed = (_u(rng, 0.06, 0.14) if label == "Pedestrian" else _u(rng, 0.1, 0.3)) if moving else 0.0
        return x, y, either() if moving else _u(rng, -np.pi, np.pi), speed, 0.0
    if mode == "cross":
        return x, _u(rng, layout.right_edge, layout.left_edge), s * np.pi / 2 + float(rng.normal(0.0, 0.25)), _u(rng, 0.06, 0.3), 0.0
    if mode == "road":  # walking in the road along the parked cars (no sidewalk taken)
        return x, edge - s * _u(rng, 0.3, 0.8), either(), _u(rng, 0.05, 0.13), 0.0
    line = walk[1]  # a front yard
    return x, line + s * _u(rng, 0.8, max(0.9, layout.yard_d[0 if s < 0 else 1] - 0.8)), _u(rng, -np.pi, np.pi), \
        (_u(rng, 0.0, 0.15) if rng.random() < 0.5 else 0.0), 0.0


def _road_users(label, n, world, layout, driveways, rng, placer, frames) -> list[_Object]:
    out = []
    for _ in range(n):
        shape, dims, _variant = object_shape(label, rng)
        for _attempt in range(_ATTEMPTS):
            mode = _pick(rng, _MODES["Car" if label == "Van" else label])
            x, y, heading, speed, headway = _pose("Car" if label == "Van" else label, mode, layout, driveways, rng, world.far)
            track = _track(x, y, heading, speed, frames)
            if _fits(placer, [(track, (dims[0] + 2.0 * headway, dims[1]))], _MARGIN[label]):
                out.append(_Object(label, dims, shape, track))
                break
    return out


def _parked_rows(n_cars: int, world, layout, rng, placer, frames) -> list[_Object]:
    """Up to ``n_cars`` Cars (and a few Vans, not counted) bumper to bumper along the kerb."""
    out: list[_Object] = []
    for side, s in enumerate((-1, 1)):
        if not layout.parking[side] or rng.random() >= world.parked_row:
            continue
        edge, curb, _ = layout.side(s)
        x, end = _u(rng, -8.0, 10.0), _u(rng, 30.0, 55.0)
        while x < end and sum(o.label == "Car" for o in out) < n_cars:
            if rng.random() < 0.15:
                x += _u(rng, 2.0, 7.0)
                continue
            label = "Van" if rng.random() < 0.1 else "Car"
            shape, dims, _ = object_shape(label, rng)
            facing = (0.0 if rng.random() < 0.6 else np.pi) + float(rng.normal(0.0, 0.03))
            track = _static(x + 0.5 * dims[0], 0.5 * (edge + curb) + float(rng.normal(0.0, 0.1)), facing, frames)
            if _fits(placer, [(track, dims[:2])], 0.1):
                out.append(_Object(label, dims, shape, track))
            x += float(dims[0]) + _u(rng, 0.6, 2.0)
    return out


def _spot(kind: str, layout: _YardLayout, driveways, rng):
    """(x, y, heading) where unlabeled ``kind`` stands."""
    s = int(rng.choice([-1, 1]))
    edge, curb, walk = layout.side(s)
    x = _u(rng, -10.0, 75.0)
    facing_road = -s * np.pi / 2
    if kind in ("utility_trailer", "caravan", "skip_bin", "container") and rng.random() < 0.6:
        if rng.random() < 0.5 and driveways:
            s, x = driveways[int(rng.integers(0, len(driveways)))]
            return x, layout.facade(s) - s * 3.5, s * np.pi / 2
        return x, 0.5 * (edge + curb), float(rng.normal(0.0, 0.03)) + (0.0 if rng.random() < 0.5 else np.pi)
    if kind in ("trampoline", "shrub", "hoop", "container", "caravan", "utility_trailer", "skip_bin") or (kind == "trolley" and rng.random() < 0.2):
        return x, walk[1] + s * _u(rng, 1.0, max(1.1, layout.yard_d[0 if s < 0 else 1] - 1.0)), _u(rng, -np.pi, np.pi)
    if kind in ("bollard", "reflective_sign", "tree"):
        return x, curb + s * _u(rng, 0.3, max(0.35, layout.verge_w - 0.3)) if layout.verge_w > 0.7 else curb + s * 0.3, facing_road
    if kind == "cone":
        return x, edge - s * _u(rng, 0.2, 1.5), 0.0
    return x, walk[0] + s * _u(rng, 0.2, max(0.3, layout.walk_w - 0.2)), facing_road if kind == "bench" else _u(rng, -np.pi, np.pi)


def _unlabeled(kinds, layout, driveways, rng, placer, frames) -> list[_Object]:
    out = []
    for kind in kinds:
        shape, dims = clutter_shape(kind, rng)
        foot = (0.6, 0.6) if kind == "tree" else dims[:2]  # a car may stand under a canopy
        group = int(rng.integers(2, 6)) if kind in ("bollard", "cone") else 1
        for _attempt in range(8):
            x, y, heading = _spot(kind, layout, driveways, rng)
            step = _u(rng, 1.2, 2.0)
            tracks = [_static(x + k * step, y, heading, frames) for k in range(group)]
            if _fits(placer, [(t, foot) for t in tracks], 0.1):
                out += [_Object(kind, dims, shape, t) for t in tracks]
                break
    return out


def _benches_with_sitters(n, layout, driveways, rng, placer, frames) -> tuple[list[_Object], list[_Object]]:
    people, benches = [], []
    for _ in range(n):
        bench, bench_dims = clutter_shape("bench", rng)
        person, dims, centre = sitting_shape(rng)
        for _attempt in range(8):
            x, y, heading = _spot("bench", layout, driveways, rng)
            c, si = np.cos(heading), np.sin(heading)
            along = _u(rng, -0.4, 0.4) * bench_dims[1]
            px, py = x + c * centre[0] - si * (centre[1] + along), y + si * centre[0] + c * (centre[1] + along)
            if _fits(placer, [(_static(x, y, heading, frames), bench_dims[:2])], 0.15):
                benches.append(_Object("bench", bench_dims, bench, _static(x, y, heading, frames)))
                people.append(_Object("Person_sitting", dims, person, _static(px, py, heading, frames)))
                break
    return people, benches


def _pushers(n, layout, driveways, world, rng, placer, frames) -> tuple[list[_Object], list[_Object]]:
    """Pedestrians pushing a shopping trolley (unlabeled) ahead of them, moving together."""
    people, trolleys = [], []
    for _ in range(n):
        person, dims, _ = object_shape("Pedestrian", rng)
        trolley, t_dims = clutter_shape("trolley", rng)
        for _attempt in range(_ATTEMPTS):
            x, y, heading, speed, _ = _pose("Pedestrian", "walk", layout, driveways, rng, world.far)
            speed = speed or _u(rng, 0.05, 0.1)
            ahead = 0.5 * dims[0] + 0.5 * t_dims[0] + _u(rng, 0.05, 0.2)
            a = _track(x, y, heading, speed, frames)
            b = _track(x + ahead * np.cos(heading), y + ahead * np.sin(heading), heading, speed, frames)
            if _fits(placer, [(a, dims[:2]), (b, t_dims[:2])], 0.1):
                people.append(_Object("Pedestrian", dims, person, a))
                trolleys.append(_Object("trolley", t_dims, trolley, b))
                break
    return people, trolleys


def _yard_plants(layout, rng) -> list[str]:
    """Street trees along the verges and shrubs in the yards (kinds to place)."""
    trees = int(rng.integers(4, 12)) if layout.verge_w > 1.0 else int(rng.integers(0, 4))
    return ["tree"] * trees + ["shrub"] * int(rng.integers(6, 16))


def yard_street(config, j: int, rng: np.random.Generator) -> _Street:
    """The street of yard sequence ``j`` from its generator ``rng`` (drawn from ``[seed, j]``)."""
    world, frames = config.world, int(config.frames_per_sequence)
    layout = _YardLayout(rng)
    placer = _Placer()
    ego = _ego_track(config, rng, placer)
    rows: list = []
    driveways = _lots(layout, rng, placer, rows)
    crowded = bool(rng.random() < world.crowded)
    counts = {c: _count(rng, r) for c, r in zip(CLASSES, (world.crowded_cars, world.crowded_pedestrians, world.crowded_cyclists)
                                                 if crowded else (world.cars, world.pedestrians, world.cyclists))}
    objects = _parked_rows(counts["Car"] // 2, world, layout, rng, placer, frames)
    counts["Car"] -= sum(o.label == "Car" for o in objects)
    n_push = min(_count(rng, world.pushers), counts["Pedestrian"])
    people, trolleys = _pushers(n_push, layout, driveways, world, rng, placer, frames)
    objects += people
    counts["Pedestrian"] -= n_push
    for label in CLASSES:
        objects += _road_users(label, counts[label], world, layout, driveways, rng, placer, frames)
    objects += _road_users("Van", _count(rng, world.vans), world, layout, driveways, rng, placer, frames)
    sitters, benches = _benches_with_sitters(_count(rng, world.sitting), layout, driveways, rng, placer, frames)
    objects += sitters
    furniture = [FURNITURE_KINDS[int(k)] for k in rng.choice(len(FURNITURE_KINDS), size=_count(rng, world.small_clutter), p=FURNITURE_P)]
    large = [LARGE_KINDS[int(k)] for k in rng.choice(len(LARGE_KINDS), size=int(world.clutter), p=LARGE_P)]
    unlabeled = trolleys + benches + _unlabeled(large + furniture + _yard_plants(layout, rng), layout, driveways, rng, placer, frames)
    return _street_end(config, j, rng, layout, ego, rows, objects, unlabeled, crowded)
