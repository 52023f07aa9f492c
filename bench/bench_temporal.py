"""Temporal refinement: one SS3D++ mining round with and without ``refine-temporal``.

    python bench/bench_temporal.py                      # the full run (see `make bench-temporal`)
    python bench/bench_temporal.py --train-scenes 20 --val-scenes 10 --size micro --pretrain-epochs 2 \
        --train-epochs 1 --out runs/bench-temporal-tiny  # a quick check (CPU, a few minutes)

Synthetic sequences (``synth --frames-per-sequence F``: ``sequence_id``, ``ego_pose``, one street
per sequence), sparsified, a pretrained teacher and round 1 through the Makefile
(``pipelines/loop.mk``), then round 2's ``mine`` and ``refine-temporal`` on its bank
(``RUN/round-02/mined`` and ``RUN/round-02/refined``). Both banks come from the same mining round,
so everything but the refinement is equal. Measured against the hidden truth (``gt_boxes``; this
bench is evaluation): per bank and class the mined instances' mean 3D IoU where correct
(``ss3dctl.run.bank_quality``), their precision, the whole bank's precision and recall; paired, the
mean 3D IoU of the same mined instances before and after (those correct as mined, and all that lie
on an object of their class); per refinement reason, the size and centre errors before and after.
``--final-ap`` also trains round 2 both ways (TEMPORAL=0 in RUN, TEMPORAL=1 in a copy of it that
shares rounds 0-1 and round 2's predictions and mined bank) and compares moderate 3D AP R40.

Target: mean 3D IoU of the mined boxes +0.03 or more, no loss of precision.
Prints a table; writes ``--out``/bench_temporal.json. Resumable: make skips the steps already made.
"""

from __future__ import annotations

import argparse
import os
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

from ss3dctl.tables.common import CLASSES, SOURCE_PSEUDO  # noqa: E402

TARGET_IOU_GAIN = 0.03


def make(target, **settings) -> float:
    args = ["make", "--no-print-directory", "-C", str(REPO), str(target)] + [f"{k}={v}" for k, v in settings.items()]
    print("+ make", target, flush=True)
    start = time.time()
    subprocess.run(args, check=True)
    return time.time() - start


def synth(out: Path, scenes: int, seed: int, frames: int, python: str) -> None:
    if (out / "manifest.json").exists():
        return
    subprocess.run([python, "-m", "ss3dctl", "--quiet", "synth", "--scenes", str(scenes), "--seed", str(seed), "--out", str(out),
                    "--azimuth-fov", "180", "--frames-per-sequence", str(frames)], check=True, cwd=REPO)


# ---------------------------------------------------------------- measurements (evaluation: reads the truth)


def best_truth(bank, gt) -> tuple[np.ndarray, np.ndarray]:
    """Per bank row: the best 3D IoU with a truth box of its class in its scene, and that box's row
    in ``gt`` (-1 where none overlaps)."""
    from ss3dctl.geometry.iou import iou3d
    from ss3dctl.tables.common import boxes_from_table

    boxes = boxes_from_table(bank)
    labels = np.asarray(bank.column("label").to_pylist(), dtype=object)
    scenes = np.asarray(bank.column("scene_id").to_pylist(), dtype=object)
    best, match = np.zeros(len(boxes)), np.full(len(boxes), -1, np.int64)
    for sid in sorted(set(scenes.tolist())):
        rows = np.nonzero(scenes == sid)[0]
        for c in set(labels[rows].tolist()):
            bi = rows[labels[rows] == c]
            gi = np.nonzero((gt.scene_id == sid) & (gt.label == c))[0]
            if len(gi) == 0:
                continue
            iou = iou3d(boxes[bi], gt.boxes[gi].astype(np.float64))
            best[bi], k = iou.max(axis=1), iou.argmax(axis=1)
            match[bi] = np.where(best[bi] > 0, gi[k], -1)
    return best, match


def paired(before, after, refinement, gt) -> dict:
    """The same mined instances before and after refinement: mean 3D IoU and box errors."""
    from ss3dctl.run.bank_quality import IOU_THRESH
    from ss3dctl.tables.common import boxes_from_table

    ids_b = before.column("instance_id").to_pylist()
    row_a = {iid: i for i, iid in enumerate(after.column("instance_id").to_pylist())}
    take = np.array([row_a[i] for i in ids_b], np.int64)
    pseudo = np.asarray(before.column("source").to_pylist(), dtype=object) == SOURCE_PSEUDO
    labels = np.asarray(before.column("label").to_pylist(), dtype=object)
    iou_b, match = best_truth(before, gt)
    iou_a_all, _ = best_truth(after, gt)
    iou_a = iou_a_all[take]
    # IoU after with the same truth box the instance matched before (the object it is on)
    from ss3dctl.geometry.iou import iou3d_pairs

    on_object = pseudo & (match >= 0)
    box_b, box_a = boxes_from_table(before), boxes_from_table(after)[take]
    same = np.zeros(len(ids_b))
    if on_object.any():
        same[on_object] = iou3d_pairs(box_a[on_object], gt.boxes[match[on_object]].astype(np.float64))
    thr = np.array([IOU_THRESH.get(c, 0.5) for c in labels])
    correct_b = pseudo & (iou_b >= thr)
    reason_of = dict(zip(refinement.column("instance_id").to_pylist(), refinement.column("reason").to_pylist()))
    reasons = np.asarray([reason_of.get(i, "") for i in ids_b], dtype=object)

    def group(mask) -> dict:
        if not mask.any():
            return {"n": 0}
        g = gt.boxes[match[mask]].astype(np.float64)
        return {"n": int(mask.sum()), "iou_before": float(iou_b[mask].mean()), "iou_after": float(same[mask].mean()),
                "size_err_before": float(np.abs(box_b[mask, 3:6] - g[:, 3:6]).sum(axis=1).mean()),
                "size_err_after": float(np.abs(box_a[mask, 3:6] - g[:, 3:6]).sum(axis=1).mean()),
                "centre_err_before": float(np.linalg.norm(box_b[mask, :3] - g[:, :3], axis=1).mean()),
                "centre_err_after": float(np.linalg.norm(box_a[mask, :3] - g[:, :3], axis=1).mean())}

    out = {"correct_as_mined": group(correct_b), "on_an_object": group(on_object),
           "by_reason": {r: group(on_object & (reasons == r)) for r in sorted(set(reasons[on_object].tolist()))},
           "by_class": {c: group(correct_b & (labels == c)) for c in CLASSES}}
    out["became_correct"] = int((pseudo & ~correct_b & (iou_a >= thr)).sum())
    out["became_wrong"] = int((correct_b & (iou_a < thr)).sum())
    return out


def measure(mined: Path, refined: Path, sparse: Path) -> dict:
    """The mined bank against the refined one made from it (both resolved: tables.bank)."""
    from ss3dctl.run.bank_quality import box_accuracy
    from ss3dctl.tables.dataset import read_boxes
    from ss3dctl.engine.shards import read_table
    from ss3dctl.tables.bank import read_bank_table

    gt = read_boxes(sparse, "gt_boxes")
    before, after = read_bank_table(mined), read_bank_table(refined)
    refinement = read_table(refined, "refinement")
    summary = json.loads((refined / "summary.json").read_text()) if (refined / "summary.json").exists() else {}
    return {"refined_bank": str(refined),
            "mined": {"mined": box_accuracy(before, gt, source=SOURCE_PSEUDO), "whole": box_accuracy(before, gt)},
            "refined": {"mined": box_accuracy(after, gt, source=SOURCE_PSEUDO), "whole": box_accuracy(after, gt)},
            "paired": paired(before, after, refinement, gt),
            "refinement": {k: summary.get(k) for k in ("tracks", "tracks_longer_than_one", "tracks_with_annotation", "resized", "moved",
                                                        "instances", "pseudo_instances", "by_reason", "points_do_not_fit")}}


def moderate_ap(eval_json: Path) -> dict:
    data = json.loads(eval_json.read_text())
    return {c: data.get(c, {}).get("3d", {}).get("R40", {}).get("moderate") for c in CLASSES}


# ---------------------------------------------------------------- table


def _f(v, pct=False, sign=False):
    if v is None:
        return "-"
    v = 100 * v if pct else v
    return f"{v:+.{1 if pct else 4}f}" if sign else f"{v:.{1 if pct else 4}f}"


def table(result: dict) -> str:
    lines = []
    for variant, m in result["variants"].items():
        lines += [f"== refine-temporal {variant}", *_variant_table(m, result["round"]), ""]
    lines.append("summary: variant | mined mean IoU (correct) before -> after (gain) | paired gain | mined precision % before -> after | target met")
    for variant, v in result["verdicts"].items():
        lines.append(f"{variant:28s} | {_f(v['iou_before'])} -> {_f(v['iou_after'])} ({_f(v['iou_gain'], sign=True)}) | "
                     f"{_f(v['paired_gain'], sign=True)} | {_f(v['precision_before'], True)} -> {_f(v['precision_after'], True)} | {v['target_met']}")
    if result.get("final_ap"):
        lines += ["", "final moderate 3D AP R40 after round %d | " % result["round"] + " | ".join(CLASSES)]
        for name, ap in result["final_ap"].items():
            lines.append(f"{name:38s} | " + " | ".join("-" if ap.get(c) is None else f"{ap[c]:6.2f}" for c in CLASSES))
    return "\n".join(lines)


def _variant_table(m: dict, t: int) -> list[str]:
    lines = ["bank (round %d)  | class | mined n | mined mean IoU (correct) | mined precision %% | bank precision %% | bank recall %%" % t,
             "-" * 110]
    for name in ("mined", "refined"):
        for c in (*CLASSES, "all"):
            a, w = m[name]["mined"][c], m[name]["whole"][c]
            lines.append(f"{name:16s} | {c:10s} | {a['instances']:7d} | {_f(a['mean_iou_correct']):>24s} | {_f(a['precision'], True):>17s} | "
                         f"{_f(w['precision'], True):>16s} | {_f(w.get('recall'), True):>13s}")
    p = m["paired"]
    lines += ["", "paired (same mined instances)   |    n | IoU before | IoU after | size err (m) before/after | centre err (m) before/after"]
    rows = [("correct as mined", p["correct_as_mined"]), ("on an object of its class", p["on_an_object"])]
    rows += [(f"  reason {r}", g) for r, g in p["by_reason"].items()]
    rows += [(f"  class {c} (correct)", g) for c, g in p["by_class"].items()]
    for name, g in rows:
        if not g.get("n"):
            lines.append(f"{name:32s}| {0:4d} |")
            continue
        lines.append(f"{name:32s}| {g['n']:4d} | {g['iou_before']:10.4f} | {g['iou_after']:9.4f} | "
                     f"{g['size_err_before']:.3f} / {g['size_err_after']:.3f}{'':12s}| {g['centre_err_before']:.3f} / {g['centre_err_after']:.3f}")
    lines.append(f"became correct {p['became_correct']}, became wrong {p['became_wrong']}")
    return lines


def verdict(m: dict) -> dict:
    before, after = m["mined"]["mined"]["all"], m["refined"]["mined"]["all"]
    g = m["paired"]["correct_as_mined"]
    gain = None if before["mean_iou_correct"] is None or after["mean_iou_correct"] is None else after["mean_iou_correct"] - before["mean_iou_correct"]
    p_b, p_a = before["precision"], after["precision"]
    return {"iou_before": before["mean_iou_correct"], "iou_after": after["mean_iou_correct"], "iou_gain": gain,
            "paired_gain": (g["iou_after"] - g["iou_before"]) if g.get("n") else None,
            "precision_before": p_b, "precision_after": p_a,
            "bank_precision_before": m["mined"]["whole"]["all"]["precision"], "bank_precision_after": m["refined"]["whole"]["all"]["precision"],
            "target_met": bool(gain is not None and gain >= TARGET_IOU_GAIN and p_b is not None and p_a is not None and p_a >= p_b)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--train-scenes", type=int, default=200)
    parser.add_argument("--val-scenes", type=int, default=50)
    parser.add_argument("--frames-per-sequence", type=int, default=10)
    parser.add_argument("--size", default="small")
    parser.add_argument("--pretrain-epochs", type=int, default=20)
    parser.add_argument("--train-epochs", type=int, default=3)
    parser.add_argument("--final-ap", action="store_true", help="also train round 2 with and without refinement and compare AP")
    parser.add_argument("--final-ap-flags", default="", help="REFINE_FLAGS of the --final-ap run with refinement (default: refine-temporal's defaults)")
    parser.add_argument("--variants", nargs="*", default=["--motion none", "--motion none --size-from median", "--size-from median"],
                        help="refine-temporal flags of further variants measured on the same mined bank")
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--out", type=Path, default=REPO / "runs" / "bench-temporal")
    args = parser.parse_args(argv)

    out = args.out.resolve()
    python = str(REPO / ".venv" / "bin" / "python") if (REPO / ".venv" / "bin" / "python").exists() else sys.executable
    data, val, run, t = out / "data" / "train", out / "data" / "val", out / "run", 2
    start = time.time()
    synth(data, args.train_scenes, 1, args.frames_per_sequence, python)
    synth(val, args.val_scenes, 2, args.frames_per_sequence, python)
    settings = dict(RUN=run, DATA=data, VAL=val, SIZE=args.size,
                    PRETRAIN_EPOCHS=args.pretrain_epochs, TRAIN_EPOCHS=args.train_epochs, T=t, WORKERS=args.workers)
    seconds = {"round 0-1 and round 2's mine": make(run / "round-02" / "mined" / "manifest.json", **settings)}
    seconds["refine-temporal"] = make(run / "round-02" / "refined" / "manifest.json", **settings)
    r = run / "round-02"
    variants = {"(the loop's rule: refine-temporal's defaults)": r / "refined"}
    for flags in args.variants:  # the same mined bank refined otherwise (--motion none: the paper's algorithm), outside the run folder
        folder = out / "variants" / "_".join(flags.replace("--", "").split())
        subprocess.run([python, "-m", "ss3dctl", "--quiet", "refine-temporal", str(run / "sparse"), "--bank", str(r / "mined"),
                        "--out", str(folder), "--round", str(t), *flags.split()], check=True, cwd=REPO)
        variants[flags] = folder
    result = {"settings": vars(args) | {"out": str(out)}, "round": t, "seconds": seconds,
              "variants": {name: measure(r / "mined", folder, run / "sparse") for name, folder in variants.items()}}
    result["verdicts"] = {name: verdict(m) for name, m in result["variants"].items()}
    if args.final_ap:
        make(run / "round-02" / "eval.json", **settings, TEMPORAL=0)
        temporal = out / "run-temporal"
        if not (temporal / "round-00").exists():  # rounds 0-1 and round 2's predictions, mined and refined banks are shared
            temporal.mkdir(parents=True, exist_ok=True)
            shutil.copy2(run / "run.json", temporal / "run.json")
            # the copied mined bank names its base bank relatively (../../sparse): the run's sparse split
            (temporal / "sparse").symlink_to(os.path.relpath(run / "sparse", temporal))
            for part in ("round-00", "round-01", "round-02/pred", "round-02/mined") + (() if args.final_ap_flags else ("round-02/refined",)):
                shutil.copytree(run / part, temporal / part, copy_function=shutil.copy2)
        make(temporal / "round-02" / "eval.json", **(settings | {"RUN": temporal, "SPARSE": run / "sparse"}), TEMPORAL=1,
             REFINE_FLAGS=args.final_ap_flags)
        result["final_ap"] = {"without refinement (TEMPORAL=0)": moderate_ap(run / "round-02" / "eval.json"),
                              f"with refinement (TEMPORAL=1 {args.final_ap_flags})".replace(" )", ")"): moderate_ap(temporal / "round-02" / "eval.json")}
    result["seconds"]["total"] = time.time() - start
    text = table(result)
    print(text)
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench_temporal.json").write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {out / 'bench_temporal.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
