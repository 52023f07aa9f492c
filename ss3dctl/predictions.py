"""The ``predictions`` table: its one builder and the reader the curation steps use (any detector)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa

from ss3dctl.errors import InputError
from ss3dctl.schema import CLASSES
from ss3dctl.shards import box_columns, boxes_from_table, list_shards, read_shard, shard_meta


def _per_row(value, n: int) -> list:
    """A scalar repeated ``n`` times, or a sequence of ``n`` values checked for length."""
    if isinstance(value, (str, type(None))):
        return [value] * n
    values = list(value)
    if len(values) != n:
        raise ValueError(f"expected {n} values, got {len(values)}")
    return values


def predictions_to_table(scene_ids, labels, boxes: np.ndarray, scores: np.ndarray, *, round_: int, pass_id: str, frame,
                         model_id: str, augment=None, cls_loss: np.ndarray | None = None,
                         class_probs: np.ndarray | None = None, classes: tuple[str, ...] = CLASSES) -> pa.Table:
    """Rows of the ``predictions`` table, the one builder every producer uses (torch-free).

    ``boxes`` ``(N, 7) [x, y, z, dx, dy, dz, heading]``; ``scene_ids`` and ``labels`` one per row;
    ``frame`` and ``augment`` (A's JSON) one per row or one for all. Without ``cls_loss`` the loss is
    the binary cross-entropy of each box taken as its own label, -log(score); without
    ``class_probs`` ``(N, len(classes))`` the column is null (an external detector gives scores only).
    """
    boxes = np.asarray(boxes, np.float32).reshape(-1, 7)
    n = len(boxes)
    scores = np.asarray(scores, np.float32).reshape(-1)
    if cls_loss is None:
        cls_loss = -np.log(np.clip(scores, 1e-6, 1.0))
    cols = {
        "scene_id": pa.array(_per_row(scene_ids, n), pa.string()),
        "label": pa.array(_per_row(labels, n), pa.string()),
        **{name: pa.array(values, pa.float32()) for name, values in box_columns(boxes).items()},
        "score": pa.array(scores, pa.float32()),
    }
    if class_probs is not None:
        probs = np.asarray(class_probs, np.float32).reshape(n, len(classes))
        cols["class_probs"] = pa.FixedSizeListArray.from_arrays(pa.array(probs.reshape(-1), pa.float32()), len(classes))
    cols.update({
        "cls_loss": pa.array(np.asarray(cls_loss, np.float32).reshape(-1), pa.float32()),
        "round": pa.array(np.full(n, round_, np.int32), pa.int32()),
        "pass_id": pa.array([pass_id] * n, pa.string()),
        "frame": pa.array(_per_row(frame, n), pa.string()),
        "augment": pa.array(_per_row(augment, n), pa.string()),
        "model_id": pa.array([model_id] * n, pa.string()),
    })
    return pa.table(cols)


@dataclass
class ScenePredictions:
    """One scene's predicted boxes ``(N, 7)`` with labels, scores and classification losses."""

    boxes: np.ndarray
    labels: np.ndarray
    scores: np.ndarray
    cls_loss: np.ndarray
    augment: dict | None = None
    model_id: str | None = None

    def __len__(self) -> int:
        return len(self.labels)

    @staticmethod
    def empty() -> "ScenePredictions":
        return ScenePredictions(np.zeros((0, 7)), np.zeros(0, dtype=object), np.zeros(0, np.float32), np.zeros(0, np.float32))


def model_id_of(path: Path) -> str:
    """The id a checkpoint's predictions carry: its file stem and the sha256 (first 16 hex) of its first MB."""
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as fh:
        h.update(fh.read(1 << 20))
    return f"{Path(path).stem}:{h.hexdigest()[:16]}"


def teacher_model_id(checkpoint: Path | None) -> str | None:
    """``model_id_of`` a teacher checkpoint given on the command line (None passes through)."""
    if checkpoint is None:
        return None
    if not Path(checkpoint).is_file():
        raise InputError(f"{checkpoint}: no such teacher checkpoint")
    return model_id_of(Path(checkpoint))


def load_predictions(pred_dir: Path, frame: str = "original", round_: int | None = None, min_score: float = 0.0,
                     model_id: str | None = None) -> dict[str, ScenePredictions]:
    """Predictions of ``pred_dir`` in ``frame``, grouped by scene.

    ``round_`` given: every file must say it serves that round, else InputError (predictions of
    another round must not leak into this one). Every row must come from one model, and from
    ``model_id`` where that is given (the teacher of this round), else InputError.
    """
    out: dict[str, ScenePredictions] = {}
    seen_model: str | None = None
    for path in list_shards(Path(pred_dir), "predictions"):
        meta = shard_meta(path, "predictions")
        if round_ is not None and meta.round != round_:
            raise InputError(f"{path}: predictions of round {meta.round}, expected round {round_}")
        table = read_shard(path, "predictions")
        if table.num_rows == 0:
            continue
        for mid in sorted(set(table.column("model_id").to_pylist())):
            if model_id is not None and mid != model_id:
                raise InputError(f"{path}: predictions of model '{mid}', expected the teacher '{model_id}'")
            if seen_model is not None and mid != seen_model:
                raise InputError(f"{path}: predictions of two models ('{seen_model}' and '{mid}') in one folder")
            seen_model = mid
        frames = np.asarray(table.column("frame").to_pylist(), dtype=object)
        scores = table.column("score").to_numpy().astype(np.float32)
        keep = np.nonzero((frames == frame) & (scores >= min_score))[0]
        table = table.take(keep)
        if table.num_rows == 0:
            continue
        ids = np.asarray(table.column("scene_id").to_pylist(), dtype=object)
        boxes = boxes_from_table(table)
        labels = np.asarray(table.column("label").to_pylist(), dtype=object)
        scores = table.column("score").to_numpy().astype(np.float32)
        losses = table.column("cls_loss").to_numpy(zero_copy_only=False).astype(np.float32)
        # A missing loss is the binary cross-entropy of the box taken as its own label.
        losses = np.where(np.isfinite(losses), losses, -np.log(np.clip(scores, 1e-6, 1.0))).astype(np.float32)
        augments = table.column("augment").to_pylist()
        order = np.argsort(ids, kind="stable")
        ids_sorted = ids[order]
        starts = np.flatnonzero(np.r_[True, ids_sorted[1:] != ids_sorted[:-1]])
        ends = np.r_[starts[1:], len(ids_sorted)]
        for s, e in zip(starts, ends):
            rows = order[s:e]
            sid = ids_sorted[s]
            aug = augments[rows[0]]
            out[sid] = ScenePredictions(boxes[rows], labels[rows], scores[rows], losses[rows], json.loads(aug) if aug else None,
                                        model_id=seen_model)
    return out
