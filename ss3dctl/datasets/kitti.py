"""KITTI 3D-object ingest: velodyne ``.bin`` + ``label_2`` + ``calib`` -> aligned scenes/boxes shards.

Layout read (``ROOT`` may be the object root or its ``training/`` folder itself)::

    ROOT/training/velodyne/<id>.bin           float32 x, y, z, intensity (or velodyne_reduced/)
    ROOT/training/label_2/<id>.txt            15 fields per object, camera (rectified) frame
    ROOT/training/calib/<id>.txt              P0..P3, R0_rect, Tr_velo_to_cam, Tr_imu_to_velo

Camera labels become LiDAR boxes (ARCHITECTURE.md): the bottom centre goes rect -> LiDAR through the
inverse of ``R0_rect @ Tr_velo_to_cam`` (4x4 homogeneous), then ``z += h/2``, ``dx, dy, dz = l, w, h``
and ``heading = wrap(-(ry + pi/2))``. :func:`lidar_to_camera_boxes` is the exact inverse (export).

Every input problem raises a one-line :class:`~ss3dctl.errors.InputError` naming the file (and line).
Labels, calibs and file sizes of all frames are checked before anything is written; point contents
are checked while loading, inside a :class:`~ss3dctl.shards.StepOutput` that rolls back on failure,
so bad input never leaves partial output.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from ss3dctl.dataset import DatasetStats, read_back_shard, scene_shard_done, write_scene_shard
from ss3dctl.errors import ConfigError, InputError
from ss3dctl.executor import run_tasks
from ss3dctl.records import (
    DEFAULT_SCENES_PER_SHARD,
    Boxes,
    Scene,
    check_box_values,
    check_scene_points,
    concat_boxes,
    make_boxes,
)
from ss3dctl.schema import CLASSES, SOURCE_GROUND_TRUTH
from ss3dctl.shards import StepOutput

__all__ = [
    "STEP",
    "Calib",
    "KittiLabels",
    "read_calib",
    "write_calib",
    "read_label",
    "read_velodyne",
    "camera_to_lidar_boxes",
    "lidar_to_camera_boxes",
    "lidar_to_rect",
    "rect_to_lidar",
    "project_to_image",
    "resolve_training_dir",
    "frame_ids",
    "frame_boxes",
    "ingest_kitti",
]

STEP = "ingest-kitti"
DONT_CARE = "DontCare"
LABEL_FIELDS = 15

_VELODYNE_DIRS = (("velodyne", "HDL-64E"), ("velodyne_reduced", "HDL-64E-reduced"))

# ---------------------------------------------------------------- calibration

# key -> (shape, aliases used by some KITTI-derived calib files)
_CALIB_KEYS: dict[str, tuple[tuple[int, int], tuple[str, ...]]] = {
    "P0": ((3, 4), ()),
    "P1": ((3, 4), ()),
    "P2": ((3, 4), ()),
    "P3": ((3, 4), ()),
    "R0_rect": ((3, 3), ("R_rect", "R0")),
    "Tr_velo_to_cam": ((3, 4), ("Tr_velo_cam",)),
    "Tr_imu_to_velo": ((3, 4), ("Tr_imu_velo",)),
}
_CALIB_REQUIRED = ("P2", "R0_rect", "Tr_velo_to_cam")
_CALIB_ORDER = ("P0", "P1", "P2", "P3", "R0_rect", "Tr_velo_to_cam", "Tr_imu_to_velo")


@dataclass(eq=False)
class Calib:
    """One frame's KITTI calibration (float64 matrices). Optional matrices may be ``None``."""

    P2: np.ndarray  # (3, 4) left colour camera projection (rectified)
    R0_rect: np.ndarray  # (3, 3) rectifying rotation
    Tr_velo_to_cam: np.ndarray  # (3, 4) LiDAR -> reference camera
    P0: np.ndarray | None = None
    P1: np.ndarray | None = None
    P3: np.ndarray | None = None
    Tr_imu_to_velo: np.ndarray | None = None

    def __post_init__(self) -> None:
        for key in _CALIB_ORDER:
            value = getattr(self, key)
            if value is None:
                continue
            shape = _CALIB_KEYS[key][0]
            arr = np.asarray(value, dtype=np.float64)
            if arr.size != shape[0] * shape[1]:
                raise ValueError(f"calib {key} must have {shape[0] * shape[1]} values, got {arr.size}")
            setattr(self, key, arr.reshape(shape))

    def rect_from_velo(self) -> np.ndarray:
        """4x4 homogeneous LiDAR -> rectified camera: ``R0_rect @ Tr_velo_to_cam``."""
        r0 = np.eye(4)
        r0[:3, :3] = self.R0_rect
        tr = np.eye(4)
        tr[:3, :4] = self.Tr_velo_to_cam
        return r0 @ tr

    def velo_from_rect(self) -> np.ndarray:
        """4x4 homogeneous rectified camera -> LiDAR (inverse of :meth:`rect_from_velo`)."""
        return np.linalg.inv(self.rect_from_velo())

    def to_dict(self) -> dict:
        """JSON-able ``{key: nested row lists}`` of the matrices present (stored in ``scenes.calib``)."""
        return {key: getattr(self, key).tolist() for key in _CALIB_ORDER if getattr(self, key) is not None}

    @classmethod
    def from_dict(cls, d: Mapping) -> "Calib":
        """Inverse of :meth:`to_dict` (nested or flat lists); ``ValueError`` if a required key is missing."""
        missing = [k for k in _CALIB_REQUIRED if k not in d or d[k] is None]
        if missing:
            raise ValueError(f"calib lacks {', '.join(missing)}")
        return cls(**{k: (None if d.get(k) is None else np.asarray(d[k], np.float64)) for k in _CALIB_ORDER if k in d})


def _as_calib(calib) -> Calib:
    if isinstance(calib, Calib):
        return calib
    if isinstance(calib, Mapping):
        return Calib.from_dict(calib)
    raise TypeError(f"calib must be a Calib or a dict, got {type(calib).__name__}")


def read_calib(path: Path) -> Calib:
    """Read a KITTI calib text file (``KEY: v v v ...`` per line). P2, R0_rect, Tr_velo_to_cam required."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise InputError(f"{path}: no such calib file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: unreadable calib file ({type(exc).__name__})") from None
    alias = {name: key for key, (_, names) in _CALIB_KEYS.items() for name in (key, *names)}
    found: dict[str, np.ndarray] = {}
    for lineno, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        if ":" not in line:
            raise InputError(f"{path}:{lineno}: calib line is not 'KEY: values'")
        name, _, values = line.partition(":")
        key = alias.get(name.strip())
        if key is None:
            continue  # unknown keys (e.g. extra cameras) are ignored
        shape = _CALIB_KEYS[key][0]
        try:
            arr = np.array([float(v) for v in values.split()], dtype=np.float64)
        except ValueError:
            raise InputError(f"{path}:{lineno}: calib {key} has a non-numeric value") from None
        if arr.size != shape[0] * shape[1]:
            raise InputError(f"{path}:{lineno}: calib {key} has {arr.size} values, expected {shape[0] * shape[1]}")
        if not np.isfinite(arr).all():
            raise InputError(f"{path}:{lineno}: calib {key} has NaN or infinite values")
        found[key] = arr.reshape(shape)
    for key in _CALIB_REQUIRED:
        if key not in found:
            raise InputError(f"{path}: calib lacks key '{key}'")
    calib = Calib(**found)
    if abs(np.linalg.det(calib.rect_from_velo())) < 1e-9:
        raise InputError(f"{path}: R0_rect @ Tr_velo_to_cam is singular")
    return calib


def write_calib(path: Path, calib) -> None:
    """Write the standard KITTI calib text (P0..P3, R0_rect, Tr_velo_to_cam, Tr_imu_to_velo, ``%.12e``).

    KITTI tools expect all seven keys; a matrix missing from ``calib`` is written as P2 (for P0, P1,
    P3) or ``[I | 0]`` (Tr_imu_to_velo). The file is written atomically.
    """
    from ss3dctl.shards import atomic_write_bytes

    calib = _as_calib(calib)
    lines = []
    for key in _CALIB_ORDER:
        value = getattr(calib, key)
        if value is None:
            value = calib.P2 if key.startswith("P") else np.eye(4)[:3]
        lines.append(f"{key}: " + " ".join(f"{v:.12e}" for v in np.asarray(value, np.float64).reshape(-1)))
    atomic_write_bytes(Path(path), ("\n".join(lines) + "\n").encode())


# ---------------------------------------------------------------- frame conversions


def _points_xyz(points) -> np.ndarray:
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim == 1 and pts.size == 0:
        pts = pts.reshape(0, 3)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"points must have shape (N, 3+), got {pts.shape}")
    return pts[:, :3]


def _transform(matrix: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    return xyz @ matrix[:3, :3].T + matrix[:3, 3]


def lidar_to_rect(points, calib) -> np.ndarray:
    """LiDAR ``(N, 3+)`` -> rectified camera ``(N, 3)`` coordinates."""
    return _transform(_as_calib(calib).rect_from_velo(), _points_xyz(points))


def rect_to_lidar(points, calib) -> np.ndarray:
    """Rectified camera ``(N, 3+)`` -> LiDAR ``(N, 3)`` coordinates."""
    return _transform(_as_calib(calib).velo_from_rect(), _points_xyz(points))


def project_to_image(points, calib) -> tuple[np.ndarray, np.ndarray]:
    """Project LiDAR points ``(N, 3+)`` into the P2 image: ``(uv (N, 2), depth (N,))``.

    ``depth`` is the rectified-camera z; points with ``depth <= 0`` lie behind the camera (their uv is
    meaningless, test ``depth > 0`` before using it).
    """
    calib = _as_calib(calib)
    rect = lidar_to_rect(points, calib)
    hom = np.concatenate([rect, np.ones((len(rect), 1))], axis=1) @ calib.P2.T
    depth = hom[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = hom[:, :2] / depth[:, None]
    return uv, rect[:, 2].copy()


def _as_box_array(boxes, name: str) -> np.ndarray:
    arr = np.asarray(boxes, dtype=np.float64)
    if arr.ndim == 1 and arr.size == 0:
        arr = arr.reshape(0, 7)
    if arr.ndim == 1 and arr.shape[0] == 7:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != 7:
        raise ValueError(f"{name} must have shape (N, 7), got {arr.shape}")
    return arr


def camera_to_lidar_boxes(boxes_cam, calib) -> np.ndarray:
    """KITTI camera boxes ``(N, 7) [x, y, z, h, w, l, ry]`` -> LiDAR boxes ``(N, 7)``.

    ``x, y, z`` is the bottom centre in rectified camera coordinates (as in ``label_2``); the result is
    ``[x, y, z, dx, dy, dz, heading]`` with z the geometric centre, ``dx, dy, dz = l, w, h`` and
    ``heading = wrap(-(ry + pi/2))``.
    """
    from ss3dctl.geometry.boxes import wrap_angle

    cam = _as_box_array(boxes_cam, "boxes_cam")
    calib = _as_calib(calib)
    out = np.empty_like(cam)
    out[:, :3] = _transform(calib.velo_from_rect(), cam[:, :3])
    h, w, l = cam[:, 3], cam[:, 4], cam[:, 5]
    out[:, 2] += h / 2.0
    out[:, 3] = l
    out[:, 4] = w
    out[:, 5] = h
    out[:, 6] = np.asarray(wrap_angle(-(cam[:, 6] + np.pi / 2.0)), np.float64).reshape(-1)
    return out


def lidar_to_camera_boxes(boxes, calib) -> np.ndarray:
    """Inverse of :func:`camera_to_lidar_boxes`: LiDAR boxes ``(N, 7)`` -> ``(N, 7) [x, y, z, h, w, l, ry]``
    with ``x, y, z`` the bottom centre in rectified camera coordinates and ``ry`` wrapped to ``[-pi, pi)``."""
    from ss3dctl.geometry.boxes import wrap_angle

    lid = _as_box_array(boxes, "boxes")
    calib = _as_calib(calib)
    bottom = lid[:, :3].copy()
    bottom[:, 2] -= lid[:, 5] / 2.0
    out = np.empty_like(lid)
    out[:, :3] = _transform(calib.rect_from_velo(), bottom)
    out[:, 3] = lid[:, 5]  # h = dz
    out[:, 4] = lid[:, 4]  # w = dy
    out[:, 5] = lid[:, 3]  # l = dx
    out[:, 6] = np.asarray(wrap_angle(-lid[:, 6] - np.pi / 2.0), np.float64).reshape(-1)
    return out


# ---------------------------------------------------------------- labels and point clouds


@dataclass(eq=False)
class KittiLabels:
    """The rows of one ``label_2`` file, in line order (blank lines skipped)."""

    names: list[str] = field(default_factory=list)
    truncation: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    occlusion: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int8))
    alpha: np.ndarray = field(default_factory=lambda: np.zeros(0))
    bbox_2d: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))  # x1, y1, x2, y2 pixels
    boxes_cam: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))  # x, y, z, h, w, l, ry

    def __len__(self) -> int:
        return len(self.names)

    @property
    def dont_care(self) -> np.ndarray:
        return np.array([n == DONT_CARE for n in self.names], dtype=bool)


def read_label(path: Path) -> KittiLabels:
    """Read a ``label_2`` file: ``type trunc occ alpha x1 y1 x2 y2 h w l x y z ry`` per line."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise InputError(f"{path}: no such label file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: unreadable label file ({type(exc).__name__})") from None
    names: list[str] = []
    rows: list[list[float]] = []
    for lineno, line in enumerate(text.splitlines(), 1):
        fields = line.split()
        if not fields:
            continue
        where = f"{path}:{lineno}"
        if len(fields) != LABEL_FIELDS:
            raise InputError(f"{where}: label line has {len(fields)} fields, expected {LABEL_FIELDS}")
        name = fields[0]
        try:
            values = [float(v) for v in fields[1:]]
        except ValueError:
            raise InputError(f"{where}: label line has a non-numeric field") from None
        occ = values[1]
        if not math.isfinite(occ) or occ != int(occ) or not -1 <= occ <= 3:
            raise InputError(f"{where}: occlusion '{fields[2]}' is not an integer in -1..3")
        if not all(math.isfinite(v) for v in values[3:7]):
            raise InputError(f"{where}: 2D box has NaN or infinite values")
        if name != DONT_CARE:
            if not all(math.isfinite(v) for v in values):
                raise InputError(f"{where}: {name} label has NaN or infinite values")
            h, w, l = values[7:10]
            if h <= 0 or w <= 0 or l <= 0:
                raise InputError(f"{where}: {name} box has non-positive size (h={h:g}, w={w:g}, l={l:g})")
        names.append(name)
        rows.append(values)
    if not rows:
        return KittiLabels()
    v = np.asarray(rows, dtype=np.float64)
    return KittiLabels(
        names=names,
        truncation=v[:, 0].astype(np.float32),
        occlusion=v[:, 1].astype(np.int8),
        alpha=v[:, 2],
        bbox_2d=v[:, 3:7],
        boxes_cam=np.concatenate([v[:, 10:13], v[:, 7:10], v[:, 13:14]], axis=1),
    )


def _check_velodyne_file(path: Path) -> None:
    try:
        size = path.stat().st_size
    except FileNotFoundError:
        raise InputError(f"{path}: no such point cloud file") from None
    if size % 16:
        raise InputError(f"{path}: size {size} bytes is not a multiple of 16 (float32 x, y, z, intensity)")
    if size == 0:
        raise InputError(f"{path}: empty scene (no points)")


def read_velodyne(path: Path) -> np.ndarray:
    """A KITTI ``.bin`` as ``(N, 4)`` float32 ``[x, y, z, intensity]``; InputError if malformed."""
    path = Path(path)
    _check_velodyne_file(path)
    try:
        points = np.fromfile(path, dtype="<f4").reshape(-1, 4)
    except OSError as exc:
        raise InputError(f"{path}: unreadable point cloud ({type(exc).__name__})") from None
    check_scene_points(points, str(path))
    return points.astype(np.float32, copy=False)


# ---------------------------------------------------------------- per-frame conversion (pure)


@dataclass(frozen=True, eq=False)
class _FrameTask:
    frame_id: str
    frame_index: int
    velo_path: str
    label_path: str
    source: str
    sensor: str
    labels: KittiLabels
    calib: Calib


def _difficulty(labels: KittiLabels) -> np.ndarray:
    from ss3dctl.evaluate import kitti_difficulty

    n = len(labels)
    if n == 0:
        return np.zeros(0, np.int8)
    height = labels.bbox_2d[:, 3] - labels.bbox_2d[:, 1]
    diff = np.asarray(kitti_difficulty(height, labels.occlusion, labels.truncation), dtype=np.int8).reshape(n)
    keep = np.array([name in CLASSES for name in labels.names], dtype=bool)
    return np.where(keep, diff, np.int8(-1)).astype(np.int8)


def frame_boxes(frame_id: str, labels: KittiLabels, calib: Calib, points: np.ndarray) -> Boxes:
    """The ``boxes`` rows of one frame: LiDAR boxes (NaN for DontCare), difficulty, points per box."""
    from ss3dctl.geometry.inside import count_points_in_boxes

    n = len(labels)
    real = ~labels.dont_care
    boxes = np.full((n, 7), np.nan, np.float64)
    num_points = np.zeros(n, np.int32)
    if real.any():
        boxes[real] = camera_to_lidar_boxes(labels.boxes_cam[real], calib)
        num_points[real] = count_points_in_boxes(points, boxes[real])
    return make_boxes(
        scene_id=np.full(n, frame_id, dtype=object),
        label=np.asarray(labels.names, dtype=object),
        boxes=boxes,
        difficulty=_difficulty(labels),
        num_points=num_points,
        source=SOURCE_GROUND_TRUTH,
        score=1.0,
        box_index=np.arange(n, dtype=np.int32),
        truncation=labels.truncation,
        occlusion=labels.occlusion,
        bbox_2d=labels.bbox_2d,
    )


def _load_frame(task: _FrameTask) -> tuple[Scene, Boxes]:
    points = read_velodyne(Path(task.velo_path))
    boxes = frame_boxes(task.frame_id, task.labels, task.calib, points)
    check_box_values(boxes, task.label_path)
    scene = Scene(
        scene_id=task.frame_id,
        points=points,
        sequence_id="kitti",
        frame_index=task.frame_index,
        timestamp_ns=0,
        ego_pose=np.eye(4),
        sensor=task.sensor,
        source=task.source,
        calib=task.calib.to_dict(),
    )
    return scene, boxes


# ---------------------------------------------------------------- frame listing


def resolve_training_dir(root: Path) -> tuple[Path, Path, str]:
    """``(training dir, velodyne dir, sensor)`` for a KITTI object root or its ``training/`` folder."""
    root = Path(root)
    if not root.is_dir():
        raise InputError(f"{root}: no such KITTI root folder")
    for training in (root / "training", root):
        for name, sensor in _VELODYNE_DIRS:
            if (training / name).is_dir():
                return training, training / name, sensor
    raise InputError(f"{root}: not a KITTI object root (no training/velodyne or training/velodyne_reduced folder)")


def frame_ids(velodyne_dir: Path, split: Path | None = None) -> list[str]:
    """Frame ids: every ``*.bin`` in ``velodyne_dir`` (sorted), or those listed in ``split`` (file order)."""
    velodyne_dir = Path(velodyne_dir)
    if split is None:
        ids = sorted(p.stem for p in velodyne_dir.glob("*.bin"))
        if not ids:
            raise InputError(f"{velodyne_dir}: no .bin point cloud files")
        return ids
    split = Path(split)
    try:
        text = split.read_text()
    except FileNotFoundError:
        raise InputError(f"{split}: no such split file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{split}: unreadable split file ({type(exc).__name__})") from None
    ids: list[str] = []
    seen: dict[str, int] = {}
    for lineno, line in enumerate(text.splitlines(), 1):
        frame = line.strip()
        if not frame or frame.startswith("#"):
            continue
        if frame.endswith(".bin"):
            frame = frame[:-4]
        if len(frame.split()) != 1 or "/" in frame or "\\" in frame or frame in (".", ".."):
            raise InputError(f"{split}:{lineno}: '{frame}' is not a frame id")
        if frame in seen:
            raise InputError(f"{split}:{lineno}: frame '{frame}' already listed on line {seen[frame]}")
        if not (velodyne_dir / f"{frame}.bin").is_file():
            raise InputError(f"{split}:{lineno}: frame '{frame}' has no point cloud {velodyne_dir / (frame + '.bin')}")
        seen[frame] = lineno
        ids.append(frame)
    if not ids:
        raise InputError(f"{split}: split file lists no frames")
    return ids


def _frame_index(frame: str, position: int) -> int:
    return int(frame) if frame.isdigit() and int(frame) < 2**31 else position


def _prepare_tasks(training: Path, velodyne: Path, sensor: str, ids: Sequence[str]) -> list[_FrameTask]:
    """Check every file of every frame (existence, .bin size, labels, calibs) before anything is written."""
    tasks = []
    for position, frame in enumerate(ids):
        velo = velodyne / f"{frame}.bin"
        _check_velodyne_file(velo)
        label_path = training / "label_2" / f"{frame}.txt"
        labels = read_label(label_path)
        calib = read_calib(training / "calib" / f"{frame}.txt")
        tasks.append(
            _FrameTask(
                frame_id=frame,
                frame_index=_frame_index(frame, position),
                velo_path=str(velo),
                label_path=str(label_path),
                source=f"kitti:{training.name}/{velodyne.name}/{frame}.bin",
                sensor=sensor,
                labels=labels,
                calib=calib,
            )
        )
    return tasks


# ---------------------------------------------------------------- summary


# ---------------------------------------------------------------- entry point


def _ids_digest(ids: Sequence[str]) -> str:
    return hashlib.sha256("\n".join(ids).encode()).hexdigest()


def ingest_kitti(
    root: Path,
    out: Path,
    split: Path | None = None,
    workers: int = 1,
    per_shard: int = DEFAULT_SCENES_PER_SHARD,
) -> dict:
    """Ingest a KITTI object ``root`` (or its ``training/`` folder) into ``out``; returns the summary.

    The step's settings (input folder, frame ids, scenes per shard) are stamped into ``out``: a rerun
    with the same settings on a complete output does nothing and reports ``skipped: True``; after an
    interrupted run it keeps the complete shards and writes the rest; other settings are refused.
    """
    if int(per_shard) < 1:
        raise ConfigError(f"per_shard must be >= 1, got {per_shard}")
    per_shard = int(per_shard)
    out = Path(out)
    training, velodyne, sensor = resolve_training_dir(Path(root))
    ids = frame_ids(velodyne, split)
    config = {
        "root": str(training.resolve()),
        "velodyne": velodyne.name,
        "frames": len(ids),
        "frame_ids_sha256": _ids_digest(ids),
        "per_shard": per_shard,
    }
    head = {
        "step": STEP,
        "out": str(out),
        "root": str(training),
        "split": None if split is None else str(split),
        "sensor": sensor,
    }
    n_shards = (len(ids) + per_shard - 1) // per_shard
    step_out = StepOutput(out, STEP, config=config)  # refuses another step's folder or other settings

    if step_out.finished and all(scene_shard_done(step_out, i) for i in range(n_shards)):
        stats = DatasetStats()
        for index in range(n_shards):
            stats.add(*read_back_shard(step_out, index))
        return stats.summary(**head, shards=n_shards, shards_reused=n_shards, skipped=True)

    tasks = _prepare_tasks(training, velodyne, sensor, ids)  # all labels, calibs, .bin sizes
    chunks = [tasks[start : start + per_shard] for start in range(0, len(tasks), per_shard)]
    stats = DatasetStats()
    with step_out:
        todo: list[int] = []
        for index in range(len(chunks)):
            if scene_shard_done(step_out, index):
                stats.add(*read_back_shard(step_out, index))
            else:
                todo.append(index)
        reused = len(chunks) - len(todo)
        pending = [task for index in todo for task in chunks[index]]
        results = run_tasks(_load_frame, pending, workers=workers, desc="ingest kitti")
        for index in todo:
            scenes: list[Scene] = []
            parts: list[Boxes] = []
            for _ in chunks[index]:
                scene, boxes = next(results)
                scenes.append(scene)
                parts.append(boxes)
            shard_boxes = concat_boxes(parts)
            write_scene_shard(step_out, index, scenes, shard_boxes)
            stats.add([len(s.points) for s in scenes], shard_boxes)
        summary = stats.summary(**head, shards=len(chunks), shards_reused=reused, skipped=False)
        step_out.write_summary(summary)
        step_out.finish()
    return summary
