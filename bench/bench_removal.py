"""Break-background's removal curve: removal recall and background removed against tau_low and the margin.

    python bench/bench_removal.py          # the full run: 500 street-world scenes, small detector, 20 pretraining epochs
    python bench/bench_removal.py --train-scenes 16 --size micro --pretrain-epochs 1 --out runs/bench-removal-tiny
    python bench/bench_removal.py --sparse runs/bench-world/street/sparse/sparse --pretrained runs/bench-world/street/sparse/round-00/model
    make bench-removal ARGS="..."

The teacher is the detector pretrained on the sparse split (the teacher of round 1: the weakest
teacher break-background works with) and the bank is the sparse annotations. One no-NMS pass at the
sweep's lowest tau_low (no per-scene cap) gives every box; then, for every (tau_low, margin), the
points break-background deletes are those inside a box scoring >= tau_low, enlarged by the margin,
and outside the scene's bank boxes (whose points it puts back). Against the hidden truth (gt_boxes;
a bench may read it) this measures:

- removal recall: the share of the missing-annotated objects' points removed (class objects not in
  the bank, the report's definition), overall and per class;
- background removed: the share of the points outside every ground-truth box removed.

Prints the curve table, the no-NMS boxes per scene at each tau_low (and how many scenes a 500-box cap
would have cut), and the cheapest setting reaching the target (>= 98% removal at the least
background removed); writes OUT/bench_removal.json and OUT/removal_curve.png. The data, the split
and the pretrained detector are made through pipelines/loop.mk, so a rerun reuses them.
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
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from bench.bench_loop import CLASSES, make  # noqa: E402

TAUS = (0.002, 0.005, 0.01, 0.02, 0.05, 0.1)
MARGINS = (0.0, 0.1, 0.2, 0.3, 0.5)
TARGET = 0.98  # removal recall (the paper's 98%)
MAX_BACKGROUND = 0.20  # the background share a chosen setting may remove (what is left is what training sees as background)
OLD_CAP = 500  # the per-scene cap the no-NMS pass once had, for the comparison row


def prepare(args) -> tuple[Path, Path]:
    """The sparse split and the pretrained teacher (made through the Makefile unless given)."""
    if args.sparse is not None and args.pretrained is not None:
        return args.sparse, args.pretrained / "teacher.pt"
    out = args.out.resolve()
    run = out / "run"
    settings = dict(WORLD=args.world, DATA=f"synth:{args.train_scenes}", SYNTH_DIR=out / "data", RUN=run, SIZE=args.size,
                    PRETRAIN_EPOCHS=args.pretrain_epochs, BATCH=args.batch)
    make(str(run / "round-00" / "model" / "student.pt"), **settings)
    return run / "sparse", run / "round-00" / "model" / "teacher.pt"


def no_nms_pass(sparse: Path, teacher: Path, out: Path, tau: float, device: str) -> Path:
    """The teacher's no-NMS boxes down to ``tau`` on every scene (what loop.mk's round-1 pass writes, lower)."""
    pred = out / "nonms"
    cmd = [sys.executable, "-m", "ss3dctl", "--quiet", "predict", str(sparse), "--model", str(teacher), "--out", str(pred),
           "--no-nms", "--score-thresh", repr(tau), "--round", "1", "--device", device]
    print("+", " ".join(cmd[2:]), flush=True)
    subprocess.run(cmd, check=True, cwd=REPO)
    return pred


def sweep(sparse: Path, pred: Path, taus, margins) -> dict:
    """Counts for every (tau_low, margin) over all scenes of ``sparse``."""
    from ss3dctl.tables.dataset import iter_scenes, read_boxes
    from ss3dctl.geometry.inside import points_in_boxes
    from ss3dctl.geometry.iou import bev_iou
    from ss3dctl.engine.progress import progress
    from ss3dctl.engine.shards import read_table
    from ss3dctl.tables.common import BOX_COLUMNS, boxes_from_table
    from ss3dctl.tables.predictions import load_predictions

    gt = read_boxes(sparse, "gt_boxes")
    bank = read_table(sparse, "bank", columns=["scene_id", *BOX_COLUMNS])  # the boxes, not the points
    bank_boxes = boxes_from_table(bank)
    bank_scene = np.asarray(bank.column("scene_id").to_pylist(), dtype=object)
    preds = load_predictions(pred, frame="original", round_=1)
    real = np.array([lbl != "DontCare" for lbl in gt.label]) & np.isfinite(gt.boxes).all(axis=1)
    nt, nm = len(taus), len(margins)
    removed_missing = np.zeros((nt, nm), np.int64)
    removed_missing_cls = np.zeros((len(CLASSES), nt, nm), np.int64)
    removed_bg = np.zeros((nt, nm), np.int64)
    missing_total, missing_cls_total, bg_total = 0, np.zeros(len(CLASSES), np.int64), 0
    capped_missing = capped_bg = 0  # tau = 0.01, margin 0, the old 500-box cap
    boxes_per_scene = {t: [] for t in taus}
    scenes = 0
    for scene in progress(iter_scenes(sparse), desc="sweep", unit="scene"):
        scenes += 1
        pts = np.ascontiguousarray(scene.points[:, :3])
        rows = np.nonzero((gt.scene_id == scene.scene_id) & real)[0]
        boxes = gt.boxes[rows].astype(np.float64)
        bi = np.nonzero(bank_scene == scene.scene_id)[0]
        in_bank = np.zeros(len(rows), bool)
        if len(bi) and len(rows):
            in_bank = bev_iou(boxes, bank_boxes[bi]).max(axis=1) >= 0.5
        label = gt.label[rows]
        missing = np.isin(label, list(CLASSES)) & ~in_bank
        miss_of = points_in_boxes(pts, boxes[missing]) if missing.any() else np.full(len(pts), -1, np.int32)
        miss_cls = np.full(len(pts), -1, np.int64)
        if missing.any():
            cls_idx = np.array([CLASSES.index(lbl) for lbl in label[missing]])
            miss_cls[miss_of >= 0] = cls_idx[miss_of[miss_of >= 0]]
        is_missing = miss_of >= 0
        outside = points_in_boxes(pts, boxes) < 0 if len(boxes) else np.ones(len(pts), bool)
        kept_by_bank = points_in_boxes(pts, bank_boxes[bi]) >= 0 if len(bi) else np.zeros(len(pts), bool)
        missing_total += int(is_missing.sum())
        for k in range(len(CLASSES)):
            missing_cls_total[k] += int((miss_cls == k).sum())
        bg_total += int(outside.sum())
        p = preds.get(scene.scene_id)
        if p is None or len(p) == 0:
            for t in taus:
                boxes_per_scene[t].append(0)
            continue
        order = np.argsort(-p.scores, kind="stable")
        pboxes, pscores = p.boxes[order].astype(np.float64), p.scores[order]
        for t in taus:
            boxes_per_scene[t].append(int((pscores >= t).sum()))
        for j, m in enumerate(margins):
            first = points_in_boxes(pts, pboxes, margin=m)  # lowest index = the highest score containing the point
            best = np.where(first >= 0, pscores[np.maximum(first, 0)], -1.0)
            for i, t in enumerate(taus):
                gone = (best >= t) & ~kept_by_bank
                removed_missing[i, j] += int((gone & is_missing).sum())
                removed_bg[i, j] += int((gone & outside).sum())
                for k in range(len(CLASSES)):
                    removed_missing_cls[k, i, j] += int((gone & (miss_cls == k)).sum())
        top = pboxes[pscores >= 0.01][:OLD_CAP]
        gone = (points_in_boxes(pts, top) >= 0) & ~kept_by_bank if len(top) else np.zeros(len(pts), bool)
        capped_missing += int((gone & is_missing).sum())
        capped_bg += int((gone & outside).sum())
    share = lambda a, b: (a / b) if b else None  # noqa: E731
    grid = []
    for i, t in enumerate(taus):
        for j, m in enumerate(margins):
            grid.append({"tau_low": t, "margin": m, "removal": share(removed_missing[i, j], missing_total),
                         "background_removed": share(removed_bg[i, j], bg_total),
                         "removal_per_class": {c: share(removed_missing_cls[k, i, j], missing_cls_total[k]) for k, c in enumerate(CLASSES)}})
    per_scene = {str(t): {"mean": float(np.mean(v)) if v else 0.0, "max": int(max(v)) if v else 0,
                          f"scenes_over_{OLD_CAP}": int(sum(n > OLD_CAP for n in v))} for t, v in boxes_per_scene.items()}
    return {"scenes": scenes, "missing_points": missing_total, "missing_points_per_class": dict(zip(CLASSES, map(int, missing_cls_total))),
            "background_points": bg_total, "grid": grid, "boxes_per_scene": per_scene,
            "old_cap": {"cap": OLD_CAP, "tau_low": 0.01, "margin": 0.0, "removal": share(capped_missing, missing_total),
                        "background_removed": share(capped_bg, bg_total)}}


def choose(grid: list[dict], target: float) -> dict:
    """The setting reaching ``target`` removal with the least background removed (else the highest
    removal); ties go to the higher tau_low and the smaller margin (fewer boxes, less deleted)."""
    grid = sorted(grid, key=lambda g: (-g["tau_low"], g["margin"]))
    ok = [g for g in grid if g["removal"] is not None and g["removal"] >= target]
    if ok:
        return min(ok, key=lambda g: (g["background_removed"], -g["removal"]))
    return max(grid, key=lambda g: (g["removal"] or 0.0, -(g["background_removed"] or 0.0)))


def pct(v) -> str:
    return "   -  " if v is None else f"{100 * v:6.2f}"


def curve_table(result: dict, taus, margins) -> str:
    cell = {(g["tau_low"], g["margin"]): g for g in result["grid"]}
    lines = [f"removal recall % / background removed % (rows tau_low, columns margin m); "
             f"{result['scenes']} scenes, {result['missing_points']} missing-annotated points"]
    lines.append(f"{'tau_low':>8s} | " + " | ".join(f"{'m=' + format(m, 'g'):>15s}" for m in margins))
    for t in taus:
        lines.append(f"{t:8g} | " + " | ".join(f"{pct(cell[t, m]['removal'])} / {pct(cell[t, m]['background_removed'])}" for m in margins))
    lines.append("")
    lines.append(f"no-NMS boxes per scene | " + " | ".join(f"tau {t:g}" for t in taus))
    for key in ("mean", "max", f"scenes_over_{OLD_CAP}"):
        lines.append(f"{key:22s} | " + " | ".join(f"{result['boxes_per_scene'][str(t)][key]:>{len(f'tau {t:g}')}.0f}" for t in taus))
    old = result["old_cap"]
    lines.append(f"old cap ({OLD_CAP} boxes a scene) at tau_low 0.01, m=0: removal {pct(old['removal'])} %, background {pct(old['background_removed'])} %")
    return "\n".join(lines)


def plot(result: dict, taus, margins, target: float, chosen: dict, path: Path) -> None:
    from ss3dctl.viz.bev import _pyplot, save_png

    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 5), dpi=100)
    for m in margins:
        rows = [g for g in result["grid"] if g["margin"] == m and g["removal"] is not None]
        x = [100 * g["background_removed"] for g in rows]
        y = [100 * g["removal"] for g in rows]
        ax.plot(x, y, marker="o", label=f"margin {m:g} m")
        for g, xi, yi in zip(rows, x, y):
            ax.annotate(f"{g['tau_low']:g}", (xi, yi), fontsize=6, xytext=(2, 2), textcoords="offset points")
    ax.axhline(100 * target, color="grey", linestyle="--", label=f"target {100 * target:g}%")
    if chosen.get("removal") is not None:
        ax.plot([100 * chosen["background_removed"]], [100 * chosen["removal"]], marker="*", markersize=14, color="red",
                linestyle="none", label=f"chosen: tau {chosen['tau_low']:g}, m {chosen['margin']:g}")
    ax.set_xlabel("background points removed (%)")
    ax.set_ylabel("missing-annotated points removed (%)")
    ax.set_title("break-background: removal vs background (labels: tau_low)", fontsize=10)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    save_png(fig, path)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--world", choices=("kind", "street"), default="street")
    parser.add_argument("--train-scenes", type=int, default=500)
    parser.add_argument("--size", default="small")
    parser.add_argument("--pretrain-epochs", type=int, default=20)
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--taus", type=float, nargs="+", default=list(TAUS))
    parser.add_argument("--margins", type=float, nargs="+", default=list(MARGINS))
    parser.add_argument("--target", type=float, default=TARGET, help="removal recall to reach (default 0.98)")
    parser.add_argument("--max-background", type=float, default=MAX_BACKGROUND,
                        help="background share the chosen setting may remove (default 0.20)")
    parser.add_argument("--sparse", type=Path, help="an existing sparse split (with --pretrained: nothing is trained)")
    parser.add_argument("--pretrained", type=Path, help="run folder of a detector pretrained on --sparse")
    parser.add_argument("--device", default="auto")
    parser.add_argument("--out", type=Path, default=REPO / "runs" / "bench-removal")
    args = parser.parse_args()
    if (args.sparse is None) != (args.pretrained is None):
        parser.error("--sparse and --pretrained go together")
    taus, margins = sorted(set(args.taus)), sorted(set(args.margins))
    start = time.time()
    args.out.mkdir(parents=True, exist_ok=True)
    sparse, teacher = prepare(args)
    pred = no_nms_pass(sparse, teacher, args.out.resolve(), min(taus), args.device)
    result = sweep(sparse, pred, taus, margins)
    chosen = choose(result["grid"], args.target)
    result.update(chosen=chosen, target=args.target, sparse=str(sparse), teacher=str(teacher), seconds=round(time.time() - start, 1))
    print(curve_table(result, taus, margins))
    reached = chosen["removal"] is not None and chosen["removal"] >= args.target
    cheap = chosen["background_removed"] is not None and chosen["background_removed"] <= args.max_background
    result["target_met"] = bool(reached and cheap)
    print(f"\nchosen: TAU_LOW={chosen['tau_low']:g} MARGIN={chosen['margin']:g}: removal {pct(chosen['removal'])} % "
          f"(Car/Ped/Cyc {' / '.join(pct(chosen['removal_per_class'][c]).strip() for c in CLASSES)}), background removed "
          f"{pct(chosen['background_removed'])} %; target removal >= {100 * args.target:g}% {'reached' if reached else 'NOT reached'}, "
          f"background <= {100 * args.max_background:g}% {'yes' if cheap else 'NO'}")
    print("defaults live in ss3dctl/steps/break_background.py (TAU_LOW, BackgroundConfig.margin) and the loop's settings (ss3dctl/run/settings.py: tau_low, margin)")
    (args.out / "bench_removal.json").write_text(json.dumps(result, indent=2))
    plot(result, taus, margins, args.target, chosen, args.out / "removal_curve.png")
    print(f"wrote {args.out / 'bench_removal.json'} and {args.out / 'removal_curve.png'} ({result['seconds']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
