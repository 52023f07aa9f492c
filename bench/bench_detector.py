"""Benchmark of the pillar detector on synthetic data: full labels vs the sparse (1 box/scene) split.

    python bench/bench_detector.py [--train-scenes 500 --val-scenes 200 --epochs 20 --size small]

1. ``synthesize`` train and val sets (different seeds) into ``--cache`` (reused on reruns);
2. the sparse split of train: ``sparsify(train, ..., SparsifyConfig(per_scene=1, seed=0))``; the
   "full" training set is ``sparsify`` with every annotatable box kept (so it has a bank of all
   instances for GT-sampling, like OpenPCDet's database);
3. ``pretrain`` the same detector on each, ``predict`` val with it, ``evaluate`` (KITTI AP);
4. print 3D / BEV AP R40 per class and difficulty, train time, scenes/s and peak RSS.

Runs are cached under ``--runs`` (a rerun with the same settings skips finished work).
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from ss3dctl.datasets.synth import SynthConfig, synthesize  # noqa: E402
from ss3dctl.detector.fit import TrainConfig, pretrain  # noqa: E402
from ss3dctl.steps.predict import PredictConfig, predict  # noqa: E402
from ss3dctl.eval.ap import evaluate, format_table  # noqa: E402
from ss3dctl.eval.entry import frames_from_tables  # noqa: E402
from ss3dctl.engine.shards import read_table  # noqa: E402


def peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2


def make_sparse(train: Path, out: Path, per_scene: int) -> dict:
    from ss3dctl.steps.sparsify import SparsifyConfig, sparsify

    return sparsify(train, out, SparsifyConfig(per_scene=per_scene, seed=0))


def run_one(name: str, dataset: Path, val: Path, runs: Path, cfg: TrainConfig, pcfg: PredictConfig) -> dict:
    run_dir = runs / f"{name}"
    t0 = time.time()
    summary = pretrain(dataset, run_dir, cfg)
    wall = time.time() - t0
    pred_dir = runs / f"{name}-pred-val"
    t1 = time.time()
    psum = predict(val, run_dir / "teacher.pt", pred_dir, pcfg)
    pred_wall = time.time() - t1
    gt = read_table(val, "boxes")
    pred = read_table(pred_dir, "predictions")
    import pyarrow.compute as pc

    pred = pred.filter(pc.equal(pred.column("frame"), "original"))
    scene_ids = read_table(val, "scenes", columns=["scene_id"]).column("scene_id").to_pylist()
    gt_frames, pred_frames = frames_from_tables(gt, pred, scene_ids)
    results = evaluate(gt_frames, pred_frames)
    return {
        "name": name,
        "train": summary,
        "train_wall_s": wall,
        "predict": psum,
        "predict_wall_s": pred_wall,
        "ap": results,
        "peak_rss_gb": peak_rss_gb(),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--train-scenes", type=int, default=500)
    ap.add_argument("--val-scenes", type=int, default=200)
    ap.add_argument("--epochs", type=int, default=20)
    ap.add_argument("--size", default="small", choices=["micro", "tiny", "small"])
    ap.add_argument("--batch-size", type=int, default=4)
    ap.add_argument("--lr", type=float, default=3e-3)
    ap.add_argument("--precision", default="auto", choices=["auto", "bf16", "fp32"])
    ap.add_argument("--fov", type=float, default=180.0, help="synthetic sensor azimuth FOV (front half is the labelled view)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--which", default="full,sparse", help="comma list of full,sparse")
    ap.add_argument("--cache", type=Path, default=ROOT / "runs" / "bench-data")
    ap.add_argument("--runs", type=Path, default=None)
    ap.add_argument("--workers", type=int, default=2, help="synth workers")
    ap.add_argument("--json", type=Path, default=None, help="also write the results here")
    args = ap.parse_args(argv)

    t_start = time.time()
    tag = f"fov{int(args.fov)}"
    train_dir = args.cache / f"train-{args.train_scenes}-s101-{tag}"
    val_dir = args.cache / f"val-{args.val_scenes}-s202-{tag}"
    t0 = time.time()
    synthesize(train_dir, SynthConfig(scenes=args.train_scenes, seed=101, azimuth_fov_deg=args.fov), args.workers)
    synthesize(val_dir, SynthConfig(scenes=args.val_scenes, seed=202, azimuth_fov_deg=args.fov), args.workers)
    synth_s = time.time() - t0
    full_dir = args.cache / f"{train_dir.name}-all"
    sparse_dir = args.cache / f"{train_dir.name}-sparse1"
    make_sparse(train_dir, full_dir, per_scene=10**6)
    make_sparse(train_dir, sparse_dir, per_scene=1)

    runs = args.runs or (ROOT / "runs" / f"bench-det-{args.size}-e{args.epochs}-n{args.train_scenes}-{tag}-s{args.seed}")
    cfg = TrainConfig(epochs=args.epochs, batch_size=args.batch_size, lr=args.lr, size=args.size, precision=args.precision, seed=args.seed)
    pcfg = PredictConfig(score_thresh=0.1, batch_size=4)
    results = []
    for name in [w.strip() for w in args.which.split(",") if w.strip()]:
        dataset = {"full": full_dir, "sparse": sparse_dir}[name]
        results.append(run_one(name, dataset, val_dir, runs, cfg, pcfg))

    print()
    print(f"command: python bench/bench_detector.py {' '.join(argv if argv is not None else sys.argv[1:])}")
    print(f"data: train {args.train_scenes} scenes ({train_dir}), val {args.val_scenes} scenes ({val_dir}); synth {synth_s:.0f} s")
    for r in results:
        t = r["train"]
        print()
        print(f"== {r['name']} labels: {args.size} ({t['parameters']} params, {t['precision']}), {args.epochs} epochs, "
              f"{t['scenes']} train scenes" + (" [cached run]" if t.get("skipped") else ""))
        print(format_table(r["ap"]))
        print(f"train time {t['train_seconds']:.0f} s ({t['scenes_per_s']:.1f} scenes/s), train call wall {r['train_wall_s']:.0f} s; "
              f"predict {r['predict']['scenes']} val scenes {r['predict_wall_s']:.1f} s ({r['predict']['scenes'] / max(r['predict_wall_s'], 1e-9):.1f} scenes/s); "
              f"first/final loss {t['first_loss']:.3f}/{t['final_loss']:.3f}")
    print()
    print(f"peak RSS {peak_rss_gb():.2f} GB (ru_maxrss of this process); total wall {time.time() - t_start:.0f} s")
    if args.json:
        args.json.write_text(json.dumps({"args": {k: str(v) for k, v in vars(args).items()}, "results": results}, indent=2, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
