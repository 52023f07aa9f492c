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
world (the default; its output for a seed is unchanged byte for byte, and the early benchmarks
of bench/RESULTS.md were measured on it). ``street`` (:mod:`ss3dctl.datasets.street`) adds ignored road users (Van,
Truck, Bus: labels with difficulty -1), parked rows, unlabeled bicycles and pedestrian-sized clutter,
far objects and crowded sequences; the summary's ``world`` section counts the unlabeled confusers in
the evaluated field of view per kind. ``yard`` and ``yard-crowded`` (:mod:`ss3dctl.datasets.yard`) are a
suburban street with its own clutter and class variants, scanned by a 32-beam pattern
(:mod:`ss3dctl.datasets.sensors`).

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
(:data:`ss3dctl.kitti.fields.DEFAULT_CALIB`, KITTI's P2 at the LiDAR origin looking along +x), so a
KITTI export's labels give back the same difficulty (:mod:`ss3dctl.kitti.fields`):

- ``occlusion`` fraction = ``1 - visible / expected``, where ``expected`` is the number of rays that
  would hit the object if it were alone in the scene and ``visible`` the number whose closest hit is
  the object (both before dropout). Stored in the ``occlusion`` column as the KITTI level 0 (< 0.25),
  1 (< 0.6), 2 (< 0.9), 3 (otherwise, or no ray reaches it).
- ``truncation`` = share of the box outside the camera image, ``bbox_2d`` = the projected box clipped
  to the 1242x375 image (both rounded to 0.01 as label files write them).
- ``difficulty`` = :func:`ss3dctl.kitti.format.kitti_difficulty` of ``y2 - y1``, level and truncation:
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

import time
from pathlib import Path

import numpy as np

from ss3dctl.datasets.kind_street import _Street, _street
from ss3dctl.datasets.scanner import ScanResult, _occlusion_level, _scan_shapes, difficulty_from, scan, truncation_of
from ss3dctl.datasets.shapes import LABEL_PAD, SIZE_MEAN, SIZE_MIN, SIZE_STD, Shape, class_shape, sample_size
from ss3dctl.datasets.stats import shard_counts, stats_of
from ss3dctl.datasets.synth_config import SynthConfig
from ss3dctl.datasets.world import world_summary
from ss3dctl.errors import ConfigError
from ss3dctl.engine.executor import ExecutorConfig
from ss3dctl.geometry.boxes import wrap_angle
from ss3dctl.engine.pipeline import PipelineStep, Task, run_step
from ss3dctl.engine.shards import shard_name, write_parquet
from ss3dctl.tables.boxes import Boxes, boxes_to_table, concat_boxes, make_boxes
from ss3dctl.tables.common import CLASSES, SOURCE_GROUND_TRUTH
from ss3dctl.tables.names import check_name
from ss3dctl.tables.scenes import Scene, scenes_to_table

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
    "truncation_of",
    "LABEL_PAD",
    "SIZE_MEAN",
    "SIZE_MIN",
    "SIZE_STD",
    "sample_size",
    "synthesize",
]

STEP = "synth"
SENSOR = "synthetic-64"  # the scenes' sensor name, unless the world names a beam pattern (sensor_name)
# The evaluation field of view (KITTI's point-cloud range of the front camera).
EVAL_X = (0.0, 70.4)
EVAL_Y = (-40.0, 40.0)
_FRAME_DT_NS = 100_000_000  # 10 Hz


def sensor_name(config: SynthConfig) -> str:
    """What the scenes' ``sensor`` column says: ``synthetic-64``, or ``synthetic-<pattern>`` for a
    world with a named beam pattern (:mod:`ss3dctl.datasets.sensors`)."""
    pattern = config.sensor_pattern()
    return SENSOR if pattern is None else f"synthetic-{pattern.name}"


# ---------------------------------------------------------------- a frame of a street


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
    scene_id = check_name(f"synth-{int(config.seed)}-{int(scene_index):06d}", "scene id", STEP)  # valid by construction; one rule checks it
    scene = Scene(
        scene_id=scene_id,
        points=res.points,
        sequence_id=street.sequence_id,
        frame_index=int(f),
        timestamp_ns=street.timestamp0_ns + int(f) * _FRAME_DT_NS,
        ego_pose=_ego_pose(street, f, h_s),
        sensor=sensor_name(config),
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
        head = {"step": STEP, "out": str(self.outs[0]), "seed": int(self.config.seed), "sensor": sensor_name(self.config)}
        summary = stats_of(counts).summary(**head)
        world = world_summary([st for c in counts for st in c.get("world_stats", [])])
        return {**summary, "world": {"layout": self.config.world.layout, **world}}

    def manifest_extra(self) -> dict:
        return {"synth": self.config.to_dict()}


def synthesize(out: Path, config: SynthConfig, workers: int = 1, executor: ExecutorConfig | None = None, force: bool = False) -> dict:
    """Generate ``config.scenes`` scenes into ``out`` (aligned ``scenes``/``boxes`` shards of
    ``config.scenes_per_shard`` scenes, full ground truth in ``boxes``); returns the summary (also
    written to ``out/summary.json``). A rerun keeps every shard made with the same config and
    redoes the rest (:mod:`ss3dctl.engine.pipeline`); each shard is generated and written by one worker."""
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
