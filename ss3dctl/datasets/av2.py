"""Argoverse 2 sensor ingest: the converted layout of ``shared/data/argoverse2-sensor-samples``.

Layout read (``ROOT`` holds log folders, or is one log folder itself)::

    ROOT/<log_id>/lidar/<timestamp_ns>.bin     float32 x, y, z, intensity (0-255), ego-vehicle frame
    ROOT/<log_id>/labels/<timestamp_ns>.json   {"log_id", "timestamp_ns", "cuboids": [...]}
    ROOT/<log_id>/poses.json                   {"<timestamp_ns>": {"city_SE3_egovehicle": {qw, qx, qy, qz, tx_m, ty_m, tz_m}}}

Frames: the AV2 ego-vehicle frame is already ours (x forward, y left, z up, metres); points and
boxes stay in it (its origin is the rear axle, so the ground lies near z = -0.4 here rather than
KITTI's -1.73). A cuboid's ``center_xyz_m`` is its geometric centre, ``lwh_m`` its length, width,
height, so a box is ``[centre, l, w, h, yaw]`` with yaw taken from ``quat_wxyz`` (and checked
against ``yaw_rad`` when both are there). Intensity is divided by 255 into [0, 1]. ``ego_pose`` is
``city_SE3_egovehicle`` as a 4x4 world <- LiDAR transform.

Scenes: ``scene_id`` ``<log_id>_<timestamp_ns>``, ``sequence_id`` the log id, ``frame_index`` the
position in the log by timestamp, ``timestamp_ns`` the file's. Boxes keep ``track_uuid`` as
``track_id`` and their position in the cuboid list as ``box_index``.

Labels (:data:`CATEGORY_CLASS`): REGULAR_VEHICLE (cars, vans, SUVs, pickups: AV2's car class)
-> Car; PEDESTRIAN -> Pedestrian; BICYCLIST, MOTORCYCLIST -> Cyclist. Every other category keeps
its AV2 name with difficulty -1, the way KITTI keeps Van and Truck: LARGE_VEHICLE, BUS, BOX_TRUCK,
TRUCK, ... are not cars, and BICYCLE / MOTORCYCLE are the vehicles without a rider.

Difficulty of Car/Pedestrian/Cyclist: AV2 has no image truncation or occlusion, so it follows the
synthetic data's table on the two measures it has, BEV distance of the centre from the ego origin
and points inside the box: easy < 30 m and >= 50 points, moderate < 50 m and >= 15 points, hard
>= 5 points at any range, otherwise -1 (ignored). ``num_points`` is our own count
(:func:`~ss3dctl.geometry.inside.count_points_in_boxes`); on the samples it equals the file's
``num_interior_pts`` for every cuboid.

Bad input (a missing or malformed field, a pose that is not a rigid transform, a sweep without
labels or pose, a label file whose timestamp is not its file name) raises one-line
:class:`~ss3dctl.errors.InputError` naming the file; every label and pose file is checked before
anything is written, point files while loading (the step engine then removes what it wrote).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from ss3dctl.kitti.ingest import check_point_file, read_xyzi_bin, write_frames_shard
from ss3dctl.datasets.stats import stats_of
from ss3dctl.errors import ConfigError, InputError
from ss3dctl.engine.executor import ExecutorConfig
from ss3dctl.engine.pipeline import PipelineStep, Task, json_digest, run_step
from ss3dctl.tables.boxes import Boxes, boxes_to_table, check_box_values, make_boxes
from ss3dctl.tables.scenes import DEFAULT_SCENES_PER_SHARD, Scene, check_scene_points
from ss3dctl.tables.common import CLASSES, SOURCE_GROUND_TRUTH, validate_values
from ss3dctl.tables.names import check_name
from ss3dctl.engine.shards import sha256_file, shard_name
from ss3dctl.tracking import rigid_problem

__all__ = ["STEP", "CATEGORY_CLASS", "av2_difficulty", "read_poses", "read_cuboids", "read_sweep", "log_dirs", "IngestAv2Step", "ingest_av2"]

STEP = "ingest-av2"
SENSOR = "AV2-2xVLP-32C"
INTENSITY_MAX = 255.0
CATEGORY_CLASS = {"REGULAR_VEHICLE": "Car", "PEDESTRIAN": "Pedestrian", "BICYCLIST": "Cyclist", "MOTORCYCLIST": "Cyclist"}
# (max BEV distance m, min points) per difficulty level 0, 1, 2; anything else is -1.
DIFFICULTY_RULES = ((30.0, 50), (50.0, 15), (math.inf, 5))
CUBOID_FIELDS = ("category", "track_uuid", "center_xyz_m", "lwh_m", "num_interior_pts")
POSE_FIELDS = ("qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")
YAW_TOL = 1e-4  # rad between quat_wxyz and yaw_rad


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


def quaternion_matrix(w: float, x: float, y: float, z: float) -> np.ndarray:
    """3x3 rotation of a unit quaternion (not normalised: a non-unit one gives a non-rigid matrix)."""
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _read_json(path: Path, what: str):
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise InputError(f"{path}: no such {what} file") from None
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise InputError(f"{path}: unreadable {what} file ({type(exc).__name__})") from None


def _numbers(value, n: int) -> list[float] | None:
    if not isinstance(value, (list, tuple)) or len(value) != n:
        return None
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value):
        return None
    return [float(v) for v in value]


def read_poses(path: Path) -> dict[int, np.ndarray]:
    """``poses.json`` -> {timestamp_ns: 4x4 world <- ego}; refuses missing fields and non-rigid poses."""
    data = _read_json(path, "poses")
    if not isinstance(data, dict):
        raise InputError(f"{path}: poses file is not a JSON object keyed by timestamp")
    poses = {}
    for key, entry in data.items():
        if not str(key).isdigit():
            raise InputError(f"{path}: pose key '{key}' is not a timestamp in ns")
        pose = entry.get("city_SE3_egovehicle") if isinstance(entry, dict) else None
        if not isinstance(pose, dict):
            raise InputError(f"{path}: pose {key} lacks 'city_SE3_egovehicle'")
        missing = [f for f in POSE_FIELDS if f not in pose]
        if missing:
            raise InputError(f"{path}: pose {key} lacks field(s) {', '.join(missing)}")
        values = _numbers([pose[f] for f in POSE_FIELDS], len(POSE_FIELDS))
        if values is None:
            raise InputError(f"{path}: pose {key} has a non-numeric or non-finite value")
        qw, qx, qy, qz, tx, ty, tz = values
        m = np.eye(4)
        m[:3, :3] = quaternion_matrix(qw, qx, qy, qz)
        m[:3, 3] = [tx, ty, tz]
        problem = rigid_problem(m)
        if problem:
            raise InputError(f"{path}: pose {key} is not a rigid transform: {problem}")
        poses[int(key)] = m
    return poses


@dataclass(frozen=True, eq=False)
class Cuboids:
    """The cuboids of one label file, in file order."""

    categories: list[str]
    track_ids: list[str]
    boxes: np.ndarray  # (N, 7) ego frame
    file_num_points: np.ndarray  # (N,) the file's num_interior_pts

    def __len__(self) -> int:
        return len(self.categories)


def _yaw(cuboid: dict, where: str) -> float:
    quat = _numbers(cuboid.get("quat_wxyz"), 4) if "quat_wxyz" in cuboid else None
    yaw_rad = cuboid.get("yaw_rad")
    if "quat_wxyz" in cuboid and quat is None:
        raise InputError(f"{where}: 'quat_wxyz' is not 4 finite numbers")
    if yaw_rad is not None and _numbers([yaw_rad], 1) is None:
        raise InputError(f"{where}: 'yaw_rad' is not a finite number")
    if quat is None and yaw_rad is None:
        raise InputError(f"{where}: cuboid lacks its yaw ('quat_wxyz' or 'yaw_rad')")
    if quat is None:
        return float(yaw_rad)
    w, x, y, z = quat
    if abs(math.sqrt(w * w + x * x + y * y + z * z) - 1.0) > 1e-4:
        raise InputError(f"{where}: 'quat_wxyz' is not a unit quaternion")
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    if yaw_rad is not None and abs((yaw - float(yaw_rad) + math.pi) % (2 * math.pi) - math.pi) > YAW_TOL:
        raise InputError(f"{where}: 'yaw_rad' {float(yaw_rad):.6f} disagrees with 'quat_wxyz' (yaw {yaw:.6f})")
    return yaw


def read_cuboids(path: Path, log_id: str | None = None, timestamp_ns: int | None = None) -> Cuboids:
    """A ``labels/<ts>.json`` file; refuses missing fields and a log id / timestamp that is not the file's."""
    from ss3dctl.geometry.boxes import wrap_angle

    path = Path(path)
    data = _read_json(path, "label")
    if not isinstance(data, dict) or not isinstance(data.get("cuboids"), list):
        raise InputError(f"{path}: label file lacks its 'cuboids' list")
    if timestamp_ns is not None and "timestamp_ns" in data and data["timestamp_ns"] != timestamp_ns:
        raise InputError(f"{path}: timestamp_ns {data['timestamp_ns']} is not the file's {timestamp_ns} (frames out of order)")
    if log_id is not None and "log_id" in data and data["log_id"] != log_id:
        raise InputError(f"{path}: log_id '{data['log_id']}' is not its folder's '{log_id}'")
    cats, tracks, boxes, counts = [], [], [], []
    for i, cuboid in enumerate(data["cuboids"]):
        where = f"{path}: cuboid {i}"
        if not isinstance(cuboid, dict):
            raise InputError(f"{where} is not a JSON object")
        missing = [f for f in CUBOID_FIELDS if f not in cuboid]
        if missing:
            raise InputError(f"{where} lacks field(s) {', '.join(missing)}")
        centre = _numbers(cuboid["center_xyz_m"], 3)
        lwh = _numbers(cuboid["lwh_m"], 3)
        if centre is None or lwh is None:
            raise InputError(f"{where}: 'center_xyz_m' and 'lwh_m' must be 3 finite numbers each")
        if min(lwh) <= 0:
            raise InputError(f"{where}: non-positive size lwh_m {lwh}")
        n = cuboid["num_interior_pts"]
        if not isinstance(n, int) or isinstance(n, bool) or n < 0:
            raise InputError(f"{where}: 'num_interior_pts' is not a count")
        if not isinstance(cuboid["category"], str) or not isinstance(cuboid["track_uuid"], str):
            raise InputError(f"{where}: 'category' and 'track_uuid' must be strings")
        check_name(cuboid["category"], "category", where)  # kept as the label of other classes: one rule for labels
        cats.append(cuboid["category"])
        tracks.append(cuboid["track_uuid"])
        boxes.append([*centre, *lwh, wrap_angle(_yaw(cuboid, where))])
        counts.append(n)
    return Cuboids(cats, tracks, np.asarray(boxes, np.float64).reshape(-1, 7), np.asarray(counts, np.int64))


def read_sweep(path: Path) -> np.ndarray:
    """A sweep ``.bin`` as ``(N, 4)`` float32 with intensity scaled from 0-255 to [0, 1]."""
    path = Path(path)
    points = read_xyzi_bin(path)
    intensity = points[:, 3]
    if not np.isfinite(intensity).all() or intensity.min() < 0 or intensity.max() > INTENSITY_MAX:
        raise InputError(f"{path}: intensity outside 0-255")
    out = points.astype(np.float32, copy=True)
    out[:, 3] = intensity / np.float32(INTENSITY_MAX)
    check_scene_points(out, str(path))
    return out


def log_dirs(root: Path) -> list[Path]:
    """The log folders of ``root`` (sorted by log id), or ``[root]`` if it is one log."""
    root = Path(root)
    if not root.is_dir():
        raise InputError(f"{root}: no such Argoverse 2 root folder")
    if (root / "lidar").is_dir():
        return [root]
    logs = sorted(p for p in root.iterdir() if p.is_dir() and (p / "lidar").is_dir())
    if not logs:
        raise InputError(f"{root}: not an Argoverse 2 root (no <log>/lidar folder)")
    return logs


def _timestamps(folder: Path, suffix: str) -> list[int]:
    stamps = []
    for p in sorted(folder.glob(f"*{suffix}")):
        if not p.stem.isdigit():
            raise InputError(f"{p}: file name is not a timestamp in ns")
        stamps.append(int(p.stem))
    return sorted(stamps)


@dataclass(frozen=True, eq=False)
class _FrameTask:
    log_id: str
    frame_index: int
    timestamp_ns: int
    sweep_path: str
    label_path: str
    pose: np.ndarray
    cuboids: Cuboids


def scene_id_of(log_id: str, timestamp_ns: int) -> str:
    return f"{log_id}_{timestamp_ns}"


def _prepare_tasks(logs: Sequence[Path]) -> list[_FrameTask]:
    """Check every label and pose file of every log before anything is written."""
    tasks = []
    for log in logs:
        stamps = _timestamps(log / "lidar", ".bin")
        if not stamps:
            raise InputError(f"{log / 'lidar'}: no .bin sweeps")
        labelled = set(_timestamps(log / "labels", ".json")) if (log / "labels").is_dir() else set()
        poses = read_poses(log / "poses.json")
        for position, ts in enumerate(stamps):
            sweep = log / "lidar" / f"{ts}.bin"
            check_name(scene_id_of(log.name, ts), "scene id (log folder and timestamp)", sweep)
            check_point_file(sweep)
            label = log / "labels" / f"{ts}.json"
            if ts not in labelled:
                raise InputError(f"{label}: no such label file for sweep {sweep.name}")
            if ts not in poses:
                raise InputError(f"{log / 'poses.json'}: no pose for sweep {sweep.name}")
            cuboids = read_cuboids(label, log.name, ts)
            tasks.append(_FrameTask(log.name, position, ts, str(sweep), str(label), poses[ts], cuboids))
        orphans = sorted(labelled - set(stamps))
        if orphans:
            raise InputError(f"{log / 'labels' / (str(orphans[0]) + '.json')}: label file without a sweep")
    return tasks


def frame_boxes(scene_id: str, cuboids: Cuboids, points: np.ndarray) -> Boxes:
    """The ``boxes`` rows of one sweep: mapped labels, difficulty, our point counts, track ids."""
    from ss3dctl.geometry.inside import count_points_in_boxes

    labels = np.asarray([CATEGORY_CLASS.get(c, c) for c in cuboids.categories], dtype=object)
    num_points = count_points_in_boxes(points[:, :3], cuboids.boxes) if len(cuboids) else np.zeros(0, np.int32)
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
    """One sweep in, its scene and boxes out (pure: reads only the task's files)."""
    points = read_sweep(Path(task.sweep_path))
    scene_id = scene_id_of(task.log_id, task.timestamp_ns)
    boxes = frame_boxes(scene_id, task.cuboids, points)
    check_box_values(boxes, task.label_path)
    validate_values(boxes_to_table(boxes), "boxes", task.label_path)  # row i is cuboid i of the file
    scene = Scene(
        scene_id=scene_id,
        points=points,
        sequence_id=task.log_id,
        frame_index=task.frame_index,
        timestamp_ns=task.timestamp_ns,
        ego_pose=task.pose,
        sensor=SENSOR,
        source=f"av2:{task.log_id}/lidar/{task.timestamp_ns}.bin",
        calib=None,
    )
    return scene, boxes


class IngestAv2Step(PipelineStep):
    """``ingest av2`` on the step engine: one task per ``per_shard`` sweeps (logs by id, sweeps by time).

    A shard is keyed by the content of its sweeps' ``.bin``, label and ``poses.json`` files."""

    name = STEP

    def __init__(self, root: Path, out: Path, per_shard: int):
        super().__init__([out])
        self.root, self.per_shard = Path(root), int(per_shard)
        self.frames: list[_FrameTask] = []

    def prepare(self) -> None:
        logs = log_dirs(self.root)
        self.extra_roots = list(logs)
        self.frames = _prepare_tasks(logs)  # every label and pose file checked

    def settings(self) -> dict:
        return {"sensor": SENSOR, "per_shard": self.per_shard}

    def tasks(self) -> list[Task]:
        chunks = [self.frames[i : i + self.per_shard] for i in range(0, len(self.frames), self.per_shard)]
        return [Task(i, ((0, f"scenes/{shard_name(i)}"), (0, f"boxes/{shard_name(i)}")),
                     params=[[f.log_id, f.timestamp_ns, f.frame_index] for f in chunk], payload=tuple(chunk))
                for i, chunk in enumerate(chunks)]

    def fingerprint(self, task: Task) -> str:
        files = [sha256_file(Path(p)) for f in task.payload
                 for p in (f.sweep_path, f.label_path, Path(f.sweep_path).parent.parent / "poses.json")]
        return json_digest({"step": STEP, "settings": self.settings(), "params": task.params, "files": files})

    def run_shard(self, task: Task) -> dict:
        return write_frames_shard(self.outs[0], task, [_load_frame(f) for f in task.payload], STEP)

    def finalize(self, counts: list[dict]) -> dict:
        head = {"step": STEP, "out": str(self.outs[0]), "root": str(self.root), "logs": len({f.log_id for f in self.frames}), "sensor": SENSOR}
        return stats_of(counts).summary(**head)


def ingest_av2(root: Path, out: Path, per_shard: int = DEFAULT_SCENES_PER_SHARD, executor: ExecutorConfig | None = None,
               force: bool = False) -> dict:
    """Ingest the Argoverse 2 logs under ``root`` into ``out``; returns the summary.

    Every label and pose file is checked before anything is written; a rerun keeps every shard whose
    files are unchanged (:mod:`ss3dctl.engine.pipeline`); ``skipped`` says nothing had to be written.
    """
    if int(per_shard) < 1:
        raise ConfigError(f"per_shard must be >= 1, got {per_shard}")
    summary = run_step(IngestAv2Step(Path(root), Path(out), int(per_shard)), executor or ExecutorConfig(), force=force)
    if summary.get("finalized"):
        summary["skipped"] = summary["shards_written"] == 0
    return summary
