"""How well ``ss3dctl review`` finds label errors we made on purpose.

    python bench/bench_review.py [--scenes 200 --epochs 20 --size small --ranking evidence --out runs/bench-review]

Synthesise front-half scenes (``synth --azimuth-fov 180``), train the detector on full labels
(``sparsify --per-scene 100000`` keeps every box and puts every instance in the bank, as
bench_loop's full-label reference does, then ``pretrain``), then damage a seeded copy of the labels:
delete 5% of the reviewable Car/Pedestrian/Cyclist labels and shift 2% by 1-2 m in a random
direction (their point counts recounted), recorded in ``OUT/damage.json``. Run ``review`` on the
damaged copy and print precision among the top 50 and recall of the damaged labels within the top
200 (targets: >= 80% and >= 70%). Run it also on the clean labels (the same scenes, complete
labels: every item there is a false alarm) and print the false-alarm share of the top 50, the
items listed there over 50 slots (target <= 20%); writes ``OUT/bench.json`` (``OUT/bench-RANKING-MIN.json``
with ``--ranking``/``--min-score`` other than the defaults, beside ``OUT/review-RANKING-MIN``).

An item is a hit when it names a shifted label, or is a 'missing' detection with BEV IoU >= 0.3 to
the true box of a deleted (or shifted) label of its scene. A damaged label is recalled when a hit
in the top 200 points at it. Steps already done in OUT are reused (rerun to resume).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
CLASSES = ("Car", "Pedestrian", "Cyclist")


def ss3dctl(*args) -> float:
    cmd = [sys.executable, "-m", "ss3dctl", *map(str, args)]
    print("+ ss3dctl", " ".join(map(str, args)), flush=True)
    start = time.time()
    subprocess.run(cmd, check=True, cwd=REPO)
    return time.time() - start


def damage(data: Path, out: Path, seed: int, delete_share: float, shift_share: float) -> dict:
    """A copy of ``data`` (scenes referenced) with deleted and shifted labels; returns what changed."""
    from ss3dctl.tables.dataset import read_boxes, read_scenes, scene_shards
    from ss3dctl.geometry.inside import count_points_in_boxes
    from ss3dctl.tables.boxes import boxes_from_arrow, boxes_to_table
    from ss3dctl.engine.shards import list_shards, read_shard
    from ss3dctl.engine.tables_step import write_tables

    record = out.with_suffix(".json")
    if (out / "manifest.json").exists() and record.exists():
        return json.loads(record.read_text())
    boxes = read_boxes(data)
    candidates = np.flatnonzero(np.isin(boxes.label, CLASSES) & (boxes.difficulty != -1))
    rng = np.random.default_rng(seed)
    chosen = rng.permutation(candidates)
    n_del, n_shift = int(round(delete_share * len(candidates))), int(round(shift_share * len(candidates)))
    deleted = {(boxes.scene_id[i], int(boxes.box_index[i])) for i in chosen[:n_del]}
    shifts = {}
    for i in chosen[n_del:n_del + n_shift]:
        angle, metres = rng.uniform(-np.pi, np.pi), rng.uniform(1.0, 2.0)
        shifts[(boxes.scene_id[i], int(boxes.box_index[i]))] = (metres * np.cos(angle), metres * np.sin(angle))
    truth = {f"{boxes.scene_id[i]}/{int(boxes.box_index[i])}": boxes.boxes[i].tolist() for i in chosen[:n_del + n_shift]}
    shards = []
    for scene_file, box_file in zip(scene_shards(data), list_shards(data, "boxes")):
        part = boxes_from_arrow(read_shard(box_file, "boxes"))
        keep = np.array([(s, int(b)) not in deleted for s, b in zip(part.scene_id, part.box_index)], bool)
        part = part.take(np.flatnonzero(keep))
        moved = [k for k, key in enumerate(zip(part.scene_id, part.box_index)) if (key[0], int(key[1])) in shifts]
        if moved:
            points = {s.scene_id: s.points for s in read_scenes(scene_file)}
            new = part.boxes.copy()
            for k in moved:
                new[k, :2] += shifts[(part.scene_id[k], int(part.box_index[k]))]
                part.num_points[k] = int(count_points_in_boxes(points[part.scene_id[k]][:, :3], new[k:k + 1])[0])
            part.boxes = new
        shards.append({"boxes": boxes_to_table(part)})
    write_tables(out, "bench-damage", shards, references={"scenes": data},
                 settings={"seed": seed, "delete": delete_share, "shift": shift_share})
    result = {"deleted": sorted(f"{s}/{b}" for s, b in deleted), "shifted": sorted(f"{s}/{b}" for s, b in shifts),
              "truth": truth, "reviewable_labels": int(len(candidates))}
    record.write_text(json.dumps(result, indent=1))
    return result


def score(review_dir: Path, damaged: dict, top_precision: int = 50, top_recall: int = 200) -> dict:
    from ss3dctl.geometry.iou import bev_iou
    from ss3dctl.tables.common import BOX_COLUMNS
    from ss3dctl.engine.shards import read_table

    rows = read_table(review_dir, "review").to_pylist()
    shifted = set(damaged["shifted"])
    by_scene: dict[str, list[str]] = {}
    for key in damaged["deleted"] + damaged["shifted"]:
        by_scene.setdefault(key.rsplit("/", 1)[0], []).append(key)

    def target(row) -> str | None:
        if row["label_ref"] is not None:
            key = f"{row['scene_id']}/{row['label_ref']}"
            return key if key in shifted else None
        det = np.array([[row[f"det_{c}"] for c in BOX_COLUMNS]])
        keys = by_scene.get(row["scene_id"], [])
        if not keys:
            return None
        ious = bev_iou(det, np.array([damaged["truth"][k] for k in keys]))[0]
        return keys[int(np.argmax(ious))] if ious.max() >= 0.3 else None

    hits = [target(r) for r in rows[:top_recall]]
    n_damaged = len(damaged["deleted"]) + len(damaged["shifted"])
    head = hits[:top_precision]
    found = {h for h in hits if h is not None}
    return {"items": len(rows), "damaged": n_damaged, f"precision_top{top_precision}": sum(h is not None for h in head) / max(len(head), 1),
            f"recall_top{top_recall}": len(found) / max(n_damaged, 1),
            "recall_deleted": len(found & set(damaged["deleted"])) / max(len(damaged["deleted"]), 1),
            "recall_shifted": len(found & shifted) / max(len(shifted), 1),
            "top50_reasons": {r: sum(1 for x in rows[:top_precision] if x["reason"] == r) for r in {x["reason"] for x in rows[:top_precision]}}}


def clean_score(review_dir: Path, top: int = 50) -> dict:
    """On complete labels every item is a false alarm: the share of the top ``top`` slots they fill."""
    from ss3dctl.engine.shards import read_table

    rows = read_table(review_dir, "review", columns=["reason"]).column("reason").to_pylist()
    head = rows[:top]
    return {"clean_items": len(rows), f"clean_false_alarm_share_top{top}": len(head) / top,
            "clean_top50_reasons": {r: head.count(r) for r in sorted(set(head))}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", type=int, default=200)
    parser.add_argument("--epochs", type=int, default=20)
    parser.add_argument("--size", default="small", choices=["micro", "tiny", "small"])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--delete", type=float, default=0.05)
    parser.add_argument("--shift", type=float, default=0.02)
    parser.add_argument("--device", default="auto")
    parser.add_argument("--ranking", default="evidence", choices=["evidence", "score"])
    parser.add_argument("--min-score", type=float, default=None, help="review --min-score (default: the ranking's own)")
    parser.add_argument("--out", type=Path, default=REPO / "runs" / "bench-review")
    args = parser.parse_args()
    out = args.out.resolve()
    seconds = {}
    if not (out / "data" / "manifest.json").exists():
        seconds["synth"] = ss3dctl("synth", "--scenes", args.scenes, "--seed", args.seed, "--azimuth-fov", 180, "--out", out / "data", "-q")
    if not (out / "full" / "manifest.json").exists():
        seconds["sparsify"] = ss3dctl("sparsify", out / "data", "--out", out / "full", "--per-scene", 100000, "-q")
    if not (out / "model" / "teacher.pt").exists():
        seconds["pretrain"] = ss3dctl("pretrain", out / "full", "--out", out / "model", "--epochs", args.epochs, "--detector-size", args.size,
                                      "--seed", args.seed, "--device", args.device, "-q")
    damaged = damage(out / "data", out / "damaged", args.seed, args.delete, args.shift)
    ranking = ["--ranking", args.ranking, *(() if args.min_score is None else ("--min-score", args.min_score))]
    suffix = "" if args.ranking == "evidence" and args.min_score is None else f"-{args.ranking}-{args.min_score}"
    seconds["review"] = ss3dctl("review", out / "damaged", "--model", out / "model" / "teacher.pt", "--out", out / f"review{suffix}",
                                "--device", args.device, *ranking, "-q")
    seconds["review_clean"] = ss3dctl("review", out / "data", "--model", out / "model" / "teacher.pt", "--out", out / f"review-clean{suffix}",
                                      "--device", args.device, *ranking, "-q")
    result = {"settings": vars(args) | {"out": str(out)}, **score(out / f"review{suffix}", damaged), **clean_score(out / f"review-clean{suffix}"),
              "seconds": seconds}
    written = out / f"bench{suffix}.json"
    written.write_text(json.dumps(result, indent=2, default=str))
    print(f"review bench: {args.scenes} scenes, {args.size} detector, {args.epochs} epochs; {result['damaged']} damaged labels "
          f"({len(damaged['deleted'])} deleted, {len(damaged['shifted'])} shifted) of {damaged['reviewable_labels']}")
    print(f"  precision among the top 50: {100 * result['precision_top50']:.1f}% (target >= 80%)")
    print(f"  recall within the top 200:  {100 * result['recall_top200']:.1f}% (target >= 70%; deleted {100 * result['recall_deleted']:.1f}%, "
          f"shifted {100 * result['recall_shifted']:.1f}%)")
    print(f"  clean labels (every item a false alarm): {result['clean_items']} items; false alarms in the top 50: "
          f"{100 * result['clean_false_alarm_share_top50']:.1f}% (target <= 20%)")
    print(f"  top-50 reasons: damaged {result['top50_reasons']}, clean {result['clean_top50_reasons']}; wrote {written}")


if __name__ == "__main__":
    main()
