"""``curate``: a run's own scenes with every annotated box, the round's bank and a harvest, as a dataset
that export, review, view and eval take unchanged; its refusals; and the one box-set matcher."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from click.testing import CliRunner

from ss3dctl.cli import main
from ss3dctl.engine.shards import read_table, table_dir
from ss3dctl.run.bank_quality import IOU_THRESH, accuracy_by_source, box_accuracy
from ss3dctl.run.layout import RunLayout, init_run
from ss3dctl.steps.curate import CurateConfig, curate, harvest
from ss3dctl.steps.mine import MineConfig, init_density, mine
from ss3dctl.steps.sparsify import SparsifyConfig, sparsify
from ss3dctl.tables.bank import read_bank_table
from ss3dctl.tables.boxes import boxes_from_arrow
from ss3dctl.tables.common import BOX_COLUMNS, CLASSES, CURATED_SOURCES
from ss3dctl.tables.dataset import read_boxes
from helpers import foreign_sparse
from test_loop_steps import truth_predictions


def invoke(*args):
    return CliRunner().invoke(main, ["--quiet", *map(str, args)])


def write_json(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj))


@pytest.fixture
def mined_run(tmp_path, toy_data_dir) -> Path:
    """RUN/{run.json, sparse, round-01/eval.json, round-02/{mined, eval.json}}: round 2 mined the truth
    with every third object left out (a teacher that misses some)."""
    run = tmp_path / "run"
    sparse = run / "sparse"
    sparsify(toy_data_dir, sparse, SparsifyConfig(seed=0))
    init_run(run, sparse, toy_data_dir, 2, "micro")  # run.json with the datasets' digests, as the loop writes it
    layout = RunLayout(run)
    augment = {"flip_x": True, "flip_y": False, "scale": 1.1, "rotation": 0.3}
    plain = truth_predictions(sparse, tmp_path, "plain", round_=2, augment=augment, score=0.95, drop_every=3)
    pred1 = truth_predictions(sparse, tmp_path, "pred1", round_=1, score=0.95)
    init_density(sparse, pred1, layout.d0, round_=1)
    mine(sparse, sparse, plain, plain, layout.d0, layout.round(2).mined, MineConfig(round=2, total_rounds=10, use_dlf=False))
    for t in (1, 2):
        write_json(layout.round(t).eval_json, {})
    return run


def curated_boxes(out: Path):
    return boxes_from_arrow(read_table(out, "boxes"))


def test_curate_puts_the_annotations_and_the_bank_on_the_runs_own_scenes(tmp_path, mined_run):
    layout = RunLayout(mined_run)
    sparse = layout.default_sparse
    summary = curate(mined_run, layout.curated)
    assert summary["round"] == 2 and summary["finalized"]  # the last finished round by default
    # the scenes are the split's own, referenced (no point cloud copied)
    assert table_dir(layout.curated, "scenes") == table_dir(sparse, "scenes")
    assert not list((layout.curated / "scenes").glob("*.parquet"))
    b = curated_boxes(layout.curated)
    annotated, mined = (b.take(np.flatnonzero(b.source == s)) for s in ("annotated", "mined"))
    ann = read_boxes(sparse, "boxes")
    assert sorted(zip(annotated.scene_id, annotated.label)) == sorted(zip(ann.scene_id, ann.label))
    np.testing.assert_allclose(annotated.boxes[np.lexsort(annotated.boxes.T)], ann.boxes[np.lexsort(ann.boxes.T)], atol=1e-6)
    assert (annotated.round_added == 0).all() and (annotated.score == 1).all()
    bank = read_bank_table(layout.round(2).mined)
    pseudo = bank.filter(pa.array(np.asarray(bank.column("source").to_pylist(), dtype=object) == "pseudo"))
    assert pseudo.num_rows > 0 and len(mined) == pseudo.num_rows
    row = {iid: i for i, iid in enumerate(pseudo.column("instance_id").to_pylist())}
    take = np.array([row[i] for i in mined.instance_id])
    np.testing.assert_allclose(mined.boxes, np.stack([pseudo.column(c).to_numpy() for c in BOX_COLUMNS], axis=1)[take], atol=1e-6)  # the scene's frame
    np.testing.assert_allclose(mined.score, pseudo.column("score").to_numpy()[take])
    np.testing.assert_allclose(mined.consistency, pseudo.column("consistency").to_numpy()[take])
    assert (mined.round_added == 2).all()
    for sid in set(b.scene_id):  # every scene's boxes numbered 0..n-1, annotations first
        rows = np.flatnonzero(b.scene_id == sid)
        assert sorted(b.box_index[rows]) == list(range(len(rows)))
        order = rows[np.argsort(b.box_index[rows])]
        assert list(b.source[order]) == sorted(b.source[order], key=("annotated", "mined").index)
    assert summary["boxes"]["mined"] == {c: int((mined.label == c).sum()) for c in CLASSES}
    # the truth's precision / recall: the one matcher's, and report shows the same for round 2
    gt = read_boxes(sparse, "gt_boxes")
    table = read_table(layout.curated, "boxes")
    assert summary["truth"] == json.loads(json.dumps(accuracy_by_source(table, gt, CURATED_SOURCES)))
    assert summary["truth"]["by_source"]["mined"]["all"]["precision"] == 1.0  # the truth was mined
    assert 0 < summary["truth"]["all"]["all"]["recall"] < 1  # a third of the objects were never predicted
    from ss3dctl.run.report import build_report, format_rounds

    report = build_report(mined_run)
    r1, r2 = report["rounds"][1:3]
    assert r2["curated"]["dataset"] == str(layout.curated)
    assert {k: r2["curated"][k] for k in ("all", "by_source")} == {k: summary["truth"][k] for k in ("all", "by_source")}
    assert r1["curated"]["dataset"] is None and r1["curated"]["all"] == r1["bank"]  # annotations + round 1's bank = the bank
    # without a harvest the curated dataset is the bank: report's bank figures are its figures
    assert {c: r2["curated"]["all"][c] for c in CLASSES} == {c: r2["bank"][c] for c in CLASSES}
    assert "curated dataset: precision / recall" in format_rounds(report)
    # a rerun reuses every shard
    again = curate(mined_run, layout.curated)
    assert again["shards_written"] == 0 and again["shards_reused"] == summary["shards"]


def test_the_curated_dataset_works_with_export_review_view_and_eval(tmp_path, mined_run):
    from ss3dctl.detector.fit import TrainConfig

    layout = RunLayout(mined_run)
    r = invoke("curate", mined_run, "--out", layout.curated)
    assert r.exit_code == 0, r.output
    assert "mined" in r.output and "against the hidden truth" in r.output
    boxes = curated_boxes(layout.curated)
    # export kitti: one label file per scene, a line per box in the camera's view
    r = invoke("export", "kitti", layout.curated, "--out", tmp_path / "kitti", "--fov", "all", "--val-fraction", "0")
    assert r.exit_code == 0, r.output
    labels = sorted((tmp_path / "kitti" / "training" / "label_2").glob("*.txt"))
    assert len(labels) == read_table(layout.curated, "scenes", columns=["scene_id"]).num_rows
    assert sum(len(p.read_text().splitlines()) for p in labels) == len(boxes)
    # view: a picture of a scene with the curated boxes
    r = invoke("view", layout.curated, "--out", tmp_path / "scene.png")
    assert r.exit_code == 0 and (tmp_path / "scene.png").read_bytes()[:4] == b"\x89PNG"
    # eval --gt: the curated boxes as ground truth; predictions equal to them find every box (with n <= 40
    # valid boxes the devkit's R40 of perfect detections is (n - 1) / 40: ss3dctl.eval.ap)
    from helpers import predictions_table, write_predictions

    preds = write_predictions(tmp_path / "as-pred", [predictions_table(boxes.scene_id, boxes.label, boxes.boxes, np.full(len(boxes), 0.9, np.float32))])
    r = invoke("eval", "--gt", layout.curated, "--pred", preds, "--json", tmp_path / "eval.json")
    assert r.exit_code == 0, r.output
    scores = json.loads((tmp_path / "eval.json").read_text())
    valid = {c: int(((boxes.label == c) & np.isin(boxes.difficulty, [0, 1])).sum()) for c in CLASSES}
    assert sum(valid.values()) > 0
    for c, n in valid.items():
        assert scores[c]["3d"]["R40"]["moderate"] == (pytest.approx(100.0 * (min(n, 41) - 1) / 40) if n else None)
    # review: the curated labels reviewed by a detector
    model = tmp_path / "teacher.pt"
    TrainConfig(size="micro").build_detector().save(model)
    r = invoke("review", layout.curated, "--model", model, "--out", tmp_path / "review", "--device", "cpu", "--top", "2")
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "review" / "summary.json").read_text())["labels_reviewed"] > 0


def test_harvest_adds_the_teachers_predictions_that_overlap_no_kept_box(tmp_path, mined_run):
    from ss3dctl.detector.fit import TrainConfig
    from ss3dctl.detector.infer import PredictConfig
    from ss3dctl.geometry.inside import count_points_in_boxes
    from ss3dctl.geometry.iou import bev_iou
    from ss3dctl.steps.predict import predict
    from ss3dctl.tables.dataset import iter_scenes
    from ss3dctl.tables.predictions import load_predictions

    layout = RunLayout(mined_run)
    teacher = layout.round(2).teacher
    teacher.parent.mkdir(parents=True)
    TrainConfig(size="micro", seed=3).build_detector().save(teacher)  # an untrained teacher: boxes everywhere
    summary = curate(mined_run, layout.curated, CurateConfig(harvest_score=0.0), device="cpu")
    b = curated_boxes(layout.curated)
    harvested = b.take(np.flatnonzero(b.source == "harvested"))
    assert len(harvested) == summary["harvest"]["harvested"] > 0
    assert summary["harvest"]["overlaps_kept"] > 0 and summary["boxes"]["harvested"] == {c: int((harvested.label == c).sum()) for c in CLASSES}
    points = {s.scene_id: s.points for s in iter_scenes(layout.default_sparse)}
    for sid in set(b.scene_id):
        rows = np.flatnonzero(b.scene_id == sid)
        h = rows[b.source[rows] == "harvested"]
        for i in h:  # overlaps no other box of the scene: annotated, mined or harvested
            others = rows[rows != i]
            assert bev_iou(b.boxes[i : i + 1], b.boxes[others]).max(initial=0.0) <= 0.0
        np.testing.assert_array_equal(b.num_points[h], count_points_in_boxes(points[sid][:, :3], b.boxes[h]))
    assert (harvested.round_added == 2).all()
    # the harvest chose from the teacher's own predict pass, kept as DIR/predictions
    mine_preds = load_predictions(layout.curated, round_=2)
    assert sum(len(p) for p in mine_preds.values()) == summary["harvest"]["predictions"]
    predict(layout.default_sparse, teacher, tmp_path / "pred", PredictConfig(score_thresh=0.0, round=2), device="cpu")
    theirs = load_predictions(tmp_path / "pred", round_=2)
    for sid, p in theirs.items():
        np.testing.assert_allclose(mine_preds[sid].boxes, p.boxes)
    # each harvested box is one of them
    for sid in set(harvested.scene_id):
        hb = harvested.boxes[harvested.scene_id == sid]
        assert (np.abs(hb[:, None, :] - theirs[sid].boxes[None].astype(np.float64)).max(axis=2).min(axis=1) < 1e-5).all()


def test_harvest_takes_the_highest_scores_first_and_nothing_that_overlaps():
    kept = np.array([[10.0, 0, 0, 4, 2, 1.5, 0]])
    preds = np.array([[10.5, 0, 0, 4, 2, 1.5, 0],  # on the kept box
                      [20.0, 0, 0, 4, 2, 1.5, 0],  # alone, lower score than the next
                      [20.5, 0.5, 0, 4, 2, 1.5, 0],  # overlaps the one before, higher score: wins
                      [30.0, 5, 0, 0.8, 0.6, 1.7, 0]])
    assert harvest(kept, preds, np.array([0.9, 0.5, 0.6, 0.3]), 0.0).tolist() == [2, 3]
    assert harvest(kept, preds, np.array([0.9, 0.5, 0.6, 0.3]), 0.99).tolist() == [0, 2, 1, 3]  # nothing overlaps that much


def _state(folder: Path) -> dict:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_curate_refuses_an_unfinished_round_and_writes_nothing(tmp_path, mined_run):
    layout = RunLayout(mined_run)
    out = tmp_path / "curated"
    assert invoke("curate", mined_run, "--out", out).exit_code == 0
    before = _state(out)
    layout.round(2).eval_json.unlink()  # round 2 stopped before its eval
    r = invoke("curate", mined_run, "--out", out, "--round", 2)
    assert r.exit_code == 2 and r.output.strip().splitlines() == [
        f"error: {layout.round(2).folder}: round 2 has not finished (no eval.json); finish it (make round-2) or choose an earlier --round"]
    assert _state(out) == before
    fresh = tmp_path / "fresh"
    r = invoke("curate", mined_run, "--out", fresh, "--round", 3)
    assert r.exit_code == 2 and str(layout.round(3).folder) in r.output and not fresh.exists()
    write_json(layout.round(2).eval_json, {})
    r = invoke("curate", mined_run, "--out", fresh, "--harvest-score", 0.5)  # a harvest needs the round's teacher too
    assert r.exit_code == 2 and r.output.strip() == (f"error: {layout.round(2).folder}: round 2 has not finished (no model/teacher.pt); "
                                                     "finish it (make round-2) or choose an earlier --round")
    assert not fresh.exists()
    write_json(layout.round(2).model / "external.json", {})  # an external detector's model folder: no teacher.pt to harvest with
    r = invoke("curate", mined_run, "--out", fresh, "--harvest-score", 0.5)
    assert r.exit_code == 2 and len(r.output.strip().splitlines()) == 1 and "DETECTOR=external" in r.output and not fresh.exists()
    for t in (1, 2):
        layout.round(t).eval_json.unlink()
    r = invoke("curate", mined_run, "--out", fresh)
    assert r.exit_code == 2 and r.output.strip() == f"error: {layout.root}: no round has finished yet (round 1 on); run `make rounds` first"
    assert not fresh.exists()


def test_curate_refuses_a_bank_of_another_split_and_writes_nothing(tmp_path, mined_run, toy_data_dir):
    layout = RunLayout(mined_run)
    out = tmp_path / "curated"
    assert invoke("curate", mined_run, "--out", out).exit_code == 0
    before = _state(out)
    # run.json now names another sparse split of the same data: the round's bank grew from the first one
    other = tmp_path / "other-sparse"
    sparsify(toy_data_dir, other, SparsifyConfig(seed=5))
    init_run(mined_run, other, toy_data_dir, 2, None, force=True)
    r = invoke("curate", mined_run, "--out", out)
    assert r.exit_code == 2 and len(r.output.strip().splitlines()) == 1
    assert r.output.startswith(f"error: {layout.round(2).mined}: its bank does not belong to the run's sparse split {other}")
    assert _state(out) == before
    # a split of other scenes: the bank names scenes the split does not hold
    init_run(mined_run, foreign_sparse(tmp_path / "elsewhere"), None, None, None, force=True)
    r = invoke("curate", mined_run, "--out", tmp_path / "fresh")
    assert r.exit_code == 2 and r.output.strip() == (f"error: {layout.round(2).mined}: its bank does not belong to the run's sparse split "
                                                     f"{tmp_path / 'elsewhere' / 'sparse'} (it holds scene 'toy-0000', which the split does not)")
    assert not (tmp_path / "fresh").exists() and _state(out) == before


def _brute_force(table: pa.Table, gt) -> dict:
    """Precision / recall per class the slow way: every box against every truth box of its class and scene."""
    from ss3dctl.geometry.iou import iou3d

    rows = table.to_pylist()
    out = {}
    for c in CLASSES:
        mine = [r for r in rows if r["label"] == c]
        truth = [j for j in range(len(gt)) if gt.label[j] == c and gt.num_points[j] > 0]
        correct, found = 0, set()
        for r in mine:
            box = np.array([[r[k] for k in BOX_COLUMNS]], np.float64)
            hit = [j for j in truth if gt.scene_id[j] == r["scene_id"] and iou3d(box, gt.boxes[j : j + 1].astype(np.float64))[0, 0] >= IOU_THRESH[c]]
            correct += bool(hit)
            found.update(hit)
        out[c] = (correct / len(mine) if mine else None, len(found) / len(truth) if truth else None)
    return out


def test_one_matcher_gives_the_report_bench_and_curate_numbers(tmp_path, mined_run):
    """report's bank figures, the benches' (box_accuracy) and curate's summary are one matcher's:
    the same precision / recall as box-by-box matching, on a bank with wrong boxes in it."""
    from ss3dctl.run.report import build_report

    layout = RunLayout(mined_run)
    gt = read_boxes(layout.default_sparse, "gt_boxes")
    bank = read_bank_table(layout.round(2).mined)
    rng = np.random.default_rng(1)
    moved = bank.to_pydict()  # shift some instances off their objects, relabel others
    for i in range(0, bank.num_rows, 3):
        moved["x"][i] += float(rng.uniform(0.3, 3.0))
    for i in range(1, bank.num_rows, 4):
        moved["label"][i] = CLASSES[(CLASSES.index(moved["label"][i]) + 1) % 3]
    noisy = pa.table(moved)
    for table in (bank, noisy):
        acc = box_accuracy(table, gt)
        want = _brute_force(table, gt)
        for c in CLASSES:
            assert (acc[c]["precision"], acc[c]["recall"]) == pytest.approx(want[c], abs=1e-12)
    assert box_accuracy(noisy, gt)["all"]["precision"] < 1.0
    report = build_report(mined_run)
    for c in CLASSES:
        assert (report["rounds"][2]["bank"][c]["precision"], report["rounds"][2]["bank"][c]["recall"]) == pytest.approx(_brute_force(bank, gt)[c])


def test_make_curate_writes_run_curated_and_ends_make_rounds(tmp_path):
    from test_layout import loop_commands, option

    layout = RunLayout(tmp_path / "run")
    if shutil.which("make") is None:
        pytest.skip("needs make")
    (curate_cmd,) = loop_commands(layout.root, ["curate"], HARVEST_SCORE=0.4)
    assert curate_cmd[:2] == ["curate", str(layout.root)] and option(curate_cmd, "--out") == str(layout.curated)
    assert option(curate_cmd, "--harvest-score") == "0.4" and "--round" not in curate_cmd
    (plain,) = loop_commands(layout.root, ["curate"], CURATE_ROUND=3)
    assert option(plain, "--round") == "3" and "--harvest-score" not in plain
