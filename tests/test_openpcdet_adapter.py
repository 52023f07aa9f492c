"""ss3dctl/adapters/openpcdet.py against a stand-in OpenPCDet checkout (no GPU or OpenPCDet here).

The stand-in has OpenPCDet's entry points with the interfaces read from its sources: the
``create_kitti_infos(dataset_cfg, class_names, data_path, save_path, workers)`` function,
``tools/train.py`` (argparse with ``--set`` taking the rest of the line; checkpoints in
``output/<cfg group>/<cfg name>/<extra_tag>/ckpt/checkpoint_epoch_N.pth``) and ``tools/test.py
--save_to_file`` (results in ``.../<extra_tag>/eval/epoch_N/<split>/<eval_tag>/final_result/data``).
So this checks the adapter's plumbing (what it passes, where it looks, what reaches OUT) and that
it keeps the contract with ss3dctl external train/predict; it cannot show OpenPCDet trains or
detects. The adapter stays documented as unverified until it ran against OpenPCDet on a GPU."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import pytest

from ss3dctl.detector.external import external_predict, external_train, read_model
from ss3dctl.engine.progress import set_quiet
from ss3dctl.errors import InputError
from ss3dctl.tables.predictions import load_predictions

REPO = Path(__file__).resolve().parents[1]
ADAPTER = REPO / "ss3dctl" / "adapters" / "openpcdet.py"

_ARGS = """import argparse, json, os, sys
from pathlib import Path
ROOT = Path(__file__).resolve().parents[1]
def record(name, argv):
    with open(ROOT / 'calls.jsonl', 'a') as fh:
        fh.write(json.dumps({'tool': name, 'argv': argv, 'cwd': os.getcwd()}) + '\\n')
def parse(extra):
    p = argparse.ArgumentParser()
    for flag in ('--cfg_file', '--extra_tag', '--ckpt', '--pretrained_model', '--eval_tag'):
        p.add_argument(flag, default=None)
    for flag in ('--batch_size', '--epochs', '--workers'):
        p.add_argument(flag, type=int, default=None)
    p.add_argument('--save_to_file', action='store_true')
    p.add_argument('--set', dest='set_cfgs', default=None, nargs=argparse.REMAINDER)
    a = p.parse_args()
    sets = dict(zip(a.set_cfgs[0::2], a.set_cfgs[1::2])) if a.set_cfgs else {}
    out = ROOT / 'output' / '/'.join(a.cfg_file.split('/')[1:-1]) / Path(a.cfg_file).stem / a.extra_tag
    return a, sets, out
"""

FAKE = {
    "pcdet/__init__.py": "",
    "pcdet/datasets/__init__.py": "",
    "pcdet/datasets/kitti/__init__.py": "",
    "pcdet/datasets/kitti/kitti_dataset.py": (
        "import json, os\nfrom pathlib import Path\n"
        "def create_kitti_infos(dataset_cfg, class_names, data_path, save_path, workers=4):\n"
        "    ids = {s: (data_path / 'ImageSets' / f'{s}.txt').read_text().split() for s in ('train', 'val', 'test')}\n"
        "    for s in ('train', 'val', 'test'):\n"
        "        (save_path / f'kitti_infos_{s}.pkl').write_text(json.dumps(ids[s]))\n"
        "    (save_path / 'gt_database').mkdir(exist_ok=True)\n"
        "    with open(Path(__file__).resolve().parents[3] / 'calls.jsonl', 'a') as fh:\n"
        "        fh.write(json.dumps({'tool': 'create_kitti_infos', 'data_path': str(data_path), 'classes': class_names, 'ids': ids,\n"
        "                             'cfg': dict(dataset_cfg)}) + '\\n')\n"),
    "pcdet/config.py": (
        "import yaml\n"
        "class _D(dict):\n    __getattr__ = dict.__getitem__\n"
        "def _wrap(v):\n    return _D({k: _wrap(x) for k, x in v.items()}) if isinstance(v, dict) else [_wrap(x) for x in v] if isinstance(v, list) else v\n"
        "cfg = _D()\n"
        "def cfg_from_yaml_file(path, config):\n    config.update(_wrap(yaml.safe_load(open(path))))\n    return config\n"),
    "easydict.py": "class EasyDict(dict):\n    __getattr__ = dict.__getitem__\n",
    "tools/cfgs/dataset_configs/kitti_dataset.yaml": "DATASET: KittiDataset\nDATA_PATH: ../data/kitti\n",
    "tools/cfgs/kitti_models/pointpillar.yaml": ("DATA_CONFIG:\n  DATA_AUGMENTOR:\n    AUG_CONFIG_LIST:\n"
                                                 "      - NAME: gt_sampling\n        USE_ROAD_PLANE: False\n"),
    "tools/cfgs/kitti_models/roadplane.yaml": ("DATA_CONFIG:\n  DATA_AUGMENTOR:\n    AUG_CONFIG_LIST:\n"
                                               "      - NAME: gt_sampling\n        USE_ROAD_PLANE: True\n"),
    "tools/train.py": _ARGS + (
        "a, sets, out = parse(None)\nrecord('train.py', sys.argv[1:])\n"
        "ckpt = out / 'ckpt'\nckpt.mkdir(parents=True, exist_ok=True)\n"
        "for e in range(1, (a.epochs or 3) + 1):\n    (ckpt / f'checkpoint_epoch_{e}.pth').write_text(f'epoch {e} init {a.pretrained_model}')\n"),
    "tools/test.py": _ARGS + (
        "a, sets, out = parse(None)\nrecord('test.py', sys.argv[1:])\n"
        "split = sets.get('DATA_CONFIG.DATA_SPLIT.test', 'val')\n"
        "data = Path(sets['DATA_CONFIG.DATA_PATH'])\n"
        "ids = json.loads((data / sets.get('DATA_CONFIG.INFO_PATH.test', 'kitti_infos_val.pkl')).read_text())\n"
        "res = out / 'eval' / 'epoch_7' / split / a.eval_tag / 'final_result' / 'data'\nres.mkdir(parents=True)\n"
        "score = float(sets['MODEL.POST_PROCESSING.SCORE_THRESH'])\n"
        "for i in ids:\n"
        "    (res / f'{i}.txt').write_text('Car -1 -1 -1.5708 100.0 100.0 200.0 200.0 1.5000 1.6000 3.9000 1.0000 1.7000 10.0000 0.1000 0.8765\\n')\n"),
}


@pytest.fixture(autouse=True)
def _quiet():
    set_quiet(True)


@pytest.fixture
def pcdet(tmp_path, monkeypatch):
    root = tmp_path / "OpenPCDet"
    for rel, text in FAKE.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(text)
    monkeypatch.setenv("PYTHONPATH", f"{root}{os.pathsep}{os.environ.get('PYTHONPATH', '')}")
    return root


def calls(pcdet: Path, tool: str) -> list[dict]:
    return [c for c in map(json.loads, (pcdet / "calls.jsonl").read_text().splitlines()) if c["tool"] == tool]


def adapter(command: str, pcdet: Path, cfg: str = "cfgs/kitti_models/pointpillar.yaml", extra: str = "") -> str:
    return f"{sys.executable} {ADAPTER} {command} --pcdet {pcdet} --cfg {cfg} --workers 1 {extra}"


def test_train_then_predict_through_the_adapter(tmp_path, toy_data_dir, pcdet):
    kitti = tmp_path / "kitti"
    external_train([toy_data_dir], tmp_path / "m0", adapter("train", pcdet, extra="--epochs 4 --round-epochs 2"), kitti)
    (infos,) = calls(pcdet, "create_kitti_infos")
    (train,) = calls(pcdet, "train.py")
    root = next(kitti.glob("toy-*-train"))
    assert infos["classes"] == ["Car", "Pedestrian", "Cyclist"] and Path(infos["data_path"]) != root  # infos beside, not in, the root
    assert infos["ids"]["train"] == (root / "ImageSets" / "train.txt").read_text().split() and 0 < len(infos["ids"]["val"]) <= 20
    assert not list(root.glob("kitti_infos_*")) and not (root / "gt_database").exists()
    argv = train["argv"]
    assert Path(train["cwd"]) == pcdet / "tools" and argv[argv.index("--epochs") + 1] == "4" and "--pretrained_model" not in argv
    sets = argv[argv.index("--set") + 1:]  # --set takes the rest of the line
    assert dict(zip(sets[0::2], sets[1::2])) == {"DATA_CONFIG.DATA_PATH": infos["data_path"], "DATA_CONFIG.FOV_POINTS_ONLY": "False"}
    model = read_model(tmp_path / "m0")
    assert (model.checkpoint / "checkpoint.pth").read_text() == "epoch 4 init None"  # the last epoch
    assert not (pcdet / "output").exists() or not any((pcdet / "output").rglob("*.pth"))  # OpenPCDet's copies are gone
    # A round starts from the previous checkpoint's weights, for --round-epochs.
    external_train([toy_data_dir], tmp_path / "m1", adapter("train", pcdet, extra="--epochs 4 --round-epochs 2"), kitti,
                   init=tmp_path / "m0", round_=1)
    argv = calls(pcdet, "train.py")[-1]["argv"]
    assert argv[argv.index("--pretrained_model") + 1] == str(model.checkpoint.resolve() / "checkpoint.pth")
    assert argv[argv.index("--epochs") + 1] == "2"
    # Prediction: the plain pass and the no-NMS pass, on the test split.
    external_predict(toy_data_dir, tmp_path / "m1", tmp_path / "p" / "plain", adapter("predict", pcdet), kitti, round_=2,
                     nonms_out=tmp_path / "p" / "nonms", nonms_score_thresh=0.01)
    plain, nonms = calls(pcdet, "test.py")
    for call, score, nms_off in ((plain, "0.100000", False), (nonms, "0.010000", True)):
        argv = call["argv"]
        assert "--save_to_file" in argv and argv[argv.index("--ckpt") + 1].endswith("m1/checkpoint/checkpoint.pth")
        sets = dict(zip(argv[argv.index("--set") + 1::2], argv[argv.index("--set") + 2::2]))
        assert sets["DATA_CONFIG.DATA_SPLIT.test"] == "test" and sets["DATA_CONFIG.INFO_PATH.test"] == "kitti_infos_test.pkl"
        assert sets["MODEL.POST_PROCESSING.SCORE_THRESH"] == score
        assert ("MODEL.POST_PROCESSING.NMS_CONFIG.NMS_THRESH" in sets) == nms_off
    found = load_predictions(tmp_path / "p" / "plain")
    assert len(found) == 6 and all(p.scores[0] == pytest.approx(0.8765) for p in found.values())


def test_a_config_with_road_planes_is_refused_before_training(tmp_path, toy_data_dir, pcdet):
    with pytest.raises(InputError, match=r"TRAIN_CMD failed \(exit status 1\)") as err:
        external_train([toy_data_dir], tmp_path / "m0", adapter("train", pcdet, cfg="cfgs/kitti_models/roadplane.yaml"), tmp_path / "kitti")
    log = str(err.value).rsplit("its output is in ", 1)[1]
    assert "USE_ROAD_PLANE: False" in Path(log).read_text()
    assert not (pcdet / "calls.jsonl").exists() or not calls(pcdet, "train.py")
