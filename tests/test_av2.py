"""Argoverse 2 ingest on real sensor logs as downloaded (Feather): sweeps, cuboids, poses, tracks,
sequences, KITTI round trip, unlabeled sweeps and bad input.

The reference values are read from the files with pyarrow, and rotations are taken with scipy's
``Rotation`` the way the av2 devkit takes them (scalar-first quaternion reordered for scipy, yaw the
z of the extrinsic xyz Euler angles), independently of the reader's own quaternion formulas.
"""

from __future__ import annotations

import hashlib
import shutil
import warnings
from collections import Counter
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.feather as feather
import pytest
from click.testing import CliRunner

from ss3dctl.cli import main
from ss3dctl.datasets.av2 import CATEGORY_CLASS, Av2IngestConfig, av2_difficulty, ingest_av2
from ss3dctl.engine.progress import set_quiet
from ss3dctl.engine.shards import list_shards
from ss3dctl.errors import InputError
from ss3dctl.geometry.inside import count_points_in_boxes
from ss3dctl.tables.dataset import read_boxes, read_scenes, scenes_without_labels

NATIVE = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "argoverse2-sensor-native"
SPLIT = NATIVE / "val"
PAIR = "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"  # two sweeps 0.1 s apart sharing all 81 track ids
SINGLE = "adcf7d18-0510-35b0-a2fa-b4cea13a6d76"
SWEEPS = {PAIR: [315966265259836000, 315966265360032000], SINGLE: [315973157959879000]}
# Points within this distance of a box face may fall on either side of it after float32 rounding:
# our count must lie between the counts of the box shrunk and grown by it.
BOUNDARY_TOL_M = 1e-3

needs_av2 = pytest.mark.skipif(not SPLIT.is_dir(), reason=f"Argoverse 2 logs not found at {SPLIT}")


@pytest.fixture(autouse=True)
def _quiet(quiet):
    """No progress bars in this module's output."""


@pytest.fixture(scope="module")
def av2_out(tmp_path_factory):
    if not SPLIT.is_dir():
        pytest.skip(f"Argoverse 2 logs not found at {SPLIT}")
    set_quiet(True)
    out = tmp_path_factory.mktemp("av2") / "data"
    summary = ingest_av2(SPLIT, out, Av2IngestConfig(per_shard=2))
    return out, summary


def _scenes(out: Path) -> list:
    return [s for p in list_shards(out, "scenes") for s in read_scenes(p)]


def _columns(path: Path) -> dict[str, np.ndarray]:
    table = feather.read_table(str(path))
    return {name: np.asarray(table.column(name).to_numpy(zero_copy_only=False)) for name in table.column_names}


def _rotation(quat_wxyz: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_quat(np.asarray(quat_wxyz, np.float64)[..., [1, 2, 3, 0]]).as_matrix()


def _yaw(quat_wxyz: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_quat(np.asarray(quat_wxyz, np.float64)[..., [1, 2, 3, 0]]).as_euler("xyz")[..., 2]


def _tree_digest(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.rglob("*")) if p.is_file()}


def _ingest(*args: str):
    return CliRunner().invoke(main, ["-q", "ingest", "av2", *args])


def _assert_refused(result, out: Path, *expected: str) -> None:
    """One line holding every ``expected`` piece, exit 2, no traceback, no output folder."""
    lines = result.output.strip().splitlines()
    assert result.exit_code == 2 and len(lines) == 1 and all(e in lines[0] for e in expected), result.output
    assert "Traceback" not in result.output
    assert not out.exists()


# ---------------------------------------------------------------- the real logs


@needs_av2
def test_three_scenes_one_sequence_per_log_in_time_order(av2_out):
    out, summary = av2_out
    scenes = _scenes(out)
    expected = [f"{log}_{ts}" for log in sorted(SWEEPS) for ts in SWEEPS[log]]
    assert [s.scene_id for s in scenes] == expected
    assert summary["scenes"] == 3 and summary["logs"] == 2 and summary["shards"] == 2 and summary["unlabeled_scenes"] == 0
    for log, stamps in SWEEPS.items():
        frames = [s for s in scenes if s.sequence_id == log]
        assert [s.frame_index for s in frames] == list(range(len(stamps))) and [s.timestamp_ns for s in frames] == stamps
        assert all(s.source == f"av2:{log}/sensors/lidar/{s.timestamp_ns}.feather" for s in frames)
    assert scenes_without_labels(out) == set()


@needs_av2
def test_points_equal_the_feather_columns(av2_out):
    out, _ = av2_out
    for scene in _scenes(out):
        raw = _columns(SPLIT / scene.sequence_id / "sensors" / "lidar" / f"{scene.timestamp_ns}.feather")
        assert raw["x"].dtype == np.float16 and raw["intensity"].dtype == np.uint8  # as released
        np.testing.assert_array_equal(scene.points[:, :3], np.stack([raw["x"], raw["y"], raw["z"]], 1).astype(np.float32))
        np.testing.assert_allclose(scene.points[:, 3], raw["intensity"] / 255.0, rtol=1e-6)
        assert raw["intensity"].max() == 255 and scene.points[:, 3].max() == 1.0 and scene.points[:, 3].min() >= 0.0


@needs_av2
def test_poses_equal_the_file(av2_out):
    out, _ = av2_out
    for scene in _scenes(out):
        poses = _columns(SPLIT / scene.sequence_id / "city_SE3_egovehicle.feather")
        (row,) = np.nonzero(poses["timestamp_ns"] == scene.timestamp_ns)[0]
        quat = [poses[c][row] for c in ("qw", "qx", "qy", "qz")]
        np.testing.assert_allclose(scene.ego_pose[:3, :3], _rotation(quat), atol=1e-12)
        np.testing.assert_array_equal(scene.ego_pose[:3, 3], [poses[c][row] for c in ("tx_m", "ty_m", "tz_m")])
        np.testing.assert_array_equal(scene.ego_pose[3], [0, 0, 0, 1])
    # city <- ego: the pair's ego origin moves forward (+x of the first frame) by about one sweep of driving
    first, second = [s for s in _scenes(out) if s.sequence_id == PAIR]
    step = np.linalg.inv(first.ego_pose) @ second.ego_pose[:, 3]
    assert abs(step[1]) < 0.1 and abs(step[0]) < 3.0


@needs_av2
def test_boxes_equal_the_annotation_rows(av2_out):
    out, _ = av2_out
    boxes = read_boxes(out)
    for log, stamps in SWEEPS.items():
        ann = _columns(SPLIT / log / "annotations.feather")
        for ts in stamps:
            file_rows = np.nonzero(ann["timestamp_ns"] == ts)[0]
            rows = np.nonzero(boxes.scene_id == f"{log}_{ts}")[0]
            assert len(rows) == len(file_rows) > 0 and list(boxes.box_index[rows]) == list(range(len(rows)))
            centre = np.stack([ann[c][file_rows] for c in ("tx_m", "ty_m", "tz_m")], 1)
            size = np.stack([ann[c][file_rows] for c in ("length_m", "width_m", "height_m")], 1)
            np.testing.assert_allclose(boxes.boxes[rows, :3], centre, atol=1e-3, rtol=0)
            np.testing.assert_allclose(boxes.boxes[rows, 3:6], size, atol=1e-3, rtol=0)
            quat = np.stack([ann[c][file_rows] for c in ("qw", "qx", "qy", "qz")], 1)
            assert np.abs(np.angle(np.exp(1j * (boxes.boxes[rows, 6] - _yaw(quat))))).max() < 1e-6  # stored as float32
            assert ((-np.pi <= boxes.boxes[rows, 6]) & (boxes.boxes[rows, 6] < np.pi)).all()
            assert list(boxes.track_id[rows]) == list(ann["track_uuid"][file_rows])
            assert list(boxes.label[rows]) == [CATEGORY_CLASS.get(c, c) for c in ann["category"][file_rows]]
            assert (boxes.difficulty[rows][~np.isin(boxes.label[rows], ["Car", "Pedestrian", "Cyclist"])] == -1).all()
    counts = Counter(boxes.label[np.char.startswith(boxes.scene_id.astype(str), PAIR)].tolist())
    # per sweep of the pair 44 REGULAR_VEHICLE, 15 PEDESTRIAN, 7 BICYCLE (the bike without a rider) and no rider
    assert counts["Car"] == 88 and counts["Pedestrian"] == 30 and counts["Cyclist"] == 0 and counts["BICYCLE"] == 14
    assert len(boxes) == 209


@needs_av2
def test_the_two_sweeps_of_7fab2350_share_81_track_ids(av2_out):
    out, _ = av2_out
    boxes = read_boxes(out)
    first, second = (set(boxes.track_id[boxes.scene_id == f"{PAIR}_{ts}"]) for ts in SWEEPS[PAIR])
    assert len(first) == len(second) == len(first & second) == 81
    assert not first & set(boxes.track_id[np.char.startswith(boxes.scene_id.astype(str), SINGLE)])


@needs_av2
def test_point_counts_match_the_files(av2_out):
    out, _ = av2_out
    boxes = read_boxes(out)
    for scene in _scenes(out):
        ann = _columns(SPLIT / scene.sequence_id / "annotations.feather")
        file_counts = ann["num_interior_pts"][ann["timestamp_ns"] == scene.timestamp_ns]
        rows = np.nonzero(boxes.scene_id == scene.scene_id)[0]
        ours = boxes.num_points[rows]
        np.testing.assert_array_equal(ours, count_points_in_boxes(scene.points[:, :3], boxes.boxes[rows]))
        low = count_points_in_boxes(scene.points[:, :3], boxes.boxes[rows], margin=-BOUNDARY_TOL_M)
        high = count_points_in_boxes(scene.points[:, :3], boxes.boxes[rows], margin=BOUNDARY_TOL_M)
        assert ((low <= file_counts) & (file_counts <= high)).all()
        assert ((low <= ours) & (ours <= high)).all()
        assert (file_counts > 0).sum() > 30


@needs_av2
def test_box_centres_lie_inside_the_sweep(av2_out):
    from scipy.spatial import ConvexHull

    out, _ = av2_out
    boxes = read_boxes(out)
    for scene in _scenes(out):
        rows = np.nonzero((boxes.scene_id == scene.scene_id) & (boxes.num_points > 0))[0]
        hull = ConvexHull(scene.points[:, :2].astype(np.float64))  # BEV hull of the sweep
        centres = np.c_[boxes.boxes[rows, :2], np.ones(len(rows))]
        assert (centres @ hull.equations.T <= 1e-9).all()
        low, high = scene.points[:, 2].min(), scene.points[:, 2].max()
        assert ((low <= boxes.boxes[rows, 2]) & (boxes.boxes[rows, 2] <= high)).all()
        # the boxes' points are what the sweep holds: mirrored boxes (y -> -y) would miss most of them
        mirrored = boxes.boxes[rows].copy()
        mirrored[:, 1] *= -1
        mirrored[:, 6] *= -1
        assert count_points_in_boxes(scene.points, mirrored).sum() < 0.5 * boxes.num_points[rows].sum()


def test_difficulty_rule():
    labels = np.array(["Car", "Car", "Car", "Car", "Pedestrian", "BUS", "Cyclist"], dtype=object)
    points = np.array([60, 60, 20, 4, 6, 500, 15])
    distance = np.array([10.0, 35.0, 45.0, 5.0, 80.0, 5.0, 49.9])
    assert av2_difficulty(labels, points, distance).tolist() == [0, 1, 1, -1, 2, -1, 1]


@needs_av2
def test_rerun_is_skipped(av2_out):
    out, _ = av2_out
    before = _tree_digest(out)
    summary = ingest_av2(SPLIT, out, Av2IngestConfig(per_shard=2))
    assert summary["skipped"] is True and summary["scenes"] == 3
    assert _tree_digest(out) == before


@needs_av2
def test_log_folders_and_a_log_list_select_logs(av2_out, tmp_path):
    out, _ = av2_out
    both = tmp_path / "both"
    result = _ingest(str(SPLIT / SINGLE), str(SPLIT / PAIR), "--out", str(both), "--per-shard", "2")
    assert result.exit_code == 0, result.output
    parquet = {k: v for k, v in _tree_digest(out).items() if k.endswith(".parquet")}
    assert {k: v for k, v in _tree_digest(both).items() if k.endswith(".parquet")} == parquet  # same logs, same dataset
    listed = tmp_path / "logs.txt"
    listed.write_text(f"# the single sweep\n\n{SINGLE}\n")
    one = tmp_path / "one"
    result = _ingest(str(SPLIT), "--logs", str(listed), "--out", str(one))
    assert result.exit_code == 0, result.output
    assert [s.scene_id for s in _scenes(one)] == [f"{SINGLE}_{SWEEPS[SINGLE][0]}"]


@needs_av2
def test_other_feather_compressions_read_the_same(av2_out, tmp_path):
    out, _ = av2_out
    root = _copy(tmp_path)
    sweep = root / SINGLE / "sensors" / "lidar" / f"{SWEEPS[SINGLE][0]}.feather"
    feather.write_feather(feather.read_table(str(sweep)), str(sweep), compression="uncompressed")
    for name in ("annotations.feather", "city_SE3_egovehicle.feather"):
        feather.write_feather(feather.read_table(str(root / PAIR / name)), str(root / PAIR / name), compression="zstd")
    again = tmp_path / "again"
    ingest_av2(root, again, Av2IngestConfig(per_shard=2))
    parquet = {k: v for k, v in _tree_digest(out).items() if k.endswith(".parquet")}
    assert {k: v for k, v in _tree_digest(again).items() if k.endswith(".parquet")} == parquet


@needs_av2
def test_the_pair_is_one_sequence_with_its_track_ids(av2_out, tmp_path):
    """refine-temporal links the two sweeps of the pair: boxes with one track_uuid share one track."""
    from ss3dctl.engine.shards import read_table
    from ss3dctl.engine.tables_step import write_tables
    from ss3dctl.steps.refine_temporal import RefineConfig, collect_points, refine_temporal
    from ss3dctl.tables.bank import bank_to_table
    from ss3dctl.tables.common import SOURCE_PSEUDO, SOURCE_SPARSE

    out, _ = av2_out
    boxes = read_boxes(out)
    clouds = {s.scene_id: s.points for s in _scenes(out)}
    rows = np.nonzero(np.isin(boxes.label, ["Car", "Pedestrian", "Cyclist"]) & np.char.startswith(boxes.scene_id.astype(str), PAIR))[0]
    first = boxes.scene_id[rows] == f"{PAIR}_{SWEEPS[PAIR][0]}"
    ids = [f"{boxes.scene_id[i]}/{boxes.box_index[i]}/r0" for i in rows]
    source = np.where(first & (np.arange(len(rows)) % 3 == 0), SOURCE_SPARSE, SOURCE_PSEUDO)  # some annotated, most mined
    bank = bank_to_table(ids, boxes.scene_id[rows], boxes.label[rows], boxes.boxes[rows], list(source), round_added=0,
                         score=0.9, num_points=boxes.num_points[rows], difficulty=-1,
                         points=collect_points(clouds, boxes.scene_id[rows], boxes.boxes[rows]))
    write_tables(tmp_path / "bank", "mine", [{"bank": bank}], round_=1)
    summary = refine_temporal(out, tmp_path / "bank", tmp_path / "refined", RefineConfig(round=1, motion="none"))
    table = read_table(tmp_path / "refined", "refinement")
    track_of = dict(zip(table.column("instance_id").to_pylist(), table.column("track_id").to_pylist()))
    uuid_of = {iid: boxes.track_id[i] for iid, i in zip(ids, rows)}
    groups: dict[str, set] = {}
    for iid, track in track_of.items():
        groups.setdefault(track, set()).add(uuid_of[iid])
    assert all(len(u) == 1 for u in groups.values())  # no track mixes two objects
    by_uuid: dict[str, set] = {}
    for iid, track in track_of.items():
        by_uuid.setdefault(uuid_of[iid], set()).add(track)
    assert len(by_uuid) == 59 and all(len(t) == 1 for t in by_uuid.values())  # every object is one track
    assert summary["tracks"] == 59 and summary["longest_track"] == 2 and summary["tracks_longer_than_one"] == 59
    assert set(table.column("sequence_id").to_pylist()) == {PAIR}


@needs_av2
def test_round_trip_through_export_kitti(av2_out, tmp_path):
    out, _ = av2_out
    kitti = tmp_path / "kitti"
    result = CliRunner().invoke(main, ["-q", "export", "kitti", str(out), "--out", str(kitti), "--fov", "all", "--val-fraction", "0"])
    assert result.exit_code == 0, result.output
    result = CliRunner().invoke(main, ["-q", "ingest", "kitti", str(kitti), "--out", str(tmp_path / "back")])
    assert result.exit_code == 0, result.output
    names = dict(line.split() for line in (kitti / "scene_ids.txt").read_text().splitlines())
    ours, back = read_boxes(out), read_boxes(tmp_path / "back")
    compared = 0
    for name, scene_id in names.items():
        a = ours.take(np.nonzero(ours.scene_id == scene_id)[0])
        b = back.take(np.nonzero(back.scene_id == name)[0])
        assert list(b.label) == list(a.label)
        # label_2 holds 2 decimals: centres within 1 cm (rounded in the camera frame), sizes 5 mm, heading 0.005 rad
        np.testing.assert_allclose(b.boxes[:, :3], a.boxes[:, :3], atol=0.01)
        np.testing.assert_allclose(b.boxes[:, 3:6], a.boxes[:, 3:6], atol=0.0051)
        assert np.abs(np.angle(np.exp(1j * (b.boxes[:, 6] - a.boxes[:, 6])))).max() < 0.0051
        compared += len(a)
    assert compared == 209
    scenes = {s.scene_id: s for s in _scenes(out)}
    for s in _scenes(tmp_path / "back"):
        np.testing.assert_array_equal(s.points, scenes[names[s.scene_id]].points)


# ---------------------------------------------------------------- copies to alter


def _copy(tmp_path: Path) -> Path:
    root = tmp_path / "val"
    shutil.copytree(SPLIT, root)
    for p in root.rglob("*"):
        p.chmod(0o755 if p.is_dir() else 0o644)
    return root


def _rewrite(path: Path, edit) -> None:
    """Write ``edit(table)`` back to the Feather file ``path``."""
    feather.write_feather(edit(feather.read_table(str(path))), str(path))


def _drop_rows(path: Path, timestamp_ns: int) -> None:
    _rewrite(path, lambda t: t.filter(pc.not_equal(t.column("timestamp_ns"), timestamp_ns)))


def _set(table: pa.Table, name: str, row: int, value, kind=None) -> pa.Table:
    values = table.column(name).to_pylist()
    values[row] = value
    return table.set_column(table.column_names.index(name), name, pa.array(values, kind or table.schema.field(name).type))


def _row_of(path: Path, timestamp_ns: int) -> int:
    return int(np.nonzero(_columns(path)["timestamp_ns"] == timestamp_ns)[0][0])


# ---------------------------------------------------------------- unlabeled sweeps


@needs_av2
def test_a_sweep_without_annotations_is_refused_unless_kept(tmp_path):
    from helpers import predictions_table, write_predictions

    from ss3dctl.engine.shards import read_table
    from ss3dctl.eval.ap import evaluate
    from ss3dctl.eval.entry import evaluate_dataset, frames_from_tables, ground_truth_table
    from ss3dctl.steps.sparsify import SparsifyConfig, sparsify

    root = _copy(tmp_path)
    ts = SWEEPS[PAIR][1]
    _drop_rows(root / PAIR / "annotations.feather", ts)
    out = tmp_path / "out"
    _assert_refused(_ingest(str(root), "--out", str(out)), out,
                    f"{PAIR}/annotations.feather: no cuboid for sweep {ts} (1 of 2 sweeps unlabeled", "--keep-unlabeled")

    result = _ingest(str(root), "--out", str(out), "--keep-unlabeled")
    assert result.exit_code == 0, result.output
    unlabeled = f"{PAIR}_{ts}"
    assert [s.scene_id for s in _scenes(out)] == [f"{PAIR}_{SWEEPS[PAIR][0]}", unlabeled, f"{SINGLE}_{SWEEPS[SINGLE][0]}"]
    boxes = read_boxes(out)
    assert unlabeled not in set(boxes.scene_id) and len(boxes) == 209 - 81
    assert scenes_without_labels(out) == {unlabeled}
    assert "unlabeled_scenes: 1" in CliRunner().invoke(main, ["ingest", "av2", str(root), "--out", str(out), "--keep-unlabeled"]).output

    # sparsify keeps it unlabeled at any labeled fraction; evaluation leaves it (and what is detected there) out
    sparse = tmp_path / "sparse"
    summary = sparsify(out, sparse, SparsifyConfig(labeled_fraction=1.0))
    assert summary["labeled_scenes"] == 2 and summary["unlabeled_scenes"] == 1 and summary["scenes_without_labels"] == 1
    cars = boxes.take(np.nonzero(boxes.label == "Car")[0])
    perfect = predictions_table(cars.scene_id, cars.label, cars.boxes, np.full(len(cars), 0.9))
    spurious = predictions_table([unlabeled] * 3, ["Car"] * 3, cars.boxes[:3], np.full(3, 0.95))
    clean = _car_ap(evaluate_dataset(out, write_predictions(tmp_path / "clean", [perfect])))
    preds = write_predictions(tmp_path / "pred", [perfect, spurious])
    assert clean > 70.0  # the devkit's cap with fewer than 41 cars: 31 moderate cars give 77.5
    for dataset in (out, sparse):
        assert _car_ap(evaluate_dataset(dataset, preds)) == clean
    # scored as an empty scene instead, its detections would be false alarms
    everything = [s.scene_id for s in _scenes(out)]
    gt_frames, pred_frames = frames_from_tables(ground_truth_table(out), read_table(preds, "predictions"), scene_ids=everything)
    assert _car_ap(evaluate(gt_frames, pred_frames)) < clean - 1.0


def _car_ap(results: dict) -> float:
    """Car 3D AP (R40, moderate) of an evaluation result."""
    return results["Car"]["3d"]["R40"]["moderate"]


@needs_av2
def test_a_log_without_annotations_is_refused_unless_kept(tmp_path):
    root = _copy(tmp_path)
    (root / SINGLE / "annotations.feather").unlink()
    out = tmp_path / "out"
    _assert_refused(_ingest(str(root), "--out", str(out)), out, f"{SINGLE}/annotations.feather: no such file", "--keep-unlabeled")
    result = _ingest(str(root), "--out", str(out), "--keep-unlabeled")
    assert result.exit_code == 0, result.output
    assert scenes_without_labels(out) == {f"{SINGLE}_{SWEEPS[SINGLE][0]}"} and len(read_boxes(out)) == 162


# ---------------------------------------------------------------- bad input


def _missing_annotations_column(root: Path) -> str:
    _rewrite(root / PAIR / "annotations.feather", lambda t: t.drop_columns(["tz_m", "qw"]))
    return f"{PAIR}/annotations.feather: lacks column(s) qw, tz_m"  # in the order of the format


def _missing_sweep_column(root: Path) -> str:
    path = root / SINGLE / "sensors" / "lidar" / f"{SWEEPS[SINGLE][0]}.feather"
    _rewrite(path, lambda t: t.drop_columns(["intensity"]))
    return f"{path.name}: lacks column(s) intensity"


def _missing_pose_column(root: Path) -> str:
    _rewrite(root / PAIR / "city_SE3_egovehicle.feather", lambda t: t.drop_columns(["ty_m"]))
    return f"{PAIR}/city_SE3_egovehicle.feather: lacks column(s) ty_m"


def _mistyped_column(root: Path) -> str:
    _rewrite(root / PAIR / "annotations.feather", lambda t: t.set_column(t.column_names.index("length_m"), "length_m",
                                                                         pc.cast(t.column("length_m"), pa.string())))
    return "annotations.feather: column 'length_m' is string, expected a number"


def _null_value(root: Path) -> str:
    path = root / PAIR / "annotations.feather"
    _rewrite(path, lambda t: _set(t, "category", 5, None))
    return "annotations.feather: row 5: column 'category' is empty (null)"


def _corrupt_annotations(root: Path) -> str:
    path = root / PAIR / "annotations.feather"
    path.write_bytes(path.read_bytes()[:1000])
    return f"{PAIR}/annotations.feather: unreadable Feather file"


def _feather_v1(root: Path) -> str:
    path = root / SINGLE / "city_SE3_egovehicle.feather"
    with warnings.catch_warnings():  # pyarrow deprecates writing v1
        warnings.simplefilter("ignore", DeprecationWarning)
        feather.write_feather(feather.read_table(str(path)).combine_chunks(), str(path), version=1)
    return f"{SINGLE}/city_SE3_egovehicle.feather: unreadable Feather file"


def _corrupt_sweep(root: Path) -> str:
    path = root / PAIR / "sensors" / "lidar" / f"{SWEEPS[PAIR][1]}.feather"
    path.write_bytes(b"not a feather file at all")
    return f"{path.name}: unreadable Feather file"


def _empty_sweep(root: Path) -> str:
    path = root / PAIR / "sensors" / "lidar" / f"{SWEEPS[PAIR][1]}.feather"
    _rewrite(path, lambda t: t.slice(0, 0))
    return f"{path.name}: empty scene (no points)"


def _missing_pose(root: Path) -> str:
    ts = SWEEPS[SINGLE][0]
    _drop_rows(root / SINGLE / "city_SE3_egovehicle.feather", ts)
    return f"{SINGLE}/city_SE3_egovehicle.feather: no pose for sweep {ts} (sensors/lidar/{ts}.feather)"


def _two_poses(root: Path) -> str:
    path = root / SINGLE / "city_SE3_egovehicle.feather"
    row = _row_of(path, SWEEPS[SINGLE][0])
    _rewrite(path, lambda t: pa.concat_tables([t, t.slice(row, 1)]))
    return f"city_SE3_egovehicle.feather: rows {row} and {feather.read_table(str(path)).num_rows - 1} are both the pose of timestamp"


def _pose_not_rigid(root: Path) -> str:
    path = root / PAIR / "city_SE3_egovehicle.feather"
    row = _row_of(path, SWEEPS[PAIR][1])
    _rewrite(path, lambda t: _set(t, "qw", row, 1.5))
    return f"city_SE3_egovehicle.feather: row {row}: quaternion qw, qx, qy, qz is not a unit quaternion"


def _box_quaternion(root: Path) -> str:
    path = root / PAIR / "annotations.feather"
    row = _row_of(path, SWEEPS[PAIR][0])
    _rewrite(path, lambda t: _set(t, "qz", row, 3.0))
    return f"annotations.feather: row {row}: quaternion qw, qx, qy, qz is not a unit quaternion"


def _non_positive_size(root: Path) -> str:
    path = root / SINGLE / "annotations.feather"
    row = _row_of(path, SWEEPS[SINGLE][0]) + 4
    _rewrite(path, lambda t: _set(t, "width_m", row, 0.0))
    return f"annotations.feather: row {row}: non-positive length_m, width_m or height_m"


def _nan_centre(root: Path) -> str:
    path = root / SINGLE / "annotations.feather"
    row = _row_of(path, SWEEPS[SINGLE][0]) + 2
    _rewrite(path, lambda t: _set(t, "tx_m", row, float("nan")))
    return f"annotations.feather: row {row}: box centre or size is not finite"


def _intensity_out_of_range(root: Path) -> str:
    path = root / PAIR / "sensors" / "lidar" / f"{SWEEPS[PAIR][1]}.feather"
    _rewrite(path, lambda t: _set(t, "intensity", 10, 300.0, pa.float32()))
    return f"{path.name}: intensity outside 0-255"


def _nan_point(root: Path) -> str:
    path = root / PAIR / "sensors" / "lidar" / f"{SWEEPS[PAIR][1]}.feather"
    _rewrite(path, lambda t: _set(t, "y", 1234, float("nan")))
    return f"{path.name}: NaN or infinite point coordinates (point 1234"


def _sweep_name(root: Path) -> str:
    lidar = root / SINGLE / "sensors" / "lidar"
    shutil.copy(lidar / f"{SWEEPS[SINGLE][0]}.feather", lidar / "latest.feather")
    return "latest.feather: file name is not a timestamp in ns"


def _stray_folder(root: Path) -> str:
    (root / "notes").mkdir()
    return "notes: no sensors/lidar folder, so not an Argoverse 2 log"


def _category_name(root: Path) -> str:
    path = root / PAIR / "annotations.feather"
    row = _row_of(path, SWEEPS[PAIR][0])
    _rewrite(path, lambda t: _set(t, "category", row, "BOX TRUCK\nCar 0 0"))  # would split a KITTI label line
    return "annotations.feather: category 'BOX TRUCK\\nCar 0 0' is not"


def _log_name(root: Path) -> str:
    (root / SINGLE).rename(root / f"{SINGLE} copy")
    return f"{SINGLE} copy/sensors/lidar/"


BAD_INPUTS = {
    "annotations-missing-column": _missing_annotations_column,
    "sweep-missing-column": _missing_sweep_column,
    "poses-missing-column": _missing_pose_column,
    "mistyped-column": _mistyped_column,
    "null-value": _null_value,
    "corrupt-annotations": _corrupt_annotations,
    "corrupt-sweep": _corrupt_sweep,
    "feather-v1": _feather_v1,
    "empty-sweep": _empty_sweep,
    "category-name": _category_name,
    "log-folder-name": _log_name,
    "missing-pose": _missing_pose,
    "two-poses": _two_poses,
    "pose-not-rigid": _pose_not_rigid,
    "box-quaternion": _box_quaternion,
    "non-positive-size": _non_positive_size,
    "nan-centre": _nan_centre,
    "intensity-out-of-range": _intensity_out_of_range,
    "nan-point": _nan_point,
    "sweep-name": _sweep_name,
    "stray-folder": _stray_folder,
}


@needs_av2
@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
def test_bad_input_is_one_line_exit_2_nothing_written(tmp_path, case):
    root = _copy(tmp_path)
    expected = BAD_INPUTS[case](root)
    out = tmp_path / "out"
    _assert_refused(_ingest(str(root), "--out", str(out), "--per-shard", "1"), out, expected)


@needs_av2
@pytest.mark.parametrize("case", ["intensity-out-of-range", "missing-pose", "corrupt-annotations"])
def test_bad_input_keeps_earlier_output(av2_out, tmp_path, case):
    """A rerun on altered logs fails (at planning or while loading a sweep) and leaves the finished output as it was."""
    root = _copy(tmp_path)
    out = tmp_path / "out"
    shutil.copytree(av2_out[0], out)  # what an earlier run of these logs wrote
    assert ingest_av2(root, out, Av2IngestConfig(per_shard=2))["skipped"] is True
    before = _tree_digest(out)
    expected = BAD_INPUTS[case](root)
    with pytest.raises(InputError) as info:
        ingest_av2(root, out, Av2IngestConfig(per_shard=2))
    assert expected in str(info.value) and "\n" not in str(info.value)
    assert _tree_digest(out) == before


@pytest.mark.parametrize("layout", ["empty", "splits", "missing"])
def test_not_an_av2_folder(tmp_path, layout):
    root = tmp_path / "av2"
    if layout == "empty":
        root.mkdir()
        expected = "not an Argoverse 2 split or log folder"
    elif layout == "splits":
        (root / "val" / "log-a" / "sensors" / "lidar").mkdir(parents=True)
        expected = "holds the splits val; pass split folders"
    else:
        expected = "no such Argoverse 2 split or log folder"
    out = tmp_path / "out"
    _assert_refused(_ingest(str(root), "--out", str(out)), out, expected)


@needs_av2
def test_one_log_id_in_two_places_is_refused(tmp_path):
    other = tmp_path / "elsewhere" / SINGLE
    shutil.copytree(SPLIT / SINGLE, other)
    out = tmp_path / "out"
    _assert_refused(_ingest(str(SPLIT), str(other), "--out", str(out)), out, f"elsewhere/{SINGLE}: log {SINGLE} is also", "give each log once")
    result = _ingest(str(SPLIT), str(SPLIT / SINGLE), "--out", str(out))  # the same folder twice is one log
    assert result.exit_code == 0 and len(_scenes(out)) == 3, result.output


@needs_av2
def test_a_log_list_naming_an_absent_log(tmp_path):
    listed = tmp_path / "logs.txt"
    listed.write_text(f"{SINGLE}\n0000-not-here\n")
    out = tmp_path / "out"
    _assert_refused(_ingest(str(SPLIT), "--logs", str(listed), "--out", str(out)), out,
                    "logs.txt:2: log '0000-not-here' is in none of the given folders")
    listed.write_text(f"{SINGLE}\n{SINGLE}\n")
    _assert_refused(_ingest(str(SPLIT), "--logs", str(listed), "--out", str(out)), out, f"logs.txt:2: log '{SINGLE}' already listed on line 1")
