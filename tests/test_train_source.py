"""What a round trains on (TRAIN_SOURCE): compose's variants, or the broken scenes GT-sampled from the
round's bank at every step (Algorithm 1, lines 10-14), or both; the step, the CLI and the loop."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from helpers import predictions_table, write_predictions
from ss3dctl.cli import main
from ss3dctl.tables.dataset import read_boxes, write_dataset
from ss3dctl.detector import fit
from ss3dctl.detector.base import build_detector
from ss3dctl.detector.fit import TrainConfig
from ss3dctl.detector.pillars import PillarConfig
from ss3dctl.errors import ConfigError, InputError
from ss3dctl.run.layout import RunLayout, TrainSource
from ss3dctl.engine.shards import read_table
from ss3dctl.steps.break_background import BackgroundConfig, break_background
from ss3dctl.steps.compose import ComposeConfig, compose
from ss3dctl.steps.sparsify import SparsifyConfig, sparsify
from ss3dctl.steps.train import train
from test_layout import expected, loop_commands, outputs, targets

TINY = {"x_range": (0.0, 20.48), "y_range": (-10.24, 10.24), "z_range": (-3.0, 1.0), "point_bucket": 4096}
TARGETS = {"Car": 15, "Pedestrian": 10, "Cyclist": 10}


@pytest.fixture(scope="module")
def round1(tmp_path_factory):
    """A round 1 made by the real steps on toy scenes: the sparse split (its bank), break-background
    on truth-like no-NMS predictions, compose (one variant), and an untrained micro detector."""
    from conftest import toy_dataset

    root = tmp_path_factory.mktemp("source")
    scenes, boxes = toy_dataset(6, seed=3)
    write_dataset(root / "data", scenes, boxes, per_shard=3)
    sparse = root / "sparse"
    sparsify(root / "data", sparse, SparsifyConfig(seed=0))
    gt = read_boxes(sparse, "gt_boxes")
    gt = gt.take(np.nonzero(np.isin(gt.label, ["Car", "Pedestrian", "Cyclist"]))[0])
    pred = write_predictions(root / "nonms", [predictions_table(gt.scene_id, gt.label, gt.boxes, np.full(len(gt), 0.05, np.float32))])
    break_background(sparse, pred, sparse, root / "broken", BackgroundConfig(round=1))
    compose(root / "broken", sparse, root / "composed", ComposeConfig(round=1, variants=1))
    init = build_detector("pillars", PillarConfig(size="micro", **TINY)).save(root / "init.pt", {})
    return {"root": root, "sparse": sparse, "broken": root / "broken", "composed": root / "composed", "init": init}


def config(**kw) -> TrainConfig:
    base = dict(epochs=1, batch_size=2, lr=1e-3, size="micro", detector_options=TINY, gt_sampling=TARGETS, seed=0, prefetch=0)
    return TrainConfig(**{**base, **kw})


def spy_on_sampling(monkeypatch) -> list[dict]:
    """Record every GT-sampling call of the training loop: the scene, the pool and what was pasted."""
    calls, real = [], fit.gt_sample

    def spy(points, boxes, labels, pool, counts, rng, min_points=5, scene_id=None):
        result = real(points, boxes, labels, pool, counts, rng, min_points, scene_id)
        calls.append({"scene": scene_id, "pool": pool, "before": len(boxes), "pasted": result[1][len(boxes):]})
        return result

    monkeypatch.setattr(fit, "gt_sample", spy)
    return calls


def test_broken_bank_training_pastes_the_rounds_bank_at_every_step(round1, tmp_path, monkeypatch):
    calls = spy_on_sampling(monkeypatch)
    out = tmp_path / "model"
    summary = train([round1["broken"]], out, round1["init"], config(), bank=round1["sparse"], source="broken+bank")
    assert summary["scenes"] == 6 and not summary["skipped"]
    bank = read_table(round1["sparse"], "bank")
    # Every scene of the epoch was GT-sampled, from the round's whole bank.
    assert sorted(c["scene"] for c in calls) == sorted(read_table(round1["broken"], "scenes", columns=["scene_id"]).column("scene_id").to_pylist())
    assert all(len(c["pool"]) == bank.num_rows for c in calls)
    pasted = [(c, box) for c in calls for box in c["pasted"]]
    assert len(pasted) > 0
    for call, box in pasted:  # each pasted box is a bank instance of another scene, where it was observed
        match = np.nonzero(np.all(np.isclose(call["pool"].boxes, box), axis=1))[0]
        assert len(match) and all(call["pool"].scene_id[m] != call["scene"] for m in match)
    ident = json.loads((out / "train_config.json").read_text())
    assert ident["bank"] == str(round1["sparse"].resolve()) and ident["datasets"] == [str(round1["broken"].resolve())]


def test_composed_source_samples_nothing(round1, tmp_path, monkeypatch):
    """Today's way: compose's variants hold no bank, so training pastes nothing more."""
    calls = spy_on_sampling(monkeypatch)
    summary = train([round1["composed"]], tmp_path / "model", round1["init"], config(), source="composed")
    assert summary["scenes"] == 6 and calls == []
    assert "bank" not in json.loads((tmp_path / "model" / "train_config.json").read_text())


def test_both_sources_train_on_composed_and_broken_all_sampled(round1, tmp_path, monkeypatch):
    calls = spy_on_sampling(monkeypatch)
    summary = train([round1["composed"], round1["broken"]], tmp_path / "model", round1["init"], config(), bank=round1["sparse"], source="both")
    assert summary["scenes"] == 12 and len(calls) == 12
    assert sum("#" in c["scene"] for c in calls) == 6  # the composed variants are topped up too


@pytest.mark.parametrize("case, error, match", [
    ("composed with a bank", ConfigError, "--bank is read only with"),
    ("broken+bank without a bank", ConfigError, "give it with --bank"),
    ("broken+bank on the sparse scenes", InputError, "made by step 'sparsify'"),
    ("both on the broken scenes only", InputError, "composed and the broken scenes"),
    ("a bank folder without a bank", InputError, "holds no bank table"),
    ("no class targets", ConfigError, "every class target is 0"),
    ("an unknown source", ConfigError, "source must be one of"),
])
def test_source_refusals_write_nothing(round1, tmp_path, case, error, match):
    r = round1
    args = {
        "composed with a bank": ([r["composed"]], r["sparse"], "composed", config()),
        "broken+bank without a bank": ([r["broken"]], None, "broken+bank", config()),
        "broken+bank on the sparse scenes": ([r["sparse"]], r["sparse"], "broken+bank", config()),
        "both on the broken scenes only": ([r["broken"]], r["sparse"], "both", config()),
        "a bank folder without a bank": ([r["broken"]], r["composed"], "broken+bank", config()),
        "no class targets": ([r["broken"]], r["sparse"], "broken+bank", config(gt_sampling={"Car": 0})),
        "an unknown source": ([r["broken"]], r["sparse"], "broken", config()),
    }[case]
    datasets, bank, source, cfg = args
    with pytest.raises(error, match=match):
        train(datasets, tmp_path / "model", r["init"], cfg, bank=bank, source=source)
    assert not (tmp_path / "model").exists()


def test_cli_train_source_and_bank(round1, tmp_path):
    r = round1
    base = ["train", str(r["broken"]), "--init", str(r["init"]), "--epochs", "1", "--quiet"]
    bad = CliRunner().invoke(main, base + ["--out", str(tmp_path / "bad"), "--bank", str(r["sparse"])])
    assert bad.exit_code == 2 and "--bank is read only with" in bad.output and len(bad.output.strip().splitlines()) == 1
    ok = CliRunner().invoke(main, base + ["--out", str(tmp_path / "ok"), "--source", "broken+bank", "--bank", str(r["sparse"]), "--cars", "4"])
    assert ok.exit_code == 0, ok.output
    ident = json.loads((tmp_path / "ok" / "train_config.json").read_text())
    assert ident["bank"] == str(r["sparse"].resolve()) and dict(map(tuple, ident["train_config"]["gt_sampling"]))["Car"] == 4


def test_cli_defaults_come_from_the_config():
    from test_defaults import cli_default

    from ss3dctl.steps.train import ROUND_INPUT, ROUND_TRAINING

    assert cli_default("train", "source") == ROUND_INPUT.source.value
    choices = next(p for p in main.commands["train"].params if p.name == "source").type.choices
    assert tuple(choices) == tuple(s.value for s in TrainSource)
    # the loop's CARS/PEDESTRIANS/CYCLISTS/MIN_POINTS feed compose and train alike: same defaults.
    for option in ("cars", "pedestrians", "cyclists", "min_points"):
        assert cli_default("train", option) == cli_default("compose", option)
    assert dict(ROUND_TRAINING.gt_sampling)["Car"] == cli_default("train", "cars")


def train_argv(commands, t):
    argv = next(a for a in commands if a[0] == "train" and f"round-{t:02d}" in a[a.index("--out") + 1])
    return argv[1:next(i for i, a in enumerate(argv) if a.startswith("--"))], argv


@pytest.mark.parametrize("source", ["broken+bank", "both"])
def test_loop_trains_on_the_source_and_skips_compose_for_broken_bank(tmp_path, source):
    layout = RunLayout(tmp_path / "run")
    commands = loop_commands(layout.root, targets(layout), TRAIN_SOURCE=source)
    want = expected(layout)
    for t in (1, 2):
        data, argv = train_argv(commands, t)
        assert data == [str(p) for p in layout.round(t).train_data(source)]
        assert argv[argv.index("--source") + 1] == source
        want[("train", t, "bank")] = str(layout.bank_dir(t, layout.default_sparse))
        if source == "broken+bank":
            del want[("compose", t, "")], want[("compose", t, "bank")]
    assert outputs(commands, tmp_path / "val") == want
    assert any(a[0] == "compose" for a in commands) == (source == "both")


def test_loop_default_source_is_the_settings_default(tmp_path):
    from ss3dctl.run.settings import defaults

    source = TrainSource(defaults()["train_source"])
    layout = RunLayout(tmp_path / "run")
    commands = loop_commands(layout.root, [layout.round(1).student])
    data, argv = train_argv(commands, 1)
    assert data == [str(p) for p in layout.round(1).train_data(source)] and ("--bank" in argv) == source.samples_bank
    assert any(a[0] == "compose" for a in commands) == source.reads_composed
