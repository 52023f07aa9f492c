"""Test helpers: write predictions tables as any detector would."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa

from ss3dctl.schema import CLASSES
from ss3dctl.shards import StepOutput


def predictions_table(scene_ids, labels, boxes, scores, frame="original", augment=None, round_=1, pass_id="plain") -> pa.Table:
    boxes = np.asarray(boxes, np.float32).reshape(-1, 7)
    n = len(boxes)
    probs = np.zeros((n, len(CLASSES)), np.float32)
    for i, lbl in enumerate(labels):
        probs[i, CLASSES.index(lbl)] = scores[i]
    cols = {
        "scene_id": pa.array(list(scene_ids), pa.string()),
        "label": pa.array(list(labels), pa.string()),
        **{c: pa.array(boxes[:, j], pa.float32()) for j, c in enumerate(("x", "y", "z", "dx", "dy", "dz", "heading"))},
        "score": pa.array(np.asarray(scores, np.float32), pa.float32()),
        "class_probs": pa.FixedSizeListArray.from_arrays(pa.array(probs.reshape(-1), pa.float32()), len(CLASSES)),
        "cls_loss": pa.array(-np.log(np.clip(np.asarray(scores, np.float32), 1e-6, 1)), pa.float32()),
        "round": pa.array(np.full(n, round_, np.int32), pa.int32()),
        "pass_id": pa.array([pass_id] * n, pa.string()),
        "frame": pa.array([frame] * n, pa.string()),
        "augment": pa.array([json.dumps(augment) if augment else None] * n, pa.string()),
        "model_id": pa.array(["test"] * n, pa.string()),
    }
    return pa.table(cols)


def write_predictions(out: Path, tables, round_=1) -> Path:
    with StepOutput(out, "predict", round_=round_) as step:
        step.write("predictions", 0, pa.concat_tables(tables) if len(tables) > 1 else tables[0])
        step.finish()
    return out
