"""Bank box accuracy against the hidden truth, for the with/without ``refine-temporal`` measurement.

Run: ``python bench/bank_accuracy.py --gt SPARSE BANK_DIR [BANK_DIR ...] [--json OUT.json]``, e.g. the
mined bank of a round and the refined bank made from it (``RUN/round-03/mined`` and
``RUN/round-03/refined``). Per bank and class: mined (pseudo) instances, mean 3D IoU of the correct
ones, precision; and over the whole bank (annotations included) precision and recall, as
``ss3dctl report`` counts them (correct = 3D IoU >= 0.7 Car, 0.5 Pedestrian/Cyclist).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make the repository root importable
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from ss3dctl.bank_accuracy import bank_accuracy  # noqa: E402
from ss3dctl.dataset import read_boxes  # noqa: E402
from ss3dctl.tables.common import CLASSES  # noqa: E402
from ss3dctl.tables.bank import read_bank_table  # noqa: E402


def measure(bank_dir: Path, sparse: Path) -> dict:
    gt = read_boxes(sparse, "gt_boxes")
    bank = read_bank_table(bank_dir)  # resolved: base chain followed, retired instances out
    return {"bank": str(bank_dir), "mined": bank_accuracy(bank, gt, pseudo_only=True), "whole": bank_accuracy(bank, gt)}


def _f(v, pct=False):
    return "-" if v is None else (f"{100 * v:.1f}" if pct else f"{v:.4f}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("banks", nargs="+", type=Path, help="folders holding a bank table")
    parser.add_argument("--gt", required=True, type=Path, help="the sparse dataset (its gt_boxes)")
    parser.add_argument("--json", type=Path, help="write the results here")
    args = parser.parse_args(argv)
    results = [measure(b, args.gt) for b in args.banks]
    print("bank | class | mined n | mined mean IoU (correct) | mined precision % | bank precision % | bank recall %")
    for r in results:
        for c in (*CLASSES, "all"):
            m, w = r["mined"][c], r["whole"][c]
            print(f"{r['bank']} | {c} | {m['instances']} | {_f(m['mean_iou_correct'])} | {_f(m['precision'], True)} | "
                  f"{_f(w['precision'], True)} | {_f(w.get('recall'), True)}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
