"""The data contract: schema metadata, clear errors on bad files, atomic writes, step outputs."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from ss3dctl.tables import common as schema
from ss3dctl.tables.boxes import BOXES
from ss3dctl.tables.registry import TABLES
from ss3dctl.tables.dataset import read_boxes, read_scenes, scene_shards
from ss3dctl.errors import InputError, SchemaError
from ss3dctl.tables.boxes import boxes_to_table, make_boxes
from ss3dctl.engine.shards import list_shards, read_shard, read_table, table_dir, write_parquet
from ss3dctl.engine.tables_step import write_tables
from ss3dctl.tables.common import points_from_arrow, points_to_arrow


def small_boxes_table():
    return boxes_to_table(make_boxes(["a", "a"], ["Car", "Pedestrian"], np.array([[10, 0, -1, 4, 1.6, 1.5, 0.3], [5, 2, -1, 0.8, 0.6, 1.7, -2.0]])))


def test_every_file_carries_metadata(tmp_path):
    path = write_parquet(tmp_path / "boxes" / "part-00000.parquet", small_boxes_table(), "boxes", "unit", 3)
    meta = pq.ParquetFile(path).schema_arrow.metadata
    assert meta[b"ss3dctl.table"] == b"boxes"
    assert int(meta[b"ss3dctl.schema_version"]) == schema.table_version("boxes")
    assert meta[b"ss3dctl.step"] == b"unit"
    assert meta[b"ss3dctl.round"] == b"3"
    assert meta[b"ss3dctl.version"].decode()
    table = read_shard(path, "boxes")
    assert table.schema.names[:12] == ["scene_id", "box_index", "label", "x", "y", "z", "dx", "dy", "dz", "heading", "difficulty", "num_points"]
    assert table.schema.field("x").type == pa.float32()


def test_wrong_table_is_one_clear_line(tmp_path):
    path = write_parquet(tmp_path / "part-00000.parquet", small_boxes_table(), "boxes", "unit")
    with pytest.raises(SchemaError) as err:
        read_shard(path, "bank")
    message = str(err.value)
    assert str(path) in message and "'boxes' table, expected 'bank'" in message and "\n" not in message


def test_newer_schema_version_refused(tmp_path):
    path = tmp_path / "part-00000.parquet"
    table = small_boxes_table()
    table = schema.conform(table, "boxes")
    meta = schema.with_metadata(table.schema, "boxes", "unit").metadata
    meta[b"ss3dctl.schema_version"] = str(schema.table_version("boxes") + 1).encode()
    pq.write_table(table.replace_schema_metadata(meta), path)
    with pytest.raises(SchemaError, match="newer"):
        read_shard(path, "boxes")


def test_missing_column_and_foreign_file_refused(tmp_path):
    table = schema.conform(small_boxes_table(), "boxes").drop(["heading"])
    meta = schema.with_metadata(BOXES, "boxes", "unit").metadata
    path = tmp_path / "part-00000.parquet"
    pq.write_table(table.replace_schema_metadata(meta), path)
    with pytest.raises(SchemaError, match="lacks column.*heading"):
        read_shard(path, "boxes")
    foreign = tmp_path / "foreign.parquet"
    pq.write_table(pa.table({"a": [1]}), foreign)
    with pytest.raises(SchemaError, match="not an ss3dctl table"):
        read_shard(foreign, "boxes")
    garbage = tmp_path / "garbage.parquet"
    garbage.write_bytes(b"not parquet at all")
    with pytest.raises(InputError, match="not a readable Parquet file"):
        read_shard(garbage, "boxes")


def test_points_round_trip():
    rng = np.random.default_rng(0)
    clouds = [rng.normal(size=(n, 4)).astype(np.float32) for n in (5, 0, 17)]
    back = points_from_arrow(points_to_arrow(clouds))
    assert [c.shape for c in back] == [(5, 4), (0, 4), (17, 4)]
    for a, b in zip(clouds, back):
        np.testing.assert_array_equal(a, b)


def test_dataset_round_trip_is_aligned(toy_data_dir):
    scenes_files = scene_shards(toy_data_dir)
    boxes_files = list_shards(toy_data_dir, "boxes")
    assert [p.name for p in scenes_files] == [p.name for p in boxes_files] == ["part-00000.parquet", "part-00001.parquet"]
    for s, b in zip(scenes_files, boxes_files):
        ids = {sc.scene_id for sc in read_scenes(s)}
        assert set(read_shard(b, "boxes").column("scene_id").to_pylist()) <= ids
    boxes = read_boxes(toy_data_dir)
    assert len(boxes) > 0 and boxes.boxes.shape[1] == 7
    manifest = json.loads((toy_data_dir / "manifest.json").read_text())
    assert manifest["step"] == "synth" and len(manifest["files"]) == 4
    assert all(len(f["sha256"]) == 64 and f["rows"] >= 0 for f in manifest["files"])


def _bad_table():
    return pa.table({"scene_id": ["a"]})  # not a boxes table: conforming it fails in the shard


def test_failed_step_leaves_nothing(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(SchemaError):
        write_tables(out, "unit", [{"boxes": small_boxes_table()}, {"boxes": _bad_table()}])
    assert not out.exists() and not list(tmp_path.iterdir())  # nor its lock


def test_failed_rerun_keeps_earlier_shards(tmp_path):
    out = tmp_path / "out"
    write_tables(out, "unit", [{"boxes": small_boxes_table()}])
    before = (out / "boxes" / "part-00000.parquet").read_bytes()
    with pytest.raises(SchemaError):
        write_tables(out, "unit", [{"boxes": small_boxes_table()}, {"boxes": _bad_table()}])
    assert (out / "boxes" / "part-00000.parquet").read_bytes() == before
    assert not (out / "boxes" / "part-00001.parquet").exists()
    assert write_tables(out, "unit", [{"boxes": small_boxes_table()}])["shards_reused"] == 1


def test_in_memory_tables_refuse_foreign_folders_and_key_their_content(tmp_path):
    write_tables(tmp_path / "a", "unit", [{"boxes": small_boxes_table()}], settings={"k": 1})
    with pytest.raises(InputError, match="output of step 'unit'"):
        write_tables(tmp_path / "a", "other", [])
    assert write_tables(tmp_path / "a", "unit", [{"boxes": small_boxes_table()}], settings={"k": 2})["shards_written"] == 1
    moved = boxes_to_table(make_boxes(["a"], ["Car"], np.array([[11, 0, -1, 4, 1.6, 1.5, 0.3]])))
    assert write_tables(tmp_path / "a", "unit", [{"boxes": moved}], settings={"k": 2})["shards_written"] == 1
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "precious.txt").write_text("x")
    with pytest.raises(InputError, match="did not make"):
        write_tables(tmp_path / "b", "unit", [])


def test_references_are_followed(tmp_path, toy_data_dir):
    out = tmp_path / "ref"
    write_tables(out, "unit", [], references={"scenes": toy_data_dir})
    assert table_dir(out, "scenes").resolve() == (toy_data_dir / "scenes").resolve()
    assert read_table(out, "scenes", columns=["scene_id"]).num_rows == 6
    with pytest.raises(InputError, match="lies inside the input"):
        write_tables(toy_data_dir / "ref", "unit", [], references={"scenes": toy_data_dir})


def test_missing_table_is_clear(tmp_path):
    with pytest.raises(InputError, match="no 'boxes' table"):
        list_shards(tmp_path, "boxes")


def test_schemas_folder_matches_code():
    from pathlib import Path

    folder = Path(__file__).resolve().parents[1] / "schemas"
    for name in TABLES:
        on_disk = json.loads((folder / f"{name}.schema.json").read_text())
        assert on_disk == json.loads(schema.schema_as_json(name)), f"schemas/{name}.schema.json is stale: run `ss3dctl schemas`"


def test_atomic_write_removes_what_a_killed_writer_left(tmp_path):
    from ss3dctl.engine.shards import atomic_write_json

    stale = tmp_path / ".d0.json.x1y2z3.tmp"
    stale.write_text("half")
    other = tmp_path / ".other.json.x1y2z3.tmp"
    other.write_text("not ours")
    atomic_write_json(tmp_path / "d0.json", {"a": 1})
    assert not stale.exists() and other.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == [".other.json.x1y2z3.tmp", "d0.json"]
