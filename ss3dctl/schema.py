"""The data contract: one Arrow schema per table, file metadata, and validation on read.

Tables (one folder each inside a dataset: ``DIR/TABLE/part-NNNNN.parquet``):

- ``scenes``      one row per LiDAR sweep; points float32 ``[x, y, z, intensity]`` in the LiDAR frame.
- ``boxes``       one row per 3D box (ground truth, sparse annotation, pseudo label or prediction).
- ``gt_boxes``    same columns as ``boxes``: the hidden full ground truth, read by evaluation only.
- ``bank``        the instance bank: one row per instance with its points in the box's own frame.
- ``predictions`` detector output: box columns, score, class probabilities, loss, round and pass.

Every file carries metadata (table, schema version, producing step, round, ss3dctl version).
Readers call :func:`check_file_schema`, which raises :class:`SchemaError` with one line.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import pyarrow as pa

from ss3dctl import __version__
from ss3dctl.errors import SchemaError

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
BOX_SOURCES = (SOURCE_GROUND_TRUTH, SOURCE_SPARSE, SOURCE_PSEUDO, SOURCE_PREDICTION, SOURCE_SAMPLED)

# A point cloud column: list of [x, y, z, intensity] float32 rows.
POINTS_TYPE = pa.list_(pa.list_(pa.float32(), 4))

META_TABLE = b"ss3dctl.table"
META_VERSION = b"ss3dctl.schema_version"
META_STEP = b"ss3dctl.step"
META_ROUND = b"ss3dctl.round"
META_SS3DCTL = b"ss3dctl.version"


def _box_fields() -> list[pa.Field]:
    return [pa.field(name, pa.float32(), nullable=False) for name in BOX_COLUMNS]


SCENES = pa.schema(
    [
        pa.field("scene_id", pa.string(), nullable=False),
        pa.field("sequence_id", pa.string(), nullable=False),
        pa.field("frame_index", pa.int32(), nullable=False),
        pa.field("timestamp_ns", pa.int64(), nullable=False),
        pa.field("ego_pose", pa.list_(pa.float64(), 16), nullable=False),  # row-major 4x4 world<-lidar
        pa.field("num_points", pa.int32(), nullable=False),
        pa.field("points", POINTS_TYPE, nullable=False),
        pa.field("sensor", pa.string(), nullable=False),  # e.g. "HDL-64E", "synthetic-64"
        pa.field("source", pa.string(), nullable=False),  # e.g. "kitti:training/velodyne/000000.bin"
        pa.field("calib", pa.string(), nullable=True),  # JSON: KITTI P2, R0_rect, Tr_velo_to_cam (or null)
    ]
)

BOXES = pa.schema(
    [
        pa.field("scene_id", pa.string(), nullable=False),
        pa.field("box_index", pa.int32(), nullable=False),  # position of the box in its source scene
        pa.field("label", pa.string(), nullable=False),
        *_box_fields(),
        pa.field("difficulty", pa.int8(), nullable=False),  # 0 easy, 1 moderate, 2 hard, -1 ignored
        pa.field("num_points", pa.int32(), nullable=False),
        pa.field("source", pa.string(), nullable=False),
        pa.field("track_id", pa.string(), nullable=True),
        pa.field("score", pa.float32(), nullable=False),  # 1.0 for annotations
        pa.field("truncation", pa.float32(), nullable=True),
        pa.field("occlusion", pa.int8(), nullable=True),
        pa.field("bbox_2d", pa.list_(pa.float32(), 4), nullable=True),  # KITTI image box, if any
    ]
)

BANK = pa.schema(
    [
        pa.field("instance_id", pa.string(), nullable=False),  # unique in the bank
        pa.field("scene_id", pa.string(), nullable=False),
        pa.field("label", pa.string(), nullable=False),
        *_box_fields(),
        pa.field("source", pa.string(), nullable=False),  # sparse_annotation | pseudo
        pa.field("round_added", pa.int32(), nullable=False),  # 0 = the sparse annotations
        pa.field("score", pa.float32(), nullable=False),
        pa.field("cls_loss", pa.float32(), nullable=True),  # DLF criterion value
        pa.field("consistency", pa.float32(), nullable=True),  # DCS criterion value (paired IoU)
        pa.field("num_points", pa.int32(), nullable=False),  # DCF criterion value
        pa.field("difficulty", pa.int8(), nullable=False),
        pa.field("points", POINTS_TYPE, nullable=False),  # in the box's own frame
    ]
)

PREDICTIONS = pa.schema(
    [
        pa.field("scene_id", pa.string(), nullable=False),
        pa.field("label", pa.string(), nullable=False),
        *_box_fields(),
        pa.field("score", pa.float32(), nullable=False),
        pa.field("class_probs", pa.list_(pa.float32(), len(CLASSES)), nullable=True),
        pa.field("cls_loss", pa.float32(), nullable=True),
        pa.field("round", pa.int32(), nullable=False),
        pa.field("pass_id", pa.string(), nullable=False),  # plain | aug | nonms | external
        pa.field("frame", pa.string(), nullable=False),  # "original" or "augmented"
        pa.field("augment", pa.string(), nullable=True),  # JSON of the GlobalAugment, if any
        pa.field("model_id", pa.string(), nullable=False),
    ]
)

TABLES: dict[str, pa.Schema] = {
    "scenes": SCENES,
    "boxes": BOXES,
    "gt_boxes": BOXES,
    "bank": BANK,
    "predictions": PREDICTIONS,
}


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
            META_VERSION: str(SCHEMA_VERSION).encode(),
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
    if meta.schema_version > SCHEMA_VERSION:
        raise SchemaError(
            f"{path}: schema version {meta.schema_version} is newer than this ss3dctl "
            f"({__version__}) understands (version {SCHEMA_VERSION}); upgrade ss3dctl"
        )
    expected = TABLES[table]
    missing = [f.name for f in expected if f.name not in schema.names]
    if missing:
        raise SchemaError(f"{path}: '{table}' table lacks column(s) {', '.join(missing)}")
    for field in expected:
        got = schema.field(field.name).type
        if got != field.type:
            raise SchemaError(f"{path}: column '{field.name}' has type {got}, expected {field.type}")
    return meta


def conform(table: pa.Table, name: str) -> pa.Table:
    """Cast a table built in code to the exact schema of ``name`` (column order and types)."""
    schema = TABLES[name]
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
    schema = TABLES[name]
    fields = [{"name": f.name, "type": str(f.type), "nullable": f.nullable} for f in schema]
    return json.dumps({"table": name, "schema_version": SCHEMA_VERSION, "fields": fields}, indent=2)
