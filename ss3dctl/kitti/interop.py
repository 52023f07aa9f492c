"""The door to any other detector: KITTI-format export of a curated dataset, import of KITTI results.

``export kitti DATASET --out ROOT`` writes a KITTI object root that OpenPCDet's (and
mmdetection3d's) KITTI preparation reads as is::

    ROOT/training/velodyne/<id>.bin   float32 x, y, z, intensity (the dataset's, e.g. composed, points)
    ROOT/training/label_2/<id>.txt    every label line of the scene (Car, Van, DontCare, ...), camera frame
    ROOT/training/calib/<id>.txt      the scene's calib, or a KITTI-like default for LiDAR-only data
    ROOT/training/image_2/<id>.png    a blank RGB 1242x375 image (KITTI tools read the image size)
    ROOT/testing/...                  the same for the scenes of the test split
    ROOT/ImageSets/{train,val,test}.txt   the ids of each split (a file may be empty; all three exist)
    ROOT/scene_ids.txt                "<id> <scene_id>" per line (ids are the scene ids when they are
                                      already 6-digit KITTI ids, else sequential)

Labels. Each line carries the table's ``truncation``, ``occlusion`` and ``bbox_2d`` where the table
has them (ingested KITTI); for boxes without them (composed scenes) they are computed as KITTI
defines them (:mod:`ss3dctl.kitti.fields`). DontCare lines come last (OpenPCDet's info builder
takes the first non-DontCare lines as the objects). A scene with no line at all gets one
:data:`EMPTY_SCENE_LINE` (a DontCare far away with a zero-size 2D box): OpenPCDet's and
mmdetection3d's readers need at least one line, and both drop DontCare from the objects. With
``fov="camera"`` (default) a box with nothing in the camera image (a 360-degree scan's sides and
back) is left out; ``fov="all"`` writes it too (2D box ``0 0 0 0``, truncation 1: ignored by
KITTI's difficulty) for a 360-degree detector. The summary counts both, and the boxes whose
difficulty as written differs from the table's.

Splits. ``split_file`` lists ``<scene_id> train|val|test`` per line (``#`` comments, every scene
exactly once); without one, ``val_fraction`` of the scene groups go to val, the rest to train, and
test.txt is empty. A group is a sequence when the dataset has several (frames of one street stay
together), else a source scene (composed variants ``<id>#k`` stay together); groups are drawn by
a hash of their name, so the split does not depend on order.

Files get mode ``0o666 & ~umask``. ``table=None`` writes no labels (every label file is the empty
scene line): a root a detector only predicts on. With ``augment_seed`` the points are A(P) with the same
per-scene A as ``predict --augment-seed S`` and labels are omitted (every label file is the empty
scene line): run the external detector on it and import its results with the same seed to get the
augmented pass the consistency criterion needs. As for the built-in detector, A never flips x for a
forward-looking (KITTI front-view) detector; ``--allow-x-flip`` draws that flip too.

``import-predictions kitti RESULT_DIR --dataset DATASET --out PRED_DIR`` reads OpenPCDet-style
result files (16 columns, the 16th the score), converts them to LiDAR boxes with each scene's calib
and writes our ``predictions`` table (``pass_id`` "external").

This module holds the format (label lines, splits, ids); both commands run on the step engine
(:mod:`ss3dctl.engine.pipeline`) from :mod:`ss3dctl.steps.export_kitti` and
:mod:`ss3dctl.steps.import_predictions`: one task per scenes shard, resumable by content,
``--workers``/``--executor``/``--rank``.
"""

from __future__ import annotations

import functools
import re
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ss3dctl.errors import ConfigError, InputError, read_text_file
from ss3dctl.kitti.fields import DEFAULT_CALIB, IMAGE_SIZE, KittiFields, computed_fields, difficulty_of
from ss3dctl.tables.boxes import Boxes
from ss3dctl.tables.names import check_name

__all__ = ["DEFAULT_CALIB", "IMAGE_SIZE", "EMPTY_SCENE_LINE", "ExportConfig", "export_kitti", "kitti_lines", "result_lines",
           "scene_label_lines", "import_kitti_predictions"]

SPLITS = ("train", "val", "test")
SPLIT_FOLDER = {"train": "training", "val": "training", "test": "testing"}
FOV_CHOICES = ("camera", "all")
DONT_CARE = "DontCare"
EMPTY_SCENE_LINE = "DontCare -1 -1 -10 0.00 0.00 0.00 0.00 -1 -1 -1 -1000 -1000 -1000 -10"

_KITTI_ID = re.compile(r"^\d{6}$")
_COMMENT = re.compile(r"(?:^|\s)#")  # a '#' that starts a word: composed scene ids hold '#' ("<id>#k")


@dataclass(frozen=True)
class ExportConfig:
    """Settings of ``export kitti`` (module docstring). ``table`` None: no labels (every label file the
    empty-scene line), as for a root a detector only predicts on."""

    table: str | None = "boxes"
    augment_seed: int | None = None
    forward_only: bool = True
    fov: str = "camera"
    val_fraction: float = 0.1
    split_file: str | None = None

    def validate(self) -> None:
        if self.table == "gt_boxes":
            raise InputError("export kitti never exports gt_boxes: the hidden ground truth is for evaluation only")
        if self.fov not in FOV_CHOICES:
            raise ConfigError(f"--fov must be one of {', '.join(FOV_CHOICES)}, got '{self.fov}'")
        if not 0.0 <= float(self.val_fraction) <= 1.0:
            raise ConfigError(f"--val-fraction must be in [0, 1], got {self.val_fraction}")

    @property
    def labelled(self) -> bool:
        """Whether label files carry the table's boxes (not with ``table`` None, nor on A(P))."""
        return self.table is not None and self.augment_seed is None


@dataclass
class SceneLabels:
    """One scene's label lines and what they hold."""

    lines: list[str]
    written: dict = field(default_factory=dict)  # label -> lines (DontCare included)
    outside: int = 0  # boxes with nothing in the image (left out unless fov="all")
    from_table: int = 0  # written boxes whose fields come from the table
    computed: int = 0  # written boxes whose fields were computed
    differs: int = 0  # written boxes whose difficulty as written differs from the table's
    empty: bool = False


@functools.lru_cache(maxsize=1)
def blank_png() -> bytes:
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.new("RGB", IMAGE_SIZE, (0, 0, 0)).save(buf, format="PNG", optimize=True)
    return buf.getvalue()


def _as_written(values) -> np.ndarray:
    """The values a label file gives back: each one through its two-decimal text."""
    arr = np.asarray(values, np.float64)
    return np.array([float(f"{v:.2f}") for v in arr.reshape(-1)]).reshape(arr.shape)


def _line(label, truncation, occlusion, alpha, bbox, cam, score=None, decimals: int = 2) -> str:
    x, y, z, h, w, l, ry = cam
    # Every table reader already refused a label breaking the name rule; checked again where it becomes
    # text, so no caller can write a label holding a newline (an injected line) or a space (a shifted field).
    check_name(label, "label", "KITTI label line")
    d = decimals
    fields = [label, f"{truncation:.2f}", str(int(occlusion)), f"{alpha:.{d}f}", *(f"{v:.2f}" for v in bbox),
              f"{h:.{d}f}", f"{w:.{d}f}", f"{l:.{d}f}", f"{x:.{d}f}", f"{y:.{d}f}", f"{z:.{d}f}", f"{ry:.{d}f}"]
    if score is not None:
        fields.append(f"{score:.4f}")
    return " ".join(fields)


def _dont_care_line(bbox) -> str:
    return "DontCare -1 -1 -10 " + " ".join(f"{v:.2f}" for v in bbox) + " -1 -1 -1 -1000 -1000 -1000 -10"


def _camera(boxes: np.ndarray, calib) -> tuple[np.ndarray, np.ndarray]:
    """Camera boxes ``(N, 7) [x, y, z, h, w, l, ry]`` and KITTI's observation angle alpha of LiDAR boxes."""
    from ss3dctl.kitti.format import lidar_to_camera_boxes
    from ss3dctl.geometry.boxes import wrap_angle

    if len(boxes) == 0:
        return np.zeros((0, 7)), np.zeros(0)
    cam = lidar_to_camera_boxes(boxes, calib)
    alpha = np.asarray(wrap_angle(cam[:, 6] - np.arctan2(cam[:, 0], cam[:, 2])), np.float64).reshape(-1)
    return cam, alpha


def kitti_lines(labels, boxes: np.ndarray, calib, scores=None, fields: KittiFields | None = None) -> list[str]:
    """KITTI label (or, with scores, result) lines of LiDAR boxes ``(N, 7)``; ``fields`` default to
    the computed ones (:func:`ss3dctl.kitti.fields.computed_fields`)."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 7)
    fields = fields or computed_fields(labels, boxes, calib)
    cam, alpha = _camera(boxes, calib)
    return [_line(label, fields.truncation[i], fields.occlusion[i], alpha[i], fields.bbox_2d[i], cam[i],
                  None if scores is None else scores[i]) for i, label in enumerate(labels)]


def result_lines(labels, boxes: np.ndarray, calib, scores) -> list[str]:
    """KITTI result lines (16 columns) of LiDAR boxes ``(N, 7)`` as a detector writes them: truncation
    and occlusion -1 (a detection has none), the 2D box of the projected 3D box, the 3D values with
    four decimals (OpenPCDet's ``--save_to_file`` precision), the score last."""
    from ss3dctl.kitti.fields import image_extent

    boxes = np.asarray(boxes, np.float64).reshape(-1, 7)
    bbox, _ = image_extent(boxes, calib)
    cam, alpha = _camera(boxes, calib)
    return [_line(label, -1.0, -1, alpha[i], bbox[i], cam[i], float(scores[i]), decimals=4) for i, label in enumerate(labels)]


def _optional(values, n: int, width: int | None = None) -> np.ndarray:
    shape = (n,) if width is None else (n, width)
    return np.full(shape, np.nan) if values is None else np.asarray(values, np.float64).reshape(shape)


def scene_label_lines(b: Boxes, calib, fov: str = "camera") -> SceneLabels:
    """The label lines of one scene's rows ``b`` (module docstring: fields, order, fov, empty scene)."""
    n = len(b)
    labels = np.asarray(b.label, dtype=object)
    boxes = np.asarray(b.boxes, np.float64).reshape(-1, 7)
    dont_care = labels == DONT_CARE
    real = np.isfinite(boxes).all(1) & ~dont_care
    trunc, occ, bbox = _optional(b.truncation, n), _optional(b.occlusion, n), _optional(b.bbox_2d, n, 4)
    from_table = np.isfinite(trunc) & np.isfinite(occ) & np.isfinite(bbox).all(1)
    need = real & ~from_table
    if need.any():
        # Every box of the scene may hide a box that needs its fields.
        comp = computed_fields(labels[real], boxes[real], calib)
        pick = need[real]
        rows = np.nonzero(need)[0]
        trunc[rows], occ[rows], bbox[rows] = comp.truncation[pick], comp.occlusion[pick], comp.bbox_2d[pick]
    bbox = np.where(np.isfinite(bbox), bbox, 0.0)
    bbox_w, trunc_w = _as_written(bbox), _as_written(np.where(dont_care, -1.0, trunc))
    occ_w = np.where(dont_care, -1, np.nan_to_num(occ, nan=3)).astype(np.int64)
    outside = real & ~((bbox_w[:, 2] > bbox_w[:, 0]) & (bbox_w[:, 3] > bbox_w[:, 1]))
    keep = (real & (~outside | (fov == "all"))) | dont_care
    cam, alpha = _camera(boxes[real], calib)
    cam_of = dict(zip(np.nonzero(real)[0].tolist(), range(len(cam))))
    lines = []
    for i in [*np.nonzero(keep & ~dont_care)[0], *np.nonzero(keep & dont_care)[0]]:
        if dont_care[i]:
            lines.append(_dont_care_line(bbox_w[i]))
        else:
            j = cam_of[int(i)]
            lines.append(_line(labels[i], trunc_w[i], occ_w[i], alpha[j], bbox_w[i], cam[j]))
    derived = difficulty_of(labels, bbox_w, occ_w, trunc_w)
    written = {}
    for lbl in labels[keep]:
        written[lbl] = written.get(lbl, 0) + 1
    result = SceneLabels(lines, written, outside=int(outside.sum()), from_table=int((keep & real & from_table).sum()),
                         computed=int((keep & need).sum()), differs=int((keep & (derived != b.difficulty)).sum()))
    if not lines:
        result.lines, result.empty = [EMPTY_SCENE_LINE], True
    return result


# ---------------------------------------------------------------- splits


def read_split_file(path: Path, scene_ids: list[str]) -> dict[str, str]:
    """``{scene_id: split}`` from lines ``<scene_id> train|val|test``; every scene exactly once."""
    path = Path(path)
    text = read_text_file(path, "split file", InputError)
    known = set(scene_ids)
    split_of: dict[str, str] = {}
    for lineno, line in enumerate(text.splitlines(), 1):
        parts = _COMMENT.split(line, 1)[0].split()
        if not parts:
            continue
        where = f"{path}:{lineno}"
        if len(parts) != 2 or parts[1] not in SPLITS:
            raise InputError(f"{where}: expected '<scene_id> train|val|test', got '{line.strip()}'")
        sid, split = parts
        if sid not in known:
            raise InputError(f"{where}: no scene '{sid}' in the dataset")
        if sid in split_of:
            raise InputError(f"{where}: scene '{sid}' is listed twice")
        split_of[sid] = split
    missing = [s for s in scene_ids if s not in split_of]
    if missing:
        raise InputError(f"{path}: scene '{missing[0]}' is not listed ({len(missing)} scenes missing); list every scene once")
    return split_of


def fraction_split(scene_ids: list[str], sequence_ids: list[str], val_fraction: float) -> dict[str, str]:
    """``{scene_id: "train"|"val"}``: ``val_fraction`` of the scene groups (module docstring) to val."""
    if not 0.0 <= float(val_fraction) <= 1.0:
        raise ConfigError(f"--val-fraction must be in [0, 1], got {val_fraction}")
    by_sequence = len(set(sequence_ids)) > 1
    group_of = {sid: (seq if by_sequence else sid.split("#", 1)[0]) for sid, seq in zip(scene_ids, sequence_ids)}
    groups = sorted(set(group_of.values()), key=lambda g: (zlib.crc32(g.encode()), g))
    n_val = int(round(float(val_fraction) * len(groups)))
    if 0.0 < val_fraction < 1.0 and len(groups) >= 2:
        n_val = min(max(n_val, 1), len(groups) - 1)  # both splits get a group
    val = set(groups[:n_val])
    return {sid: ("val" if group_of[sid] in val else "train") for sid in scene_ids}


def kitti_names(scene_ids: list[str]) -> tuple[dict[str, str], bool]:
    """``{scene_id: KITTI id}`` and whether the ids are the scene ids (all 6-digit and unique), else
    sequential ``000000, 000001, ...`` in dataset order."""
    use_own = all(_KITTI_ID.match(s) for s in scene_ids) and len(set(scene_ids)) == len(scene_ids)
    return {sid: (sid if use_own else f"{i:06d}") for i, sid in enumerate(scene_ids)}, use_own


def read_id_map(path: Path | None) -> dict[str, str]:
    """``{KITTI id: scene id}`` from export's ``scene_ids.txt`` (lines ``<kitti id> <scene id>``)."""
    if path is None:
        return {}
    path = Path(path)
    text = read_text_file(path, "id map", InputError)
    mapping = {}
    for lineno, line in enumerate(text.splitlines(), 1):
        parts = line.split()
        if len(parts) != 2:
            raise InputError(f"{path}:{lineno}: expected '<kitti id> <scene id>'")
        mapping[check_name(parts[0], "KITTI id", f"{path}:{lineno}")] = check_name(parts[1], "scene id", f"{path}:{lineno}")
    return mapping


# ---------------------------------------------------------------- the two steps (on the step engine)


def export_kitti(dataset: Path, out_root: Path, config: ExportConfig = ExportConfig(), executor=None, force: bool = False) -> dict:
    """Write ``dataset`` (its scenes and ``config.table`` boxes) as a KITTI object root
    (:mod:`ss3dctl.steps.export_kitti`)."""
    from ss3dctl.steps.export_kitti import export_kitti as run

    return run(dataset, out_root, config, executor=executor, force=force)


def import_kitti_predictions(result_dir: Path, dataset: Path, out_dir: Path, round_: int = 0, model_id: str | None = None,
                             augment_seed: int | None = None, id_map: Path | None = None, forward_only: bool = True,
                             executor=None, force: bool = False, config=None, **options) -> dict:
    """KITTI result files -> ``OUT/predictions`` aligned with the dataset's scene shards
    (:mod:`ss3dctl.steps.import_predictions`; ``options``: its ``pass_id`` and ``min_score``)."""
    from ss3dctl.steps.import_predictions import ImportConfig, import_kitti_predictions as run

    return run(result_dir, dataset, out_dir, round_=round_, model_id=model_id, augment_seed=augment_seed, id_map=id_map,
               forward_only=forward_only, executor=executor, force=force, config=config or ImportConfig(), **options)
