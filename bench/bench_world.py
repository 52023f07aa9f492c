"""How hard a synthetic world is: full labels against one box per scene, same detector and settings.

    python bench/bench_world.py [--world street] [--train-scenes 500 --val-scenes 200 --size small]
    python bench/bench_world.py --world kind street      # both worlds, one table each
    python bench/bench_world.py --world street yard yard-crowded --profile-only   # what each world holds, no training
    make bench-world ARGS="--world kind street"

For each world: synthesise the training and validation scenes (``synth --world W``), pretrain the
detector on full labels (every box: the full-label reference of bench/bench_loop.py) and on the
one-box-per-scene split (sparsify --per-scene 1), both with the same settings (so the same number of
optimizer steps), evaluate both on validation, and print moderate 3D AP R40 per class and the gap.
The target for a world hard enough to show mining: sparse at least 10 points below full on
every class. Before the table, each world's profile (bench/world_profile.py, on its training
scenes): objects per scene per class, points per object, unlabeled clutter per scene, the sensor's
rings; ``--profile-only`` synthesises and prints only that. Everything runs through
pipelines/loop.mk into OUT/<world>/, so a rerun skips what is done; writes OUT/<world>/bench_world.json.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from bench.bench_loop import CLASSES, ap_row, check_world, make  # noqa: E402
from bench.world_profile import format_profile, profile  # noqa: E402
from ss3dctl.datasets.world import WORLDS  # noqa: E402

TARGET_GAP = 10.0  # moderate 3D AP points, sparse below full, on every class


def moderate_3d(eval_json: Path) -> dict[str, float | None]:
    ap = ap_row(eval_json)
    return {c: ap.get(c, {}).get("3d", {}).get("R40", {}).get("moderate") for c in CLASSES}


def world_table(world: str, full: dict, sparse: dict) -> str:
    lines = [f"world {world}: moderate 3D AP R40", f"{'class':12s}| {'full':>7s} | {'sparse':>7s} | {'gap':>7s} | gap >= {TARGET_GAP:g}"]
    for c in CLASSES:
        f, s = full[c], sparse[c]
        gap = None if f is None or s is None else f - s
        cell = lambda v: "    -  " if v is None else f"{v:7.2f}"  # noqa: E731
        lines.append(f"{c:12s}| {cell(f)} | {cell(s)} | {cell(gap)} | {'-' if gap is None else ('yes' if gap >= TARGET_GAP else 'NO')}")
    return "\n".join(lines)


def run_world(world: str, args) -> dict:
    out = args.out / world
    data = dict(WORLD=world, DATA=f"synth:{args.train_scenes}", VAL=f"synth:{args.val_scenes}", SYNTH_DIR=out / "data", SIZE=args.size,
                PRETRAIN_EPOCHS=args.pretrain_epochs, BATCH=args.batch)
    train, val = out / "data" / "train", out / "data" / "val"  # where make synthesises DATA and VAL
    check_world(train, world, args.train_scenes)
    check_world(val, world, args.val_scenes)
    seconds = {}
    if args.profile_only:
        make(str(train / "manifest.json"), **data)
        result = {"world": world, "settings": {k: str(v) for k, v in data.items()}, "profile": profile(train)}
        (out / "bench_world.json").write_text(json.dumps(result, indent=2))
        return result
    # The full-label reference of bench_loop (every annotatable box kept), then one box per scene.
    seconds["full"] = make("pretrain-round", RUN=out / "full", PER_SCENE=100000, **data)
    seconds["sparse"] = make("pretrain-round", RUN=out / "sparse", PER_SCENE=1, **data)
    full = moderate_3d(out / "full" / "round-00" / "eval.json")
    sparse = moderate_3d(out / "sparse" / "round-00" / "eval.json")
    gaps = {c: None if full[c] is None or sparse[c] is None else round(full[c] - sparse[c], 2) for c in CLASSES}
    result = {"world": world, "settings": {k: str(v) for k, v in data.items()}, "profile": profile(train),
              "full": full, "sparse": sparse, "gap": gaps,
              "target_met": all(g is not None and g >= TARGET_GAP for g in gaps.values()), "seconds": seconds}
    (out / "bench_world.json").write_text(json.dumps(result, indent=2))
    return result


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--world", nargs="+", choices=tuple(WORLDS), default=["street"])
    parser.add_argument("--train-scenes", type=int, default=500)
    parser.add_argument("--val-scenes", type=int, default=200)
    parser.add_argument("--size", default="small")
    parser.add_argument("--pretrain-epochs", type=int, default=20)
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--out", type=Path, default=REPO / "runs" / "bench-world")
    parser.add_argument("--profile-only", action="store_true", help="synthesise the training scenes and print what they hold; no training")
    args = parser.parse_args()
    start = time.time()
    results = [run_world(w, args) for w in args.world]
    for r in results:
        print(format_profile(r["world"], r["profile"]) + "\n")
        if args.profile_only:
            continue
        print(world_table(r["world"], r["full"], r["sparse"]))
        print(f"target (sparse >= {TARGET_GAP:g} below full on every class): {'met' if r['target_met'] else 'NOT met'}\n")
    print(f"whole bench (this call, steps already done are skipped): {time.time() - start:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
