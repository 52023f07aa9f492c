"""Any detector inside the loop: TRAIN_CMD and PREDICT_CMD, spoken to through KITTI files only.

``make rounds DETECTOR=external TRAIN_CMD=... PREDICT_CMD=...`` (``pipelines/external.mk``) runs
``ss3dctl external train`` where the built-in path runs ``pretrain``/``train`` and ``ss3dctl
external predict`` where it runs ``predict``; mine, break-background, compose, eval and report are
unchanged, since they read only the ``predictions`` table. The contract a command keeps:

Both commands are run by ``/bin/sh -c`` as the command line followed by three arguments
(shell-quoted absolute paths), in the caller's working directory, with the caller's environment
plus the ``SS3DCTL_*`` variables below. Exit status 0 is success; any other status stops the
round with one line naming the command and its log (everything it printed, kept whatever the
outcome). The command must not change its inputs (the KITTI root, the previous checkpoint).

``TRAIN_CMD ROOT INIT OUT``
    ROOT: a KITTI object root (:mod:`ss3dctl.kitti.interop`) of the round's training scenes with
    their labels; train on ``ImageSets/train.txt`` (``training/``). ``val.txt`` is empty;
    ``test.txt`` lists scenes not to train on (in pretraining, a sparse split's unlabeled scenes).
    INIT: the previous round's checkpoint folder to continue from, or ``""`` in pretraining (round 0).
    OUT: an empty folder; the command writes its checkpoint into it (one file or many; ss3dctl
    never looks inside: the checkpoint is opaque). Ending with OUT empty is an error.
    Environment: ``SS3DCTL_ROUND`` (0 = pretraining), ``SS3DCTL_KITTI_ROOT``, ``SS3DCTL_INIT``,
    ``SS3DCTL_OUT`` (the three arguments), ``SS3DCTL_WORK`` (an empty scratch folder, deleted after success).

``PREDICT_CMD CHECKPOINT ROOT OUT``
    CHECKPOINT: a folder TRAIN_CMD wrote. ROOT: a KITTI root without labels, every scene in
    ``ImageSets/test.txt`` (``testing/``). OUT: an empty folder; write ``OUT/<id>.txt`` for every
    id of test.txt, KITTI result lines (the 15 label columns in the camera frame of the id's
    calib, then the score in [0, 1]; OpenPCDet's ``--save_to_file`` format), an empty file when
    nothing is detected. Classes other than Car, Pedestrian, Cyclist are dropped; boxes scored
    below ``SS3DCTL_SCORE_THRESH`` are dropped too, so the threshold is a hint for speed.
    Environment: ``SS3DCTL_PASS`` (plain | aug | nonms), ``SS3DCTL_NMS`` (1, or 0 for the
    no-NMS pass: every box before non-maximum suppression scored at least the threshold, tau_low),
    ``SS3DCTL_SCORE_THRESH``, ``SS3DCTL_ROUND``, ``SS3DCTL_CHECKPOINT``, ``SS3DCTL_KITTI_ROOT``,
    ``SS3DCTL_OUT``, ``SS3DCTL_WORK``.
    The augmented pass (the consistency criterion's A) is ss3dctl's own: ROOT holds A(P) for each
    scene (:func:`ss3dctl.geometry.augment.scene_augment`, the same A as ``predict
    --augment-seed``) and the results are mapped back by A's inverse on import, so the command
    predicts on it like on any root and never needs to know.

What ss3dctl writes around the commands: the exports under ``--kitti`` (one root per dataset and
kind, reused while its scenes are unchanged: ``<name>-<hash>-train|predict|aug<seed>``); a model
folder ``OUT/{checkpoint/, external.json, train_summary.json, train.log}``, where ``external.json``
(written last: its presence says the training finished) records the sha256 of every checkpoint
file, the root and the command, and names the checkpoint in every prediction it makes (model id
``external:<sha of external.json>``, what mine's and break-background's ``--teacher`` check);
a pass's raw results in ``<pred out>-results/`` (with ``.log`` and a ``.json`` record), imported
into ``<pred out>/predictions`` as ``predict`` writes it. The command runs into
``checkpoint.partial/`` or ``<pred out>-results.partial/``, renamed only once it passed the
checks, so a failed or killed run leaves nothing that looks finished and a rerun starts that
command afresh (a pass whose record matches the model, root, settings and command reuses its results).
"""

from __future__ import annotations

import os
import shlex
import shutil
import subprocess
import sys
import time
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from ss3dctl.errors import ConfigError, InputError, read_text_file

__all__ = ["ExternalConfig", "ExternalModel", "external_predict", "external_train", "read_model", "run_command"]

RECORD = "external.json"
CHECKPOINT = "checkpoint"
TRAIN_LOG = "train.log"
FORMAT = "ss3dctl-external-checkpoint"
FOV_CHOICES = ("camera", "all")


# The no-NMS pass is the boxes from before non-maximum suppression, hundreds a scene by design (the
# built-in predict caps it at none); import-predictions' cap of a detector's final boxes would refuse it.
NONMS_MAX_PER_SCENE = 100_000


def import_config(pass_name: str):
    """import-predictions' settings for one pass: the no-NMS pass with its own, larger cap."""
    from ss3dctl.steps.import_predictions import ImportConfig

    return ImportConfig(max_per_scene=NONMS_MAX_PER_SCENE) if pass_name == "nonms" else ImportConfig()


@dataclass(frozen=True)
class ExternalConfig:
    """Settings of the external detector's exports (``EXTERNAL_FOV`` of the loop)."""

    # all: every box in the detector's range is a label, also outside the (blank) camera image;
    # camera: only boxes in the image (for a detector that crops points to it, e.g. OpenPCDet's FOV_POINTS_ONLY)
    fov: str = "all"
    forward_only: bool = True  # A never flips x (a forward-looking detector); False for a 360-degree one

    def __post_init__(self) -> None:
        if self.fov not in FOV_CHOICES:
            raise ConfigError(f"external: fov must be one of {', '.join(FOV_CHOICES)}, not '{self.fov}'")


# ---------------------------------------------------------------- running a command


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def run_command(what: str, command: str, args: Sequence[str], env: dict[str, str], log: Path) -> float:
    """Run ``command args...`` by ``/bin/sh -c`` with ``env`` added; everything it prints goes to
    ``log`` (and to stderr unless quiet). Returns the seconds it ran; a non-zero exit is one InputError
    line naming ``what``, the command line and the log."""
    from ss3dctl.engine.progress import is_quiet

    if not command or not command.strip():
        raise ConfigError(f"{what} is empty: give the command that runs the external detector")
    line = command.strip() + "".join(f" {shlex.quote(str(a))}" for a in args)
    log = Path(log)
    log.parent.mkdir(parents=True, exist_ok=True)
    quiet = is_quiet()
    if quiet:
        print(f"{what}: {_one_line(line)} (output: {log})", file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    with open(log, "wb") as fh:
        fh.write(f"$ {line}\n".encode())
        fh.flush()
        proc = subprocess.Popen(["/bin/sh", "-c", line], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env={**os.environ, **env})
        for chunk in iter(proc.stdout.readline, b""):
            fh.write(chunk)
            if not quiet:
                sys.stderr.buffer.write(chunk)
                sys.stderr.flush()
        rc = proc.wait()
    if rc != 0:
        status = f"exit status {rc}" + (", command not found?" if rc == 127 else "") if rc > 0 else f"killed by signal {-rc}"
        raise InputError(f"{what} failed ({status}): `{_one_line(line)}`; its output is in {log}")
    return time.perf_counter() - t0


def _fresh(folder: Path) -> Path:
    """``folder``, emptied (what an earlier, failed or killed attempt left there is removed)."""
    if folder.is_symlink() or folder.is_file():
        folder.unlink()
    elif folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    return folder


def _remove(folder: Path) -> None:
    if folder.exists():
        shutil.rmtree(folder)


def folder_files(folder: Path) -> dict[str, str]:
    """``{relative path: sha256}`` of every file under ``folder`` (symlinks followed), sorted."""
    from ss3dctl.engine.shards import sha256_file

    folder = Path(folder)
    return {str(p.relative_to(folder)): sha256_file(p) for p in sorted(folder.rglob("*")) if p.is_file()}


# ---------------------------------------------------------------- the KITTI exports


def root_digest(root: Path) -> str:
    """The content of an exported root: its manifest (every file's sha256) and the whole-step files."""
    import hashlib

    h = hashlib.sha256()
    for rel in ("manifest.json", "scene_ids.txt", "ImageSets/train.txt", "ImageSets/val.txt", "ImageSets/test.txt"):
        h.update(rel.encode() + b"\0" + (Path(root) / rel).read_bytes() + b"\0")
    return h.hexdigest()


def export_root(dataset: Path, kitti_dir: Path, kind: str, config: ExternalConfig, executor, augment_seed: int | None = None,
                labeled: frozenset[str] | None = None) -> Path:
    """Export ``dataset`` under ``kitti_dir`` as the root a command reads; returns the root.

    ``kind`` train: labels, every scene in train.txt (with ``labeled``, the others in test.txt);
    predict: no labels, every scene in test.txt (A(P) with ``augment_seed``)."""
    from ss3dctl.engine.executor import ExecutorConfig
    from ss3dctl.engine.shards import atomic_write_bytes, list_shards, read_shard
    from ss3dctl.kitti.interop import ExportConfig, export_kitti

    executor = executor or ExecutorConfig()
    if executor.world_size > 1:
        raise ConfigError("external: the command runs once on the whole root; --world-size > 1 is for the sharded steps")
    dataset = Path(dataset)
    tag = f"{zlib.crc32(str(dataset.resolve()).encode()):08x}"
    name = f"{dataset.name}-{tag}-" + (kind if augment_seed is None else f"aug{augment_seed}")
    root = Path(kitti_dir) / name
    split_file = None
    if kind == "predict" or labeled is not None:
        ids = [sid for p in list_shards(dataset, "scenes") for sid in read_shard(p, "scenes", columns=["scene_id"]).column("scene_id").to_pylist()]
        split_file = Path(kitti_dir) / f"{name}.split.txt"
        split = "test" if kind == "predict" else None
        atomic_write_bytes(split_file, "".join(f"{s} {split or ('train' if s in labeled else 'test')}\n" for s in ids).encode())
    export = ExportConfig(table="boxes" if kind == "train" else None, augment_seed=augment_seed, forward_only=config.forward_only,
                          fov=config.fov, val_fraction=0.0, split_file=None if split_file is None else str(split_file))
    export_kitti(dataset, root, export, executor=executor)
    return root


def _split_ids(root: Path, split: str) -> list[str]:
    return [line.strip() for line in read_text_file(root / "ImageSets" / f"{split}.txt", "split file").splitlines() if line.strip()]


# ---------------------------------------------------------------- checkpoints


@dataclass(frozen=True)
class ExternalModel:
    """A finished model folder of the external detector (its ``external.json``)."""

    record_path: Path
    record: dict

    @property
    def checkpoint(self) -> Path:
        return self.record_path.parent / self.record["checkpoint"]

    @property
    def model_id(self) -> str:
        from ss3dctl.tables.predictions import model_id_of

        return model_id_of(self.record_path)


def read_model(path: Path, verify: bool = True) -> ExternalModel:
    """The model of a folder (or its ``external.json``); with ``verify`` its checkpoint files must be
    those the record lists (one InputError line otherwise)."""
    from ss3dctl.run.layout import read_json

    path = Path(path)
    record_path = path / RECORD if path.is_dir() or path.suffix != ".json" else path
    if not record_path.is_file():
        raise InputError(f"{record_path}: no such external checkpoint record (the training of that round did not finish)")
    record = read_json(record_path)
    if not isinstance(record, dict) or record.get("format") != FORMAT or not isinstance(record.get("files"), dict):
        raise InputError(f"{record_path}: not an external checkpoint record ({FORMAT})")
    model = ExternalModel(record_path, record)
    if verify and folder_files(model.checkpoint) != record["files"]:
        raise InputError(f"{model.checkpoint}: the checkpoint changed since {record_path} recorded it; retrain that round")
    return model


def _identity(kind: str, command: str, root: Path, round_: int, **extra) -> dict:
    return {"kind": kind, "round": int(round_), "command": command.strip(), "root": str(root), "root_digest": root_digest(root), **extra}


def external_train(datasets: Sequence[Path], out: Path, command: str, kitti_dir: Path, init: Path | None = None, round_: int = 0,
                   config: ExternalConfig = ExternalConfig(), executor=None) -> dict:
    """Export the training scenes, run TRAIN_CMD (module docstring) and record its checkpoint in ``out``."""
    from ss3dctl.engine.shards import atomic_write_json
    from ss3dctl.steps.pretrain import check_training_inputs, labeled_scenes

    datasets = [Path(d) for d in datasets]
    if len(datasets) != 1:
        raise ConfigError(f"external train: one training folder (a KITTI root), got {len(datasets)}; "
                          "TRAIN_SOURCE=both is for the built-in detector")
    dataset, out = datasets[0], Path(out)
    check_training_inputs([dataset], out)
    previous = None if init is None else read_model(init)
    if out.is_dir() and any((out / n).exists() for n in ("student.pt", "teacher.pt", "train_config.json")):
        raise InputError(f"{out}: holds the built-in detector's checkpoints; give the external detector another folder")
    labeled = labeled_scenes(dataset) if previous is None else None  # pretraining learns from the labeled scenes only
    root = export_root(dataset, kitti_dir, "train", config, executor, labeled=labeled)
    ident = _identity("train", command, root, round_, dataset=str(dataset), init=None if previous is None else previous.model_id, fov=config.fov)
    if (out / RECORD).is_file():
        done = read_model(out)
        if {k: done.record.get(k) for k in ident} == ident:
            return {**done.record, "skipped": True}
        diff = sorted(k for k in ident if done.record.get(k) != ident[k])
        raise InputError(f"{out}: holds a checkpoint trained on other inputs ({', '.join(diff)}); choose another folder or delete it")
    staging, work = _fresh(out / f"{CHECKPOINT}.partial"), _fresh(out / "scratch")
    init_dir = "" if previous is None else str(previous.checkpoint.resolve())
    args = [str(root.resolve()), init_dir, str(staging.resolve())]
    env = {"SS3DCTL_ROUND": str(int(round_)), "SS3DCTL_KITTI_ROOT": args[0], "SS3DCTL_INIT": args[1], "SS3DCTL_OUT": args[2],
           "SS3DCTL_WORK": str(work.resolve())}
    log = out / TRAIN_LOG
    seconds = run_command("TRAIN_CMD", command, args, env, log)
    files = folder_files(staging)
    if not files:
        raise InputError(f"TRAIN_CMD wrote no checkpoint into {staging} (it exited 0): `{_one_line(command)}`; its output is in {log}")
    if previous is not None and folder_files(previous.checkpoint) != previous.record["files"]:
        raise InputError(f"TRAIN_CMD changed its input checkpoint {previous.checkpoint} (it may only read it): `{_one_line(command)}`")
    _remove(out / CHECKPOINT)  # a checkpoint renamed by a run killed before it wrote its record
    staging.rename(out / CHECKPOINT)
    _remove(work)
    record = {"format": FORMAT, "version": 1, "checkpoint": CHECKPOINT, "files": files, "bytes": sum((out / CHECKPOINT / f).stat().st_size for f in files),
              **ident, "seconds": round(seconds, 3)}
    summary = {"step": "external-train", "round": int(round_), "out": str(out), "kitti_root": str(root), "checkpoint_files": len(files),
               "train_seconds": round(seconds, 3), "init": ident["init"]}
    atomic_write_json(out / "train_summary.json", summary)
    atomic_write_json(out / RECORD, record)  # last: its presence says the model folder is finished
    return {**summary, "model_id": read_model(out, verify=False).model_id, "skipped": False}


# ---------------------------------------------------------------- prediction passes


@dataclass(frozen=True)
class PredictPass:
    """One PREDICT_CMD call and the predictions folder it becomes."""

    name: str  # plain | aug | nonms (SS3DCTL_PASS and the rows' pass_id)
    out: Path
    score_thresh: float
    nms: bool
    augment_seed: int | None = None

    @property
    def results(self) -> Path:
        return self.out.parent / f"{self.out.name}-results"


def external_predict(dataset: Path, model: Path, out: Path, command: str, kitti_dir: Path, round_: int = 0, score_thresh: float = 0.1,
                     nms: bool = True, augment_seed: int | None = None, nonms_out: Path | None = None, nonms_score_thresh: float = 0.1,
                     pass_id: str | None = None, config: ExternalConfig = ExternalConfig(), executor=None, force: bool = False) -> dict:
    """PREDICT_CMD over ``dataset`` with ``model`` (module docstring) into ``out``'s predictions, as
    ``predict`` makes them (``nonms_out``: also the no-NMS pass; ``augment_seed``: the augmented pass)."""
    if nonms_out is not None and augment_seed is not None:
        raise ConfigError("external predict: --no-nms-out serves the plain pass; it cannot go with --augment-seed")
    for value, name in ((score_thresh, "--score-thresh"), (nonms_score_thresh, "--no-nms-score-thresh")):
        if not 0.0 <= float(value) < 1.0:
            raise ConfigError(f"external predict: {name} must be in [0, 1), got {value}")
    m = read_model(model)
    first = pass_id or ("nonms" if not nms else "aug" if augment_seed is not None else "plain")
    passes = [PredictPass(first, Path(out), float(score_thresh), bool(nms), augment_seed)]
    if nonms_out is not None:
        passes.append(PredictPass("nonms", Path(nonms_out), float(nonms_score_thresh), False))
    done = [_predict_pass(dataset, m, p, command, kitti_dir, int(round_), config, executor, force) for p in passes]
    return {"step": "external-predict", "dataset": str(dataset), "model_id": m.model_id, "round": int(round_), "passes": done}


def _predict_pass(dataset: Path, m: ExternalModel, p: PredictPass, command: str, kitti_dir: Path, round_: int, config: ExternalConfig,
                  executor, force: bool) -> dict:
    from ss3dctl.engine.shards import atomic_write_json
    from ss3dctl.kitti.interop import import_kitti_predictions
    from ss3dctl.run.layout import read_json

    root = export_root(dataset, kitti_dir, "predict", config, executor, augment_seed=p.augment_seed)
    ident = _identity("predict", command, root, round_, model_id=m.model_id, pass_id=p.name, score_thresh=p.score_thresh, nms=p.nms)
    record_path = Path(f"{p.results}.json")
    previous = read_json(record_path) if record_path.is_file() else None
    reused = (isinstance(previous, dict) and previous.get("identity") == ident and p.results.is_dir()
              and folder_files(p.results) == previous.get("files"))
    seconds = None
    if not reused:
        record_path.unlink(missing_ok=True)
        staging, work = _fresh(Path(f"{p.results}.partial")), _fresh(Path(f"{p.results}.scratch"))
        args = [str(m.checkpoint.resolve()), str(root.resolve()), str(staging.resolve())]
        env = {"SS3DCTL_PASS": p.name, "SS3DCTL_NMS": "1" if p.nms else "0", "SS3DCTL_SCORE_THRESH": repr(p.score_thresh),
               "SS3DCTL_ROUND": str(round_), "SS3DCTL_CHECKPOINT": args[0], "SS3DCTL_KITTI_ROOT": args[1], "SS3DCTL_OUT": args[2],
               "SS3DCTL_WORK": str(work.resolve())}
        log = Path(f"{p.results}.log")
        seconds = run_command("PREDICT_CMD", command, args, env, log)
        missing = [i for i in _split_ids(root, "test") if not (staging / f"{i}.txt").is_file()]
        if missing:
            raise InputError(f"PREDICT_CMD wrote no result file {staging / (missing[0] + '.txt')} ({len(missing)} of the scenes of "
                             f"{root}/ImageSets/test.txt have none; an empty file says nothing was detected): `{_one_line(command)}`")
        _remove(p.results)
        staging.rename(p.results)
        _remove(work)
    try:
        summary = import_kitti_predictions(p.results, dataset, p.out, round_=round_, model_id=m.model_id, augment_seed=p.augment_seed,
                                           id_map=root / "scene_ids.txt", forward_only=config.forward_only, executor=executor,
                                           force=force, pass_id=p.name, min_score=p.score_thresh, config=import_config(p.name))
    except InputError as exc:
        raise InputError(f"PREDICT_CMD `{_one_line(command)}` wrote results that cannot be imported: {exc}") from None
    if not reused:
        atomic_write_json(record_path, {"identity": ident, "files": folder_files(p.results), "seconds": round(seconds, 3)})
    return {"pass": p.name, "out": str(p.out), "results": str(p.results), "command_seconds": None if reused else round(seconds, 3),
            "results_reused": reused, "boxes": summary.get("boxes"), "below_min_score": summary.get("below_min_score")}
