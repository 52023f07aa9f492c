"""``pretrain``: train the detector from scratch on a (sparse) dataset (Algorithm 1, line 2).

The step entry point: it verifies the input folder as every engine step does (a missing, garbled
or incomplete manifest is refused), refuses a run folder inside the dataset, and then runs the
training loop of :mod:`ss3dctl.detector.fit` (single process). The defaults are
:class:`~ss3dctl.detector.fit.TrainConfig`'s.

Pretraining learns from the labeled scenes only (the paper's offline setting, Sec. "Learning from
Unlabeled Training Scenes"): a sparse folder made with ``sparsify --labeled-fraction F < 1`` holds
``split.json``, and its unlabeled scenes are left out of pretraining altogether, so their objects
never act as background there. They enter training only through the rounds (predict, mine,
break-background, compose, then train). A folder without split.json (a fully annotated dataset, or
every scene labeled) trains on all of its scenes.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

from ss3dctl.detector.fit import TrainConfig
from ss3dctl.detector.fit import pretrain as fit_pretrain
from ss3dctl.errors import InputError
from ss3dctl.engine.lock import OutputLock
from ss3dctl.engine.shards import list_shards, path_within, read_shard, verify_folder

__all__ = ["TrainConfig", "check_training_inputs", "labeled_scenes", "pretrain"]

SPLIT_FILE = "split.json"  # written by sparsify: {"labeled": [scene ids], "unlabeled": [scene ids]}


def labeled_scenes(dataset: Path) -> frozenset[str] | None:
    """The scenes pretraining learns from: the ``labeled`` scenes of DATASET/split.json, or None
    (every scene) when there is no split.json or it leaves no scene unlabeled. A split.json that is
    garbled, names a scene the dataset lacks, or labels no scene is refused (one line)."""
    import json

    path = Path(dataset) / SPLIT_FILE
    if not path.exists():
        return None
    try:
        split = json.loads(path.read_text())
        labeled, unlabeled = split["labeled"], split["unlabeled"]
        if not all(isinstance(v, list) and all(isinstance(s, str) for s in v) for v in (labeled, unlabeled)):
            raise TypeError
    except (ValueError, KeyError, TypeError, UnicodeDecodeError):
        raise InputError(f"{path}: not a sparsify split (needs lists of scene ids 'labeled' and 'unlabeled')") from None
    if not unlabeled:
        return None
    if not labeled:
        raise InputError(f"{path}: labels no scene, so there is nothing to pretrain on")
    ids = set()
    for shard in list_shards(Path(dataset), "scenes"):
        ids.update(read_shard(shard, "scenes", columns=["scene_id"]).column("scene_id").to_pylist())
    for name, group in (("labeled", labeled), ("unlabeled", unlabeled)):
        unknown = set(group) - ids
        if unknown:
            raise InputError(f"{path}: {name} scene '{sorted(unknown)[0]}' is not in {dataset}")
    return frozenset(labeled)


def check_training_inputs(datasets: Sequence[Path], out: Path) -> None:
    """Verify each dataset folder's manifest, refuse an ``out`` inside (or around) any of them, and
    read every scenes shard once through the validating reader: training writes its run folder
    before its first epoch reads points, so a NaN point must be found before that (one shard at a
    time, so memory stays one shard's)."""
    for dataset in datasets:
        verify_folder(dataset)
        if path_within(out, dataset) or path_within(dataset, out):
            raise InputError(f"{out}: --out lies inside the input {dataset} (or holds it); choose a folder outside every input")
    for dataset in datasets:
        for shard in list_shards(dataset, "scenes"):
            read_shard(shard, "scenes", columns=["scene_id", "num_points", "points"])


def pretrain(dataset: Path, out: Path, config: TrainConfig = TrainConfig()) -> dict:
    """Train from scratch on the labeled scenes of ``dataset`` (all of them without a split) into
    the run folder ``out`` (student.pt, teacher.pt, logs)."""
    dataset, out = Path(dataset), Path(out)
    check_training_inputs([dataset], out)
    labeled = labeled_scenes(dataset)
    with OutputLock(out):  # one training run per run folder (ss3dctl.engine.lock)
        summary = fit_pretrain(dataset, out, config, scene_ids=labeled)
    summary["labeled_only"] = labeled is not None
    return summary
