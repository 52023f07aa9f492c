"""In-memory records for scenes and boxes, and their conversion to and from Arrow tables.

Shards of a dataset are *aligned*: ``boxes/part-00003.parquet`` holds the boxes of exactly the scenes
in ``scenes/part-00003.parquet``, so per-shard steps read one pair and write one pair.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import pyarrow as pa

from ss3dctl.errors import InputError
from ss3dctl.schema import SOURCE_GROUND_TRUTH
from ss3dctl.shards import box_columns, boxes_from_table, points_from_arrow, points_to_arrow

DEFAULT_SCENES_PER_SHARD = 32


@dataclass
class Scene:
    """One LiDAR sweep. ``points`` is ``(N, 4)`` float32 ``[x, y, z, intensity]`` in the LiDAR frame."""

    scene_id: str
    points: np.ndarray
    sequence_id: str = ""
    frame_index: int = 0
    timestamp_ns: int = 0
    ego_pose: np.ndarray = field(default_factory=lambda: np.eye(4))
    sensor: str = ""
    source: str = ""
    calib: dict | None = None


@dataclass
class Boxes:
    """Boxes of one or more scenes, column-wise. ``boxes`` is ``(N, 7)``."""

    scene_id: np.ndarray  # (N,) str
    label: np.ndarray  # (N,) str
    boxes: np.ndarray  # (N, 7)
    difficulty: np.ndarray  # (N,) int8
    num_points: np.ndarray  # (N,) int32
    source: np.ndarray  # (N,) str
    score: np.ndarray  # (N,) float32
    box_index: np.ndarray  # (N,) int32
    track_id: np.ndarray | None = None  # (N,) str or None entries
    truncation: np.ndarray | None = None
    occlusion: np.ndarray | None = None
    bbox_2d: np.ndarray | None = None  # (N, 4)

    def __len__(self) -> int:
        return len(self.scene_id)

    @staticmethod
    def empty() -> "Boxes":
        return make_boxes([], [], np.zeros((0, 7)))

    def take(self, idx) -> "Boxes":
        idx = np.asarray(idx, dtype=np.int64)
        kw = {}
        for name in ("scene_id", "label", "boxes", "difficulty", "num_points", "source", "score", "box_index"):
            kw[name] = getattr(self, name)[idx]
        for name in ("track_id", "truncation", "occlusion", "bbox_2d"):
            value = getattr(self, name)
            kw[name] = None if value is None else value[idx]
        return Boxes(**kw)


def make_boxes(
    scene_id,
    label,
    boxes,
    difficulty=None,
    num_points=None,
    source=SOURCE_GROUND_TRUTH,
    score=None,
    box_index=None,
    track_id=None,
    truncation=None,
    occlusion=None,
    bbox_2d=None,
) -> Boxes:
    """Build a :class:`Boxes` with defaults: difficulty 0, num_points 0, score 1, box_index 0..N-1."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    n = len(boxes)

    def full(value, dtype, default):
        if value is None:
            return np.full(n, default, dtype=dtype)
        arr = np.asarray(value)
        if arr.ndim == 0:
            return np.full(n, arr.item(), dtype=dtype)
        return arr.astype(dtype)

    return Boxes(
        scene_id=full(scene_id, object, ""),
        label=full(label, object, ""),
        boxes=boxes,
        difficulty=full(difficulty, np.int8, 0),
        num_points=full(num_points, np.int32, 0),
        source=full(source, object, SOURCE_GROUND_TRUTH),
        score=full(score, np.float32, 1.0),
        box_index=np.arange(n, dtype=np.int32) if box_index is None else np.asarray(box_index, np.int32),
        track_id=None if track_id is None else np.asarray(track_id, dtype=object),
        truncation=None if truncation is None else np.asarray(truncation, np.float32),
        occlusion=None if occlusion is None else np.asarray(occlusion, np.int8),
        bbox_2d=None if bbox_2d is None else np.asarray(bbox_2d, np.float32).reshape(-1, 4),
    )


def concat_boxes(parts: Sequence[Boxes]) -> Boxes:
    parts = [p for p in parts if len(p)]
    if not parts:
        return Boxes.empty()
    kw = {}
    for name in ("scene_id", "label", "boxes", "difficulty", "num_points", "source", "score", "box_index"):
        kw[name] = np.concatenate([getattr(p, name) for p in parts])
    for name, fill in (("track_id", None), ("truncation", np.nan), ("occlusion", -1), ("bbox_2d", np.nan)):
        if all(getattr(p, name) is None for p in parts):
            kw[name] = None
            continue
        cols = []
        for p in parts:
            value = getattr(p, name)
            if value is None:
                shape = (len(p), 4) if name == "bbox_2d" else (len(p),)
                value = np.full(shape, fill, dtype=object if name == "track_id" else np.float32)
            cols.append(value)
        kw[name] = np.concatenate(cols)
    return Boxes(**kw)


def boxes_to_table(b: Boxes) -> pa.Table:
    cols = {
        "scene_id": pa.array(list(b.scene_id), pa.string()),
        "box_index": pa.array(b.box_index, pa.int32()),
        "label": pa.array(list(b.label), pa.string()),
    }
    for name, values in box_columns(b.boxes).items():
        cols[name] = pa.array(values, pa.float32())
    cols["difficulty"] = pa.array(b.difficulty, pa.int8())
    cols["num_points"] = pa.array(b.num_points, pa.int32())
    cols["source"] = pa.array(list(b.source), pa.string())
    cols["track_id"] = pa.array(None if b.track_id is None else list(b.track_id), pa.string()) if b.track_id is not None else pa.nulls(len(b), pa.string())
    cols["score"] = pa.array(b.score, pa.float32())
    cols["truncation"] = pa.array(b.truncation, pa.float32()) if b.truncation is not None else pa.nulls(len(b), pa.float32())
    cols["occlusion"] = pa.array(b.occlusion, pa.int8()) if b.occlusion is not None else pa.nulls(len(b), pa.int8())
    if b.bbox_2d is not None:
        flat = pa.array(np.asarray(b.bbox_2d, np.float32).reshape(-1), pa.float32())
        cols["bbox_2d"] = pa.FixedSizeListArray.from_arrays(flat, 4)
    else:
        cols["bbox_2d"] = pa.nulls(len(b), pa.list_(pa.float32(), 4))
    return pa.table(cols)


def boxes_from_arrow(table: pa.Table) -> Boxes:
    n = table.num_rows

    def opt(name, dtype):
        if name not in table.column_names:
            return None
        col = table.column(name)
        if col.null_count == n and n > 0:
            return None
        return np.asarray(col.to_numpy(zero_copy_only=False), dtype=dtype) if dtype is not object else np.asarray(col.to_pylist(), dtype=object)

    bbox = None
    if "bbox_2d" in table.column_names and table.column("bbox_2d").null_count < n:
        rows = table.column("bbox_2d").to_pylist()
        bbox = np.array([r if r is not None else [np.nan] * 4 for r in rows], np.float32).reshape(-1, 4)
    return Boxes(
        scene_id=np.asarray(table.column("scene_id").to_pylist(), dtype=object),
        label=np.asarray(table.column("label").to_pylist(), dtype=object),
        boxes=boxes_from_table(table),
        difficulty=table.column("difficulty").to_numpy().astype(np.int8),
        num_points=table.column("num_points").to_numpy().astype(np.int32),
        source=np.asarray(table.column("source").to_pylist(), dtype=object),
        score=table.column("score").to_numpy().astype(np.float32),
        box_index=table.column("box_index").to_numpy().astype(np.int32),
        track_id=opt("track_id", object),
        truncation=opt("truncation", np.float32),
        occlusion=opt("occlusion", np.float32),
        bbox_2d=bbox,
    )


def scenes_to_table(scenes: Sequence[Scene]) -> pa.Table:
    poses = np.stack([np.asarray(s.ego_pose, np.float64).reshape(16) for s in scenes]) if scenes else np.zeros((0, 16))
    return pa.table(
        {
            "scene_id": pa.array([s.scene_id for s in scenes], pa.string()),
            "sequence_id": pa.array([s.sequence_id for s in scenes], pa.string()),
            "frame_index": pa.array([int(s.frame_index) for s in scenes], pa.int32()),
            "timestamp_ns": pa.array([int(s.timestamp_ns) for s in scenes], pa.int64()),
            "ego_pose": pa.FixedSizeListArray.from_arrays(pa.array(poses.reshape(-1), pa.float64()), 16),
            "num_points": pa.array([len(s.points) for s in scenes], pa.int32()),
            "points": points_to_arrow([s.points for s in scenes]),
            "sensor": pa.array([s.sensor for s in scenes], pa.string()),
            "source": pa.array([s.source for s in scenes], pa.string()),
            "calib": pa.array([json.dumps(s.calib) if s.calib is not None else None for s in scenes], pa.string()),
        }
    )


def scenes_from_arrow(table: pa.Table) -> list[Scene]:
    points = points_from_arrow(table.column("points"))
    poses = table.column("ego_pose").combine_chunks().flatten().to_numpy().reshape(-1, 4, 4)
    ids = table.column("scene_id").to_pylist()
    seq = table.column("sequence_id").to_pylist()
    frames = table.column("frame_index").to_pylist()
    stamps = table.column("timestamp_ns").to_pylist()
    sensors = table.column("sensor").to_pylist()
    sources = table.column("source").to_pylist()
    calibs = table.column("calib").to_pylist()
    return [
        Scene(
            scene_id=ids[i],
            points=points[i],
            sequence_id=seq[i],
            frame_index=frames[i],
            timestamp_ns=stamps[i],
            ego_pose=poses[i],
            sensor=sensors[i],
            source=sources[i],
            calib=json.loads(calibs[i]) if calibs[i] else None,
        )
        for i in range(table.num_rows)
    ]


def check_scene_points(points: np.ndarray, where: str) -> None:
    """One-line InputError for an empty cloud or non-finite coordinates."""
    if len(points) == 0:
        raise InputError(f"{where}: empty scene (no points)")
    if not np.isfinite(points[:, :3]).all():
        raise InputError(f"{where}: NaN or infinite point coordinates")


def check_box_values(b: Boxes, where: str) -> None:
    """One-line InputError for NaN/inf or non-positive box sizes (DontCare rows are exempt)."""
    if len(b) == 0:
        return
    real = np.array([lbl != "DontCare" for lbl in b.label], dtype=bool)
    boxes = b.boxes[real]
    if not np.isfinite(boxes).all():
        raise InputError(f"{where}: box with NaN or infinite values")
    if (boxes[:, 3:6] <= 0).any():
        raise InputError(f"{where}: box with non-positive size")


def bank_to_table(instance_id, scene_id, label, boxes, source, round_added, score, num_points, difficulty, points,
                  cls_loss=None, consistency=None) -> pa.Table:
    """A ``bank`` table: one row per instance, ``boxes (N, 7)``, ``points[i] (n_i, 4)`` in the box frame.

    Scalars broadcast to every row; ``cls_loss`` / ``consistency`` None means null (not measured).
    """
    boxes = np.asarray(boxes, dtype=np.float32).reshape(-1, 7)
    n = len(boxes)

    def col(value, dtype, arrow_type):
        if value is None:
            return pa.nulls(n, arrow_type)
        arr = np.asarray(value, dtype=dtype)
        return pa.array(np.full(n, arr.item(), dtype=dtype) if arr.ndim == 0 else arr, arrow_type)

    def strings(value):
        return pa.array([value] * n if isinstance(value, str) else list(value), pa.string())

    cols = {"instance_id": strings(instance_id), "scene_id": strings(scene_id), "label": strings(label)}
    cols.update({name: pa.array(values, pa.float32()) for name, values in box_columns(boxes).items()})
    cols.update(
        {
            "source": strings(source),
            "round_added": col(round_added, np.int32, pa.int32()),
            "score": col(score, np.float32, pa.float32()),
            "cls_loss": col(cls_loss, np.float32, pa.float32()),
            "consistency": col(consistency, np.float32, pa.float32()),
            "num_points": col(num_points, np.int32, pa.int32()),
            "difficulty": col(difficulty, np.int8, pa.int8()),
            "points": points_to_arrow(points),
        }
    )
    return pa.table(cols)
