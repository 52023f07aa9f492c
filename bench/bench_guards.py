"""mine with and without its guards, scored by the report's error breakdown.

    python bench/bench_guards.py --run runs/bench                 # every mining round of a finished run
    python bench/bench_guards.py --run runs/bench --rounds 2 3
    python bench/bench_guards.py --fresh runs/guards --scenes 40 --epochs 4   # a tiny street world from scratch

For each mining round t of RUN it re-runs ``mine`` on the round's own inputs (the plain and augmented
predictions of round t, the bank the run held after round t-1, d0) with the settings the run's mine
used (mine's ``summary.json`` records them), five ways: both guards on, clutter guard off, teacher guard off,
both off, and the teacher guard at a fixed score of 0.5 (``mine --teacher-guard-score``). Each is written to
RUN/bench-guards/round-TT/<variant> (the run's own folders are not touched). Prints per class what the
round newly mined (correct / misplaced / other class / background against the hidden truth, as
``ss3dctl report``), the bank's precision after the round, and what the guards rejected; where the run's
sparse split has unlabeled scenes (``sparsify --labeled-fraction``), also the bank's coverage and accuracy
on them, as ``make bench-unlabeled`` scores its final bank.

``--oracle DIR`` isolates the guards from the detector: a street world (``--scenes``), one box per
scene, and a "teacher" whose plain and augmented passes are every class truth box plus, at score
0.9 and perfectly consistent, a class-sized box on every unlabeled confuser in view (Pedestrian on
poles, sign posts, tree trunks, bins and mailboxes; Cyclist on parked and walked bicycles): the
clutter a teacher detects consistently. Its round ``--round`` (default 8, where lambda_k = d_min)
is measured: what the clutter guard removes of the confusers and of the true boxes.

``--fresh DIR`` first builds a tiny run: ``synth --world street`` (train and val), sparsify, pretrain
(micro detector), the plain and augmented passes of the pretrained teacher labelled round 2, and d0;
then measures round 2. Minutes on a laptop at the defaults; the numbers are then only a smoke test.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

CLASSES = ("Car", "Pedestrian", "Cyclist")
# Each variant: the GuardConfig fields it sets over the run's own (the rest, clutter_z and the recalls, stay the run's).
VARIANTS = {"guards on": {"use_clutter_guard": True, "use_teacher_guard": True},
            "no clutter guard": {"use_clutter_guard": False, "use_teacher_guard": True},
            "no teacher guard": {"use_clutter_guard": True, "use_teacher_guard": False},
            "guards off": {"use_clutter_guard": False, "use_teacher_guard": False},
            "teacher guard at 0.5": {"use_clutter_guard": True, "use_teacher_guard": True, "teacher_score": 0.5}}


def cli(*args) -> None:
    cmd = [sys.executable, "-m", "ss3dctl", "--quiet", *map(str, args)]
    print("+ ss3dctl", " ".join(map(str, args)), flush=True)
    subprocess.run(cmd, check=True, cwd=REPO)


def fresh_run(root: Path, scenes: int, epochs: int, seed: int) -> Path:
    data, sparse, model = root / "data" / "train", root / "sparse", root / "round-00" / "model"
    if not (data / "manifest.json").exists():
        cli("synth", "--scenes", scenes, "--seed", seed, "--out", data, "--azimuth-fov", 180, "--world", "street")
    if not (sparse / "manifest.json").exists():
        cli("sparsify", data, "--out", sparse, "--seed", 0)
    from ss3dctl.run.layout import init_run

    init_run(root, sparse, rounds=10, size="micro")
    if not (model / "teacher.pt").exists():
        cli("pretrain", sparse, "--out", model, "--epochs", epochs, "--detector-size", "micro")
    r2 = root / "round-02" / "pred"
    if not (r2 / "plain" / "manifest.json").exists():
        cli("predict", sparse, "--model", model / "teacher.pt", "--out", r2 / "plain", "--round", 2)
    if not (r2 / "aug" / "manifest.json").exists():
        cli("predict", sparse, "--model", model / "teacher.pt", "--out", r2 / "aug", "--round", 2, "--augment-seed", 2)
    if not (root / "round-00" / "d0.json").exists():
        cli("init-density", r2 / "plain", "--dataset", sparse, "--out", root / "round-00" / "d0.json")
    return root


CONFUSER_CLASS = {"parked_bicycle": "Cyclist", "walked_bicycle": "Cyclist"}  # the rest: Pedestrian-sized clutter
CLASS_DIMS = {"Pedestrian": (0.8, 0.6, 1.75), "Cyclist": (1.76, 0.6, 1.73)}


def confuser_boxes(synth_summary: dict, scene_ids: list[str]) -> dict[str, list[tuple[str, list[float]]]]:
    """Per scene: (class, class-sized box) on each unlabeled confuser in the evaluated view, from the
    street world regenerated with the dataset's synth settings (scene ids ``synth-SEED-INDEX``)."""
    import numpy as np

    from ss3dctl.datasets import synth as S
    from ss3dctl.datasets.world import world_named
    from ss3dctl.geometry.boxes import wrap_angle

    seed = int(synth_summary["seed"])
    config = S.SynthConfig(scenes=int(synth_summary["scenes"]), seed=seed, azimuth_fov_deg=180.0, world=world_named("street"))
    F, h_s = int(config.frames_per_sequence), float(config.sensor_height)
    out: dict = {}
    street, street_j = None, None
    for sid in scene_ids:
        i = int(sid.rsplit("-", 1)[1])
        j, f = divmod(i, F)
        if street_j != j:
            street, street_j = S._street(config, j), j
        ego = street.ego[f]
        for obj in street.unlabeled:
            x, y, heading = obj.track[f]
            lx, ly = S._to_lidar(np.array([x, y]), ego)
            if not (S.EVAL_X[0] <= lx <= S.EVAL_X[1] and S.EVAL_Y[0] <= ly <= S.EVAL_Y[1]):
                continue
            c = CONFUSER_CLASS.get(obj.label, "Pedestrian")
            l, w, h = CLASS_DIMS[c]
            out.setdefault(sid, []).append((c, [float(lx), float(ly), h / 2 - h_s, l, w, h, float(wrap_angle(heading - ego[2]))]))
    return out


def oracle_run(root: Path, scenes: int, seed: int, round_: int) -> Path:
    """A street world, one box per scene, and the clutter-detecting oracle teacher of round ``round_``."""
    import numpy as np

    from ss3dctl.tables.dataset import iter_scenes, read_boxes
    from ss3dctl.geometry.augment import GlobalAugment
    from ss3dctl.engine.tables_step import write_tables
    from ss3dctl.steps.init_density import init_density
    from ss3dctl.tables.common import CLASSES as CL
    from ss3dctl.tables.predictions import predictions_to_table

    data, sparse = root / "data" / "train", root / "sparse"
    if not (data / "manifest.json").exists():
        cli("synth", "--scenes", scenes, "--seed", seed, "--out", data, "--azimuth-fov", 180, "--world", "street")
    if not (sparse / "manifest.json").exists():
        cli("sparsify", data, "--out", sparse, "--seed", 0)
    from ss3dctl.run.layout import init_run

    init_run(root, sparse, rounds=10, size="oracle")
    pred = root / f"round-{round_:02d}" / "pred"
    if (pred / "aug" / "manifest.json").exists():
        return root
    gt = read_boxes(sparse, "gt_boxes")
    keep = np.isin(gt.label, list(CL)) & (gt.num_points > 0)
    ids = [s.scene_id for s in iter_scenes(sparse)]
    sids, labels, boxes = list(gt.scene_id[keep]), list(gt.label[keep]), [b for b in gt.boxes[keep]]
    clutter = confuser_boxes(json.loads((data / "summary.json").read_text()), ids)
    for sid in ids:
        for c, b in clutter.get(sid, []):
            sids.append(sid), labels.append(c), boxes.append(np.asarray(b))
    boxes = np.stack(boxes)
    scores = np.full(len(boxes), 0.9, np.float32)
    probs = np.zeros((len(boxes), len(CL)), np.float32)
    probs[np.arange(len(boxes)), [CL.index(c) for c in labels]] = 0.9
    augment = {"flip_x": True, "flip_y": False, "scale": 1.05, "rotation": 0.2}
    passes = (("plain", "original", boxes, None), ("aug", "augmented", GlobalAugment(**augment).apply_boxes(boxes), json.dumps(augment)))
    for pass_id, frame, b, aug in passes:
        table = predictions_to_table(sids, labels, b, scores, round_=round_, pass_id=pass_id, frame=frame, model_id="oracle",
                                     augment=aug, class_probs=probs)
        write_tables(pred / pass_id, "predict", [{"predictions": table}], round_=round_)
    init_density(sparse, pred / "plain", root / "round-00" / "d0.json", round_=round_)
    print(f"oracle teacher: {int(keep.sum())} truth boxes + {sum(map(len, clutter.values()))} confuser boxes", flush=True)
    return root


def mine_config(run: Path, t: int):
    """The MineConfig the run's mine of round t used (the ``config`` its ``summary.json`` records), else
    the defaults for the run's T with the round's teacher (round t-1's ``teacher.pt``) where it exists."""
    from ss3dctl.run.layout import RunLayout
    from ss3dctl.configs import config_from_dict
    from ss3dctl.steps.mine import MineConfig
    from ss3dctl.tables.predictions import teacher_model_id

    layout = RunLayout(run)
    summary = layout.round(t).mined / "summary.json"
    if summary.exists():
        record = json.loads(summary.read_text()).get("config")
        if isinstance(record, dict):
            return config_from_dict(MineConfig, record, f"{summary}: config")
    teacher = layout.round(t - 1).teacher
    return MineConfig(round=t, total_rounds=int(layout.meta().get("rounds", 10)),
                      teacher_id=teacher_model_id(teacher) if teacher.exists() else None)


def measure(run: Path, t: int, quiet: bool = True, clutter_z: float | None = None, variants=tuple(VARIANTS)) -> dict:
    from bench.bench_unlabeled import unlabeled_coverage
    from ss3dctl.run.bank_quality import box_accuracy, retired_errors
    from ss3dctl.eval.entry import ground_truth_table
    from ss3dctl.run.layout import RunLayout
    from ss3dctl.run.report import mined_errors
    from ss3dctl.steps.mine import mine
    from ss3dctl.tables.bank import read_bank_table
    from ss3dctl.tables.boxes import boxes_from_arrow
    from ss3dctl.engine.progress import set_quiet

    set_quiet(quiet)
    layout = RunLayout(run)
    sparse = layout.sparse()
    r = layout.round(t)
    bank = layout.bank_dir(t - 1, sparse, mine=None, temporal=None)  # as the run folder holds it; round 1's is the sparse one
    gt = boxes_from_arrow(ground_truth_table(sparse))
    split = sparse / "split.json"
    has_unlabeled = split.exists() and bool(json.loads(split.read_text()).get("unlabeled"))
    base = mine_config(run, t)
    if clutter_z is not None:
        base = replace(base, guards=replace(base.guards, clutter_z=clutter_z))
    out = {}
    for name in variants:
        config = replace(base, guards=replace(base.guards, **VARIANTS[name]))
        folder = run / "bench-guards" / f"z{base.guards.clutter_z:g}" / r.folder.name / name.replace(" ", "-")
        summary = mine(sparse, bank, r.pred("plain"), r.pred("aug"), layout.d0, folder, config)
        table = read_bank_table(folder)  # resolved (base chain followed, retired out)
        out[name] = {"mined": mined_errors(table, gt, t), "bank": box_accuracy(table, gt), "guards": summary["guards"],
                     "selected": summary["selected"], "retired": retired_errors(folder, gt, t)}
        if has_unlabeled:
            out[name]["unlabeled"] = unlabeled_coverage(sparse, folder)
    return out


def print_round(t: int, result: dict) -> None:
    from ss3dctl.run.report import MINED_KINDS

    print(f"\nround {t}: newly mined correct / misplaced / other class / background; bank precision after the round")
    head = f"{'variant':21s}" + "".join(f"| {c:28s}" for c in CLASSES)
    print(head)
    print("-" * len(head))
    for name, r in result.items():
        cells = ""
        for c in CLASSES:
            kinds = "/".join(str(r["mined"][c][k]) for k in MINED_KINDS)
            p = r["bank"][c]["precision"]
            cells += f"| {kinds:17s} P {'  -  ' if p is None else f'{100 * p:5.1f}'}  "
        print(f"{name:21s}{cells}")
    print("retired by the round's revision: n / wrong (not correct against the truth)")
    for name, r in result.items():
        print(f"  {name:21s}" + "   ".join(f"{c[:3]} {r['retired'][c]['retired']} / {r['retired'][c]['wrong']}" for c in CLASSES))
    if any("unlabeled" in r for r in result.values()):
        print("the bank on the unlabeled scenes: coverage / accuracy (instances)")
        for name, r in result.items():
            u = r["unlabeled"]
            pct = lambda v: "  -  " if v is None else f"{100 * v:5.1f}"  # noqa: E731
            print(f"  {name:21s}" + "   ".join(f"{c[:3]} {pct(u[c]['coverage'])} / {pct(u[c]['accuracy'])} ({u[c]['instances'] or 0})" for c in CLASSES))
    if "guards on" in result:
        on = result["guards on"]["guards"]
        print("clutter guard rejected (guards on): " + "; ".join(f"{c}: {on['clutter_rejected'][c] or 0}" for c in CLASSES))
    for name in ("guards on", "teacher guard at 0.5"):
        if name in result:
            print(f"weak-teacher guard ({name}): " + "; ".join(f"{c}: {t['reason']}{'' if t['mine'] else ' -> mines nothing'}"
                                                         for c, t in result[name]["guards"]["teacher"].items()))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, help="A run folder whose mining rounds are measured.")
    ap.add_argument("--rounds", type=int, nargs="*", help="Mining rounds (default: every round >= 2 with plain and aug predictions).")
    ap.add_argument("--fresh", type=Path, help="Build a tiny street-world run here first (then measure its round 2).")
    ap.add_argument("--oracle", type=Path, help="A street world and a clutter-detecting oracle teacher here (see above).")
    ap.add_argument("--round", dest="oracle_round", type=int, default=8, help="--oracle: the round measured.")
    ap.add_argument("--scenes", type=int, default=40)
    ap.add_argument("--epochs", type=int, default=4)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--clutter-z", type=float, default=None, help="The clutter guard's threshold (default: the run's, else the config's).")
    ap.add_argument("--variants", nargs="+", choices=list(VARIANTS), default=list(VARIANTS), metavar="NAME",
                    help=f"Which of {', '.join(repr(v) for v in VARIANTS)} (default: all).")
    ap.add_argument("--json", type=Path, help="Also write the results here.")
    args = ap.parse_args()
    if sum(x is not None for x in (args.run, args.fresh, args.oracle)) != 1:
        ap.error("give one of --run, --fresh, --oracle")
    if args.oracle:
        run = oracle_run(args.oracle, args.scenes, args.seed, args.oracle_round)
    else:
        run = fresh_run(args.fresh, args.scenes, args.epochs, args.seed) if args.fresh else args.run
    from ss3dctl.run.layout import RunLayout

    layout = RunLayout(run)
    rounds = args.rounds or [t for t, r in layout.rounds().items() if t >= 2 and (r.pred("plain") / "manifest.json").exists()
                             and (r.pred("aug") / "manifest.json").exists()]
    results = {}
    for t in rounds:
        results[t] = measure(run, t, clutter_z=args.clutter_z, variants=args.variants)
        print_round(t, results[t])
    if args.json:
        args.json.write_text(json.dumps(results, indent=1, default=str))


if __name__ == "__main__":
    main()
