"""The Feather files of an Argoverse 2 sensor log, read with pyarrow and checked.

- ``sensors/lidar/<timestamp_ns>.feather``: ``x, y, z`` (float16 in the release, ego-vehicle frame),
  ``intensity`` (uint8, 0-255), ``laser_number``, ``offset_ns``; only the first four are read, and
  intensity is divided by 255 into the [0, 1] of our ``points``.
- ``annotations.feather``: every cuboid of the log, one row each, keyed by ``timestamp_ns`` (a LiDAR
  sweep's timestamp): ``track_uuid, category, length_m, width_m, height_m, qw, qx, qy, qz, tx_m,
  ty_m, tz_m, num_interior_pts``. ``t*_m`` is the box centre in the ego frame; the quaternion is
  scalar first (w, x, y, z) and rotates the box frame into the ego frame, so the heading is the yaw
  of that rotation, ``atan2(R[1, 0], R[0, 0])`` (AV2 cuboids carry no roll or pitch).
- ``city_SE3_egovehicle.feather``: one ego pose per timestamp, ``timestamp_ns, qw, qx, qy, qz, tx_m,
  ty_m, tz_m``; ``p_city = R p_ego + t``, which is our ``ego_pose`` (world <- LiDAR, the sweep being
  in the ego frame). A sweep's pose is the row of exactly its timestamp, as the devkit takes it.

Every problem (no such file, not Feather, a missing column, a column of the wrong type, a null, a
non-finite value, a non-unit quaternion, a non-positive size) is one :class:`~ss3dctl.errors.InputError`
line naming the file (and the row, counted from 0 in the file).
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import numpy as np
import pyarrow as pa

from ss3dctl.errors import InputError

INTENSITY_MAX = 255.0
QUAT_TOL = 1e-4  # |q| - 1 a stored unit quaternion may show
SWEEP_COLUMNS = ("x", "y", "z", "intensity")
QUAT_COLUMNS = ("qw", "qx", "qy", "qz")
CENTRE_COLUMNS = ("tx_m", "ty_m", "tz_m")
SIZE_COLUMNS = ("length_m", "width_m", "height_m")
POSE_COLUMNS = ("timestamp_ns", *QUAT_COLUMNS, *CENTRE_COLUMNS)
ANNOTATION_COLUMNS = ("timestamp_ns", "track_uuid", "category", *SIZE_COLUMNS, *QUAT_COLUMNS, *CENTRE_COLUMNS, "num_interior_pts")
STRING_COLUMNS = ("track_uuid", "category")
INTEGER_COLUMNS = ("timestamp_ns", "num_interior_pts")


def quaternion_matrix(w: float, x: float, y: float, z: float) -> np.ndarray:
    """3x3 rotation of a scalar-first unit quaternion (not normalised: a non-unit one gives a non-rigid matrix)."""
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def quaternion_yaw(quat_wxyz: np.ndarray) -> np.ndarray:
    """Yaw about +z, ``atan2(R[1, 0], R[0, 0])``, of ``(N, 4)`` scalar-first quaternions."""
    w, x, y, z = np.asarray(quat_wxyz, np.float64).reshape(-1, 4).T
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


# ---------------------------------------------------------------- Feather tables


def feather_schema(path: Path) -> pa.Schema:
    """The schema of a Feather file without reading its data. AV2 ships Feather v2 (an Arrow IPC
    file, compressed or not); the deprecated v1 is refused as unreadable with the rest."""
    import pyarrow.ipc as ipc

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    try:
        with pa.memory_map(str(path)) as source:
            return ipc.open_file(source).schema
    except (pa.ArrowException, OSError, ValueError) as exc:
        raise InputError(f"{path}: unreadable Feather file ({type(exc).__name__})") from None


def _check_columns(path: Path, schema: pa.Schema, columns: Iterable[str]) -> None:
    missing = [c for c in columns if c not in schema.names]
    if missing:
        raise InputError(f"{path}: lacks column(s) {', '.join(missing)}")
    for name in columns:
        kind = schema.field(name).type
        if name in STRING_COLUMNS:
            ok = pa.types.is_string(kind) or pa.types.is_large_string(kind)
        elif name in INTEGER_COLUMNS:
            ok = pa.types.is_integer(kind)
        else:
            ok = pa.types.is_integer(kind) or pa.types.is_floating(kind)
        if not ok:
            want = "text" if name in STRING_COLUMNS else "an integer" if name in INTEGER_COLUMNS else "a number"
            raise InputError(f"{path}: column '{name}' is {kind}, expected {want}")


def read_feather(path: Path, columns: tuple[str, ...]) -> dict[str, np.ndarray]:
    """The named columns of a Feather file as numpy arrays (strings as object arrays); one line on
    a missing file, an unreadable one, a missing or mistyped column, or a null."""
    import pyarrow.feather as feather

    path = Path(path)
    _check_columns(path, feather_schema(path), columns)
    try:
        table = feather.read_table(str(path), columns=list(columns), memory_map=False)
    except (pa.ArrowException, OSError, ValueError) as exc:
        raise InputError(f"{path}: unreadable Feather file ({type(exc).__name__})") from None
    out = {}
    for name in columns:
        column = table.column(name)
        if column.null_count:
            row = int(np.nonzero(np.asarray(column.is_null()))[0][0])
            raise InputError(f"{path}: row {row}: column '{name}' is empty (null)")
        if name in STRING_COLUMNS:
            out[name] = np.asarray(column.to_pylist(), dtype=object)
        elif name in INTEGER_COLUMNS:
            out[name] = column.to_numpy().astype(np.int64)
        else:
            out[name] = column.to_numpy().astype(np.float64)
    return out


def _first_bad(path: Path, rows: np.ndarray, mask: np.ndarray, what: str) -> None:
    if mask.any():
        raise InputError(f"{path}: row {int(rows[np.argmax(mask)])}: {what}")


def _quaternions(path: Path, cols: dict[str, np.ndarray], rows: np.ndarray) -> np.ndarray:
    quat = np.stack([cols[c][rows] for c in QUAT_COLUMNS], axis=1)
    _first_bad(path, rows, ~np.isfinite(quat).all(axis=1), "quaternion qw, qx, qy, qz is not finite")
    _first_bad(path, rows, np.abs(np.linalg.norm(quat, axis=1) - 1.0) > QUAT_TOL, "quaternion qw, qx, qy, qz is not a unit quaternion")
    return quat


# ---------------------------------------------------------------- sweeps


def check_sweep_file(path: Path) -> None:
    """A sweep file exists, is Feather and has numeric ``x, y, z, intensity`` (its values are read later)."""
    _check_columns(Path(path), feather_schema(path), SWEEP_COLUMNS)


def read_sweep(path: Path) -> np.ndarray:
    """A ``sensors/lidar/<ts>.feather`` sweep as ``(N, 4)`` float32 with intensity from 0-255 to [0, 1]."""
    from ss3dctl.tables.scenes import check_scene_points

    cols = read_feather(path, SWEEP_COLUMNS)
    intensity = cols["intensity"]
    if len(intensity) and (not np.isfinite(intensity).all() or intensity.min() < 0 or intensity.max() > INTENSITY_MAX):
        raise InputError(f"{path}: intensity outside 0-255")
    points = np.stack([cols["x"], cols["y"], cols["z"], intensity / INTENSITY_MAX], axis=1).astype(np.float32)
    check_scene_points(points, str(path))
    return points


# ---------------------------------------------------------------- annotations


@dataclass(frozen=True, eq=False)
class Cuboids:
    """The cuboids of one sweep, in the order of their rows in ``annotations.feather``."""

    categories: list[str]
    track_ids: list[str]
    boxes: np.ndarray  # (N, 7) ego frame: centre, length, width, height, yaw
    file_num_points: np.ndarray  # (N,) the file's num_interior_pts
    rows: np.ndarray  # (N,) their rows in the file

    def __len__(self) -> int:
        return len(self.categories)

    def digest(self) -> str:
        """What a shard made from these cuboids depends on."""
        h = hashlib.sha256(np.ascontiguousarray(self.boxes, np.float64).tobytes())
        h.update(np.ascontiguousarray(self.file_num_points, np.int64).tobytes())
        h.update("\0".join(self.categories + self.track_ids).encode())
        return h.hexdigest()


def read_annotations(path: Path, timestamps: Iterable[int]) -> dict[int, Cuboids]:
    """The cuboids of each of ``timestamps`` that has rows in ``annotations.feather`` (a timestamp with
    none is absent); refuses a bad value in any of those rows."""
    from ss3dctl.geometry.boxes import wrap_angle

    path = Path(path)
    cols = read_feather(path, ANNOTATION_COLUMNS)
    wanted = np.asarray(sorted(set(int(t) for t in timestamps)), np.int64)
    order = np.argsort(cols["timestamp_ns"], kind="stable")  # keeps file order within a timestamp
    stamps = cols["timestamp_ns"][order]
    out = {}
    for ts in wanted:
        lo, hi = np.searchsorted(stamps, ts, "left"), np.searchsorted(stamps, ts, "right")
        if lo == hi:
            continue
        rows = order[lo:hi]
        centre = np.stack([cols[c][rows] for c in CENTRE_COLUMNS], axis=1)
        size = np.stack([cols[c][rows] for c in SIZE_COLUMNS], axis=1)
        _first_bad(path, rows, ~np.isfinite(np.c_[centre, size]).all(axis=1), "box centre or size is not finite")
        _first_bad(path, rows, (size <= 0).any(axis=1), "non-positive length_m, width_m or height_m")
        counts = cols["num_interior_pts"][rows]
        _first_bad(path, rows, counts < 0, "negative num_interior_pts")
        yaw = wrap_angle(quaternion_yaw(_quaternions(path, cols, rows)))
        out[int(ts)] = Cuboids(
            categories=[str(c) for c in cols["category"][rows]],
            track_ids=[str(t) for t in cols["track_uuid"][rows]],
            boxes=np.c_[centre, size, yaw].astype(np.float64).reshape(-1, 7),
            file_num_points=counts.astype(np.int64),
            rows=rows.astype(np.int64),
        )
    return out


# ---------------------------------------------------------------- ego poses


def read_city_poses(path: Path, timestamps: Iterable[int]) -> dict[int, np.ndarray]:
    """``city_SE3_egovehicle.feather`` -> {timestamp_ns: 4x4 city <- ego} for ``timestamps``; a
    timestamp without a pose is absent; two rows for one timestamp or a non-rigid pose are refused."""
    from ss3dctl.tracking import rigid_problem

    path = Path(path)
    cols = read_feather(path, POSE_COLUMNS)
    index: dict[int, int] = {}
    wanted = set(int(t) for t in timestamps)
    for row, ts in enumerate(cols["timestamp_ns"].tolist()):
        if ts not in wanted:
            continue
        if ts in index:
            raise InputError(f"{path}: rows {index[ts]} and {row} are both the pose of timestamp {ts}")
        index[ts] = row
    poses = {}
    for ts, row in sorted(index.items()):
        rows = np.asarray([row])
        qw, qx, qy, qz = _quaternions(path, cols, rows)[0]
        t = [cols[c][row] for c in CENTRE_COLUMNS]
        if not all(math.isfinite(v) for v in t):
            raise InputError(f"{path}: row {row}: translation tx_m, ty_m, tz_m is not finite")
        m = np.eye(4)
        m[:3, :3] = quaternion_matrix(qw, qx, qy, qz)
        m[:3, 3] = t
        problem = rigid_problem(m)
        if problem:
            raise InputError(f"{path}: row {row}: pose of timestamp {ts} is not a rigid transform: {problem}")
        poses[ts] = m
    return poses
