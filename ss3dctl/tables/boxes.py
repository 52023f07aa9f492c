"""The ``boxes`` table (and ``gt_boxes``, the hidden full truth, with the same columns): one row per
3D box (key ``scene_id, box_index``); its schema (version 2 added ``instance_id``, version 3 the
mining record ``round_added``, ``cls_loss`` and ``consistency`` that a curated dataset carries), value
rules, :class:`Boxes` record, builder and reader."""

from __future__ import annotations

from typing import Sequence
from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from ss3dctl.errors import InputError
from ss3dctl.tables.common import box_columns, boxes_from_table
from ss3dctl.tables.common import (
    BOX_RANGES,
    BOX_SOURCES,
    DIFFICULTY,
    IOU,
    NON_NEGATIVE,
    OCCLUSION,
    SOURCE_GROUND_TRUTH,
    UNIT,
    TableRules,
    _box_fields,
    check_unique,
)

VERSION = 3
# column -> the version that added it (older files read it as null)
ADDED_COLUMNS = {"instance_id": 2, "round_added": 3, "cls_loss": 3, "consistency": 3}

BOXES = pa.schema(
    [
        pa.field("scene_id", pa.string(), nullable=False),
        pa.field("box_index", pa.int32(), nullable=False),  # position of the box in its source scene
        pa.field("label", pa.string(), nullable=False),
        *_box_fields(),
        pa.field("difficulty", pa.int8(), nullable=False),  # 0 easy, 1 moderate, 2 hard, -1 ignored
        pa.field("num_points", pa.int32(), nullable=False),
        pa.field("source", pa.string(), nullable=False),
        pa.field("track_id", pa.string(), nullable=True),  # one physical object across a sequence's frames
        pa.field("score", pa.float32(), nullable=False),  # 1.0 for annotations
        pa.field("truncation", pa.float32(), nullable=True),
        pa.field("occlusion", pa.int8(), nullable=True),
        pa.field("bbox_2d", pa.list_(pa.float32(), 4), nullable=True),  # KITTI image box, if any
        pa.field("instance_id", pa.string(), nullable=True),  # the bank instance a box is (break-background, compose, curate)
        # How a curated box was found (curate; null elsewhere): the round it entered the bank (0 = the
        # annotations) or whose teacher harvested it, and the mining criteria values it passed.
        pa.field("round_added", pa.int32(), nullable=True),
        pa.field("cls_loss", pa.float32(), nullable=True),  # DLF criterion value
        pa.field("consistency", pa.float32(), nullable=True),  # DCS criterion value (paired IoU)
    ]
)

RULES = TableRules(
    ranges={**BOX_RANGES, "box_index": NON_NEGATIVE, "difficulty": DIFFICULTY, "num_points": NON_NEGATIVE,
            "score": UNIT, "occlusion": OCCLUSION, "round_added": NON_NEGATIVE, "cls_loss": NON_NEGATIVE, "consistency": IOU},
    allowed={"source": BOX_SOURCES},
    non_empty=("scene_id", "label"),
    key=("scene_id", "box_index"),
    row_label=("scene_id", "scene"),
    dont_care_exempt=True,
    names=("scene_id", "label"),  # any label (KITTI's Van, DontCare, ...), but one that is a safe word of a label_2 line
)

KEY = RULES.key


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
    instance_id: np.ndarray | None = None  # (N,) str or None: the bank instance the box is
    round_added: np.ndarray | None = None  # (N,) int32, -1 = none (written as null)
    cls_loss: np.ndarray | None = None  # (N,) float32, NaN = none (written as null)
    consistency: np.ndarray | None = None  # (N,) float32, NaN = none (written as null)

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
        for name in OPTIONAL:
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
    instance_id=None,
    round_added=None,
    cls_loss=None,
    consistency=None,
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
        instance_id=None if instance_id is None else np.asarray(instance_id, dtype=object),
        round_added=None if round_added is None else full(round_added, np.int32, -1),
        cls_loss=None if cls_loss is None else full(cls_loss, np.float32, np.nan),
        consistency=None if consistency is None else full(consistency, np.float32, np.nan),
    )


# The optional columns of Boxes and each one's fill for the rows of a part that lacks it (concat_boxes).
OPTIONAL = ("track_id", "truncation", "occlusion", "bbox_2d", "instance_id", "round_added", "cls_loss", "consistency")
_FILL = {"track_id": (None, object), "truncation": (np.nan, np.float32), "occlusion": (-1, np.float32), "bbox_2d": (np.nan, np.float32),
         "instance_id": (None, object), "round_added": (-1, np.int32), "cls_loss": (np.nan, np.float32), "consistency": (np.nan, np.float32)}


def concat_boxes(parts: Sequence[Boxes]) -> Boxes:
    parts = [p for p in parts if len(p)]
    if not parts:
        return Boxes.empty()
    kw = {}
    for name in ("scene_id", "label", "boxes", "difficulty", "num_points", "source", "score", "box_index"):
        kw[name] = np.concatenate([getattr(p, name) for p in parts])
    for name in OPTIONAL:
        if all(getattr(p, name) is None for p in parts):
            kw[name] = None
            continue
        fill, dtype = _FILL[name]
        cols = []
        for p in parts:
            value = getattr(p, name)
            if value is None:
                shape = (len(p), 4) if name == "bbox_2d" else (len(p),)
                value = np.full(shape, fill, dtype=dtype)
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
    cols["instance_id"] = pa.array(list(b.instance_id), pa.string()) if b.instance_id is not None else pa.nulls(len(b), pa.string())
    cols["round_added"] = _masked(b.round_added, b.round_added < 0 if b.round_added is not None else None, pa.int32(), len(b))
    for name in ("cls_loss", "consistency"):
        value = getattr(b, name)
        cols[name] = _masked(value, np.isnan(value) if value is not None else None, pa.float32(), len(b))
    return pa.table(cols)


def _masked(values, missing, arrow_type, n: int) -> pa.Array:
    """``values`` as an Arrow column with the ``missing`` rows null (all null for ``values`` None)."""
    if values is None:
        return pa.nulls(n, arrow_type)
    return pa.array(values, arrow_type, mask=np.asarray(missing, dtype=bool))


def boxes_from_arrow(table: pa.Table, where: str = "boxes table") -> Boxes:
    """Boxes of a ``boxes``/``gt_boxes`` table; SchemaError if a (scene_id, box_index) repeats (the
    shards were validated one by one on read; this is the whole table)."""
    check_unique(table, "boxes", where)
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
        instance_id=opt("instance_id", object),
        round_added=_filled(table, "round_added", -1, np.int32),
        cls_loss=_filled(table, "cls_loss", np.nan, np.float32),
        consistency=_filled(table, "consistency", np.nan, np.float32),
    )


def _filled(table: pa.Table, name: str, fill, dtype) -> np.ndarray | None:
    """A nullable numeric column with its nulls as ``fill``; None when absent or all null."""
    if name not in table.column_names or table.column(name).null_count == table.num_rows:
        return None
    return np.asarray(table.column(name).fill_null(fill).to_numpy(zero_copy_only=False), dtype=dtype)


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
