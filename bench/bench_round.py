"""Where one SS3D++ round's time goes: seconds per step of round 2 on synthetic scenes.

    python bench/bench_round.py [--train-scenes 500 --val-scenes 200 --size small]
    python bench/bench_round.py --pretrain-epochs 8 --train-epochs 4 --workers 2
    python bench/bench_round.py --train-scenes 20 --val-scenes 10 --pretrain-epochs 1 --train-epochs 1 --out runs/bench-round-tiny
    python bench/bench_round.py --train-source composed broken+bank both   # the round with each TRAIN_SOURCE

After the round, round 2's training is measured against the machine (``bench/train_cost.py``): its
FLOPs per training scene (forward + backward, counted on a batch of its own training data), the
FLOP/s it achieved, the fp32 GEMM peak and copy bandwidth measured in this process with torch's
thread count, their ratio, the share of BEV cells holding a point, its seconds per phase (from
train_summary.json) and one step timed by layer type (``--no-cost``: skip all that).
``--kernels K [K ...]`` trains with PillarConfig.kernels (KERNELS of the loop).

Everything runs through the Makefile (``make pretrain-round round-1 round-2`` of pipelines/loop.mk)
into ``--out``/run, with the loop's default settings unless given here, so an interrupted
bench resumes where it stopped (and a finished one only prints). Round 2 is the one measured: it is
a full round (it mines, round 1 does not). Prints the seconds of each step of round 2 (from each
step folder's manifest ``seconds``, else from file times), the training speed and the moderate 3D
AP R40 per class after rounds 0-2; writes ``--out``/bench.json.

``--train-source S [S ...]`` runs rounds 1-2 once per TRAIN_SOURCE (composed: compose's variants;
broken+bank: the broken scenes GT-sampled from the bank at every step, no compose; both), each in
``--out``/run-S with one shared sparse split and one shared pretraining (round 0, copied), and round
1's predictions and broken scenes copied from the first source's run (they do not depend on the
source: round 0's teacher, the sparse bank). Round 2 is measured in full for every source. Prints
each source's table, then one line per source: round-2 seconds, train seconds, optimizer steps,
seconds per step, and moderate AP after rounds 1 and 2. Without the option: one run in
``--out``/run with the loop's default TRAIN_SOURCE.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from bench.bench_loop import CLASSES, ap_row, fmt, make, seed_round0  # noqa: E402
from bench.train_cost import run_cost, run_cost_lines  # noqa: E402
from ss3dctl.run.layout import RunLayout  # noqa: E402


def _read_json(path: Path):
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None


SOURCES = ("composed", "broken+bank", "both")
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
        batch = ((_read_json(rl.model / "train_config.json") or {}).get("train_config") or {}).get("batch_size")
        steps = math.ceil(summary["scenes"] / batch) * summary["epochs"] if batch and summary.get("scenes") else None
        rows.append({"step": "train", "seconds": summary.get("wall_seconds_this_call"), "source": "train_summary.json",
                     "end": (rl.model / "train_summary.json").stat().st_mtime, "command": None,
                     "scenes_per_s": summary.get("scenes_per_s"), "scenes": summary.get("scenes"), "epochs": summary.get("epochs"),
                     "train_seconds": summary.get("train_seconds"), "steps": steps,
                     "seconds_per_step": summary["train_seconds"] / steps if steps and summary.get("train_seconds") else None})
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


def bench_run(run: Path, settings: dict, cost: bool = True) -> dict:
    """``make pretrain-round round-1 round-2`` into ``run``; the table lines and the measurements
    (with ``cost``: round 2's training against the machine, ``bench/train_cost.py``)."""
    timings = {}
    for target in ("pretrain-round", "round-1", "round-2"):
        started = time.time()
        already = target != "pretrain-round" and (RunLayout(run).round(int(target[-1])).eval_json).exists()
        seconds = make(target, RUN=run, **settings)
        timings[target] = {"seconds": seconds, "started": started, "already_done": already}

    steps = round_steps(run, 2, None if timings["round-2"]["already_done"] else timings["round-2"]["started"])
    total = sum(r["seconds"] or 0.0 for r in steps)
    lines = ["", f"round 2 of {run} (seconds per step)", f"{'step':34s} {'seconds':>9s} {'share':>6s}  source"]
    for r in steps:
        sec = r["seconds"]
        share = f"{100 * sec / total:5.1f}%" if sec is not None and total > 0 else "   -  "
        extra = ""
        if r["step"] == "train":
            extra = f"  ({r['scenes']} scenes x {r['epochs']} epochs, {r['scenes_per_s']:.2f} scenes/s"
            extra += f", {r['steps']} steps, {r['seconds_per_step']:.3f} s/step)" if r.get("seconds_per_step") else ")"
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
    train = next((r for r in steps if r["step"] == "train"), {})
    costs = None
    if cost and (RunLayout(run).round(2).model / "train_summary.json").exists():
        costs = run_cost(RunLayout(run).round(2).model)
        lines += ["", f"round 2's training against this machine ({settings.get('SIZE', 'small')} detector"
                  + (f", kernels {' '.join(costs['kernels'])}" if costs["kernels"] else "") + ")"] + run_cost_lines(costs)
    return {"lines": lines, "make_seconds": {k: v["seconds"] for k, v in timings.items()}, "cost": costs,
            "round2_steps": [{k: v for k, v in r.items() if k not in ("command", "end")} for r in steps],
            "round2_seconds": total, "train": {k: train.get(k) for k in ("seconds", "train_seconds", "scenes", "epochs", "steps", "seconds_per_step")},
            "moderate_ap_3d_r40": {str(t): ap for t, ap in aps.items()}}


def share_source_independent(first: Path, run: Path, source: str) -> None:
    """Seed ``run`` with what does not depend on TRAIN_SOURCE from ``first`` (another source's run on
    the same sparse split): round 0 (pretraining, its eval, d0.json) and round 1's predictions and
    broken scenes (round 0's teacher, the sparse bank), plus round 1's composed scenes where
    ``source`` reads them. Mtimes are kept, so make sees them done."""
    if (run / "round-00").exists() or not (first / "round-00" / "model" / "student.pt").exists():
        return
    run.mkdir(parents=True, exist_ok=True)
    shutil.copytree(first / "round-00", run / "round-00", copy_function=shutil.copy2)
    parts = ["pred", "broken"] + (["composed"] if source != "broken+bank" else [])
    for part in parts:  # pred holds one finished folder per pass; the others are one step's folder
        folder = first / "round-01" / part
        if folder.is_dir() and (part == "pred" or (folder / "manifest.json").exists()):
            shutil.copytree(folder, run / "round-01" / part, copy_function=shutil.copy2)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--train-scenes", type=int, default=500)
    parser.add_argument("--val-scenes", type=int, default=200)
    parser.add_argument("--size", default="small")
    parser.add_argument("--pretrain-epochs", type=int, help="default: the loop's pretrain_epochs (ss3dctl loop --print-config)")
    parser.add_argument("--train-epochs", type=int, help="default: the loop's train_epochs")
    parser.add_argument("--workers", type=int, help="WORKERS for the sharded steps (default: the loop's)")
    parser.add_argument("--train-source", nargs="+", choices=SOURCES,
                        help="run the round once per TRAIN_SOURCE (in OUT/run-SOURCE, pretraining shared); default: one run, the loop's")
    parser.add_argument("--out", type=Path, default=REPO / "runs" / "bench-round")
    parser.add_argument("--data", type=Path, help="existing training dataset (default: synthesise into OUT/data/train)")
    parser.add_argument("--val", type=Path, help="existing validation dataset (default: synthesise into OUT/data/val)")
    parser.add_argument("--pretrained", type=Path, help="run folder of a detector pretrained on this sparse split: seeds round 0")
    parser.add_argument("--kernels", nargs="+", choices=("gemm-wgrad", "sparse-first-conv"),
                        help="KERNELS of the loop: PillarConfig.kernels for pretrain and train (default: none)")
    parser.add_argument("--no-cost", action="store_true", help="skip the FLOP/peak/phase/layer measurement of round 2's training")
    parser.add_argument("--ss3dctl", help="the command make runs as SS3DCTL (default: the loop's), e.g. another checkout's")
    args = parser.parse_args()

    out = args.out.resolve()
    settings = {"DATA": args.data or f"synth:{args.train_scenes}", "VAL": args.val or f"synth:{args.val_scenes}", "SYNTH_DIR": out / "data",
                "SIZE": args.size, "T": 2}
    for key, value in (("PRETRAIN_EPOCHS", args.pretrain_epochs), ("TRAIN_EPOCHS", args.train_epochs), ("WORKERS", args.workers),
                       ("SS3DCTL", args.ss3dctl), ("KERNELS", " ".join(args.kernels) if args.kernels else None)):
        if value is not None:
            settings[key] = value
    if not args.train_source:
        run = out / "run"
        seed_round0(args.pretrained, run)
        result = bench_run(run, settings, not args.no_cost)
        print("\n".join(result["lines"]))
        report = {"settings": {k: str(v) for k, v in {"RUN": run, **settings}.items()}, **{k: v for k, v in result.items() if k != "lines"}}
    else:
        sources = list(dict.fromkeys(args.train_source))
        runs = {src: out / ("run-" + src.replace("+", "-")) for src in sources}
        shared = {**settings, "SPARSE": out / "sparse"}  # one sparse split, so the copied round 0 stays valid
        seed_round0(args.pretrained, runs[sources[0]])
        results = {}
        for src in sources:
            share_source_independent(runs[sources[0]], runs[src], src)
            results[src] = bench_run(runs[src], {**shared, "TRAIN_SOURCE": src}, not args.no_cost)
            print(f"\n=== TRAIN_SOURCE={src}" + "\n".join(results[src]["lines"]))
        lines = ["", "round 2 by TRAIN_SOURCE (train: round 2's training; AP: moderate 3D R40 on VAL after rounds 1 and 2)",
                 f"{'source':12s} {'round s':>8s} {'train s':>8s} {'steps':>6s} {'s/step':>7s}  "
                 + " ".join(f"{c[:3] + ' r1':>7s} {c[:3] + ' r2':>7s}" for c in CLASSES)]
        for src, res in results.items():
            tr, ap = res["train"], res["moderate_ap_3d_r40"]
            num = lambda v, f: format(v, f) if isinstance(v, (int, float)) else "-"  # noqa: E731
            lines.append(f"{src:12s} {num(res['round2_seconds'], '8.1f'):>8s} {num(tr.get('train_seconds'), '8.1f'):>8s} "
                         f"{num(tr.get('steps'), 'd'):>6s} {num(tr.get('seconds_per_step'), '7.3f'):>7s}  "
                         + " ".join(f"{fmt(ap['1'].get(c)):>7s} {fmt(ap['2'].get(c)):>7s}" for c in CLASSES))
        print("\n".join(lines))
        report = {"settings": {k: str(v) for k, v in shared.items()}, "runs": {s: str(r) for s, r in runs.items()},
                  "by_source": {s: {k: v for k, v in r.items() if k != "lines"} for s, r in results.items()}}
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench.json").write_text(json.dumps(report, indent=2))
    print(f"wrote {out / 'bench.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
