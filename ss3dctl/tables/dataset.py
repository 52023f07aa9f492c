"""A dataset folder: aligned ``scenes`` and ``boxes`` shards (plus ``gt_boxes`` / ``bank`` after sparsify)."""

from __future__ import annotations

from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

from ss3dctl.errors import InputError
from ss3dctl.tables.boxes import Boxes, boxes_from_arrow, boxes_to_table, concat_boxes
from ss3dctl.tables.scenes import DEFAULT_SCENES_PER_SHARD, Scene, scenes_from_arrow, scenes_to_table
from ss3dctl.engine.shards import MANIFEST, list_shards, read_shard, read_table, table_dir

# Manifest key of a dataset folder: the scenes an ingest kept without any annotation (Argoverse 2
# sweeps under --keep-unlabeled). Their lack of boxes is not "nothing there".
SCENES_WITHOUT_LABELS = "scenes_without_labels"


def write_dataset(out: Path, scenes: Sequence[Scene], boxes: Boxes, per_shard: int = DEFAULT_SCENES_PER_SHARD, step: str = "synth",
                  boxes_table: str = "boxes", force: bool = False) -> int:
    """Write scenes and their boxes as aligned shards, the output of step ``step`` on the step engine
    (:mod:`ss3dctl.engine.tables_step`); returns the number of shards."""
    from ss3dctl.engine.tables_step import write_tables

    out = Path(out)
    order = {s.scene_id: i for i, s in enumerate(scenes)}
    if len(order) != len(scenes):
        raise InputError(f"{out}: duplicate scene ids")
    scene_of_box = np.array([order.get(s, -1) for s in boxes.scene_id], dtype=np.int64)
    if (scene_of_box < 0).any():
        missing = boxes.scene_id[np.argmax(scene_of_box < 0)]
        raise InputError(f"{out}: box of unknown scene '{missing}'")
    shards = []
    for start in range(0, len(scenes), per_shard):
        stop = min(start + per_shard, len(scenes))
        rows = np.nonzero((scene_of_box >= start) & (scene_of_box < stop))[0]
        shards.append({"scenes": scenes_to_table(scenes[start:stop]), boxes_table: boxes_to_table(boxes.take(rows))})
    write_tables(out, step, shards, force=force)
    return len(shards)


def scene_shards(dataset: Path) -> list[Path]:
    return list_shards(Path(dataset), "scenes")


def read_scenes(path: Path) -> list[Scene]:
    return scenes_from_arrow(read_shard(path, "scenes"))


def iter_scenes(dataset: Path) -> Iterator[Scene]:
    for path in scene_shards(dataset):
        yield from read_scenes(path)


def read_boxes(dataset: Path, table: str = "boxes", required: bool = True) -> Boxes:
    """All boxes of a dataset's ``table`` (``boxes`` or ``gt_boxes``)."""
    return boxes_from_arrow(read_table(Path(dataset), table, required=required))


def scenes_without_labels(dataset: Path) -> set[str]:
    """The scenes of ``dataset`` that have no annotation at all, as the manifest of the folder that
    holds its ``scenes`` table lists them (following a ``_ref.json``); empty when it lists none."""
    import json

    manifest = table_dir(Path(dataset), "scenes").parent / MANIFEST
    try:
        ids = json.loads(manifest.read_text()).get(SCENES_WITHOUT_LABELS, [])
    except FileNotFoundError:
        return set()
    except (ValueError, AttributeError, UnicodeDecodeError, OSError):
        raise InputError(f"{manifest}: unreadable or malformed manifest") from None
    if not isinstance(ids, list) or not all(isinstance(i, str) for i in ids):
        raise InputError(f"{manifest}: '{SCENES_WITHOUT_LABELS}' is not a list of scene ids")
    return set(ids)


def scene_ids(dataset: Path) -> list[str]:
    return read_table(Path(dataset), "scenes", columns=["scene_id"]).column("scene_id").to_pylist()


def boxes_by_scene(boxes: Boxes) -> dict[str, Boxes]:
    groups: dict[str, list[int]] = {}
    for i, sid in enumerate(boxes.scene_id):
        groups.setdefault(sid, []).append(i)
    return {sid: boxes.take(idx) for sid, idx in groups.items()}


__all__ = [
    "Boxes",
    "Scene",
    "concat_boxes",
    "write_dataset",
    "scene_shards",
    "read_scenes",
    "iter_scenes",
    "read_boxes",
    "scene_ids",
    "boxes_by_scene",
]


class DatasetStats:
    """Counts behind an ingest/synth summary: scenes, points, boxes per label and difficulty."""

    LEVELS = ("easy", "moderate", "hard", "ignored")

    def __init__(self) -> None:
        from collections import Counter

        from ss3dctl.tables.common import CLASSES

        self.scenes = 0
        self.points = 0
        self.points_min: int | None = None
        self.points_max = 0
        self.labels: Counter = Counter()
        self.zero_points: Counter = Counter()
        self.per_class = {c: Counter() for c in CLASSES}
        self.difficulty: Counter = Counter()

    def add(self, scene_points: Sequence[int], boxes: Boxes) -> None:
        for n in scene_points:
            n = int(n)
            self.scenes += 1
            self.points += n
            self.points_min = n if self.points_min is None else min(self.points_min, n)
            self.points_max = max(self.points_max, n)
        names = {0: "easy", 1: "moderate", 2: "hard"}
        for lbl, d, n in zip(boxes.label, boxes.difficulty, boxes.num_points):
            lbl = str(lbl)
            level = names.get(int(d), "ignored")
            self.labels[lbl] += 1
            self.difficulty[level] += 1
            if lbl != "DontCare" and int(n) == 0:
                self.zero_points[lbl] += 1
            if lbl in self.per_class:
                self.per_class[lbl][level] += 1

    def summary(self, **head) -> dict:
        total = int(sum(self.labels.values()))
        return {
            **head,
            "scenes": self.scenes,
            "points": self.points,
            "points_per_scene": {
                "min": self.points_min or 0,
                "max": self.points_max,
                "mean": round(self.points / self.scenes, 1) if self.scenes else 0.0,
            },
            "boxes": total,
            "boxes_per_scene": round(total / self.scenes, 2) if self.scenes else 0.0,
            "boxes_per_label": dict(sorted(self.labels.items(), key=lambda kv: (-kv[1], kv[0]))),
            "boxes_per_class": {c: int(self.labels.get(c, 0)) for c in self.per_class},
            "boxes_per_difficulty": {k: int(self.difficulty.get(k, 0)) for k in self.LEVELS},
            "difficulty_fraction": {k: round(self.difficulty.get(k, 0) / total, 3) if total else 0.0 for k in self.LEVELS},
            "difficulty_per_class": {c: {k: int(self.per_class[c].get(k, 0)) for k in self.LEVELS} for c in self.per_class},
            "boxes_zero_points": int(sum(self.zero_points.values())),
            "boxes_zero_points_per_label": dict(sorted(self.zero_points.items())),
            "ignored_boxes": int(self.difficulty.get("ignored", 0)),
        }
