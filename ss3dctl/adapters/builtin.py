"""ss3dctl's built-in pillar detector as an external detector: it talks to the loop only through KITTI files.

    TRAIN_CMD   = python -m ss3dctl.adapters.builtin train [options]      (called as ... ROOT INIT OUT)
    PREDICT_CMD = python -m ss3dctl.adapters.builtin predict [options]    (called as ... CHECKPOINT ROOT OUT)

train: ingests ``ROOT/training`` (the ids of ``ImageSets/train.txt``) into a dataset in
``SS3DCTL_WORK``; without INIT it pretrains from scratch and GT-samples from a database of the
root's own labels (as OpenPCDet's ``gt_sampling`` does, and as the built-in ``pretrain`` does from
the sparse split's bank), else it continues student and teacher from INIT (no GT-sampling: a round
trains on compose's variants as they are). OUT becomes a run folder of :mod:`ss3dctl.detector.fit`
(``student.pt``, ``teacher.pt``, logs). The seed of a round is its number (``SS3DCTL_ROUND``), as
the built-in loop's ``train --seed`` is.

predict: ingests ``ROOT/testing`` (the ids of ``ImageSets/test.txt``), runs the checkpoint's
teacher (or ``--model student``) with NMS or without (``SS3DCTL_NMS``) down to
``SS3DCTL_SCORE_THRESH``, and writes ``OUT/<id>.txt`` result lines in each id's calib
(:func:`ss3dctl.kitti.interop.result_lines`).

The options mirror the loop's settings (``pipelines/external.mk`` passes SIZE, PRETRAIN_EPOCHS,
TRAIN_EPOCHS, BATCH, PRETRAIN_LR, TRAIN_LR and EMA when TRAIN_CMD is not set), so the same
settings give the same training as the built-in path, up to the two-decimal rounding of label files.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path


def _work() -> Path:
    work = os.environ.get("SS3DCTL_WORK")
    return Path(work) if work else Path(tempfile.mkdtemp(prefix="ss3dctl-builtin-"))


def train(root: Path, init: str, out: Path, args: argparse.Namespace) -> None:
    import dataclasses

    from ss3dctl.kitti.ingest import ingest_kitti
    from ss3dctl.steps.pretrain import TrainConfig, pretrain
    from ss3dctl.steps.sparsify import SparsifyConfig, sparsify
    from ss3dctl.steps.train import ROUND_TRAINING, train as train_round

    work = _work()
    data = work / "data"
    ingest_kitti(root / "training", data, split=root / "ImageSets" / "train.txt")
    if not init:
        # The GT-sampling database: every labelled box with points, as sparsify keeps them (and as
        # OpenPCDet's create_groundtruth_database collects them from the training labels).
        db = work / "gt-database"
        sparsify(data, db, SparsifyConfig(per_scene=1 << 30))
        given = {"epochs": args.pretrain_epochs, "size": args.size, "batch_size": args.batch_size, "lr": args.pretrain_lr}
        pretrain(db, out, TrainConfig(device=args.device, **{k: v for k, v in given.items() if v is not None}))
    else:
        seed = args.seed if args.seed is not None else int(os.environ.get("SS3DCTL_ROUND", "0"))
        given = {"epochs": args.epochs, "batch_size": args.batch_size, "lr": args.lr, "ema_alpha": args.ema}
        config = dataclasses.replace(ROUND_TRAINING, seed=seed, device=args.device, **{k: v for k, v in given.items() if v is not None})
        train_round([data], out, Path(init), config, source="composed")


def predict(checkpoint: Path, root: Path, out: Path, args: argparse.Namespace) -> None:
    import numpy as np

    from ss3dctl.engine.shards import atomic_write_bytes
    from ss3dctl.kitti.format import read_calib
    from ss3dctl.kitti.ingest import ingest_kitti
    from ss3dctl.kitti.interop import result_lines
    from ss3dctl.steps.predict import PredictConfig, predict as run_predict
    from ss3dctl.tables.predictions import load_predictions

    work = _work()
    split = root / "ImageSets" / "test.txt"
    ids = [line.strip() for line in split.read_text().splitlines() if line.strip()]
    data, pred = work / "data", work / "pred"
    ingest_kitti(root / "testing", data, split=split)
    nms = os.environ.get("SS3DCTL_NMS", "1") != "0"
    config = PredictConfig(score_thresh=float(os.environ.get("SS3DCTL_SCORE_THRESH", "0.1")), nms=nms)
    run_predict(data, checkpoint / f"{args.model}.pt", pred, config, device=args.device)
    found = load_predictions(pred)
    for kitti_id in ids:
        p = found.get(kitti_id)
        lines = [] if p is None else result_lines(p.labels, p.boxes, read_calib(root / "testing" / "calib" / f"{kitti_id}.txt"),
                                                  np.asarray(p.scores))
        atomic_write_bytes(out / f"{kitti_id}.txt", "".join(f"{line}\n" for line in lines).encode())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m ss3dctl.adapters.builtin", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    t = sub.add_parser("train", help="TRAIN_CMD: ROOT INIT OUT")
    t.add_argument("root", type=Path)
    t.add_argument("init")
    t.add_argument("out", type=Path)
    # Unset options take pretrain's defaults (TrainConfig) and a round's (steps.train.ROUND_TRAINING).
    t.add_argument("--size", default=None, choices=["micro", "tiny", "small"])
    t.add_argument("--pretrain-epochs", type=int, default=None)
    t.add_argument("--pretrain-lr", type=float, default=None)
    t.add_argument("--epochs", type=int, default=None, help="Epochs of a round (with INIT).")
    t.add_argument("--lr", type=float, default=None, help="Learning rate of a round (with INIT).")
    t.add_argument("--batch-size", type=int, default=None)
    t.add_argument("--ema", type=float, default=None, help="Teacher EMA coefficient of a round.")
    t.add_argument("--seed", type=int, default=None, help="Seed of a round (default: SS3DCTL_ROUND).")
    p = sub.add_parser("predict", help="PREDICT_CMD: CHECKPOINT ROOT OUT")
    p.add_argument("checkpoint", type=Path)
    p.add_argument("root", type=Path)
    p.add_argument("out", type=Path)
    p.add_argument("--model", default="teacher", choices=["teacher", "student"])
    for q in (t, p):
        q.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    args = parser.parse_args(argv)
    from ss3dctl.errors import SS3DError

    try:
        if args.command == "train":
            train(args.root, args.init, args.out, args)
        else:
            predict(args.checkpoint, args.root, args.out, args)
    except SS3DError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
