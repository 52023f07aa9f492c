"""``train``: the student on composed scenes, the teacher its EMA (Algorithm 1, lines 10-14).

The step entry point: input folders are verified (manifests) and a run folder inside an input is
refused before the training loop of :mod:`ss3dctl.detector.fit` runs. A round trains fewer
epochs at a lower rate than pretraining: :data:`ROUND_TRAINING` holds those defaults (the CLI's and
``pipelines/defaults.mk``'s), everything else is :class:`~ss3dctl.detector.fit.TrainConfig`'s.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

from ss3dctl.detector.fit import TrainConfig
from ss3dctl.detector.fit import train as fit_train
from ss3dctl.steps.pretrain import check_training_inputs

__all__ = ["ROUND_TRAINING", "TrainConfig", "train"]

# A round fine-tunes the pretrained detector. It trains ~1000 steps here (the paper's runs are far
# longer): with alpha = 0.999 the teacher would still be 37% the pretrained weights after round 1,
# so the EMA window is ~100 steps.
ROUND_TRAINING = TrainConfig(epochs=6, lr=1.5e-3, ema_alpha=0.99)


def train(datasets: Sequence[Path], out: Path, init: Path, config: TrainConfig = ROUND_TRAINING) -> dict:
    """Train from ``init`` (a run folder with student.pt/teacher.pt, or one checkpoint) on ``datasets``."""
    datasets = [Path(datasets)] if isinstance(datasets, (str, Path)) else [Path(d) for d in datasets]
    out = Path(out)
    check_training_inputs(datasets, out)
    return fit_train(datasets, out, init, config)
