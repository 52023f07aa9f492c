"""The street of a synthetic sequence: its lateral layout, the ego trajectory, buildings and large
clutter, and the kind world's objects (``_street``); the street world
(:mod:`ss3dctl.datasets.street`) builds on the same layout and placer."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ss3dctl.datasets import raycast as rc
from ss3dctl.datasets.shapes import Shape, class_shape, sample_size
from ss3dctl.datasets.synth_config import SynthConfig
from ss3dctl.geometry.iou import bev_overlap_any
from ss3dctl.tables.common import CLASSES

_EGO_SIZE = (4.6, 1.9)



@dataclass
class _Object:
    label: str
    dims: np.ndarray  # (3,) l, w, h
    shape: Shape  # own frame
    track: np.ndarray  # (F, 3) x, y, heading in the road frame (ground z = 0)


@dataclass
class _Street:
    sequence_id: str
    objects: list[_Object]
    clutter: Shape  # road frame
    ego: np.ndarray  # (F, 3) x, y, yaw in the road frame
    road_to_world: np.ndarray  # 4x4
    stripes: np.ndarray  # (K, 4) painted lane markings (see raycast.cast)
    timestamp0_ns: int
    # Unlabeled things that are scanned like clutter but are placed (and may move) like objects;
    # their ``label`` names the confuser kind (the street world's; none in the kind world).
    unlabeled: list[_Object] = dataclasses.field(default_factory=list)
    crowded: bool = False


class _Layout:
    """Lateral layout of a street (road frame: +x along the road, ego lane centred at y = 0)."""

    def __init__(self, rng: np.random.Generator):
        self.lane_w = float(rng.uniform(3.2, 3.7))
        self.lanes = int(rng.choice([1, 2, 3], p=[0.3, 0.5, 0.2]))  # per direction
        self.ego_lane = int(rng.integers(0, self.lanes))  # 0 = next to the divider
        self.divider = (self.ego_lane + 0.5) * self.lane_w
        self.right_edge = self.divider - self.lanes * self.lane_w
        self.left_edge = self.divider + self.lanes * self.lane_w
        self.parking = (bool(rng.random() < 0.7), bool(rng.random() < 0.7))  # right, left
        self.park_w = 2.3
        self.walk_w = float(rng.uniform(2.5, 4.5))

    def side(self, s: int):
        """(road edge y, curb y, sidewalk (inner y, outer y)) of side ``s`` (-1 right, +1 left); the
        parking strip, if any, lies between the road edge and the curb."""
        edge = self.right_edge if s < 0 else self.left_edge
        park = self.parking[0 if s < 0 else 1]
        curb = edge + s * (self.park_w if park else 0.0)
        walk = (curb, curb + s * self.walk_w)
        return edge, curb, walk

    def lane_centre(self, s: int, k: int) -> float:
        return self.divider + s * (k + 0.5) * self.lane_w

    def stripes(self) -> np.ndarray:
        """Lane markings (K, 4) [y, half width, dash period, dash length]: the divider and the road
        edges solid, the lines between lanes of one direction dashed (3 m paint every 9 m)."""
        rows = []
        for k in range(-self.lanes, self.lanes + 1):
            solid = k == 0 or abs(k) == self.lanes
            rows.append([self.divider + k * self.lane_w, 0.075, 0.0 if solid else 9.0, 3.0])
        return np.asarray(rows, np.float64)


class _Placer:
    """Footprints placed so far (all frames); rejects candidates that come closer than a margin."""

    def __init__(self):
        self.boxes: list[np.ndarray] = []

    def fits(self, footprints: np.ndarray, margin: float) -> bool:
        if not self.boxes:
            return True
        cand = np.array(footprints, np.float64).reshape(-1, 7)
        cand[:, 3:5] += 2.0 * margin
        return not bool(bev_overlap_any(cand, np.concatenate(self.boxes)).any())

    def add(self, footprints: np.ndarray) -> None:
        self.boxes.append(np.asarray(footprints, np.float64).reshape(-1, 7))


def _footprint(x, y, l, w, yaw) -> np.ndarray:
    return np.array([x, y, 0.0, l, w, 1.0, yaw], np.float64)


def _clutter_item(kind: str, x: float, y: float, facing: float, rng: np.random.Generator):
    """One clutter item at (x, y): (rows in the road frame, footprint (7,))."""
    rows: list[tuple[int, tuple, float]] = []
    if kind == "pole":
        r = float(rng.uniform(0.08, 0.18))
        hgt = float(rng.uniform(3.5, 8.0))
        rows.append((rc.VCYL, (x, y, hgt / 2, r, r, hgt / 2, 0.0), float(rng.uniform(0.4, 0.8))))
        if rng.random() < 0.5:  # street lamp arm
            arm = float(rng.uniform(1.0, 2.5))
            ax, ay = x + 0.5 * arm * np.cos(facing), y + 0.5 * arm * np.sin(facing)
            rows.append((rc.BOX, (ax, ay, hgt - 0.1, 0.5 * arm, 0.06, 0.06, facing), 0.5))
        return rows, _footprint(x, y, 2 * r, 2 * r, 0.0)
    if kind == "tree":
        r = float(rng.uniform(0.12, 0.3))
        trunk = float(rng.uniform(2.0, 3.5))
        crown = float(rng.uniform(1.2, 2.8))
        rows.append((rc.VCYL, (x, y, trunk / 2, r, r, trunk / 2, 0.0), 0.25))
        rows.append((rc.ELLIPSOID, (x, y, trunk + 0.8 * crown, crown, crown * float(rng.uniform(0.8, 1.0)), crown * 1.1, float(rng.uniform(-np.pi, np.pi))), 0.18))
        return rows, _footprint(x, y, 2 * r, 2 * r, 0.0)
    if kind == "bush":
        n = int(rng.integers(1, 4))
        span = 0.0
        for k in range(n):
            rr = float(rng.uniform(0.35, 1.0))
            ox = x + k * 0.9 * rr * np.cos(facing + np.pi / 2)
            oy = y + k * 0.9 * rr * np.sin(facing + np.pi / 2)
            rows.append((rc.ELLIPSOID, (ox, oy, 0.7 * rr, rr, rr * 0.9, 0.8 * rr, float(rng.uniform(-np.pi, np.pi))), float(rng.uniform(0.12, 0.25))))
            span = max(span, k * 0.9 * rr + rr)
        return rows, _footprint(x, y, 2.2 * span, 2.2 * span, 0.0)
    if kind == "bin":
        if rng.random() < 0.5:
            r = float(rng.uniform(0.25, 0.4))
            hgt = float(rng.uniform(0.8, 1.2))
            rows.append((rc.VCYL, (x, y, hgt / 2, r, r, hgt / 2, 0.0), float(rng.uniform(0.2, 0.5))))
            return rows, _footprint(x, y, 2 * r, 2 * r, 0.0)
        a, b, hgt = float(rng.uniform(0.5, 1.2)), float(rng.uniform(0.5, 0.8)), float(rng.uniform(1.0, 1.4))
        rows.append((rc.BOX, (x, y, hgt / 2, a / 2, b / 2, hgt / 2, facing), float(rng.uniform(0.2, 0.5))))
        return rows, _footprint(x, y, a, b, facing)
    if kind == "sign":
        hgt = float(rng.uniform(2.0, 3.0))
        rows.append((rc.VCYL, (x, y, hgt / 2, 0.04, 0.04, hgt / 2, 0.0), 0.5))
        rows.append((rc.BOX, (x, y, hgt + 0.35, 0.02, 0.35, 0.35, facing), 0.9))  # retro-reflective plate
        return rows, _footprint(x, y, 0.7, 0.7, facing)
    if kind == "trailer":
        a, b, hgt = float(rng.uniform(4.0, 7.0)), float(rng.uniform(2.1, 2.5)), float(rng.uniform(2.2, 2.8))
        rows.append((rc.BOX, (x, y, 0.4 + (hgt - 0.4) / 2, a / 2, b / 2, (hgt - 0.4) / 2, facing), float(rng.uniform(0.3, 0.6))))
        rows.append((rc.BOX, (x, y, 0.2, a / 2 - 0.3, 0.15, 0.2, facing), 0.1))  # drawbar / chassis
        return rows, _footprint(x, y, a, b, facing)
    raise AssertionError(kind)


_CLUTTER_KINDS = ("pole", "tree", "bush", "bin", "sign", "trailer")
_CLUTTER_P = (0.28, 0.2, 0.24, 0.14, 0.1, 0.04)

# Where objects are placed along the road (road frame x, ego starts at 0): with probability
# _P_BEHIND behind the sensor, else in one of a few distance bands (lo, hi, probability) per class;
# small things far away would mostly be unlabellable. Tuned, with the traffic settings below, for
# roughly the 30/40/20/10 % easy/moderate/hard/ignored split (the ignored ones are mostly
# pedestrians hidden behind parked cars and cars behind other cars).
_P_BEHIND = 0.02
_X_BEHIND = (-15.0, 0.0)
_X_BANDS = {
    "Car": ((3.0, 30.0, 0.40), (30.0, 50.0, 0.45), (50.0, 60.0, 0.15)),
    "Pedestrian": ((3.0, 22.0, 0.45), (22.0, 34.0, 0.45), (34.0, 40.0, 0.10)),
    "Cyclist": ((3.0, 24.0, 0.45), (24.0, 38.0, 0.45), (38.0, 45.0, 0.10)),
}
# A car drawn for the ego's own lane goes to the oncoming side with this probability (cars right
# ahead hide most of the street).
_P_EGO_LANE_RESAMPLE = 0.5
_P_CAR_MODE = (0.65, 0.25, 0.10)  # in a lane, parked along the road, across (perpendicular)
_HEADWAY = (3.0, 12.0)  # metres of free road ahead and behind a car in a lane


def _structure(layout: _Layout, rng: np.random.Generator, placer: _Placer, rows: list) -> None:
    """Buildings / walls / fences along both sides, beyond the sidewalks."""
    for s in (-1, 1):
        _, _, walk = layout.side(s)
        base = walk[1]
        kind = rng.choice(["buildings", "wall", "fence", "open"], p=[0.5, 0.2, 0.15, 0.15])
        x = float(rng.uniform(-60.0, -40.0))
        while x < 110.0:
            if kind == "buildings":
                length = float(rng.uniform(8.0, 30.0))
                depth = float(rng.uniform(8.0, 15.0))
                hgt = float(rng.uniform(4.0, 16.0))
                setback = float(rng.uniform(0.0, 3.0))
                yc = base + s * (setback + depth / 2)
                rows.append((rc.BOX, (x + length / 2, yc, hgt / 2, length / 2, depth / 2, hgt / 2, 0.0), float(rng.uniform(0.2, 0.5))))
                placer.add(_footprint(x + length / 2, yc, length, depth, 0.0))
                x += length + float(rng.uniform(0.0, 12.0))
            elif kind in ("wall", "fence"):
                length = float(rng.uniform(10.0, 40.0))
                hgt = float(rng.uniform(1.0, 3.0)) if kind == "wall" else float(rng.uniform(0.8, 1.4))
                thick = 0.3 if kind == "wall" else 0.06
                yc = base + s * float(rng.uniform(0.2, 1.0))
                rows.append((rc.BOX, (x + length / 2, yc, hgt / 2, length / 2, thick / 2, hgt / 2, 0.0), float(rng.uniform(0.2, 0.45))))
                placer.add(_footprint(x + length / 2, yc, length, thick, 0.0))
                x += length + float(rng.uniform(0.0, 8.0))
                # Distant buildings behind a wall or fence.
                if rng.random() < 0.5:
                    length = float(rng.uniform(10.0, 30.0))
                    hgt = float(rng.uniform(5.0, 15.0))
                    yc = base + s * float(rng.uniform(15.0, 30.0))
                    rows.append((rc.BOX, (x + length / 2, yc, hgt / 2, length / 2, 5.0, hgt / 2, 0.0), 0.3))
            else:
                # Open ground with a few distant buildings.
                length = float(rng.uniform(10.0, 30.0))
                hgt = float(rng.uniform(5.0, 15.0))
                yc = base + s * float(rng.uniform(20.0, 40.0))
                rows.append((rc.BOX, (x + length / 2, yc, hgt / 2, length / 2, 6.0, hgt / 2, 0.0), 0.3))
                x += length + float(rng.uniform(10.0, 40.0))


def _clutter(config: SynthConfig, layout: _Layout, rng: np.random.Generator, placer: _Placer, rows: list) -> None:
    n = int(config.world.clutter)
    kinds = rng.choice(len(_CLUTTER_KINDS), size=n, p=_CLUTTER_P)
    for k in kinds:
        kind = _CLUTTER_KINDS[int(k)]
        for _ in range(8):
            s = int(rng.choice([-1, 1]))
            edge, curb, walk = layout.side(s)
            x = float(rng.uniform(-40.0, 100.0))
            if kind == "trailer":
                if not layout.parking[0 if s < 0 else 1]:
                    continue
                y = 0.5 * (edge + curb)
                facing = float(rng.normal(0.0, 0.03)) + (0.0 if rng.random() < 0.5 else np.pi)
            elif kind in ("pole", "sign"):
                y = curb + s * float(rng.uniform(0.3, 0.7))
                facing = -s * np.pi / 2
            elif kind == "bush":  # along the back of the sidewalk
                y = walk[1] - s * float(rng.uniform(0.3, 0.8))
                facing = 0.0
            else:
                y = walk[0] + s * float(rng.uniform(0.5, max(0.6, abs(walk[1] - walk[0]) - 0.3)))
                facing = float(rng.uniform(-np.pi, np.pi))
            item_rows, fp = _clutter_item(kind, x, y, facing, rng)
            if placer.fits(fp, 0.3):
                placer.add(fp)
                rows.extend(item_rows)
                break


def _track(x, y, heading, speed, frames) -> np.ndarray:
    f = np.arange(frames, dtype=np.float64)
    return np.stack([x + f * speed * np.cos(heading), y + f * speed * np.sin(heading), np.full(frames, heading)], 1)


def _sample_object(label: str, layout: _Layout, config: SynthConfig, rng: np.random.Generator):
    """A proposal for one object of ``label``: (track (F, 3), headway in metres) - moving traffic keeps
    a gap of ``headway`` to what is ahead and behind in its lane."""
    F = int(config.frames_per_sequence)
    if rng.random() < _P_BEHIND:
        x = float(rng.uniform(*_X_BEHIND))
    else:
        bands = _X_BANDS[label]
        lo, hi, _ = bands[int(rng.choice(len(bands), p=[b[2] for b in bands]))]
        x = float(rng.uniform(lo, hi))
    s = int(rng.choice([-1, 1]))
    edge, curb, walk = layout.side(s)
    direction = 0.0 if s < 0 else np.pi  # right-hand traffic: right lanes go +x
    headway = 0.0
    if label == "Car":
        mode = rng.choice(["lane", "parked", "across"], p=_P_CAR_MODE)
        if mode == "lane":
            k = int(rng.integers(0, layout.lanes))
            if s < 0 and k == layout.ego_lane and rng.random() < _P_EGO_LANE_RESAMPLE:
                # Fewer cars right ahead in the ego lane (they hide most of the street).
                s, direction = 1, np.pi
                edge, curb, walk = layout.side(s)
            y = layout.lane_centre(s, k) + float(rng.normal(0.0, 0.2))
            heading = direction + float(rng.normal(0.0, 0.03))
            speed = float(rng.uniform(0.0, 1.5)) if rng.random() < 0.8 else 0.0
            headway = float(rng.uniform(*_HEADWAY))
        elif mode == "parked":
            y = 0.5 * (edge + curb) if layout.parking[0 if s < 0 else 1] else edge - s * 1.0
            heading = (0.0 if rng.random() < 0.5 else np.pi) + float(rng.normal(0.0, 0.06))
            speed = 0.0
        else:
            # Perpendicular: parked nose-in across the strip/sidewalk, or turning at a junction.
            y = curb + s * float(rng.uniform(0.5, 2.0))
            heading = s * np.pi / 2 + (0.0 if rng.random() < 0.5 else np.pi) + float(rng.normal(0.0, 0.15))
            speed = 0.0
    elif label == "Pedestrian":
        mode = rng.choice(["walk", "stand", "cross"], p=[0.55, 0.3, 0.15])
        if mode == "cross":
            y = float(rng.uniform(layout.right_edge, layout.left_edge))
            heading = (np.pi / 2 if rng.random() < 0.5 else -np.pi / 2) + float(rng.normal(0.0, 0.2))
            speed = float(rng.uniform(0.08, 0.16))
        else:
            y = walk[0] + s * float(rng.uniform(0.4, max(0.5, abs(walk[1] - walk[0]) - 0.4)))
            if mode == "walk":
                heading = (0.0 if rng.random() < 0.5 else np.pi) + float(rng.normal(0.0, 0.1))
                speed = float(rng.uniform(0.08, 0.16))
            else:
                heading = float(rng.uniform(-np.pi, np.pi))
                speed = 0.0
    else:  # Cyclist
        mode = rng.choice(["ride", "sidewalk"], p=[0.8, 0.2])
        if mode == "ride":
            y = edge - s * float(rng.uniform(0.6, 1.1))
            heading = direction + float(rng.normal(0.0, 0.05))
            speed = float(rng.uniform(0.25, 0.6))
        else:
            y = walk[0] + s * float(rng.uniform(0.5, max(0.6, abs(walk[1] - walk[0]) - 0.5)))
            heading = (0.0 if rng.random() < 0.5 else np.pi) + float(rng.normal(0.0, 0.1))
            speed = float(rng.uniform(0.0, 0.3))
    return _track(x, y, heading, speed, F), headway


def _street(config: SynthConfig, j: int) -> _Street:
    """The street of sequence ``j``, drawn from ``default_rng([seed, j])`` by the world's layout."""
    rng = np.random.default_rng([int(config.seed), int(j)])
    if config.world.layout == "yard":
        from ss3dctl.datasets.yard import yard_street

        return yard_street(config, j, rng)
    if config.world.layout == "street":
        from ss3dctl.datasets.street import street_objects

        layout, placer, ego, rows = _street_start(config, rng)
        objects, unlabeled, crowded = street_objects(config, layout, rng, placer)
        return _street_end(config, j, rng, layout, ego, rows, objects, unlabeled, crowded)
    layout, placer, ego, rows = _street_start(config, rng)
    objects = _kind_objects(config, layout, rng, placer)
    return _street_end(config, j, rng, layout, ego, rows, objects)


def _street_start(config: SynthConfig, rng: np.random.Generator):
    """The layout, the ego trajectory, buildings and large clutter: (layout, placer, ego, rows)."""
    layout = _Layout(rng)
    placer = _Placer()
    ego = _ego_track(config, rng, placer)
    rows: list = []
    _structure(layout, rng, placer, rows)
    _clutter(config, layout, rng, placer, rows)
    return layout, placer, ego, rows


def _ego_track(config: SynthConfig, rng: np.random.Generator, placer: _Placer) -> np.ndarray:
    """The ego trajectory (F, 3) in the road frame: forward with speed jitter, tiny lateral and yaw
    wobble; its footprint (with a margin) goes into the placer."""
    F = int(config.frames_per_sequence)
    speed = float(config.ego_speed) * float(rng.uniform(0.7, 1.3))
    f = np.arange(F, dtype=np.float64)
    ego = np.stack([f * speed, rng.normal(0.0, 0.03, F).cumsum(), rng.normal(0.0, np.deg2rad(0.3), F)], 1)
    ego[0, 1:] = 0.0
    placer.add(np.stack([_footprint(e[0], e[1], _EGO_SIZE[0] + 1.5, _EGO_SIZE[1] + 0.6, e[2]) for e in ego]))
    return ego


def _kind_objects(config: SynthConfig, layout: _Layout, rng: np.random.Generator, placer: _Placer) -> list[_Object]:
    objects: list[_Object] = []
    counts = {
        "Car": int(rng.integers(config.world.cars[0], config.world.cars[1] + 1)),
        "Pedestrian": int(rng.integers(config.world.pedestrians[0], config.world.pedestrians[1] + 1)),
        "Cyclist": int(rng.integers(config.world.cyclists[0], config.world.cyclists[1] + 1)),
    }
    for label in CLASSES:
        for _ in range(counts[label]):
            dims = sample_size(label, rng)
            for _attempt in range(20):
                track, headway = _sample_object(label, layout, config, rng)
                fps = np.stack([_footprint(t[0], t[1], dims[0] + 2.0 * headway, dims[1], t[2]) for t in track])
                if placer.fits(fps, 0.25 if label == "Car" else 0.15):
                    placer.add(fps)
                    objects.append(_Object(label, dims, class_shape(label, dims, rng), track))
                    break
    return objects


def _street_end(config, j, rng, layout, ego, rows, objects, unlabeled=None, crowded=False) -> _Street:
    clutter = Shape.build(rows) if rows else Shape(np.zeros(0, np.int64), np.zeros((0, 7)), np.zeros(0))
    psi = float(rng.uniform(-np.pi, np.pi))
    road_to_world = np.eye(4)
    road_to_world[:2, :2] = [[np.cos(psi), -np.sin(psi)], [np.sin(psi), np.cos(psi)]]
    road_to_world[:2, 3] = rng.uniform(-1000.0, 1000.0, 2)
    return _Street(
        sequence_id=f"synth-{int(config.seed)}-seq{int(j):04d}",
        objects=objects,
        clutter=clutter,
        ego=ego,
        road_to_world=road_to_world,
        stripes=layout.stripes(),
        timestamp0_ns=1_600_000_000_000_000_000 + int(j) * 60_000_000_000,
        unlabeled=list(unlabeled or []),
        crowded=bool(crowded),
    )
