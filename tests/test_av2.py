"""Argoverse 2 ingest on the real samples: frames, labels, point counts, tracks, KITTI round trip, bad input."""

from __future__ import annotations

import json
import shutil
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from ss3dctl.tables.dataset import read_boxes, read_scenes
from ss3dctl.datasets.av2 import CATEGORY_CLASS, av2_difficulty, ingest_av2, quaternion_matrix
from ss3dctl.errors import InputError
from ss3dctl.geometry.inside import count_points_in_boxes
from ss3dctl.engine.progress import set_quiet
from ss3dctl.engine.shards import list_shards

AV2 = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "argoverse2-sensor-samples"
PAIR = "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"  # two sweeps 0.1 s apart sharing all 81 track ids
SINGLE = "adcf7d18-0510-35b0-a2fa-b4cea13a6d76"
# Points within this distance of a box face may fall on either side of it after float32 rounding:
# our count must lie between the counts of the box shrunk and grown by it (on the samples it is exact).
BOUNDARY_TOL_M = 1e-3

needs_av2 = pytest.mark.skipif(not AV2.is_dir(), reason=f"Argoverse 2 samples not found at {AV2}")


@pytest.fixture(autouse=True)
def _quiet():
    set_quiet(True)
    yield
    set_quiet(False)


@pytest.fixture(scope="module")
def av2_out(tmp_path_factory):
    if not AV2.is_dir():
        pytest.skip(f"Argoverse 2 samples not found at {AV2}")
    set_quiet(True)
    out = tmp_path_factory.mktemp("av2") / "data"
    summary = ingest_av2(AV2, out, per_shard=2)
    return out, summary


def _label_files():
    return sorted(AV2.glob("*/labels/*.json"))


def _scene_id(label_file: Path) -> str:
    return f"{label_file.parent.parent.name}_{label_file.stem}"


# ---------------------------------------------------------------- the samples


@needs_av2
def test_scenes_keep_sequence_order_poses_and_points(av2_out):
    out, summary = av2_out
    scenes = [s for p in list_shards(out, "scenes") for s in read_scenes(p)]
    assert [s.scene_id for s in scenes] == [_scene_id(f) for f in _label_files()]
    assert summary["scenes"] == 3 and summary["logs"] == 2 and summary["shards"] == 2
    pair = [s for s in scenes if s.sequence_id == PAIR]
    assert [s.frame_index for s in pair] == [0, 1]
    assert pair[0].timestamp_ns < pair[1].timestamp_ns and pair[1].timestamp_ns - pair[0].timestamp_ns == 100_196_000
    for scene in scenes:
        log = AV2 / scene.sequence_id
        raw = np.fromfile(log / "lidar" / f"{scene.timestamp_ns}.bin", "<f4").reshape(-1, 4)
        np.testing.assert_array_equal(scene.points[:, :3], raw[:, :3])
        np.testing.assert_allclose(scene.points[:, 3], raw[:, 3] / 255.0, rtol=1e-6)
        assert scene.points[:, 3].max() <= 1.0 and raw[:, 3].max() > 1.0
        pose = json.loads((log / "poses.json").read_text())[str(scene.timestamp_ns)]["city_SE3_egovehicle"]
        rot = scene.ego_pose[:3, :3]
        np.testing.assert_allclose(rot, quaternion_matrix(pose["qw"], pose["qx"], pose["qy"], pose["qz"]), atol=1e-12)
        np.testing.assert_allclose(scene.ego_pose[:3, 3], [pose["tx_m"], pose["ty_m"], pose["tz_m"]])
        np.testing.assert_allclose(rot.T @ rot, np.eye(3), atol=1e-9)


@needs_av2
def test_boxes_follow_the_label_files(av2_out):
    out, _ = av2_out
    boxes = read_boxes(out)
    for label_file in _label_files():
        cuboids = json.loads(label_file.read_text())["cuboids"]
        rows = np.nonzero(boxes.scene_id == _scene_id(label_file))[0]
        assert len(rows) == len(cuboids) and list(boxes.box_index[rows]) == list(range(len(cuboids)))
        for i, c in zip(rows, cuboids):
            assert boxes.label[i] == CATEGORY_CLASS.get(c["category"], c["category"])
            assert boxes.track_id[i] == c["track_uuid"]
            np.testing.assert_allclose(boxes.boxes[i, :6], [*c["center_xyz_m"], *c["lwh_m"]], atol=1e-5)
            assert abs(np.angle(np.exp(1j * (boxes.boxes[i, 6] - c["yaw_rad"])))) < 1e-6
            if boxes.label[i] not in ("Car", "Pedestrian", "Cyclist"):
                assert boxes.difficulty[i] == -1
    pair = boxes.label[np.char.startswith(boxes.scene_id.astype(str), PAIR)]
    counts = Counter(pair.tolist())
    # SOURCES.md: per sweep 44 REGULAR_VEHICLE, 15 PEDESTRIAN; BICYCLE is the bike without a rider.
    assert counts["Car"] == 88 and counts["Pedestrian"] == 30 and counts["Cyclist"] == 0 and counts["BICYCLE"] == 14


@needs_av2
def test_point_counts_match_the_files(av2_out):
    out, _ = av2_out
    boxes = read_boxes(out)
    for label_file in _label_files():
        scene = next(s for p in list_shards(out, "scenes") for s in read_scenes(p) if s.scene_id == _scene_id(label_file))
        file_counts = np.array([c["num_interior_pts"] for c in json.loads(label_file.read_text())["cuboids"]])
        rows = np.nonzero(boxes.scene_id == scene.scene_id)[0]
        ours = boxes.num_points[rows]
        np.testing.assert_array_equal(ours, count_points_in_boxes(scene.points[:, :3], boxes.boxes[rows]))
        low = count_points_in_boxes(scene.points[:, :3], boxes.boxes[rows], margin=-BOUNDARY_TOL_M)
        high = count_points_in_boxes(scene.points[:, :3], boxes.boxes[rows], margin=BOUNDARY_TOL_M)
        assert ((low <= file_counts) & (file_counts <= high)).all()
        assert ((low <= ours) & (ours <= high)).all()
        assert (file_counts > 0).sum() > 30 and np.abs(ours - file_counts).max() <= np.max(high - low)


@needs_av2
def test_box_centres_lie_inside_the_sweep(av2_out):
    from scipy.spatial import ConvexHull

    out, _ = av2_out
    boxes = read_boxes(out)
    for path in list_shards(out, "scenes"):
        for scene in read_scenes(path):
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
    before = {p: p.read_bytes() for p in out.rglob("*.parquet")}
    summary = ingest_av2(AV2, out, per_shard=2)
    assert summary["skipped"] is True and summary["scenes"] == 3
    assert {p: p.read_bytes() for p in out.rglob("*.parquet")} == before


@needs_av2
def test_the_pair_is_one_sequence_with_its_track_ids(av2_out, tmp_path):
    """refine-temporal links the two sweeps of the pair: boxes with one track_uuid share one track."""
    from ss3dctl.tables.bank import bank_to_table
    from ss3dctl.tables.common import SOURCE_PSEUDO, SOURCE_SPARSE
    from ss3dctl.engine.shards import StepOutput, read_table
    from ss3dctl.steps.refine_temporal import RefineConfig, collect_points, refine_temporal

    out, _ = av2_out
    boxes = read_boxes(out)
    clouds = {s.scene_id: s.points for p in list_shards(out, "scenes") for s in read_scenes(p)}
    rows = np.nonzero(np.isin(boxes.label, ["Car", "Pedestrian", "Cyclist"]) & np.char.startswith(boxes.scene_id.astype(str), PAIR))[0]
    first = boxes.scene_id[rows] == f"{PAIR}_{min(int(s.split('_')[1]) for s in boxes.scene_id[rows])}"
    ids = [f"{boxes.scene_id[i]}/{boxes.box_index[i]}/r0" for i in rows]
    source = np.where(first & (np.arange(len(rows)) % 3 == 0), SOURCE_SPARSE, SOURCE_PSEUDO)  # some annotated, most mined
    bank = bank_to_table(ids, boxes.scene_id[rows], boxes.label[rows], boxes.boxes[rows], list(source), round_added=0,
                         score=0.9, num_points=boxes.num_points[rows], difficulty=-1,
                         points=collect_points(clouds, boxes.scene_id[rows], boxes.boxes[rows]))
    with StepOutput(tmp_path / "bank", "mine", round_=1) as step:
        step.write("bank", 0, bank)
        step.finish()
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
    from click.testing import CliRunner

    from ss3dctl.cli import main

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
    scenes = {s.scene_id: s for p in list_shards(out, "scenes") for s in read_scenes(p)}
    for s in (s for p in list_shards(tmp_path / "back", "scenes") for s in read_scenes(p)):
        np.testing.assert_array_equal(s.points, scenes[names[s.scene_id]].points)


# ---------------------------------------------------------------- bad input


def _copy(tmp_path: Path) -> Path:
    root = tmp_path / "av2"
    shutil.copytree(AV2, root)
    for p in root.rglob("*"):
        p.chmod(0o755 if p.is_dir() else 0o644)
    return root


def _edit_json(path: Path, edit) -> None:
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data))


def _second_label(root: Path) -> Path:
    return sorted((root / PAIR / "labels").glob("*.json"))[1]


def _missing_field(root: Path) -> str:
    path = _second_label(root)
    _edit_json(path, lambda d: d["cuboids"][3].pop("lwh_m"))
    return f"{path.name}: cuboid 3 lacks field(s) lwh_m"


def _missing_yaw(root: Path) -> str:
    path = _second_label(root)

    def edit(d):
        d["cuboids"][0].pop("quat_wxyz")
        d["cuboids"][0].pop("yaw_rad")
    _edit_json(path, edit)
    return f"{path.name}: cuboid 0: cuboid lacks its yaw"


def _not_rigid(root: Path) -> str:
    path = root / PAIR / "poses.json"
    key = sorted(json.loads(path.read_text()))[1]
    _edit_json(path, lambda d: d[key]["city_SE3_egovehicle"].update(qw=1.5))
    return f"poses.json: pose {key} is not a rigid transform: rotation is not orthonormal (R^T R != I)"


def _missing_pose(root: Path) -> str:
    path = root / SINGLE / "poses.json"
    key = next(iter(json.loads(path.read_text())))
    _edit_json(path, lambda d: d.pop(key))
    return f"poses.json: no pose for sweep {key}.bin"


def _out_of_order(root: Path) -> str:
    path = _second_label(root)
    _edit_json(path, lambda d: d.update(timestamp_ns=d["timestamp_ns"] - 200_000_000))
    return "(frames out of order)"


def _missing_label(root: Path) -> str:
    path = _second_label(root)
    path.unlink()
    return f"{path.name}: no such label file"


def _yaw_disagrees(root: Path) -> str:
    path = _second_label(root)
    _edit_json(path, lambda d: d["cuboids"][5].update(yaw_rad=d["cuboids"][5]["yaw_rad"] + 0.3))
    return "disagrees with 'quat_wxyz'"


def _category_name(root: Path) -> str:
    path = _second_label(root)
    _edit_json(path, lambda d: d["cuboids"][2].update(category="BOX TRUCK\nCar 0 0"))  # would split a KITTI label line
    return f"{path.name}: cuboid 2: category 'BOX TRUCK\\nCar 0 0' is not a valid name"


def _log_name(root: Path) -> str:
    (root / SINGLE).rename(root / f"{SINGLE} copy")
    return f"{SINGLE} copy/lidar/"


BAD_INPUTS = {
    "category-name": _category_name,
    "log-folder-name": _log_name,
    "missing-field": _missing_field,
    "missing-yaw": _missing_yaw,
    "pose-not-rigid": _not_rigid,
    "missing-pose": _missing_pose,
    "frames-out-of-order": _out_of_order,
    "missing-label": _missing_label,
    "yaw-disagrees": _yaw_disagrees,
}


@needs_av2
@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
def test_bad_input_is_one_line_exit_2_nothing_written(tmp_path, case):
    from click.testing import CliRunner

    from ss3dctl.cli import main

    root = _copy(tmp_path)
    expected = BAD_INPUTS[case](root)
    out = tmp_path / "out"
    result = CliRunner().invoke(main, ["-q", "ingest", "av2", str(root), "--out", str(out), "--per-shard", "1"])
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and expected in lines[0], result.output
    assert not out.exists()


@needs_av2
def test_bad_points_are_refused(tmp_path):
    root = _copy(tmp_path)
    path = sorted((root / SINGLE / "lidar").glob("*.bin"))[0]
    points = np.fromfile(path, "<f4").reshape(-1, 4)
    points[10, 3] = 300.0
    points.tofile(path)
    with pytest.raises(InputError, match=r"315973157959879000\.bin: intensity outside 0-255"):
        ingest_av2(root, tmp_path / "out", per_shard=1)
    assert not (tmp_path / "out").exists()


def test_not_an_av2_root(tmp_path):
    with pytest.raises(InputError, match="not an Argoverse 2 root"):
        ingest_av2(tmp_path, tmp_path / "out")
    assert not (tmp_path / "out").exists()
