"""The data contract's shared parts: classes, sources, file metadata, schema checks and the value-rule machinery.

Each table's own schema, value rules, key, builder and reader live in its module of
:mod:`ss3dctl.tables` (:mod:`.registry` lists them).

Tables (one folder each inside a dataset: ``DIR/TABLE/part-NNNNN.parquet``):

- ``scenes``      one row per LiDAR sweep; points float32 ``[x, y, z, intensity]`` in the LiDAR frame.
- ``boxes``       one row per 3D box (ground truth, sparse annotation, pseudo label or prediction).
- ``gt_boxes``    same columns as ``boxes``: the hidden full ground truth, read by evaluation only.
- ``bank``        the instance bank: one row per instance with its points in the box's own frame.
- ``predictions`` detector output: box columns, score, class probabilities, loss, round and pass.
- ``review``      suspected label errors (``ss3dctl review``): reason, score, rank, label and detection boxes.

Every file carries metadata (table, schema version, producing step, round, ss3dctl version).
Readers call :func:`check_file_schema` (types) and :func:`validate_values` (the value rules of each
table module, ``registry.VALUE_RULES``: finite numbers, sizes > 0, headings in [-pi, pi), scores in [0, 1], allowed labels and
sources, unique keys, sane points); each raises :class:`SchemaError` with one line.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from ss3dctl import __version__
from ss3dctl.errors import SchemaError
from ss3dctl.tables.names import invalid_names, name_problem, shown


def _registry():
    """The tables (imported when first needed: the table modules import this one)."""
    from ss3dctl.tables import registry

    return registry

SCHEMA_VERSION = 1

CLASSES: tuple[str, ...] = ("Car", "Pedestrian", "Cyclist")
CLASS_INDEX = {name: i for i, name in enumerate(CLASSES)}

BOX_COLUMNS: tuple[str, ...] = ("x", "y", "z", "dx", "dy", "dz", "heading")

# Values of the boxes.source column.
SOURCE_GROUND_TRUTH = "ground_truth"
SOURCE_SPARSE = "sparse_annotation"
SOURCE_PSEUDO = "pseudo"
SOURCE_PREDICTION = "prediction"
SOURCE_SAMPLED = "sampled"  # pasted by compose (GT-sampling) from the bank
# A curated dataset's boxes (curate): the annotations, the bank's mined instances, the final teacher's harvest.
SOURCE_ANNOTATED = "annotated"
SOURCE_MINED = "mined"
SOURCE_HARVESTED = "harvested"
CURATED_SOURCES = (SOURCE_ANNOTATED, SOURCE_MINED, SOURCE_HARVESTED)
BOX_SOURCES = (SOURCE_GROUND_TRUTH, SOURCE_SPARSE, SOURCE_PSEUDO, SOURCE_PREDICTION, SOURCE_SAMPLED, *CURATED_SOURCES)

# A point cloud column: list of [x, y, z, intensity] float32 rows.
POINTS_TYPE = pa.list_(pa.list_(pa.float32(), 4))

META_TABLE = b"ss3dctl.table"
META_VERSION = b"ss3dctl.schema_version"
META_STEP = b"ss3dctl.step"
META_ROUND = b"ss3dctl.round"
META_SS3DCTL = b"ss3dctl.version"


def _box_fields() -> list[pa.Field]:
    return [pa.field(name, pa.float32(), nullable=False) for name in BOX_COLUMNS]


def table_version(name: str) -> int:
    return _registry().TABLE_VERSIONS.get(name, SCHEMA_VERSION)


def columns_added_after(name: str, version: int) -> list[str]:
    """The columns of ``name`` that a file of schema ``version`` predates."""
    return [c for c, added in _registry().ADDED_COLUMNS.get(name, {}).items() if version < added]


def fill_added_columns(table: pa.Table, name: str, version: int, columns=None) -> pa.Table:
    """An older file's table with the columns it predates added as nulls (in the schema's order
    when every column was read, else in the order of ``columns``)."""
    missing = [c for c in columns_added_after(name, version) if c not in table.column_names and (columns is None or c in columns)]
    if not missing:
        return table
    for c in missing:
        table = table.append_column(_registry().TABLES[name].field(c), pa.nulls(table.num_rows, _registry().TABLES[name].field(c).type))
    order = [f.name for f in _registry().TABLES[name] if f.name in table.column_names] if columns is None else list(columns)
    return table.select(order)


@dataclass(frozen=True)
class FileMeta:
    """What every Parquet file of ours says about itself."""

    table: str
    schema_version: int
    step: str
    round: int
    ss3dctl_version: str


def with_metadata(schema: pa.Schema, table: str, step: str, round_: int = -1) -> pa.Schema:
    return schema.with_metadata(
        {
            META_TABLE: table.encode(),
            META_VERSION: str(table_version(table)).encode(),
            META_STEP: step.encode(),
            META_ROUND: str(int(round_)).encode(),
            META_SS3DCTL: __version__.encode(),
        }
    )


def read_meta(schema: pa.Schema, path: str) -> FileMeta:
    meta = schema.metadata or {}
    if META_TABLE not in meta or META_VERSION not in meta:
        raise SchemaError(f"{path}: not an ss3dctl table (no ss3dctl schema metadata)")
    try:
        version = int(meta[META_VERSION])
        round_ = int(meta.get(META_ROUND, b"-1"))
    except ValueError:
        raise SchemaError(f"{path}: unreadable ss3dctl schema metadata") from None
    return FileMeta(
        table=meta[META_TABLE].decode(),
        schema_version=version,
        step=meta.get(META_STEP, b"").decode(),
        round=round_,
        ss3dctl_version=meta.get(META_SS3DCTL, b"").decode(),
    )


def check_file_schema(schema: pa.Schema, table: str, path: str) -> FileMeta:
    """Check a file's schema against the contract for ``table``; one-line SchemaError otherwise."""
    meta = read_meta(schema, path)
    if meta.table != table and not ({meta.table, table} <= {"boxes", "gt_boxes"}):
        raise SchemaError(f"{path}: is a '{meta.table}' table, expected '{table}'")
    if meta.schema_version > table_version(table):
        raise SchemaError(
            f"{path}: schema version {meta.schema_version} is newer than this ss3dctl "
            f"({__version__}) understands (version {table_version(table)}); upgrade ss3dctl"
        )
    expected = _registry().TABLES[table]
    predates = set(columns_added_after(table, meta.schema_version))
    missing = [f.name for f in expected if f.name not in schema.names and f.name not in predates]
    if missing:
        raise SchemaError(f"{path}: '{table}' table lacks column(s) {', '.join(missing)}")
    # Our writers conform every table to its schema: a column beyond it is a foreign or hand-edited
    # file (and its shards could not be read as one table).
    extra = [name for name in schema.names if name not in expected.names]
    if extra:
        raise SchemaError(f"{path}: column(s) {', '.join(map(shown, extra))} are not part of the '{table}' table "
                          f"(schema version {meta.schema_version})")
    for field in expected:
        if field.name not in schema.names:
            continue  # a column this older file predates (read as null)
        got = schema.field(field.name).type
        if got != field.type:
            raise SchemaError(f"{path}: column '{field.name}' has type {got}, expected {field.type}")
    return meta


def conform(table: pa.Table, name: str) -> pa.Table:
    """Cast a table built in code to the exact schema of ``name`` (column order and types)."""
    schema = _registry().TABLES[name]
    columns = []
    for field in schema:
        if field.name in table.column_names:
            col = table.column(field.name)
            if col.type != field.type:
                col = col.cast(field.type)
        elif field.nullable:
            col = pa.nulls(table.num_rows, field.type)
        else:
            raise SchemaError(f"table '{name}' built without required column '{field.name}'")
        columns.append(col)
    return pa.Table.from_arrays(columns, schema=schema)


def schema_as_json(name: str) -> str:
    """The Arrow schema of a table as JSON (written into schemas/ by `ss3dctl schemas`)."""
    schema = _registry().TABLES[name]
    fields = [{"name": f.name, "type": str(f.type), "nullable": f.nullable} for f in schema]
    return json.dumps({"table": name, "schema_version": table_version(name), "fields": fields}, indent=2)


# ---------------------------------------------------------------- value rules (validated on every read)
#
# Arrow types say what a column holds; these rules say which values are sane. Every shard read through
# ss3dctl.engine.shards.read_shard is checked with validate_values (on the columns that were read), and a
# violation is one SchemaError line: "<file>: row <i> (scene '<id>'): dx is NaN". Rows count from 0
# within the file.

# Headings are stored as float32: an angle wrapped to [-pi, pi) in float64 can round to float32(pi) =
# 3.1415927 (> pi) or float32(-pi) (< -pi), one float32 step (2.4e-7) out. Accept that much, and no more
# than 1e-5 rad: anything further out was never wrapped.
HEADING_TOLERANCE = 1e-5
# LiDAR range is < 250 m for every sensor we know; 1000 m bounds point and box coordinates (and box
# sizes) so values such as 1e30 or +-3e38, finite but absurd, are refused before geometry overflows.
COORD_LIMIT_M = 1000.0
INTENSITY_RANGE = (0.0, 1.0)  # documented for KITTI and synthetic data (schemas/README.md)
# Paired IoU (bank.consistency) is computed in float64 and may exceed 1 by rounding.
IOU_TOLERANCE = 1e-6

DONT_CARE = "DontCare"  # KITTI 2D-only regions: their box columns are NaN by design
FRAMES = ("original", "augmented")
BANK_SOURCES = (SOURCE_SPARSE, SOURCE_PSEUDO)


@dataclass(frozen=True)
class Range:
    """Allowed values of a numeric column: finite and within ``low .. high`` (``text`` for messages)."""

    low: float
    high: float
    text: str
    low_inclusive: bool = True

    def holds(self, values):
        above = values >= self.low if self.low_inclusive else values > self.low
        # NaN compares False both ways, so it fails here as well as +-inf outside a finite bound.
        return above & (values <= self.high) & np.isfinite(values)


FINITE = Range(-float("inf"), float("inf"), "finite")
COORDINATE = Range(-COORD_LIMIT_M, COORD_LIMIT_M, f"in [-{COORD_LIMIT_M:g}, {COORD_LIMIT_M:g}] m")
SIZE = Range(0.0, COORD_LIMIT_M, f"in (0, {COORD_LIMIT_M:g}] m", low_inclusive=False)
HEADING = Range(-math.pi - HEADING_TOLERANCE, math.pi + HEADING_TOLERANCE, "in [-pi, pi)")
UNIT = Range(0.0, 1.0, "in [0, 1]")
IOU = Range(0.0, 1.0 + IOU_TOLERANCE, "in [0, 1]")
NON_NEGATIVE = Range(0.0, float("inf"), ">= 0")
DIFFICULTY = Range(-1, 2, "in -1..2")
OCCLUSION = Range(-1, 3, "in -1..3")

BOX_RANGES = {"x": COORDINATE, "y": COORDINATE, "z": COORDINATE, "dx": SIZE, "dy": SIZE, "dz": SIZE, "heading": HEADING}


@dataclass(frozen=True)
class TableRules:
    """Value rules of one table. ``ranges`` cover numeric and fixed-size-list columns (nulls allowed
    only where the field is nullable); ``allowed`` lists each string column's values; ``key`` columns
    are unique together; ``points`` columns hold ``[x, y, z, intensity]`` clouds; in ``boxes``, rows
    labelled ``DontCare`` are exempt from the box ranges (``dont_care_exempt``)."""

    ranges: dict
    allowed: dict
    non_empty: tuple[str, ...]
    key: tuple[str, ...]
    row_label: tuple[str, str]  # (column, word) naming a row in messages: ("scene_id", "scene")
    points: tuple[str, ...] = ()
    dont_care_exempt: bool = False
    counts_points: bool = False  # num_points equals the length of points
    names: tuple[str, ...] = ("scene_id",)  # columns whose values obey NAME_RULE (they become file names and KITTI words)
    json_rules: tuple = ()  # (column, problem of its JSON object or None): JSON text columns (calib, augment), parsed and checked


def validate_values(table: pa.Table, name: str, where: str) -> None:
    """Check the values of ``table`` (any subset of the columns of table ``name``) against its rules.

    Raises a one-line :class:`SchemaError` naming ``where`` (the file), the row and the problem.
    Checks only what was read: a rule about a column that is absent is skipped.
    """
    rules = _registry().VALUE_RULES.get(name)
    if rules is None or table.num_rows == 0:
        return
    present = set(table.column_names)
    fields = _registry().TABLES[name]
    for field in fields:
        if field.name in present and not field.nullable and table.column(field.name).null_count:
            row = _first(table.column(field.name).is_null())
            raise SchemaError(_at(table, rules, where, row, f"{field.name} is null"))
    for column in rules.non_empty:
        if column in present:
            empty = pc.equal(pc.utf8_length(table.column(column)), 0)
            if pc.any(empty).as_py():
                raise SchemaError(_at(table, rules, where, _first(empty), f"{column} is empty"))
    for column in rules.names:
        if column in present:
            bad = invalid_names(table.column(column))
            if pc.any(bad).as_py():
                row = _first(bad)
                value = table.column(column)[row].as_py()
                raise SchemaError(_at(table, rules, where, row, f"{column} {shown(value)} {name_problem(value)}"))
    for column, allowed in rules.allowed.items():
        if column in present:
            values = table.column(column)
            # is_in says False (not null) for a null, so nulls are excused here; whether a column may
            # hold nulls at all is the nullable check's business above.
            unknown = pc.and_(pc.invert(pc.is_in(values, value_set=pa.array(allowed, pa.string()))), pc.is_valid(values))
            if pc.any(unknown).as_py():
                row = _first(unknown)
                value = table.column(column)[row].as_py()
                raise SchemaError(_at(table, rules, where, row, f"{column} is '{value}', not one of {', '.join(allowed)}"))
    for column, problem_of in rules.json_rules:
        if column in present:
            values = table.column(column)
            for value in pc.unique(values).to_pylist():  # per scene, not per row: few distinct values
                problem = None if value is None else _json_object_problem(value, problem_of)
                if problem is not None:
                    row = _first(pc.fill_null(pc.equal(values, value), False))
                    raise SchemaError(_at(table, rules, where, row, f"{column} {problem}"))
    _check_ranges(table, rules, where, present)
    for column in rules.points:
        if column in present:
            _check_points(table, rules, where, column)
    if rules.counts_points and {"num_points", "points"} <= present:
        lengths = pc.list_value_length(table.column("points")).to_numpy(zero_copy_only=False)
        counts = table.column("num_points").to_numpy(zero_copy_only=False)
        if (lengths != counts).any():
            row = int(np.argmax(lengths != counts))
            raise SchemaError(_at(table, rules, where, row, f"num_points is {counts[row]} but points holds {lengths[row]}"))
    check_unique(table, name, where)


def check_unique(table: pa.Table, name: str, where: str) -> None:
    """Refuse a row whose key columns (``_registry().VALUE_RULES[name].key``) repeat an earlier row's (skipped
    when not all key columns were read)."""
    rules = _registry().VALUE_RULES[name]
    if not rules.key or not set(rules.key) <= set(table.column_names):
        return
    duplicate = duplicate_row(table, rules.key)
    if duplicate is not None:
        row, first = duplicate
        raise SchemaError(_at(table, rules, where, row, f"duplicate {_key_text(table, rules.key, row)} (first at row {first})"))


def duplicate_row(table: pa.Table, key: tuple[str, ...]) -> tuple[int, int] | None:
    """``(row, first row)`` of the first row whose ``key`` values repeat an earlier row's, else None."""
    if table.num_rows < 2:
        return None
    if len(key) == 1:
        distinct = pc.count_distinct(table.column(key[0]), mode="all").as_py()
    else:
        distinct = table.select(list(key)).group_by(list(key)).aggregate([]).num_rows
    if distinct == table.num_rows:
        return None
    seen: dict = {}
    for row, value in enumerate(zip(*(table.column(k).to_pylist() for k in key))):
        if value in seen:
            return row, seen[value]
        seen[value] = row
    return None  # pragma: no cover - distinct count and the scan agree


def check_unique_across(parts, name: str) -> None:
    """Refuse a key of table ``name`` that repeats across ``parts``, ``(where, table)`` pairs (the
    shards of one table); within a part :func:`validate_values` already checked it."""
    rules = _registry().VALUE_RULES[name]
    parts = list(parts)
    if not rules.key or len(parts) < 2 or not all(set(rules.key) <= set(t.column_names) for _, t in parts):
        return
    keys = pa.concat_tables([t.select(list(rules.key)) for _, t in parts])
    if keys.group_by(list(rules.key)).aggregate([]).num_rows == keys.num_rows:
        return  # the usual case, vectorised; the row loop below only finds where the repeat is
    seen: dict = {}
    for where, table in parts:
        for row, value in enumerate(zip(*(table.column(k).to_pylist() for k in rules.key))):
            if value in seen:
                first_where, first_row = seen[value]
                raise SchemaError(_at(table, rules, where, row, f"duplicate {_key_text(table, rules.key, row)} "
                                                                 f"(first in {first_where} row {first_row})"))
            seen[value] = (where, row)


# ---------------------------------------------------------------- helpers of validate_values


def _first(mask) -> int:
    """Index of the first True in a boolean Arrow array or numpy array."""
    if not isinstance(mask, np.ndarray):
        mask = np.asarray(mask.to_numpy(zero_copy_only=False), dtype=bool)
    return int(np.argmax(mask))


def _at(table: pa.Table, rules: TableRules, where: str, row: int, problem: str) -> str:
    column, word = rules.row_label
    label = ""
    if column in table.column_names:
        label = f" ({word} {shown(table.column(column)[row].as_py())})"
    return f"{where}: row {row}{label}: {problem}"


def _key_text(table: pa.Table, key: tuple[str, ...], row: int) -> str:
    values = [table.column(k)[row].as_py() for k in key]
    return ", ".join(f"{k} {v!r}" for k, v in zip(key, values))


def _value_text(value) -> str:
    if np.isnan(value):
        return "NaN"
    if np.isinf(value):
        return "inf" if value > 0 else "-inf"
    return f"{value:g}"


def _numeric(column: pa.ChunkedArray) -> tuple[np.ndarray, np.ndarray | None]:
    """A column as ``(rows, width)`` numbers (fixed-size lists give their width) and its null rows."""
    array = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    nulls = np.asarray(array.is_null().to_numpy(zero_copy_only=False), bool) if array.null_count else None
    if pa.types.is_fixed_size_list(array.type):
        width = array.type.list_size
        # .values ignores the array's own offset: slice it so rows line up.
        flat = array.values.slice(array.offset * width, len(array) * width).to_numpy(zero_copy_only=False)
        return np.asarray(flat).reshape(len(array), width), nulls
    return np.asarray(array.to_numpy(zero_copy_only=False)).reshape(len(array), 1), nulls


def _check_ranges(table: pa.Table, rules: TableRules, where: str, present: set) -> None:
    dont_care = None
    if rules.dont_care_exempt and "label" in present:
        dont_care = np.asarray(pc.equal(table.column("label"), DONT_CARE).to_numpy(zero_copy_only=False), bool)
    for column, allowed in rules.ranges.items():
        if column not in present:
            continue
        values, nulls = _numeric(table.column(column))
        ok = allowed.holds(values)
        if nulls is not None:
            ok |= nulls[:, None]
        if rules.dont_care_exempt and column in BOX_RANGES:
            # DontCare rows carry NaN boxes; without the label column read, a NaN may be one of them.
            ok |= dont_care[:, None] if dont_care is not None else np.isnan(values)
        if not ok.all():
            row, j = np.unravel_index(int(np.argmin(ok)), ok.shape)
            name = column if values.shape[1] == 1 else f"{column}[{j}]"
            raise SchemaError(_at(table, rules, where, int(row), out_of_range(name, values[row, j], allowed)))


def _json_object_problem(text: str, problem_of) -> str | None:
    try:
        data = json.loads(text)
    except ValueError:
        return "is not valid JSON"
    return problem_of(data) if isinstance(data, dict) else "is not a JSON object"


def out_of_range(name: str, value, allowed: Range) -> str:
    """What is wrong with a value outside ``allowed``: ``x is 1e+30 (not in [-1000, 1000] m)``, ``dx is NaN``."""
    detail = "" if not np.isfinite(value) else f" (not {allowed.text})"  # "dx is NaN" says it all
    return f"{name} is {_value_text(value)}{detail}"


_POINT_AXES = ("x", "y", "z", "intensity")


def points_problem(points: np.ndarray) -> tuple[int, str] | None:
    """``(index, problem)`` of the first bad point of an ``(N, 4)`` cloud, else None.

    Points are finite, coordinates within COORD_LIMIT_M and intensity in INTENSITY_RANGE. The common
    case costs a min and a max over the flat buffer (NaN propagates through both; the intensity range
    lies inside the coordinate bound) and over a contiguous copy of the intensities, a small share of
    reading the shard (a per-axis ``max(axis=0)`` strides through memory and is far slower). Only a
    failing cloud is scanned point by point."""
    low_i, high_i = INTENSITY_RANGE
    if len(points) == 0:
        return None
    flat = points.reshape(-1)
    intensity = np.ascontiguousarray(points[:, 3])
    if (flat.max() <= COORD_LIMIT_M and flat.min() >= -COORD_LIMIT_M
            and intensity.min() >= low_i and intensity.max() <= high_i):
        return None
    ok = np.empty(points.shape, bool)
    ok[:, :3] = COORDINATE.holds(points[:, :3])
    ok[:, 3] = Range(low_i, high_i, "").holds(points[:, 3])
    index, axis = (int(v) for v in np.unravel_index(int(np.argmin(ok)), ok.shape))
    text = f"in [{low_i:g}, {high_i:g}]" if axis == 3 else COORDINATE.text
    value = points[index, axis]
    return index, f"{_POINT_AXES[axis]} is {_value_text(value)}" + (f" (not {text})" if np.isfinite(value) else "")


def _check_points(table: pa.Table, rules: TableRules, where: str, column: str) -> None:
    """:func:`points_problem` on each chunk's flat float32 buffer (no per-row work)."""
    row_base = 0
    for chunk in table.column(column).chunks:
        offsets = chunk.offsets.to_numpy()
        cloud = chunk.values  # the unsliced child: offsets index into it
        if cloud.null_count:
            row = int(np.searchsorted(offsets, _first(cloud.is_null()), side="right") - 1)
            raise SchemaError(_at(table, rules, where, row_base + row, f"{column} holds a null point"))
        flat = cloud.values.slice(cloud.offset * 4, len(cloud) * 4).to_numpy(zero_copy_only=False)
        problem = points_problem(np.asarray(flat).reshape(-1, 4)[offsets[0] : offsets[-1]])
        if problem is not None:
            index = problem[0] + int(offsets[0])
            row = int(np.searchsorted(offsets, index, side="right") - 1)
            point = index - int(offsets[row])
            raise SchemaError(_at(table, rules, where, row_base + row, f"{column} point {point} {problem[1]}"))
        row_base += len(chunk)


# ---------------------------------------------------------------- column helpers (points and box columns)


def points_to_arrow(clouds: Sequence[np.ndarray]) -> pa.Array:
    """List of ``(N_i, 4)`` float32 clouds -> a ``list<fixed_size_list<float32, 4>>`` array."""
    counts = np.array([len(c) for c in clouds], dtype=np.int64)
    offsets = np.zeros(len(clouds) + 1, dtype=np.int32)
    np.cumsum(counts, out=offsets[1:])
    if len(clouds):
        flat = np.concatenate([np.ascontiguousarray(c, dtype=np.float32).reshape(-1, 4) for c in clouds])
    else:
        flat = np.zeros((0, 4), np.float32)
    values = pa.FixedSizeListArray.from_arrays(pa.array(flat.reshape(-1), type=pa.float32()), 4)
    return pa.ListArray.from_arrays(pa.array(offsets, type=pa.int32()), values)


def points_from_arrow(column: pa.ChunkedArray | pa.Array) -> list[np.ndarray]:
    """Inverse of :func:`points_to_arrow`: a list of ``(N_i, 4)`` float32 arrays (zero-copy views)."""
    if isinstance(column, pa.ChunkedArray):
        chunks = column.chunks
    else:
        chunks = [column]
    out: list[np.ndarray] = []
    for chunk in chunks:
        # ListArray.offsets index into ListArray.values (the unsliced child), so use both together.
        offsets = chunk.offsets.to_numpy()
        flat = chunk.values.flatten().to_numpy(zero_copy_only=False).reshape(-1, 4)
        for i in range(len(chunk)):
            out.append(flat[offsets[i] : offsets[i + 1]])
    return out


def boxes_from_table(table: pa.Table) -> np.ndarray:
    """``(N, 7)`` float64 box array from a table with the box columns."""
    if table.num_rows == 0:
        return np.zeros((0, 7), np.float64)
    return np.stack([table.column(c).to_numpy().astype(np.float64) for c in BOX_COLUMNS], axis=1)


def box_columns(boxes: np.ndarray) -> dict[str, np.ndarray]:
    boxes = np.asarray(boxes, dtype=np.float32).reshape(-1, 7)
    return {c: boxes[:, i] for i, c in enumerate(BOX_COLUMNS)}
