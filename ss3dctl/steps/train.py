"""``train``: the student on a round's scenes, the teacher its EMA (Algorithm 1, lines 10-14).

The step entry point: input folders are verified (manifests) and a run folder inside an input is
refused before the training loop of :mod:`ss3dctl.detector.fit` runs. A round trains fewer
epochs at a lower rate than pretraining: :data:`ROUND_TRAINING` holds those defaults (the CLI's and
the loop's, ss3dctl.run.settings), everything else is :class:`~ss3dctl.detector.fit.TrainConfig`'s.

What a round trains on is its :class:`RoundInput` ``source`` (a :class:`~ss3dctl.run.layout.TrainSource`,
``TRAIN_SOURCE`` of the loop):

- ``composed``: compose's fixed variants, as they are (no GT-sampling here: they hold no bank);
- ``broken+bank``: the broken scenes of break-background, GT-sampled from the round's ``--bank`` at
  every step (a fresh draw per scene, epoch and seed, as pretrain does; the paper composes inside
  the training loop); compose is not needed;
- ``both``: the composed variants and the broken scenes, every scene GT-sampled from ``--bank`` at
  every step (a composed scene is only topped up to the per-class targets).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from ss3dctl.detector.fit import TrainConfig
from ss3dctl.detector.fit import train as fit_train
from ss3dctl.errors import ConfigError, InputError
from ss3dctl.run.layout import TrainSource
from ss3dctl.engine.lock import OutputLock
from ss3dctl.engine.shards import path_within, verify_folder
from ss3dctl.steps.pretrain import check_training_inputs

__all__ = ["ROUND_INPUT", "ROUND_TRAINING", "RoundInput", "TrainConfig", "TrainSource", "train"]

# A round fine-tunes the pretrained detector. It trains ~1000 steps here (the paper's runs are far
# longer): with alpha = 0.999 the teacher would still be 37% the pretrained weights after round 1,
# so the EMA window is ~100 steps.
ROUND_TRAINING = TrainConfig(epochs=6, lr=1.5e-3, ema_alpha=0.99)

# The steps whose outputs each source trains on.
_COMPOSE, _BROKEN = "compose", "break-background"


@dataclass(frozen=True)
class RoundInput:
    """What a round's ``train`` reads (the CLI's ``--source`` and the loop's ``TRAIN_SOURCE``)."""

    source: TrainSource = TrainSource.COMPOSED

    def __post_init__(self) -> None:
        try:
            object.__setattr__(self, "source", TrainSource(self.source))
        except ValueError:
            raise ConfigError(f"train: source must be one of {', '.join(s.value for s in TrainSource)}, not '{self.source}'") from None


ROUND_INPUT = RoundInput()


def check_round_inputs(datasets: Sequence[Path], out: Path, source: TrainSource, bank: Path | None, config: TrainConfig) -> None:
    """Refuse a combination of ``source``, ``datasets`` and ``bank`` that is not what ``source``
    names (one line each), before anything is written."""
    if not source.samples_bank:
        if bank is not None:
            raise ConfigError(f"train: --bank is read only with --source {TrainSource.BROKEN_BANK} or {TrainSource.BOTH}")
        return
    if bank is None:
        raise ConfigError(f"train: --source {source} GT-samples from the round's bank: give it with --bank")
    if not any(count > 0 for _, count in config.gt_sampling):
        raise ConfigError(f"train: --source {source} GT-samples from the bank, but every class target is 0")
    verify_folder(bank)
    if path_within(out, bank) or path_within(bank, out):
        raise InputError(f"{out}: --out lies inside the bank folder {bank} (or holds it); choose a folder outside every input")
    allowed = (_BROKEN,) if source is TrainSource.BROKEN_BANK else (_BROKEN, _COMPOSE)
    steps = [verify_folder(d, allowed).step for d in datasets]
    if source is TrainSource.BOTH and set(steps) != {_BROKEN, _COMPOSE}:
        raise InputError(f"train: --source both trains on the composed and the broken scenes; got only {steps[0]} output")


def train(datasets: Sequence[Path], out: Path, init: Path, config: TrainConfig = ROUND_TRAINING, bank: Path | None = None,
          source: TrainSource | str = ROUND_INPUT.source) -> dict:
    """Train from ``init`` (a run folder with student.pt/teacher.pt, or one checkpoint) on ``datasets``;
    with a ``source`` that samples the bank, every scene is GT-sampled from ``bank`` at every step."""
    datasets = [Path(datasets)] if isinstance(datasets, (str, Path)) else [Path(d) for d in datasets]
    out = Path(out)
    source = RoundInput(source).source
    bank = None if bank is None else Path(bank)
    check_round_inputs(datasets, out, source, bank, config)
    check_training_inputs(datasets, out)
    with OutputLock(out):  # one training run per run folder (ss3dctl.engine.lock)
        return fit_train(datasets, out, init, config, bank=bank)
