"""mine, break-background and compose on a toy dataset with predictions written as a detector would."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from helpers import predictions_table, write_predictions
from ss3dctl.mining.curriculum import density_threshold, histogram_breakpoint, initial_density
from ss3dctl.tables.dataset import iter_scenes, read_boxes
from ss3dctl.errors import InputError, StepOrderError
from ss3dctl.geometry.augment import GlobalAugment
from ss3dctl.geometry.inside import count_points_in_boxes, points_in_boxes
from ss3dctl.geometry.iou import bev_iou
from ss3dctl.engine.shards import read_table
from ss3dctl.tables.bank import read_bank_table
from ss3dctl.steps.break_background import BackgroundConfig, break_background
from ss3dctl.steps.compose import ComposeConfig, compose
from ss3dctl.steps.mine import MineConfig, init_density, mine
from ss3dctl.steps.sparsify import SparsifyConfig, sparsify


@pytest.fixture
def sparse_dir(tmp_path, toy_data_dir):
    out = tmp_path / "sparse"
    sparsify(toy_data_dir, out, SparsifyConfig(seed=0))
    return out


def truth_predictions(sparse_dir, tmp_path, name, round_, score=0.9, augment=None, jitter=0.0, drop_every=0):
    """Predictions = the hidden truth's class boxes (what a perfect teacher would say)."""
    gt = read_boxes(sparse_dir, "gt_boxes")
    keep = np.array([l in ("Car", "Pedestrian", "Cyclist") for l in gt.label])
    gt = gt.take(np.nonzero(keep)[0])
    if drop_every:
        gt = gt.take(np.arange(len(gt))[np.arange(len(gt)) % drop_every != 0])
    rng = np.random.default_rng(0)
    boxes = gt.boxes.copy()
    boxes[:, :2] += rng.normal(0, jitter, (len(boxes), 2))
    scores = np.full(len(gt), score, np.float32)
    tables = [predictions_table(gt.scene_id, gt.label, boxes, scores, round_=round_)]
    if augment is not None:
        aug = GlobalAugment(**augment)
        tables.append(predictions_table(gt.scene_id, gt.label, aug.apply_boxes(boxes), scores, frame="augmented", augment=augment, round_=round_, pass_id="aug"))
    return write_predictions(tmp_path / name, tables, round_=round_)


def test_histogram_breakpoint_finds_steepest_fall():
    values = np.r_[np.full(50, 0.05), np.full(45, 0.15), np.full(5, 0.25), np.full(4, 0.35)]
    bp = histogram_breakpoint(values, bins=4, value_range=(0.0, 0.4))
    assert list(bp.counts) == [50, 45, 5, 4] and bp.drop_bin == 1
    assert bp.threshold == pytest.approx(0.2)
    assert histogram_breakpoint(np.array([0.1, 0.2]), bins=4).threshold == np.inf  # too few values: keep all
    assert histogram_breakpoint(np.linspace(0, 1, 100), bins=4, value_range=(0, 1)).threshold == np.inf  # flat


def test_density_curriculum_is_linear_then_flat():
    assert density_threshold(100, 10, 0, 10) == 100
    assert density_threshold(100, 10, 4, 10) == pytest.approx(100 - 90 * 4 / 8)
    assert density_threshold(100, 10, 8, 10) == 10
    assert density_threshold(100, 10, 10, 10) == 10
    d0 = initial_density(np.array(["Car", "Car", "Pedestrian"], dtype=object), np.array([10, 30, 7]), ("Car", "Pedestrian", "Cyclist"), fallback=-1)
    assert d0 == {"Car": 20.0, "Pedestrian": 7.0, "Cyclist": -1}


def test_break_background_removes_predicted_keeps_bank(tmp_path, sparse_dir):
    pred = truth_predictions(sparse_dir, tmp_path, "nonms", round_=1, score=0.2)  # above the default tau_low
    summary = break_background(sparse_dir, pred, sparse_dir, tmp_path / "broken", BackgroundConfig(round=1))
    gt = read_boxes(sparse_dir, "gt_boxes")
    bank = read_table(sparse_dir, "bank")
    bank_ids = {(r["scene_id"]) for r in bank.to_pylist()}
    broken = {s.scene_id: s for s in iter_scenes(tmp_path / "broken")}
    original = {s.scene_id: s for s in iter_scenes(sparse_dir)}
    assert set(broken) == set(original) and summary["scenes"] == 6
    sparse = read_boxes(sparse_dir)
    for sid, scene in original.items():
        rows = np.nonzero((gt.scene_id == sid) & np.isin(gt.label, ["Car", "Pedestrian", "Cyclist"]))[0]
        kept = {int(i) for i in sparse.box_index[sparse.scene_id == sid]}
        after = count_points_in_boxes(broken[sid].points[:, :3], gt.boxes[rows])
        before = count_points_in_boxes(scene.points[:, :3], gt.boxes[rows])
        for k, r in enumerate(rows):
            if int(gt.box_index[r]) in kept:
                assert after[k] == before[k] > 0  # the annotated instance is put back whole
            else:
                assert after[k] == 0  # missing-annotated objects' points are gone
        # background far from every box is untouched
        far = points_in_boxes(scene.points[:, :3], gt.boxes[rows], margin=0.5) < 0
        assert len(broken[sid].points) >= far.sum()
    boxes = read_boxes(tmp_path / "broken")
    assert len(boxes) == bank.num_rows and set(boxes.source) == {"sparse_annotation"}
    assert bank_ids == set(boxes.scene_id)


def test_break_background_refuses_wrong_round_and_foreign_bank(tmp_path, sparse_dir, toy_data_dir):
    pred = truth_predictions(sparse_dir, tmp_path, "nonms", round_=2)
    with pytest.raises(InputError, match="round 2, expected round 1"):
        break_background(sparse_dir, pred, sparse_dir, tmp_path / "broken", BackgroundConfig(round=1))
    assert not (tmp_path / "broken").exists()
    other_scenes, other_boxes = __import__("conftest").toy_dataset(3, seed=9)
    for s in other_scenes:
        s.scene_id = "other-" + s.scene_id
    other_boxes.scene_id = np.array(["other-" + s for s in other_boxes.scene_id], dtype=object)
    from ss3dctl.tables.dataset import write_dataset

    write_dataset(tmp_path / "other", other_scenes, other_boxes)
    sparsify(tmp_path / "other", tmp_path / "other-sparse")
    pred1 = truth_predictions(sparse_dir, tmp_path, "nonms1", round_=1)
    with pytest.raises(InputError, match="not in this dataset"):
        break_background(sparse_dir, pred1, tmp_path / "other-sparse", tmp_path / "broken", BackgroundConfig(round=1))
    assert not (tmp_path / "broken").exists()


def test_compose_variants_are_complete_and_non_overlapping(tmp_path, sparse_dir):
    pred = truth_predictions(sparse_dir, tmp_path, "nonms", round_=1, score=0.05)
    break_background(sparse_dir, pred, sparse_dir, tmp_path / "broken", BackgroundConfig(round=1))
    summary = compose(tmp_path / "broken", sparse_dir, tmp_path / "composed", ComposeConfig(variants=3, seed=1, round=1))
    scenes = list(iter_scenes(tmp_path / "composed"))
    assert len(scenes) == 18 and summary["scenes_out"] == 18
    boxes = read_boxes(tmp_path / "composed")
    pasted_any = 0
    for scene in scenes:
        rows = np.nonzero(boxes.scene_id == scene.scene_id)[0]
        b = boxes.boxes[rows]
        iou = bev_iou(b, b)
        np.fill_diagonal(iou, 0)
        assert (iou <= 1e-9).all(), f"overlapping boxes in {scene.scene_id}"
        counts = count_points_in_boxes(scene.points[:, :3], b)
        sampled = boxes.source[rows] == "sampled"
        pasted_any += sampled.sum()
        assert (counts[sampled] >= 5).all()
        assert all(t and not t.startswith(scene.scene_id.split("#")[0] + "/") for t in boxes.instance_id[rows][sampled])
    assert pasted_any > 0
    # variants differ
    a = boxes.boxes[boxes.scene_id == scenes[0].scene_id]
    b = boxes.boxes[boxes.scene_id == scenes[1].scene_id]
    assert a.shape != b.shape or not np.allclose(a, b)


def test_compose_refuses_incomplete_broken_set(tmp_path, sparse_dir):
    pred = truth_predictions(sparse_dir, tmp_path, "nonms", round_=1, score=0.05)
    break_background(sparse_dir, pred, sparse_dir, tmp_path / "broken", BackgroundConfig(round=1))
    (tmp_path / "broken" / "scenes" / "part-00001.parquet").unlink()
    with pytest.raises(InputError, match="missing"):
        compose(tmp_path / "broken", sparse_dir, tmp_path / "composed", ComposeConfig(round=1))
    assert not (tmp_path / "composed").exists()


def test_mine_selects_confident_consistent_dense(tmp_path, sparse_dir):
    augment = {"flip_x": True, "flip_y": False, "scale": 1.1, "rotation": 0.3}
    plain = truth_predictions(sparse_dir, tmp_path, "plain", round_=2, augment=augment, score=0.95)
    pred1 = truth_predictions(sparse_dir, tmp_path, "pred1", round_=1, score=0.95)
    d0 = init_density(sparse_dir, pred1, tmp_path / "d0.json", round_=1)
    assert d0["d0"]["Car"] > 0
    summary = mine(sparse_dir, sparse_dir, plain, plain, tmp_path / "d0.json", tmp_path / "mined",
                   MineConfig(round=2, total_rounds=10, use_dlf=False))
    bank_before = read_table(sparse_dir, "bank")
    bank = read_bank_table(tmp_path / "mined")
    assert bank.num_rows == bank_before.num_rows + summary["selected_total"] > bank_before.num_rows
    # the sparse annotations are kept as they were (bank shards follow the scenes shards: each holds
    # the previous bank's instances of its scenes, then the new ones)
    rows = bank.to_pylist()
    kept = [r for r in rows if r["round_added"] == 0]
    assert [r["instance_id"] for r in kept] == bank_before.column("instance_id").to_pylist()
    assert [r["points"] for r in kept] == bank_before.column("points").to_pylist()
    new = [r for r in rows if r["round_added"] != 0]
    assert len({r["instance_id"] for r in rows}) == len(rows)
    assert all(r["source"] == "pseudo" and r["round_added"] == 2 for r in new)
    assert all(r["consistency"] > 0.99 for r in new)  # A(r) pairs exactly with r~
    # mined instances match hidden truth boxes (the predictions were the truth)
    gt = read_boxes(sparse_dir, "gt_boxes")
    for r in new:
        rows = np.nonzero(gt.scene_id == r["scene_id"])[0]
        box = np.array([[r[k] for k in ("x", "y", "z", "dx", "dy", "dz", "heading")]])
        assert bev_iou(box, gt.boxes[rows]).max() > 0.99
        assert len(r["points"]) == r["num_points"]
    thresholds = json.loads((tmp_path / "mined" / "thresholds.json").read_text())
    assert set(thresholds["classes"]) == {"Car", "Pedestrian", "Cyclist"}
    assert (tmp_path / "mined" / "histograms.png").read_bytes()[:4] == b"\x89PNG"


def test_mine_inconsistent_predictions_are_suppressed(tmp_path, sparse_dir):
    augment = {"flip_x": False, "flip_y": True, "scale": 0.9, "rotation": -0.2}
    aug_map = GlobalAugment(**augment)
    plain = truth_predictions(sparse_dir, tmp_path, "plain", round_=2, score=0.95)
    # on A(P) the detector agrees for even rows and is 3 m off for odd rows
    gt = read_boxes(sparse_dir, "gt_boxes")
    rows = np.nonzero(np.isin(gt.label, ["Car", "Pedestrian", "Cyclist"]))[0]
    moved = gt.boxes[rows].copy()
    moved[1::2, 0] += 3.0
    aug = write_predictions(tmp_path / "aug", [predictions_table(gt.scene_id[rows], gt.label[rows], aug_map.apply_boxes(moved),
                                                                 np.full(len(rows), 0.95), frame="augmented", augment=augment, round_=2)], round_=2)
    pred1 = truth_predictions(sparse_dir, tmp_path, "pred1", round_=1)
    init_density(sparse_dir, pred1, tmp_path / "d0.json", round_=1)
    summary = mine(sparse_dir, sparse_dir, plain, aug, tmp_path / "d0.json", tmp_path / "mined",
                   MineConfig(round=2, total_rounds=10, use_dlf=False, use_dcf=False))
    consistent = {(gt.scene_id[r], tuple(np.round(gt.boxes[r, :2], 3))) for r in rows[0::2]}
    new = [r for r in read_bank_table(tmp_path / "mined").to_pylist() if r["round_added"] == 2]
    assert new, summary
    for r in new:
        assert (r["scene_id"], tuple(np.round([r["x"], r["y"]], 3))) in consistent
        assert r["consistency"] > 0.99
    # with DCS off the inconsistent ones are mined too
    summary_off = mine(sparse_dir, sparse_dir, plain, aug, tmp_path / "d0.json", tmp_path / "mined-off",
                       MineConfig(round=2, total_rounds=10, use_dlf=False, use_dcs=False, use_dcf=False))
    assert summary_off["selected_total"] > summary["selected_total"]


def test_mine_caps_a_weak_teachers_thresholds(tmp_path, sparse_dir):
    # A weak teacher: right boxes, but every score in [0.15, 0.45], so every loss is above -ln 0.5.
    gt = read_boxes(sparse_dir, "gt_boxes")
    rows = np.nonzero(np.isin(gt.label, ["Car", "Pedestrian", "Cyclist"]))[0]
    scores = np.random.default_rng(1).uniform(0.15, 0.45, len(rows)).astype(np.float32)
    plain = write_predictions(tmp_path / "plain", [predictions_table(gt.scene_id[rows], gt.label[rows], gt.boxes[rows], scores, round_=2)], round_=2)
    pred1 = truth_predictions(sparse_dir, tmp_path, "pred1", round_=1)
    init_density(sparse_dir, pred1, tmp_path / "d0.json", round_=1)
    only_dlf = dict(round=2, total_rounds=10, use_dcs=False, use_dcf=False)
    capped = mine(sparse_dir, sparse_dir, plain, plain, tmp_path / "d0.json", tmp_path / "capped", MineConfig(**only_dlf))
    assert capped["selected_total"] == 0
    thresholds = json.loads((tmp_path / "capped" / "thresholds.json").read_text())["classes"]
    for c, entry in thresholds.items():
        if entry["candidates"] >= 4:
            assert entry["dlf"]["capped"] and entry["dlf"]["lambda_u"] == pytest.approx(-np.log(0.5))
            assert entry["dlf"]["breakpoint"] > entry["dlf"]["lambda_u"]
    # without the cap the breakpoint alone admits some of them
    uncapped = mine(sparse_dir, sparse_dir, plain, plain, tmp_path / "d0.json", tmp_path / "uncapped",
                    MineConfig(**only_dlf, max_cls_loss=10.0))
    assert uncapped["selected_total"] > 0


def test_steps_refuse_predictions_of_another_model(tmp_path, sparse_dir):
    gt = read_boxes(sparse_dir, "gt_boxes")
    rows = np.nonzero(np.isin(gt.label, ["Car", "Pedestrian", "Cyclist"]))[0]
    augment = {"flip_x": True, "flip_y": False, "scale": 1.0, "rotation": 0.0}
    scores = np.full(len(rows), 0.9, np.float32)
    plain = write_predictions(tmp_path / "plain", [predictions_table(gt.scene_id[rows], gt.label[rows], gt.boxes[rows], scores, round_=2, model_id="teacher:aaaa")], round_=2)
    aug = write_predictions(tmp_path / "aug", [predictions_table(gt.scene_id[rows], gt.label[rows], GlobalAugment(**augment).apply_boxes(gt.boxes[rows]), scores,
                                                                 frame="augmented", augment=augment, round_=2, model_id="teacher:bbbb")], round_=2)
    pred1 = truth_predictions(sparse_dir, tmp_path, "pred1", round_=1)
    init_density(sparse_dir, pred1, tmp_path / "d0.json", round_=1)
    with pytest.raises(InputError, match="same teacher"):
        mine(sparse_dir, sparse_dir, plain, aug, tmp_path / "d0.json", tmp_path / "m", MineConfig(round=2, total_rounds=10))
    with pytest.raises(InputError, match="expected the teacher 'teacher:bbbb'"):
        mine(sparse_dir, sparse_dir, plain, plain, tmp_path / "d0.json", tmp_path / "m", MineConfig(round=2, total_rounds=10, teacher_id="teacher:bbbb"))
    with pytest.raises(InputError, match="expected the teacher"):
        break_background(sparse_dir, plain, sparse_dir, tmp_path / "b", BackgroundConfig(round=2, teacher_id="teacher:bbbb"))
    assert not (tmp_path / "m").exists() and not (tmp_path / "b").exists()
    # the right teacher passes (no augmented pass of its own here, so DCS is off)
    summary = mine(sparse_dir, sparse_dir, plain, plain, tmp_path / "d0.json", tmp_path / "m",
                   MineConfig(round=2, total_rounds=10, teacher_id="teacher:aaaa", use_dcs=False))
    assert summary["selected_total"] > 0


def test_mine_order_checks(tmp_path, sparse_dir):
    plain = truth_predictions(sparse_dir, tmp_path, "plain", round_=2)
    with pytest.raises(StepOrderError, match="round 2 on"):
        mine(sparse_dir, sparse_dir, plain, plain, tmp_path / "d0.json", tmp_path / "m", MineConfig(round=1, total_rounds=10))
    with pytest.raises(StepOrderError, match="init-density"):
        mine(sparse_dir, sparse_dir, plain, plain, tmp_path / "d0.json", tmp_path / "m", MineConfig(round=2, total_rounds=10))
    pred1 = truth_predictions(sparse_dir, tmp_path, "pred1", round_=1)
    init_density(sparse_dir, pred1, tmp_path / "d0.json", round_=1)
    with pytest.raises(InputError, match="round 2, expected round 3"):
        mine(sparse_dir, sparse_dir, plain, plain, tmp_path / "d0.json", tmp_path / "m", MineConfig(round=3, total_rounds=10))
    assert not (tmp_path / "m").exists()


def test_unlabeled_scenes_go_through_the_loop(tmp_path, toy_data_dir):
    """Scenes left without boxes by --labeled-fraction are mined, broken and composed like the rest."""
    sparse = tmp_path / "half"
    sparsify(toy_data_dir, sparse, SparsifyConfig(seed=0, labeled_fraction=0.5))
    split = json.loads((sparse / "split.json").read_text())
    assert len(split["unlabeled"]) == 3
    pred1 = truth_predictions(sparse, tmp_path, "pred1", round_=1)
    init_density(sparse, pred1, tmp_path / "d0.json", round_=1)
    plain = truth_predictions(sparse, tmp_path, "plain", round_=2, augment={"flip_x": True, "flip_y": False, "scale": 1.05, "rotation": 0.1})
    mine(sparse, sparse, plain, plain, tmp_path / "d0.json", tmp_path / "mined", MineConfig(round=2, total_rounds=4, use_dlf=False))
    bank = read_bank_table(tmp_path / "mined")
    mined_scenes = set(bank.filter(np.asarray(bank.column("source").to_pylist()) == "pseudo").column("scene_id").to_pylist())
    assert mined_scenes & set(split["unlabeled"])
    nonms = truth_predictions(sparse, tmp_path, "nonms2", round_=2, score=0.05)
    break_background(sparse, nonms, tmp_path / "mined", tmp_path / "broken", BackgroundConfig(round=2))
    compose(tmp_path / "broken", tmp_path / "mined", tmp_path / "composed", ComposeConfig(variants=1, round=2))
    composed = read_boxes(tmp_path / "composed")
    for sid in split["unlabeled"]:
        assert (composed.scene_id == f"{sid}#0").any()


def test_report_sorts_mined_instances_by_kind():
    from ss3dctl.tables.bank import bank_to_table
    from ss3dctl.tables.boxes import make_boxes
    from ss3dctl.run.report import mined_errors

    car = [10.0, 0.0, -0.8, 4.0, 1.8, 1.5, 0.0]
    ped = [15.0, 5.0, -0.9, 0.6, 0.6, 1.7, 0.0]
    gt = make_boxes(["s0", "s0"], ["Car", "Pedestrian"], np.array([car, ped]))
    mined = np.array([
        ped,                                   # correct
        [15.2, 5.15, -0.9, 0.6, 0.6, 1.7, 0.0],  # on the pedestrian, IoU 0.33: misplaced
        car,                                   # a "pedestrian" on the car: other class
        [30.0, -8.0, -0.9, 0.6, 0.6, 1.7, 0.0],  # on nothing: background
        car,                                   # a correct car, but of round 1: not counted
    ])
    table = bank_to_table([f"i{k}" for k in range(5)], "s0", ["Pedestrian"] * 4 + ["Car"], mined, "pseudo",
                          round_added=[2, 2, 2, 2, 1], score=0.9, num_points=10, difficulty=-1,
                          points=[np.zeros((10, 4), np.float32)] * 5)
    out = mined_errors(table, gt, 2)
    assert out["Pedestrian"] == {"correct": 1, "misplaced": 1, "other_class": 1, "background": 1}
    assert sum(out["Car"].values()) == 0


def test_missing_teacher_checkpoint_is_one_clear_line(tmp_path, sparse_dir):
    from click.testing import CliRunner

    from ss3dctl.cli import main

    result = CliRunner().invoke(main, ["break-background", str(sparse_dir), "--pred", str(tmp_path / "pred"), "--bank", str(sparse_dir),
                                       "--out", str(tmp_path / "b"), "--round", "1", "--teacher", str(tmp_path / "missing.pt")])
    assert result.exit_code == 2
    assert "missing.pt: no such teacher checkpoint" in result.output
    assert not (tmp_path / "b").exists()


def test_removal_share_over_unannotated_objects_keeps_its_denominator(tmp_path, sparse_dir):
    """missing_points_removed is over the objects no bank box holds, a set that shrinks as the bank
    grows; unannotated_points_as_background is over every unannotated class object, so mining an
    object (a bank box on it) lowers it while its denominator stays."""
    import pyarrow as pa

    from ss3dctl.run.report import removal_stats
    from ss3dctl.tables.bank import bank_to_table
    from ss3dctl.tables.common import boxes_from_table, conform

    pred = truth_predictions(sparse_dir, tmp_path, "nonms", round_=1, score=0.2, drop_every=3)  # the teacher misses a third
    break_background(sparse_dir, pred, sparse_dir, tmp_path / "broken", BackgroundConfig(round=1))
    gt = read_boxes(sparse_dir, "gt_boxes")
    annotations = read_bank_table(sparse_dir)
    before = {s.scene_id: s.points for s in iter_scenes(sparse_dir)}
    after = {s.scene_id: s.points for s in iter_scenes(tmp_path / "broken")}
    # Brute force: the class objects no annotation holds, their points before and after.
    ann_scenes, ann_boxes = np.asarray(annotations.column("scene_id").to_pylist()), boxes_from_table(annotations)
    missed, total, left = [], 0, 0
    for j in range(len(gt)):
        if gt.label[j] not in ("Car", "Pedestrian", "Cyclist"):
            continue
        sid, box = gt.scene_id[j], gt.boxes[j : j + 1]
        ann = ann_scenes == sid
        if ann.any() and bev_iou(box, ann_boxes[ann]).max() >= 0.5:
            continue
        kept = int(count_points_in_boxes(after[sid][:, :3], box).sum())
        total += int(count_points_in_boxes(before[sid][:, :3], box).sum())
        left += kept
        if kept:
            missed.append(j)
    assert total > 0 and left > 0  # the missed third keeps its points
    first = removal_stats(sparse_dir, tmp_path / "broken", annotations, gt)
    assert first["unannotated_points"] == total == first["missing_points"]
    assert first["unannotated_points_as_background"] == pytest.approx(left / total)
    assert first["unannotated_points_as_background"] == pytest.approx(1.0 - first["missing_points_removed"])
    # Mine the objects the teacher missed: they leave the missing set, the denominator stays.
    mined = bank_to_table([f"m{k}" for k in range(len(missed))], [gt.scene_id[j] for j in missed], [gt.label[j] for j in missed],
                          gt.boxes[missed], "pseudo", round_added=2, score=0.9, num_points=10, difficulty=-1,
                          points=[np.zeros((10, 4), np.float32)] * len(missed))
    annotated = conform(annotations, "bank")
    grown = pa.concat_tables([annotated, conform(mined, "bank").cast(annotated.schema)])
    second = removal_stats(sparse_dir, tmp_path / "broken", grown, gt)
    assert second["unannotated_points"] == total and second["missing_points"] < first["missing_points"]
    assert second["unannotated_points_as_background"] == pytest.approx(0.0)


def test_fuse_with_twins_averages_two_views():
    from ss3dctl.mining.twins import fuse_with_twins

    boxes = np.array([[10.0, 2.0, -1.0, 4.0, 1.8, 1.5, 3.1], [5.0, 0.0, -1.0, 0.8, 0.6, 1.7, 0.2]])
    twins = np.array([[10.4, 2.2, -0.8, 4.2, 1.6, 1.5, -3.1], [5.0, 0.0, -1.0, 0.8, 0.6, 1.7, 0.2 + np.pi]])
    fused = fuse_with_twins(boxes, twins)
    assert np.allclose(fused[:, :6], (boxes[:, :6] + twins[:, :6]) / 2)
    # 3.1 and -3.1 are 0.083 apart across -pi/pi: half-way is pi (written -pi), not 0
    assert np.isclose(abs(fused[0, 6]), np.pi) and -np.pi <= fused[0, 6] < np.pi
    assert np.isclose(fused[1, 6], 0.2)  # a twin facing the other way does not turn the box


def test_mine_fuse_twin_mines_the_mean_of_the_pair(tmp_path, sparse_dir):
    """Plain boxes 0.1 m ahead of the truth, augmented ones 0.1 m behind it: --fuse-twin mines the truth."""
    augment = {"flip_x": False, "flip_y": True, "scale": 1.05, "rotation": 0.4}
    aug_map = GlobalAugment(**augment)
    gt = read_boxes(sparse_dir, "gt_boxes")
    rows = np.nonzero(np.isin(gt.label, ["Car", "Pedestrian", "Cyclist"]))[0]
    truth = gt.boxes[rows].astype(np.float64)
    ahead, behind = truth.copy(), truth.copy()
    ahead[:, 0] += 0.1
    behind[:, 0] -= 0.1
    scores = np.full(len(rows), 0.95)
    plain = write_predictions(tmp_path / "plain", [predictions_table(gt.scene_id[rows], gt.label[rows], ahead, scores, round_=2)], round_=2)
    aug = write_predictions(tmp_path / "aug", [predictions_table(gt.scene_id[rows], gt.label[rows], aug_map.apply_boxes(behind), scores,
                                                                 frame="augmented", augment=augment, round_=2)], round_=2)
    init_density(sparse_dir, truth_predictions(sparse_dir, tmp_path, "pred1", round_=1), tmp_path / "d0.json", round_=1)
    config = MineConfig(round=2, total_rounds=10, use_dlf=False, use_dcs=False, use_dcf=False)
    found = {}
    for fuse in (False, True):
        out = tmp_path / f"mined-{fuse}"
        mine(sparse_dir, sparse_dir, plain, aug, tmp_path / "d0.json", out, dataclasses.replace(config, fuse_twin=fuse))
        new = [r for r in read_bank_table(out).to_pylist() if r["round_added"] == 2]
        assert new
        found[fuse] = np.array([[r[k] for k in ("x", "y", "z", "dx", "dy", "dz", "heading")] for r in new])
        for r, box in zip(new, found[fuse]):
            same = rows[gt.scene_id[rows] == r["scene_id"]]
            offset = np.abs(gt.boxes[same, 0] - box[0]).min()
            assert np.isclose(offset, 0.0 if fuse else 0.1, atol=1e-4), (fuse, offset)
    assert len(found[True]) == len(found[False])


def test_report_names_the_detector_that_made_the_val_predictions(tmp_path):
    from ss3dctl.run.report import format_rounds, scored_model

    box = np.array([[10.0, 0.0, -1.0, 4.0, 1.8, 1.5, 0.0]])
    folder = write_predictions(tmp_path / "val-pred", [predictions_table(["s0"], ["Car"], box, np.array([0.9]), model_id="teacher:0123456789abcdef")])
    assert scored_model(folder) == "teacher"
    empty = write_predictions(tmp_path / "none", [predictions_table([], [], np.zeros((0, 7)), np.zeros(0), model_id="student:0")])
    assert scored_model(empty) is None
    text = format_rounds({"rounds": [{"round": 0, "scored_model": "student"}, {"round": 1, "scored_model": "teacher"}, {"round": 2}]})
    assert "val AP scored by: 0 student  1 teacher" in text.splitlines()
