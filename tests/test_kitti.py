"""KITTI ingest: real sample frames, camera <-> LiDAR conversion, calib I/O, bad input, reruns."""

from __future__ import annotations

import hashlib
import json
import shutil
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from ss3dctl.tables.dataset import read_boxes, read_scenes, scene_ids
from ss3dctl.kitti.ingest import ingest_kitti
from ss3dctl.kitti.format import (
    Calib,
    camera_to_lidar_boxes,
    lidar_to_camera_boxes,
    project_to_image,
    read_calib,
    read_kitti_objects,
    write_calib,
)
from ss3dctl.errors import InputError
from ss3dctl.geometry.boxes import wrap_angle
from ss3dctl.engine.progress import set_quiet
from ss3dctl.engine.shards import list_shards, read_shard

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
SAMPLES = DATA / "kitti-object-samples"
REDUCED = DATA / "kitti-object-reduced"

needs_samples = pytest.mark.skipif(not (SAMPLES / "training").is_dir(), reason="KITTI samples absent")
needs_reduced = pytest.mark.skipif(not (REDUCED / "training").is_dir(), reason="KITTI reduced samples absent")

# Per-frame object counts of /work/shared/data/SOURCES.md (DontCare not listed there).
SAMPLE_FRAMES = {
    "000000": {"Pedestrian": 1},
    "000001": {"Car": 1, "Cyclist": 1, "Truck": 1},
    "000002": {"Car": 1, "Misc": 1},
    "000003": {"Car": 1},
    "000004": {"Car": 2},
    "000005": {"Pedestrian": 1},
    "000006": {"Car": 4},
    "000007": {"Car": 3, "Cyclist": 1},
    "000008": {"Car": 6},
    "000009": {"Car": 3},
    "000010": {"Car": 8, "Pedestrian": 1},
    "000021": {"Car": 6, "Cyclist": 1, "Van": 1},
    "000076": {"Pedestrian": 8, "Cyclist": 1},
    "000142": {"Car": 9, "Pedestrian": 4, "Cyclist": 1},
    "000217": {"Car": 5, "Cyclist": 2, "Van": 1},
    "000500": {"Car": 13, "Van": 1},
}
REDUCED_FRAMES = {
    "000134": {"Car": 3, "Cyclist": 5, "Pedestrian": 7},
    "002155": {"Car": 12, "Van": 1},
    "007347": {"Car": 2, "Cyclist": 1, "Pedestrian": 2},
}


@pytest.fixture(autouse=True)
def _quiet(quiet):
    """No progress bars in this module's output."""


@pytest.fixture(scope="module")
def samples_out(tmp_path_factory):
    if not (SAMPLES / "training").is_dir():
        pytest.skip("KITTI samples absent")
    set_quiet(True)
    out = tmp_path_factory.mktemp("kitti") / "samples"
    summary = ingest_kitti(SAMPLES, out, per_shard=5)
    return out, summary


def _per_frame(boxes) -> dict[str, dict[str, int]]:
    counts: dict[str, Counter] = {}
    for sid, label in zip(boxes.scene_id, boxes.label):
        if label != "DontCare":
            counts.setdefault(sid, Counter())[label] += 1
    return {sid: dict(c) for sid, c in counts.items()}


def _make_root(tmp_path: Path, frames: list[str], src: Path = SAMPLES, velodyne: str = "velodyne") -> Path:
    """A KITTI root in tmp_path with copies of ``frames``."""
    root = tmp_path / "kitti"
    for sub, ext in ((velodyne, "bin"), ("label_2", "txt"), ("calib", "txt")):
        (root / "training" / sub).mkdir(parents=True, exist_ok=True)
        for frame in frames:
            shutil.copy(src / "training" / sub / f"{frame}.{ext}", root / "training" / sub / f"{frame}.{ext}")
    return root


def _tree_digest(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


# ---------------------------------------------------------------- real samples


@needs_samples
def test_samples_scenes(samples_out):
    out, summary = samples_out
    assert sorted(scene_ids(out)) == sorted(SAMPLE_FRAMES)
    assert len(list_shards(out, "scenes")) == 4 and len(list_shards(out, "boxes")) == 4
    scene = read_scenes(list_shards(out, "scenes")[0])[0]
    assert scene.scene_id == "000000" and scene.frame_index == 0 and scene.sequence_id == "kitti"
    assert scene.sensor == "HDL-64E" and scene.source == "kitti:training/velodyne/000000.bin"
    assert scene.timestamp_ns == 0 and np.allclose(scene.ego_pose, np.eye(4))
    raw = np.fromfile(SAMPLES / "training/velodyne/000000.bin", np.float32).reshape(-1, 4)
    assert scene.points.dtype == np.float32 and np.array_equal(scene.points, raw)
    assert set(scene.calib) >= {"P2", "R0_rect", "Tr_velo_to_cam"}
    calib = Calib.from_dict(scene.calib)
    assert np.allclose(calib.P2, read_calib(SAMPLES / "training/calib/000000.txt").P2)
    # aligned shards: the boxes of shard i belong to the scenes of shard i
    for s_path, b_path in zip(list_shards(out, "scenes"), list_shards(out, "boxes")):
        ids = set(read_shard(s_path, "scenes", ["scene_id"]).column("scene_id").to_pylist())
        assert set(read_shard(b_path, "boxes", ["scene_id"]).column("scene_id").to_pylist()) <= ids
    assert summary["scenes"] == 16 and summary["shards"] == 4 and summary["skipped"] is False
    assert 110_089 * 16 <= summary["points"] <= 126_891 * 16
    assert summary["points_per_scene"]["min"] == 110_089 and summary["points_per_scene"]["max"] == 126_891


@needs_samples
def test_samples_boxes(samples_out):
    out, summary = samples_out
    boxes = read_boxes(out)
    counts = Counter(boxes.label)
    assert counts == {"Car": 62, "Pedestrian": 15, "Cyclist": 7, "Van": 3, "Truck": 1, "Misc": 1, "DontCare": 34}
    assert summary["boxes_per_label"] == dict(counts)
    assert _per_frame(boxes) == SAMPLE_FRAMES

    classes = np.isin(boxes.label, ["Car", "Pedestrian", "Cyclist"])
    assert (boxes.difficulty[~classes] == -1).all()
    assert set(boxes.difficulty[classes]) <= {-1, 0, 1, 2} and (boxes.difficulty[classes] >= 0).sum() > 50
    assert summary["ignored_boxes"] == int((boxes.difficulty == -1).sum())

    dc = boxes.label == "DontCare"
    assert np.isnan(boxes.boxes[dc]).all() and (boxes.num_points[dc] == 0).all()
    assert np.isfinite(boxes.bbox_2d[dc]).all()
    assert np.isfinite(boxes.boxes[~dc]).all() and (boxes.boxes[~dc, 3:6] > 0).all()
    heading = boxes.boxes[~dc, 6]
    assert (heading >= -np.pi).all() and (heading < np.pi).all()

    # 88 of the 89 real boxes hold points; the empty one is the distant Car in 000500
    empty = np.nonzero(~dc & (boxes.num_points == 0))[0]
    assert (~dc).sum() == 89 and len(empty) == 1
    assert boxes.scene_id[empty[0]] == "000500" and boxes.label[empty[0]] == "Car"
    assert summary["boxes_zero_points"] == 1

    # label columns kept, box_index = line order
    assert (boxes.source == "ground_truth").all() and (boxes.score == 1.0).all()
    assert boxes.track_id is None or all(t is None for t in boxes.track_id)
    first = boxes.take(np.nonzero(boxes.scene_id == "000001")[0])
    labels = read_kitti_objects(SAMPLES / "training/label_2/000001.txt")
    assert list(first.label) == labels.names and list(first.box_index) == list(range(len(labels)))
    assert np.allclose(first.truncation, labels.truncation) and np.array_equal(first.occlusion, labels.occlusion)
    assert np.allclose(first.bbox_2d, labels.bbox_2d, atol=1e-3)


@needs_samples
def test_converted_cars_sit_on_the_ground(samples_out):
    out, _ = samples_out
    boxes = read_boxes(out)
    near = (boxes.label == "Car") & (np.hypot(boxes.boxes[:, 0], boxes.boxes[:, 1]) < 25.0)
    assert near.sum() >= 10
    bottom = boxes.boxes[near, 2] - boxes.boxes[near, 5] / 2
    assert np.all(np.abs(bottom + 1.7) < 0.4), bottom
    assert (boxes.num_points[near] >= 20).all()
    # shape sanity: a car is longer than wide, about 1.5 m tall
    assert (boxes.boxes[near, 3] > boxes.boxes[near, 4]).all()
    assert np.all((boxes.boxes[near, 5] > 1.2) & (boxes.boxes[near, 5] < 2.2))


@needs_samples
def test_rerun_is_skipped(samples_out):
    out, first = samples_out
    before = _tree_digest(out)
    again = ingest_kitti(SAMPLES, out, per_shard=5)
    assert again["skipped"] is True and again["shards_reused"] == 4
    for key in ("scenes", "points", "boxes_per_label", "boxes_zero_points", "ignored_boxes"):
        assert again[key] == first[key]
    assert _tree_digest(out) == before


@needs_samples
def test_points_in_camera_view(samples_out):
    # SOURCES.md: about 15-18 % of the points fall in the image_2 field of view (1242 x 375 px)
    scene = read_scenes(list_shards(samples_out[0], "scenes")[0])[0]
    uv, depth = project_to_image(scene.points, scene.calib)
    inside = (depth > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < 1242) & (uv[:, 1] >= 0) & (uv[:, 1] < 375)
    assert 0.12 < inside.mean() < 0.21


@needs_reduced
def test_reduced_samples(tmp_path):
    out = tmp_path / "reduced"
    summary = ingest_kitti(REDUCED / "training", out)  # ROOT may be training/ itself
    scenes = read_scenes(list_shards(out, "scenes")[0])
    assert [s.scene_id for s in scenes] == sorted(REDUCED_FRAMES)
    assert all(s.sensor == "HDL-64E-reduced" for s in scenes)
    assert scenes[0].source == "kitti:training/velodyne_reduced/000134.bin"
    assert all(15_000 < len(s.points) < 25_000 for s in scenes)
    boxes = read_boxes(out)
    assert _per_frame(boxes) == REDUCED_FRAMES
    empty = ~(boxes.label == "DontCare") & (boxes.num_points == 0)
    assert list(boxes.scene_id[empty]) == ["002155", "002155"]
    assert summary["scenes"] == 3 and summary["sensor"] == "HDL-64E-reduced" and summary["boxes_zero_points"] == 2


@needs_reduced
def test_workers_give_the_same_output(tmp_path):
    one = ingest_kitti(REDUCED, tmp_path / "one", per_shard=2)
    two = ingest_kitti(REDUCED, tmp_path / "two", per_shard=2, workers=2)
    for key in ("scenes", "points", "boxes_per_label", "boxes_zero_points", "difficulty_per_class"):
        assert one[key] == two[key]
    for table in ("scenes", "boxes"):
        for a, b in zip(list_shards(tmp_path / "one", table), list_shards(tmp_path / "two", table)):
            assert a.read_bytes() == b.read_bytes()  # (NaN DontCare boxes defeat Table.equals)


@needs_samples
def test_split_file(tmp_path):
    split = tmp_path / "train.txt"
    split.write_text("000007\n000002\n\n000500\n")
    out = tmp_path / "out"
    summary = ingest_kitti(SAMPLES / "training", out, split=split)
    assert scene_ids(out) == ["000007", "000002", "000500"] and summary["scenes"] == 3

    bad = tmp_path / "bad.txt"
    bad.write_text("000007\n123456\n")
    with pytest.raises(InputError, match=r"bad\.txt:2: .*123456"):
        ingest_kitti(SAMPLES, tmp_path / "out2", split=bad)
    assert not (tmp_path / "out2").exists()
    # a different frame list into the same folder is another result: the shard is recomputed
    split.write_text("000007\n")
    again = ingest_kitti(SAMPLES, out, split=split)
    assert again["shards_written"] == 1 and again["shards_reused"] == 0
    assert scene_ids(out) == ["000007"] and again["scenes"] == 1


# ---------------------------------------------------------------- conversions and calib


@needs_samples
def test_round_trip_camera_lidar_camera():
    rng = np.random.default_rng(0)
    for frame in ("000000", "000500"):
        calib = read_calib(SAMPLES / "training/calib" / f"{frame}.txt")
        n = 200
        cam = np.column_stack(
            [
                rng.uniform(-20, 20, n),
                rng.uniform(0.5, 2.5, n),
                rng.uniform(2, 70, n),
                rng.uniform(0.5, 3, n),
                rng.uniform(0.4, 2.5, n),
                rng.uniform(0.4, 12, n),
                rng.uniform(-np.pi, np.pi, n),
            ]
        )
        lidar = camera_to_lidar_boxes(cam, calib)
        back = lidar_to_camera_boxes(lidar, calib)
        assert np.allclose(back[:, :6], cam[:, :6], atol=1e-5)
        assert np.allclose(wrap_angle(back[:, 6] - cam[:, 6]), 0.0, atol=1e-5)
        again = camera_to_lidar_boxes(lidar_to_camera_boxes(lidar, calib), calib)
        assert np.allclose(again, lidar, atol=1e-5)
        # the calib dict stored in scenes works the same
        assert np.allclose(camera_to_lidar_boxes(cam, calib.to_dict()), lidar)


def test_conversion_convention():
    # identity rect, camera axes (x right, y down, z forward) -> LiDAR (x forward, y left, z up)
    tr = np.array([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0]])
    calib = Calib(P2=np.eye(4)[:3], R0_rect=np.eye(3), Tr_velo_to_cam=tr)
    cam = np.array([[2.0, 1.5, 10.0, 1.5, 1.6, 4.0, 0.0]])  # ry = 0: facing camera +x (LiDAR -y)
    lidar = camera_to_lidar_boxes(cam, calib)[0]
    assert np.allclose(lidar[:6], [10.0, -2.0, -1.5 + 0.75, 4.0, 1.6, 1.5])
    assert np.isclose(lidar[6], -np.pi / 2)
    assert np.allclose(lidar_to_camera_boxes(lidar, calib)[0], cam[0])


@needs_samples
def test_calib_write_read(tmp_path):
    src = SAMPLES / "training/calib/000010.txt"
    calib = read_calib(src)
    dst = tmp_path / "calib.txt"
    write_calib(dst, calib)
    keys = [line.split(":")[0] for line in dst.read_text().splitlines()]
    assert keys == ["P0", "P1", "P2", "P3", "R0_rect", "Tr_velo_to_cam", "Tr_imu_to_velo"]
    again = read_calib(dst)
    for key in keys:
        assert np.array_equal(getattr(again, key), getattr(calib, key)), key
    # from the scene's JSON dict, too
    write_calib(dst, json.loads(json.dumps(calib.to_dict())))
    assert np.array_equal(read_calib(dst).Tr_velo_to_cam, calib.Tr_velo_to_cam)
    # the minimal calib (required keys only) still writes all seven keys
    write_calib(dst, Calib(P2=calib.P2, R0_rect=calib.R0_rect, Tr_velo_to_cam=calib.Tr_velo_to_cam))
    assert len(dst.read_text().splitlines()) == 7 and np.array_equal(read_calib(dst).P3, calib.P2)


def test_calib_errors(tmp_path):
    path = tmp_path / "000000.txt"
    path.write_text("P2: " + " ".join(["1"] * 12) + "\nR0_rect: " + " ".join(["1"] * 9) + "\n")
    with pytest.raises(InputError, match=r"000000\.txt: calib lacks key 'Tr_velo_to_cam'"):
        read_calib(path)
    path.write_text("P2: 1 2 3\n")
    with pytest.raises(InputError, match=r"000000\.txt:1: calib P2 has 3 values"):
        read_calib(path)
    with pytest.raises(InputError, match="no such calib file"):
        read_calib(tmp_path / "nope.txt")


# ---------------------------------------------------------------- bad input


def _corrupt_bin_size(root: Path, frame: str) -> str:
    path = root / "training/velodyne" / f"{frame}.bin"
    path.write_bytes(path.read_bytes()[:-6])
    return f"{frame}.bin"


def _corrupt_label_fields(root: Path, frame: str) -> str:
    path = root / "training/label_2" / f"{frame}.txt"
    lines = path.read_text().splitlines()
    lines[1] = " ".join(lines[1].split()[:14])
    path.write_text("\n".join(lines) + "\n")
    return f"{frame}.txt:2"


def _remove_calib(root: Path, frame: str) -> str:
    (root / "training/calib" / f"{frame}.txt").unlink()
    return f"{frame}.txt"


def _nan_point(root: Path, frame: str) -> str:
    path = root / "training/velodyne" / f"{frame}.bin"
    points = np.fromfile(path, np.float32).reshape(-1, 4)
    points[1234, 1] = np.nan
    points.tofile(path)
    return f"{frame}.bin"


def _empty_bin(root: Path, frame: str) -> str:
    (root / "training/velodyne" / f"{frame}.bin").write_bytes(b"")
    return f"{frame}.bin"


def _negative_size(root: Path, frame: str) -> str:
    path = root / "training/label_2" / f"{frame}.txt"
    lines = path.read_text().splitlines()
    fields = lines[0].split()
    fields[9] = "-1.65"  # w
    lines[0] = " ".join(fields)
    path.write_text("\n".join(lines) + "\n")
    return f"{frame}.txt:1"


def _renamed(root: Path, frame: str, new: str) -> None:
    for sub, ext in (("velodyne", "bin"), ("label_2", "txt"), ("calib", "txt")):
        (root / "training" / sub / f"{frame}.{ext}").rename(root / "training" / sub / f"{new}.{ext}")


def _space_in_name(root: Path, frame: str) -> str:
    _renamed(root, frame, f"{frame} x")
    return f"velodyne/{frame} x.bin: file name (the scene id) '{frame} x'"


def _newline_in_name(root: Path, frame: str) -> str:
    _renamed(root, frame, f"{frame}\nx")
    return f"velodyne/{frame}\\nx.bin: file name (the scene id) '{frame}\\nx'"  # escaped: the message stays one line


def _label_name(root: Path, frame: str) -> str:
    path = root / "training/label_2" / f"{frame}.txt"
    lines = path.read_text().splitlines()
    lines[0] = "Car/../x " + lines[0].split(" ", 1)[1]
    path.write_text("\n".join(lines) + "\n")
    return f"{frame}.txt:1: label 'Car/../x'"


BAD_INPUTS = {
    "name-with-space": (_space_in_name, "is not a valid name"),
    "name-with-newline": (_newline_in_name, "is not a valid name"),
    "label-name": (_label_name, "is not a valid name"),
    "bin-size": (_corrupt_bin_size, "not a multiple of 16"),
    "label-14-fields": (_corrupt_label_fields, "14 fields"),
    "missing-calib": (_remove_calib, "no such calib file"),
    "nan-point": (_nan_point, "NaN or infinite point coordinates"),
    "empty-bin": (_empty_bin, "empty scene"),
    "negative-size": (_negative_size, "non-positive size"),
}
FRAMES = ["000002", "000003", "000009"]


@needs_samples
@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
def test_bad_input_leaves_no_output(tmp_path, case):
    corrupt, problem = BAD_INPUTS[case]
    root = _make_root(tmp_path, FRAMES)
    where = corrupt(root, FRAMES[-1])  # the last frame: earlier shards would already be written
    out = tmp_path / "out"
    with pytest.raises(InputError) as info:
        ingest_kitti(root, out, per_shard=1)
    message = str(info.value)
    assert "\n" not in message and where in message and problem in message, message
    assert not out.exists()


@needs_samples
def test_bad_input_keeps_earlier_output(tmp_path):
    root = _make_root(tmp_path, FRAMES)
    out = tmp_path / "out"
    ingest_kitti(root, out, per_shard=1)
    # an interrupted run: the last shard pair is missing; its frame is now corrupt
    for table in ("scenes", "boxes"):
        (out / table / "part-00002.parquet").unlink()
    before = _tree_digest(out)
    _nan_point(root, FRAMES[-1])
    with pytest.raises(InputError, match=r"000009\.bin: NaN"):
        ingest_kitti(root, out, per_shard=1)
    assert _tree_digest(out) == before
    # fixed input: the rerun keeps the complete shards and writes the missing pair
    shutil.copy(SAMPLES / "training/velodyne/000009.bin", root / "training/velodyne/000009.bin")
    summary = ingest_kitti(root, out, per_shard=1)
    assert summary["skipped"] is False and summary["shards_reused"] == 2 and summary["scenes"] == 3
    assert scene_ids(out) == FRAMES
    assert all(before[k] == v for k, v in _tree_digest(out).items() if k in before and k.endswith(".parquet"))


def test_not_a_kitti_root(tmp_path):
    with pytest.raises(InputError, match="not a KITTI object root"):
        ingest_kitti(tmp_path, tmp_path / "out")
    assert not (tmp_path / "out").exists()
