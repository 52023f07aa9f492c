"""Bank box accuracy against the hidden truth, for the with/without ``refine-temporal`` measurement.

Run: ``python bench/bank_breakdown.py --gt SPARSE BANK_DIR [BANK_DIR ...] [--json OUT.json]``, e.g. the
mined bank of a round and the refined bank made from it (``RUN/round-03/mined`` and
``RUN/round-03/refined``). Per bank and class: mined (pseudo) instances, mean 3D IoU of the correct
ones, precision; and over the whole bank (annotations included) precision and recall, as
``ss3dctl report`` counts them (correct = 3D IoU >= 0.7 Car, 0.5 Pedestrian/Cyclist).

``--round T`` also asks whether a criterion value singles out the correct instances: of the instances
each bank gained in round T, per class, how many are kept and what share of them is correct at cuts
of their recorded values (paired IoU with the augmented twin, score, points).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make the repository root importable
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from ss3dctl.run.bank_quality import box_accuracy  # noqa: E402
from ss3dctl.tables.dataset import read_boxes  # noqa: E402
from ss3dctl.tables.common import CLASSES, SOURCE_PSEUDO  # noqa: E402
from ss3dctl.tables.bank import read_bank_table  # noqa: E402


def measure(bank_dir: Path, sparse: Path) -> dict:
    gt = read_boxes(sparse, "gt_boxes")
    bank = read_bank_table(bank_dir)  # resolved: base chain followed, retired instances out
    return {"bank": str(bank_dir), "mined": box_accuracy(bank, gt, source=SOURCE_PSEUDO), "whole": box_accuracy(bank, gt)}


CUTS = (("paired IoU", "consistency", (0.5, 0.6, 0.7, 0.8, 0.9)), ("score", "score", (0.5, 0.6, 0.7, 0.8, 0.9)),
        ("points", "num_points", (10, 20, 50, 100, 200)))


def accuracy_by_value(bank_dir: Path, sparse: Path, round_: int) -> dict:
    """``{class: {criterion: [(cut, kept, correct share or None), ...]}}`` over the instances the bank
    gained in ``round_`` (its resolved bank: those retired since are left out)."""
    import numpy as np
    import pyarrow as pa

    from ss3dctl.run.bank_quality import instance_kind_list

    gt = read_boxes(sparse, "gt_boxes")
    bank = read_bank_table(bank_dir)
    bank = bank.filter(pa.array(np.asarray(bank.column("round_added").to_numpy()) == round_))
    correct = np.array([kind == "correct" for kind in instance_kind_list(bank, gt)], dtype=bool)
    labels = np.asarray(bank.column("label").to_pylist(), dtype=object)
    out = {}
    for c in CLASSES:
        out[c] = {}
        for name, column, cuts in CUTS:
            values = np.asarray(bank.column(column).to_pylist(), dtype=np.float64)
            rows = []
            for cut in cuts:
                kept = (labels == c) & (values >= cut)
                rows.append((cut, int(kept.sum()), float(correct[kept].mean()) if kept.any() else None))
            out[c][name] = rows
    return out


def _f(v, pct=False):
    return "-" if v is None else (f"{100 * v:.1f}" if pct else f"{v:.4f}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("banks", nargs="+", type=Path, help="folders holding a bank table")
    parser.add_argument("--gt", required=True, type=Path, help="the sparse dataset (its gt_boxes)")
    parser.add_argument("--round", type=int, help="also: accuracy of the instances gained in this round at cuts of their criterion values")
    parser.add_argument("--json", type=Path, help="write the results here")
    args = parser.parse_args(argv)
    results = [measure(b, args.gt) for b in args.banks]
    print("bank | class | mined n | mined mean IoU (correct) | mined precision % | bank precision % | bank recall %")
    for r in results:
        for c in (*CLASSES, "all"):
            m, w = r["mined"][c], r["whole"][c]
            print(f"{r['bank']} | {c} | {m['instances']} | {_f(m['mean_iou_correct'])} | {_f(m['precision'], True)} | "
                  f"{_f(w['precision'], True)} | {_f(w.get('recall'), True)}")
    if args.round is not None:
        for r in results:
            r["by_value"] = accuracy_by_value(Path(r["bank"]), args.gt, args.round)
            print(f"\n{r['bank']}: instances gained in round {args.round}, kept / % correct at each cut")
            for c, criteria in r["by_value"].items():
                for name, rows in criteria.items():
                    print(f"  {c:10s} {name:10s} " + " | ".join(f">= {cut:g}: {n} @ {_f(share, True)}" for cut, n, share in rows))
    if args.json:
        args.json.write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
