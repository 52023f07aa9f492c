"""Argoverse 2 sensor ingest: logs as they are downloaded (``ss3dctl ingest av2 ROOT... --out DIR``).

Layout read: each ``ROOT`` is a split folder (``ROOT/<log_id>/...``, e.g. ``sensor/val``) or one log
folder; several may be given, and ``--logs FILE`` keeps only the log ids it lists. Per log::

    <log_id>/sensors/lidar/<timestamp_ns>.feather   x, y, z, intensity 0-255, laser_number, offset_ns (ego frame)
    <log_id>/annotations.feather                    every cuboid of the log, keyed by timestamp_ns
    <log_id>/city_SE3_egovehicle.feather            the ego pose per timestamp

(:mod:`ss3dctl.datasets.av2_feather` reads and checks the three.) Cameras, calibration and maps are
not read: the sweep is already in the ego frame, which is ours (x forward, y left, z up, metres; its
origin is the rear axle, so the ground lies near z = -0.4 rather than KITTI's -1.73).

Scenes: one per sweep file, ``scene_id`` ``<log_id>_<timestamp_ns>``, ``sequence_id`` the log id,
``frame_index`` the sweep's position in the log by time, ``ego_pose`` the ``city_SE3_egovehicle`` row
of exactly its timestamp (world <- LiDAR). So the scenes of a log are one sequence (refine-temporal).
Boxes: the annotation rows of exactly the sweep's timestamp, in file order (``box_index``), box
``[tx_m, ty_m, tz_m, length_m, width_m, height_m, yaw]`` (centre is the geometric centre), ``track_id``
the ``track_uuid``. Annotations of timestamps without a sweep file are not read.

Labels (:data:`CATEGORY_CLASS`): REGULAR_VEHICLE (cars, vans, SUVs, pickups: AV2's car class)
-> Car; PEDESTRIAN -> Pedestrian; BICYCLIST, MOTORCYCLIST -> Cyclist. Every other category keeps
its AV2 name with difficulty -1, the way KITTI keeps Van and Truck: LARGE_VEHICLE, BUS, BOX_TRUCK,
TRUCK, ... are not cars, and BICYCLE / MOTORCYCLE are the vehicles without a rider.

Difficulty of Car/Pedestrian/Cyclist: AV2 has no image truncation or occlusion, so it follows the
synthetic data's table on the two measures it has, BEV distance of the centre from the ego origin
and points inside the box: easy < 30 m and >= 50 points, moderate < 50 m and >= 15 points, hard
>= 5 points at any range, otherwise -1 (ignored). ``num_points`` is our own count
(:func:`~ss3dctl.geometry.inside.count_points_in_boxes`); on the samples it equals the file's
``num_interior_pts`` but for points on a box face.

Unlabeled sweeps: a sweep whose timestamp has no annotation row, and every sweep of a log without
``annotations.feather`` (AV2's test split), is refused unless ``keep_unlabeled`` (``--keep-unlabeled``)
is set; then it becomes a scene without boxes that is *not* an empty scene: the output's manifest
lists it under ``scenes_without_labels``, sparsify puts it among the unlabeled scenes and evaluation
leaves it out.

Bad input (no such folder, a log without ``sensors/lidar``, a file that is not Feather, a missing or
mistyped column, a bad value, a sweep without a pose, two poses for one timestamp) raises a one-line
:class:`~ss3dctl.errors.InputError` naming the file. Annotations, poses and every sweep's columns
are checked before anything is written, the sweeps' values while loading (the step engine then
removes what it wrote).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from ss3dctl.datasets.av2_feather import Cuboids, check_sweep_file, read_annotations, read_city_poses, read_sweep
from ss3dctl.datasets.stats import stats_of
from ss3dctl.engine.executor import ExecutorConfig
from ss3dctl.engine.pipeline import PipelineStep, Task, json_digest, run_step
from ss3dctl.tables.names import check_name
from ss3dctl.engine.shards import sha256_file, shard_name
from ss3dctl.errors import ConfigError, InputError, read_text_file
from ss3dctl.kitti.ingest import write_frames_shard
from ss3dctl.tables.boxes import Boxes, boxes_to_table, check_box_values, make_boxes
from ss3dctl.tables.common import CLASSES, SOURCE_GROUND_TRUTH, validate_values
from ss3dctl.tables.dataset import SCENES_WITHOUT_LABELS
from ss3dctl.tables.scenes import DEFAULT_SCENES_PER_SHARD, Scene

__all__ = ["STEP", "CATEGORY_CLASS", "Av2IngestConfig", "av2_difficulty", "log_dirs", "IngestAv2Step", "ingest_av2"]

STEP = "ingest-av2"
SENSOR = "AV2-2xVLP-32C"
LIDAR_DIR = Path("sensors") / "lidar"
ANNOTATIONS = "annotations.feather"
POSES = "city_SE3_egovehicle.feather"
CATEGORY_CLASS = {"REGULAR_VEHICLE": "Car", "PEDESTRIAN": "Pedestrian", "BICYCLIST": "Cyclist", "MOTORCYCLIST": "Cyclist"}
# (max BEV distance m, min points) per difficulty level 0, 1, 2; anything else is -1.
DIFFICULTY_RULES = ((30.0, 50), (50.0, 15), (math.inf, 5))
UNLABELED_HINT = "pass --keep-unlabeled to keep such sweeps as unlabeled scenes"


@dataclass(frozen=True)
class Av2IngestConfig:
    per_shard: int = DEFAULT_SCENES_PER_SHARD
    keep_unlabeled: bool = False  # keep sweeps without annotations as scenes without labels

    def validate(self) -> None:
        if int(self.per_shard) < 1:
            raise ConfigError(f"per_shard must be >= 1, got {self.per_shard}")


def av2_difficulty(labels, num_points, distance) -> np.ndarray:
    """Difficulty 0/1/2 by (distance, points) per :data:`DIFFICULTY_RULES`; -1 for other labels or too few points."""
    num_points = np.asarray(num_points)
    distance = np.asarray(distance, np.float64)
    out = np.full(len(num_points), -1, np.int8)
    for level in reversed(range(len(DIFFICULTY_RULES))):
        max_dist, min_pts = DIFFICULTY_RULES[level]
        out[(distance < max_dist) & (num_points >= min_pts)] = level
    is_class = np.array([lbl in CLASSES for lbl in labels], dtype=bool)
    return np.where(is_class, out, np.int8(-1)).astype(np.int8)


# ---------------------------------------------------------------- layout


def _is_log(folder: Path) -> bool:
    return (folder / LIDAR_DIR).is_dir()


def _logs_of_root(root: Path) -> list[Path]:
    """``[root]`` if it is a log folder, else the log folders of a split folder."""
    if not root.is_dir():
        raise InputError(f"{root}: no such Argoverse 2 split or log folder")
    if _is_log(root):
        return [root]
    children = sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith("."))
    logs = [p for p in children if _is_log(p)]
    if not logs:
        splits = [p.name for p in children if any(_is_log(q) for q in p.iterdir() if q.is_dir())]
        if splits:
            raise InputError(f"{root}: holds the splits {', '.join(splits)}; pass split folders (e.g. {root / splits[0]})")
        raise InputError(f"{root}: not an Argoverse 2 split or log folder (no {LIDAR_DIR} nor <log_id>/{LIDAR_DIR})")
    stray = [p for p in children if not _is_log(p)]
    if stray:
        raise InputError(f"{stray[0]}: no {LIDAR_DIR} folder, so not an Argoverse 2 log (split folder {root})")
    return logs


def _listed_logs(path: Path) -> dict[str, int]:
    """``--logs FILE``: log ids, one per line (blank lines and ``#`` comments skipped) -> line number."""
    listed: dict[str, int] = {}
    for lineno, line in enumerate(read_text_file(path, "log list").splitlines(), 1):
        log = line.strip()
        if not log or log.startswith("#"):
            continue
        if len(log.split()) != 1 or "/" in log or "\\" in log or log in (".", ".."):
            raise InputError(f"{path}:{lineno}: '{log}' is not a log id")
        if log in listed:
            raise InputError(f"{path}:{lineno}: log '{log}' already listed on line {listed[log]}")
        listed[log] = lineno
    if not listed:
        raise InputError(f"{path}: log list names no logs")
    return listed


def log_dirs(roots: Sequence[Path], logs: Path | None = None) -> list[Path]:
    """The log folders of ``roots`` (each a split or a log folder), sorted by log id; with ``logs``
    (a file of log ids) only those, each of which must be found."""
    if not roots:
        raise InputError("ingest av2: no Argoverse 2 folder given")
    found: dict[str, Path] = {}
    for root in roots:
        for log in _logs_of_root(Path(root)):
            if log.name in found and found[log.name].resolve() != log.resolve():
                raise InputError(f"{log}: log {log.name} is also {found[log.name]}; give each log once")
            found[log.name] = log
    if logs is not None:
        listed = _listed_logs(Path(logs))
        absent = [log for log in listed if log not in found]
        if absent:
            raise InputError(f"{logs}:{listed[absent[0]]}: log '{absent[0]}' is in none of the given folders")
        found = {log: path for log, path in found.items() if log in listed}
    return [found[log] for log in sorted(found)]


def sweep_timestamps(log: Path) -> list[int]:
    """The timestamps of ``log``'s sweep files, in time order."""
    stamps = []
    for p in (log / LIDAR_DIR).glob("*.feather"):
        if not p.stem.isdigit():
            raise InputError(f"{p}: file name is not a timestamp in ns")
        stamps.append(int(p.stem))
    if not stamps:
        raise InputError(f"{log / LIDAR_DIR}: no .feather sweeps")
    return sorted(stamps)


# ---------------------------------------------------------------- planning (every file checked)


@dataclass(frozen=True, eq=False)
class _FrameTask:
    log_id: str
    frame_index: int
    timestamp_ns: int
    sweep_path: str
    label_path: str  # annotations.feather (named in errors about the boxes)
    pose: np.ndarray
    cuboids: Cuboids | None  # None: kept without labels

    def digest(self) -> dict:
        """The shard key's part of this frame: the sweep's content, its cuboids and pose."""
        return {"sweep": sha256_file(Path(self.sweep_path)), "cuboids": None if self.cuboids is None else self.cuboids.digest(),
                "pose": self.pose.reshape(-1).tolist()}


def scene_id_of(log_id: str, timestamp_ns: int) -> str:
    return f"{log_id}_{timestamp_ns}"


def _log_tasks(log: Path, keep_unlabeled: bool) -> list[_FrameTask]:
    stamps = sweep_timestamps(log)
    for ts in stamps:
        check_sweep_file(log / LIDAR_DIR / f"{ts}.feather")
    labels = log / ANNOTATIONS
    if labels.exists():
        cuboids = read_annotations(labels, stamps)
    elif keep_unlabeled:
        cuboids = {}
    else:
        raise InputError(f"{labels}: no such file, so the log's sweeps have no labels ({UNLABELED_HINT})")
    unlabeled = [ts for ts in stamps if ts not in cuboids]
    if unlabeled and not keep_unlabeled:
        raise InputError(f"{labels}: no cuboid for sweep {unlabeled[0]} ({len(unlabeled)} of {len(stamps)} sweeps unlabeled; {UNLABELED_HINT})")
    poses = read_city_poses(log / POSES, stamps)
    tasks = []
    for position, ts in enumerate(stamps):
        if ts not in poses:
            raise InputError(f"{log / POSES}: no pose for sweep {ts} ({LIDAR_DIR / f'{ts}.feather'})")
        check_name(scene_id_of(log.name, ts), "scene id (log folder and timestamp)", log / LIDAR_DIR / f"{ts}.feather")
        for category in sorted(set(cuboids[ts].categories)) if ts in cuboids else ():
            check_name(category, "category", labels)  # kept as the label of other classes: one rule for labels
        tasks.append(_FrameTask(log.name, position, ts, str(log / LIDAR_DIR / f"{ts}.feather"), str(labels), poses[ts], cuboids.get(ts)))
    return tasks


# ---------------------------------------------------------------- per-frame conversion (pure)


def frame_boxes(scene_id: str, cuboids: Cuboids | None, points: np.ndarray) -> Boxes:
    """The ``boxes`` rows of one sweep: mapped labels, difficulty, our point counts, track ids."""
    from ss3dctl.geometry.inside import count_points_in_boxes

    if cuboids is None or not len(cuboids):
        return make_boxes(scene_id=np.zeros(0, object), label=np.zeros(0, object), boxes=np.zeros((0, 7)),
                          difficulty=np.zeros(0, np.int8), num_points=np.zeros(0, np.int32), track_id=np.zeros(0, object))
    labels = np.asarray([CATEGORY_CLASS.get(c, c) for c in cuboids.categories], dtype=object)
    num_points = count_points_in_boxes(points[:, :3], cuboids.boxes)
    distance = np.hypot(cuboids.boxes[:, 0], cuboids.boxes[:, 1])
    return make_boxes(
        scene_id=np.full(len(cuboids), scene_id, dtype=object),
        label=labels,
        boxes=cuboids.boxes,
        difficulty=av2_difficulty(labels, num_points, distance),
        num_points=num_points,
        source=SOURCE_GROUND_TRUTH,
        score=1.0,
        box_index=np.arange(len(cuboids), dtype=np.int32),
        track_id=np.asarray(cuboids.track_ids, dtype=object),
    )


def _load_frame(task: _FrameTask) -> tuple[Scene, Boxes]:
    """One sweep in, its scene and boxes out (pure: reads only the task's sweep file)."""
    points = read_sweep(Path(task.sweep_path))
    scene_id = scene_id_of(task.log_id, task.timestamp_ns)
    boxes = frame_boxes(scene_id, task.cuboids, points)
    where = f"{task.label_path} (timestamp {task.timestamp_ns})"
    check_box_values(boxes, where)
    validate_values(boxes_to_table(boxes), "boxes", where)
    scene = Scene(
        scene_id=scene_id,
        points=points,
        sequence_id=task.log_id,
        frame_index=task.frame_index,
        timestamp_ns=task.timestamp_ns,
        ego_pose=task.pose,
        sensor=SENSOR,
        source=f"av2:{task.log_id}/{LIDAR_DIR.as_posix()}/{task.timestamp_ns}.feather",
        calib=None,
    )
    return scene, boxes


class IngestAv2Step(PipelineStep):
    """``ingest av2`` on the step engine: one task per ``per_shard`` sweeps (logs by id, sweeps by time).

    A shard is keyed by the content of its sweep files and by the cuboids and poses read for them."""

    name = STEP

    def __init__(self, roots: Sequence[Path], out: Path, config: Av2IngestConfig, logs: Path | None = None):
        super().__init__([out])
        self.roots, self.config, self.logs = [Path(r) for r in roots], config, None if logs is None else Path(logs)
        self.frames: list[_FrameTask] = []

    def prepare(self) -> None:
        logs = log_dirs(self.roots, self.logs)
        self.extra_roots = list(logs)
        self.frames = [frame for log in logs for frame in _log_tasks(log, self.config.keep_unlabeled)]

    def settings(self) -> dict:
        # keep_unlabeled only decides which sweeps are accepted; whether a frame has labels is in its digest
        return {"sensor": SENSOR, "per_shard": self.config.per_shard}

    def tasks(self) -> list[Task]:
        n = self.config.per_shard
        chunks = [self.frames[i : i + n] for i in range(0, len(self.frames), n)]
        return [Task(i, ((0, f"scenes/{shard_name(i)}"), (0, f"boxes/{shard_name(i)}")),
                     params=[[f.log_id, f.timestamp_ns, f.frame_index] for f in chunk], payload=tuple(chunk))
                for i, chunk in enumerate(chunks)]

    def fingerprint(self, task: Task) -> str:
        return json_digest({"step": STEP, "settings": self.settings(), "params": task.params,
                            "frames": [f.digest() for f in task.payload]})

    def run_shard(self, task: Task) -> dict:
        return write_frames_shard(self.outs[0], task, [_load_frame(f) for f in task.payload], STEP)

    def without_labels(self) -> list[str]:
        return [f"{f.log_id}_{f.timestamp_ns}" for f in self.frames if f.cuboids is None]

    def manifest_extra(self) -> dict:
        return {SCENES_WITHOUT_LABELS: self.without_labels()}

    def finalize(self, counts: list[dict]) -> dict:
        head = {"step": STEP, "out": str(self.outs[0]), "roots": [str(r) for r in self.roots],
                "logs": len({f.log_id for f in self.frames}), "unlabeled_scenes": len(self.without_labels()), "sensor": SENSOR}
        return stats_of(counts).summary(**head)


def ingest_av2(roots: Path | Sequence[Path], out: Path, config: Av2IngestConfig | None = None, logs: Path | None = None,
               executor: ExecutorConfig | None = None, force: bool = False) -> dict:
    """Ingest the Argoverse 2 logs of ``roots`` (split or log folders) into ``out``; returns the summary.

    Annotations, poses and every sweep's columns are checked before anything is written; a rerun
    keeps every shard whose inputs are unchanged (:mod:`ss3dctl.engine.pipeline`); ``skipped``
    says nothing had to be written.
    """
    config = config or Av2IngestConfig()
    config.validate()
    roots = [Path(roots)] if isinstance(roots, (str, Path)) else [Path(r) for r in roots]
    summary = run_step(IngestAv2Step(roots, Path(out), config, logs), executor or ExecutorConfig(), force=force)
    if summary.get("finalized"):
        summary["skipped"] = summary["shards_written"] == 0
    return summary
