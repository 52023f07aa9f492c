"""refine-temporal: world frame, tracking, size alignment on synthetic sequences, annotations untouched, bad input."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from ss3dctl.run.bank_quality import box_accuracy
from ss3dctl.tables.dataset import iter_scenes, read_boxes, write_dataset
from ss3dctl.errors import InputError, StepOrderError
from ss3dctl.geometry.boxes import points_to_box_frame
from ss3dctl.geometry.inside import points_in_boxes
from ss3dctl.geometry.iou import iou3d_pairs
from ss3dctl.engine.progress import set_quiet
from ss3dctl.tables.bank import bank_to_table
from ss3dctl.tables.common import SOURCE_PSEUDO, conform
from ss3dctl.engine.shards import read_table
from ss3dctl.engine.tables_step import write_tables
from ss3dctl.tables.common import boxes_from_table
from ss3dctl.steps.refine_temporal import TO_ANNOTATION, RefineConfig, refine_temporal
from ss3dctl.tracking import TrackerConfig, boxes_to_world, fit_box, link_tracks


@pytest.fixture(autouse=True)
def _quiet():
    set_quiet(True)
    yield
    set_quiet(False)


# ---------------------------------------------------------------- geometry and tracking


def test_boxes_to_world():
    pose = np.eye(4)
    pose[:2, :2] = [[0.0, -1.0], [1.0, 0.0]]  # yaw +90 deg
    pose[:3, 3] = [10.0, 20.0, 1.0]
    world = boxes_to_world(np.array([[1.0, 0.0, 0.5, 4.0, 2.0, 1.5, 0.25]]), pose)
    np.testing.assert_allclose(world, [[10.0, 21.0, 1.5, 4.0, 2.0, 1.5, 0.25 + np.pi / 2]])


def _car(x, y=0.0, heading=0.0):
    return [x, y, 0.0, 4.0, 1.8, 1.5, heading]


def test_link_tracks_predicts_across_a_missed_frame():
    # a car at 2.5 m/frame (IoU 0.23 between frames), missed in frame 2: 5 m on in frame 3, no overlap
    # with where it was last seen, so only the constant-velocity prediction links it
    frames = np.array([0, 1, 3, 0, 1, 3])
    boxes = np.array([_car(0.0), _car(2.5), _car(7.5), _car(0.0, 10.0), _car(0.0, 10.0), _car(0.0, 10.0)])
    labels = np.array(["Car"] * 6, dtype=object)
    track = link_tracks(frames, np.arange(4.0), labels, boxes)
    assert track[0] == track[1] == track[2] and track[3] == track[4] == track[5] and track[0] != track[3]
    # a track missing for longer than max_age frames ends
    ended = link_tracks(frames, np.arange(4.0), labels, boxes, TrackerConfig(max_age=0))
    assert ended[0] == ended[1] and ended[2] != ended[1]


def test_link_tracks_keeps_classes_apart_and_pairs_one_to_one():
    frames = np.array([0, 0, 1, 1, 0, 1])
    boxes = np.array([_car(0.0), _car(0.0, 2.5), _car(0.3), _car(0.3, 2.5), [20, 0, 0, 0.6, 0.6, 1.7, 0], [20, 0, 0, 0.6, 0.6, 1.7, 0]])
    labels = np.array(["Car", "Car", "Car", "Car", "Pedestrian", "Cyclist"], dtype=object)
    track = link_tracks(frames, np.arange(2.0), labels, boxes)
    assert track[0] == track[2] and track[1] == track[3] and track[0] != track[1]
    assert track[4] != track[5]  # same place, other class
    assert len(set(track.tolist())) == 4


def test_fit_box_keeps_the_points_inside():
    rng = np.random.default_rng(0)
    box = np.array([15.0, 3.0, -0.9, 5.0, 2.2, 1.8, 0.4])
    local = rng.uniform(-1, 1, (200, 3)) * [1.9, 0.8, 0.6] + [0.3, 0.1, 0.2]  # the object's points, off-centre
    for anchor in ("centre", "near_face"):
        new, shift, fits = fit_box(box, local, np.array([4.2, 1.8, 1.5]), anchor)
        assert fits and np.allclose(new[3:6], [4.2, 1.8, 1.5]) and new[6] == box[6]
        inside = np.abs(local - shift) <= new[3:6] / 2
        assert inside.all()
        # the bottom would stay (shift -0.15), but the highest points bind the top
        assert np.isclose(shift[2], max(-0.15, local[:, 2].max() - 0.75 + 1e-3))
    # points spanning more than the new length cannot all fit: centred on them, reported
    _, shift, fits = fit_box(box, local, np.array([3.0, 1.8, 1.5]))
    assert not fits and abs(shift[0] - 0.5 * (local[:, 0].min() + local[:, 0].max())) < 1e-9


def test_fit_box_keeps_the_bottom_and_the_near_face():
    box = np.array([20.0, 0.0, -1.0, 5.0, 2.0, 2.0, 0.0])  # the sensor looks at its rear face (x = 17.5)
    new, _, _ = fit_box(box, np.zeros((0, 4)), np.array([4.0, 2.0, 1.6]), "near_face")
    assert np.isclose(new[0] - 2.0, 17.5) and np.isclose(new[2] - 0.8, -2.0)
    new, _, _ = fit_box(box, np.zeros((0, 4)), np.array([4.0, 2.0, 1.6]), "centre")
    assert np.isclose(new[0], 20.0) and np.isclose(new[2] - 0.8, -2.0)


# ---------------------------------------------------------------- synthetic sequences


def _write(folder: Path, step: str, tables: dict, round_: int = -1) -> Path:
    write_tables(folder, step, [tables], round_=round_)
    return folder


def _mined_bank(sparse: Path, data: Path, out: Path, seed: int = 0, near_face: bool = False) -> tuple[Path, dict]:
    """The sparse bank plus 'mined' instances: truth boxes of the other objects with sizes scaled by
    0.8-1.25 (centre kept, or the sensor-facing face kept), their points, a score that grows with
    the box's IoU to the truth (as a detector's does). Returns the bank folder and instance -> truth."""
    gt = read_boxes(sparse, "gt_boxes")
    sparse_bank = read_table(sparse, "bank")
    annotated = set(sparse_bank.column("instance_id").to_pylist())
    clouds = {s.scene_id: s.points for s in iter_scenes(data)}
    rng = np.random.default_rng(seed)
    rows = [i for i in range(len(gt)) if gt.label[i] in ("Car", "Pedestrian", "Cyclist") and gt.num_points[i] >= 20
            and f"{gt.scene_id[i]}/{gt.box_index[i]}/r0" not in annotated]
    boxes, points = [], []
    for i in rows:
        box = gt.boxes[i].astype(np.float64).copy()
        size = box[3:6] * rng.uniform(0.8, 1.25, 3)
        if near_face:
            box, _, _ = fit_box(box, np.zeros((0, 4)), size, "near_face")
        else:
            box[2] += (size[2] - box[5]) / 2  # bottom on the ground
            box[3:6] = size
        cloud = clouds[gt.scene_id[i]]
        inside = points_in_boxes(cloud[:, :3], box[None]) == 0
        boxes.append(box)
        points.append(points_to_box_frame(cloud[inside], box).astype(np.float32))
    boxes = np.asarray(boxes)
    truth = gt.boxes[rows].astype(np.float64)
    score = np.clip(0.3 + 0.7 * iou3d_pairs(boxes, truth) + rng.normal(0, 0.05, len(rows)), 0.0, 1.0)
    ids = [f"{gt.scene_id[i]}/p{k}/r2" for k, i in enumerate(rows)]
    mined = bank_to_table(ids, gt.scene_id[rows], gt.label[rows], boxes, SOURCE_PSEUDO, round_added=2, score=score,
                          num_points=[len(p) for p in points], difficulty=-1, points=points, cls_loss=0.1, consistency=0.9)
    bank = pa.concat_tables([conform(sparse_bank, "bank"), conform(mined, "bank")])
    truth_of = dict(zip(ids, truth))
    truth_of.update({f"{gt.scene_id[i]}/{gt.box_index[i]}/r0": gt.boxes[i] for i in range(len(gt))})
    track_of = {iid: gt.track_id[i] for iid, i in zip(ids, rows)}
    track_of.update({f"{gt.scene_id[i]}/{gt.box_index[i]}/r0": gt.track_id[i] for i in range(len(gt))})
    return _write(out, "mine", {"bank": bank}, round_=2), {"truth": truth_of, "track": track_of}


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    from ss3dctl.datasets.synth import SynthConfig, synthesize
    from ss3dctl.steps.sparsify import SparsifyConfig, sparsify

    set_quiet(True)
    root = tmp_path_factory.mktemp("refine")
    synthesize(root / "data", SynthConfig(scenes=10, seed=3, frames_per_sequence=5, azimuth_fov_deg=180))
    sparsify(root / "data", root / "sparse", SparsifyConfig(per_scene=1, seed=0))
    bank, known = _mined_bank(root / "sparse", root / "data", root / "mined")
    summary = refine_temporal(root / "sparse", bank, root / "refined", RefineConfig(round=2, motion="none"))
    return root, known, summary


def _by_id(table: pa.Table) -> dict[str, int]:
    return {iid: i for i, iid in enumerate(table.column("instance_id").to_pylist())}


def _iou(table: pa.Table, ids, truth: dict) -> np.ndarray:
    rows = _by_id(table)
    boxes = boxes_from_table(table)[[rows[i] for i in ids]]
    return iou3d_pairs(boxes, np.array([truth[i] for i in ids], np.float64))


def test_refinement_brings_sizes_back_towards_the_truth(synthetic):
    root, known, summary = synthetic
    before, after = read_table(root / "mined", "bank"), read_table(root / "refined", "bank")
    refinement = read_table(root / "refined", "refinement")
    reason = dict(zip(refinement.column("instance_id").to_pylist(), refinement.column("reason").to_pylist()))
    to_annotation = [i for i, r in reason.items() if r == TO_ANNOTATION]
    pseudo = [i for i, s in zip(before.column("instance_id").to_pylist(), before.column("source").to_pylist()) if s == SOURCE_PSEUDO]
    assert len(to_annotation) >= 10 and summary["resized"] >= len(to_annotation)
    # aligned to an annotation (the true size): much closer to the truth
    assert _iou(after, to_annotation, known["truth"]).mean() > _iou(before, to_annotation, known["truth"]).mean() + 0.1
    # every mined instance, aligned to an annotation or to its track's most confident instance
    assert _iou(after, pseudo, known["truth"]).mean() > _iou(before, pseudo, known["truth"]).mean() + 0.03
    gt = read_boxes(root / "sparse", "gt_boxes")
    acc_before, acc_after = box_accuracy(before, gt, source=SOURCE_PSEUDO)["all"], box_accuracy(after, gt, source=SOURCE_PSEUDO)["all"]
    assert acc_after["precision"] > acc_before["precision"] and acc_after["mean_iou_correct"] > acc_before["mean_iou_correct"]


def test_annotated_boxes_are_never_changed(synthetic):
    root, _, summary = synthetic
    before, after = read_table(root / "mined", "bank"), read_table(root / "refined", "bank")
    rows_after = _by_id(after)
    annotated = [i for i, s in enumerate(before.column("source").to_pylist()) if s == "sparse_annotation"]
    assert len(annotated) == 10 and summary["by_reason"]["annotation"] == 10
    for name in before.column_names:
        old = before.column(name).take(pa.array(annotated)).to_pylist()
        new = after.column(name).take(pa.array([rows_after[before.column("instance_id")[i].as_py()] for i in annotated])).to_pylist()
        assert old == new, name
    assert after.num_rows == before.num_rows and sorted(rows_after) == sorted(_by_id(before))


def test_tracks_follow_the_objects(synthetic):
    root, known, summary = synthetic
    refinement = read_table(root / "refined", "refinement")
    groups: dict[str, set] = {}
    for iid, track in zip(refinement.column("instance_id").to_pylist(), refinement.column("track_id").to_pylist()):
        groups.setdefault(track, set()).add(known["track"][iid])
    assert all(len(objects) == 1 for objects in groups.values())  # a track never joins two objects
    objects: dict[str, set] = {}
    for track, (obj,) in groups.items():
        objects.setdefault(obj, set()).add(track)
    assert sum(len(t) == 1 for t in objects.values()) >= 0.9 * len(objects)  # and nearly every object is one track
    assert summary["tracks"] == len(groups) and summary["longest_track"] == 5
    assert set(refinement.column("sequence_id").to_pylist()) == {"synth-3-seq0000", "synth-3-seq0001"}


def test_changed_instances_hold_their_scene_points(synthetic):
    root, _, summary = synthetic
    after = read_table(root / "refined", "bank")
    refinement = read_table(root / "refined", "refinement")
    assert refinement.column("instance_id").to_pylist() == after.column("instance_id").to_pylist()
    changed = np.asarray(refinement.column("resized").to_pylist()) | np.asarray(refinement.column("moved").to_pylist())
    assert changed.sum() == summary["resized"] + summary["moved"] - int((np.asarray(refinement.column("resized").to_pylist())
                                                                       & np.asarray(refinement.column("moved").to_pylist())).sum())
    clouds = {s.scene_id: s.points for s in iter_scenes(root / "data")}
    boxes = boxes_from_table(after)
    points = after.column("points").to_pylist()
    for i in np.nonzero(changed)[0][:40]:
        cloud = clouds[after.column("scene_id")[int(i)].as_py()]
        expected = points_to_box_frame(cloud[points_in_boxes(cloud[:, :3], boxes[i][None]) == 0], boxes[i]).astype(np.float32)
        np.testing.assert_allclose(np.asarray(points[i], np.float32).reshape(-1, 4), expected, atol=1e-5)
        assert after.column("num_points")[int(i)].as_py() == len(expected) == refinement.column("points_after")[int(i)].as_py()
    sizes_new = np.stack([refinement.column(c).to_numpy() for c in ("new_dx", "new_dy", "new_dz")], 1)
    np.testing.assert_array_equal(sizes_new, boxes[:, 3:6].astype(np.float32))
    assert sum(summary["by_reason"].values()) == after.num_rows == summary["instances"]


def test_near_face_anchor_on_near_face_errors(synthetic, tmp_path):
    root, _, _ = synthetic
    bank, known = _mined_bank(root / "sparse", root / "data", tmp_path / "mined", seed=1, near_face=True)
    refine_temporal(root / "sparse", bank, tmp_path / "refined", RefineConfig(round=2, anchor="near_face", motion="none"))
    before, after = read_table(bank, "bank"), read_table(tmp_path / "refined", "bank")
    refinement = read_table(tmp_path / "refined", "refinement")
    ids = [i for i, r in zip(refinement.column("instance_id").to_pylist(), refinement.column("reason").to_pylist()) if r == TO_ANNOTATION]
    assert _iou(after, ids, known["truth"]).mean() > _iou(before, ids, known["truth"]).mean() + 0.15


def test_cli_prints_the_summary(synthetic, tmp_path):
    from click.testing import CliRunner

    from ss3dctl.cli import main

    root, _, summary = synthetic
    out = tmp_path / "refined"
    result = CliRunner().invoke(main, ["-q", "refine-temporal", str(root / "sparse"), "--bank", str(root / "mined"), "--out", str(out),
                                       "--round", "2", "--motion", "none"])
    assert result.exit_code == 0, result.output
    assert result.output.startswith(f"round 2: {summary['tracks']} tracks; resized {summary['resized']}")
    assert (out / "summary.json").exists() and (out / "refinement" / "part-00000.parquet").exists()


def test_rerun_reuses_the_output(synthetic):
    root, _, _ = synthetic
    before = {p: p.read_bytes() for p in (root / "refined").rglob("*.parquet")}
    summary = refine_temporal(root / "sparse", root / "mined", root / "refined", RefineConfig(round=2, motion="none"))
    assert summary["shards_written"] == 0 and {p: p.read_bytes() for p in (root / "refined").rglob("*.parquet")} == before


# ---------------------------------------------------------------- bad input


def _dataset(tmp_path: Path, synthetic_root: Path, edit, per_shard: int = 32) -> Path:
    """A copy of the synthetic scenes with ``edit(scenes)`` applied (no boxes needed by refine-temporal)."""
    from ss3dctl.tables.boxes import Boxes

    scenes = [replace(s) for s in iter_scenes(synthetic_root / "data")]
    edit(scenes)
    write_dataset(tmp_path / "data", scenes, Boxes.empty(), per_shard=per_shard)
    return tmp_path / "data"


def test_sequences_spanning_shards_give_the_same_refinement(synthetic, tmp_path):
    root, _, summary = synthetic
    data = _dataset(tmp_path, root, lambda scenes: None, per_shard=3)  # 5-frame sequences over 3-scene shards
    split = refine_temporal(data, root / "mined", tmp_path / "refined", RefineConfig(round=2, motion="none"))
    assert split["shards"] == 4 and {k: split[k] for k in ("tracks", "resized", "moved", "by_reason")} == \
        {k: summary[k] for k in ("tracks", "resized", "moved", "by_reason")}
    whole = read_table(root / "refined", "refinement")
    parts = read_table(tmp_path / "refined", "refinement")
    order = _by_id(parts)
    parts = parts.take(pa.array([order[i] for i in whole.column("instance_id").to_pylist()]))
    assert parts.equals(whole)
    bank_whole, bank_parts = read_table(root / "refined", "bank"), read_table(tmp_path / "refined", "bank")
    order = _by_id(bank_parts)
    assert bank_parts.take(pa.array([order[i] for i in bank_whole.column("instance_id").to_pylist()])).equals(bank_whole)


def _not_rigid(scenes):
    pose = scenes[3].ego_pose.copy()
    pose[:3, :3] *= 1.01
    scenes[3].ego_pose = pose


def _identity(scenes):
    for s in scenes[:5]:
        s.ego_pose = np.eye(4)


def _duplicate_frame(scenes):
    scenes[2].frame_index = 1


def _time_backwards(scenes):
    scenes[4].timestamp_ns = scenes[1].timestamp_ns - 1


BAD_SCENES = {
    "not-rigid": (_not_rigid, "scene 'synth-3-000003' ego_pose is not a rigid transform: rotation is not orthonormal"),
    "identity-poses": (_identity, "sequence 'synth-3-seq0000' has no ego poses"),
    "duplicate-frame": (_duplicate_frame, "frames out of order: scenes 'synth-3-000001' and 'synth-3-000002'"),
    "time-backwards": (_time_backwards, "frames out of order: scene"),
}


@pytest.mark.parametrize("case", sorted(BAD_SCENES))
def test_bad_scenes_are_one_line_exit_2_nothing_written(synthetic, tmp_path, case):
    from click.testing import CliRunner

    from ss3dctl.cli import main

    root, _, _ = synthetic
    edit, expected = BAD_SCENES[case]
    data = _dataset(tmp_path, root, edit)
    out = tmp_path / "refined"
    result = CliRunner().invoke(main, ["-q", "refine-temporal", str(data), "--bank", str(root / "mined"), "--out", str(out), "--round", "2"])
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and expected in lines[0] and str(data / "scenes") in lines[0], result.output
    assert not out.exists()


def test_bank_of_a_later_round_is_refused(synthetic, tmp_path):
    root, _, _ = synthetic
    with pytest.raises(StepOrderError, match="bank holds instances of round 2"):
        refine_temporal(root / "sparse", root / "mined", tmp_path / "out", RefineConfig(round=1, motion="none"))
    assert not (tmp_path / "out").exists()


def test_bank_of_other_scenes_is_refused(synthetic, tmp_path):
    root, _, _ = synthetic
    data = _dataset(tmp_path, root, lambda scenes: scenes.pop())  # the last scene is gone, its instances are not
    bank = read_table(root / "mined", "bank")
    assert "synth-3-000009" in bank.column("scene_id").to_pylist()
    with pytest.raises(InputError, match="bank holds instances of scene 'synth-3-000009'"):
        refine_temporal(data, root / "mined", tmp_path / "out", RefineConfig(round=2, motion="none"))
    assert not (tmp_path / "out").exists()
