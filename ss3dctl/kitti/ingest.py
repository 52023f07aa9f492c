"""KITTI 3D-object ingest: velodyne ``.bin`` + ``label_2`` + ``calib`` -> aligned scenes/boxes shards.

Layout read (``ROOT`` may be the object root or its ``training/`` folder itself)::

    ROOT/training/velodyne/<id>.bin           float32 x, y, z, intensity (or velodyne_reduced/)
    ROOT/training/label_2/<id>.txt            15 fields per object, camera (rectified) frame
    ROOT/training/calib/<id>.txt              P0..P3, R0_rect, Tr_velo_to_cam, Tr_imu_to_velo

Camera labels become LiDAR boxes (ARCHITECTURE.md): the bottom centre goes rect -> LiDAR through the
inverse of ``R0_rect @ Tr_velo_to_cam`` (4x4 homogeneous), then ``z += h/2``, ``dx, dy, dz = l, w, h``
and ``heading = wrap(-(ry + pi/2))``; the label/calib parsers and the conversion live in
:mod:`ss3dctl.kitti.format` (export, import and eval use the same ones).

Every input problem raises a one-line :class:`~ss3dctl.errors.InputError` naming the file (and line).
Labels, calibs and file sizes of all frames are checked before anything is written; point contents
are checked while loading, by the step engine (:mod:`ss3dctl.engine.pipeline`), which rolls back what a failed run wrote,
so bad input never leaves partial output.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from ss3dctl.errors import ConfigError, InputError, read_text_file
from ss3dctl.kitti.format import Calib, KittiLabels, camera_to_lidar_boxes, kitti_difficulty, read_calib, read_kitti_objects
from ss3dctl.datasets.stats import shard_counts, stats_of
from ss3dctl.engine.executor import ExecutorConfig
from ss3dctl.engine.pipeline import PipelineStep, Task, json_digest, run_step
from ss3dctl.tables.boxes import Boxes, check_box_values, concat_boxes, boxes_to_table, make_boxes
from ss3dctl.tables.scenes import DEFAULT_SCENES_PER_SHARD, Scene, check_scene_points, scenes_to_table
from ss3dctl.tables.common import CLASSES, SOURCE_GROUND_TRUTH, validate_values
from ss3dctl.tables.names import check_name
from ss3dctl.engine.shards import sha256_file, shard_name, write_parquet

__all__ = [
    "STEP",
    "read_velodyne",
    "resolve_training_dir",
    "frame_ids",
    "frame_boxes",
    "ingest_kitti",
]

STEP = "ingest-kitti"

_VELODYNE_DIRS = (("velodyne", "HDL-64E"), ("velodyne_reduced", "HDL-64E-reduced"))

# ---------------------------------------------------------------- labels and point clouds


def check_point_file(path: Path) -> None:
    """Refuse a missing, empty or truncated float32 ``x, y, z, intensity`` point file (KITTI, AV2)."""
    try:
        size = path.stat().st_size
    except FileNotFoundError:
        raise InputError(f"{path}: no such point cloud file") from None
    if size % 16:
        raise InputError(f"{path}: size {size} bytes is not a multiple of 16 (float32 x, y, z, intensity)")
    if size == 0:
        raise InputError(f"{path}: empty scene (no points)")


def write_frames_shard(out: Path, task: Task, loaded, step: str) -> dict:
    """Write an ingest task's ``(scene, boxes)`` frames as its scenes and boxes shards (KITTI, AV2);
    returns the shard's dataset counts."""
    scenes = [scene for scene, _ in loaded]
    boxes = concat_boxes([b for _, b in loaded])
    write_parquet(out / task.outputs[0][1], scenes_to_table(scenes), "scenes", step)
    write_parquet(out / task.outputs[1][1], boxes_to_table(boxes), "boxes", step)
    return shard_counts([len(s.points) for s in scenes], boxes)


def read_xyzi_bin(path: Path) -> np.ndarray:
    """The raw ``(N, 4)`` float32 rows of a checked point file (values not yet checked)."""
    check_point_file(path)
    try:
        return np.fromfile(path, dtype="<f4").reshape(-1, 4)
    except OSError as exc:
        raise InputError(f"{path}: unreadable point cloud ({type(exc).__name__})") from None


def read_velodyne(path: Path) -> np.ndarray:
    """A KITTI ``.bin`` as ``(N, 4)`` float32 ``[x, y, z, intensity]``; InputError if malformed or a
    point is NaN/inf, beyond ``tables.common.COORD_LIMIT_M`` or of an intensity outside [0, 1]."""
    path = Path(path)
    points = read_xyzi_bin(path)
    check_scene_points(points, str(path))
    return points.astype(np.float32, copy=False)


# ---------------------------------------------------------------- per-frame conversion (pure)


@dataclass(frozen=True, eq=False)
class _FrameTask:
    frame_id: str
    frame_index: int
    velo_path: str
    label_path: str
    source: str
    sensor: str
    labels: KittiLabels
    calib: Calib


def _difficulty(labels: KittiLabels) -> np.ndarray:
    n = len(labels)
    if n == 0:
        return np.zeros(0, np.int8)
    height = labels.bbox_2d[:, 3] - labels.bbox_2d[:, 1]
    diff = np.asarray(kitti_difficulty(height, labels.occlusion, labels.truncation), dtype=np.int8).reshape(n)
    keep = np.array([name in CLASSES for name in labels.names], dtype=bool)
    return np.where(keep, diff, np.int8(-1)).astype(np.int8)


def frame_boxes(frame_id: str, labels: KittiLabels, calib: Calib, points: np.ndarray) -> Boxes:
    """The ``boxes`` rows of one frame: LiDAR boxes (NaN for DontCare), difficulty, points per box."""
    from ss3dctl.geometry.inside import count_points_in_boxes

    n = len(labels)
    real = ~labels.dont_care
    boxes = np.full((n, 7), np.nan, np.float64)
    num_points = np.zeros(n, np.int32)
    if real.any():
        boxes[real] = camera_to_lidar_boxes(labels.boxes_cam[real], calib)
        num_points[real] = count_points_in_boxes(points, boxes[real])
    return make_boxes(
        scene_id=np.full(n, frame_id, dtype=object),
        label=np.asarray(labels.names, dtype=object),
        boxes=boxes,
        difficulty=_difficulty(labels),
        num_points=num_points,
        source=SOURCE_GROUND_TRUTH,
        score=1.0,
        box_index=np.arange(n, dtype=np.int32),
        truncation=labels.truncation,
        occlusion=labels.occlusion,
        bbox_2d=labels.bbox_2d,
    )


def _load_frame(task: _FrameTask) -> tuple[Scene, Boxes]:
    points = read_velodyne(Path(task.velo_path))  # finite, |x|,|y|,|z| <= 1000 m, intensity in [0, 1]
    boxes = frame_boxes(task.frame_id, task.labels, task.calib, points)
    check_box_values(boxes, task.label_path)
    # What is stored obeys the rules every reader applies (row i is the label file's line i + 1).
    validate_values(boxes_to_table(boxes), "boxes", task.label_path)
    scene = Scene(
        scene_id=task.frame_id,
        points=points,
        sequence_id="kitti",
        frame_index=task.frame_index,
        timestamp_ns=0,
        ego_pose=np.eye(4),
        sensor=task.sensor,
        source=task.source,
        calib=task.calib.to_dict(),
    )
    return scene, boxes


# ---------------------------------------------------------------- frame listing


def resolve_training_dir(root: Path) -> tuple[Path, Path, str]:
    """``(training dir, velodyne dir, sensor)`` for a KITTI object root or its ``training/`` folder."""
    root = Path(root)
    if not root.is_dir():
        raise InputError(f"{root}: no such KITTI root folder")
    for training in (root / "training", root):
        for name, sensor in _VELODYNE_DIRS:
            if (training / name).is_dir():
                return training, training / name, sensor
    raise InputError(f"{root}: not a KITTI object root (no training/velodyne or training/velodyne_reduced folder)")


def frame_ids(velodyne_dir: Path, split: Path | None = None) -> list[str]:
    """Frame ids: every ``*.bin`` in ``velodyne_dir`` (sorted), or those listed in ``split`` (file order)."""
    velodyne_dir = Path(velodyne_dir)
    if split is None:
        files = sorted(velodyne_dir.glob("*.bin"))
        if not files:
            raise InputError(f"{velodyne_dir}: no .bin point cloud files")
        return [check_name(p.stem, "file name (the scene id)", p) for p in files]  # one rule for every id (tables.common.NAME_RULE)
    split = Path(split)
    text = read_text_file(split, "split file", InputError)
    ids: list[str] = []
    seen: dict[str, int] = {}
    for lineno, line in enumerate(text.splitlines(), 1):
        frame = line.strip()
        if not frame or frame.startswith("#"):
            continue
        if frame.endswith(".bin"):
            frame = frame[:-4]
        check_name(frame, "frame id", f"{split}:{lineno}")
        if frame in seen:
            raise InputError(f"{split}:{lineno}: frame '{frame}' already listed on line {seen[frame]}")
        if not (velodyne_dir / f"{frame}.bin").is_file():
            raise InputError(f"{split}:{lineno}: frame '{frame}' has no point cloud {velodyne_dir / (frame + '.bin')}")
        seen[frame] = lineno
        ids.append(frame)
    if not ids:
        raise InputError(f"{split}: split file lists no frames")
    return ids


def _frame_index(frame: str, position: int) -> int:
    return int(frame) if frame.isdigit() and int(frame) < 2**31 else position


def _prepare_tasks(training: Path, velodyne: Path, sensor: str, ids: Sequence[str]) -> list[_FrameTask]:
    """Check every file of every frame (existence, .bin size, labels, calibs) before anything is written."""
    tasks = []
    for position, frame in enumerate(ids):
        velo = velodyne / f"{frame}.bin"
        check_point_file(velo)
        label_path = training / "label_2" / f"{frame}.txt"
        labels = read_kitti_objects(label_path)
        calib = read_calib(training / "calib" / f"{frame}.txt")
        tasks.append(
            _FrameTask(
                frame_id=frame,
                frame_index=_frame_index(frame, position),
                velo_path=str(velo),
                label_path=str(label_path),
                source=f"kitti:{training.name}/{velodyne.name}/{frame}.bin",
                sensor=sensor,
                labels=labels,
                calib=calib,
            )
        )
    return tasks


# ---------------------------------------------------------------- summary


# ---------------------------------------------------------------- entry point


class IngestKittiStep(PipelineStep):
    """``ingest kitti`` on the step engine: one task per ``per_shard`` frames (in id order).

    A shard is keyed by the content of its frames' ``.bin``, label and calib files (not by the
    root's path): the same frames copied elsewhere give the same shards; an edited label, another."""

    name = STEP

    def __init__(self, root: Path, out: Path, split: Path | None, per_shard: int):
        super().__init__([out])
        self.root, self.split, self.per_shard = Path(root), split, int(per_shard)
        self.frames: list[_FrameTask] = []

    def prepare(self) -> None:
        training, velodyne, self.sensor = resolve_training_dir(self.root)
        self.training, self.velodyne = training, velodyne
        self.extra_roots = [training]
        self.frames = _prepare_tasks(training, velodyne, self.sensor, frame_ids(velodyne, self.split))  # every file checked

    def settings(self) -> dict:
        return {"velodyne": self.velodyne.name, "sensor": self.sensor, "per_shard": self.per_shard}

    def tasks(self) -> list[Task]:
        chunks = [self.frames[i : i + self.per_shard] for i in range(0, len(self.frames), self.per_shard)]
        return [Task(i, ((0, f"scenes/{shard_name(i)}"), (0, f"boxes/{shard_name(i)}")),
                     params=[[f.frame_id, f.frame_index, f.source] for f in chunk], payload=tuple(chunk))
                for i, chunk in enumerate(chunks)]

    def fingerprint(self, task: Task) -> str:
        files = [sha256_file(Path(p)) for f in task.payload
                 for p in (f.velo_path, f.label_path, Path(f.label_path).parent.parent / "calib" / f"{f.frame_id}.txt")]
        return json_digest({"step": STEP, "settings": self.settings(), "params": task.params, "files": files})

    def run_shard(self, task: Task) -> dict:
        return write_frames_shard(self.outs[0], task, [_load_frame(f) for f in task.payload], STEP)

    def finalize(self, counts: list[dict]) -> dict:
        head = {"step": STEP, "out": str(self.outs[0]), "root": str(self.training),
                "split": None if self.split is None else str(self.split), "sensor": self.sensor}
        return stats_of(counts).summary(**head)


def ingest_kitti(
    root: Path,
    out: Path,
    split: Path | None = None,
    workers: int = 1,
    per_shard: int = DEFAULT_SCENES_PER_SHARD,
    executor: ExecutorConfig | None = None,
    force: bool = False,
) -> dict:
    """Ingest a KITTI object ``root`` (or its ``training/`` folder) into ``out``; returns the summary.

    Labels, calibs and file sizes of every frame are checked before anything is written. A rerun
    keeps every shard whose frames' files are unchanged and rewrites the others
    (:mod:`ss3dctl.engine.pipeline`); ``skipped`` says nothing had to be written.
    """
    if int(per_shard) < 1:
        raise ConfigError(f"per_shard must be >= 1, got {per_shard}")
    executor = executor or ExecutorConfig(workers=int(workers))
    summary = run_step(IngestKittiStep(Path(root), Path(out), split, int(per_shard)), executor, force=force)
    if summary.get("finalized"):
        summary["skipped"] = summary["shards_written"] == 0
    return summary
