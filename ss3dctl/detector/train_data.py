"""What training reads: scenes of one or more datasets by position (:class:`SceneSource`), their
labels as class indices, and GT-sampling from a bank (:func:`read_bank`, :func:`gt_sample`)."""

from __future__ import annotations

import dataclasses
from collections import OrderedDict
from pathlib import Path
from typing import Sequence

import numpy as np

from ss3dctl.tables.dataset import boxes_by_scene, read_boxes, read_scenes, scene_shards
from ss3dctl.errors import InputError
from ss3dctl.geometry.augment import GlobalAugment
from ss3dctl.mining.gt_sampling import InstancePool, SamplingConfig, sample_into_scene
from ss3dctl.engine.shards import has_table, list_shards, read_shard
from ss3dctl.tables.names import check_shards_in_scenes
from ss3dctl.tables.common import CLASS_INDEX, CLASSES

__all__ = ["SceneSource", "gt_sample", "read_bank", "training_labels"]


def training_labels(labels: Sequence[str], difficulty: np.ndarray | None = None, num_points: np.ndarray | None = None) -> np.ndarray:
    """Class index per box, ``-1`` ("don't care") for labels outside CLASSES or ignored boxes
    (difficulty -1 with 0 points)."""
    out = np.array([CLASS_INDEX.get(str(lbl), -1) for lbl in labels], dtype=np.int64)
    if difficulty is not None and num_points is not None and len(out):
        ignored = (np.asarray(difficulty) == -1) & (np.asarray(num_points) == 0)
        out[ignored] = -1
    return out


class _WorldPointsCache(InstancePool):
    """An InstancePool that turns each instance's points into the world frame once, not at every
    paste of every epoch (the same arrays come back, so results are unchanged)."""

    def world_points(self, i: int) -> np.ndarray:
        cache = self.__dict__.setdefault("_world", {})
        if i not in cache:
            cache[i] = super().world_points(i)
            cache[i].setflags(write=False)
        return cache[i]


def read_bank(dataset: Path) -> InstancePool | None:
    """The ``bank`` table of a dataset as a GT-sampling pool (None when the dataset has none).

    The one place training reads a bank: pretrain (DATASET/bank) and ``train --bank`` (the round's
    bank, TRAIN_SOURCE=broken+bank or both) both come through here. NOTE for the bank's storage
    (append-only, with retired instances): whatever a round must no longer paste
    (retired instances) has to be left out here, so training never pastes it: the resolved bank
    of :func:`ss3dctl.tables.bank.read_bank_table` is the active one."""
    from ss3dctl.tables.bank import read_bank_table

    if not has_table(dataset, "bank"):
        return None
    pool = InstancePool.from_bank(read_bank_table(dataset))
    return _WorldPointsCache(**{f.name: getattr(pool, f.name) for f in dataclasses.fields(pool)})


def gt_sample(points: np.ndarray, boxes: np.ndarray, labels: np.ndarray, pool: InstancePool, counts: Sequence[tuple[str, int]],
              rng: np.random.Generator, min_points: int = 5, scene_id: str | None = None):
    """GT-sampling (SECOND) through :func:`ss3dctl.mining.gt_sampling.sample_into_scene` on class-index
    labels (-1 = don't care, still blocks pasting). Returns ``(points, boxes, labels)``."""
    names = np.array([CLASSES[i] if 0 <= i < len(CLASSES) else "DontCare" for i in labels], dtype=object)
    pasted = sample_into_scene(points, boxes.reshape(-1, 7), names, pool, rng,
                               SamplingConfig(targets=tuple(counts), min_points=min_points), exclude_scene=scene_id)
    if len(pasted.boxes) == 0:
        return points, boxes, labels
    new_labels = training_labels(pasted.labels)
    return pasted.points, np.concatenate([boxes.reshape(-1, 7), pasted.boxes]), np.concatenate([labels, new_labels])


class SceneSource:
    """Scenes of one or more datasets by position; shards are read on demand and kept in an LRU
    cache (all of them when the point clouds fit in ``cache_bytes``)."""

    def __init__(self, datasets: Sequence[Path], cache_bytes: int = 3 << 30, bank: Path | None = None,
                 scene_ids: frozenset[str] | None = None):
        """``bank``: a folder whose bank every scene of every dataset is GT-sampled from (instead
        of each dataset's own ``bank``); a folder without one is refused. ``scene_ids``: train on
        these scenes only (pretrain: the labeled scenes of split.json); the others are never read."""
        self.datasets = [Path(d) for d in datasets]
        self.scene_ids = None if scene_ids is None else frozenset(scene_ids)
        shared = None if bank is None else read_bank(Path(bank))
        if bank is not None and shared is None:
            raise InputError(f"{bank}: holds no bank table to GT-sample from")
        self.entries: list[tuple[int, int, int]] = []  # (dataset, shard, row)
        self.shards: list[Path] = []
        self.shard_dataset: list[int] = []
        self.boxes: list[dict] = []
        self.banks: list[InstancePool | None] = []
        total_points = 0
        for di, ds in enumerate(self.datasets):
            if not Path(ds).exists():
                raise InputError(f"{ds}: no such dataset folder")
            known: list[str] = []
            for path in scene_shards(ds):
                table = read_shard(path, "scenes", columns=["scene_id", "num_points"])
                ids = table.column("scene_id").to_pylist()
                known += ids
                rows = [r for r, sid in enumerate(ids) if self.scene_ids is None or sid in self.scene_ids]
                if not rows:
                    continue
                counts = table.column("num_points").to_numpy()[rows]
                if (counts <= 0).any():
                    raise InputError(f"{path}: scene '{ids[rows[int(np.argmax(counts <= 0))]]}' is empty (no points)")
                si = len(self.shards)
                self.shards.append(path)
                self.shard_dataset.append(di)
                total_points += int(np.sum(counts))
                self.entries.extend((di, si, r) for r in rows)
            check_shards_in_scenes(list_shards(ds, "boxes", required=False), "boxes", known, "holds boxes of", ds)  # never trained as absent
            self.boxes.append(boxes_by_scene(read_boxes(ds)))
            self.banks.append(shared if bank is not None else read_bank(ds))
        if not self.entries:
            raise InputError(f"{', '.join(map(str, self.datasets))}: no scenes to train on")
        per_shard = max(1, total_points * 16 // max(len(self.shards), 1))
        self.cache_shards = max(2, min(len(self.shards), cache_bytes // per_shard))
        self._cache: OrderedDict[int, list] = OrderedDict()

    def __len__(self) -> int:
        return len(self.entries)

    def _shard(self, si: int):
        if si in self._cache:
            self._cache.move_to_end(si)
            return self._cache[si]
        scenes = read_scenes(self.shards[si])
        self._cache[si] = scenes
        while len(self._cache) > self.cache_shards:
            self._cache.popitem(last=False)
        return scenes

    def get(self, i: int):
        di, si, row = self.entries[i]
        scene = self._shard(si)[row]
        return di, scene, self.boxes[di].get(scene.scene_id)

    def order(self, rng: np.random.Generator) -> np.ndarray:
        """A shuffled visiting order that reads each group of cached shards once."""
        if self.cache_shards >= len(self.shards):
            return rng.permutation(len(self.entries))
        by_shard: dict[int, list[int]] = {}
        for i, (_, si, _) in enumerate(self.entries):
            by_shard.setdefault(si, []).append(i)
        shard_order = rng.permutation(len(self.shards))
        out = []
        for g in range(0, len(shard_order), self.cache_shards):
            group = np.concatenate([by_shard[s] for s in shard_order[g : g + self.cache_shards]])
            out.append(rng.permutation(group))
        return np.concatenate(out)


def _restrict_augment(aug: GlobalAugment, point_range) -> GlobalAugment:
    """A detector that only looks forward (x_min >= 0) would see nothing after a flip of x; drop it."""
    if aug.flip_y and point_range is not None and point_range[0] >= 0:
        return dataclasses.replace(aug, flip_y=False)
    return aug
