"""The ``scenes`` table: one row per LiDAR sweep (key ``scene_id``); its schema, value rules,
:class:`Scene` record, builder and reader.

Shards of a dataset are *aligned*: ``boxes/part-00003.parquet`` holds the boxes of exactly the scenes
in ``scenes/part-00003.parquet``, so per-shard steps read one pair and write one pair.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import pyarrow as pa

from ss3dctl.errors import InputError
from ss3dctl.tables.common import points_from_arrow, points_to_arrow
from ss3dctl.tables.common import FINITE, NON_NEGATIVE, POINTS_TYPE, TableRules, check_unique, points_problem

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

def _calib_problem(data: dict) -> str | None:
    from ss3dctl.kitti.format import calib_problem  # the KITTI format knows the matrices

    return calib_problem(data)


RULES = TableRules(
    ranges={"ego_pose": FINITE, "num_points": NON_NEGATIVE},
    allowed={},
    non_empty=("scene_id",),
    key=("scene_id",),
    row_label=("scene_id", "scene"),
    points=("points",),
    counts_points=True,
    json_rules=(("calib", _calib_problem),),
)
KEY = RULES.key

DEFAULT_SCENES_PER_SHARD = 32


@dataclass
class Scene:
    """One LiDAR sweep. ``points`` is ``(N, 4)`` float32 ``[x, y, z, intensity]`` in the LiDAR frame."""

    scene_id: str
    points: np.ndarray
    sequence_id: str = ""
    frame_index: int = 0
    timestamp_ns: int = 0
    ego_pose: np.ndarray = field(default_factory=lambda: np.eye(4))
    sensor: str = ""
    source: str = ""
    calib: dict | None = None


def scenes_to_table(scenes: Sequence[Scene]) -> pa.Table:
    poses = np.stack([np.asarray(s.ego_pose, np.float64).reshape(16) for s in scenes]) if scenes else np.zeros((0, 16))
    return pa.table(
        {
            "scene_id": pa.array([s.scene_id for s in scenes], pa.string()),
            "sequence_id": pa.array([s.sequence_id for s in scenes], pa.string()),
            "frame_index": pa.array([int(s.frame_index) for s in scenes], pa.int32()),
            "timestamp_ns": pa.array([int(s.timestamp_ns) for s in scenes], pa.int64()),
            "ego_pose": pa.FixedSizeListArray.from_arrays(pa.array(poses.reshape(-1), pa.float64()), 16),
            "num_points": pa.array([len(s.points) for s in scenes], pa.int32()),
            "points": points_to_arrow([s.points for s in scenes]),
            "sensor": pa.array([s.sensor for s in scenes], pa.string()),
            "source": pa.array([s.source for s in scenes], pa.string()),
            "calib": pa.array([json.dumps(s.calib) if s.calib is not None else None for s in scenes], pa.string()),
        }
    )


def scenes_from_arrow(table: pa.Table, where: str = "scenes table") -> list[Scene]:
    """Scenes of a ``scenes`` table; SchemaError if a scene_id repeats."""
    check_unique(table, "scenes", where)
    points = points_from_arrow(table.column("points"))
    poses = table.column("ego_pose").combine_chunks().flatten().to_numpy().reshape(-1, 4, 4)
    ids = table.column("scene_id").to_pylist()
    seq = table.column("sequence_id").to_pylist()
    frames = table.column("frame_index").to_pylist()
    stamps = table.column("timestamp_ns").to_pylist()
    sensors = table.column("sensor").to_pylist()
    sources = table.column("source").to_pylist()
    calibs = table.column("calib").to_pylist()
    return [
        Scene(
            scene_id=ids[i],
            points=points[i],
            sequence_id=seq[i],
            frame_index=frames[i],
            timestamp_ns=stamps[i],
            ego_pose=poses[i],
            sensor=sensors[i],
            source=sources[i],
            calib=json.loads(calibs[i]) if calibs[i] else None,
        )
        for i in range(table.num_rows)
    ]


def check_scene_points(points: np.ndarray, where: str) -> None:
    """One-line InputError for an empty cloud or a bad point (the points rule of the ``scenes``
    table: finite, ``|x|, |y|, |z| <= common.COORD_LIMIT_M``, intensity in ``common.INTENSITY_RANGE``)."""
    if len(points) == 0:
        raise InputError(f"{where}: empty scene (no points)")
    points = np.asarray(points, np.float32).reshape(-1, 4)
    problem = points_problem(points)
    if problem is None:
        return
    index, detail = problem
    if not np.isfinite(points[index, :3]).all():
        raise InputError(f"{where}: NaN or infinite point coordinates (point {index} {detail})")
    raise InputError(f"{where}: point {index} {detail}")
