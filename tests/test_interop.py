"""export kitti / import-predictions kitti: the round trip through KITTI files an external detector uses."""

from __future__ import annotations

import numpy as np
import pytest

from ss3dctl.dataset import iter_scenes, read_boxes
from ss3dctl.errors import InputError
from ss3dctl.geometry.augment import scene_augment
from ss3dctl.geometry.iou import iou3d
from ss3dctl.interop import DEFAULT_CALIB, export_kitti, import_kitti_predictions, kitti_lines
from ss3dctl.predictions import load_predictions


def class_rows(b):
    return np.nonzero(np.isin(b.label, ["Car", "Pedestrian", "Cyclist"]))[0]


def test_export_then_ingest_round_trip(tmp_path, toy_data_dir):
    from ss3dctl.datasets.kitti import ingest_kitti

    summary = export_kitti(toy_data_dir, tmp_path / "kitti")
    root = tmp_path / "kitti"
    assert (root / "ImageSets" / "train.txt").read_text().split() == [f"{i:06d}" for i in range(6)]
    assert len(list((root / "training" / "velodyne").glob("*.bin"))) == 6
    assert sum(summary["boxes"].values()) == len(class_rows(read_boxes(toy_data_dir)))
    ingest_kitti(root, tmp_path / "back")
    original = read_boxes(toy_data_dir)
    back = read_boxes(tmp_path / "back")
    names = dict(line.split() for line in (root / "scene_ids.txt").read_text().splitlines())
    for kitti_id, sid in names.items():
        a = original.boxes[(original.scene_id == sid)]
        b = back.boxes[back.scene_id == kitti_id]
        assert len(a) == len(b)
        iou = iou3d(a, b)
        assert (iou.max(axis=1) > 0.97).all()  # two-decimal text format
    pts_a = {s.scene_id: s.points for s in iter_scenes(toy_data_dir)}
    pts_b = {s.scene_id: s.points for s in iter_scenes(tmp_path / "back")}
    for kitti_id, sid in names.items():
        np.testing.assert_array_equal(pts_a[sid], pts_b[kitti_id])


def test_export_refuses_hidden_truth(tmp_path, toy_data_dir):
    with pytest.raises(InputError, match="evaluation only"):
        export_kitti(toy_data_dir, tmp_path / "k", table="gt_boxes")


def write_results(folder, b, scene_to_name, augment_seed=None):
    folder.mkdir()
    for sid, name in scene_to_name.items():
        rows = np.nonzero(b.scene_id == sid)[0]
        boxes = b.boxes[rows]
        if augment_seed is not None:
            boxes = scene_augment(augment_seed, sid, forward_only=True).apply_boxes(boxes)
        lines = kitti_lines(b.label[rows], boxes, DEFAULT_CALIB, scores=np.linspace(0.9, 0.5, len(rows)))
        (folder / f"{name}.txt").write_text("\n".join(lines) + "\n")


def test_import_predictions_round_trip(tmp_path, toy_data_dir):
    b = read_boxes(toy_data_dir)
    b = b.take(class_rows(b))
    export_kitti(toy_data_dir, tmp_path / "kitti")
    names = dict(line.split()[::-1] for line in (tmp_path / "kitti" / "scene_ids.txt").read_text().splitlines())
    write_results(tmp_path / "results", b, names)
    summary = import_kitti_predictions(tmp_path / "results", toy_data_dir, tmp_path / "pred", round_=2,
                                       id_map=tmp_path / "kitti" / "scene_ids.txt")
    assert sum(summary["boxes"].values()) == len(b)
    preds = load_predictions(tmp_path / "pred", round_=2)
    for sid in names:
        truth = b.boxes[b.scene_id == sid]
        assert iou3d(preds[sid].boxes, truth).max(axis=1).min() > 0.97


def test_import_augmented_pass(tmp_path, toy_data_dir):
    b = read_boxes(toy_data_dir)
    b = b.take(class_rows(b))
    export_kitti(toy_data_dir, tmp_path / "kitti-aug", augment_seed=7)
    names = dict(line.split()[::-1] for line in (tmp_path / "kitti-aug" / "scene_ids.txt").read_text().splitlines())
    # the exported points are A(P)
    scene = next(iter_scenes(toy_data_dir))
    exported = np.fromfile(tmp_path / "kitti-aug" / "training" / "velodyne" / f"{names[scene.scene_id]}.bin", np.float32).reshape(-1, 4)
    np.testing.assert_allclose(exported, scene_augment(7, scene.scene_id, forward_only=True).apply_points(scene.points), atol=1e-5)
    write_results(tmp_path / "results", b, names, augment_seed=7)
    import_kitti_predictions(tmp_path / "results", toy_data_dir, tmp_path / "pred", round_=2, augment_seed=7,
                             id_map=tmp_path / "kitti-aug" / "scene_ids.txt")
    original = load_predictions(tmp_path / "pred", frame="original")
    augmented = load_predictions(tmp_path / "pred", frame="augmented")
    for sid in names:
        truth = b.boxes[b.scene_id == sid]
        assert iou3d(original[sid].boxes, truth).max(axis=1).min() > 0.95
        assert augmented[sid].augment == scene_augment(7, sid, forward_only=True).to_dict()


def test_import_bad_result_line(tmp_path, toy_data_dir):
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "000000.txt").write_text("Car 0 0 0 0 0 10 10 1.5 1.6 3.9 1 1 10 0.1\n")
    (tmp_path / "map.txt").write_text("000000 toy-0000\n")
    with pytest.raises(InputError, match=r"000000.txt:1: .*15 fields"):
        import_kitti_predictions(tmp_path / "results", toy_data_dir, tmp_path / "pred", id_map=tmp_path / "map.txt")
    assert not (tmp_path / "pred").exists()
    with pytest.raises(InputError, match="no scene"):
        import_kitti_predictions(tmp_path / "results", toy_data_dir, tmp_path / "pred")
