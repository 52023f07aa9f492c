"""Reading the ``predictions`` table the curation steps consume (from any detector)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ss3dctl.errors import InputError
from ss3dctl.shards import boxes_from_table, list_shards, read_shard, shard_meta


@dataclass
class ScenePredictions:
    """One scene's predicted boxes ``(N, 7)`` with labels, scores and classification losses."""

    boxes: np.ndarray
    labels: np.ndarray
    scores: np.ndarray
    cls_loss: np.ndarray
    augment: dict | None = None

    def __len__(self) -> int:
        return len(self.labels)

    @staticmethod
    def empty() -> "ScenePredictions":
        return ScenePredictions(np.zeros((0, 7)), np.zeros(0, dtype=object), np.zeros(0, np.float32), np.zeros(0, np.float32))


def load_predictions(pred_dir: Path, frame: str = "original", round_: int | None = None, min_score: float = 0.0) -> dict[str, ScenePredictions]:
    """Predictions of ``pred_dir`` in ``frame``, grouped by scene.

    ``round_`` given: every file must say it serves that round, else InputError (predictions of
    another round must not leak into this one).
    """
    out: dict[str, ScenePredictions] = {}
    for path in list_shards(Path(pred_dir), "predictions"):
        meta = shard_meta(path, "predictions")
        if round_ is not None and meta.round != round_:
            raise InputError(f"{path}: predictions of round {meta.round}, expected round {round_}")
        table = read_shard(path, "predictions")
        if table.num_rows == 0:
            continue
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
            out[sid] = ScenePredictions(boxes[rows], labels[rows], scores[rows], losses[rows], json.loads(aug) if aug else None)
    return out
