"""Whether what bank revision retires comes back: per round of a run, the instances it retired that a
later round mined again at the same place (next round / later / never), correct or wrong against the
hidden truth. Evaluation only; it reads the run's bank history, it trains nothing.

Run: ``python bench/retired_returns.py RUN [--last T]`` (the bank chain of ``RUN/round-TT/mined``;
default: the newest round that mined), e.g. ``python bench/retired_returns.py runs/bench/ss3d``.
Instances that come back in the next round are those ``mine --retire-after 2`` would have kept.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make the repository root importable
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from ss3dctl.run.bank_quality import RETURNS, retired_returns  # noqa: E402
from ss3dctl.tables.dataset import read_boxes  # noqa: E402
from ss3dctl.tables.common import CLASSES  # noqa: E402


def format_returns(returns: dict) -> str:
    """One line per round and one for all rounds but the last: retired n, then per RETURNS entry the
    instances (wrong among them) and their share of the retired."""
    lines = ["round | retired | " + " | ".join(f"{k:>20s}" for k in RETURNS) + "   (n, wrong, share of retired)"]
    total = {k: [0, 0] for k in RETURNS}
    for r, when in sorted(returns.items()):
        counts = {k: (sum(sum(v.values()) for v in when[k].values()), sum(sum(v.values()) - v["correct"] for v in when[k].values()))
                  for k in RETURNS}
        n = sum(c[0] for c in counts.values())
        if r != max(returns):  # the last round's retirements cannot come back yet
            for k in RETURNS:
                total[k][0] += counts[k][0]
                total[k][1] += counts[k][1]
        lines.append(f"{r:5d} | {n:7d} | " + " | ".join(f"{c[0]:7d} {c[1]:5d} {100 * c[0] / max(n, 1):5.1f}%" for c in counts.values()))
    n = sum(v[0] for v in total.values())
    if n:
        lines.append("  all | " + f"{n:7d} | " + " | ".join(f"{v[0]:7d} {v[1]:5d} {100 * v[0] / n:5.1f}%" for v in total.values())
                     + "   (every round but the last)")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="a run folder (RUN/sparse, RUN/round-TT/mined)")
    parser.add_argument("--last", type=int, default=None, help="the round whose bank chain to read (default: the newest that mined)")
    args = parser.parse_args(argv)
    rounds = sorted(int(p.parent.parent.name.split("-")[1]) for p in args.run.glob("round-*/mined/manifest.json"))
    last = args.last if args.last is not None else (rounds[-1] if rounds else None)
    if last is None or not (args.run / f"round-{last:02d}" / "mined" / "manifest.json").exists():
        print(f"error: {args.run}: no finished mine output" + (f" for round {last}" if last is not None else ""), file=sys.stderr)
        return 2
    returns = retired_returns(args.run / f"round-{last:02d}" / "mined", read_boxes(args.run / "sparse", "gt_boxes"))
    print(format_returns(returns))
    for r, when in sorted(returns.items()):
        print(f"{r:5d} | " + "   ".join(f"{k}: " + " ".join(f"{c[:3]} {when[k][c]['correct']}/{sum(when[k][c].values()) - when[k][c]['correct']}"
                                                       for c in CLASSES) for k in RETURNS) + "   (correct/wrong)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
