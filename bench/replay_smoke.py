"""Replay a finished smoke run's steps with this checkout's code on the same inputs, and compare.

Usage: ``python bench/replay_smoke.py BASE_RUN [--scratch DIR]``

``BASE_RUN`` is a run folder ``make smoke`` made (for instance with the code before a change). Its
training is not byte-reproducible from one run to the next, so two smoke runs differ from the first
predictions on; this script checks a change step by step instead. Every step output folder records
the command that made it (``manifest.json``'s ``command``, with paths relative to the checkout the
run was made in, e.g. ``runs/smoke/round-02/mined``). The run is copied into ``SCRATCH`` under that
prefix; then, for each recorded command in the order the steps finished, its output folders are
moved aside, the command is rerun there (``python -m ss3dctl``, this checkout), the new output is
compared with the recorded one, and the recorded output is put back, so every later step reads
exactly the recorded inputs (the recorded checkpoints included).

Compared: every Parquet file byte for byte, and where the bytes differ its rows (floats to 1e-5,
for predict, whose network sums may run in another order on another CPU); every other file (split
and threshold JSON, pictures, ``_ref.json``, ``_step.json``) byte for byte; ``summary.json`` without
its timings and shard counters; the manifest's file list. Not compared: the manifest's times,
command and provenance, and the shard sidecars (timings). Training (pretrain, train) is not
replayed (its checkpoints are the later steps' inputs); init-density's ``d0.json`` and each round's
``eval.json`` (single files without a manifest) are rerun from what they record and compared as JSON.

Prints one line per step and a total; exits 1 when any output differs.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
VOLATILE_FILES = {"manifest.json", "summary.json"}
VOLATILE_KEYS = {"seconds", "shards_written", "shards_reused", "skipped", "shards_skipped", "scenes_per_s", "provenance"}


def recorded_steps(base: Path) -> tuple[str, list[tuple[list[str], list[str]]]]:
    """The run's prefix in its commands and ``(command args, output folders relative to the run)`` per
    recorded command, in the order the steps finished (one command may write two folders)."""
    by_command: dict[tuple, dict] = {}
    prefix = None
    for manifest_path in sorted(base.rglob("manifest.json")):
        manifest = json.loads(manifest_path.read_text())
        if "command" not in manifest or manifest.get("step") is None:
            continue
        rel = str(manifest_path.parent.relative_to(base))
        args = list(manifest["command"][1:])  # [0]: the script that ran it
        outs = [args[i + 1] for i, a in enumerate(args) if a in ("--out", "--no-nms-out")]
        for out in outs:
            if out.endswith("/" + rel):
                found = out[: -len(rel) - 1]
                if prefix not in (None, found):
                    raise SystemExit(f"{manifest_path}: commands use two run prefixes ({prefix}, {found})")
                prefix = found
        entry = by_command.setdefault(tuple(args), {"args": args, "folders": [], "finished": manifest.get("finished_at", "")})
        entry["folders"].append(rel)
        entry["finished"] = max(entry["finished"], manifest.get("finished_at", ""))
    if prefix is None:
        raise SystemExit(f"{base}: no step output records its command")
    steps = sorted(by_command.values(), key=lambda e: (e["finished"], e["folders"]))
    return prefix, [(e["args"], sorted(e["folders"])) for e in steps]


def ss3dctl(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(REPO), SS3DCTL_QUIET="1")
    return subprocess.run([sys.executable, "-m", "ss3dctl", *args], cwd=cwd, env=env, capture_output=True, text=True)


def files_of(folder: Path) -> dict[str, Path]:
    return {str(p.relative_to(folder)): p for p in sorted(folder.rglob("*"))
            if p.is_file() and p.name not in VOLATILE_FILES and p.relative_to(folder).parts[0] not in ("_shards", "_candidates")}


def stable(summary: dict) -> dict:
    return {k: v for k, v in summary.items() if k not in VOLATILE_KEYS and not k.endswith("_seconds")}


def same_rows(a: Path, b: Path) -> str:
    """'' when the two Parquet files hold the same rows (floats to 1e-5), else how they differ."""
    import numpy as np
    import pyarrow.parquet as pq

    ta, tb = pq.read_table(a), pq.read_table(b)
    if ta.schema.remove_metadata() != tb.schema.remove_metadata() or ta.num_rows != tb.num_rows:
        return f"schema or row count differs ({ta.num_rows} vs {tb.num_rows} rows)"
    for name in ta.column_names:
        va, vb = ta.column(name).to_pylist(), tb.column(name).to_pylist()
        if va == vb:
            continue
        try:
            fa, fb = np.asarray(va, dtype=np.float64), np.asarray(vb, dtype=np.float64)
        except (TypeError, ValueError):
            return f"column {name} differs"
        if fa.shape != fb.shape or not np.allclose(fa, fb, rtol=1e-5, atol=1e-5, equal_nan=True):
            return f"column {name} differs beyond rounding"
    return ""


def compare(new: Path, old: Path) -> tuple[int, int, list[str]]:
    """(Parquet files identical byte for byte, Parquet files equal by rows only, problems)."""
    got, want = files_of(new), files_of(old)
    problems = [f"{rel}: missing" for rel in sorted(set(want) - set(got))] + [f"{rel}: extra" for rel in sorted(set(got) - set(want))]
    identical = by_rows = 0
    for rel in sorted(set(got) & set(want)):
        if got[rel].read_bytes() == want[rel].read_bytes():
            identical += rel.endswith(".parquet")
            continue
        why = same_rows(got[rel], want[rel]) if rel.endswith(".parquet") else "bytes differ"
        if why:
            problems.append(f"{rel}: {why}")
        else:
            by_rows += 1
    for name in ("summary.json", "manifest.json"):
        a, b = json.loads((new / name).read_text()), json.loads((old / name).read_text())
        if name == "summary.json" and stable(a) != stable(b):
            keys = sorted(k for k in set(stable(a)) | set(stable(b)) if stable(a).get(k) != stable(b).get(k))
            problems.append(f"summary.json: {', '.join(keys)} differ")
        if name == "manifest.json" and by_rows == 0 and a["files"] != b["files"]:
            problems.append("manifest.json: another file list")
    return identical, by_rows, problems


def replay_json(name: str, args: list[str], recorded: Path, scratch: Path) -> tuple[bool, str]:
    out = scratch / f"replayed-{name.replace('/', '-')}"
    result = ss3dctl([*args, "--out" if args[0] == "init-density" else "--json", str(out), "--quiet"], scratch)
    if result.returncode != 0:
        return False, f"exit {result.returncode}: {result.stderr.strip()[-200:]}"
    same = json.loads(out.read_text()) == json.loads(recorded.read_text())
    return same, "identical JSON" if same else "JSON differs"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("base", type=Path, help="A finished smoke run folder.")
    parser.add_argument("--scratch", type=Path, default=None, help="Work folder (default: a temporary one, removed).")
    args = parser.parse_args()
    base = args.base.resolve()
    prefix, steps = recorded_steps(base)
    scratch = Path(args.scratch or tempfile.mkdtemp(prefix="replay-smoke-")).resolve()
    run = scratch / prefix
    if run.exists():
        shutil.rmtree(run)
    shutil.copytree(base, run, symlinks=True)
    failed = identical_total = rows_total = 0
    try:
        for cmd, folders in steps:
            step = cmd[cmd.index("--quiet") + 1] if "--quiet" in cmd else cmd[0]
            for rel in folders:
                (run / rel).rename(run / f"{rel}.recorded")
            result = ss3dctl(cmd, scratch)
            if result.returncode != 0:
                problems, identical, by_rows = [f"exit {result.returncode}: {result.stderr.strip()[-300:]}"], 0, 0
            else:
                identical = by_rows = 0
                problems = []
                for rel in folders:
                    i, r, p = compare(run / rel, run / f"{rel}.recorded")
                    identical, by_rows, problems = identical + i, by_rows + r, problems + [f"{rel}/{x}" for x in p]
            for rel in folders:
                shutil.rmtree(run / rel, ignore_errors=True)
                (run / f"{rel}.recorded").rename(run / rel)
            identical_total, rows_total = identical_total + identical, rows_total + by_rows
            failed += bool(problems)
            status = "same" if not problems else "DIFFERS"
            print(f"{status:7s} {step:17s} {', '.join(folders)}: {identical} Parquet files byte-identical, {by_rows} equal by rows"
                  + ("".join(f"\n          {p}" for p in problems[:8])))
        for name, args_, recorded in derived_steps(run, prefix):
            ok, message = replay_json(name, args_, recorded, scratch)
            failed += not ok
            print(f"{'same' if ok else 'DIFFERS':7s} {args_[0]:17s} {name}: {message}")
    finally:
        if args.scratch is None:
            shutil.rmtree(scratch, ignore_errors=True)
    print(f"{len(steps)} recorded steps replayed: {identical_total} Parquet files byte-identical, {rows_total} equal by rows only; "
          f"{failed} step(s) differ")
    return 1 if failed else 0


def derived_steps(run: Path, prefix: str):
    """init-density's d0.json and each round's eval.json: their commands as the loop runs them."""
    d0 = run / "round-00" / "d0.json"
    if d0.is_file():
        rec = json.loads(d0.read_text())
        d_min = [a for c, v in rec["d_min"].items() for a in (f"--d-min-{c.lower()}", str(v))]
        yield "round-00/d0.json", ["init-density", rec["predictions"], "--dataset", f"{prefix}/sparse", "--round", "1",
                                   "--min-score", str(rec["min_score"]), *d_min], d0
    for eval_json in sorted(run.glob("round-*/eval.json")):
        manifest = eval_json.parent / "val-pred" / "manifest.json"
        if manifest.is_file():
            val = json.loads(manifest.read_text())["command"]
            dataset = val[val.index("predict") + 1]
            rel = eval_json.parent.relative_to(run)
            yield f"{rel}/eval.json", ["eval", "--gt", dataset, "--pred", f"{prefix}/{rel}/val-pred"], eval_json


if __name__ == "__main__":
    sys.exit(main())
