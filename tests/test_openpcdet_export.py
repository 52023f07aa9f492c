"""export kitti, read back as OpenPCDet's KITTI preparation would, on real, synthetic and composed scenes.

The reader below is written from the KITTI devkit's documented label format (readme.txt of the
object devkit: 15 values a line, ``type truncated occluded alpha bbox(4) dimensions(h w l)
location(x y z) rotation_y``) and OpenPCDet's documented KITTI layout (``ImageSets/{train,val,
test}.txt``; ``training/`` for train and val, ``testing/`` for test, each with ``velodyne``,
``calib``, ``image_2``, ``label_2``; calib read by line position: P2 on line 3, R0_rect on line 5,
Tr_velo_to_cam on line 6; DontCare lines after the objects). It does not use ss3dctl's readers,
so it checks the export against the format, not against itself.

Two difficulty rules are recomputed from the written fields: the devkit evaluation's
(``clean_data``: height > 40 / 25 / 25 px) which ss3dctl's table follows, and OpenPCDet's info
builder's (``get_kitti_obj_level``: ``y2 - y1 + 1 >= 40 / 25 / 25``); they differ only for 2D boxes
between 39 and 40 (or 24 and 25) px high.
"""

from __future__ import annotations

import math
import os
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from ss3dctl.tables.dataset import read_boxes
from ss3dctl.kitti.interop import EMPTY_SCENE_LINE, ExportConfig, export_kitti, import_kitti_predictions
from ss3dctl.engine.progress import set_quiet

CLASSES = ("Car", "Pedestrian", "Cyclist")
WIDTH, HEIGHT = 1242, 375
MIN_HEIGHT, MAX_OCCLUSION, MAX_TRUNCATION = (40, 25, 25), (0, 1, 2), (0.15, 0.30, 0.50)


@pytest.fixture(autouse=True)
def _quiet():
    set_quiet(True)


# ---------------------------------------------------------------- an independent KITTI reader


@dataclass
class Obj:
    name: str
    truncated: float
    occluded: int
    alpha: float
    bbox: np.ndarray  # left, top, right, bottom
    hwl: np.ndarray
    xyz: np.ndarray  # bottom centre, rectified camera
    ry: float

    @property
    def is_placeholder(self) -> bool:
        return self.name == "DontCare" and not self.bbox.any() and self.xyz[0] == -1000


def read_label_file(path: Path) -> list[Obj]:
    objs = []
    for line in path.read_text().splitlines():
        v = line.split()
        assert len(v) == 15, f"{path}: {len(v)} values in '{line}'"
        nums = [float(x) for x in v[1:]]
        assert float(v[2]) == int(v[2]), f"{path}: occluded '{v[2]}' is not an integer"
        objs.append(Obj(v[0], nums[0], int(nums[1]), nums[2], np.array(nums[3:7]), np.array(nums[7:10]), np.array(nums[10:13]), nums[13]))
    return objs


def devkit_difficulty(o: Obj) -> int:
    if o.name not in CLASSES:
        return -1
    height = o.bbox[3] - o.bbox[1]
    for level in range(3):
        if height > MIN_HEIGHT[level] and o.occluded <= MAX_OCCLUSION[level] and o.truncated <= MAX_TRUNCATION[level]:
            return level
    return -1


def openpcdet_level(o: Obj) -> int:
    if o.name not in CLASSES:
        return -1
    height = o.bbox[3] - o.bbox[1] + 1
    for level in range(3):
        if height >= MIN_HEIGHT[level] and o.occluded <= MAX_OCCLUSION[level] and o.truncated <= MAX_TRUNCATION[level]:
            return level
    return -1


def read_calib_file(path: Path) -> dict:
    lines = path.read_text().splitlines()
    values = {i: np.array([float(x) for x in line.split(":", 1)[1].split()]) for i, line in enumerate(lines)}
    assert lines[2].startswith("P2:") and lines[4].startswith("R0_rect:") and lines[5].startswith("Tr_velo_to_cam:")
    return {"P2": values[2].reshape(3, 4), "R0": values[4].reshape(3, 3), "Tr": values[5].reshape(3, 4)}


def rect_from_velo(calib: dict) -> np.ndarray:
    r0, tr = np.eye(4), np.eye(4)
    r0[:3, :3] = calib["R0"]
    tr[:3, :4] = calib["Tr"]
    return r0 @ tr


def lidar_centre(o: Obj, calib: dict) -> np.ndarray:
    """The label's box centre in the LiDAR frame as OpenPCDet's info builder takes it: the location
    (bottom centre) rect -> LiDAR, then z += h / 2."""
    centre = (np.linalg.inv(rect_from_velo(calib)) @ np.append(o.xyz, 1.0))[:3]
    return centre + np.array([0.0, 0.0, o.hwl[0] / 2])


def box_samples_cam(o: Obj, n: int = 9) -> np.ndarray:
    """A grid of points filling the label's 3D box, rectified camera frame (devkit: ry about camera y)."""
    h, w, l = o.hwl
    g = np.linspace(-0.5, 0.5, n)
    gx, gy, gz = np.meshgrid(g * l, -(g + 0.5) * h, g * w, indexing="ij")
    local = np.stack([gx.ravel(), gy.ravel(), gz.ravel()], 1)
    c, s = math.cos(o.ry), math.sin(o.ry)
    rot = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return local @ rot.T + o.xyz


def in_image(cam_points: np.ndarray, calib: dict) -> np.ndarray:
    hom = np.c_[cam_points, np.ones(len(cam_points))] @ calib["P2"].T
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = hom[:, 0] / hom[:, 2], hom[:, 1] / hom[:, 2]
    return (cam_points[:, 2] > 0.1) & (u >= 0) & (u <= WIDTH - 1) & (v >= 0) & (v <= HEIGHT - 1)


def png_header(path: Path) -> tuple[int, int, int]:
    """(width, height, colour type) from the IHDR chunk; colour type 2 is RGB."""
    data = path.read_bytes()[:33]
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR"
    width, height, _, colour = struct.unpack(">IIBB", data[16:26])
    return width, height, colour


@dataclass
class Export:
    root: Path
    ids: dict  # split -> list of KITTI ids
    scene_of: dict  # KITTI id -> scene id
    labels: dict  # KITTI id -> list[Obj]
    calibs: dict  # KITTI id -> calib


def read_export(root: Path) -> Export:
    """Read a KITTI root the way OpenPCDet's create_kitti_infos walks it (every split, every file)."""
    ids = {}
    for split in ("train", "val", "test"):
        path = root / "ImageSets" / f"{split}.txt"
        assert path.is_file(), f"{path} missing"
        ids[split] = [x.strip() for x in path.read_text().splitlines() if x.strip()]
    everything = [i for s in ids.values() for i in s]
    assert len(everything) == len(set(everything)), "a frame is in two splits"
    labels, calibs = {}, {}
    for split, names in ids.items():
        folder = root / ("testing" if split == "test" else "training")
        for name in names:
            velo = folder / "velodyne" / f"{name}.bin"
            assert velo.stat().st_size % 16 == 0 and velo.stat().st_size > 0
            assert png_header(folder / "image_2" / f"{name}.png") == (WIDTH, HEIGHT, 2)
            calibs[name] = read_calib_file(folder / "calib" / f"{name}.txt")
            label_file = folder / "label_2" / f"{name}.txt"
            assert label_file.read_text().strip(), f"{label_file} is empty"
            labels[name] = read_label_file(label_file)
            names_in_order = [o.name for o in labels[name]]
            if "DontCare" in names_in_order:  # OpenPCDet: the objects are the lines before the first DontCare
                first = names_in_order.index("DontCare")
                assert all(n == "DontCare" for n in names_in_order[first:]), f"{label_file}: an object after a DontCare line"
    scene_of = dict(line.split() for line in (root / "scene_ids.txt").read_text().splitlines())
    assert set(scene_of) == set(everything)
    return Export(root, ids, scene_of, labels, calibs)


# ---------------------------------------------------------------- checks shared by the three data sources


def match_rows(exp: Export, table) -> dict:
    """Match every written line to its table row: objects by label and LiDAR centre, DontCare by 2D box.

    Returns counts and the (devkit difficulty, OpenPCDet level, table difficulty) of each matched class box.
    """
    rows_of = {}
    for i, sid in enumerate(table.scene_id):
        rows_of.setdefault(sid, []).append(i)
    out = {"class": [], "other": [], "dont_care": 0, "placeholders": 0, "unmatched_rows": []}
    for name, objs in exp.labels.items():
        rows = list(rows_of.get(exp.scene_of[name], []))
        used = set()
        for o in objs:
            if o.is_placeholder:
                assert len(objs) == 1, f"{name}: the empty-scene line is not alone"
                out["placeholders"] += 1
                continue
            if o.name == "DontCare":
                cand = [r for r in rows if table.label[r] == "DontCare" and r not in used and np.allclose(table.bbox_2d[r], o.bbox, atol=0.006)]
                assert cand, f"{name}: DontCare {o.bbox} not in the table"
                used.add(cand[0])
                out["dont_care"] += 1
                continue
            centre = lidar_centre(o, exp.calibs[name])
            cand = [r for r in rows if table.label[r] == o.name and r not in used]
            dist = [np.linalg.norm(table.boxes[r, :3] - centre) for r in cand]
            assert cand and min(dist) < 0.02, f"{name}: {o.name} at {centre} has no table box within 2 cm"
            r = cand[int(np.argmin(dist))]
            used.add(r)
            entry = (devkit_difficulty(o), openpcdet_level(o), int(table.difficulty[r]), o.bbox[3] - o.bbox[1])
            out["class" if o.name in CLASSES else "other"].append(entry)
        out["unmatched_rows"] += [(name, r) for r in rows if r not in used]
    return out


def _visible(table, r, calib) -> bool:
    """Does any part of table box r project into the image (the test's own projection)?"""
    b = table.boxes[r].astype(np.float64)
    if not np.isfinite(b).all():
        return False
    g = np.linspace(-0.5, 0.5, 9)
    local = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3) * b[3:6]
    c, s = math.cos(b[6]), math.sin(b[6])
    pts = np.stack([c * local[:, 0] - s * local[:, 1] + b[0], s * local[:, 0] + c * local[:, 1] + b[1], local[:, 2] + b[2]], 1)
    cam = (rect_from_velo(calib) @ np.c_[pts, np.ones(len(pts))].T).T[:, :3]
    return bool(in_image(cam, calib).any())


def check_export(root: Path, dataset: Path, fov: str = "camera") -> dict:
    """The OpenPCDet compatibility checks on one export; returns what it measured."""
    exp = read_export(root)
    table = read_boxes(dataset)
    matched = match_rows(exp, table)
    # No Car/Pedestrian/Cyclist label outside the image: a 2D box of positive size inside the image,
    # and some of the 3D box projects into it.
    for name, objs in exp.labels.items():
        for o in objs:
            if o.name in CLASSES and fov == "camera":
                x1, y1, x2, y2 = o.bbox
                assert 0 <= x1 < x2 <= WIDTH - 1 and 0 <= y1 < y2 <= HEIGHT - 1, f"{name}: {o.name} 2D box {o.bbox}"
                assert in_image(box_samples_cam(o), exp.calibs[name]).any(), f"{name}: {o.name} box projects outside the image"
    # Every table row left out is one with nothing in the camera image.
    for name, r in matched["unmatched_rows"]:
        assert fov == "camera" and table.label[r] != "DontCare", (name, table.label[r])
        assert not _visible(table, r, exp.calibs[name]), f"{name}: row {r} ({table.label[r]}) is visible but not written"
    cls = np.array(matched["class"], dtype=np.float64).reshape(-1, 4)
    other = np.array(matched["other"], dtype=np.float64).reshape(-1, 4)
    # OpenPCDet's info level differs from the devkit's only through its "+ 1" on the height.
    differ = cls[:, 1] != cls[:, 0]
    heights = cls[differ, 3]
    assert (((heights > 39) & (heights <= 40)) | ((heights > 24) & (heights <= 25))).all(), heights
    return {
        "class_boxes": len(cls),
        "devkit_agrees": int((cls[:, 0] == cls[:, 2]).sum()),
        "openpcdet_agrees": int((cls[:, 1] == cls[:, 2]).sum()),
        "openpcdet_differs_by_height_rule": int(differ.sum()),
        "other_boxes": len(other),
        "other_ignored": int((other[:, 0] == -1).sum()),
        "dont_care": matched["dont_care"],
        "placeholders": matched["placeholders"],
        "left_out": len(matched["unmatched_rows"]),
        "export": exp,
    }


def check_round_trip(tmp_path: Path, exp: Export, dataset: Path) -> int:
    """ingest kitti of the export gives back the written boxes; their result files import back too."""
    from ss3dctl.kitti.ingest import ingest_kitti
    from ss3dctl.geometry.boxes import wrap_angle
    from ss3dctl.tables.predictions import load_predictions

    table = read_boxes(dataset)

    def close(a, b):
        return (np.linalg.norm(a[:3] - b[:3]) < 0.02 and np.abs(a[3:6] - b[3:6]).max() < 0.0101
                and abs(wrap_angle(a[6] - b[6])) < 0.0101)

    def all_found(sid, boxes, labels):
        rows = np.nonzero(table.scene_id == sid)[0]
        for box, lbl in zip(boxes, labels):
            assert any(table.label[r] == lbl and close(box, table.boxes[r].astype(np.float64)) for r in rows), (sid, lbl, box)
        return len(boxes)

    ingest_kitti(exp.root, tmp_path / "rt-back")
    back = read_boxes(tmp_path / "rt-back")
    checked = 0
    train_ids = set(exp.ids["train"] + exp.ids["val"])
    for name in train_ids:
        rows = np.nonzero((back.scene_id == name) & (back.label != "DontCare"))[0]
        checked += all_found(exp.scene_of[name], back.boxes[rows].astype(np.float64), back.label[rows])
    # Result files as OpenPCDet writes them (the label line + a score), imported with the id map.
    results = tmp_path / "rt-results"
    results.mkdir()
    for name, objs in exp.labels.items():
        src = exp.root / ("testing" if name in exp.ids["test"] else "training") / "label_2" / f"{name}.txt"
        lines = [f"{line} 0.9000" for line, o in zip(src.read_text().splitlines(), objs) if o.name in CLASSES]
        (results / f"{name}.txt").write_text("".join(f"{line}\n" for line in lines))
    import_kitti_predictions(results, dataset, tmp_path / "rt-pred", round_=1, id_map=exp.root / "scene_ids.txt")
    preds = load_predictions(tmp_path / "rt-pred", round_=1)
    for sid, p in preds.items():
        all_found(sid, np.asarray(p.boxes, np.float64), p.labels)
    return checked


# ---------------------------------------------------------------- real KITTI frames


@pytest.fixture
def real_dataset(shared_data, tmp_path):
    from ss3dctl.kitti.ingest import ingest_kitti

    samples = shared_data / "kitti-object-samples"
    if not samples.is_dir():
        pytest.skip("KITTI samples not found")
    ingest_kitti(samples, tmp_path / "real")
    return tmp_path / "real"


def test_real_frames_difficulty_and_layout(tmp_path, real_dataset, shared_data):
    summary = export_kitti(real_dataset, tmp_path / "kitti")
    m = check_export(tmp_path / "kitti", real_dataset)
    assert m["class_boxes"] == 84 and m["devkit_agrees"] == 84  # every box, the difficulty we store
    # OpenPCDet's info builder grades 3 boxes differently (2D heights 39.6, 39.13, 24.86 px: its
    # "y2 - y1 + 1 >= 40 / 25"); its evaluation uses the devkit rule, as we do.
    assert m["openpcdet_agrees"] == 81 and m["openpcdet_differs_by_height_rule"] == 3
    assert m["other_boxes"] == 5 and m["other_ignored"] == 5  # Van x3, Truck, Misc written, ignored
    assert m["dont_care"] == 34 and m["left_out"] == 0 and m["placeholders"] == 0
    assert summary["difficulty_differs_from_table"] == 0 and summary["fields_computed"] == 0
    assert summary["boxes"]["DontCare"] == 34 and summary["boxes"]["Van"] == 3
    assert sum(summary["splits"].values()) == 16 and summary["splits"]["val"] >= 1 and summary["splits"]["test"] == 0
    # Written fields are the table's: the label files are the original ones but for alpha.
    original = shared_data / "kitti-object-samples" / "training" / "label_2" / "000008.txt"
    written = tmp_path / "kitti" / "training" / "label_2" / "000008.txt"
    strip_alpha = lambda text: [" ".join(line.split()[:3] + line.split()[4:]) for line in text.splitlines()]  # noqa: E731
    assert strip_alpha(written.read_text()) == strip_alpha(original.read_text())
    assert check_round_trip(tmp_path, m["export"], real_dataset) == 89


def test_frame_without_class_objects_is_not_empty(tmp_path, shared_data):
    """Frame 000001 reduced to its Truck and DontCare lines, and a frame with no line at all."""
    from ss3dctl.kitti.ingest import ingest_kitti

    samples = shared_data / "kitti-object-samples" / "training"
    if not samples.is_dir():
        pytest.skip("KITTI samples not found")
    root = tmp_path / "in" / "training"
    for sub in ("velodyne", "calib", "label_2"):
        (root / sub).mkdir(parents=True)
    for frame in ("000001", "000002"):
        (root / "velodyne" / f"{frame}.bin").symlink_to(samples / "velodyne" / f"{frame}.bin")
        (root / "calib" / f"{frame}.txt").write_text((samples / "calib" / f"{frame}.txt").read_text())
    lines = (samples / "label_2" / "000001.txt").read_text().splitlines()
    (root / "label_2" / "000001.txt").write_text("".join(f"{line}\n" for line in lines if line.split()[0] in ("Truck", "DontCare")))
    (root / "label_2" / "000002.txt").write_text("")
    ingest_kitti(tmp_path / "in", tmp_path / "data")
    summary = export_kitti(tmp_path / "data", tmp_path / "kitti", ExportConfig(val_fraction=0.5))
    exp = read_export(tmp_path / "kitti")
    assert [o.name for o in exp.labels["000001"]] == ["Truck"] + ["DontCare"] * 4
    assert (tmp_path / "kitti" / "training" / "label_2" / "000002.txt").read_text() == EMPTY_SCENE_LINE + "\n"
    assert exp.labels["000002"][0].is_placeholder and summary["empty_scenes"] == 1
    assert sorted(exp.ids["train"] + exp.ids["val"]) == ["000001", "000002"] and exp.ids["test"] == []


# ---------------------------------------------------------------- synthetic and composed scenes


def small_synth(out: Path) -> Path:
    from ss3dctl.datasets.synth import SynthConfig, synthesize

    synthesize(out, SynthConfig(scenes=8, seed=3, scenes_per_shard=4))
    return out


def test_synthetic_scenes(tmp_path):
    data = small_synth(tmp_path / "synth")
    table = read_boxes(data)
    summary = export_kitti(data, tmp_path / "kitti")
    m = check_export(tmp_path / "kitti", data)
    visible = m["class_boxes"]
    assert visible + m["left_out"] == len(table) and m["left_out"] == summary["outside_camera"] > 0
    assert m["devkit_agrees"] == visible  # the difficulty from the written fields is the table's, every box
    assert summary["difficulty_differs_from_table"] == 0 and summary["fields_computed"] == 0
    # Every left-out box is ignored in the table too (nothing of it in the image: truncation 1).
    assert (table.difficulty[table.truncation >= 1.0] == -1).all()
    assert check_round_trip(tmp_path, m["export"], data) == visible
    # --fov all writes every box, those outside the image with a zero 2D box and truncation 1.
    export_kitti(data, tmp_path / "kitti-all", ExportConfig(fov="all"))
    m_all = check_export(tmp_path / "kitti-all", data, fov="all")
    assert m_all["class_boxes"] == len(table) and m_all["devkit_agrees"] == len(table) and m_all["left_out"] == 0
    print(f"synthetic: {visible}/{visible} in view agree, {m['left_out']} outside; OpenPCDet levels agree {m['openpcdet_agrees']}/{visible}")


def composed_scenes(tmp_path: Path) -> Path:
    from helpers import predictions_table, write_predictions
    from ss3dctl.steps.break_background import BackgroundConfig, break_background
    from ss3dctl.steps.compose import ComposeConfig, compose
    from ss3dctl.steps.sparsify import SparsifyConfig, sparsify

    data = small_synth(tmp_path / "synth")
    sparse = tmp_path / "sparse"
    sparsify(data, sparse, SparsifyConfig(seed=0))
    gt = read_boxes(sparse, "gt_boxes")
    pred = write_predictions(tmp_path / "pred", [predictions_table(gt.scene_id, gt.label, gt.boxes, np.full(len(gt), 0.9, np.float32))])
    break_background(sparse, pred, sparse, tmp_path / "broken", BackgroundConfig(round=1))
    compose(tmp_path / "broken", sparse, tmp_path / "composed", ComposeConfig(variants=2, seed=1, round=1))
    return tmp_path / "composed"


@pytest.mark.slow
def test_composed_scenes(tmp_path):
    composed = composed_scenes(tmp_path)
    table = read_boxes(composed)
    summary = export_kitti(composed, tmp_path / "kitti", ExportConfig(val_fraction=0.25))
    m = check_export(tmp_path / "kitti", composed)
    exp = m["export"]
    # Composed variants of one source scene stay in one split.
    for split in ("train", "val"):
        others = {s for s2, ids in exp.ids.items() if s2 != split for s in ids}
        sources = {exp.scene_of[i].split("#")[0] for i in exp.ids[split]}
        assert not sources & {exp.scene_of[i].split("#")[0] for i in others}
    assert exp.ids["val"] and exp.ids["train"]
    # compose stores KITTI's fields: the export writes the table's for every box.
    assert summary["fields_from_table"] == m["class_boxes"] > 0 and summary["fields_computed"] == 0
    assert m["class_boxes"] + m["left_out"] == len(table)
    # The difficulty the files give equals the one the export computed from its own fields.
    from ss3dctl.kitti.fields import computed_fields

    agree = total = 0
    for name, objs in exp.labels.items():
        rows = np.nonzero(table.scene_id == exp.scene_of[name])[0]
        fields = computed_fields(table.label[rows], table.boxes[rows], exp_calib(exp.root, name))
        expected = sorted(int(d) for d, b in zip(fields.difficulty, fields.bbox_2d) if b[2] > b[0] and b[3] > b[1])
        got = sorted(devkit_difficulty(o) for o in objs if o.name in CLASSES)
        agree += int(expected == got)
        total += 1
    assert agree == total
    assert check_round_trip(tmp_path, exp, composed) == m["class_boxes"]


def exp_calib(root: Path, name: str):
    from ss3dctl.kitti.format import read_calib

    return read_calib(root / "training" / "calib" / f"{name}.txt")


@pytest.mark.slow
def test_composed_table_difficulty_is_kittis(tmp_path):
    composed = composed_scenes(tmp_path)
    export_kitti(composed, tmp_path / "kitti")
    m = check_export(tmp_path / "kitti", composed)
    assert m["devkit_agrees"] == m["class_boxes"]


# ---------------------------------------------------------------- splits, modes, bad input


def test_split_file_and_testing_folder(tmp_path, toy_data_dir):
    ids = [f"toy-{i:04d}" for i in range(6)]
    split = tmp_path / "split.txt"
    split.write_text("# scene split\n" + "".join(f"{sid} {s}\n" for sid, s in zip(ids, ["train", "train", "val", "test", "train", "test"])))
    summary = export_kitti(toy_data_dir, tmp_path / "kitti", ExportConfig(split_file=str(split)))
    exp = read_export(tmp_path / "kitti")
    assert summary["splits"] == {"train": 3, "val": 1, "test": 2}
    assert [exp.scene_of[i] for i in exp.ids["test"]] == ["toy-0003", "toy-0005"]
    assert (tmp_path / "kitti" / "testing" / "velodyne" / f"{exp.ids['test'][0]}.bin").is_file()
    assert not (tmp_path / "kitti" / "training" / "velodyne" / f"{exp.ids['test'][0]}.bin").exists()


@pytest.mark.parametrize("text, message", [
    ("toy-0000 train\n", "toy-0001' is not listed"),
    ("toy-0000 training\n", ":1: expected '<scene_id> train|val|test'"),
    ("toy-9999 val\n", ":1: no scene 'toy-9999'"),
    ("toy-0000 val\ntoy-0000 val\n", ":2: scene 'toy-0000' is listed twice"),
])
def test_bad_split_file_is_one_line_exit_2_nothing_written(tmp_path, toy_data_dir, text, message):
    from click.testing import CliRunner

    from ss3dctl.cli import main

    split = tmp_path / "split.txt"
    split.write_text(text)
    r = CliRunner().invoke(main, ["export", "kitti", str(toy_data_dir), "--out", str(tmp_path / "k"), "--split", str(split), "--quiet"])
    assert r.exit_code == 2 and message in r.output and len(r.output.strip().splitlines()) == 1, r.output
    assert not (tmp_path / "k").exists()
    r = CliRunner().invoke(main, ["export", "kitti", str(toy_data_dir), "--out", str(tmp_path / "k"), "--val-fraction", "1.5", "--quiet"])
    assert r.exit_code == 2 and "--val-fraction" in r.output and not (tmp_path / "k").exists()


def test_cli_export_options(tmp_path, toy_data_dir):
    from click.testing import CliRunner

    from ss3dctl.cli import main

    r = CliRunner().invoke(main, ["export", "kitti", str(toy_data_dir), "--out", str(tmp_path / "k"), "--val-fraction", "0.5", "--fov", "all", "--quiet"])
    assert r.exit_code == 0, r.output
    assert "splits: train=3, val=3, test=0" in r.output and "outside_camera" in r.output
    exp = read_export(tmp_path / "k")
    assert sum(len(v) for v in exp.labels.values()) == len(read_boxes(toy_data_dir))  # --fov all: every box


@pytest.mark.parametrize("umask", [0o022, 0o077, 0o002])
def test_files_follow_the_umask(tmp_path, toy_data_dir, umask):
    old = os.umask(umask)
    try:
        export_kitti(toy_data_dir, tmp_path / "kitti")
    finally:
        os.umask(old)
    modes = {p.stat().st_mode & 0o777 for p in (tmp_path / "kitti").rglob("*") if p.is_file()}
    assert modes == {0o666 & ~umask}


def test_val_fraction_is_order_free_and_groups_sequences():
    from ss3dctl.kitti.interop import fraction_split

    ids = [f"s{i}" for i in range(20)]
    a = fraction_split(ids, ["x"] * 20, 0.25)
    b = fraction_split(ids[::-1], ["x"] * 20, 0.25)
    assert a == b and sum(v == "val" for v in a.values()) == 5
    seq = [f"street-{i // 4}" for i in range(20)]
    c = fraction_split(ids, seq, 0.4)
    for street in set(seq):
        assert len({c[s] for s, q in zip(ids, seq) if q == street}) == 1
    assert sum(v == "val" for v in c.values()) == 8
