"""The loop's commands through the CLI (CliRunner) on a toy dataset with a perfect 'detector'."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from helpers import predictions_table, write_predictions
from ss3dctl.cli import main
from ss3dctl.tables.dataset import read_boxes
from ss3dctl.geometry.augment import scene_augment

REPO = Path(__file__).resolve().parents[1]


def invoke(*args):
    result = CliRunner().invoke(main, ["--quiet", *map(str, args)])
    return result


def perfect_predictions(sparse, out, round_, augment_seed=None):
    gt = read_boxes(sparse, "gt_boxes")
    gt = gt.take(np.nonzero(np.isin(gt.label, ["Car", "Pedestrian", "Cyclist"]))[0])
    scores = np.full(len(gt), 0.9, np.float32)
    tables = [predictions_table(gt.scene_id, gt.label, gt.boxes, scores, round_=round_)]
    if augment_seed is not None:
        boxes = np.concatenate([scene_augment(augment_seed, s).apply_boxes(b[None]) for s, b in zip(gt.scene_id, gt.boxes)])
        augs = [scene_augment(augment_seed, s).to_dict() for s in gt.scene_id]
        for sid in sorted(set(gt.scene_id)):
            rows = np.nonzero(gt.scene_id == sid)[0]
            tables.append(predictions_table(gt.scene_id[rows], gt.label[rows], boxes[rows], scores[rows], frame="augmented",
                                            augment=augs[rows[0]], round_=round_, pass_id="aug"))
    return write_predictions(out, tables, round_=round_)


def test_loop_commands(tmp_path, toy_data_dir):
    sparse = tmp_path / "sparse"
    assert invoke("sparsify", toy_data_dir, "--out", sparse).exit_code == 0
    p1 = perfect_predictions(sparse, tmp_path / "p1", 1)
    r = invoke("init-density", p1, "--dataset", sparse, "--out", tmp_path / "d0.json", "--round", 1)
    assert r.exit_code == 0, r.output
    r = invoke("break-background", sparse, "--pred", p1, "--bank", sparse, "--out", tmp_path / "broken1", "--round", 1)
    assert r.exit_code == 0, r.output
    assert "broke 6 scenes" in r.output
    r = invoke("compose", tmp_path / "broken1", "--bank", sparse, "--out", tmp_path / "composed1", "--round", 1, "--variants", 2)
    assert r.exit_code == 0, r.output
    assert "composed 12 scenes from 6" in r.output
    p2 = perfect_predictions(sparse, tmp_path / "p2", 2, augment_seed=3)
    r = invoke("mine", sparse, "--bank", sparse, "--plain", p2, "--aug", p2, "--d0", tmp_path / "d0.json",
               "--out", tmp_path / "mined2", "--round", 2, "--rounds", 4)
    assert r.exit_code == 0, r.output
    summary = json.loads((tmp_path / "mined2" / "summary.json").read_text())
    assert summary["bank_after"] > summary["bank_before"]
    # out of order: mining round 3 from a bank that already holds round 3 / a round-1 mine
    r = invoke("mine", sparse, "--bank", sparse, "--plain", p2, "--aug", p2, "--d0", tmp_path / "d0.json",
               "--out", tmp_path / "m1", "--round", 1, "--rounds", 4)
    assert r.exit_code == 2 and "Invalid value" in r.output
    r = invoke("break-background", sparse, "--pred", p2, "--bank", tmp_path / "mined2", "--out", tmp_path / "broken2", "--round", 1)
    assert r.exit_code == 2 and "expected round 1" in r.output and len(r.output.strip().splitlines()) == 1
    assert not (tmp_path / "broken2").exists()
    r = invoke("export", "kitti", tmp_path / "composed1", "--out", tmp_path / "kitti")
    assert r.exit_code == 0, r.output
    assert (tmp_path / "kitti" / "training" / "label_2" / "000000.txt").exists()


def test_round_out_of_order_is_refused(tmp_path):
    if shutil.which("make") is None:
        pytest.skip("needs make")
    proc = subprocess.run(["make", "--no-print-directory", "-C", str(REPO), "round-3", f"RUN={tmp_path / 'run'}"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0
    assert "round-3 needs the model of round 2" in proc.stderr
    assert not (tmp_path / "run" / "round-03").exists()


def test_eval_command_both_formats(tmp_path, toy_data_dir):
    sparse = tmp_path / "sparse"
    assert invoke("sparsify", toy_data_dir, "--out", sparse).exit_code == 0
    pred = perfect_predictions(sparse, tmp_path / "pred", 0)
    r = invoke("eval", "--gt", sparse, "--pred", pred, "--json", tmp_path / "ap.json")
    assert r.exit_code == 0, r.output
    ap = json.loads((tmp_path / "ap.json").read_text())
    assert set(ap) == {"Car", "Pedestrian", "Cyclist"}
    # perfect boxes: every level that has ground truth is as good as the protocol allows
    cars = ap["Car"]["3d"]["R40"]
    assert all(v is None or v > 0 for v in cars.values())
    # KITTI format: export the truth as labels and as results, evaluate them
    from helpers import toy_kitti_dirs

    labels, results = toy_kitti_dirs(tmp_path, toy_data_dir)
    r = invoke("eval", "--format", "kitti", "--gt", labels, "--pred", results, "--json", tmp_path / "k.json")
    assert r.exit_code == 0, r.output
    assert "Car" in r.output and "R40" in r.output
    r = invoke("eval", "--format", "kitti", "--gt", tmp_path / "nope", "--pred", results)
    assert r.exit_code == 2 and "no such folder" in r.output
