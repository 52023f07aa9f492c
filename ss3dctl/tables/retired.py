"""The ``retired`` table: the bank's history of retirements, one row per instance a round's teacher no
longer supports (key ``instance_id``). ``mine`` writes it beside the instances a round adds; the
instance's own row stays where it was written (an earlier round's bank shard), so nothing is deleted:
:func:`ss3dctl.tables.bank.resolve_bank` leaves a retired instance out of the active bank and keeps
it in the history."""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from ss3dctl.tables.common import BANK_SOURCES, CLASSES, IOU, NON_NEGATIVE, UNIT, TableRules

# Why a mined instance was retired: no same-class prediction of the round's teacher matches it, or
# the best-matching one fails these criteria (joined by "+") at the round's thresholds, or only a guard.
RETIRE_REASONS = ("no_prediction", "dlf", "dcs", "dcf", "dlf+dcs", "dlf+dcf", "dcs+dcf", "dlf+dcs+dcf", "guard")

RETIRED = pa.schema(
    [
        pa.field("instance_id", pa.string(), nullable=False),  # the bank instance retired
        pa.field("scene_id", pa.string(), nullable=False),
        pa.field("label", pa.string(), nullable=False),
        pa.field("source", pa.string(), nullable=False),  # the bank row's source (never the sparse annotation)
        pa.field("round_added", pa.int32(), nullable=False),
        pa.field("retired_round", pa.int32(), nullable=False),
        pa.field("retire_reason", pa.string(), nullable=False),  # one of RETIRE_REASONS
        pa.field("match_iou", pa.float32(), nullable=False),  # 3D IoU of the best same-class prediction (0: none)
        pa.field("score", pa.float32(), nullable=True),  # that prediction's criterion values (null: none)
        pa.field("cls_loss", pa.float32(), nullable=True),
        pa.field("consistency", pa.float32(), nullable=True),
        pa.field("num_points", pa.int32(), nullable=True),
    ]
)

RULES = TableRules(
    ranges={"round_added": NON_NEGATIVE, "retired_round": NON_NEGATIVE, "match_iou": IOU, "score": UNIT, "cls_loss": NON_NEGATIVE,
            "consistency": IOU, "num_points": NON_NEGATIVE},
    allowed={"label": CLASSES, "source": BANK_SOURCES, "retire_reason": RETIRE_REASONS},
    non_empty=("instance_id", "scene_id"),
    key=("instance_id",),
    row_label=("instance_id", "instance"),
)
KEY = RULES.key


def retired_to_table(instance_id, scene_id, label, source, round_added, retired_round, reason, match_iou,
                     score=None, cls_loss=None, consistency=None, num_points=None) -> pa.Table:
    """A ``retired`` table; list arguments (one value per row), ``None`` entries of the criterion
    columns are nulls (no prediction matched)."""
    n = len(instance_id)

    def opt(values, arrow_type):
        if values is None:
            return pa.nulls(n, arrow_type)
        return pa.array([None if v is None else v for v in values], arrow_type)

    return pa.table({
        "instance_id": pa.array(list(instance_id), pa.string()),
        "scene_id": pa.array(list(scene_id), pa.string()),
        "label": pa.array(list(label), pa.string()),
        "source": pa.array(list(source), pa.string()),
        "round_added": pa.array(np.asarray(round_added, np.int32).reshape(-1), pa.int32()),
        "retired_round": pa.array(np.full(n, retired_round, np.int32), pa.int32()),
        "retire_reason": pa.array(list(reason), pa.string()),
        "match_iou": pa.array(np.asarray(match_iou, np.float32).reshape(-1), pa.float32()),
        "score": opt(score, pa.float32()),
        "cls_loss": opt(cls_loss, pa.float32()),
        "consistency": opt(consistency, pa.float32()),
        "num_points": opt(num_points, pa.int32()),
    }, schema=RETIRED)
