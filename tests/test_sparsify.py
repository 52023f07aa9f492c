"""sparsify: the sparse split, its strategies, noise, labeled fraction and the initial bank."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ss3dctl.tables.dataset import read_boxes
from ss3dctl.errors import ConfigError
from ss3dctl.geometry.boxes import points_from_box_frame
from ss3dctl.geometry.iou import iou3d_pairs
from ss3dctl.tables.boxes import boxes_from_arrow, make_boxes
from ss3dctl.tables.common import CLASSES
from ss3dctl.engine.shards import read_table
from ss3dctl.steps.sparsify import SparsifyConfig, perturb_box, select_boxes, sparsify


def test_one_box_per_scene_and_cost(tmp_path, toy_data_dir):
    summary = sparsify(toy_data_dir, tmp_path / "sparse", SparsifyConfig(seed=1))
    full = read_boxes(toy_data_dir)
    sparse = read_boxes(tmp_path / "sparse")
    annotatable = sum(1 for l, n in zip(full.label, full.num_points) if l in CLASSES and n > 0)
    assert annotatable > 6
    assert len(sparse) == 6 and len(set(sparse.scene_id)) == 6
    assert set(sparse.source) == {"sparse_annotation"}
    assert summary["kept_total"] == 6
    assert summary["annotation_cost"] == pytest.approx(6 / summary["class_boxes_total"])
    # every kept box is one of the scene's real boxes
    for sid, idx, box in zip(sparse.scene_id, sparse.box_index, sparse.boxes):
        match = np.nonzero((full.scene_id == sid) & (full.box_index == idx))[0]
        np.testing.assert_allclose(full.boxes[match[0]], box, atol=1e-5)
    # the hidden truth is kept whole; scenes are a reference, not a copy
    assert len(read_boxes(tmp_path / "sparse", "gt_boxes")) == len(full)
    assert (tmp_path / "sparse" / "scenes" / "_ref.json").exists()
    assert read_table(tmp_path / "sparse", "scenes", columns=["scene_id"]).num_rows == 6
    assert json.loads((tmp_path / "sparse" / "summary.json").read_text())["kept_total"] == 6


def test_bank_points_are_in_box_frame(tmp_path, toy_data_dir):
    sparsify(toy_data_dir, tmp_path / "sparse", SparsifyConfig(seed=3))
    bank = read_table(tmp_path / "sparse", "bank")
    assert bank.num_rows == 6
    for row in bank.to_pylist():
        local = np.asarray(row["points"], np.float32)
        assert len(local) == row["num_points"] > 0
        half = np.array([row["dx"], row["dy"], row["dz"]]) / 2 + 1e-4
        assert (np.abs(local[:, :3]) <= half).all()
        box = np.array([row[k] for k in ("x", "y", "z", "dx", "dy", "dz", "heading")])
        world = points_from_box_frame(local, box)
        assert np.abs(world[:, :2] - box[:2]).max() <= np.hypot(*box[3:5]) / 2 + 1e-3
        assert row["round_added"] == 0 and row["source"] == "sparse_annotation"


def test_deterministic_per_seed(tmp_path, toy_data_dir):
    sparsify(toy_data_dir, tmp_path / "a", SparsifyConfig(seed=5))
    sparsify(toy_data_dir, tmp_path / "b", SparsifyConfig(seed=5))
    a, b = read_boxes(tmp_path / "a"), read_boxes(tmp_path / "b")
    assert list(a.box_index) == list(b.box_index)
    picks = set()
    for seed in range(6):
        sparsify(toy_data_dir, tmp_path / f"s{seed}", SparsifyConfig(seed=seed))
        picks.add(tuple(read_boxes(tmp_path / f"s{seed}").box_index))
    assert len(picks) > 1


def test_rerun_skips_complete_shards(tmp_path, toy_data_dir):
    sparsify(toy_data_dir, tmp_path / "a", SparsifyConfig(seed=5))
    part = tmp_path / "a" / "boxes" / "part-00000.parquet"
    mtime = part.stat().st_mtime_ns
    summary = sparsify(toy_data_dir, tmp_path / "a", SparsifyConfig(seed=5))
    assert summary["shards_skipped"] == 2 and part.stat().st_mtime_ns == mtime


def test_strategies_pick_easy_and_hard():
    b = make_boxes(
        "s",
        ["Car", "Car", "Pedestrian", "Cyclist", "Van"],
        np.array([[5, 0, 0, 4, 2, 1.5, 0], [40, 0, 0, 4, 2, 1.5, 0], [20, 0, 0, 1, 1, 1.7, 0], [60, 0, 0, 2, 1, 1.7, 0], [3, 0, 0, 5, 2, 2, 0]]),
        difficulty=[0, 1, 0, 2, -1],
        num_points=[100, 20, 50, 8, 400],
    )
    rng = np.random.default_rng(0)
    assert list(select_boxes(b, SparsifyConfig(strategy="easy"), rng)) == [0]
    assert list(select_boxes(b, SparsifyConfig(strategy="hard"), rng)) == [3]
    assert list(select_boxes(b, SparsifyConfig(strategy="easy", per_scene=2), rng)) == [0, 2]
    # the Van (not a detection class) and boxes without points are never annotated
    b.num_points[:] = [0, 0, 0, 0, 400]
    assert len(select_boxes(b, SparsifyConfig(), rng)) == 0


def test_noise_ratio_perturbs_into_iou_band(tmp_path, toy_data_dir):
    summary = sparsify(toy_data_dir, tmp_path / "n", SparsifyConfig(seed=2, noise_ratio=1.0))
    assert summary["perturbed"] == 6
    sparse, full = read_boxes(tmp_path / "n"), read_boxes(toy_data_dir)
    for sid, idx, box in zip(sparse.scene_id, sparse.box_index, sparse.boxes):
        truth = full.boxes[np.nonzero((full.scene_id == sid) & (full.box_index == idx))[0][0]]
        iou = iou3d_pairs(truth[None], box[None].astype(np.float64))[0]
        assert 0.45 - 1e-4 <= iou <= 0.55 + 1e-4
    rng = np.random.default_rng(0)
    box = np.array([10.0, 2.0, -1.0, 0.8, 0.6, 1.7, 0.4])
    for _ in range(20):
        iou = iou3d_pairs(box[None], perturb_box(box, rng)[None])[0]
        assert 0.45 <= iou <= 0.55


def test_labeled_fraction_leaves_unlabeled_scenes(tmp_path, toy_data_dir):
    summary = sparsify(toy_data_dir, tmp_path / "f", SparsifyConfig(seed=0, labeled_fraction=0.5))
    split = json.loads((tmp_path / "f" / "split.json").read_text())
    assert len(split["labeled"]) == 3 and len(split["unlabeled"]) == 3
    sparse = read_boxes(tmp_path / "f")
    assert set(sparse.scene_id) == set(split["labeled"])
    assert summary["unlabeled_scenes"] == 3


def test_bad_config_is_refused(tmp_path, toy_data_dir):
    for bad in (SparsifyConfig(per_scene=0), SparsifyConfig(strategy="median"), SparsifyConfig(labeled_fraction=0.0), SparsifyConfig(noise_ratio=2)):
        with pytest.raises(ConfigError):
            sparsify(toy_data_dir, tmp_path / "x", bad)
    assert not (tmp_path / "x").exists()
