"""refine-temporal beyond the paper: the track's motion (--motion linear) and the median size (--size-from median)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from ss3dctl.tables.dataset import iter_scenes, read_boxes
from ss3dctl.geometry.boxes import points_to_box_frame, wrap_angle
from ss3dctl.geometry.inside import points_in_boxes
from ss3dctl.geometry.iou import iou3d_pairs
from ss3dctl.engine.progress import set_quiet
from ss3dctl.engine.shards import read_table
from ss3dctl.steps.refine_temporal import TO_MEDIAN, TO_TRACK, RefineConfig, refine_temporal
from ss3dctl.tables.bank import bank_to_table
from ss3dctl.tables.common import SOURCE_PSEUDO, boxes_from_table, conform
from ss3dctl.tracking import boxes_from_world, boxes_to_world, fit_motion, track_heading
from test_refine_temporal import _write


@pytest.fixture(autouse=True)
def _quiet():
    set_quiet(True)
    yield
    set_quiet(False)


def test_boxes_from_world_inverts_boxes_to_world():
    rng = np.random.default_rng(0)
    pose = np.eye(4)
    a = 2.1
    pose[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    pose[:3, 3] = [-40.0, 12.0, 1.7]
    boxes = np.column_stack([rng.uniform(-30, 30, (20, 3)), rng.uniform(0.5, 5, (20, 3)), rng.uniform(-np.pi, np.pi, 20)])
    back = boxes_from_world(boxes_to_world(boxes, pose), pose)
    np.testing.assert_allclose(back[:, :6], boxes[:, :6], atol=1e-9)
    np.testing.assert_allclose(wrap_angle(back[:, 6] - boxes[:, 6]), 0.0, atol=1e-9)


def test_fit_motion_and_track_heading():
    rng = np.random.default_rng(1)
    t = np.arange(10.0)
    truth = np.column_stack([3.0 + 0.8 * t, -2.0 + 0.1 * t])
    noisy = truth + rng.normal(0, 0.2, truth.shape)
    fitted = fit_motion(t, noisy, np.ones(10))
    assert np.abs(fitted - truth).mean() < 0.5 * np.abs(noisy - truth).mean()
    # through an annotation: the line passes exactly through it
    through = fit_motion(t, noisy, np.ones(10), fixed=(4.0, truth[4]))
    np.testing.assert_allclose(through[4], truth[4])
    assert np.abs(through - truth).mean() < np.abs(noisy - truth).mean()
    # a static object: the weighted mean
    static = np.array([[1.0, 1.0], [1.2, 1.0], [3.0, 1.0]])
    np.testing.assert_allclose(fit_motion(np.zeros(3), static, np.array([1.0, 1.0, 2.0])), [[2.05, 1.0]] * 3)
    # headings modulo pi: a flipped box keeps its direction, the others agree on the mean
    h = track_heading(np.array([0.1, -0.1, np.pi - 0.05, 0.05]), np.ones(4))
    np.testing.assert_allclose(wrap_angle(h - np.array([0.0, 0.0, np.pi, 0.0]) + 0.0), 0.0, atol=0.05)
    assert abs(float(wrap_angle(h[2] - np.pi))) < 0.05


def _noisy_bank(sparse: Path, data: Path, out: Path, seed: int = 0) -> tuple[Path, dict]:
    """The sparse bank plus 'mined' instances: truth boxes of the other objects with detector-like
    noise on size (8%), BEV centre (0.15 m) and heading (0.04 rad), their points, a score loosely tied to IoU."""
    gt = read_boxes(sparse, "gt_boxes")
    sparse_bank = read_table(sparse, "bank")
    annotated = set(sparse_bank.column("instance_id").to_pylist())
    clouds = {s.scene_id: s.points for s in iter_scenes(data)}
    rng = np.random.default_rng(seed)
    rows = [i for i in range(len(gt)) if gt.num_points[i] >= 20 and f"{gt.scene_id[i]}/{gt.box_index[i]}/r0" not in annotated]
    boxes, points = [], []
    for i in rows:
        box = gt.boxes[i].astype(np.float64).copy()
        size = box[3:6] * (1 + rng.normal(0, 0.08, 3))
        box[2] += (size[2] - box[5]) / 2
        box[3:6] = size
        box[:2] += rng.normal(0, 0.15, 2)
        box[6] = float(wrap_angle(box[6] + rng.normal(0, 0.04)))
        cloud = clouds[gt.scene_id[i]]
        points.append(points_to_box_frame(cloud[points_in_boxes(cloud[:, :3], box[None]) == 0], box).astype(np.float32))
        boxes.append(box)
    boxes = np.asarray(boxes)
    truth = gt.boxes[rows].astype(np.float64)
    score = np.clip(0.5 + 0.3 * (iou3d_pairs(boxes, truth) - 0.6) + rng.normal(0, 0.1, len(rows)), 0.05, 0.95)
    ids = [f"{gt.scene_id[i]}/p{k}/r2" for k, i in enumerate(rows)]
    mined = bank_to_table(ids, gt.scene_id[rows], gt.label[rows], boxes, SOURCE_PSEUDO, round_added=2, score=score,
                          num_points=[len(p) for p in points], difficulty=-1, points=points, cls_loss=0.1, consistency=0.9)
    bank = pa.concat_tables([conform(sparse_bank, "bank"), conform(mined, "bank")])
    return _write(out, "mine", {"bank": bank}, round_=2), dict(zip(ids, truth))


@pytest.fixture(scope="module")
def noisy(tmp_path_factory):
    from ss3dctl.datasets.synth import SynthConfig, synthesize
    from ss3dctl.steps.sparsify import SparsifyConfig, sparsify

    set_quiet(True)
    root = tmp_path_factory.mktemp("motion")
    synthesize(root / "data", SynthConfig(scenes=10, seed=3, frames_per_sequence=5, azimuth_fov_deg=180))
    sparsify(root / "data", root / "sparse", SparsifyConfig(per_scene=1, seed=0))
    bank, truth = _noisy_bank(root / "sparse", root / "data", root / "mined")
    for name, config in {"paper": RefineConfig(round=2, motion="none"), "linear": RefineConfig(round=2, motion="linear"),
                         "median": RefineConfig(round=2, motion="none", size_from="median")}.items():
        refine_temporal(root / "sparse", bank, root / name, config)
    return root, truth


def _ious(folder: Path, truth: dict) -> np.ndarray:
    table = read_table(folder, "bank")
    row = {iid: i for i, iid in enumerate(table.column("instance_id").to_pylist())}
    ids = sorted(truth)
    return iou3d_pairs(boxes_from_table(table)[[row[i] for i in ids]], np.array([truth[i] for i in ids]))


def test_linear_motion_brings_centres_back_towards_the_truth(noisy):
    root, truth = noisy
    before, paper, linear = (_ious(root / f, truth).mean() for f in ("mined", "paper", "linear"))
    assert paper > before + 0.02  # the paper's size alignment alone helps
    assert linear > paper + 0.03  # and the track's motion helps more where the centres are noisy
    refinement = read_table(root / "linear", "refinement")
    reasons = refinement.column("reason").to_pylist()
    assert TO_TRACK in reasons or "aligned_to_annotation" in reasons
    moved = np.asarray(refinement.column("moved").to_pylist())
    assert moved.sum() > len(truth) // 2


def test_linear_motion_keeps_annotations_and_collects_points_again(noisy):
    root, _ = noisy
    before, after = read_table(root / "mined", "bank"), read_table(root / "linear", "bank")
    source = before.column("source").to_pylist()
    annotated = [i for i, s in enumerate(source) if s == "sparse_annotation"]
    rows = {iid: i for i, iid in enumerate(after.column("instance_id").to_pylist())}
    for i in annotated:
        j = rows[before.column("instance_id")[i].as_py()]
        assert before.slice(i, 1).to_pylist() == after.slice(j, 1).to_pylist()
    clouds = {s.scene_id: s.points for s in iter_scenes(root / "data")}
    boxes = boxes_from_table(after)
    fit = after.column("num_points").to_numpy()
    for i in range(0, after.num_rows, 7):
        cloud = clouds[after.column("scene_id")[i].as_py()]
        assert fit[i] == int((points_in_boxes(cloud[:, :3], boxes[i][None]) == 0).sum())


def test_median_size_is_the_tracks_weighted_median(noisy):
    root, _ = noisy
    before, after = read_table(root / "mined", "bank"), read_table(root / "median", "bank")
    refinement = read_table(root / "median", "refinement")
    assert TO_MEDIAN in refinement.column("reason").to_pylist()
    old, new = boxes_from_table(before), boxes_from_table(after)
    score = before.column("score").to_numpy()
    tracks: dict[str, list[int]] = {}
    for i, (t, r) in enumerate(zip(refinement.column("track_id").to_pylist(), refinement.column("reason").to_pylist())):
        tracks.setdefault(t, []).append(i)
    checked = 0
    for members in tracks.values():
        reasons = {refinement.column("reason")[i].as_py() for i in members}
        if TO_MEDIAN not in reasons:
            continue
        for d in range(3):
            order = np.argsort(old[members, 3 + d])
            cum = np.cumsum(score[members][order])
            median = old[members, 3 + d][order][np.searchsorted(cum, 0.5 * cum[-1])]
            np.testing.assert_allclose(new[members, 3 + d], median, rtol=1e-6)
        checked += 1
    assert checked >= 3


def test_cli_motion_and_size_from(noisy, tmp_path):
    from click.testing import CliRunner

    from ss3dctl.cli import main

    root, _ = noisy
    out = tmp_path / "refined"
    result = CliRunner().invoke(main, ["-q", "refine-temporal", str(root / "sparse"), "--bank", str(root / "mined"), "--out", str(out),
                                       "--round", "2", "--motion", "linear", "--size-from", "median"])
    assert result.exit_code == 0, result.output
    import json

    summary = json.loads((out / "summary.json").read_text())
    assert summary["by_reason"][TO_MEDIAN] > 0 and summary["moved"] > 0
    bad = CliRunner().invoke(main, ["-q", "refine-temporal", str(root / "sparse"), "--bank", str(root / "mined"), "--out",
                                    str(tmp_path / "bad"), "--round", "2", "--motion", "spline"])
    assert bad.exit_code == 2 and not (tmp_path / "bad").exists()
