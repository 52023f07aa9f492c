"""Benchmark ``ss3dctl synth``: scenes per second with 1 and 2 workers, end to end (Parquet included).

Run: ``python bench/bench_synth.py`` (or ``python -m bench.bench_synth``). Target: >= 20 scenes/s on
2 cores at the default sensor (64 beams, full 360 deg at 0.2 deg, ~105k points a scene).

One warm-up scene first (numba compile / cache load excluded from the in-process rows; the worker
processes of ``workers=2`` do pay their start-up, import and cache load, which is part of the
end-to-end cost). ``scenes_per_shard`` defaults to 25 here so 100 scenes make 4 equal shards for 2
workers (the CLI default of 32 would leave one worker idle on the last shard). The machine load
average is printed with the table, since timings on a shared machine vary.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make the repository root importable
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from ss3dctl.datasets.synth import SynthConfig, generate_scenes, synthesize  # noqa: E402
from ss3dctl.engine.progress import set_quiet  # noqa: E402


def _row(name, workers, scenes, seconds, points, boxes):
    return f"| {name:<23} | {workers:>7} | {scenes:>6} | {seconds:>7.2f} | {scenes / seconds:>8.1f} | {points:>12,.0f} | {boxes:>11.1f} |"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=100)
    ap.add_argument("--per-shard", type=int, default=25)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    set_quiet(True)

    config = SynthConfig(scenes=args.scenes, seed=args.seed, scenes_per_shard=args.per_shard)
    generate_scenes(SynthConfig(scenes=1, seed=args.seed + 1), [0])  # warm-up: compile / load caches

    lines = [
        "| run                     | workers | scenes | seconds | scenes/s | points/scene | boxes/scene |",
        "|-------------------------|---------|--------|---------|----------|--------------|-------------|",
    ]
    t0 = time.perf_counter()
    scenes, boxes = generate_scenes(config, range(args.scenes))
    dt = time.perf_counter() - t0
    mean_pts = sum(len(s.points) for s in scenes) / len(scenes)
    lines.append(_row("generate (in memory)", 1, args.scenes, dt, mean_pts, len(boxes) / len(scenes)))
    del scenes

    summary = None
    tmp = Path(tempfile.mkdtemp(prefix="bench_synth_"))
    try:
        for workers in args.workers:
            out = tmp / f"w{workers}"
            t0 = time.perf_counter()
            summary = synthesize(out, config, workers=workers)
            dt = time.perf_counter() - t0
            lines.append(
                _row(
                    "synthesize (to Parquet)",
                    workers,
                    summary["scenes"],
                    dt,
                    summary["points_per_scene"]["mean"],
                    summary["boxes_per_scene"],
                )
            )
            size = sum(p.stat().st_size for p in out.rglob("*.parquet"))
        print("\n".join(lines))
        load = os.getloadavg()
        print(f"\n(cpu count {os.cpu_count()}, load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}; "
              f"dataset on disk {size / 2**20:.0f} MiB for {args.scenes} scenes)")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    if summary is not None:
        print("\ndifficulty on", summary["scenes"], "scenes:", summary["boxes"], "boxes")
        frac = summary["difficulty_fraction"]
        per_class = summary["difficulty_per_class"]
        print("| class      |  easy | moderate |  hard | ignored (-1) |")
        print("|------------|-------|----------|-------|--------------|")
        for label, counts in per_class.items():
            print(f"| {label:<10} | {counts['easy']:>5} | {counts['moderate']:>8} | {counts['hard']:>5} | {counts['ignored']:>12} |")
        total = summary["boxes_per_difficulty"]
        print(f"| all        | {total['easy']:>5} | {total['moderate']:>8} | {total['hard']:>5} | {total['ignored']:>12} |")
        print(f"| fraction   | {frac['easy']:>5.2f} | {frac['moderate']:>8.2f} | {frac['hard']:>5.2f} | {frac['ignored']:>12.2f} |")
        print(f"zero-point boxes: {summary['boxes_zero_points']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
