"""The boxes table's instance_id column (schema version 2), the mining record of version 3, and reading older files."""

from __future__ import annotations

import numpy as np
import pyarrow.parquet as pq
import pytest

from ss3dctl.tables import common as schema
from ss3dctl.tables.boxes import BOXES
from ss3dctl.errors import SchemaError
from ss3dctl.tables.boxes import boxes_from_arrow, boxes_to_table, make_boxes
from ss3dctl.engine.shards import read_shard, write_parquet


def _boxes(instance_id=None):
    return make_boxes(["s0", "s0"], ["Car", "Pedestrian"], [[5, 0, 0, 4, 2, 1.5, 0], [9, 1, 0, 0.8, 0.6, 1.7, 0.5]],
                      track_id=["seq/T1", None], instance_id=instance_id)


def test_instance_id_round_trips_apart_from_track_id(tmp_path):
    path = tmp_path / "part-00000.parquet"
    write_parquet(path, boxes_to_table(_boxes(["s0/0/r0", "s3/1/r2"])), "boxes", step="test")
    back = boxes_from_arrow(read_shard(path, "boxes"))
    assert list(back.instance_id) == ["s0/0/r0", "s3/1/r2"]
    assert list(back.track_id) == ["seq/T1", None]
    assert int(pq.ParquetFile(path).schema_arrow.metadata[b"ss3dctl.schema_version"]) == 3


def test_mining_record_of_a_curated_box_round_trips_with_nulls_where_unknown(tmp_path):
    """round_added / cls_loss / consistency (schema version 3): -1 and NaN in Boxes are nulls in the file."""
    path = tmp_path / "part-00000.parquet"
    b = _boxes()
    b.round_added, b.cls_loss, b.consistency = np.array([0, 3], np.int32), np.array([np.nan, 0.2], np.float32), np.array([np.nan, 0.8], np.float32)
    write_parquet(path, boxes_to_table(b), "boxes", step="test")
    table = read_shard(path, "boxes")
    assert table.column("round_added").to_pylist() == [0, 3]
    assert table.column("cls_loss").null_count == 1 and table.column("consistency").to_pylist()[1] == pytest.approx(0.8)
    back = boxes_from_arrow(table)
    assert list(back.round_added) == [0, 3] and np.isnan(back.cls_loss[0]) and back.cls_loss[1] == pytest.approx(0.2)
    plain = boxes_from_arrow(read_shard(write_parquet(tmp_path / "p.parquet", boxes_to_table(_boxes()), "boxes", step="test"), "boxes"))
    assert plain.round_added is None and plain.consistency is None  # no mining record: all null


def test_version_2_boxes_read_with_the_mining_record_null(tmp_path):
    path = tmp_path / "v2.parquet"
    table = boxes_to_table(_boxes(["s0/0/r0", "s0/1/r0"])).drop_columns(["round_added", "cls_loss", "consistency"])
    meta = schema.with_metadata(table.schema, "boxes", "test").metadata
    meta[b"ss3dctl.schema_version"] = b"2"
    pq.write_table(table.replace_schema_metadata(meta), path)
    back = read_shard(path, "boxes")
    assert back.column_names == [f.name for f in BOXES] and back.column("round_added").null_count == 2
    assert boxes_from_arrow(back).instance_id.tolist() == ["s0/0/r0", "s0/1/r0"]


def _version_1_file(tmp_path, version=1):
    """A boxes file as ss3dctl wrote it before instance_id existed."""
    path = tmp_path / "old.parquet"
    table = boxes_to_table(_boxes()).drop_columns(["instance_id"])
    meta = schema.with_metadata(table.schema, "boxes", "test").metadata
    meta[b"ss3dctl.schema_version"] = str(version).encode()
    pq.write_table(table.replace_schema_metadata(meta), path)
    return path


def test_version_1_boxes_read_with_instance_id_null(tmp_path):
    path = _version_1_file(tmp_path)
    table = read_shard(path, "boxes")
    assert table.column_names == [f.name for f in BOXES]
    assert table.column("instance_id").null_count == 2
    assert boxes_from_arrow(table).instance_id is None
    only = read_shard(path, "boxes", columns=["scene_id", "instance_id"])
    assert only.column_names == ["scene_id", "instance_id"] and only.column("instance_id").null_count == 2


def test_version_2_boxes_without_instance_id_are_refused(tmp_path):
    path = _version_1_file(tmp_path, version=2)
    with pytest.raises(SchemaError, match="lacks column"):
        read_shard(path, "boxes")


def test_pasted_boxes_name_their_bank_instance():
    from ss3dctl.mining.gt_sampling import InstancePool
    from ss3dctl.steps.break_background import bank_boxes

    pool = InstancePool(instance_id=np.array(["a/0/r0", "b/2/r1"], dtype=object), scene_id=np.array(["a", "b"], dtype=object),
                        label=np.array(["Car", "Cyclist"], dtype=object), boxes=np.array([[5, 0, 0, 4, 2, 1.5, 0], [9, 1, 0, 1.8, 0.6, 1.7, 0.5]]),
                        source=np.array(["sparse_annotation", "pseudo"], dtype=object),
                        points=[np.zeros((3, 4), np.float32), np.zeros((2, 4), np.float32)])
    boxes = bank_boxes(pool, np.array([1, 0]), "a")
    assert list(boxes.instance_id) == ["b/2/r1", "a/0/r0"] and boxes.track_id is None
    assert boxes_to_table(boxes).column("track_id").null_count == 2


def test_view_eval_pretrain_train_refuse_unfinished_folders(tmp_path):
    """Like every engine step: a folder without its manifest is refused in one line, exit 2."""
    from click.testing import CliRunner

    from ss3dctl.cli import main

    folder = tmp_path / "half"
    (folder / "scenes").mkdir(parents=True)
    pred = tmp_path / "pred"
    pred.mkdir()
    runs = {
        "view": ["view", str(folder), "--out", str(tmp_path / "v.png")],
        "eval": ["eval", "--gt", str(folder), "--pred", str(pred)],
        "pretrain": ["pretrain", str(folder), "--out", str(tmp_path / "run"), "--epochs", "1", "--detector-size", "micro"],
        "train": ["train", str(folder), "--init", str(tmp_path / "x.pt"), "--out", str(tmp_path / "run2"), "--epochs", "1"],
    }
    for name, argv in runs.items():
        result = CliRunner().invoke(main, argv)
        assert result.exit_code == 2, (name, result.output)
        assert "no manifest.json" in result.output and len(result.output.strip().splitlines()) == 1, (name, result.output)
    assert not (tmp_path / "run").exists() and not (tmp_path / "run2").exists() and not (tmp_path / "v.png").exists()


def test_pretrain_refuses_an_out_inside_its_input(tmp_path):
    from click.testing import CliRunner

    from ss3dctl.cli import main
    from ss3dctl.engine.tables_step import write_tables

    write_tables(tmp_path / "ds", "synth", [])
    result = CliRunner().invoke(main, ["pretrain", str(tmp_path / "ds"), "--out", str(tmp_path / "ds" / "run"), "--epochs", "1"])
    assert result.exit_code == 2 and "inside the input" in result.output, result.output
    assert not (tmp_path / "ds" / "run").exists()
