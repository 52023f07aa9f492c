"""export kitti / import-predictions kitti: the round trip through KITTI files an external detector uses."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from ss3dctl.cli import main
from ss3dctl.tables.dataset import iter_scenes, read_boxes
from ss3dctl.errors import InputError
from ss3dctl.geometry.augment import scene_augment
from ss3dctl.geometry.iou import iou3d
from ss3dctl.kitti.interop import DEFAULT_CALIB, EMPTY_SCENE_LINE, ExportConfig, export_kitti, import_kitti_predictions, kitti_lines
from ss3dctl.tables.predictions import load_predictions


def class_rows(b):
    return np.nonzero(np.isin(b.label, ["Car", "Pedestrian", "Cyclist"]))[0]


def test_export_then_ingest_round_trip(tmp_path, toy_data_dir):
    from ss3dctl.kitti.ingest import ingest_kitti

    summary = export_kitti(toy_data_dir, tmp_path / "kitti", ExportConfig(fov="all", val_fraction=0.0))
    root = tmp_path / "kitti"
    assert (root / "ImageSets" / "train.txt").read_text().split() == [f"{i:06d}" for i in range(6)]
    assert (root / "ImageSets" / "val.txt").read_text() == "" and (root / "ImageSets" / "test.txt").read_text() == ""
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
        export_kitti(toy_data_dir, tmp_path / "k", ExportConfig(table="gt_boxes"))


def test_camera_view_leaves_out_boxes_beside_and_behind(tmp_path, toy_data_dir):
    """Toy boxes lie up to 15 m to the side at 5 m ahead: outside the camera, left out and counted."""
    from ss3dctl.kitti.fields import image_extent

    b = read_boxes(toy_data_dir)
    bbox, trunc = image_extent(b.boxes, DEFAULT_CALIB)
    outside = ~((bbox[:, 2] > bbox[:, 0]) & (bbox[:, 3] > bbox[:, 1]))
    assert 0 < outside.sum() < len(b) and (trunc[outside] == 1.0).all()
    summary = export_kitti(toy_data_dir, tmp_path / "kitti")
    assert summary["outside_camera"] == outside.sum() and sum(summary["boxes"].values()) == len(b) - outside.sum()
    lines = [line for p in (tmp_path / "kitti" / "training" / "label_2").glob("*.txt") for line in p.read_text().splitlines()]
    assert len([line for line in lines if line != EMPTY_SCENE_LINE]) == len(b) - outside.sum()
    assert summary["empty_scenes"] == sum(line == EMPTY_SCENE_LINE for line in lines)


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
    summary = export_kitti(toy_data_dir, tmp_path / "kitti-aug", ExportConfig(augment_seed=7))
    assert summary["empty_scenes"] == 6 and summary["labels"] == "omitted (augmented pass)"
    label = tmp_path / "kitti-aug" / "training" / "label_2" / "000000.txt"
    assert label.read_text() == EMPTY_SCENE_LINE + "\n"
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


def test_import_refuses_scores_that_are_not_probabilities(tmp_path, toy_data_dir):
    """An external detector's logits would be refused by every later reader: refuse them at the door."""
    (tmp_path / "results").mkdir()
    line = "Car 0 0 0 0 0 10 10 1.5 1.6 3.9 1 1 10 0.1 {}\n"
    (tmp_path / "map.txt").write_text("000000 toy-0000\n")
    for score in ("2.5", "-0.1"):  # (a NaN score is refused by the result-file parser itself)
        (tmp_path / "results" / "000000.txt").write_text(line.format("0.9") + line.format(score))
        with pytest.raises(InputError, match=r"000000.txt:2: score .* is not a probability"):
            import_kitti_predictions(tmp_path / "results", toy_data_dir, tmp_path / "pred", id_map=tmp_path / "map.txt")
        assert not (tmp_path / "pred").exists()
    (tmp_path / "results" / "000000.txt").write_text(line.format("0.9") + line.format("1.0"))
    import_kitti_predictions(tmp_path / "results", toy_data_dir, tmp_path / "pred", id_map=tmp_path / "map.txt")


@pytest.mark.parametrize("field, value, problem", [(13, "1e30", "box x is 1e+30 (not in [-1000, 1000] m)"),  # camera z: LiDAR x
                                                     (11, "-2e3", "box y is 2000 (not in [-1000, 1000] m)"),
                                                     (8, "2e3", "box dz is 2000 (not in (0, 1000] m)")])
def test_import_refuses_a_box_outside_the_predictions_ranges(tmp_path, toy_data_dir, field, value, problem):
    """x = 1e30 imports today with exit 0 and every later reader refuses the output: refuse it here, naming the line."""
    (tmp_path / "results").mkdir()
    good = "Car 0 0 0 0 0 10 10 1.5 1.6 3.9 1 1 10 0.1 0.9"
    fields = good.split()
    fields[field] = value
    (tmp_path / "results" / "000000.txt").write_text(f"{good}\n\n{' '.join(fields)}\n")
    (tmp_path / "map.txt").write_text("000000 toy-0000\n")
    r = CliRunner().invoke(main, ["-q", "import-predictions", "kitti", str(tmp_path / "results"), "--dataset", str(toy_data_dir),
                                  "--out", str(tmp_path / "pred"), "--id-map", str(tmp_path / "map.txt")])
    assert r.exit_code == 2 and r.stderr.strip().splitlines() == [f"error: {tmp_path}/results/000000.txt:3: {problem} in the LiDAR frame "
                                                                  "(the predictions table's range)"], r.output
    assert not (tmp_path / "pred").exists()


def test_import_refuses_more_detections_per_scene_than_the_cap(tmp_path, toy_data_dir):
    """Over --max-per-scene the file is refused (not cut to its top-scoring boxes), before it is parsed."""
    from ss3dctl.steps.import_predictions import ImportConfig

    (tmp_path / "results").mkdir()
    line = "Car 0 0 0 0 0 10 10 1.5 1.6 3.9 1 1 {} 0.1 0.5\n"
    (tmp_path / "results" / "000000.txt").write_text("".join(line.format(5 + i) for i in range(6)))
    (tmp_path / "map.txt").write_text("000000 toy-0000\n")
    args = (tmp_path / "results", toy_data_dir, tmp_path / "pred")
    with pytest.raises(InputError, match=r"000000.txt:6: more than 5 detections for scene 'toy-0000' \(--max-per-scene\)"):
        import_kitti_predictions(*args, id_map=tmp_path / "map.txt", config=ImportConfig(max_per_scene=5))
    assert not (tmp_path / "pred").exists()
    summary = import_kitti_predictions(*args, id_map=tmp_path / "map.txt", config=ImportConfig(max_per_scene=6))
    assert summary["boxes"]["Car"] == 6
    assert ImportConfig().max_per_scene == 500


def test_a_million_line_result_file_is_refused_without_parsing_it(tmp_path, toy_data_dir, monkeypatch):
    """Parsed, a million lines took about 1.2 GB: the cap is checked on the streamed file, and the parser is never called."""
    import ss3dctl.kitti.format as kitti_format

    def parse(*args, **kwargs):
        raise AssertionError("the result file was parsed")

    monkeypatch.setattr(kitti_format, "read_kitti_objects", parse)
    (tmp_path / "results").mkdir()
    line = b"Car 0 0 0 0 0 10 10 1.5 1.6 3.9 1 1 10 0.1 0.5\n"
    (tmp_path / "results" / "000000.txt").write_bytes(line * 1_000_000)  # 48 MB
    (tmp_path / "map.txt").write_text("000000 toy-0000\n")
    r = CliRunner().invoke(main, ["-q", "import-predictions", "kitti", str(tmp_path / "results"), "--dataset", str(toy_data_dir),
                                  "--out", str(tmp_path / "pred"), "--id-map", str(tmp_path / "map.txt")])
    assert r.exit_code == 2 and len(r.stderr.splitlines()) == 1 and "000000.txt:501: more than 500 detections" in r.stderr, r.output
    assert not (tmp_path / "pred").exists()


def test_kitti_fields_of_boxes_without_a_camera():
    """2D box, truncation and occlusion level computed the KITTI way for LiDAR-only scenes."""
    from ss3dctl.kitti.fields import computed_fields, covered_share, image_extent, occlusion_level

    car = lambda x, y: [x, y, -0.93, 3.9, 1.6, 1.6, 0.0]  # noqa: E731  (bottom on the ground 1.73 m down)
    bbox, trunc = image_extent([car(20, 0), car(-10, 0), car(10, 15), car(6, 5.5), car(0.5, 0)], DEFAULT_CALIB)
    assert trunc[0] == 0.0 and 0 < bbox[0, 0] < bbox[0, 2] < 1241 and 0 < bbox[0, 1] < bbox[0, 3] < 374
    assert trunc[1] == 1.0 and not bbox[1].any()  # behind the camera
    assert trunc[2] == 1.0 and not bbox[2].any()  # 56 degrees to the left: beside the image
    assert 0.15 < trunc[3] < 1.0 and bbox[3, 0] == 0.0  # across the left image edge
    assert 0.4 < trunc[4] < 1.0 and bbox[4, 3] == 374.0  # half behind the camera: cut at the near plane
    # Covered share: exact union areas of nearer boxes.
    boxes2d = np.array([[0, 0, 10, 10], [5, 0, 15, 10], [0, 5, 10, 20], [100, 100, 110, 110]], float)
    share = covered_share(boxes2d, [3.0, 1.0, 2.0, 0.5])
    np.testing.assert_allclose(share, [0.75, 0.0, 25 / 150, 0.0])  # box 0: 50 + 50 - 25 overlap
    assert occlusion_level([0.0, 0.24, 0.25, 0.59, 0.6, 0.89, 0.9, np.nan]).tolist() == [0, 0, 1, 1, 2, 2, 3, 3]
    # A pedestrian right behind a car is hidden; the car in front is not.
    ped = [20, 0, -0.98, 0.6, 0.6, 1.5, 0.0]  # shorter than the car, so wholly behind it
    f = computed_fields(["Car", "Pedestrian", "Van"], [car(12, 0), ped, car(30, 20)], DEFAULT_CALIB)
    assert f.occlusion.tolist()[:2] == [0, 3] and f.difficulty.tolist()[:2] == [0, -1]
    assert f.difficulty[2] == -1  # not one of the classes


# ---------------------------------------------------------------- on the step engine: content keys, ranks, workers


def kitti_files(root):
    """Every file of a KITTI export but the engine's records (manifest, summary, sidecars)."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and p.name not in ("manifest.json", "summary.json") and "_shards" not in p.parts}


def changed_copy(toy_data_dir, dest):
    """The toy dataset with the first box of boxes shard 1 removed (a proper manifest)."""
    import shutil

    from helpers import write_manifest
    from ss3dctl.engine.shards import read_shard, write_parquet

    shutil.copytree(toy_data_dir, dest)
    shard = dest / "boxes" / "part-00001.parquet"
    write_parquet(shard, read_shard(shard, "boxes").slice(1), "boxes", "synth")
    write_manifest(dest)
    return dest


def test_export_rerun_reuses_only_matching_shards(tmp_path, toy_data_dir):
    out = tmp_path / "kitti"
    first = export_kitti(toy_data_dir, out)
    assert first["shards"] == 2 and first["shards_written"] == 2
    files = kitti_files(out)
    again = export_kitti(toy_data_dir, out)
    assert again["shards_reused"] == 2 and again["shards_written"] == 0 and kitti_files(out) == files
    assert {k: again[k] for k in ("scenes", "boxes", "outside_camera")} == {k: first[k] for k in ("scenes", "boxes", "outside_camera")}
    # A changed box table (same names, other content): only the shard it feeds is recomputed.
    changed = export_kitti(changed_copy(toy_data_dir, tmp_path / "changed"), out)
    assert changed["shards_written"] == 1 and changed["shards_reused"] == 1
    now = kitti_files(out)
    differ = sorted(rel for rel in files if files[rel] != now[rel])
    assert set(differ) <= {"training/label_2/000004.txt"}  # the removed box was toy-0004's (written, or outside the camera)
    assert sum(changed["boxes"].values()) + changed["outside_camera"] == sum(first["boxes"].values()) + first["outside_camera"] - 1
    # A scene moved to the test split: its shard is rewritten, and its old training files are gone.
    split = tmp_path / "split.txt"
    split.write_text("".join(f"toy-{i:04d} {'test' if i == 5 else 'train'}\n" for i in range(6)))
    moved = export_kitti(toy_data_dir, out, ExportConfig(split_file=str(split)))
    assert moved["shards_written"] == 1 and moved["splits"] == {"train": 5, "val": 0, "test": 1}
    assert (out / "testing" / "velodyne" / "000005.bin").is_file() and not (out / "training" / "velodyne" / "000005.bin").exists()
    assert (out / "ImageSets" / "test.txt").read_text() == "000005\n"
    assert len(json.loads((out / "manifest.json").read_text())["files"]) == 6 * 4


def test_export_ranks_and_workers_give_the_same_files(tmp_path, toy_data_dir):
    from ss3dctl.engine.executor import ExecutorConfig

    export_kitti(toy_data_dir, tmp_path / "one")
    half = export_kitti(toy_data_dir, tmp_path / "ranked", executor=ExecutorConfig(rank=1, world_size=2))
    assert half["finalized"] is False and not (tmp_path / "ranked" / "ImageSets").exists()
    export_kitti(toy_data_dir, tmp_path / "ranked", executor=ExecutorConfig(rank=0, world_size=2))
    export_kitti(toy_data_dir, tmp_path / "two", executor=ExecutorConfig(workers=2))
    assert kitti_files(tmp_path / "one") == kitti_files(tmp_path / "ranked") == kitti_files(tmp_path / "two")


def test_import_rerun_recomputes_only_the_changed_result(tmp_path, toy_data_dir):
    b = read_boxes(toy_data_dir)
    b = b.take(class_rows(b))
    export_kitti(toy_data_dir, tmp_path / "kitti")
    id_map = tmp_path / "kitti" / "scene_ids.txt"
    names = dict(line.split()[::-1] for line in id_map.read_text().splitlines())
    write_results(tmp_path / "results", b, names)
    first = import_kitti_predictions(tmp_path / "results", toy_data_dir, tmp_path / "pred", round_=2, id_map=id_map)
    assert first["shards_written"] == 2 and sorted(p.name for p in (tmp_path / "pred" / "predictions").iterdir()) == [
        "part-00000.parquet", "part-00001.parquet"]
    shard0 = (tmp_path / "pred" / "predictions" / "part-00000.parquet").read_bytes()
    again = import_kitti_predictions(tmp_path / "results", toy_data_dir, tmp_path / "pred", round_=2, id_map=id_map)
    assert again["shards_reused"] == 2 and again["boxes"] == first["boxes"]
    result = tmp_path / "results" / f"{names['toy-0005']}.txt"  # a scene of scenes shard 1
    result.write_text("".join(result.read_text().splitlines(True)[1:]))
    changed = import_kitti_predictions(tmp_path / "results", toy_data_dir, tmp_path / "pred", round_=2, id_map=id_map)
    assert changed["shards_written"] == 1 and changed["shards_reused"] == 1
    assert sum(changed["boxes"].values()) == sum(first["boxes"].values()) - 1
    assert (tmp_path / "pred" / "predictions" / "part-00000.parquet").read_bytes() == shard0
    assert len(load_predictions(tmp_path / "pred", round_=2)["toy-0005"]) == int((b.scene_id == "toy-0005").sum()) - 1
    other = import_kitti_predictions(tmp_path / "results", toy_data_dir, tmp_path / "pred", round_=3, id_map=id_map)
    assert other["shards_written"] == 2  # another setting: nothing reused


def test_import_cli_takes_engine_options(tmp_path, toy_data_dir):
    from click.testing import CliRunner

    from ss3dctl.cli import main

    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "000000.txt").write_text("Car 0 0 0 0 0 10 10 1.5 1.6 3.9 1 1 10 0.1 0.9\n")
    (tmp_path / "map.txt").write_text("000000 toy-0000\n")
    args = ["import-predictions", "kitti", str(tmp_path / "results"), "--dataset", str(toy_data_dir), "--out", str(tmp_path / "p"),
            "--id-map", str(tmp_path / "map.txt"), "--quiet"]
    r = CliRunner().invoke(main, [*args, "--rank", "1", "--world-size", "2"])
    assert r.exit_code == 0 and "1 of 2 still missing" in r.output, r.output
    r = CliRunner().invoke(main, [*args, "--rank", "0", "--world-size", "2"])
    assert r.exit_code == 0 and "imported 1 result files" in r.output, r.output
    r = CliRunner().invoke(main, [*args[:5], "--out", str(tmp_path / "results" / "p"), "--id-map", str(tmp_path / "map.txt")])
    assert r.exit_code == 2 and "lies inside the input" in r.output, r.output
