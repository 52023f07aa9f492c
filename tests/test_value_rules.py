"""The value rules of every table (``schema.VALUE_RULES``), called directly: ``validate_values`` on
tables and column subsets, the readers' whole-table key checks, and the KITTI point check.

The CLI corpus of the same corruptions is tests/test_reliability.py.
"""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from helpers import predictions_table, write_predictions

NAN, INF = float("nan"), float("inf")

def _boxes_table(n=3, **columns) -> pa.Table:
    from ss3dctl.tables.boxes import boxes_to_table, make_boxes

    boxes = np.tile([[5.0, 1.0, -0.9, 3.9, 1.6, 1.5, 0.3]], (n, 1))
    boxes[:, 0] += np.arange(n) * 5
    table = boxes_to_table(make_boxes([f"s{i}" for i in range(n)], ["Car"] * n, boxes))
    for name, values in columns.items():
        index = table.schema.get_field_index(name)
        table = table.set_column(index, table.schema.field(index), pa.array(values, table.schema.field(index).type))
    return table


def _refusal(table, name="boxes", where="f.parquet") -> str:
    from ss3dctl.errors import SchemaError
    from ss3dctl.tables.common import validate_values

    with pytest.raises(SchemaError) as info:
        validate_values(table, name, where)
    message = str(info.value)
    assert "\n" not in message and message.startswith(f"{where}: ")
    return message


def test_valid_boxes_pass():
    from ss3dctl.tables.common import validate_values

    validate_values(_boxes_table(), "boxes", "f")
    validate_values(_boxes_table().select(["scene_id", "dx"]), "boxes", "f")  # a column subset


@pytest.mark.parametrize(
    "column, values, expected",
    [
        ("dx", [3.9, NAN, 3.9], "row 1 (scene 's1'): dx is NaN"),
        ("dy", [1.0, 1.0, INF], "row 2 (scene 's2'): dy is inf"),
        ("dz", [-1.0, 1.0, 1.0], "row 0 (scene 's0'): dz is -1 (not in (0, 1000] m)"),
        ("dx", [0.0, 1.0, 1.0], "dx is 0 (not in (0, 1000] m)"),
        ("heading", [0.0, 10.0, 0.0], "row 1 (scene 's1'): heading is 10 (not in [-pi, pi))"),
        ("x", [0.0, 0.0, 3e38], "x is 3e+38 (not in [-1000, 1000] m)"),
        ("score", [1.0, 2.0, 1.0], "score is 2 (not in [0, 1])"),
        ("score", [NAN, 1.0, 1.0], "score is NaN"),
        ("source", ["ground_truth", "bogus", "pseudo"], "source is 'bogus', not one of ground_truth"),
        ("difficulty", [0, 0, 5], "difficulty is 5 (not in -1..2)"),
        ("label", ["Car", "", "Car"], "row 1 (scene 's1'): label is empty"),
        ("box_index", [0, 1, 1], None),  # different scenes: not a duplicate
    ],
)
def test_box_value_rules(column, values, expected):
    from ss3dctl.tables.common import validate_values

    table = _boxes_table(**{column: values})
    if expected is None:
        validate_values(table, "boxes", "f.parquet")
        return
    assert expected in _refusal(table)
    # The rule holds on a subset holding the column (and the row label), as a reader reads it.
    subset = ["scene_id", "label"] + ([column] if column not in ("scene_id", "label") else [])
    assert expected.split(": ")[-1] in _refusal(table.select(subset))


def test_headings_take_float32_rounding_only():
    from ss3dctl.tables.common import validate_values

    edge = [float(np.float32(math.pi)), float(np.float32(-math.pi)), 0.0]
    validate_values(_boxes_table(heading=edge), "boxes", "f")
    assert "heading is 3.14259 (not in [-pi, pi))" in _refusal(_boxes_table(heading=[math.pi + 1e-3, 0.0, 0.0]))


def test_dont_care_rows_may_hold_nan_boxes():
    from ss3dctl.tables.common import validate_values

    table = _boxes_table(label=["Car", "DontCare", "Car"], dx=[3.9, NAN, 3.9], heading=[0.0, NAN, 0.0])
    validate_values(table, "boxes", "f")
    assert "row 0 (scene 's0'): dx is NaN" in _refusal(_boxes_table(label=["Car", "DontCare", "Car"], dx=[NAN, NAN, 3.9]))
    # Without the label column a NaN may be a DontCare row, but inf never is.
    validate_values(table.select(["dx"]), "boxes", "f")
    assert "row 2: dx is inf" in _refusal(_boxes_table(dx=[1.0, 1.0, INF]).select(["dx"]))


def test_duplicate_box_rows_are_refused():
    table = _boxes_table(scene_id=["a", "a", "a"], box_index=[0, 1, 0])
    assert "row 2 (scene 'a'): duplicate scene_id 'a', box_index 0 (first at row 0)" in _refusal(table)
    from ss3dctl.tables.common import validate_values

    validate_values(table.select(["scene_id", "dx"]), "boxes", "f")  # key not fully read: not checked


def _bank_table(n=3, points=None):
    from ss3dctl.tables.bank import bank_to_table

    rng = np.random.default_rng(0)
    boxes = np.tile([[5.0, 1.0, -0.9, 3.9, 1.6, 1.5, 0.3]], (n, 1))
    if points is None:
        points = [np.c_[rng.uniform(-1, 1, (10, 3)), rng.uniform(0, 1, (10, 1))].astype(np.float32) for _ in range(n)]
    return bank_to_table([f"s{i}/0/r0" for i in range(n)], [f"s{i}" for i in range(n)], "Car", boxes, "sparse_annotation",
                         round_added=0, score=1.0, num_points=10, difficulty=0, points=points)


def test_bank_rules_and_points():
    from ss3dctl.tables.common import validate_values

    table = _bank_table()
    validate_values(table, "bank", "b.parquet")
    dup = pa.concat_tables([table, table.slice(1, 1)])
    assert "row 3 (instance 's1/0/r0'): duplicate instance_id 's1/0/r0' (first at row 1)" in _refusal(dup, "bank", "b.parquet")
    for axis, value, expected in [(0, NAN, "points point 4 x is NaN"), (3, 7.0, "points point 4 intensity is 7 (not in [0, 1])"),
                                  (3, -0.5, "intensity is -0.5"), (2, 3e38, "points point 4 z is 3e+38"),
                                  (1, -INF, "y is -inf")]:
        points = [np.zeros((10, 4), np.float32) for _ in range(3)]
        points[2][4, axis] = value
        assert f"row 2 (instance 's2/0/r0'): " in _refusal(_bank_table(points=points), "bank", "b.parquet")
        assert expected in _refusal(_bank_table(points=points), "bank", "b.parquet")


def test_points_are_located_in_sliced_and_chunked_columns():
    """Row numbers stay right when the points column is a slice or has several chunks."""
    points = [np.zeros((5, 4), np.float32) for _ in range(6)]
    points[4][2, 0] = NAN
    table = _bank_table(n=6, points=points)
    assert "row 3 (instance 's4/0/r0'): points point 2 x is NaN" in _refusal(table.slice(1), "bank")
    chunked = pa.concat_tables([table.slice(0, 3), table.slice(3)])
    assert chunked.column("points").num_chunks == 2
    assert "row 4 (instance 's4/0/r0')" in _refusal(chunked, "bank")


def test_scenes_rules():
    from ss3dctl.tables.scenes import Scene, scenes_to_table
    from ss3dctl.tables.common import validate_values

    good = np.array([[1, 2, 0, 0.5], [3, 4, 0, 1.0]], np.float32)
    table = scenes_to_table([Scene("a", good), Scene("b", good)])
    validate_values(table, "scenes", "s.parquet")
    assert "row 1 (scene 'b'): num_points is 9 but points holds 2" in _refusal(
        table.set_column(5, table.schema.field(5), pa.array([2, 9], pa.int32())), "scenes", "s.parquet")
    assert "row 1 (scene 'a'): duplicate scene_id 'a'" in _refusal(scenes_to_table([Scene("a", good), Scene("a", good)]), "scenes")
    pose = np.eye(4)
    pose[0, 3] = NAN
    assert "row 0 (scene 'a'): ego_pose[3] is NaN" in _refusal(scenes_to_table([Scene("a", good, ego_pose=pose)]), "scenes")


def test_predictions_rules():
    from ss3dctl.tables.common import validate_values

    boxes = np.tile([[5.0, 1.0, -0.9, 3.9, 1.6, 1.5, 0.3]], (2, 1))
    table = predictions_table(["a", "b"], ["Car", "Cyclist"], boxes, np.array([0.9, 0.5], np.float32))
    validate_values(table, "predictions", "p")
    bad = predictions_table(["a", "b"], ["Car", "Cyclist"], boxes, np.array([0.9, NAN], np.float32))
    assert "row 1 (scene 'b'): score is NaN" in _refusal(bad, "predictions")
    over = predictions_table(["a", "b"], ["Car", "Cyclist"], boxes, np.array([2.0, 0.5], np.float32))
    assert "row 0 (scene 'a'): score is 2 (not in [0, 1])" in _refusal(over, "predictions")
    truck = predictions_table(["a", "b"], ["Car", "Cyclist"], boxes, np.array([0.9, 0.5], np.float32))
    truck = truck.set_column(1, truck.schema.field(1), pa.array(["Car", "Truck"]))
    assert "label is 'Truck', not one of Car, Pedestrian, Cyclist" in _refusal(truck, "predictions")


def test_unique_across_shards():
    from ss3dctl.errors import SchemaError
    from ss3dctl.tables.common import check_unique_across

    a, b = _bank_table(n=2), _bank_table(n=3)
    with pytest.raises(SchemaError, match=r"^b\.parquet: row 0 \(instance 's0/0/r0'\): duplicate instance_id 's0/0/r0' \(first in a\.parquet row 0\)$"):
        check_unique_across([("a.parquet", a), ("b.parquet", b.slice(0, 1))], "bank")
    check_unique_across([("a.parquet", a), ("b.parquet", b.slice(2))], "bank")


# ---------------------------------------------------------------- readers


def _dataset_with(tmp_path, name, table) -> Path:
    from ss3dctl.engine.shards import write_parquet

    write_parquet(tmp_path / "ds" / name / "part-00000.parquet", table, name, "test")
    return tmp_path / "ds"


def test_read_shard_validates_the_columns_it_reads(tmp_path):
    from ss3dctl.errors import SchemaError
    from ss3dctl.engine.shards import read_shard

    ds = _dataset_with(tmp_path, "bank", _bank_table())
    path = ds / "bank" / "part-00000.parquet"
    table = pq.read_table(path)
    pq.write_table(table.set_column(table.schema.get_field_index("dx"), table.schema.field("dx"),
                                       pa.array([3.9, NAN, 3.9], pa.float32())), path)
    with pytest.raises(SchemaError, match=r"part-00000\.parquet: row 1 \(instance 's1/0/r0'\): dx is NaN$"):
        read_shard(path, "bank")
    assert read_shard(path, "bank", columns=["instance_id", "score"]).num_rows == 3  # dx not read: not checked


def test_bank_pool_refuses_repeated_instances(tmp_path):
    from ss3dctl.errors import SchemaError
    from ss3dctl.mining.gt_sampling import InstancePool

    table = _bank_table()
    assert len(InstancePool.from_bank(table)) == 3
    with pytest.raises(SchemaError, match="duplicate instance_id 's0/0/r0'"):
        InstancePool.from_bank(pa.concat_tables([table, table.slice(0, 1)]))


def test_box_and_scene_readers_refuse_repeated_keys():
    from ss3dctl.errors import SchemaError
    from ss3dctl.tables.boxes import boxes_from_arrow
    from ss3dctl.tables.scenes import Scene, scenes_from_arrow, scenes_to_table

    table = _boxes_table()
    assert len(boxes_from_arrow(table)) == 3
    with pytest.raises(SchemaError, match=r"^boxes table: row 3 \(scene 's2'\): duplicate"):
        boxes_from_arrow(pa.concat_tables([table, table.slice(2, 1)]))
    scenes = scenes_to_table([Scene("a", np.zeros((2, 4), np.float32))])
    with pytest.raises(SchemaError, match="duplicate scene_id 'a'"):
        scenes_from_arrow(pa.concat_tables([scenes, scenes]))


def test_load_predictions_refuses_a_scene_in_two_shards(tmp_path):
    from ss3dctl.errors import InputError
    from ss3dctl.tables.predictions import load_predictions

    boxes = np.tile([[5.0, 1.0, -0.9, 3.9, 1.6, 1.5, 0.3]], (2, 1))
    out = write_predictions(tmp_path / "p", [predictions_table(["a", "b"], ["Car", "Car"], boxes, np.array([0.9, 0.8], np.float32))])
    assert set(load_predictions(out)) == {"a", "b"}
    shutil.copy(out / "predictions" / "part-00000.parquet", out / "predictions" / "part-00001.parquet")
    with pytest.raises(InputError, match=r"part-00001\.parquet: predictions of scene 'a' \(pass 'plain', frame 'original'\) are also in"):
        load_predictions(out)


@pytest.mark.parametrize("axis, value, expected", [
    (3, NAN, "point 2 intensity is NaN"), (3, INF, "point 2 intensity is inf"), (3, -7.0, "point 2 intensity is -7 (not in [0, 1])"),
    (3, 1e30, "intensity is 1e+30"), (0, 3e38, "point 2 x is 3e+38 (not in [-1000, 1000] m)"), (1, -3e38, "y is -3e+38"),
    (2, NAN, "NaN or infinite point coordinates (point 2 z is NaN"),
])
def test_check_scene_points(axis, value, expected):
    from ss3dctl.errors import InputError
    from ss3dctl.tables.scenes import check_scene_points

    points = np.zeros((4, 4), np.float32)
    check_scene_points(points, "x.bin")
    points[2, axis] = value
    with pytest.raises(InputError) as info:
        check_scene_points(points, "x.bin")
    assert str(info.value).startswith("x.bin: ") and expected in str(info.value)
