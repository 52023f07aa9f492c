"""Training: ``pretrain`` (from scratch on a sparse or full dataset) and ``train`` (student/teacher
rounds on composed or broken scenes), both resumable and repeatable.

Per sample (deterministic in ``(seed, epoch, scene position)``): GT-sampling from the dataset's
``bank`` or the bank given to ``train`` (if present and enabled), then a random global
augmentation; the detector collates and computes its loss (:class:`ss3dctl.detector.base.BaseDetector`
hooks), so this loop is detector agnostic. AdamW with a one-cycle (or warm-up + cosine) schedule, gradient clipping.

A run folder holds::

    train_config.json      what the run is (kind, datasets, init, TrainConfig, detector config)
    checkpoint-last.pt     model, teacher, optimiser, scheduler, epoch, RNG state (every epoch)
    train_log.jsonl        one JSON line per epoch
    student.pt teacher.pt  detector checkpoints (see base.py)
    train_summary.json     the summary dict returned

A rerun with the same configuration resumes after the last completed epoch, or is skipped when
``student.pt`` is there; another configuration in the same folder is refused.
"""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import torch

from ss3dctl.detector.prefetch import Prefetch
from ss3dctl.detector.train_data import SceneSource, _restrict_augment, gt_sample, read_bank, training_labels
from ss3dctl.detector.base import (
    BaseDetector,
    Sample,
    atomic_torch_save,
    build_detector,
    config_to_dict,
    config_from_dict,
    read_checkpoint,
    torch_load,
)
from ss3dctl.errors import ConfigError, InputError
from ss3dctl.geometry.augment import AugmentConfig, sample_augment
from ss3dctl.mining.gt_sampling import DEFAULT_TARGETS
from ss3dctl.engine.progress import is_quiet
from ss3dctl.tables.common import CLASS_INDEX, CLASSES
from ss3dctl.engine.provenance import provenance
from ss3dctl.engine.shards import atomic_write_json

__all__ = [
    "TrainConfig",
    "pretrain",
    "train",
    "fit_detector",
    "ema_update",
    "gt_sample",
    "read_bank",
    "SceneSource",
    "training_labels",
]

DEFAULT_GT_SAMPLING = DEFAULT_TARGETS


def _pairs(value, where: str) -> tuple:
    if value is None:
        return ()
    if isinstance(value, Mapping):
        value = list(value.items())
    out = []
    for item in value:
        if not isinstance(item, (list, tuple)) or len(item) != 2:
            raise ConfigError(f"{where}: expected (name, value) pairs, got {item!r}")
        out.append((str(item[0]), item[1]))
    return tuple(sorted(out)) if where == "detector_options" else tuple(out)


@dataclass(frozen=True)
class TrainConfig:
    """Training settings. ``gt_sampling`` and ``detector_options`` accept dicts too."""

    epochs: int = 20
    batch_size: int = 4
    lr: float = 3e-3
    weight_decay: float = 0.01
    schedule: str = "onecycle"  # onecycle | cosine
    seed: int = 0
    detector: str = "pillars"
    size: str = "small"
    precision: str = "auto"  # auto | bf16 | fp32
    detector_options: tuple = ()  # extra detector config fields, e.g. {"x_range": (0, 40)}
    augment: AugmentConfig = AugmentConfig()
    gt_sampling: tuple = DEFAULT_GT_SAMPLING  # (class, max objects of that class after pasting)
    gt_min_points: int = 5
    ema_alpha: float = 0.999
    num_workers: int = 0  # DataLoader worker processes (0: batches are made in this process)
    prefetch: int = 2  # batches a background thread prepares ahead of the model (0: none); with num_workers 0
    device: str = "auto"  # auto | cpu | cuda (auto: CUDA when torch sees one)
    grad_clip: float = 10.0
    # Seconds per phase of a step in train_log.jsonl and train_summary.json (data, forward, backward,
    # optimizer, ema, other). A clock read per phase on CPU; on CUDA each phase first waits for its
    # kernels, which costs a little overlap, so it can be switched off.
    time_phases: bool = True

    def __post_init__(self):
        object.__setattr__(self, "gt_sampling", tuple((k, int(v)) for k, v in _pairs(self.gt_sampling, "gt_sampling")))
        opts = tuple((k, tuple(v) if isinstance(v, list) else v) for k, v in _pairs(self.detector_options, "detector_options"))
        object.__setattr__(self, "detector_options", opts)
        if isinstance(self.augment, Mapping):
            object.__setattr__(self, "augment", config_from_dict(AugmentConfig, self.augment, "augment"))
        if self.epochs < 1 or self.batch_size < 1:
            raise ConfigError("train: epochs and batch_size must be >= 1")
        if self.schedule not in ("onecycle", "cosine"):
            raise ConfigError(f"train: schedule must be onecycle or cosine, not '{self.schedule}'")
        if not (self.lr > 0 and self.weight_decay >= 0):
            raise ConfigError("train: need lr > 0 and weight_decay >= 0")
        if self.num_workers < 0 or self.prefetch < 0:
            raise ConfigError("train: num_workers and prefetch must be >= 0")
        if not 0.0 <= self.ema_alpha <= 1.0:
            raise ConfigError(f"train: ema_alpha must be in [0, 1], got {self.ema_alpha}")
        for name, count in self.gt_sampling:
            if name not in CLASS_INDEX:
                raise ConfigError(f"train: gt_sampling class '{name}' is not one of {', '.join(CLASSES)}")
            if count < 0:
                raise ConfigError(f"train: gt_sampling count for {name} must be >= 0")

    def to_dict(self) -> dict:
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, data: Mapping) -> "TrainConfig":
        return config_from_dict(cls, data, "train config")

    def build_detector(self) -> BaseDetector:
        return build_detector(self.detector, None, size=self.size, precision=self.precision, **dict(self.detector_options))


# ---------------------------------------------------------------- samples


class _Samples(torch.utils.data.Dataset):
    """Batch ``k`` of an epoch's order -> the detector's collated batch (picklable for workers)."""

    def __init__(self, source: SceneSource, detector: BaseDetector, config: TrainConfig, epoch: int, order: np.ndarray):
        self.source = source
        self.detector = detector
        self.config = config
        self.epoch = epoch
        self.order = order
        bs = config.batch_size
        self.batches = [order[i : i + bs] for i in range(0, len(order), bs)]

    def __len__(self) -> int:
        return len(self.batches)

    def sample(self, i: int) -> Sample:
        cfg = self.config
        di, scene, boxes = self.source.get(int(i))
        rng = np.random.default_rng([cfg.seed, self.epoch, int(i)])
        pts = np.asarray(scene.points, np.float32)
        if len(pts) == 0:
            raise InputError(f"{self.source.shards[self.source.entries[int(i)][1]]}: scene '{scene.scene_id}' is empty (no points)")
        if boxes is not None and len(boxes):
            b = boxes.boxes.astype(np.float64)
            labels = training_labels(boxes.label, boxes.difficulty, boxes.num_points)
        else:
            b = np.zeros((0, 7))
            labels = np.zeros(0, np.int64)
        bank = self.source.banks[di]
        if bank is not None and len(bank) and cfg.gt_sampling:
            pts, b, labels = gt_sample(pts, b, labels, bank, cfg.gt_sampling, rng, cfg.gt_min_points, scene.scene_id)
        aug = _restrict_augment(sample_augment(rng, cfg.augment), self.detector.point_range)
        pts = aug.apply_points(pts).astype(np.float32)
        b = aug.apply_boxes(b) if len(b) else b
        return Sample(points=pts, boxes=b, labels=labels, scene_id=scene.scene_id)

    def __getitem__(self, k: int):
        return self.detector.make_batch([self.sample(i) for i in self.batches[k]])


# ---------------------------------------------------------------- EMA


@torch.no_grad()
def ema_update(teacher: torch.nn.Module, student: torch.nn.Module, alpha: float) -> None:
    """``teacher <- alpha * teacher + (1 - alpha) * student`` over parameters; buffers are copied.
    (One fused multi-tensor op per term instead of two small ops per tensor; same arithmetic.)"""
    t_params, s_params = list(teacher.parameters()), [p.detach() for p in student.parameters()]
    torch._foreach_mul_(t_params, alpha)
    torch._foreach_add_(t_params, s_params, alpha=1.0 - alpha)
    for t, s in zip(teacher.buffers(), student.buffers()):
        t.copy_(s)


# ---------------------------------------------------------------- the loop


def _make_scheduler(optimizer, config: TrainConfig, total_steps: int):
    if config.schedule == "onecycle":
        return torch.optim.lr_scheduler.OneCycleLR(
            optimizer, max_lr=config.lr, total_steps=max(total_steps, 2), pct_start=0.4, div_factor=10.0,
            final_div_factor=100.0, base_momentum=0.85, max_momentum=0.95, cycle_momentum=True,
        )
    warm = max(1, int(0.05 * total_steps))

    def factor(step: int) -> float:
        if step < warm:
            return 0.1 + 0.9 * step / warm
        p = min(1.0, (step - warm) / max(1, total_steps - warm))
        return 0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * p))

    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


_RUNTIME_KEYS = ("num_workers", "prefetch", "device", "time_phases")


class _PhaseClock:
    """Seconds per phase of the training steps: ``lap(name)`` charges the time since the last lap
    to ``name``. Off, a lap does nothing; on CUDA it first waits for the queued kernels."""

    def __init__(self, enabled: bool, cuda: bool):
        self.enabled, self.cuda = enabled, cuda
        self.seconds: dict[str, float] = {}
        self.last = time.perf_counter()

    def lap(self, phase: str) -> None:
        if not self.enabled:
            return
        if self.cuda:
            torch.cuda.synchronize()
        now = time.perf_counter()
        self.seconds[phase] = self.seconds.get(phase, 0.0) + now - self.last
        self.last = now


def _identity(kind: str, detector: BaseDetector, datasets, init, config: TrainConfig, bank: Path | None = None,
              scene_ids: frozenset[str] | None = None) -> dict:
    cfg = config.to_dict()
    for key in _RUNTIME_KEYS:  # how the run is executed, not what it computes
        cfg.pop(key, None)
    if scene_ids is not None:  # trained on a subset of the scenes (the labeled ones): which, recorded
        import hashlib

        digest = hashlib.sha256("\n".join(sorted(scene_ids)).encode()).hexdigest()
        cfg = {**cfg, "scenes_only": {"count": len(scene_ids), "sha256": digest}}
    # Only a run that samples from a --bank records it, so the identity of every other run is unchanged.
    return ({"bank": str(Path(bank).resolve())} if bank is not None else {}) | {
        "kind": kind,
        "datasets": [str(Path(d).resolve()) for d in datasets],
        "init": None if init is None else str(Path(init).resolve()),
        "train_config": cfg,
        "detector": detector.name,
        "detector_config": detector.identity(),
    }


def fit_detector(detector: BaseDetector, datasets: Sequence[Path], run_dir: Path, config: TrainConfig,
                 init: Path | None = None, kind: str | None = None, bank: Path | None = None,
                 scene_ids: frozenset[str] | None = None) -> dict:
    """Train ``detector`` on ``datasets`` into ``run_dir``. With ``init`` (a checkpoint file, or a
    run folder holding student.pt and teacher.pt) student and teacher start from it and the
    teacher follows the student by EMA; without, the teacher is a copy of the final student.
    With ``bank`` (a folder holding a bank) every scene is GT-sampled from that bank at every step.
    With ``scene_ids`` only those scenes are trained on."""
    kind = kind or ("train" if init is not None else "pretrain")
    run_dir = Path(run_dir)
    datasets = [Path(d) for d in datasets]
    if not datasets:
        raise InputError("train: no datasets given")
    ident = _identity(kind, detector, datasets, init, config, bank, scene_ids)
    cfg_path = run_dir / "train_config.json"
    if cfg_path.exists():
        try:
            previous = json.loads(cfg_path.read_text())
        except ValueError:
            raise InputError(f"{cfg_path}: unreadable training config") from None
        if previous != ident:
            diff = sorted(k for k in set(previous) | set(ident) if previous.get(k) != ident.get(k))
            raise InputError(f"{run_dir}: holds a training run with another configuration ({', '.join(diff)}); choose another run folder")
        summary_path = run_dir / "train_summary.json"
        if (run_dir / "student.pt").exists() and (run_dir / "teacher.pt").exists() and summary_path.exists():
            summary = json.loads(summary_path.read_text())
            summary["skipped"] = True
            return summary
    elif run_dir.exists() and any(p.name in ("student.pt", "teacher.pt", "checkpoint-last.pt") for p in run_dir.iterdir()):
        raise InputError(f"{run_dir}: holds checkpoints but no train_config.json; choose another run folder")
    from ss3dctl.detector.base import resolve_device

    device = resolve_device(config.device)  # a bad --device is refused before anything is written
    source = SceneSource(datasets, bank=bank, scene_ids=scene_ids)  # checks the inputs before anything is written
    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(cfg_path, ident)

    torch.manual_seed(config.seed)
    student = detector
    # Rebuild so the initial weights depend on the seed only.
    student.module.load_state_dict(type(detector)(detector.config).module.state_dict())
    teacher = None
    if init is not None:
        init = Path(init)
        s_path, t_path = (init / "student.pt", init / "teacher.pt") if init.is_dir() else (init, init)
        student.load(s_path)
        teacher = type(detector)(detector.config)
        teacher.load(t_path)
        teacher.device = device
        teacher.module.train()
        for p in teacher.module.parameters():
            p.requires_grad_(False)

    student.device = device  # before the optimiser is built, so its state lives there too
    steps_per_epoch = -(-len(source) // config.batch_size)
    total_steps = steps_per_epoch * config.epochs
    params = [p for p in student.module.parameters() if p.requires_grad]
    decay = [p for p in params if p.ndim > 1]
    no_decay = [p for p in params if p.ndim <= 1]
    # foreach: a dozen multi-tensor ops a step instead of a dozen small ops per parameter (on CPU
    # torch picks the per-parameter loop); the same arithmetic, bit for bit.
    optimizer = torch.optim.AdamW(
        [{"params": decay, "weight_decay": config.weight_decay}, {"params": no_decay, "weight_decay": 0.0}],
        lr=config.lr, betas=(0.9, 0.99), foreach=True,
    )
    scheduler = _make_scheduler(optimizer, config, total_steps)

    start_epoch = 0
    last_path = run_dir / "checkpoint-last.pt"
    if last_path.exists():
        state = torch_load(last_path)
        try:
            student.module.load_state_dict(state["model"])
            if teacher is not None:
                teacher.module.load_state_dict(state["teacher"])
            optimizer.load_state_dict(state["optimizer"])
            scheduler.load_state_dict(state["scheduler"])
            torch.set_rng_state(state["torch_rng"])
            start_epoch = int(state["epoch"])
        except (KeyError, RuntimeError, ValueError) as exc:
            raise InputError(f"{last_path}: cannot resume from this checkpoint ({str(exc).splitlines()[0][:160]})") from None

    log_path = run_dir / "train_log.jsonl"
    if start_epoch == 0 and log_path.exists():
        log_path.unlink()
    t_run = time.time()
    from tqdm import tqdm

    for epoch in range(start_epoch, config.epochs):
        t0 = time.time()
        order = source.order(np.random.default_rng([config.seed, epoch, 7919]))
        data = _Samples(source, student, config, epoch, order)
        if config.num_workers > 0:
            loader = torch.utils.data.DataLoader(data, batch_size=None, shuffle=False, num_workers=config.num_workers,
                                                 persistent_workers=False, prefetch_factor=2)
        elif config.prefetch > 0:
            loader = Prefetch(data.__getitem__, len(data), config.prefetch)
        else:
            loader = (data[k] for k in range(len(data)))
        student.module.train()
        total, count, skipped = 0.0, 0, 0
        parts_sum: dict[str, float] = {}
        bar = tqdm(loader, total=len(data), desc=f"{kind} {epoch + 1}/{config.epochs}", unit="batch",
                   disable=is_quiet(), file=sys.stderr, leave=False, dynamic_ncols=True)
        clock = _PhaseClock(config.time_phases, device == "cuda")
        try:
            for batch in bar:
                clock.lap("data")  # waiting for the batch (with prefetch: what the data thread did not hide)
                loss, parts = student.loss(batch)
                clock.lap("forward")
                if not torch.isfinite(loss):
                    skipped += 1
                    optimizer.zero_grad(set_to_none=True)
                    scheduler.step()
                    clock.lap("other")
                    continue
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                clock.lap("backward")
                if config.grad_clip > 0:
                    torch.nn.utils.clip_grad_norm_(params, config.grad_clip)
                optimizer.step()
                scheduler.step()
                clock.lap("optimizer")
                if teacher is not None:
                    ema_update(teacher.module, student.module, config.ema_alpha)
                    clock.lap("ema")
                value = float(loss.detach())
                total += value
                count += 1
                for k, v in parts.items():
                    parts_sum[k] = parts_sum.get(k, 0.0) + v
                bar.set_postfix(loss=f"{total / count:.3f}")
                clock.lap("other")
        finally:
            if isinstance(loader, Prefetch):
                loader.close()
        bar.close()
        seconds = time.time() - t0
        entry = {
            "epoch": epoch + 1,
            "loss": total / max(count, 1),
            **{k: v / max(count, 1) for k, v in parts_sum.items()},
            "lr": float(optimizer.param_groups[0]["lr"]),
            "seconds": seconds,
            "scenes_per_s": len(order) / max(seconds, 1e-9),
            "skipped_steps": skipped,
        }
        if config.time_phases:
            entry["phase_seconds"] = {k: round(v, 3) for k, v in clock.seconds.items()}
            if isinstance(loader, Prefetch):
                entry["data_cpu_seconds"] = round(loader.cpu_seconds, 3)  # making the batches, mostly hidden behind the steps
        with open(log_path, "a") as fh:
            fh.write(json.dumps(entry) + "\n")
        state = {
            "model": student.module.state_dict(),
            "teacher": teacher.module.state_dict() if teacher is not None else {},
            "optimizer": optimizer.state_dict(),
            "scheduler": scheduler.state_dict(),
            "epoch": epoch + 1,
            "torch_rng": torch.get_rng_state(),
        }
        atomic_torch_save(last_path, state)

    extra = {"kind": kind, "epochs": config.epochs, "datasets": ident["datasets"], "init": ident["init"], "seed": config.seed}
    student_path = student.save(run_dir / "student.pt", {**extra, "role": "student"})
    if teacher is None:
        teacher_path = student.save(run_dir / "teacher.pt", {**extra, "role": "teacher"})
    else:
        teacher_path = teacher.save(run_dir / "teacher.pt", {**extra, "role": "teacher"})
    log = [json.loads(line) for line in log_path.read_text().splitlines() if line.strip()]
    seconds = sum(e["seconds"] for e in log)
    scenes_seen = len(source) * len(log)
    summary = {
        "kind": kind,
        "run_dir": str(run_dir),
        "detector": student.name,
        "parameters": sum(p.numel() for p in student.module.parameters()),
        "precision": getattr(student, "precision", None),
        "scenes": len(source),
        "epochs": config.epochs,
        "resumed_from_epoch": start_epoch,
        "first_loss": log[0]["loss"] if log else None,
        "final_loss": log[-1]["loss"] if log else None,
        "train_seconds": seconds,
        "wall_seconds_this_call": time.time() - t_run,
        "scenes_per_s": scenes_seen / max(seconds, 1e-9),
        **_phase_totals(log),
        "student": str(student_path),
        "teacher": str(teacher_path),
        "skipped": False,
        "provenance": {**provenance(), "precision": getattr(student, "precision", None), "device": str(device)},  # a record, not a key
    }
    atomic_write_json(run_dir / "train_summary.json", summary)
    return summary


def _phase_totals(log: list[dict]) -> dict:
    """The phases' seconds summed over the epochs (only when every epoch of the log timed them)."""
    if not log or not all("phase_seconds" in e for e in log):
        return {}
    phases: dict[str, float] = {}
    for e in log:
        for k, v in e["phase_seconds"].items():
            phases[k] = phases.get(k, 0.0) + v
    out = {"phase_seconds": {k: round(v, 3) for k, v in phases.items()}}
    if all("data_cpu_seconds" in e for e in log):
        out["data_cpu_seconds"] = round(sum(e["data_cpu_seconds"] for e in log), 3)
    return out


def pretrain(dataset: Path, run_dir: Path, config: TrainConfig = TrainConfig(), scene_ids: frozenset[str] | None = None) -> dict:
    """Train from scratch on ``dataset`` (targets DATASET/boxes, GT-sampling from DATASET/bank);
    writes RUN_DIR/{student,teacher}.pt (teacher = the same weights) and train_log.jsonl. With
    ``scene_ids`` only those scenes (steps/pretrain.py passes the labeled scenes of split.json)."""
    detector = config.build_detector()
    return fit_detector(detector, [Path(dataset)], run_dir, config, init=None, kind="pretrain", scene_ids=scene_ids)


def train(datasets: Sequence[Path], run_dir: Path, init: Path, config: TrainConfig = TrainConfig(), bank: Path | None = None) -> dict:
    """Train the student on (composed, or broken) ``datasets`` starting from ``init`` (a checkpoint,
    or a run folder with student.pt/teacher.pt); the teacher follows by EMA after every step. With
    ``bank``, every scene is GT-sampled from that folder's bank at every step (``config.gt_sampling``
    targets). The detector architecture comes from the checkpoint; ``config.precision`` applies."""
    init = Path(init)
    ckpt_path = init / "student.pt" if init.is_dir() else init
    ckpt = read_checkpoint(ckpt_path)
    from ss3dctl.detector.base import get_detector, load_detector

    # The detector's runtime settings among detector_options (e.g. its kernels) apply; its architecture is the checkpoint's.
    runtime = {k: v for k, v in config.detector_options if k in get_detector(ckpt.detector).runtime_fields}
    detector = load_detector(ckpt_path, precision=config.precision, **runtime)
    if ckpt.detector != config.detector:
        raise InputError(f"{ckpt_path}: checkpoint is of detector '{ckpt.detector}', the train config names '{config.detector}'")
    if isinstance(datasets, (str, Path)):
        datasets = [datasets]
    return fit_detector(detector, [Path(d) for d in datasets], run_dir, config, init=init, kind="train", bank=bank)
