"""OpenPCDet behind the external-detector contract (UNVERIFIED: written without a GPU or an OpenPCDet install).

Run it with OpenPCDet's Python (standard library only; ss3dctl need not be installed there)::

    TRAIN_CMD='/opt/pcdet-env/bin/python ss3dctl/adapters/openpcdet.py train --pcdet /opt/OpenPCDet \
               --cfg cfgs/kitti_models/pointpillar.yaml --epochs 80 --round-epochs 10'
    PREDICT_CMD='/opt/pcdet-env/bin/python ss3dctl/adapters/openpcdet.py predict --pcdet /opt/OpenPCDet \
               --cfg cfgs/kitti_models/pointpillar.yaml'

It follows OpenPCDet's documented KITTI workflow, read from its sources (``tools/train.py``,
``tools/test.py``, ``pcdet/datasets/kitti/kitti_dataset.py``, ``pcdet/config.py``):

- the root ss3dctl hands over is not touched: a data folder in ``SS3DCTL_WORK`` links its
  ``training/`` and ``testing/`` and has its own ``ImageSets`` (train.txt: the root's train ids;
  val.txt: a few of them, for the evaluation ``train.py`` runs when it ends; test.txt: the root's
  test ids), and ``create_kitti_infos`` (called as a function, so ``data/kitti`` of the OpenPCDet
  checkout is not used) writes the infos and the GT database there;
- train: ``tools/train.py --cfg_file CFG --extra_tag TAG [--pretrained_model INIT/checkpoint.pth]
  [--epochs E] --set DATA_CONFIG.DATA_PATH <data> DATA_CONFIG.FOV_POINTS_ONLY False``; the last
  ``output/**/TAG/ckpt/checkpoint_epoch_N.pth`` is copied to ``OUT/checkpoint.pth``. TAG is a
  digest of the inputs, so a killed training resumes from OpenPCDet's own last epoch on the rerun
  (``train.py`` resumes from its ckpt folder) and other inputs start afresh. ``--pretrained_model``
  loads the previous round's weights only (a new optimizer and schedule each round);
- predict: ``tools/test.py --cfg_file CFG --ckpt CHECKPOINT/checkpoint.pth --save_to_file
  --set ... DATA_CONFIG.DATA_SPLIT.test test DATA_CONFIG.INFO_PATH.test kitti_infos_test.pkl
  MODEL.POST_PROCESSING.SCORE_THRESH <SS3DCTL_SCORE_THRESH>``; on the test split (infos without
  labels) OpenPCDet skips its evaluation. The no-NMS pass (``SS3DCTL_NMS=0``) sets
  ``MODEL.POST_PROCESSING.NMS_CONFIG.NMS_THRESH 1.0`` (no box overlaps another by more than IoU 1,
  so none is suppressed) and ``NMS_POST_MAXSIZE`` to ``NMS_PRE_MAXSIZE``'s 4096; a model whose
  final NMS lives elsewhere (e.g. a CenterPoint head) needs ``--nonms-set KEY VALUE`` pairs instead.
  ``final_result/data/<id>.txt`` (one file a frame, empty without detections) is copied to OUT.

The model config must not use road planes (ss3dctl's roots have no ``planes/``): in the
``gt_sampling`` entry of its dataset config set ``USE_ROAD_PLANE: False``; the adapter checks this
before training. ``DATA_CONFIG.FOV_POINTS_ONLY False`` keeps every point in POINT_CLOUD_RANGE, as
the labels of ``EXTERNAL_FOV=all`` need; with ``--camera-fov`` OpenPCDet keeps only the points in
the (blank) camera image, and the loop should then run with ``EXTERNAL_FOV=camera``.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import shutil
import subprocess
import sys
from pathlib import Path

CLASSES = ["Car", "Pedestrian", "Cyclist"]
VAL_IDS = 20  # train ids train.py's closing evaluation runs on (it needs a non-empty val split)

_INFOS = """
import sys, yaml
from pathlib import Path
from easydict import EasyDict
from pcdet.datasets.kitti.kitti_dataset import create_kitti_infos
cfg = EasyDict(yaml.safe_load(open(sys.argv[1])))
create_kitti_infos(dataset_cfg=cfg, class_names=%r, data_path=Path(sys.argv[2]), save_path=Path(sys.argv[2]), workers=int(sys.argv[3]))
""" % CLASSES

_ROAD_PLANE = """
import sys
from pcdet.config import cfg, cfg_from_yaml_file
cfg_from_yaml_file(sys.argv[1], cfg)
for aug in cfg.DATA_CONFIG.DATA_AUGMENTOR.get('AUG_CONFIG_LIST', []):
    if aug.get('NAME') == 'gt_sampling' and aug.get('USE_ROAD_PLANE', False):
        sys.exit("error: %s uses road planes (gt_sampling USE_ROAD_PLANE: True); ss3dctl's KITTI roots have no planes/: "
                 "set USE_ROAD_PLANE: False in its dataset config" % sys.argv[1])
"""


def _ids(path: Path) -> list[str]:
    return [line.strip() for line in path.read_text().splitlines() if line.strip()] if path.is_file() else []


def _run(argv: list[str], cwd: Path) -> None:
    print("+ (cd %s && %s)" % (cwd, " ".join(argv)), flush=True)
    rc = subprocess.call(argv, cwd=str(cwd))
    if rc != 0:
        sys.exit("error: `%s` (in %s) failed with exit status %d" % (" ".join(argv), cwd, rc))


def _data_folder(root: Path, work: Path, train: list[str], test: list[str]) -> Path:
    """``work/kitti``: the root's scene folders linked, its own ImageSets (the root stays unchanged)."""
    data = work / "kitti"
    if data.exists():
        shutil.rmtree(data)
    (data / "ImageSets").mkdir(parents=True)
    for name in ("training", "testing"):
        if (root / name).is_dir():
            (data / name).symlink_to((root / name).resolve(), target_is_directory=True)
    for split, ids in (("train", train), ("val", train[:VAL_IDS]), ("test", test)):
        (data / "ImageSets" / f"{split}.txt").write_text("".join(f"{i}\n" for i in ids))
    return data


def _infos(args, data: Path) -> None:
    _run([args.python, "-c", _INFOS, str(Path(args.pcdet) / args.data_cfg), str(data), str(args.workers)], Path(args.pcdet))


def _fov_set(args) -> list[str]:
    return [] if args.camera_fov else ["DATA_CONFIG.FOV_POINTS_ONLY", "False"]


def _outputs(pcdet: Path, tag: str) -> list[Path]:
    return sorted(p for p in (pcdet / "output").glob(f"**/{tag}") if p.is_dir())


def train(args) -> None:
    root, init, out = Path(args.root), args.init, Path(args.out)
    work = Path(os.environ.get("SS3DCTL_WORK") or out.parent / "openpcdet-work")
    pcdet, tools = Path(args.pcdet), Path(args.pcdet) / "tools"
    data = _data_folder(root, work, _ids(root / "ImageSets" / "train.txt"), _ids(root / "ImageSets" / "test.txt"))
    _run([args.python, "-c", _ROAD_PLANE, args.cfg], tools)
    _infos(args, data)
    digest = hashlib.sha1(b"\0".join([str(out.resolve()).encode(), (root / "manifest.json").read_bytes(), init.encode()])).hexdigest()
    tag = f"ss3dctl-{digest[:16]}"
    epochs = args.epochs if not init else args.round_epochs
    argv = [args.python, "train.py", "--cfg_file", args.cfg, "--extra_tag", tag, "--workers", str(args.workers)]
    argv += ["--epochs", str(epochs)] if epochs else []
    argv += ["--batch_size", str(args.batch_size)] if args.batch_size else []
    argv += ["--pretrained_model", str(Path(init) / "checkpoint.pth")] if init else []
    argv += ["--set", "DATA_CONFIG.DATA_PATH", str(data), *_fov_set(args), *args.set]  # --set takes the rest of the line
    _run(argv, tools)
    ckpts = [p for d in _outputs(pcdet, tag) for p in (d / "ckpt").glob("checkpoint_epoch_*.pth")]
    if not ckpts:
        sys.exit(f"error: train.py ended without a checkpoint_epoch_*.pth under {pcdet}/output/**/{tag}/ckpt")
    last = max(ckpts, key=lambda p: int(p.stem.rsplit("_", 1)[1]))
    shutil.copy2(last, out / "checkpoint.pth")
    (out / "openpcdet.txt").write_text(f"cfg {args.cfg}\nsource {last.name}\n")
    for d in _outputs(pcdet, tag):  # OUT holds the checkpoint; OpenPCDet's copies of every epoch go
        shutil.rmtree(d)


def predict(args) -> None:
    checkpoint, root, out = Path(args.checkpoint), Path(args.root), Path(args.out)
    work = Path(os.environ.get("SS3DCTL_WORK") or out.parent / "openpcdet-work")
    pcdet, tools = Path(args.pcdet), Path(args.pcdet) / "tools"
    data = _data_folder(root, work, [], _ids(root / "ImageSets" / "test.txt"))
    _infos(args, data)
    tag = "ss3dctl-" + hashlib.sha1(f"{out.resolve()} {os.getpid()}".encode()).hexdigest()[:16]
    score = float(os.environ.get("SS3DCTL_SCORE_THRESH", "0.1"))
    sets = ["DATA_CONFIG.DATA_PATH", str(data), *_fov_set(args), "DATA_CONFIG.DATA_SPLIT.test", "test",
            "DATA_CONFIG.INFO_PATH.test", "kitti_infos_test.pkl", "MODEL.POST_PROCESSING.SCORE_THRESH", f"{score:.6f}"]
    if os.environ.get("SS3DCTL_NMS", "1") == "0":
        sets += args.nonms_set or ["MODEL.POST_PROCESSING.NMS_CONFIG.NMS_THRESH", "1.0",
                                   "MODEL.POST_PROCESSING.NMS_CONFIG.NMS_POST_MAXSIZE", "4096"]
    argv = [args.python, "test.py", "--cfg_file", args.cfg, "--ckpt", str(checkpoint / "checkpoint.pth"), "--save_to_file",
            "--extra_tag", tag, "--eval_tag", "ss3dctl", "--workers", str(args.workers)]
    argv += ["--batch_size", str(args.batch_size)] if args.batch_size else []
    _run(argv + ["--set", *sets, *args.set], tools)
    found = [p for d in _outputs(pcdet, tag) for p in d.glob("eval/*/test/ss3dctl/final_result/data")]
    if len(found) != 1:
        sys.exit(f"error: test.py left {len(found)} final_result/data folders under {pcdet}/output/**/{tag} (expected one)")
    for result in sorted(found[0].glob("*.txt")):
        shutil.copy2(result, out / result.name)
    for d in _outputs(pcdet, tag):
        shutil.rmtree(d)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="openpcdet.py", description="OpenPCDet behind ss3dctl's TRAIN_CMD / PREDICT_CMD contract.")
    sub = parser.add_subparsers(dest="command", required=True)
    t = sub.add_parser("train", help="TRAIN_CMD: ROOT INIT OUT")
    t.add_argument("root")
    t.add_argument("init")
    t.add_argument("out")
    t.add_argument("--epochs", type=int, default=None, help="Pretraining epochs (default: the config's NUM_EPOCHS).")
    t.add_argument("--round-epochs", type=int, default=None, help="Epochs of a round, from INIT (default: the config's).")
    p = sub.add_parser("predict", help="PREDICT_CMD: CHECKPOINT ROOT OUT")
    p.add_argument("checkpoint")
    p.add_argument("root")
    p.add_argument("out")
    p.add_argument("--nonms-set", nargs="+", default=None, help="KEY VALUE pairs that switch the model's final NMS off.")
    for q in (t, p):
        q.add_argument("--pcdet", required=True, help="The OpenPCDet checkout.")
        q.add_argument("--cfg", required=True, help="Model config, relative to PCDET/tools (e.g. cfgs/kitti_models/pointpillar.yaml).")
        q.add_argument("--data-cfg", default="tools/cfgs/dataset_configs/kitti_dataset.yaml", help="Dataset config for create_kitti_infos, relative to PCDET.")
        q.add_argument("--python", default=sys.executable, help="OpenPCDet's Python (default: this one).")
        q.add_argument("--batch-size", type=int, default=None)
        q.add_argument("--workers", type=int, default=4)
        q.add_argument("--camera-fov", action="store_true", help="Keep OpenPCDet's FOV_POINTS_ONLY (then run the loop with EXTERNAL_FOV=camera).")
        q.add_argument("--set", nargs="+", default=[], help="More KEY VALUE pairs for OpenPCDet's --set.")
    args = parser.parse_args(argv)
    (train if args.command == "train" else predict)(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
