"""Synthetic LiDAR scenes with full ground truth (``ss3dctl synth``).

A scene is one sweep of a simulated 64-beam spinning LiDAR over a street: a flat ground plane
``z = -sensor_height`` in the LiDAR frame, objects of the three classes built from several
primitives each (so they have class-distinctive shapes, not plain boxes), and clutter that is not an
object (buildings, walls, fences, poles, trees, bushes, bins, signs, parked trailers). Points come
from the analytic ray caster in :mod:`ss3dctl.datasets.raycast`: closest hit wins, so occlusion is
real and density falls with range; range noise, dropout and per-material intensity are applied.

Object shapes (own frame, origin at the box centre, +x along heading; the primitives' tight box is
by construction the sampled size minus the label pad):

- Car: lower body box (with ground clearance), a shorter and narrower cabin box on top (low
  intensity, like glass), four wheels (horizontal cylinders).
- Pedestrian: legs in stride (shin and thigh cylinders, a pelvis), an ellipsoid torso, two arm
  cylinders, a neck and a sphere head.
- Cyclist: two thin wheel discs, frame box, handlebar, rider (legs, ellipsoid torso, arms, head).

Worlds (``SynthConfig.world``, :mod:`ss3dctl.datasets.world`): the content above is the ``kind``
world (the default; its output for a seed is unchanged byte for byte, and the README's benchmarks
were measured on it). ``street`` (:mod:`ss3dctl.datasets.street`) adds ignored road users (Van,
Truck, Bus: labels with difficulty -1), parked rows, unlabeled bicycles and pedestrian-sized clutter,
far objects and crowded sequences; the summary's ``world`` section counts the unlabeled confusers in
the evaluated field of view per kind.

Sequences: scenes come in sequences of ``frames_per_sequence`` frames. A sequence is one street; the
ego drives forward (about ``ego_speed`` m/frame along the road, small yaw jitter), ``ego_pose`` is
the 4x4 world<-LiDAR transform (the road frame is rotated and shifted into a random world frame).
Objects are static (parked cars, standing pedestrians) or move slowly along their heading; each has
a persistent ``track_id`` ``f"{sequence_id}-{k}"``. Placement is checked for BEV overlap over the
whole trajectory (with a separation margin) against every other object, the clutter and the ego.

Ground truth: boxes ``[x, y, z, dx, dy, dz, heading]`` in the LiDAR frame, ``z`` the geometric
centre, bottom on the ground; the box is the tight box of the object's primitives grown by
``LABEL_PAD`` (5 cm) on the sides and top, so range noise keeps surface points inside it. Every
object whose centre lies within ``max_range`` of the sensor is kept (also with 0 points:
difficulty -1); objects are placed mostly ahead, a few behind (those are truncated, so -1).
``num_points`` = points inside the box (:func:`~ss3dctl.geometry.inside.count_points_in_boxes`, so
it includes the few ground points inside the footprint).

Difficulty: KITTI's own rule on KITTI's label fields, seen by the synthetic camera
(:data:`ss3dctl.kitti_fields.DEFAULT_CALIB`, KITTI's P2 at the LiDAR origin looking along +x), so a
KITTI export's labels give back the same difficulty (:mod:`ss3dctl.kitti_fields`):

- ``occlusion`` fraction = ``1 - visible / expected``, where ``expected`` is the number of rays that
  would hit the object if it were alone in the scene and ``visible`` the number whose closest hit is
  the object (both before dropout). Stored in the ``occlusion`` column as the KITTI level 0 (< 0.25),
  1 (< 0.6), 2 (< 0.9), 3 (otherwise, or no ray reaches it).
- ``truncation`` = share of the box outside the camera image, ``bbox_2d`` = the projected box clipped
  to the 1242x375 image (both rounded to 0.01 as label files write them).
- ``difficulty`` = :func:`ss3dctl.eval.kitti_format.kitti_difficulty` of ``y2 - y1``, level and truncation:
  easy > 40 px, level 0, truncation <= 0.15; moderate > 25 px, level <= 1, <= 0.30; hard > 25 px,
  level <= 2, <= 0.50; -1 otherwise (behind or beside the camera, too occluded, too small).

Determinism: the street of sequence ``j`` is drawn from ``default_rng([seed, j])`` and the sensor
noise of frame ``f`` from ``default_rng([seed, j, f, 1])``, so a scene depends only on
``(config, scene index)``: sharding and worker count do not change results.

Speed: the default is the full 360 deg at 0.2 deg horizontal resolution (1800 columns x 64 beams =
115,200 rays, ~105k points a scene, like an HDL-64E). Generation runs at ~100 scenes/s on one core;
end to end the step is bound by writing ~1.5 MB of Parquet a scene. ``azimuth_fov_deg=180`` (the
front half, which holds the labelled field of view) halves points and disk.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ss3dctl.datasets import raycast as rc
from ss3dctl.errors import ConfigError
from ss3dctl.datasets.stats import shard_counts, stats_of
from ss3dctl.datasets.world import WORLDS, WorldConfig, world_summary
from ss3dctl.executor import ExecutorConfig
from ss3dctl.geometry.boxes import wrap_angle
from ss3dctl.geometry.inside import count_points_in_boxes
from ss3dctl.geometry.iou import bev_overlap_any
from ss3dctl.tables.boxes import Boxes, concat_boxes, make_boxes
from ss3dctl.tables.scenes import DEFAULT_SCENES_PER_SHARD, Scene
from ss3dctl.tables.common import CLASSES, SOURCE_GROUND_TRUTH
from ss3dctl.pipeline import PipelineStep, Task, run_step
from ss3dctl.tables.boxes import boxes_to_table
from ss3dctl.tables.scenes import scenes_to_table
from ss3dctl.shards import shard_name, write_parquet

__all__ = [
    "STEP",
    "SENSOR",
    "EVAL_X",
    "EVAL_Y",
    "SynthConfig",
    "Shape",
    "class_shape",
    "scan",
    "ScanResult",
    "generate_scene",
    "generate_scenes",
    "generate_shard",
    "difficulty_from",
    "synthesize",
]

STEP = "synth"
SENSOR = "synthetic-64"
# The evaluation field of view (KITTI's point-cloud range of the front camera).
EVAL_X = (0.0, 70.4)
EVAL_Y = (-40.0, 40.0)

# Class size distributions: mean and std of (length, width, height), clipped to +-2.5 std.
SIZE_MEAN = {"Car": (3.9, 1.6, 1.55), "Pedestrian": (0.8, 0.6, 1.75), "Cyclist": (1.75, 0.6, 1.75)}
SIZE_STD = {"Car": (0.4, 0.1, 0.1), "Pedestrian": (0.2, 0.1, 0.1), "Cyclist": (0.2, 0.1, 0.1)}
# Smallest box sizes a class shape can be built in (below mean - 2.5 std, which sampling never passes).
SIZE_MIN = {"Car": (2.5, 1.2, 1.2), "Pedestrian": (0.25, 0.3, 1.2), "Cyclist": (1.0, 0.3, 1.2)}

# Ground-truth boxes are the tight box of an object's primitives grown by this much on the sides and
# the top (like a careful annotator's box; 2.5 sigma of the default range noise).
LABEL_PAD = 0.05
_GROUND_INTENSITY = 0.12
_LANE_MARK_INTENSITY = 0.55
_INTENSITY_NOISE = 0.04
_FRAME_DT_NS = 100_000_000  # 10 Hz
_EGO_SIZE = (4.6, 1.9)


@dataclass(frozen=True)
class SynthConfig:
    """Settings of ``ss3dctl synth`` (immutable; every field is a plain number or a pair)."""

    scenes: int = 100
    seed: int = 0
    frames_per_sequence: int = 5
    scenes_per_shard: int = DEFAULT_SCENES_PER_SHARD
    # Sensor.
    beams: int = 64
    elevation_deg: tuple[float, float] = (-24.9, 2.0)
    azimuth_resolution_deg: float = 0.2
    azimuth_fov_deg: float = 360.0  # centred on +x; 180 = the front half
    max_range: float = 80.0
    sensor_height: float = 1.73
    range_noise: float = 0.02  # metres, gaussian sigma along the ray
    dropout: float = 0.05  # fraction of returns dropped at random
    # Scene content (counts per sequence street): the kind world or the harder street world.
    world: WorldConfig = WORLDS["kind"]
    ego_speed: float = 1.0  # metres per frame

    def __post_init__(self) -> None:
        def bad(msg: str):
            raise ConfigError(f"synth config: {msg}")

        if int(self.scenes) < 0:
            bad(f"scenes must be >= 0, got {self.scenes}")
        if int(self.seed) < 0:
            bad(f"seed must be >= 0, got {self.seed}")
        if int(self.frames_per_sequence) < 1:
            bad(f"frames_per_sequence must be >= 1, got {self.frames_per_sequence}")
        if int(self.scenes_per_shard) < 1:
            bad(f"scenes_per_shard must be >= 1, got {self.scenes_per_shard}")
        if int(self.beams) < 1:
            bad(f"beams must be >= 1, got {self.beams}")
        lo, hi = self.elevation_deg
        if not -90.0 < lo <= hi < 90.0:
            bad(f"elevation_deg must satisfy -90 < min <= max < 90, got {self.elevation_deg}")
        if not 0.0 < self.azimuth_resolution_deg <= 10.0:
            bad(f"azimuth_resolution_deg must be in (0, 10], got {self.azimuth_resolution_deg}")
        if not 0.0 < self.azimuth_fov_deg <= 360.0:
            bad(f"azimuth_fov_deg must be in (0, 360], got {self.azimuth_fov_deg}")
        if not self.max_range > 1.0:
            bad(f"max_range must be > 1 m, got {self.max_range}")
        if not self.sensor_height > 0.0:
            bad(f"sensor_height must be > 0, got {self.sensor_height}")
        if not self.range_noise >= 0.0:
            bad(f"range_noise must be >= 0, got {self.range_noise}")
        if not 0.0 <= self.dropout < 1.0:
            bad(f"dropout must be in [0, 1), got {self.dropout}")
        if not isinstance(self.world, WorldConfig):
            bad(f"world must be a WorldConfig, got {type(self.world).__name__}")
        if not self.ego_speed >= 0.0:
            bad(f"ego_speed must be >= 0, got {self.ego_speed}")

    @property
    def n_columns(self) -> int:
        return max(1, int(round(self.azimuth_fov_deg / self.azimuth_resolution_deg)))

    @property
    def n_shards(self) -> int:
        return (int(self.scenes) + int(self.scenes_per_shard) - 1) // int(self.scenes_per_shard)

    def elevations(self) -> np.ndarray:
        return np.deg2rad(np.linspace(self.elevation_deg[0], self.elevation_deg[1], int(self.beams)))

    def to_dict(self) -> dict:
        out = {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items()}
        out["world"] = self.world.to_dict()
        return out


# ---------------------------------------------------------------- shapes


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


# ---------------------------------------------------------------- the street of a sequence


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
# roughly the 30/40/20/10 % easy/moderate/hard/ignored split (measured: ~31/38/18/13 %; the
# ignored ones are mostly pedestrians hidden behind parked cars and cars behind other cars).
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
    F = int(config.frames_per_sequence)
    layout = _Layout(rng)
    placer = _Placer()
    # Ego trajectory (road frame): forward with speed jitter, tiny lateral and yaw wobble.
    speed = float(config.ego_speed) * float(rng.uniform(0.7, 1.3))
    f = np.arange(F, dtype=np.float64)
    ego = np.stack([f * speed, rng.normal(0.0, 0.03, F).cumsum(), rng.normal(0.0, np.deg2rad(0.3), F)], 1)
    ego[0, 1:] = 0.0
    placer.add(np.stack([_footprint(e[0], e[1], _EGO_SIZE[0] + 1.5, _EGO_SIZE[1] + 0.6, e[2]) for e in ego]))
    rows: list = []
    _structure(layout, rng, placer, rows)
    _clutter(config, layout, rng, placer, rows)
    return layout, placer, ego, rows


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


# ---------------------------------------------------------------- scanning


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
    from ss3dctl.kitti_fields import image_extent

    return image_extent(boxes)[1]


def difficulty_from(bbox_2d, occlusion_level, truncation) -> np.ndarray:
    """KITTI difficulty of image boxes ``(M, 4)``, occlusion levels and truncations: (M,) int8."""
    from ss3dctl.kitti_fields import difficulty_of

    return difficulty_of(["Car"] * len(np.asarray(truncation).reshape(-1)), bbox_2d, occlusion_level, truncation)


def _occlusion_level(occ: np.ndarray, expected: np.ndarray) -> np.ndarray:
    from ss3dctl.kitti_fields import occlusion_level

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
    owner_of_prim = owners_a[keep]
    obj_hit = hit.astype(np.int32)  # GROUND stays -2
    on_prim = hit >= 0
    obj_hit[on_prim] = owner_of_prim[hit[on_prim]]  # object index, or -1 for clutter
    num_points = count_points_in_boxes(pts, boxes) if len(boxes) else np.zeros(0, np.int32)
    from ss3dctl.kitti_fields import image_extent

    bbox, trunc = image_extent(boxes)
    occ = np.where(expected > 0, 1.0 - visible / np.maximum(expected, 1), 1.0)
    diff = difficulty_from(bbox, _occlusion_level(occ, expected), trunc)
    return ScanResult(pts, obj_hit, visible, expected, num_points, trunc, occ, diff, bbox)


def _to_lidar(xy: np.ndarray, ego: np.ndarray) -> np.ndarray:
    c, s = np.cos(ego[2]), np.sin(ego[2])
    dx = xy[..., 0] - ego[0]
    dy = xy[..., 1] - ego[1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy], -1)


def _ego_pose(street: _Street, f: int, sensor_height: float) -> np.ndarray:
    x, y, yaw = street.ego[f]
    m = np.eye(4)
    m[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    m[:3, 3] = [x, y, sensor_height]
    return street.road_to_world @ m


def _unlabeled_in_view(street: _Street, f: int, sensor_height: float) -> tuple[list[Shape], dict[str, int]]:
    """The street's unlabeled things at frame ``f`` in the LiDAR frame, and how
    many of each kind lie in the evaluated field of view (the per-scene confuser counts)."""
    ego = street.ego[f]
    shapes, counts = [], {}
    for obj in street.unlabeled:
        x, y, heading = obj.track[f]
        lx, ly = _to_lidar(np.array([x, y]), ego)
        shapes.append(obj.shape.placed(lx, ly, obj.dims[2] / 2 - sensor_height, float(wrap_angle(heading - ego[2]))))
        if EVAL_X[0] <= lx <= EVAL_X[1] and EVAL_Y[0] <= ly <= EVAL_Y[1]:
            counts[obj.label] = counts.get(obj.label, 0) + 1
    return shapes, counts


def _render(config: SynthConfig, street: _Street, j: int, f: int, scene_index: int) -> tuple[Scene, Boxes, dict]:
    rng = np.random.default_rng([int(config.seed), int(j), int(f), 1])
    ego = street.ego[f]
    h_s = float(config.sensor_height)
    placed, boxes, labels, tracks = [], [], [], []
    for k, obj in enumerate(street.objects):
        x, y, heading = obj.track[f]
        lx, ly = _to_lidar(np.array([x, y]), ego)
        yaw = float(wrap_angle(heading - ego[2]))
        l, w, h = obj.dims
        if np.hypot(lx, ly) >= config.max_range:
            continue
        cz = h / 2 - h_s
        placed.append(obj.shape.placed(lx, ly, cz, yaw))
        boxes.append([lx, ly, cz, l, w, h, yaw])
        labels.append(obj.label)
        tracks.append(f"{street.sequence_id}-{k}")
    boxes_a = np.asarray(boxes, np.float64).reshape(-1, 7)
    cl = street.clutter
    if len(cl.kinds):
        p = cl.params.copy()
        p[:, :2] = _to_lidar(cl.params[:, :2], ego)
        p[:, 2] = cl.params[:, 2] - h_s
        p[:, 6] = cl.params[:, 6] - ego[2]
        clutter = Shape(cl.kinds, p, cl.intensity)
    else:
        clutter = None
    movers, confusers = _unlabeled_in_view(street, f, h_s)
    if movers:  # scanned as clutter (owner -1): they are no object's points
        parts = ([clutter] if clutter is not None else []) + movers
        clutter = Shape(np.concatenate([s.kinds for s in parts]), np.concatenate([s.params for s in parts]),
                        np.concatenate([s.intensity for s in parts]))
    res = _scan_shapes(placed, boxes_a, clutter, config, rng, street.stripes, ego)
    scene_id = f"synth-{int(config.seed)}-{int(scene_index):06d}"
    scene = Scene(
        scene_id=scene_id,
        points=res.points,
        sequence_id=street.sequence_id,
        frame_index=int(f),
        timestamp_ns=street.timestamp0_ns + int(f) * _FRAME_DT_NS,
        ego_pose=_ego_pose(street, f, h_s),
        sensor=SENSOR,
        source=f"synth:seed={int(config.seed)}:scene={int(scene_index)}",
        calib=None,
    )
    # Road users outside the classes (the street world's Van, Truck, Bus) are ignored labels, as in KITTI.
    is_class = np.array([lbl in CLASSES for lbl in labels], dtype=bool)
    gt = make_boxes(
        scene_id,
        np.asarray(labels, dtype=object),
        boxes_a,
        difficulty=np.where(is_class, res.difficulty, np.int8(-1)) if len(labels) else res.difficulty,
        num_points=res.num_points,
        source=SOURCE_GROUND_TRUTH,
        track_id=np.asarray(tracks, dtype=object),
        truncation=res.truncation.astype(np.float32),
        occlusion=_occlusion_level(res.occlusion, res.expected),
        bbox_2d=res.bbox_2d.astype(np.float32),
    )
    in_view = (boxes_a[:, 0] >= EVAL_X[0]) & (boxes_a[:, 0] <= EVAL_X[1]) & (np.abs(boxes_a[:, 1]) <= EVAL_Y[1])
    stats = {"confusers": confusers, "crowded_scenes": int(street.crowded), "objects": int((is_class & in_view).sum())}
    return scene, gt, stats


def generate_scenes(config: SynthConfig, indices) -> tuple[list[Scene], Boxes]:
    """Scenes ``indices`` (global scene indices) and their ground truth; depends only on (config, index)."""
    scenes, boxes, _ = _generate(config, indices)
    return scenes, boxes


def _generate(config: SynthConfig, indices) -> tuple[list[Scene], Boxes, list[dict]]:
    """:func:`generate_scenes` plus each scene's world stats (confusers in view, crowded, objects)."""
    F = int(config.frames_per_sequence)
    streets: dict[int, _Street] = {}
    scenes, parts, stats = [], [], []
    for i in indices:
        i = int(i)
        if not 0 <= i < int(config.scenes):
            raise ConfigError(f"synth: scene index {i} out of range [0, {config.scenes})")
        j, f = divmod(i, F)
        if j not in streets:
            streets = {j: _street(config, j)}  # keep one street: indices come sequence by sequence
        scene, boxes, scene_stats = _render(config, streets[j], j, f, i)
        scenes.append(scene)
        parts.append(boxes)
        stats.append(scene_stats)
    return scenes, concat_boxes(parts) if parts else Boxes.empty(), stats


def generate_scene(config: SynthConfig, index: int) -> tuple[Scene, Boxes]:
    scenes, boxes = generate_scenes(config, [index])
    return scenes[0], boxes


def shard_indices(config: SynthConfig, shard: int) -> range:
    per = int(config.scenes_per_shard)
    return range(shard * per, min((shard + 1) * per, int(config.scenes)))


def generate_shard(task: tuple[int, SynthConfig]) -> tuple[list[Scene], Boxes]:
    """The pure per-shard function: ``(shard index, config) -> (scenes, boxes)``; writes nothing."""
    shard, config = task
    return generate_scenes(config, shard_indices(config, shard))


# ---------------------------------------------------------------- the step


class SynthStep(PipelineStep):
    """``synth`` on the step engine: shard ``i`` is scenes ``[i * per_shard, (i + 1) * per_shard)``."""

    name = STEP

    def __init__(self, out: Path, config: SynthConfig):
        super().__init__([out])
        self.config = config

    def settings(self) -> dict:
        return self.config.to_dict()

    def tasks(self) -> list[Task]:
        return [Task(i, ((0, f"scenes/{shard_name(i)}"), (0, f"boxes/{shard_name(i)}")), params=i) for i in range(self.config.n_shards)]

    def run_shard(self, task: Task) -> dict:
        scenes, boxes, stats = _generate(self.config, shard_indices(self.config, task.index))
        write_parquet(self.outs[0] / task.outputs[0][1], scenes_to_table(scenes), "scenes", STEP)
        write_parquet(self.outs[0] / task.outputs[1][1], boxes_to_table(boxes), "boxes", STEP)
        return {**shard_counts([len(s.points) for s in scenes], boxes), "world_stats": stats}

    def finalize(self, counts: list[dict]) -> dict:
        head = {"step": STEP, "out": str(self.outs[0]), "seed": int(self.config.seed), "sensor": SENSOR}
        summary = stats_of(counts).summary(**head)
        world = world_summary([st for c in counts for st in c.get("world_stats", [])])
        return {**summary, "world": {"layout": self.config.world.layout, **world}}

    def manifest_extra(self) -> dict:
        return {"synth": self.config.to_dict()}


def synthesize(out: Path, config: SynthConfig, workers: int = 1, executor: ExecutorConfig | None = None, force: bool = False) -> dict:
    """Generate ``config.scenes`` scenes into ``out`` (aligned ``scenes``/``boxes`` shards of
    ``config.scenes_per_shard`` scenes, full ground truth in ``boxes``); returns the summary (also
    written to ``out/summary.json``). A rerun keeps every shard made with the same config and
    redoes the rest (:mod:`ss3dctl.pipeline`); each shard is generated and written by one worker."""
    if not isinstance(config, SynthConfig):
        raise ConfigError(f"synth: config must be a SynthConfig, got {type(config).__name__}")
    executor = executor or ExecutorConfig(workers=int(workers))
    t0 = time.perf_counter()
    summary = run_step(SynthStep(Path(out), config), executor, force=force)
    if summary.get("finalized"):
        made = config.scenes_per_shard * summary["shards_written"]
        elapsed = time.perf_counter() - t0
        summary.update(skipped=summary["shards_written"] == 0, workers=executor.workers,
                       scenes_per_s=round(min(made, config.scenes) / elapsed, 2) if made and elapsed > 0 else None)
    return summary
