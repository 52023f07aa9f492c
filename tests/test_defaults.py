"""One source of defaults: the CLI's defaults come from the library's config dataclasses, and so
do the loop's settings (ss3dctl/run/settings.py), which the make rules read."""

from __future__ import annotations

import click
import pytest

from ss3dctl.cli import ConfigDefault, main
from ss3dctl.run.settings import defaults

# loop setting -> the (command, option) the loop passes it to: the setting reads the same config field.
SETTING_TO_CLI = {
    "per_scene": ("sparsify", "per_scene"),
    "strategy": ("sparsify", "strategy"),
    "labeled_fraction": ("sparsify", "labeled_fraction"),
    "noise_ratio": ("sparsify", "noise_ratio"),
    "sparse_seed": ("sparsify", "seed"),
    "size": ("pretrain", "detector_size"),
    "pretrain_epochs": ("pretrain", "epochs"),
    "pretrain_lr": ("pretrain", "lr"),
    "batch": ("pretrain", "batch_size"),
    "device": ("pretrain", "device"),
    "train_epochs": ("train", "epochs"),
    "train_lr": ("train", "lr"),
    "ema": ("train", "ema_alpha"),
    "train_source": ("train", "source"),
    "score_thresh": ("predict", "score_thresh"),
    "tau_low": ("break-background", "score_thresh"),
    "margin": ("break-background", "margin"),
    "mine_min_score": ("mine", "min_score"),
    "d0_min_score": ("init-density", "min_score"),
    "max_cls_loss": ("mine", "max_cls_loss"),
    "max_reg_loss": ("mine", "max_reg_loss"),
    "down_fraction": ("mine", "down_fraction"),
    "revise": ("mine", "revise"),
    "revise_iou": ("mine", "revise_iou"),
    "retire_after": ("mine", "retire_after"),
    "fuse_twin": ("mine", "fuse_twin"),
    "d_min_car": ("mine", "d_min_car"),
    "d_min_pedestrian": ("mine", "d_min_pedestrian"),
    "d_min_cyclist": ("mine", "d_min_cyclist"),
    "motion": ("refine-temporal", "motion"),
    "variants": ("compose", "variants"),
    "min_points": ("compose", "min_points"),
    "cars": ("compose", "cars"),
    "pedestrians": ("compose", "pedestrians"),
    "cyclists": ("compose", "cyclists"),
    "stream_initial": ("stream", "initial"),
    "stream_batch": ("stream", "batch_size"),
    "stream_memory": ("stream", "memory"),
    "stream_rounds": ("stream", "rounds"),
    "stream_initial_rounds": ("stream", "initial_rounds"),
    "stream_seed": ("stream", "seed"),
    "workers": ("sparsify", "workers"),
    "executor": ("sparsify", "executor_kind"),
}


def cli_default(command: str, option: str):
    param = next(p for p in main.commands[command].params if p.name == option)
    value = param.default
    return value() if callable(value) else value


@pytest.mark.parametrize("key", sorted(SETTING_TO_CLI))
def test_loop_setting_reads_the_field_its_command_reads(key):
    command, option = SETTING_TO_CLI[key]
    assert defaults()[key] == cli_default(command, option), f"setting {key} = {defaults()[key]!r}, `ss3dctl {command}` defaults to {cli_default(command, option)!r}"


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
