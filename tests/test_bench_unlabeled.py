"""bench-unlabeled's like-for-like comparison: the labeled scenes alone, with the same box annotated in each."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

from ss3dctl.run.layout import init_run
from ss3dctl.tables.dataset import read_boxes, scene_ids
from ss3dctl.steps.sparsify import SparsifyConfig, sparsify

REPO = Path(__file__).resolve().parents[1]


def load():
    spec = importlib.util.spec_from_file_location("bench_unlabeled", REPO / "bench" / "bench_unlabeled.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_labeled_scenes_alone_keep_their_annotations(tmp_path, toy_data_dir):
    bu = load()
    sparsify(toy_data_dir, tmp_path / "mixed", SparsifyConfig(seed=3, labeled_fraction=0.5))
    split = json.loads((tmp_path / "mixed" / "split.json").read_text())
    assert split["labeled"] and split["unlabeled"]
    n = bu.labeled_subset(toy_data_dir, tmp_path / "mixed" / "split.json", tmp_path / "labeled-data")
    assert n == len(split["labeled"]) and sorted(scene_ids(tmp_path / "labeled-data")) == sorted(split["labeled"])
    full = read_boxes(toy_data_dir)
    alone = read_boxes(tmp_path / "labeled-data")
    assert len(alone) == sum(s in set(split["labeled"]) for s in full.scene_id)  # every box of those scenes
    sparsify(tmp_path / "labeled-data", tmp_path / "alone", SparsifyConfig(seed=3))
    assert bu.same_annotations(tmp_path / "mixed", tmp_path / "alone")
    sparsify(tmp_path / "labeled-data", tmp_path / "other", SparsifyConfig(seed=4))  # another draw: other boxes
    assert not bu.same_annotations(tmp_path / "mixed", tmp_path / "other")


def test_a_class_with_no_mined_instance_misses_the_coverage_target():
    bu = load()
    assert bu.coverage_verdict(0.0, None) is False  # nothing mined: no accuracy, but 0% coverage is a miss
    assert bu.coverage_verdict(None, None) is None  # no object of the class in the unlabeled scenes
    assert bu.coverage_verdict(0.61, 0.91) is True
    assert bu.coverage_verdict(0.61, 0.89) is False
    assert bu.coverage_verdict(0.59, 0.99) is False


def test_coverage_by_round_scores_each_rounds_bank_on_the_unlabeled_scenes(tmp_path):
    import numpy as np

    from conftest import toy_dataset
    from helpers import predictions_table, write_predictions
    from ss3dctl.tables.dataset import write_dataset
    from ss3dctl.steps.mine import MineConfig, init_density, mine

    bu = load()
    scenes, boxes = toy_dataset(n_scenes=14, seed=2)
    write_dataset(tmp_path / "toy", scenes, boxes, per_shard=5)
    run = tmp_path / "run"
    sparse = run / "sparse"
    sparsify(tmp_path / "toy", sparse, SparsifyConfig(per_scene=3, seed=0, labeled_fraction=0.5))
    init_run(run, sparse, rounds=3)
    # a teacher that finds every object at 0.95: round 2 mines the unlabeled scenes' objects, all correct
    gt = read_boxes(sparse, "gt_boxes")
    rows = np.flatnonzero(np.isin(gt.label, ["Car", "Pedestrian", "Cyclist"]))
    args = (list(gt.scene_id[rows]), list(gt.label[rows]), gt.boxes[rows], np.full(len(rows), 0.95, np.float32))
    plain = write_predictions(tmp_path / "plain", [predictions_table(*args, round_=2)], round_=2)
    pred1 = write_predictions(tmp_path / "pred1", [predictions_table(*args, round_=1)], round_=1)
    init_density(sparse, pred1, tmp_path / "d0.json", round_=1)
    mine(sparse, sparse, plain, plain, tmp_path / "d0.json", run / "round-02" / "mined",
         MineConfig(round=2, total_rounds=3, use_dcs=False, use_dcf=False))

    first, second, third = bu.coverage_by_round(run, 3)
    assert third is None  # round 3 has not mined: no bank yet
    for c in ("Car", "Pedestrian", "Cyclist"):
        assert first[c]["coverage"] == 0.0 and first[c]["instances"] == 0  # round 1 trains on the annotations alone
    assert all(second[c]["coverage"] > 0 and second[c]["accuracy"] == 1.0 for c in ("Car", "Pedestrian", "Cyclist"))
    assert first["unlabeled_scenes"] == second["unlabeled_scenes"] == len(json.loads((sparse / "split.json").read_text())["unlabeled"])
