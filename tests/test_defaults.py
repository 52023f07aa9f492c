"""One source of defaults: the CLI's defaults come from the library's config dataclasses, and
pipelines/defaults.mk sets the same values (parsed from its ``X ?= v`` lines)."""

from __future__ import annotations

import re
from pathlib import Path

import click
import pytest

from ss3dctl.cli import ConfigDefault, main

REPO = Path(__file__).resolve().parents[1]

# defaults.mk variable -> (command, option) whose default it must equal.
MAKE_TO_CLI = {
    "PER_SCENE": ("sparsify", "per_scene"),
    "STRATEGY": ("sparsify", "strategy"),
    "LABELED_FRACTION": ("sparsify", "labeled_fraction"),
    "NOISE_RATIO": ("sparsify", "noise_ratio"),
    "SPARSE_SEED": ("sparsify", "seed"),
    "SIZE": ("pretrain", "detector_size"),
    "PRETRAIN_EPOCHS": ("pretrain", "epochs"),
    "PRETRAIN_LR": ("pretrain", "lr"),
    "BATCH": ("pretrain", "batch_size"),
    "TRAIN_EPOCHS": ("train", "epochs"),
    "TRAIN_LR": ("train", "lr"),
    "EMA": ("train", "ema_alpha"),
    "TRAIN_SOURCE": ("train", "source"),
    "SCORE_THRESH": ("predict", "score_thresh"),
    "TAU_LOW": ("break-background", "score_thresh"),
    "MARGIN": ("break-background", "margin"),
    "MINE_MIN_SCORE": ("mine", "min_score"),
    "MAX_CLS_LOSS": ("mine", "max_cls_loss"),
    "MAX_REG_LOSS": ("mine", "max_reg_loss"),
    "DOWN_FRACTION": ("mine", "down_fraction"),
    "REVISE_IOU": ("mine", "revise_iou"),
    "D_MIN_CAR": ("mine", "d_min_car"),
    "D_MIN_PEDESTRIAN": ("mine", "d_min_pedestrian"),
    "D_MIN_CYCLIST": ("mine", "d_min_cyclist"),
    "VARIANTS": ("compose", "variants"),
    "MIN_POINTS": ("compose", "min_points"),
    "CARS": ("compose", "cars"),
    "PEDESTRIANS": ("compose", "pedestrians"),
    "CYCLISTS": ("compose", "cyclists"),
    "STREAM_INITIAL": ("stream", "initial"),
    "STREAM_BATCH": ("stream", "batch_size"),
    "STREAM_MEMORY": ("stream", "memory"),
    "STREAM_ROUNDS": ("stream", "rounds"),
    "STREAM_INITIAL_ROUNDS": ("stream", "initial_rounds"),
    "STREAM_SEED": ("stream", "seed"),
}


def make_defaults() -> dict[str, str]:
    pattern = re.compile(r"^([A-Z_][A-Z0-9_]*)\s*\?=\s*(.*?)\s*$")
    found = {}
    for line in (REPO / "pipelines" / "defaults.mk").read_text().splitlines():
        m = pattern.match(line)
        if m:
            found[m.group(1)] = m.group(2)
    return found


def cli_default(command: str, option: str):
    param = next(p for p in main.commands[command].params if p.name == option)
    value = param.default
    return value() if callable(value) else value


def same(make_value: str, cli_value) -> bool:
    if isinstance(cli_value, bool) or isinstance(cli_value, str):
        return make_value == str(cli_value)
    return float(make_value) == pytest.approx(float(cli_value), rel=1e-12, abs=0)


def test_defaults_mk_parses():
    found = make_defaults()
    assert found["T"] == "10" and "EMA" in found  # the parser sees the file's settings


@pytest.mark.parametrize("variable", sorted(MAKE_TO_CLI))
def test_defaults_mk_agrees_with_the_cli(variable):
    command, option = MAKE_TO_CLI[variable]
    make_value = make_defaults()[variable]
    cli_value = cli_default(command, option)
    assert same(make_value, cli_value), f"defaults.mk {variable} = {make_value}, but `ss3dctl {command}` defaults to {cli_value}"


def test_training_defaults_come_from_the_configs():
    from ss3dctl.detector.fit import TrainConfig
    from ss3dctl.steps.train import ROUND_TRAINING

    assert cli_default("pretrain", "epochs") == TrainConfig.epochs
    assert cli_default("pretrain", "lr") == TrainConfig.lr
    assert cli_default("train", "epochs") == ROUND_TRAINING.epochs
    assert cli_default("train", "ema_alpha") == ROUND_TRAINING.ema_alpha
    assert isinstance(main.commands["train"].params[[p.name for p in main.commands["train"].params].index("lr")].default, ConfigDefault)


def test_help_shows_the_config_value():
    from click.testing import CliRunner

    out = CliRunner().invoke(main, ["train", "--help"]).output
    assert "(dynamic)" not in out and "0.0015" in out
    assert isinstance(main.commands["train"], click.Command)


def test_init_density_and_mine_share_d_min():
    from ss3dctl.mining.curriculum import DEFAULT_D_MIN

    for cls, value in DEFAULT_D_MIN:
        option = f"d_min_{cls.lower()}"
        assert cli_default("init-density", option) == cli_default("mine", option) == value
