"""The paper's offline setting with unlabeled scenes (`make bench-unlabeled`).

    python bench/bench_unlabeled.py [--world street --train-scenes 500 --val-scenes 200 --labeled-fraction 0.15
                                     --rounds 3 --size small --pretrain-epochs 20 --train-epochs 4 --out runs/bench-unlabeled]

A share of the training scenes (``--labeled-fraction``, about 15%) gets one box each and the rest are
unlabeled (``sparsify --labeled-fraction``): pretraining learns from the labeled scenes only, and the
unlabeled ones enter through predict, mine, break-background and compose. The comparison runs the same
loop on the same labeled scenes alone: a dataset of just those scenes, whose sparse split picks the
same box in each (sparsify draws it from the scene's own seed). Prints, per class, the pseudo-label
coverage of the unlabeled scenes' objects (truth boxes with points that a final-bank instance matches)
and its accuracy (the share of the bank's instances in unlabeled scenes that are correct), against
the targets (coverage >= 60% at accuracy >= 90%; the paper: 60%, 92/85/88%), and moderate 3D AP R40
of both runs round by round (target: above the labeled-only run). Everything runs through the
Makefile into OUT, so a rerun resumes; writes OUT/bench.json.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from bench.bench_loop import CLASSES, make  # noqa: E402
from bench.bench_world import moderate_3d  # noqa: E402

COVERAGE, ACCURACY = 0.60, 0.90


def labeled_subset(data: Path, split: Path, out: Path) -> int:
    """``out``: the scenes of ``data`` that ``split.json`` lists as labeled, with all their boxes (a
    dataset like ``synth``'s, so the loop's sparsify runs on it); returns the number of scenes."""
    from ss3dctl.tables.dataset import read_scenes, scene_shards, write_dataset
    from ss3dctl.engine.shards import list_shards, read_shard
    from ss3dctl.tables.boxes import boxes_from_arrow, concat_boxes

    labeled = set(json.loads(split.read_text())["labeled"])
    if (out / "manifest.json").exists():
        return len(labeled)
    scenes, boxes = [], []
    for scene_file, box_file in zip(scene_shards(data), list_shards(data, "boxes")):
        scenes += [s for s in read_scenes(scene_file) if s.scene_id in labeled]
        part = boxes_from_arrow(read_shard(box_file, "boxes"))
        boxes.append(part.take(np.flatnonzero(np.isin(part.scene_id, list(labeled)))))
    write_dataset(out, scenes, concat_boxes(boxes))
    return len(scenes)


def same_annotations(mixed_sparse: Path, alone_sparse: Path) -> bool:
    """Both runs annotate the same box in each labeled scene (what makes the comparison fair)."""
    from ss3dctl.tables.dataset import read_boxes

    keys = lambda b: sorted(zip(b.scene_id.tolist(), b.box_index.tolist()))  # noqa: E731
    return keys(read_boxes(mixed_sparse)) == keys(read_boxes(alone_sparse))


def coverage_by_round(run: Path, rounds: int) -> list[dict | None]:
    """``unlabeled_coverage`` of the bank each round 1..``rounds`` trained on (how coverage grows over the
    rounds, and at what accuracy); None for a round whose bank is not made yet."""
    from ss3dctl.run.layout import RunLayout

    layout = RunLayout(run)
    sparse = layout.sparse()
    banks = [layout.bank_dir(t, sparse, mine=None, temporal=None) for t in range(1, rounds + 1)]
    return [None if bank is None else unlabeled_coverage(sparse, bank) for bank in banks]


def unlabeled_coverage(sparse: Path, bank_dir: Path) -> dict:
    """Per class: coverage and accuracy of the bank of ``bank_dir`` on the unlabeled scenes of ``sparse``
    (its ``split.json``): the share of their truth boxes with points that a bank instance matches, and
    the share of the bank's instances there that are correct."""
    from ss3dctl.run.bank_quality import box_accuracy
    from ss3dctl.tables.dataset import read_boxes
    from ss3dctl.tables.bank import read_bank_table
    import pyarrow as pa

    unlabeled = set(json.loads((Path(sparse) / "split.json").read_text())["unlabeled"])
    bank = read_bank_table(bank_dir)
    bank = bank.filter(pa.array(np.isin(np.asarray(bank.column("scene_id").to_pylist(), dtype=object), list(unlabeled))))
    gt = read_boxes(sparse, "gt_boxes")
    gt = gt.take(np.flatnonzero(np.isin(gt.scene_id, list(unlabeled))))
    acc = box_accuracy(bank, gt)
    return {"bank": str(bank_dir), "unlabeled_scenes": len(unlabeled),
            **{c: {"instances": acc[c].get("instances"), "coverage": acc[c].get("recall"), "accuracy": acc[c].get("precision")} for c in CLASSES}}


def coverage_verdict(coverage: float | None, accuracy: float | None) -> bool | None:
    """The coverage/accuracy target for one class: None only when the unlabeled scenes hold none of its
    objects. A bank with no instance of the class has no accuracy, but its coverage of 0 misses."""
    if coverage is None:
        return None
    return coverage >= COVERAGE and accuracy is not None and accuracy >= ACCURACY


def moderate_by_round(run: Path, rounds: int) -> list[dict]:
    return [moderate_3d(run / f"round-{t:02d}" / "eval.json") for t in range(rounds + 1)]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--world", default="street", choices=("kind", "street"))
    parser.add_argument("--train-scenes", type=int, default=500)
    parser.add_argument("--val-scenes", type=int, default=200)
    parser.add_argument("--labeled-fraction", type=float, default=0.15)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--size", default="small")
    parser.add_argument("--pretrain-epochs", type=int, default=20)
    parser.add_argument("--train-epochs", type=int, default=4)
    parser.add_argument("--out", type=Path, default=REPO / "runs" / "bench-unlabeled")
    args = parser.parse_args()

    start = time.time()
    out = args.out
    common = dict(WORLD=args.world, VAL=f"synth:{args.val_scenes}", SYNTH_DIR=out / "data", SIZE=args.size,
                  PRETRAIN_EPOCHS=args.pretrain_epochs, TRAIN_EPOCHS=args.train_epochs, T=args.rounds)
    seconds = {"with_unlabeled": make("rounds", RUN=out / "mixed", DATA=f"synth:{args.train_scenes}",
                                      LABELED_FRACTION=args.labeled_fraction, **common)}
    n_labeled = labeled_subset(out / "data" / "train", out / "mixed" / "sparse" / "split.json", out / "data" / "labeled")
    seconds["labeled_only"] = make("rounds", RUN=out / "labeled", DATA=out / "data" / "labeled", **common)

    same = same_annotations(out / "mixed" / "sparse", out / "labeled" / "sparse")
    if not same:
        print("warning: the two runs annotate different boxes in the labeled scenes; the comparison is not like for like")
    by_round = coverage_by_round(out / "mixed", args.rounds)
    cov = by_round[-1]
    mixed, alone = moderate_by_round(out / "mixed", args.rounds), moderate_by_round(out / "labeled", args.rounds)
    print(f"\n{n_labeled} labeled scenes (one box each), {cov['unlabeled_scenes']} unlabeled; {args.rounds} rounds; final bank {cov['bank']}")
    print(f"{'class':12s}| coverage | accuracy | instances | coverage >= {100 * COVERAGE:.0f}% at accuracy >= {100 * ACCURACY:.0f}%")
    targets = {}
    for c in CLASSES:
        k, a = cov[c]["coverage"], cov[c]["accuracy"]
        ok = coverage_verdict(k, a)
        targets[f"{c} coverage/accuracy"] = ok
        cell = lambda v: "      - " if v is None else f"{100 * v:7.1f}%"  # noqa: E731
        print(f"{c:12s}| {cell(k)} | {cell(a)} | {cov[c]['instances'] or 0:>9} | {'-' if ok is None else ('met' if ok else 'MISSED')}")
    print("\ncoverage / accuracy of the unlabeled scenes' objects, by the bank each round trained on")
    for t, r in enumerate(by_round, start=1):
        pct = lambda v: "  - " if v is None else f"{100 * v:4.1f}"  # noqa: E731
        print(f"  round {t:>2}: " + ("not made yet" if r is None else
                                    "  ".join(f"{c[:3]} {pct(r[c]['coverage'])} / {pct(r[c]['accuracy'])}" for c in CLASSES)))
    print("\nmoderate 3D AP R40: with the unlabeled scenes / the labeled scenes alone")
    for t, (m, a) in enumerate(zip(mixed, alone)):
        print(f"  round {t:>2}: " + "  ".join(f"{c[:3]} {m[c] if m[c] is not None else float('nan'):6.2f} / {a[c] if a[c] is not None else float('nan'):6.2f}"
                                          for c in CLASSES))
    for c in CLASSES:
        m, a = mixed[-1][c], alone[-1][c]
        targets[f"{c} AP above labeled-only"] = None if m is None or a is None else m > a
    print("\ntargets: " + ", ".join(f"{k} {'-' if v is None else ('met' if v else 'MISSED')}" for k, v in targets.items()))
    total = time.time() - start
    print(f"wall time (this call): {total:.0f} s")
    (out / "bench.json").write_text(json.dumps({"settings": vars(args) | {"out": str(out)}, "labeled_scenes": n_labeled, "same_annotations": same, "coverage": cov, "coverage_by_round": by_round,
                                                "ap_with_unlabeled": mixed, "ap_labeled_only": alone, "targets": targets,
                                                "seconds": seconds | {"total": total}}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
