"""Benchmark the KITTI-protocol evaluation: 200 random scenes (15 GT, 20 detections each).

Run: ``python bench/bench_eval.py`` (``make bench-eval``). One warm-up call first (numba compile or
cache load), then the best of several repeats. Target: under 2 s (moved here from the tests, where
a timed assertion would flake on a loaded machine).
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np

if __package__ in (None, ""):  # run as a script: make the repository root importable
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from ss3dctl.eval.ap import FrameBoxes, evaluate  # noqa: E402

TARGET_S = 2.0
REPEATS = 3


def random_frames(scenes: int = 200, seed: int = 11):
    rng = np.random.default_rng(seed)
    gt, pr = [], []
    for s in range(scenes):
        ng, nd = 15, 20
        gb = np.c_[rng.uniform(0, 70, ng), rng.uniform(-30, 30, ng), np.full(ng, -1.0),
                   np.tile([3.9, 1.6, 1.5], (ng, 1)), rng.uniform(-np.pi, np.pi, ng)]
        gl = rng.choice(["Car", "Pedestrian", "Cyclist", "Van"], ng)
        db = gb[rng.integers(0, ng, nd)] + rng.normal(0, 0.2, (nd, 7)) * [1, 1, 0.5, 0.1, 0.1, 0.1, 0.1]
        dl = rng.choice(["Car", "Pedestrian", "Cyclist"], nd)
        gt.append(FrameBoxes(f"s{s}", gl, gb, difficulty=rng.integers(-1, 3, ng)))
        pr.append(FrameBoxes(f"s{s}", dl, db, scores=rng.random(nd)))
    return gt, pr


def main() -> None:
    gt, pr = random_frames()
    evaluate(gt[:3], pr[:3])  # numba compile / cache load
    best = float("inf")
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        evaluate(gt, pr)
        best = min(best, time.perf_counter() - t0)
    verdict = "meets" if best < TARGET_S else "MISSES"
    print(f"{'benchmark':<28}{'seconds':>10}{'target':>10}")
    print(f"{'evaluate, 200 scenes':<28}{best:>10.3f}{TARGET_S:>10.1f}  {verdict} the target")


if __name__ == "__main__":
    main()
