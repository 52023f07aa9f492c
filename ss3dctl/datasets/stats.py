"""Per-shard dataset counts as plain JSON, so a finalize can sum shards it did not compute (ingest, synth)."""

from __future__ import annotations

from types import SimpleNamespace
from typing import Sequence

from ss3dctl.tables.dataset import DatasetStats
from ss3dctl.tables.boxes import Boxes


def shard_counts(scene_points: Sequence[int], boxes: Boxes) -> dict:
    """What :class:`DatasetStats` needs of one shard, JSON-able (stored in the shard's sidecar)."""
    return {
        "scene_points": [int(n) for n in scene_points],
        "label": [str(v) for v in boxes.label],
        "difficulty": [int(v) for v in boxes.difficulty],
        "num_points": [int(v) for v in boxes.num_points],
    }


def stats_of(counts: Sequence[dict]) -> DatasetStats:
    """The dataset's stats from every shard's :func:`shard_counts`, in shard order."""
    stats = DatasetStats()
    for c in counts:
        stats.add(c["scene_points"], SimpleNamespace(label=c["label"], difficulty=c["difficulty"], num_points=c["num_points"]))
    return stats
