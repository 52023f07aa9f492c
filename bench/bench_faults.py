"""The reliability corpus as a table: each kind of corruption, how many cases were tried and held.

Run: ``make bench-faults`` or ``python bench/bench_faults.py [--verbose]``. The cases are those of
``tests/test_reliability.py`` (``fault_cases()``): one corrupted value (or a duplicated row or shard,
or a corrupted KITTI point cloud; or, from ``validation_cases()``, a referenced folder regenerated or
swapped, a name that would break KITTI text or leave a folder, an external detector's absurd output,
a malformed file, a row of a scene the dataset does not hold) in a copy of a small valid workspace,
and one CLI command that must refuse it. A case *holds* when the command exits 2 with one line on
stderr naming the file (and holding the words the case expects), writes no output and leaves its
inputs unchanged. The totals line counts tracebacks, partial outputs and changed inputs (each makes
its case fail). Cases that are known not to hold yet are counted as tried and listed under the
table with the reason.

Then (unless ``--no-kill``) the kill-rerun cases of ``tests/test_kill_rerun.py``: each sharded
step run as a subprocess, SIGKILLed at a random shard and rerun; a case holds when the rerun's
files are byte-identical to an uninterrupted run's (kind ``sigkill-rerun``, about a minute more).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if __package__ in (None, ""):  # run as a script: make the repository root importable
    sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))  # the corpus (and the toy dataset of conftest.py) live there

from test_reliability import build_workspace, fault_cases, run_case  # noqa: E402


class _KillFailure:
    """A kill-rerun case that did not hold, shaped like a corruption case for the listing below."""

    known_gap = None

    def __init__(self, name: str):
        self.name = name


def print_totals(failures) -> None:
    """The three counts the corpus exists to keep at zero, over every case that did not hold."""
    problems = [getattr(outcome, "problem", "") or "" for _, outcome in failures]
    counts = {label: sum(key in p for p in problems) for label, key in
              (("tracebacks", "an unexpected exception"), ("partial outputs", "output written"), ("changed inputs", "inputs changed"))}
    print(", ".join(f"{n} {label}" for label, n in counts.items()))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--verbose", action="store_true", help="Print every case and its message.")
    parser.add_argument("--no-kill", action="store_true", help="Skip the SIGKILL-and-rerun cases.")
    args = parser.parse_args()
    from ss3dctl.engine.progress import set_quiet

    set_quiet(True)
    tried, held = Counter(), Counter()
    failures = []
    start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="bench-faults-") as tmp:
        workspace = build_workspace(Path(tmp) / "workspace")
        for case in fault_cases():
            outcome = run_case(case, workspace, Path(tmp) / "scratch")
            tried[case.kind] += 1
            held[case.kind] += outcome.held
            if not outcome.held:
                failures.append((case, outcome))
            if args.verbose:
                print(f"{'held' if outcome.held else 'FAIL'}  {case.name}: {outcome.message.replace(tmp, '')}")
        if not args.no_kill:
            from test_kill_rerun import build_world, run_kill_case

            world = build_world(Path(tmp) / "kill-rerun")
            for name, case in world.cases.items():
                kill = run_kill_case(case, world.root)
                tried["sigkill-rerun"] += 1
                held["sigkill-rerun"] += kill.held
                if not kill.held:
                    failures.append((_KillFailure(f"sigkill-rerun {name}"), kill))
                if args.verbose:
                    print(f"{'held' if kill.held else 'FAIL'}  sigkill-rerun {name}: killed after {kill.done_at_kill} sidecars (target {kill.target}), {kill.unfinished_files} unfinished files {kill.problem}")
    width = max(len(k) for k in tried)
    print(f"\n{'kind':<{width}}  tried  held")
    for kind in sorted(tried):
        print(f"{kind:<{width}}  {tried[kind]:>5}  {held[kind]:>4}")
    print(f"{'all':<{width}}  {sum(tried.values()):>5}  {sum(held.values()):>4}   ({time.perf_counter() - start:.0f} s)")
    print_totals(failures)
    for case, outcome in failures:
        reason = f" [known gap: {case.known_gap}]" if case.known_gap else ""
        print(f"not held: {case.name}: {outcome.problem}{reason}")
    unexpected = [c for c, _ in failures if not c.known_gap]
    return 1 if unexpected else 0


if __name__ == "__main__":
    os.environ.setdefault("SS3DCTL_QUIET", "1")
    sys.exit(main())
