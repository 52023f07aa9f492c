"""Where one SS3D++ round's time goes: seconds per step of round 2 on synthetic scenes.

    python bench/bench_round.py [--train-scenes 500 --val-scenes 200 --size small]
    python bench/bench_round.py --pretrain-epochs 8 --train-epochs 4 --workers 2
    python bench/bench_round.py --train-scenes 20 --val-scenes 10 --pretrain-epochs 1 --train-epochs 1 --out runs/bench-round-tiny

Everything runs through the Makefile (``make pretrain-round round-1 round-2`` of pipelines/loop.mk)
into ``--out``/run, with the settings of pipelines/defaults.mk unless given here, so an interrupted
bench resumes where it stopped (and a finished one only prints). Round 2 is the one measured: it is
a full round (it mines, round 1 does not). Prints the seconds of each step of round 2 (from each
step folder's manifest ``seconds``, else from file times), the training speed and the moderate 3D
AP R40 per class after rounds 0-2; writes ``--out``/bench.json.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from bench.bench_loop import CLASSES, ap_row, fmt, make, seed_round0  # noqa: E402
from ss3dctl.layout import RunLayout  # noqa: E402


def _read_json(path: Path):
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None


STEP_NAMES = {"mined": "mine", "broken": "break-background", "composed": "compose", "val-pred": "predict val"}


def round_steps(run: Path, t: int, started: float | None) -> list[dict]:
    """The steps of round ``t`` in the order they finished: name, seconds and where the seconds
    come from (a manifest's ``seconds``, train_summary.json, or file times when neither has them)."""
    rl = RunLayout(run).round(t)
    rows = []
    for name, folder in rl.step_folders().items():
        manifest = folder / "manifest.json"
        data = _read_json(manifest) if manifest.exists() else None
        if data is None:
            continue
        rows.append({"step": STEP_NAMES.get(name, "predict " + name.split("/")[-1]),
                     "seconds": data.get("seconds"), "source": "manifest", "end": manifest.stat().st_mtime,
                     "command": json.dumps(data.get("command"))})
    summary = _read_json(rl.model / "train_summary.json")
    if summary is not None:
        rows.append({"step": "train", "seconds": summary.get("wall_seconds_this_call"), "source": "train_summary.json",
                     "end": (rl.model / "train_summary.json").stat().st_mtime, "command": None,
                     "scenes_per_s": summary.get("scenes_per_s"), "scenes": summary.get("scenes"), "epochs": summary.get("epochs")})
    if rl.eval_json.exists():
        rows.append({"step": "eval", "seconds": None, "source": "file times", "end": rl.eval_json.stat().st_mtime, "command": None})
    rows.sort(key=lambda r: r["end"])
    # One command may write two step folders (plain and no-NMS predictions from one forward pass).
    merged: list[dict] = []
    for row in rows:
        if row["command"] and merged and merged[-1]["command"] == row["command"]:
            merged[-1]["step"] += " + " + row["step"].replace("predict ", "")
            continue
        merged.append(row)
    previous = started
    for row in merged:
        if row["seconds"] is None:
            row["seconds"] = None if previous is None else max(0.0, row["end"] - previous)
            row["source"] = "file times"
        previous = row["end"]
    return merged


def moderate_ap(eval_json: Path) -> dict:
    if not eval_json.exists():
        return {}
    ap = ap_row(eval_json)
    return {c: ap.get(c, {}).get("3d", {}).get("R40", {}).get("moderate") for c in CLASSES}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--train-scenes", type=int, default=500)
    parser.add_argument("--val-scenes", type=int, default=200)
    parser.add_argument("--size", default="small")
    parser.add_argument("--pretrain-epochs", type=int, help="default: PRETRAIN_EPOCHS of pipelines/defaults.mk")
    parser.add_argument("--train-epochs", type=int, help="default: TRAIN_EPOCHS of pipelines/defaults.mk")
    parser.add_argument("--workers", type=int, help="WORKERS for the sharded steps (default: defaults.mk)")
    parser.add_argument("--out", type=Path, default=REPO / "runs" / "bench-round")
    parser.add_argument("--data", type=Path, help="existing training dataset (default: synthesise into OUT/data/train)")
    parser.add_argument("--val", type=Path, help="existing validation dataset (default: synthesise into OUT/data/val)")
    parser.add_argument("--pretrained", type=Path, help="run folder of a detector pretrained on this sparse split: seeds round 0")
    parser.add_argument("--ss3dctl", help="the command make runs as SS3DCTL (default: defaults.mk's), e.g. another checkout's")
    args = parser.parse_args()

    out = args.out.resolve()
    run = out / "run"
    settings = {"RUN": run, "DATA": args.data or out / "data" / "train", "VAL": args.val or out / "data" / "val",
                "TRAIN_SCENES": args.train_scenes, "VAL_SCENES": args.val_scenes, "SIZE": args.size, "T": 2}
    for key, value in (("PRETRAIN_EPOCHS", args.pretrain_epochs), ("TRAIN_EPOCHS", args.train_epochs), ("WORKERS", args.workers),
                       ("SS3DCTL", args.ss3dctl)):
        if value is not None:
            settings[key] = value
    seed_round0(args.pretrained, run)
    timings = {}
    for target in ("pretrain-round", "round-1", "round-2"):
        started = time.time()
        already = target != "pretrain-round" and (RunLayout(run).round(int(target[-1])).eval_json).exists()
        seconds = make(target, **settings)
        timings[target] = {"seconds": seconds, "started": started, "already_done": already}

    steps = round_steps(run, 2, None if timings["round-2"]["already_done"] else timings["round-2"]["started"])
    total = sum(r["seconds"] or 0.0 for r in steps)
    lines = ["", f"round 2 of {run} (seconds per step)", f"{'step':34s} {'seconds':>9s} {'share':>6s}  source"]
    for r in steps:
        sec = r["seconds"]
        share = f"{100 * sec / total:5.1f}%" if sec is not None and total > 0 else "   -  "
        extra = f"  ({r['scenes']} scenes x {r['epochs']} epochs, {r['scenes_per_s']:.2f} scenes/s)" if r["step"] == "train" else ""
        lines.append(f"{r['step']:34s} {(f'{sec:9.1f}' if sec is not None else '      -  ')} {share}  {r['source']}{extra}")
    lines.append(f"{'sum of steps':34s} {total:9.1f}")
    if not timings["round-2"]["already_done"]:
        wall = timings["round-2"]["seconds"]
        lines.append(f"{'make round-2 (wall)':34s} {wall:9.1f}   (the rest: process start-up, imports, make)")
    else:
        lines.append("(round 2 was already done: make did nothing this call)")
    aps = {t: moderate_ap(RunLayout(run).round(t).eval_json) for t in (0, 1, 2)}
    lines += ["", "moderate 3D AP R40 on VAL " + "".join(f"| {c[:3]:>6s} " for c in CLASSES)]
    for t, ap in aps.items():
        lines.append(f"{'round ' + str(t):26s}" + "".join(f"| {fmt(ap.get(c))} " for c in CLASSES))
    print("\n".join(lines))
    report = {"settings": {k: str(v) for k, v in settings.items()}, "make_seconds": {k: v["seconds"] for k, v in timings.items()},
              "round2_steps": [{k: v for k, v in r.items() if k not in ("command", "end")} for r in steps],
              "round2_seconds": total, "moderate_ap_3d_r40": {str(t): ap for t, ap in aps.items()}}
    (out / "bench.json").write_text(json.dumps(report, indent=2))
    print(f"wrote {out / 'bench.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
