"""The paper's table on our data: full labels vs sparse labels vs SS3D++ (and the ablations).

    python bench/bench_loop.py [--world street --train-scenes 500 --val-scenes 1000 --rounds 10 --size small --seeds 2]
    python bench/bench_loop.py --world yard          # the same settings on the second world (runs/bench-yard)
    python bench/bench_loop.py --world yard-crowded  # and on its crowded variant (runs/bench-yard-crowded)
    python bench/bench_loop.py --ablation      # adds RBMM only, CMIM only, DLF/DCS/DCF off, revision and guards off
    python bench/bench_loop.py --ablation --ablation-rounds 3   # the ablations compared at round 3
    python bench/bench_loop.py --preset paper   # the paper's Algorithms 1-3 exactly, into runs/bench-paper

The default is `make bench`: the paper's KITTI schedule (T = 10) on the street world, 1,000
validation scenes, two run seeds. Everything runs through the Makefile (pipelines/loop.mk) into
runs/bench/ (runs/bench-<world>/ for another world), so an interrupted bench resumes where it
stopped. ``--seeds N`` repeats the whole experiment (SS3D++ and the full-label reference, all their
rounds) with RUN_SEED 1 .. N-1 on the same data and sparse split (bench/seed_noise.py says why),
adds those runs' final rows to the table and prints the spread per class: the noise a change must
exceed. The time target is checked on the first seed's runs. Prints 3D and BEV AP R40 per class and difficulty for each row, the final
bank precision and wall time, the headline rows (the final AP beside the curated dataset RUN/curated's
precision and recall per class, against the target recall >= 85% at precision >= 95%), then SS3D++'s per-round table (bench/round_table.py: AP per class, bank
precision / recall per class, retirements, removal recall, seconds) with its targets, and the
full-label reference's AP by round with both detectors' optimizer steps. The reference is pretrained
like round 0, then continued ``--full-rounds`` rounds of the same loop with every box annotated and
nothing mined (MINE=0): ``--full-rounds`` = ``--rounds`` gives it SS3D++'s own budget of optimizer
steps, and is the default (at 2 rounds the reference had not plateaued; bench/RESULTS.md); fewer rounds print its curve, to show whether it has
plateaued. Writes runs/bench/bench.json.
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
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from bench import round_table, seed_noise  # noqa: E402
from ss3dctl.datasets.world import WORLDS  # noqa: E402
from ss3dctl.run.layout import RunLayout  # noqa: E402
from ss3dctl.run.report import step_seconds  # noqa: E402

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


def moderate_of(ap: dict | None) -> dict:
    return {c: round_table.moderate(ap, c) for c in CLASSES}


def read_curated(run: Path) -> dict | None:
    """``RUN/curated/summary.json`` (make rounds' last step), None where the run has none."""
    path = RunLayout(run).curated / "summary.json"
    return json.loads(path.read_text()) if path.exists() else None


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--train-scenes", type=int, default=500)
    parser.add_argument("--val-scenes", type=int, default=1000,
                        help="validation scenes (prediction is cheap next to training; 200 could not tell 1 AP point from noise)")
    parser.add_argument("--world", default="street", choices=tuple(WORLDS),
                        help="the synthetic world; settings are the street world's whatever the world")
    parser.add_argument("--seeds", type=int, default=2,
                        help="run seeds: the whole experiment repeated with RUN_SEED 1 .. N-1, the spread printed (1 = no repeat)")
    parser.add_argument("--rounds", type=int, default=10)
    parser.add_argument("--full-rounds", type=int, default=None,
                        help="rounds the full-label reference continues (MINE=0); default --rounds: the same optimizer steps as SS3D++")
    parser.add_argument("--size", default="small")
    parser.add_argument("--pretrain-epochs", type=int, default=20)
    parser.add_argument("--train-epochs", type=int, default=4)
    parser.add_argument("--variants", type=int, default=2)
    parser.add_argument("--preset", default="default", choices=("default", "paper"),
                        help="the loop's preset (PRESET); paper: Algorithms 1-3 as written")
    parser.add_argument("--out", type=Path, default=None,
                        help="default runs/bench, runs/bench-<world> for another world, with -<preset> for another preset")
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
    args = parser.parse_args(argv)
    if args.full_rounds is None:  # the reference's default budget: SS3D++'s optimizer steps
        args = argparse.Namespace(**{**vars(args), "full_rounds": args.rounds})
    if args.out is None:  # one folder per world and preset: make reuses a dataset by its path alone
        name = "bench" + ("" if args.world == "street" else f"-{args.world}") + ("" if args.preset == "default" else f"-{args.preset}")
        args = argparse.Namespace(**{**vars(args), "out": REPO / "runs" / name})
    if args.seeds < 1:
        parser.error("--seeds must be >= 1")
    return args


def check_world(data: Path, world: str, scenes: int) -> None:
    """Refuse (one line, exit 2) a dataset folder synthesised with another world or scene count: make
    would reuse it by its path alone."""
    manifest = Path(data) / "manifest.json"
    if not manifest.exists():
        return
    made = json.loads(manifest.read_text()).get("synth")
    if made is not None and (made.get("world") != WORLDS[world].to_dict() or int(made.get("scenes", -1)) != int(scenes)):
        print(f"error: {data} was synthesised with other settings than --world {world} with {scenes} scenes; use another --out",
              file=sys.stderr)
        sys.exit(2)


def main() -> int:
    args = parse_args()

    bench_start = time.time()
    out = args.out
    data = dict(WORLD=args.world, DATA=args.data or f"synth:{args.train_scenes}", VAL=args.val or f"synth:{args.val_scenes}",
                SYNTH_DIR=out / "data", SIZE=args.size, PRETRAIN_EPOCHS=args.pretrain_epochs,
                TRAIN_EPOCHS=args.train_epochs, VARIANTS=args.variants, T=args.rounds, PRESET=args.preset)
    if args.data is None:
        check_world(out / "data" / "train", args.world, args.train_scenes)
    if args.val is None:
        check_world(out / "data" / "val", args.world, args.val_scenes)
    full_extra = {"SPARSE": args.full_sparse} if args.full_sparse else {}
    ss3d_extra = {"SPARSE": args.sparse} if args.sparse else {}
    seed_round0(args.pretrained_full, out / "full")
    seed_round0(args.pretrained_sparse, out / "ss3d")
    # SS3D++ runs first, so a bench stopped part-way has its rounds (it resumes the rest).
    # 1. sparse labels (one box per scene) and SS3D++ on them (round 0 is the sparse baseline)
    t0 = time.time()
    make("rounds", RUN=out / "ss3d", **data, **ss3d_extra)
    ss3d_seconds = time.time() - t0
    report = json.loads((out / "ss3d" / "report" / "report.json").read_text())
    # 2. the detector on full labels: every annotatable box kept, all instances in the bank
    t = make("pretrain-round", RUN=out / "full", PER_SCENE=100000, **data, **full_extra)
    rows = [("detector, full labels", ap_row(out / "full" / "round-00" / "eval.json"), {"seconds": t})]
    if args.full_rounds > 0:  # the same loop on full labels, nothing mined: its budget and its curve
        t = make("rounds", RUN=out / "full", PER_SCENE=100000, MINE=0, **{**data, "T": args.full_rounds}, **full_extra)
        rows.append((f"full labels, {args.full_rounds} more rounds", ap_row(out / "full" / f"round-{args.full_rounds:02d}" / "eval.json"),
                     {"seconds": t}))
    rows.append(("detector, sparse labels", ap_row(out / "ss3d" / "round-00" / "eval.json"), {}))
    last = report["rounds"][-1]
    rows.append((f"SS3D++ ({args.rounds} rounds)", last["val_ap"],
                 {"bank_precision": last["bank"]["all"]["precision"], "bank_size": last["bank"]["all"]["instances"], "seconds": ss3d_seconds}))
    n_main = len(rows)  # the other seeds' rows go here, beside the first seed's
    if args.ablation:
        upto = args.ablation_rounds or args.rounds
        main_round = report["rounds"][upto]
        rows.append((f"SS3D++ (round {upto} of {args.rounds})", main_round["val_ap"],
                     {"bank_precision": main_round["bank"]["all"]["precision"], "bank_size": main_round["bank"]["all"]["instances"]}))
        # Mining starts in round 2, so every ablation but "CMIM only" shares round 1 (and the
        # predictions of round 2, made by round 1's teacher) with the main run: copy them.
        ablations = [("RBMM only (no mining)", {"MINE": 0}, True), ("SS3D++ without DLF", {"MINE_FLAGS": "--no-dlf"}, True),
                     ("SS3D++ without DCS", {"MINE_FLAGS": "--no-dcs"}, True), ("SS3D++ without DCF", {"MINE_FLAGS": "--no-dcf"}, True),
                     ("SS3D++ without bank revision", {"MINE_FLAGS": "--no-revise"}, True),
                     ("SS3D++ without clutter guard", {"MINE_FLAGS": "--no-clutter-guard"}, True),
                     ("SS3D++ without teacher guard", {"MINE_FLAGS": "--no-teacher-guard"}, True),
                     ("SS3D++, teacher guard at score 0.5", {"MINE_FLAGS": "--teacher-guard-score 0.5"}, True),
                     ("SS3D++, retire after 2 unsupported rounds", {"MINE_FLAGS": "--retire-after 2"}, True),
                     ("CMIM only (no RBMM)", {"BREAK_FLAGS": "--keep-points"}, False)]
        if args.preset == "default":  # this project's additions all off together, the paper's thresholds: from round 1 on
            ablations.append(("paper, exact", {"PRESET": "paper"}, False))
        for name, extra, shares_round1 in ablations:
            tag = "-".join(f"{k}{v}" for k, v in extra.items()).replace("--", "").replace(" ", "").lower()
            run = out / f"abl-{tag}"
            if not (run / "round-00").exists():
                run.mkdir(parents=True, exist_ok=True)
                shutil.copytree(out / "ss3d" / "round-00", run / "round-00", copy_function=shutil.copy2)
                shutil.copy2(out / "ss3d" / "run.json", run / "run.json")
                if "PRESET" in extra:  # d0 is made in round 1 with the preset's own d0_min_score
                    (run / "round-00" / "d0.json").unlink(missing_ok=True)
                if shares_round1:
                    shutil.copytree(out / "ss3d" / "round-01", run / "round-01", copy_function=shutil.copy2)
                    if upto >= 2:
                        shutil.copytree(out / "ss3d" / "round-02" / "pred", run / "round-02" / "pred", copy_function=shutil.copy2)
            t0 = time.time()
            for n in range(1, upto + 1):
                make(f"round-{n}", RUN=run, SPARSE=args.sparse or out / "ss3d" / "sparse", **{**data, **extra})
            make("report", RUN=run)
            rep = json.loads((run / "report" / "report.json").read_text())["rounds"][upto]
            rows.append((name, rep["val_ap"], {"bank_precision": rep.get("bank", {}).get("all", {}).get("precision"),
                                               "bank_size": rep.get("bank", {}).get("all", {}).get("instances"), "seconds": time.time() - t0}))
    first_seed_seconds = time.time() - bench_start
    # The same experiment with other run seeds (same data, validation and sparse split): the noise.
    per_seed = [seed_noise.final_numbers(report, ap_row(out / "full" / f"round-{args.full_rounds:02d}" / "eval.json"))]
    for k in range(1, args.seeds):
        seeded = {**data, "RUN_SEED": k}
        t_ss3d = make("rounds", RUN=out / f"ss3d-seed{k}", SPARSE=args.sparse or out / "ss3d" / "sparse", **seeded)
        full_run = out / f"full-seed{k}"
        full_args = dict(RUN=full_run, PER_SCENE=100000, SPARSE=args.full_sparse or out / "full" / "sparse")
        t_full = make("pretrain-round", **full_args, **seeded)
        if args.full_rounds > 0:
            t_full += make("rounds", MINE=0, **full_args, **{**seeded, "T": args.full_rounds})
        rep_k = json.loads((out / f"ss3d-seed{k}" / "report" / "report.json").read_text())
        full_k = ap_row(full_run / f"round-{args.full_rounds:02d}" / "eval.json")
        last_k = rep_k["rounds"][-1]
        rows[n_main:n_main] = [(f"full +{args.full_rounds} rounds, seed {k}", full_k, {"seconds": t_full}),
                               (f"SS3D++ ({args.rounds} rounds), seed {k}", last_k["val_ap"],
                                {"bank_precision": last_k["bank"]["all"]["precision"], "bank_size": last_k["bank"]["all"]["instances"],
                                 "seconds": t_ss3d})]
        n_main += 2
        per_seed.append(seed_noise.final_numbers(rep_k, full_k))
    table = print_table(rows)
    print(table)
    curated_summary = read_curated(out / "ss3d")
    curated = round_table.curated_rows(curated_summary)
    print("\n" + round_table.format_headline(f"SS3D++ ({args.rounds} rounds)", moderate_of(last["val_ap"]), curated, curated_summary) + "\n")
    total = time.time() - bench_start
    print(f"whole bench (this call, steps already done are skipped): {total:.0f} s")
    per_round = round_table.round_rows(report)
    print("\n" + round_table.format_rounds(per_round))
    moderate = moderate_of
    full_curve = [(t, moderate(ap_row(out / "full" / f"round-{t:02d}" / "eval.json"))) for t in range(args.full_rounds + 1)]
    steps = {"ss3d": round_table.run_steps(out / "ss3d", args.rounds), "full": round_table.run_steps(out / "full", args.full_rounds)}
    print("\n" + round_table.format_curve("full-label reference", full_curve, steps["full"]))
    print(f"SS3D++: {steps['ss3d']} optimizer steps in all (pretraining and {args.rounds} rounds)")
    # The targets compare with the best the full-label reference reached (its own budget or SS3D++'s).
    best_full = {c: max((ap[c] for _, ap in full_curve if ap[c] is not None), default=None) for c in CLASSES}
    # A resumed bench's call is short: the time target takes the steps' own records when they add up to more.
    ss3d_seconds_by_round = {r["round"]: r.get("seconds") or {} for r in report["rounds"]}  # the report's report.step_seconds
    recorded = round_table.recorded_seconds(ss3d_seconds_by_round, step_seconds(RunLayout(out / "full")))
    print(f"both runs' steps by their own records: {recorded:.0f} s")
    targets = round_table.check_targets(per_round, best_full, moderate(ap_row(out / "ss3d" / "round-00" / "eval.json")),
                                        max(first_seed_seconds, recorded) / 60.0) + round_table.curated_targets(curated)
    if args.seeds > 1:
        print("\n" + seed_noise.format_noise(per_seed, list(range(args.seeds))))
    print("\ntargets (time: the first seed's part of this call or its steps' records, the longer):\n" + round_table.format_targets(targets))
    (out / "bench.json").write_text(json.dumps({"settings": {k: str(v) for k, v in data.items()}, "seconds": total, "recorded_seconds": recorded, "rows": [
        {"name": n, "ap": ap, **extra} for n, ap, extra in rows], "per_round": per_round, "full_curve": full_curve,
        "optimizer_steps": steps, "curated": curated, "targets": [{"target": n, "met": ok, "numbers": v} for n, ok, v in targets],
        "seeds": per_seed, "noise": seed_noise.spread(per_seed) if args.seeds > 1 else None}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
