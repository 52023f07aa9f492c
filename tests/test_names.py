"""One rule for scene ids and labels (tables.common.NAME_RULE): at ingest, on every table read, and where
they become KITTI text (label_2 lines, scene_ids.txt) or file names (eval --format kitti --split)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from helpers import assert_refused as one_line_refusal, invoke, tree
from ss3dctl.errors import InputError
from ss3dctl.tables.names import NAME_MAX_LENGTH, invalid_names, name_problem

VALID = ["000123", "toy-0001", "toy-0001#2", "synth-0-000004", "7fab2350-7eaf-3b7e-a39d-6937a4c1bede_315966265559704000",
         "Person_sitting", "DontCare", "_x", "a.b", "a" * NAME_MAX_LENGTH]
INVALID = ["", "a b", "a\tb", "a\nb", "a\n", "\nCar", "a/b", "a\\b", "..", "../x", "x..y", ".hidden", "-o", "#1",
           "a" * (NAME_MAX_LENGTH + 1), "caf\u00e9", "a;b", "a'b"]


@pytest.mark.parametrize("name", VALID)
def test_valid_names(name):
    assert name_problem(name) is None
    assert invalid_names(pa.chunked_array([[name]])).to_pylist() == [False]


@pytest.mark.parametrize("name", INVALID)
def test_invalid_names_are_refused_by_both_forms_of_the_rule(name):
    assert name_problem(name) is not None
    assert invalid_names(pa.chunked_array([[name]])).to_pylist() == [True]


def _resealed(folder: Path, table: str, column: str, value: str, row: int = 1) -> Path:
    from test_reliability import reseal

    import pyarrow.parquet as pq

    path = sorted((folder / table).glob("part-*.parquet"))[0]
    data = pq.read_table(path)
    values = data.column(column).to_pylist()
    values[row] = value
    index = data.schema.get_field_index(column)
    pq.write_table(data.set_column(index, data.schema.field(index), pa.array(values, pa.string())), path)
    reseal(path)  # as if the step that wrote the folder had written the bad name itself
    return path


INJECTED = "Car\nCar 0.00 0 0.00 0.00 0.00 10.00 10.00 1.50 1.60 3.90 1.00 1.50 20.00 0.00"


def test_a_label_holding_a_kitti_line_is_refused_before_export_writes(toy_data_dir, tmp_path):
    bad = _resealed(toy_data_dir, "boxes", "label", INJECTED)
    before = tree(toy_data_dir)
    line = one_line_refusal(invoke("export", "kitti", toy_data_dir, "--out", tmp_path / "kitti"), f"boxes/{bad.name}: row 1", "label 'Car\\nCar 0.00")
    assert "is not a valid name" in line
    assert not (tmp_path / "kitti").exists() and tree(toy_data_dir) == before


@pytest.mark.parametrize("scene_id", ["toy 0001", "toy\n0001", "../../etc"])
def test_a_scene_id_that_is_no_safe_word_is_refused_on_read(toy_data_dir, tmp_path, scene_id):
    bad = _resealed(toy_data_dir, "scenes", "scene_id", scene_id)
    for command in (["export", "kitti", toy_data_dir, "--out", tmp_path / "kitti"], ["sparsify", toy_data_dir, "--out", tmp_path / "sparse"]):
        one_line_refusal(invoke(*command), f"scenes/{bad.name}: row 1", "is not a valid name")
    assert not (tmp_path / "kitti").exists() and not (tmp_path / "sparse").exists()


def test_kitti_text_writer_refuses_a_label_that_is_no_safe_word():
    from ss3dctl.kitti.interop import DEFAULT_CALIB, kitti_lines
    from ss3dctl.kitti.format import Calib

    box = np.array([[10.0, 0.0, -0.9, 3.9, 1.6, 1.5, 0.0]])
    assert kitti_lines(["Car"], box, Calib.from_dict(DEFAULT_CALIB))[0].startswith("Car ")
    with pytest.raises(InputError, match="label 'Car\\\\nCar"):
        kitti_lines(["Car\nCar"], box, Calib.from_dict(DEFAULT_CALIB))


@pytest.fixture
def kitti_root(toy_data_dir, tmp_path) -> Path:
    r = invoke("export", "kitti", toy_data_dir, "--out", tmp_path / "kitti")
    assert r.exit_code == 0, r.output
    return tmp_path / "kitti"


@pytest.mark.parametrize("name", ["000001 x", "000001\nx", "-000001"])
def test_ingest_refuses_a_file_whose_name_is_no_scene_id(kitti_root, tmp_path, name):
    training = kitti_root / "training"
    for sub, ext in (("velodyne", "bin"), ("label_2", "txt"), ("calib", "txt")):
        (training / sub / f"000001.{ext}").rename(training / sub / f"{name}.{ext}")
    before = tree(kitti_root)
    shown = name.replace("\n", "\\n")
    one_line_refusal(invoke("ingest", "kitti", kitti_root, "--out", tmp_path / "data"), f"velodyne/{shown}.bin: file name (the scene id)")
    assert not (tmp_path / "data").exists() and tree(kitti_root) == before


def test_export_scene_ids_read_back_by_import(kitti_root, toy_data_dir, tmp_path):
    """scene_ids.txt is '<kitti id> <scene id>' words that import-predictions reads back."""
    from ss3dctl.kitti.interop import read_id_map

    mapping = read_id_map(kitti_root / "scene_ids.txt")
    assert sorted(mapping.values()) == [f"toy-{i:04d}" for i in range(6)]


def test_a_split_file_may_list_composed_ids(tmp_path):
    from ss3dctl.kitti.interop import read_split_file

    split = tmp_path / "split.txt"
    split.write_text("# composed variants\ntoy-0001#0 train  # first\ntoy-0001#1 val\n")
    assert read_split_file(split, ["toy-0001#0", "toy-0001#1"]) == {"toy-0001#0": "train", "toy-0001#1": "val"}


def test_an_id_map_line_that_is_no_pair_of_names_is_refused(tmp_path):
    from ss3dctl.kitti.interop import read_id_map

    path = tmp_path / "scene_ids.txt"
    path.write_text("000000 toy-0000\n000001 ../x\n")
    with pytest.raises(InputError, match=r"scene_ids.txt:2: scene id '../x' is not a valid name"):
        read_id_map(path)
