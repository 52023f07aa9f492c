"""bench-unlabeled's like-for-like comparison: the labeled scenes alone, with the same box annotated in each."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

from ss3dctl.dataset import read_boxes, scene_ids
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
