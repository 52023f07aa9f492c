"""The door to any other detector: KITTI-format export of a curated dataset, import of KITTI results.

``export kitti DATASET --out ROOT`` writes a KITTI object root OpenPCDet can train on::

    ROOT/training/velodyne/<id>.bin   float32 x, y, z, intensity (the dataset's, e.g. composed, points)
    ROOT/training/label_2/<id>.txt    the dataset's boxes of Car/Pedestrian/Cyclist, camera frame
    ROOT/training/calib/<id>.txt      the scene's calib, or a KITTI-like default for LiDAR-only data
    ROOT/training/image_2/<id>.png    a blank 1242x375 image (KITTI tools read the image size)
    ROOT/ImageSets/train.txt          the ids
    ROOT/scene_ids.txt                "<id> <scene_id>" per line (ids are the scene ids when they are
                                      already 6-digit KITTI ids, else sequential)

With ``--augment-seed S`` the points are A(P) with the same per-scene A as ``predict
--augment-seed S`` and labels are omitted: run the external detector on it and import its results
with the same seed to get the augmented pass the consistency criterion needs. As for the built-in
detector, A never flips x for a forward-looking (KITTI front-view) detector; ``--allow-x-flip``
draws that flip too, for a 360-degree detector.

``import-predictions kitti RESULT_DIR --dataset DATASET --out PRED_DIR`` reads OpenPCDet-style
result files (16 columns, the 16th the score), converts them to LiDAR boxes with each scene's calib
and writes our ``predictions`` table (``pass_id`` "external").
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from ss3dctl.errors import InputError
from ss3dctl.predictions import predictions_to_table
from ss3dctl.records import boxes_from_arrow, scenes_from_arrow
from ss3dctl.schema import CLASSES
from ss3dctl.shards import StepOutput, list_shards, read_shard, read_table

IMAGE_SIZE = (1242, 375)  # width, height

# A KITTI-like calibration for LiDAR-only data (camera 0.27 m behind... aligned with the LiDAR axes).
DEFAULT_CALIB = {
    "P2": [[721.5377, 0.0, 609.5593, 44.85728], [0.0, 721.5377, 172.854, 0.2163791], [0.0, 0.0, 1.0, 0.002745884]],
    "R0_rect": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
    "Tr_velo_to_cam": [[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0]],
}

_KITTI_ID = re.compile(r"^\d{6}$")


def _blank_png() -> bytes:
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.new("L", IMAGE_SIZE, 0).save(buf, format="PNG", optimize=True)
    return buf.getvalue()


def image_boxes(boxes: np.ndarray, calib) -> np.ndarray:
    """Image boxes ``(N, 4) left, top, right, bottom`` of LiDAR boxes, clipped to the image."""
    from ss3dctl.datasets.kitti import project_to_image
    from ss3dctl.geometry.boxes import box_corners

    out = np.zeros((len(boxes), 4))
    if len(boxes) == 0:
        return out
    corners = box_corners(boxes).reshape(-1, 3)
    uv, depth = project_to_image(corners, calib)
    uv = uv.reshape(len(boxes), 8, 2)
    depth = depth.reshape(len(boxes), 8)
    for i in range(len(boxes)):
        front = depth[i] > 0.1
        if not front.any():
            continue
        pts = uv[i][front]
        out[i] = [np.clip(pts[:, 0].min(), 0, IMAGE_SIZE[0] - 1), np.clip(pts[:, 1].min(), 0, IMAGE_SIZE[1] - 1),
                  np.clip(pts[:, 0].max(), 0, IMAGE_SIZE[0] - 1), np.clip(pts[:, 1].max(), 0, IMAGE_SIZE[1] - 1)]
    return out


def kitti_lines(labels, boxes: np.ndarray, calib, scores=None) -> list[str]:
    """KITTI label (or, with scores, result) lines of LiDAR boxes ``(N, 7)``."""
    from ss3dctl.datasets.kitti import lidar_to_camera_boxes

    cam = lidar_to_camera_boxes(boxes, calib) if len(boxes) else np.zeros((0, 7))
    bbox = image_boxes(boxes, calib)
    lines = []
    for i, label in enumerate(labels):
        x, y, z, h, w, l, ry = cam[i]
        alpha = -np.arctan2(-boxes[i, 1], boxes[i, 0]) + ry
        alpha = (alpha + np.pi) % (2 * np.pi) - np.pi
        fields = [label, "0.00", "0", f"{alpha:.2f}", *(f"{v:.2f}" for v in bbox[i]), f"{h:.2f}", f"{w:.2f}", f"{l:.2f}",
                  f"{x:.2f}", f"{y:.2f}", f"{z:.2f}", f"{ry:.2f}"]
        if scores is not None:
            fields.append(f"{scores[i]:.4f}")
        lines.append(" ".join(fields))
    return lines


def export_kitti(dataset: Path, out_root: Path, table: str = "boxes", augment_seed: int | None = None, forward_only: bool = True) -> dict:
    """Write ``dataset`` (its scenes and ``table`` boxes) as a KITTI object root."""
    from ss3dctl.datasets.kitti import write_calib
    from ss3dctl.geometry.augment import scene_augment
    from ss3dctl.progress import progress

    dataset, out_root = Path(dataset), Path(out_root)
    if table == "gt_boxes":
        raise InputError("export kitti never exports gt_boxes: the hidden ground truth is for evaluation only")
    boxes = boxes_from_arrow(read_table(dataset, table)) if augment_seed is None else None
    scene_files = list_shards(dataset, "scenes")
    all_ids = read_table(dataset, "scenes", columns=["scene_id"]).column("scene_id").to_pylist()
    use_own = all(_KITTI_ID.match(s) for s in all_ids) and len(set(all_ids)) == len(all_ids)
    name_of = {sid: (sid if use_own else f"{i:06d}") for i, sid in enumerate(all_ids)}
    png = _blank_png()
    counts = {c: 0 for c in CLASSES}
    settings = {"dataset": str(dataset.resolve()), "table": table, "augment_seed": augment_seed, "forward_only": forward_only}
    with StepOutput(out_root, "export-kitti", config=settings) as out:
        training = "training"
        for path in progress(scene_files, desc="export kitti", unit="shard"):
            for scene in scenes_from_arrow(read_shard(path, "scenes")):
                name = name_of[scene.scene_id]
                calib = scene.calib or DEFAULT_CALIB
                points = scene.points
                if augment_seed is not None:
                    points = scene_augment(augment_seed, scene.scene_id, forward_only=forward_only).apply_points(points)
                out.write_file(f"{training}/velodyne/{name}.bin", np.ascontiguousarray(points, np.float32).tobytes())
                write_calib(out.out / training / "calib" / f"{name}.txt", calib)
                out.written.append(out.out / training / "calib" / f"{name}.txt")
                out.write_file(f"{training}/image_2/{name}.png", png)
                lines = []
                if boxes is not None:
                    rows = np.nonzero((boxes.scene_id == scene.scene_id) & np.isin(boxes.label, list(CLASSES)))[0]
                    lines = kitti_lines(boxes.label[rows], boxes.boxes[rows], calib)
                    for lbl in boxes.label[rows]:
                        counts[lbl] += 1
                out.write_file(f"{training}/label_2/{name}.txt", ("\n".join(lines) + ("\n" if lines else "")).encode())
        names = [name_of[s] for s in all_ids]
        out.write_file("ImageSets/train.txt", ("\n".join(names) + "\n").encode())
        out.write_file("scene_ids.txt", "".join(f"{name_of[s]} {s}\n" for s in all_ids).encode())
        summary = {"step": "export-kitti", "output": str(out_root), "scenes": len(all_ids), "boxes": counts,
                   "augment_seed": augment_seed, "ids": "scene ids" if use_own else "sequential (see scene_ids.txt)"}
        out.write_summary(summary)
        out.finish()
    return summary


def _read_result_file(path: Path) -> tuple[list[str], np.ndarray, np.ndarray]:
    labels, cam, scores = [], [], []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        fields = line.split()
        if len(fields) != 16:
            raise InputError(f"{path}:{lineno}: KITTI result line has {len(fields)} fields, expected 16 (15 + score)")
        try:
            values = [float(v) for v in fields[1:]]
        except ValueError:
            raise InputError(f"{path}:{lineno}: non-numeric field in KITTI result line") from None
        h, w, l, x, y, z, ry, score = values[7:15]
        if not np.isfinite(values).all() or min(h, w, l) <= 0:
            raise InputError(f"{path}:{lineno}: box with NaN/inf values or non-positive size")
        labels.append(fields[0])
        cam.append([x, y, z, h, w, l, ry])
        scores.append(score)
    return labels, np.asarray(cam, np.float64).reshape(-1, 7), np.asarray(scores, np.float32)


def import_kitti_predictions(result_dir: Path, dataset: Path, out_dir: Path, round_: int = 0, model_id: str | None = None,
                             augment_seed: int | None = None, id_map: Path | None = None, forward_only: bool = True) -> dict:
    """KITTI result files -> ``OUT/predictions`` aligned with the dataset's scene shards."""
    from ss3dctl.datasets.kitti import Calib, camera_to_lidar_boxes
    from ss3dctl.geometry.augment import scene_augment

    result_dir, dataset, out_dir = Path(result_dir), Path(dataset), Path(out_dir)
    if not result_dir.is_dir():
        raise InputError(f"{result_dir}: no such result folder")
    mapping = {}
    if id_map is not None:
        for lineno, line in enumerate(Path(id_map).read_text().splitlines(), 1):
            parts = line.split()
            if len(parts) != 2:
                raise InputError(f"{id_map}:{lineno}: expected '<kitti id> <scene id>'")
            mapping[parts[0]] = parts[1]
    model_id = model_id or f"external:{result_dir.name}"
    files = {p.stem: p for p in sorted(result_dir.glob("*.txt"))}
    ids_all = read_table(dataset, "scenes", columns=["scene_id"]).column("scene_id").to_pylist()
    scene_of = {k: mapping.get(k, k) for k in files}
    unknown = sorted(k for k, sid in scene_of.items() if sid not in set(ids_all))
    if unknown:
        raise InputError(f"{files[unknown[0]]}: no scene '{scene_of[unknown[0]]}' in {dataset} (pass --id-map ROOT/scene_ids.txt from export)")
    file_of = {sid: files[k] for k, sid in scene_of.items()}
    settings = {"results": str(result_dir.resolve()), "dataset": str(dataset.resolve()), "augment_seed": augment_seed, "model_id": model_id}
    total = {c: 0 for c in CLASSES}
    other = 0
    with StepOutput(out_dir, "predict", round_=round_, config=settings) as out:
        for index, path in enumerate(list_shards(dataset, "scenes")):
            rows = {k: [] for k in ("scene_id", "label", "boxes", "score", "frame", "augment")}
            for scene in scenes_from_arrow(read_shard(path, "scenes")):
                if scene.scene_id not in file_of:
                    continue
                labels, cam, scores = _read_result_file(file_of[scene.scene_id])
                keep = np.array([l in CLASSES for l in labels], dtype=bool)
                other += int((~keep).sum())
                labels = [l for l, k in zip(labels, keep) if k]
                cam, scores = cam[keep], scores[keep]
                calib = Calib.from_dict(scene.calib or DEFAULT_CALIB)
                boxes = camera_to_lidar_boxes(cam, calib) if len(cam) else np.zeros((0, 7))
                for l in labels:
                    total[l] += 1
                frames = [("original", boxes, None)]
                if augment_seed is not None:
                    aug = scene_augment(augment_seed, scene.scene_id, forward_only=forward_only)
                    frames = [("augmented", boxes, json.dumps(aug.to_dict())), ("original", aug.invert_boxes(boxes), json.dumps(aug.to_dict()))]
                for frame, b, aug_json in frames:
                    rows["scene_id"] += [scene.scene_id] * len(b)
                    rows["label"] += labels
                    rows["boxes"].append(b)
                    rows["score"].append(scores)
                    rows["frame"] += [frame] * len(b)
                    rows["augment"] += [aug_json] * len(b)
            boxes = np.concatenate(rows["boxes"]) if rows["boxes"] else np.zeros((0, 7))
            scores = np.concatenate(rows["score"]) if rows["score"] else np.zeros(0, np.float32)
            table = predictions_to_table(rows["scene_id"], rows["label"], boxes, scores, round_=round_, pass_id="external",
                                         frame=rows["frame"], augment=rows["augment"], model_id=model_id)
            out.write("predictions", index, table)
        summary = {"step": "import-predictions", "output": str(out_dir), "files": len(files), "boxes": total,
                   "dropped_other_classes": other, "round": round_, "model_id": model_id}
        out.write_summary(summary)
        out.finish()
    return summary
