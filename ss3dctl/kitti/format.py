"""KITTI text formats, read and converted in one place: ingest, export/import and eval all use it.

- ``label_2`` / result files: ``type trunc occ alpha x1 y1 x2 y2 h w l x y z ry [score]`` per line
  (:func:`read_kitti_objects`, one parser with one set of checks and messages).
- ``calib`` files (:class:`Calib`, :func:`read_calib`, :func:`write_calib`).
- The camera <-> LiDAR box conversion (:func:`camera_to_lidar_boxes`, :func:`lidar_to_camera_boxes`):
  the bottom centre goes rect -> LiDAR through the inverse of ``R0_rect @ Tr_velo_to_cam``, then
  ``z += h/2``, ``dx, dy, dz = l, w, h`` and ``heading = wrap(-(ry + pi/2))``. Without a calibration
  (eval of KITTI folders) :data:`UNCALIBRATED` is the fixed rotation ``(x, y, z)_cam -> (z, -x, -y)``:
  IoU is invariant under the rigid motion by which it differs from the true LiDAR frame.
- KITTI's difficulty rule (:func:`kitti_difficulty`).

Every problem raises a one-line :class:`KittiFormatError` (an ``InputError`` and a ``ValueError``)
naming the file and line.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

import numpy as np

from ss3dctl.errors import InputError, read_text_file
from ss3dctl.tables.names import check_name

__all__ = [
    "DONT_CARE",
    "Calib",
    "KittiFormatError",
    "KittiLabels",
    "UNCALIBRATED",
    "camera_to_lidar_boxes",
    "kitti_difficulty",
    "lidar_to_camera_boxes",
    "lidar_to_rect",
    "project_to_image",
    "read_calib",
    "read_kitti_objects",
    "rect_to_lidar",
    "write_calib",
]

DONT_CARE = "DontCare"  # 2D-only regions; compared case-insensitively
LABEL_FIELDS = 15  # type trunc occ alpha x1 y1 x2 y2 h w l x y z ry (+ score in result files)
_FIELD_NAMES = "type trunc occ alpha x1 y1 x2 y2 h w l x y z ry"

# KITTI difficulty limits per level (easy, moderate, hard), as the devkit's clean_data.
LEVELS: tuple[str, ...] = ("easy", "moderate", "hard")
MIN_HEIGHT: tuple[float, ...] = (40.0, 25.0, 25.0)
MAX_OCCLUSION: tuple[int, ...] = (0, 1, 2)
MAX_TRUNCATION: tuple[float, ...] = (0.15, 0.30, 0.50)


class KittiFormatError(InputError, ValueError):
    """A malformed KITTI text file. A ``ValueError`` for library callers and an ``SS3DError`` so the
    CLI reports it in one line."""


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


def calib_problem(data: dict) -> str | None:
    """What is wrong with a ``scenes.calib`` value (the JSON object of :meth:`Calib.to_dict`), else None:
    the scenes table's rule, so a garbled calib is refused on read rather than where a step projects."""
    try:
        calib = Calib.from_dict(data)
    except (ValueError, TypeError) as exc:  # a missing matrix, one of the wrong size, a non-number
        return str(exc).removeprefix("calib ")
    if not all(np.isfinite(getattr(calib, k)).all() for k in _CALIB_ORDER if getattr(calib, k) is not None):
        return "holds NaN or infinite values"
    return None


def _as_calib(calib) -> Calib:
    if isinstance(calib, Calib):
        return calib
    if isinstance(calib, Mapping):
        return Calib.from_dict(calib)
    raise TypeError(f"calib must be a Calib or a dict, got {type(calib).__name__}")


def read_calib(path: Path) -> Calib:
    """Read a KITTI calib text file (``KEY: v v v ...`` per line). P2, R0_rect, Tr_velo_to_cam required."""
    path = Path(path)
    text = read_text_file(path, "calib file", KittiFormatError)
    alias = {name: key for key, (_, names) in _CALIB_KEYS.items() for name in (key, *names)}
    found: dict[str, np.ndarray] = {}
    for lineno, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        if ":" not in line:
            raise KittiFormatError(f"{path}:{lineno}: calib line is not 'KEY: values'")
        name, _, values = line.partition(":")
        key = alias.get(name.strip())
        if key is None:
            continue  # unknown keys (e.g. extra cameras) are ignored
        shape = _CALIB_KEYS[key][0]
        try:
            arr = np.array([float(v) for v in values.split()], dtype=np.float64)
        except ValueError:
            raise KittiFormatError(f"{path}:{lineno}: calib {key} has a non-numeric value") from None
        if arr.size != shape[0] * shape[1]:
            raise KittiFormatError(f"{path}:{lineno}: calib {key} has {arr.size} values, expected {shape[0] * shape[1]}")
        if not np.isfinite(arr).all():
            raise KittiFormatError(f"{path}:{lineno}: calib {key} has NaN or infinite values")
        found[key] = arr.reshape(shape)
    for key in _CALIB_REQUIRED:
        if key not in found:
            raise KittiFormatError(f"{path}: calib lacks key '{key}'")
    calib = Calib(**found)
    if abs(np.linalg.det(calib.rect_from_velo())) < 1e-9:
        raise KittiFormatError(f"{path}: R0_rect @ Tr_velo_to_cam is singular")
    return calib


def write_calib(path: Path, calib) -> None:
    """Write the standard KITTI calib text (P0..P3, R0_rect, Tr_velo_to_cam, Tr_imu_to_velo, ``%.12e``).

    KITTI tools expect all seven keys; a matrix missing from ``calib`` is written as P2 (for P0, P1,
    P3) or ``[I | 0]`` (Tr_imu_to_velo). The file is written atomically.
    """
    from ss3dctl.engine.shards import atomic_write_bytes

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


# The calibration-free camera -> LiDAR-like frame: x_l = z_c, y_l = -x_c, z_l = -y_c.
UNCALIBRATED = Calib(P2=np.eye(4)[:3], R0_rect=np.eye(3),
                     Tr_velo_to_cam=np.array([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0]]))


# ---------------------------------------------------------------- label and result files


@dataclass(eq=False)
class KittiLabels:
    """The rows of one ``label_2`` file, in line order (blank lines skipped)."""

    names: list[str] = field(default_factory=list)
    truncation: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    occlusion: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int8))
    alpha: np.ndarray = field(default_factory=lambda: np.zeros(0))
    bbox_2d: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))  # x1, y1, x2, y2 pixels
    boxes_cam: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))  # x, y, z, h, w, l, ry
    scores: np.ndarray | None = None  # result files only (the 16th column)
    lines: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # each row's line number in the file (from 1)

    def __len__(self) -> int:
        return len(self.names)

    @property
    def dont_care(self) -> np.ndarray:
        return np.array([n.lower() == DONT_CARE.lower() for n in self.names], dtype=bool)


_LINE_BREAKS = re.compile(rb"[\r\x0b\x0c\x1c\x1d\x1e]|\xc2\x85|\xe2\x80[\xa8\xa9]")


def line_beyond(path: Path, limit: int) -> int | None:
    """The number of the line holding object ``limit + 1`` of a KITTI text file (non-blank lines), or
    None when it holds at most ``limit``: streamed, so a file of a million lines is refused before it
    is parsed (parsed, such a file takes about a gigabyte)."""
    count = 0
    try:
        with open(path, "rb") as fh:
            for lineno, line in enumerate(fh, 1):
                count += sum(1 for part in _LINE_BREAKS.split(line) if part.strip())  # the breaks str.splitlines knows
                if count > limit:
                    return lineno
    except FileNotFoundError:
        raise KittiFormatError(f"{path}: no such label file") from None
    except OSError as exc:
        raise KittiFormatError(f"{path}: unreadable label file ({type(exc).__name__})") from None
    return None


def read_kitti_objects(path: Path, with_score: bool = False, ignore_extra: bool = False) -> KittiLabels:
    """Read a label file (15 fields per line) or, ``with_score``, a result file (16: a score last);
    ``ignore_extra`` accepts (and ignores) a 16th field in a label file. Blank lines are skipped;
    ``DontCare`` rows are kept (their 3D fields may be placeholders, their 2D box must be finite).
    Checks: field count, numbers, integer occlusion in -1..3, finite values and positive sizes."""
    path = Path(path)
    text = read_text_file(path, "label file", KittiFormatError)
    want = LABEL_FIELDS + 1 if with_score else LABEL_FIELDS
    names: list[str] = []
    rows: list[list[float]] = []
    linenos: list[int] = []
    for lineno, line in enumerate(text.splitlines(), 1):
        fields = line.split()
        if not fields:
            continue
        where = f"{path}:{lineno}"
        if len(fields) != want and not (ignore_extra and len(fields) == LABEL_FIELDS + 1):
            raise KittiFormatError(f"{where}: expected {want} columns ({_FIELD_NAMES}{' score' if with_score else ''}), "
                                   f"got {len(fields)} fields")
        name = check_name(fields[0], "label", where, KittiFormatError)  # a safe word of a label line (tables.common.NAME_RULE)
        try:
            values = [float(v) for v in fields[1:want]]
        except ValueError:
            raise KittiFormatError(f"{where}: non-numeric value in {line.strip()!r}") from None
        occ = values[1]
        if not math.isfinite(occ) or occ != int(occ) or not -1 <= occ <= 3:
            raise KittiFormatError(f"{where}: occlusion '{fields[2]}' is not an integer in -1..3")
        if not all(math.isfinite(v) for v in values[3:7]):
            raise KittiFormatError(f"{where}: 2D box has NaN or infinite values")
        if name.lower() != DONT_CARE.lower():
            if not all(math.isfinite(v) for v in values):
                raise KittiFormatError(f"{where}: {name} label has NaN or infinite values")
            h, w, l = values[7:10]
            if h <= 0 or w <= 0 or l <= 0:
                raise KittiFormatError(f"{where}: {name} box has non-positive size (h={h:g}, w={w:g}, l={l:g})")
        names.append(name)
        rows.append(values)
        linenos.append(lineno)
    if not rows:
        return KittiLabels(scores=np.zeros(0) if with_score else None)
    v = np.asarray(rows, dtype=np.float64)
    return KittiLabels(
        names=names,
        truncation=v[:, 0].astype(np.float32),
        occlusion=v[:, 1].astype(np.int8),
        alpha=v[:, 2],
        bbox_2d=v[:, 3:7],
        boxes_cam=np.concatenate([v[:, 10:13], v[:, 7:10], v[:, 13:14]], axis=1),
        scores=v[:, 14] if with_score else None,
        lines=np.asarray(linenos, np.int64),
    )


# ---------------------------------------------------------------- difficulty


def kitti_difficulty(bbox_height, occlusion, truncation) -> np.ndarray:
    """KITTI difficulty of GT boxes: the easiest level whose limits the box meets, -1 for none.

    Exactly as the devkit's ``clean_data``: level L needs ``bbox_height > MIN_HEIGHT[L]`` (the
    devkit ignores ``height <= MIN_HEIGHT``, so a 40 px box is not easy), ``occlusion <=
    MAX_OCCLUSION[L]`` and ``truncation <= MAX_TRUNCATION[L]`` with MIN_HEIGHT 40/25/25 px,
    MAX_OCCLUSION 0/1/2, MAX_TRUNCATION 0.15/0.30/0.50. The limits loosen with L, so the levels a
    box qualifies for are exactly ``difficulty..2``. Compute heights as ``y2 - y1`` in float64 from
    the label text. Inputs broadcast; NaN gives -1. Returns int8.
    """
    h = np.asarray(bbox_height, dtype=np.float64)
    o = np.asarray(occlusion, dtype=np.float64)
    t = np.asarray(truncation, dtype=np.float64)
    h, o, t = np.broadcast_arrays(h, o, t)
    out = np.full(h.shape, -1, dtype=np.int8)
    for level in (2, 1, 0):
        ok = (h > MIN_HEIGHT[level]) & (o <= MAX_OCCLUSION[level]) & (t <= MAX_TRUNCATION[level])
        out[ok] = level
    return out
