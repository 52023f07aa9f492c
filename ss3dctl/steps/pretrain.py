"""``pretrain``: train the detector from scratch on a (sparse) dataset (Algorithm 1, line 2).

The step entry point: it verifies the input folder as every engine step does (a missing, garbled
or incomplete manifest is refused), refuses a run folder inside the dataset, and then runs the
training loop of :mod:`ss3dctl.detector.fit` (single process). The defaults are
:class:`~ss3dctl.detector.fit.TrainConfig`'s.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

from ss3dctl.detector.fit import TrainConfig
from ss3dctl.detector.fit import pretrain as fit_pretrain
from ss3dctl.errors import InputError
from ss3dctl.shards import list_shards, path_within, read_shard, verify_folder

__all__ = ["TrainConfig", "check_training_inputs", "pretrain"]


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
    """Train from scratch on ``dataset`` into the run folder ``out`` (student.pt, teacher.pt, logs)."""
    dataset, out = Path(dataset), Path(out)
    check_training_inputs([dataset], out)
    return fit_pretrain(dataset, out, config)
