"""Malformed files and values that reached users as exception names ("unexpected ArrowInvalid", "unexpected
IndexError", "unexpected ValueError", a RecursionError, ...): each is one clear line naming the file, exit 2,
nothing written and the inputs unchanged."""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from helpers import assert_refused as refused, invoke, tree
from test_reliability import reseal


def first_part(folder: Path, table: str) -> Path:
    return sorted((folder / table).glob("part-*.parquet"))[0]


def rewrite(path: Path, table: pa.Table) -> Path:
    pq.write_table(table, path)
    reseal(path)  # as if the producing step had written it: only the readers' checks can refuse it
    return path


def set_text(path: Path, column: str, value: str, row: int = 1) -> Path:
    table = pq.read_table(path)
    values = table.column(column).to_pylist()
    values[row] = value
    index = table.schema.get_field_index(column)
    return rewrite(path, table.set_column(index, table.schema.field(index), pa.array(values, pa.string())))


@pytest.fixture
def sparse(toy_data_dir, tmp_path) -> Path:
    r = invoke("sparsify", toy_data_dir, "--out", tmp_path / "sparse")
    assert r.exit_code == 0, r.output
    return tmp_path / "sparse"


def test_an_extra_column_in_one_shard_is_one_line(toy_data_dir, tmp_path):
    path = first_part(toy_data_dir, "boxes")
    table = pq.read_table(path)
    rewrite(path, table.append_column("extra", pa.array([1] * table.num_rows)))
    before = tree(toy_data_dir)
    for command in (["view", toy_data_dir, "--out", tmp_path / "v.png"], ["sparsify", toy_data_dir, "--out", tmp_path / "s"]):
        refused(invoke(*command), f"boxes/{path.name}: column(s) 'extra' are not part of the 'boxes' table")
    assert not (tmp_path / "v.png").exists() and not (tmp_path / "s").exists() and tree(toy_data_dir) == before


def test_a_dataset_whose_every_table_is_empty_is_one_line(toy_data_dir, tmp_path):
    for table in ("scenes", "boxes"):
        for path in (toy_data_dir / table).glob("part-*.parquet"):
            rewrite(path, pq.read_table(path).slice(0, 0))
    refused(invoke("view", toy_data_dir, "--out", tmp_path / "v.png"), f"{toy_data_dir}: holds no scenes")
    assert not (tmp_path / "v.png").exists()


@pytest.mark.parametrize("value", ["abc", True, -3, 1.5])
def test_a_manifest_count_that_is_no_count_is_one_line(toy_data_dir, tmp_path, value):
    manifest = toy_data_dir / "manifest.json"
    data = json.loads(manifest.read_text())
    data["files"][0]["bytes"] = value
    manifest.write_text(json.dumps(data))
    refused(invoke("sparsify", toy_data_dir, "--out", tmp_path / "s"), f"{manifest}: entry {data['files'][0]['path']} has bytes {value!r}, not a count")
    assert not (tmp_path / "s").exists()
    r = invoke("check-run", toy_data_dir)
    assert r.exit_code == 2 and f"problem: {manifest}: file entry 0 has bytes {value!r}, not a count" in r.stderr.splitlines(), r.stderr


@pytest.mark.parametrize("target", ["", ".", "../sparse"])
def test_a_reference_to_itself_is_a_cycle_not_a_recursion(sparse, tmp_path, target):
    ref = sparse / "scenes" / "_ref.json"
    ref.write_text(json.dumps({**json.loads(ref.read_text()), "dataset": target}))
    refused(invoke("export", "kitti", sparse, "--out", tmp_path / "k"), f"{ref}: reference cycle")
    assert not (tmp_path / "k").exists()


@pytest.mark.parametrize("calib, problem", [("{not json", "calib is not valid JSON"), ("[1, 2]", "calib is not a JSON object"),
                                            ('{"P2": [1, 2]}', "calib lacks R0_rect, Tr_velo_to_cam"),
                                            ('{"P2": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]], "R0_rect": [1, 0, 0, 0, 1, 0, 0, 0, 1], '
                                             '"Tr_velo_to_cam": [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, NaN]}', "calib holds NaN or infinite values")])
def test_a_garbled_calib_is_refused_on_read(toy_data_dir, tmp_path, calib, problem):
    path = set_text(first_part(toy_data_dir, "scenes"), "calib", calib)
    refused(invoke("export", "kitti", toy_data_dir, "--out", tmp_path / "k"), f"scenes/{path.name}: row 1 (scene 'toy-0001'): {problem}")
    assert not (tmp_path / "k").exists()


@pytest.mark.parametrize("augment, problem", [("{", "augment is not valid JSON"),
                                              ('{"flip_x": "yes", "flip_y": false, "scale": 1, "rotation": 0}', "augment needs flip_x and flip_y"),
                                              ('{"flip_x": false, "flip_y": false, "scale": 0, "rotation": 0}', "augment needs a finite scale > 0")])
def test_a_garbled_augmentation_is_refused_on_read(tmp_path, augment, problem):
    from helpers import predictions_table, write_predictions

    import numpy as np

    table = predictions_table(["s0", "s0"], ["Car", "Car"], np.array([[10.0, 0, -1, 4, 1.8, 1.5, 0]] * 2), np.array([0.9, 0.8]),
                              frame="augmented", augment={"flip_x": False, "flip_y": True, "scale": 1.0, "rotation": 0.1})
    write_predictions(tmp_path / "pred", [table])
    path = set_text(first_part(tmp_path / "pred", "predictions"), "augment", augment)
    from ss3dctl.engine.shards import read_shard
    from ss3dctl.errors import SchemaError

    with pytest.raises(SchemaError, match=f"{path}: row 1 \\(scene 's0'\\): {problem}"):
        read_shard(path, "predictions")


@pytest.mark.parametrize("d0", ['{"d0": {"Car": NaN, "Pedestrian": 1, "Cyclist": 1}}', '{"d0": {"Car": -1, "Pedestrian": 1, "Cyclist": 1}}',
                                '{"d0": {"Car": true, "Pedestrian": 1, "Cyclist": 1}}', '{"d0": "x"}', '{"d0": {"Car": 1}}'])
def test_mine_and_check_run_read_d0_by_one_rule(tmp_path, d0):
    from ss3dctl.errors import InputError
    from ss3dctl.run.checks import check_json
    from ss3dctl.steps.mine import read_d0

    path = tmp_path / "d0.json"
    path.write_text(d0)
    for read in (read_d0, check_json):
        with pytest.raises(InputError, match="not an init-density file \\(needs a finite d0 >= 0 for Car, Pedestrian, Cyclist\\)"):
            read(path)


@pytest.mark.parametrize("option, value, problem", [("--margin", "nan", "--margin must be a finite number of metres >= 0, got nan"),
                                                    ("--margin", "-1", "--margin must be a finite number"),
                                                    ("--score-thresh", "-1", "--score-thresh must be in [0, 1), got -1.0")])
def test_break_background_refuses_a_setting_outside_its_range(sparse, tmp_path, option, value, problem):
    r = invoke("break-background", sparse, "--pred", sparse, "--bank", sparse, "--out", tmp_path / "b", "--round", "1", option, value)
    refused(r, problem)
    assert not (tmp_path / "b").exists()


@pytest.mark.parametrize("value", ["nan", "5", "-0.5"])
def test_init_density_refuses_a_min_score_outside_0_1(sparse, tmp_path, value):
    refused(invoke("init-density", sparse, "--dataset", sparse, "--out", tmp_path / "d0.json", "--min-score", value), "--min-score must be in [0, 1]")
    assert not (tmp_path / "d0.json").exists()


def test_guard_settings_refuse_nan():
    from ss3dctl.errors import ConfigError
    from ss3dctl.mining.guards import GuardConfig

    for kw in ({"clutter_z": float("nan")}, {"clutter_z": 0.0}, {"teacher_score": float("nan")}, {"min_teacher_recall": (("Car", float("nan")),)}):
        with pytest.raises(ConfigError):
            GuardConfig(**kw)
    r = invoke("mine", "x", "--bank", "x", "--plain", "x", "--aug", "x", "--d0", "x", "--out", "y", "--round", "2", "--clutter-z", "nan")
    assert r.exit_code == 2 and "nan is not a finite number" in r.output and "Traceback" not in r.output
