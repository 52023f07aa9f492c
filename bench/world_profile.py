"""What a synthetic dataset holds (``make bench-world`` prints it per world): objects per scene per
class, points per object, unlabeled clutter per scene, the sensor's rings.

Read from a ``synth`` dataset folder: its boxes (the full ground truth), its scenes and its
``summary.json`` (the clutter counts in the evaluated field of view). Rings are the distinct beam
elevations among the points: range noise is drawn along the ray, so a point keeps its beam's
elevation; elevations are rounded to 0.01 deg and a ring counts where at least ``MIN_RING_POINTS``
points of the first scenes lie on it. Nothing here trains or runs a step.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ss3dctl.tables.dataset import read_boxes, read_scenes, scene_shards

CLASSES = ("Car", "Pedestrian", "Cyclist")
MIN_RING_POINTS = 20


def ring_elevations(points: np.ndarray) -> np.ndarray:
    """Distinct beam elevations (degrees, rounded to 0.01) holding >= MIN_RING_POINTS of ``points``."""
    p = np.asarray(points, np.float64)
    el = np.round(np.degrees(np.arctan2(p[:, 2], np.hypot(p[:, 0], p[:, 1]))), 2)
    values, counts = np.unique(el, return_counts=True)
    return values[counts >= MIN_RING_POINTS]


def profile(dataset: Path, ring_scenes: int = 5) -> dict:
    dataset = Path(dataset)
    boxes = read_boxes(dataset)
    scenes = [s for shard in scene_shards(dataset)[:1] for s in read_scenes(shard)][:ring_scenes]
    summary = json.loads((dataset / "summary.json").read_text())
    n = int(summary["scenes"])
    per_class = {}
    for c in CLASSES:
        m = boxes.label == c
        valid = m & (boxes.difficulty >= 0)
        pts = boxes.num_points[valid]
        per_class[c] = {"per_scene": round(float(m.sum()) / n, 2), "valid_per_scene": round(float(valid.sum()) / n, 2),
                        "points_median": float(np.median(pts)) if len(pts) else None,
                        "points_p10": float(np.percentile(pts, 10)) if len(pts) else None}
    labelled = np.isin(boxes.label, CLASSES)
    counts = np.unique(boxes.scene_id[labelled], return_counts=True)[1]
    others = sorted(set(map(str, boxes.label)) - set(CLASSES))
    world = summary.get("world", {})
    rings = [len(ring_elevations(s.points)) for s in scenes]
    return {"world": world.get("layout"), "sensor": summary.get("sensor"), "scenes": n, "classes": per_class,
            "objects_per_scene": {"mean": round(float(counts.mean()), 2) if len(counts) else 0.0,
                                  "min": int(counts.min()) if len(counts) else 0, "max": int(counts.max()) if len(counts) else 0},
            "ignored_labels_per_scene": {lbl: round(float((boxes.label == lbl).sum()) / n, 2) for lbl in others},
            "clutter_per_scene": {k: round(v / n, 2) for k, v in world.get("confusers", {}).items()},
            "crowded_scenes": world.get("crowded_scenes", 0), "rings": max(rings, default=0),
            "points_per_scene": round(float(np.mean([len(s.points) for s in scenes])), 0) if scenes else None}


def format_profile(name: str, p: dict) -> str:
    cell = lambda v: "   -" if v is None else f"{v:6.1f}"  # noqa: E731
    lines = [f"world {name} ({p['world']}, sensor {p['sensor']}, {p['rings']} rings, ~{p['points_per_scene']:.0f} points a scene "
             f"in the synthesised field of view), {p['scenes']} scenes",
             f"{'class':12s}| per scene | valid per scene | points per valid object: median, p10"]
    for c, v in p["classes"].items():
        lines.append(f"{c:12s}| {v['per_scene']:9.2f} | {v['valid_per_scene']:15.2f} | {cell(v['points_median'])} {cell(v['points_p10'])}")
    o = p["objects_per_scene"]
    lines.append(f"labelled objects a scene (the three classes): mean {o['mean']}, min {o['min']}, max {o['max']}; "
                 f"crowded scenes {p['crowded_scenes']}")
    if p["ignored_labels_per_scene"]:
        lines.append("ignored labels a scene: " + ", ".join(f"{k} {v}" for k, v in p["ignored_labels_per_scene"].items()))
    clutter = p["clutter_per_scene"]
    lines.append(f"unlabeled clutter a scene in the evaluated view: {sum(clutter.values()):.1f} ("
                 + ", ".join(f"{k} {v}" for k, v in sorted(clutter.items(), key=lambda kv: -kv[1])) + ")")
    return "\n".join(lines)
