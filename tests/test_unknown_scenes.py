"""A row naming a scene its dataset does not hold (tables.common.check_scenes_known): every reader refuses
it the same way, with one line naming the file; none drops it silently (export and view did)."""

from __future__ import annotations

from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from helpers import invoke, tree
from test_reliability import reseal


def foreign_scene(folder: Path, table: str, row: int = 0) -> Path:
    """Give row ``row`` of the first shard of ``folder/table`` a scene id the dataset does not hold (resealed)."""
    path = sorted((folder / table).glob("part-*.parquet"))[0]
    data = pq.read_table(path)
    ids = data.column("scene_id").to_pylist()
    ids[row] = "nosuch"
    index = data.schema.get_field_index("scene_id")
    pq.write_table(data.set_column(index, data.schema.field(index), pa.array(ids, pa.string())), path)
    reseal(path)
    return path


@pytest.fixture
def ws(toy_data_dir, tmp_path) -> Path:
    """``toy`` (scenes + boxes), ``sparse`` (its split) and ``pred`` (predictions of the split's truth)."""
    from helpers import predictions_table, write_predictions
    from ss3dctl.tables.dataset import read_boxes

    import numpy as np

    assert invoke("sparsify", toy_data_dir, "--out", tmp_path / "sparse").exit_code == 0
    gt = read_boxes(tmp_path / "sparse", "gt_boxes")
    keep = np.isin(gt.label, ["Car", "Pedestrian", "Cyclist"])
    write_predictions(tmp_path / "pred", [predictions_table(gt.scene_id[keep], gt.label[keep], gt.boxes[keep], np.full(int(keep.sum()), 0.9))])
    return tmp_path


def refused(r, path: Path, inputs: Path, out: Path) -> None:
    lines = r.stderr.strip().splitlines()
    assert r.exit_code == 2 and len(lines) == 1, r.output
    assert "scene 'nosuch', which is not in" in lines[0] and str(path) in lines[0], lines[0]
    assert not out.exists()


@pytest.mark.parametrize("command", ["sparsify", "export", "view"])
def test_a_box_of_an_unknown_scene_is_refused_by_every_reader(ws, command):
    path = foreign_scene(ws / "toy", "boxes")
    before = tree(ws / "toy")
    out = ws / ("out.png" if command == "view" else "out")
    argv = {"sparsify": ["sparsify", ws / "toy", "--out", out], "export": ["export", "kitti", ws / "toy", "--out", out],
            "view": ["view", ws / "toy", "--out", out]}[command]
    r = invoke(*argv)
    refused(r, path, ws / "toy", out)
    assert "holds boxes of scene 'nosuch'" in r.stderr
    assert tree(ws / "toy") == before


def test_training_refuses_a_label_of_an_unknown_scene(ws):
    path = foreign_scene(ws / "sparse", "boxes")
    r = invoke("pretrain", ws / "sparse", "--out", ws / "model", "--epochs", "1", "--detector-size", "micro")
    refused(r, path, ws / "sparse", ws / "model")


def test_evaluation_refuses_truth_of_an_unknown_scene(ws):
    foreign_scene(ws / "sparse", "gt_boxes")
    r = invoke("eval", "--gt", ws / "sparse", "--pred", ws / "pred", "--json", ws / "ap.json")
    refused(r, ws / "sparse", ws / "sparse", ws / "ap.json")
    assert "gt_boxes/part-00000.parquet: holds boxes of scene 'nosuch'" in r.stderr


@pytest.mark.parametrize("command", ["eval", "init-density"])
def test_predictions_of_an_unknown_scene_are_refused(ws, command):
    foreign_scene(ws / "pred", "predictions")
    out = ws / "out.json"
    argv = {"eval": ["eval", "--gt", ws / "sparse", "--pred", ws / "pred", "--json", out],
            "init-density": ["init-density", ws / "pred", "--dataset", ws / "sparse", "--out", out]}[command]
    r = invoke(*argv)
    assert r.exit_code == 2 and len(r.stderr.strip().splitlines()) == 1 and "scene 'nosuch'" in r.stderr, r.output
    assert not out.exists()
