"""The ``bank`` table: the instance bank, one row per instance (key ``instance_id``) with its points in
the box's own frame; its schema, value rules and builder."""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from ss3dctl.tables.common import box_columns, points_to_arrow
from ss3dctl.tables.common import (
    BANK_SOURCES,
    BOX_RANGES,
    CLASSES,
    DIFFICULTY,
    IOU,
    NON_NEGATIVE,
    POINTS_TYPE,
    UNIT,
    TableRules,
    _box_fields,
)

BANK = pa.schema(
    [
        pa.field("instance_id", pa.string(), nullable=False),  # unique in the bank
        pa.field("scene_id", pa.string(), nullable=False),
        pa.field("label", pa.string(), nullable=False),
        *_box_fields(),
        pa.field("source", pa.string(), nullable=False),  # sparse_annotation | pseudo
        pa.field("round_added", pa.int32(), nullable=False),  # 0 = the sparse annotations
        pa.field("score", pa.float32(), nullable=False),
        pa.field("cls_loss", pa.float32(), nullable=True),  # DLF criterion value
        pa.field("consistency", pa.float32(), nullable=True),  # DCS criterion value (paired IoU)
        pa.field("num_points", pa.int32(), nullable=False),  # DCF criterion value
        pa.field("difficulty", pa.int8(), nullable=False),
        pa.field("points", POINTS_TYPE, nullable=False),  # in the box's own frame
    ]
)

RULES = TableRules(
    ranges={**BOX_RANGES, "round_added": NON_NEGATIVE, "score": UNIT, "cls_loss": NON_NEGATIVE, "consistency": IOU,
            "num_points": NON_NEGATIVE, "difficulty": DIFFICULTY},
    allowed={"label": CLASSES, "source": BANK_SOURCES},
    non_empty=("instance_id", "scene_id"),
    key=("instance_id",),
    row_label=("instance_id", "instance"),
    points=("points",),
    counts_points=True,
)
KEY = RULES.key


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
