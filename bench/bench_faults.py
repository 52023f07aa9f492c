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

Then (unless ``--no-writers``) the cases of ``tests/test_output_safety.py``: ``--pairs`` pairs of
real processes writing one --out (``synth``, and ``export kitti`` of the workspace's data, in
turn), the second started 0-0.9 s after the first; a pair holds when each run exits 0 or 2 with
the one "another ss3dctl run is writing it" line, one finished, and the output verifies and reads
(kind ``concurrent writers``: 0 broken outputs expected). And the ``--force`` cases (the working
directory's parent, the working directory, a symbolic link, a user's folder, a file: refused with
one line and nothing changed; another step's output: replaced).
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


def writer_cases(root: Path, data: Path, pairs: int, tried: Counter, held: Counter, failures: list, verbose: bool) -> None:
    """The concurrent-writer pairs and the --force cases (module docstring); prints their expected outcomes and counts."""
    import random

    from test_output_safety import force_cases, kitti_export_sound, output_reads, run_force_case, shard_hook, writer_pair

    hook = shard_hook(root)
    rng = random.Random(0)
    kinds: Counter = Counter()
    print(f"concurrent writers: {pairs} pairs of processes on one --out; expected: each exits 0, or 2 with one line; the output verifies")
    for i in range(pairs):
        if i % 2 == 0:
            args, check = ("synth", "--scenes", "4", "--per-shard", "1", "--azimuth-fov", "60", "--frames-per-sequence", "2"), output_reads
        else:
            args, check = ("export", "kitti", str(data)), kitti_export_sound
        outcome = writer_pair(args, root / f"pair-{i:03d}", rng.uniform(0.0, 0.9), hook, check=check)
        tried["concurrent writers"] += 1
        held["concurrent writers"] += outcome.held
        kinds[outcome.kind] += 1
        if not outcome.held:
            failures.append((_KillFailure(f"concurrent writers {args[0]} pair {i}"), outcome))
        if verbose:
            print(f"{'held' if outcome.held else 'FAIL'}  concurrent writers {args[0]} pair {i}: {outcome.kind} {outcome.problem}")
    broken = tried["concurrent writers"] - held["concurrent writers"]
    print(f"  {broken} of {pairs} pairs left a broken output or an unexpected exit; "
          + ", ".join(f"{n} {kind}" for kind, n in sorted(kinds.items())))
    for k, case in enumerate(force_cases()):
        box = root / f"force-{k}"
        box.mkdir(parents=True)
        ok, message = run_force_case(case, box)
        tried["--force"] += 1
        held["--force"] += ok
        expected = "refused, one line, nothing changed" if case.refused else "replaced"
        print(f"  --force {case.name}: expected {expected}: {'held' if ok else 'NOT HELD'} ({message.replace(str(box), 'BOX')})")
        if not ok:
            failures.append((_KillFailure(f"--force {case.name}"), _Problem(message)))


class _Problem:
    def __init__(self, problem: str):
        self.problem = problem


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
    parser.add_argument("--no-writers", action="store_true", help="Skip the concurrent-writer and --force cases.")
    parser.add_argument("--pairs", type=int, default=50, help="Pairs of concurrent writers.")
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
        if not args.no_writers:
            writer_cases(Path(tmp) / "writers", workspace / "data", args.pairs, tried, held, failures, args.verbose)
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
