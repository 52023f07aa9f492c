"""The paper's table on our data: full labels vs sparse labels vs SS3D++ (and the ablations).

    python bench/bench_loop.py [--train-scenes 500 --val-scenes 200 --rounds 3 --size small]
    python bench/bench_loop.py --ablation      # adds RBMM only, CMIM only, and DLF/DCS/DCF off
    python bench/bench_loop.py --ablation --ablation-rounds 2   # the ablations compared at round 2

Everything runs through the Makefile (pipelines/loop.mk) into runs/bench/, so an interrupted bench
resumes where it stopped. Prints 3D and BEV AP R40 per class and difficulty for each row, the final
bank precision, and wall time; writes runs/bench/bench.json.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CLASSES = ("Car", "Pedestrian", "Cyclist")
LEVELS = ("easy", "moderate", "hard")


def make(target: str, **settings) -> float:
    args = ["make", "--no-print-directory", "-C", str(REPO), target] + [f"{k}={v}" for k, v in settings.items()]
    print("+", " ".join(args[4:]) if len(args) > 4 else target, flush=True)
    start = time.time()
    subprocess.run(args, check=True)
    return time.time() - start


def ap_row(eval_json: Path) -> dict:
    return json.loads(eval_json.read_text())


def seed_round0(pretrained: Path | None, run: Path) -> None:
    """Copy a pretrained detector's run folder into RUN/round-00/model (mtimes kept, so make sees
    round 0 as done); the checkpoint's own config says what it was trained on."""
    if pretrained is None or (run / "round-00" / "model" / "student.pt").exists():
        return
    shutil.copytree(pretrained, run / "round-00" / "model", copy_function=shutil.copy2)


def fmt(v) -> str:
    return "   -  " if v is None else f"{v:6.2f}"


def print_table(rows: list[tuple[str, dict, dict]]) -> str:
    lines = []
    for metric in ("3d", "bev"):
        head = f"{'method':28s}" + "".join(f"| {c[:3]} {lvl[:3]:3s} " for c in CLASSES for lvl in LEVELS)
        lines.append(f"AP R40 ({metric.upper()})")
        lines.append(head)
        lines.append("-" * len(head))
        for name, ap, _ in rows:
            cells = "".join(f"| {fmt(ap.get(c, {}).get(metric, {}).get('R40', {}).get(lvl))}  " for c in CLASSES for lvl in LEVELS)
            lines.append(f"{name:28s}{cells}")
        lines.append("")
    lines.append(f"{'method':28s}| bank precision (all) | bank size | wall time (s)")
    for name, _, extra in rows:
        p = extra.get("bank_precision")
        lines.append(f"{name:28s}| {('%.3f' % p) if p is not None else '  -  ':>20s} | {str(extra.get('bank_size', '-')):>9s} | {extra.get('seconds', 0):.0f}")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--train-scenes", type=int, default=500)
    parser.add_argument("--val-scenes", type=int, default=200)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--size", default="small")
    parser.add_argument("--pretrain-epochs", type=int, default=20)
    parser.add_argument("--train-epochs", type=int, default=4)
    parser.add_argument("--variants", type=int, default=2)
    parser.add_argument("--out", type=Path, default=REPO / "runs" / "bench")
    parser.add_argument("--ablation", action="store_true")
    parser.add_argument("--ablation-rounds", type=int, default=None, help="run the ablations up to this round (default: all)")
    # Sharing work with `make bench-detector` (same data, same sparsify and TrainConfig): point at its
    # datasets and run folders, and their pretrained detectors seed round 0 instead of retraining.
    parser.add_argument("--data", type=Path, help="existing training dataset (default: synthesise)")
    parser.add_argument("--val", type=Path, help="existing validation dataset (default: synthesise)")
    parser.add_argument("--sparse", type=Path, help="existing sparse split of --data")
    parser.add_argument("--full-sparse", type=Path, help="existing all-boxes split of --data (sparsify --per-scene 1000000)")
    parser.add_argument("--pretrained-sparse", type=Path, help="run folder of a detector pretrained on --sparse")
    parser.add_argument("--pretrained-full", type=Path, help="run folder of a detector pretrained on --full-sparse")
    args = parser.parse_args()

    bench_start = time.time()
    out = args.out
    data = dict(DATA=args.data or out / "data" / "train", VAL=args.val or out / "data" / "val", TRAIN_SCENES=args.train_scenes,
                VAL_SCENES=args.val_scenes, SIZE=args.size, PRETRAIN_EPOCHS=args.pretrain_epochs,
                TRAIN_EPOCHS=args.train_epochs, VARIANTS=args.variants, T=args.rounds)
    full_extra = {"SPARSE": args.full_sparse} if args.full_sparse else {}
    ss3d_extra = {"SPARSE": args.sparse} if args.sparse else {}
    seed_round0(args.pretrained_full, out / "full")
    seed_round0(args.pretrained_sparse, out / "ss3d")
    rows = []
    # 1. the detector on full labels: every annotatable box kept, all instances in the bank
    t = make("pretrain-round", RUN=out / "full", PER_SCENE=100000, **data, **full_extra)
    rows.append(("detector, full labels", ap_row(out / "full" / "round-00" / "eval.json"), {"seconds": t}))
    # 2. sparse labels (one box per scene) and 3. SS3D++ on them (round 0 is the sparse baseline)
    t0 = time.time()
    make("rounds", RUN=out / "ss3d", **data, **ss3d_extra)
    report = json.loads((out / "ss3d" / "report" / "report.json").read_text())
    rows.append(("detector, sparse labels", ap_row(out / "ss3d" / "round-00" / "eval.json"), {}))
    last = report["rounds"][-1]
    rows.append((f"SS3D++ ({args.rounds} rounds)", last["val_ap"],
                 {"bank_precision": last["bank"]["all"]["precision"], "bank_size": last["bank"]["all"]["instances"], "seconds": time.time() - t0}))
    if args.ablation:
        upto = args.ablation_rounds or args.rounds
        main_round = report["rounds"][upto]
        rows.append((f"SS3D++ (round {upto} of {args.rounds})", main_round["val_ap"],
                     {"bank_precision": main_round["bank"]["all"]["precision"], "bank_size": main_round["bank"]["all"]["instances"]}))
        # Mining starts in round 2, so every ablation but "CMIM only" shares round 1 (and the
        # predictions of round 2, made by round 1's teacher) with the main run: copy them.
        ablations = [("RBMM only (no mining)", {"MINE": 0}, True), ("SS3D++ without DLF", {"MINE_FLAGS": "--no-dlf"}, True),
                     ("SS3D++ without DCS", {"MINE_FLAGS": "--no-dcs"}, True), ("SS3D++ without DCF", {"MINE_FLAGS": "--no-dcf"}, True),
                     ("CMIM only (no RBMM)", {"BREAK_FLAGS": "--keep-points"}, False)]
        for name, extra, shares_round1 in ablations:
            tag = "-".join(f"{k}{v}" for k, v in extra.items()).replace("--", "").replace(" ", "").lower()
            run = out / f"abl-{tag}"
            if not (run / "round-00").exists():
                run.mkdir(parents=True, exist_ok=True)
                shutil.copytree(out / "ss3d" / "round-00", run / "round-00", copy_function=shutil.copy2)
                shutil.copy2(out / "ss3d" / "run.json", run / "run.json")
                if shares_round1:
                    shutil.copytree(out / "ss3d" / "round-01", run / "round-01", copy_function=shutil.copy2)
                    if upto >= 2:
                        shutil.copytree(out / "ss3d" / "round-02" / "pred", run / "round-02" / "pred", copy_function=shutil.copy2)
            t0 = time.time()
            for n in range(1, upto + 1):
                make(f"round-{n}", RUN=run, SPARSE=args.sparse or out / "ss3d" / "sparse", **data, **extra)
            make("report", RUN=run)
            rep = json.loads((run / "report" / "report.json").read_text())["rounds"][upto]
            rows.append((name, rep["val_ap"], {"bank_precision": rep.get("bank", {}).get("all", {}).get("precision"),
                                               "bank_size": rep.get("bank", {}).get("all", {}).get("instances"), "seconds": time.time() - t0}))
    table = print_table(rows)
    print(table)
    total = time.time() - bench_start
    print(f"whole bench (this call, steps already done are skipped): {total:.0f} s")
    (out / "bench.json").write_text(json.dumps({"settings": {k: str(v) for k, v in data.items()}, "seconds": total, "rows": [
        {"name": n, "ap": ap, **extra} for n, ap, extra in rows]}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
