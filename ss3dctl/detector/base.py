"""The detector protocol, the checkpoint format and the detector registry.

A detector is built from a typed frozen dataclass config and exposes the hooks the generic steps
need (:mod:`ss3dctl.detector.fit` trains through ``make_batch``/``loss``, :mod:`ss3dctl.detector.infer`
predicts through ``detect``), so a new detector is added by registering a class, without touching
the steps::

    @register_detector("mynet")
    class MyNet(BaseDetector):
        config_class = MyNetConfig
        ...

Checkpoint format (``torch.save`` of a plain dict, read back with ``torch.load(weights_only=True)``;
no pickled objects)::

    {"format": "ss3dctl-detector", "format_version": 1, "schema_version": SCHEMA_VERSION,
     "detector": name, "config": "<JSON of the config dataclass>", "state_dict": {name: tensor},
     "extra": "<JSON of free-form metadata>"}
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Mapping, Protocol, Sequence, runtime_checkable

import numpy as np
import torch

from ss3dctl.configs import config_from_dict, config_to_dict  # noqa: F401  (re-exported: the detector's configs use them)
from ss3dctl.errors import ConfigError, InputError
from ss3dctl.tables.predictions import model_id_of
from ss3dctl.tables.common import SCHEMA_VERSION

CHECKPOINT_FORMAT = "ss3dctl-detector"
CHECKPOINT_FORMAT_VERSION = 1

__all__ = [
    "Sample",
    "Detections",
    "Detector",
    "BaseDetector",
    "register_detector",
    "get_detector",
    "available_detectors",
    "build_detector",
    "load_detector",
    "read_checkpoint",
    "save_checkpoint",
    "config_to_dict",
    "config_from_dict",
    "model_id_of",
]


# ---------------------------------------------------------------- data passed to and from detectors


@dataclass
class Sample:
    """One training example after augmentation: points ``(N, 4)`` float32 and its target boxes.

    ``labels`` are class indices into :data:`ss3dctl.tables.common.CLASSES`; ``-1`` marks a "don't care"
    box (not a target, and not a negative either: the detector ignores its footprint).
    """

    points: np.ndarray
    boxes: np.ndarray  # (M, 7) float
    labels: np.ndarray  # (M,) int64, -1 = don't care
    scene_id: str = ""


@dataclass
class Detections:
    """Detections of one scene. ``class_probs`` is ``(K, n_classes)`` (sigmoid of every class at the
    detection's peak) and ``cls_loss = -log(score)`` (BCE of the predicted class as pseudo-label)."""

    boxes: np.ndarray  # (K, 7) float32
    labels: np.ndarray  # (K,) int64 class index
    scores: np.ndarray  # (K,) float32
    class_probs: np.ndarray  # (K, C) float32
    cls_loss: np.ndarray  # (K,) float32

    def __len__(self) -> int:
        return len(self.scores)

    @staticmethod
    def empty(n_classes: int) -> "Detections":
        return Detections(
            np.zeros((0, 7), np.float32),
            np.zeros(0, np.int64),
            np.zeros(0, np.float32),
            np.zeros((0, n_classes), np.float32),
            np.zeros(0, np.float32),
        )


DEVICES = ("auto", "cpu", "cuda")


def resolve_device(name: str) -> str:
    """``auto`` -> ``cuda`` when torch sees a GPU, else ``cpu``; ``cuda`` without one is a ConfigError
    (one line). The one place pretrain, train and predict turn ``--device`` into a torch device."""
    if name not in DEVICES:
        raise ConfigError(f"--device must be one of {', '.join(DEVICES)}, got '{name}'")
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError("--device cuda: torch sees no CUDA device on this machine (use --device cpu or auto)")
    return name


# ---------------------------------------------------------------- protocol


@runtime_checkable
class Detector(Protocol):
    """What the steps need from a detector (see :class:`BaseDetector` for the shared parts)."""

    name: ClassVar[str]
    config_class: ClassVar[type]
    config: Any
    module: torch.nn.Module  # all trainable parameters and buffers (optimiser, EMA)

    def make_batch(self, samples: Sequence[Sample]) -> Any:
        """Collate samples into a model batch (CPU, numpy; runs in data-loader workers)."""

    def loss(self, batch: Any) -> tuple[torch.Tensor, dict[str, float]]:
        """Training loss of a batch (module in train mode) and loggable parts."""

    def detect(
        self,
        points: Sequence[np.ndarray],
        score_thresh: float,
        nms: bool,
        nms_iou: float | Sequence[float],
        max_dets: int,
        scene_ids: Sequence[str] | None = None,
    ) -> list[Detections]:
        """Detections for each point cloud (eval mode, no grad); ``scene_ids`` name the clouds in
        error messages. An empty cloud raises InputError."""

    def save(self, path: Path, extra: Mapping | None = None) -> None: ...


# ---------------------------------------------------------------- registry

_REGISTRY: dict[str, type] = {}


def register_detector(name: str):
    """Class decorator: make ``cls`` available as ``get_detector(name)``."""

    def deco(cls):
        if name in _REGISTRY and _REGISTRY[name] is not cls:
            raise ConfigError(f"detector '{name}' is already registered by {_REGISTRY[name].__qualname__}")
        cls.name = name
        _REGISTRY[name] = cls
        return cls

    return deco


def _load_builtin() -> None:
    # Built-in detectors register themselves on import.
    import ss3dctl.detector.pillars  # noqa: F401


def get_detector(name: str) -> type:
    _load_builtin()
    try:
        return _REGISTRY[name]
    except KeyError:
        known = ", ".join(sorted(_REGISTRY)) or "none"
        raise ConfigError(f"unknown detector '{name}' (available: {known})") from None


def available_detectors() -> list[str]:
    _load_builtin()
    return sorted(_REGISTRY)


def build_detector(name: str, config=None, **overrides) -> "BaseDetector":
    """Instantiate detector ``name`` from a config dataclass, a dict, or defaults + ``overrides``."""
    cls = get_detector(name)
    if config is None:
        config = cls.config_class(**overrides) if overrides else cls.config_class()
    elif isinstance(config, Mapping):
        config = config_from_dict(cls.config_class, {**config, **overrides}, f"detector '{name}' config")
    elif overrides:
        config = dataclasses.replace(config, **overrides)
    if not isinstance(config, cls.config_class):
        raise ConfigError(f"detector '{name}' needs a {cls.config_class.__name__}, got {type(config).__name__}")
    return cls(config)


# ---------------------------------------------------------------- checkpoints


def save_checkpoint(path: Path, name: str, config, state_dict: Mapping[str, torch.Tensor], extra: Mapping | None = None) -> Path:
    """Write a detector checkpoint atomically (temp file + rename)."""
    path = Path(path)
    payload = {
        "format": CHECKPOINT_FORMAT,
        "format_version": CHECKPOINT_FORMAT_VERSION,
        "schema_version": SCHEMA_VERSION,
        "detector": name,
        "config": json.dumps(config_to_dict(config), sort_keys=True),
        "state_dict": {k: v.detach().cpu().clone() for k, v in state_dict.items()},
        "extra": json.dumps(dict(extra or {}), sort_keys=True, default=str),
    }
    atomic_torch_save(path, payload)
    return path


def atomic_torch_save(path: Path, payload) -> None:
    from ss3dctl.engine.files import atomic_path

    with atomic_path(path) as tmp:
        torch.save(payload, tmp)


def torch_load(path: Path):
    """``torch.load(weights_only=True)`` with one-line InputErrors."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such checkpoint file")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # unpickling errors come in many types
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise InputError(f"{path}: not a readable checkpoint ({first[:200]})") from None


@dataclass
class Checkpoint:
    path: Path
    detector: str
    config: dict
    state_dict: dict
    extra: dict = field(default_factory=dict)


def read_checkpoint(path: Path, detector: str | None = None) -> Checkpoint:
    """Read and check a detector checkpoint: format, schema version and (optionally) detector name."""
    path = Path(path)
    data = torch_load(path)
    if not isinstance(data, dict) or data.get("format") != CHECKPOINT_FORMAT:
        raise InputError(f"{path}: not an ss3dctl detector checkpoint")
    version = data.get("schema_version")
    if version != SCHEMA_VERSION:
        raise InputError(f"{path}: checkpoint has schema version {version}, this ss3dctl uses {SCHEMA_VERSION}")
    if data.get("format_version") != CHECKPOINT_FORMAT_VERSION:
        raise InputError(f"{path}: checkpoint format version {data.get('format_version')} is not {CHECKPOINT_FORMAT_VERSION}")
    name = data.get("detector")
    if detector is not None and name != detector:
        raise InputError(f"{path}: checkpoint is of detector '{name}', expected '{detector}'")
    try:
        config = json.loads(data["config"])
        extra = json.loads(data.get("extra") or "{}")
        state = dict(data["state_dict"])
    except (KeyError, TypeError, ValueError):
        raise InputError(f"{path}: checkpoint lacks or has unreadable config/state_dict") from None
    return Checkpoint(path=path, detector=name, config=config, state_dict=state, extra=extra)


def load_detector(path: Path, detector: str | None = None, **runtime) -> "BaseDetector":
    """Build the detector a checkpoint describes and load its weights.

    ``runtime`` overrides config fields that do not change the weights (e.g. ``precision``).
    """
    ckpt = read_checkpoint(path, detector)
    try:
        cls = get_detector(ckpt.detector)
    except ConfigError:
        raise InputError(f"{path}: checkpoint of unknown detector '{ckpt.detector}'") from None
    try:
        config = config_from_dict(cls.config_class, ckpt.config, f"{path}")
    except ConfigError as exc:
        raise InputError(str(exc)) from None
    runtime = {k: v for k, v in runtime.items() if v is not None}
    for key in runtime:
        if key not in cls.runtime_fields:
            raise ConfigError(f"'{key}' is not a runtime setting of detector '{ckpt.detector}'")
    if runtime:
        config = dataclasses.replace(config, **runtime)
    det = cls(config)
    det._load_state(ckpt.state_dict, path)
    det.extra = ckpt.extra
    det.model_id = model_id_of(path)
    return det


# ---------------------------------------------------------------- shared base class


class BaseDetector:
    """Shared parts: config checks and checkpoints (training and prediction loops live in fit.py / infer.py).

    Subclasses set ``config_class`` and build ``self.module`` in ``__init__``; they implement
    ``make_batch``, ``loss`` and ``detect``.
    """

    name: ClassVar[str] = "base"
    config_class: ClassVar[type] = object
    # Config fields that may differ between a checkpoint and the loading detector.
    runtime_fields: ClassVar[tuple[str, ...]] = ()

    def __init__(self, config):
        if not isinstance(config, self.config_class):
            raise ConfigError(f"detector '{self.name}' needs a {self.config_class.__name__}")
        self.config = config
        self.module: torch.nn.Module = torch.nn.Module()
        self.extra: dict = {}
        self.model_id: str = ""

    # -- where the weights live
    @property
    def device(self) -> str:
        """``cpu`` or ``cuda``; setting it moves ``module`` there (batches follow in the hooks)."""
        return getattr(self, "_device", "cpu")

    @device.setter
    def device(self, device: str) -> None:
        self.module.to(device)
        self._device = torch.device(device).type

    # -- checkpoints
    def identity(self) -> dict:
        """The config as dict without runtime fields (what must match to load weights)."""
        d = config_to_dict(self.config)
        for key in self.runtime_fields:
            d.pop(key, None)
        return d

    def save(self, path: Path, extra: Mapping | None = None) -> Path:
        return save_checkpoint(path, self.name, self.config, self.module.state_dict(), extra)

    def load(self, path: Path) -> "BaseDetector":
        """Load weights from ``path`` into this detector; InputError if the checkpoint is of another
        detector, config (runtime fields aside) or schema version."""
        ckpt = read_checkpoint(path)
        if ckpt.detector != self.name:
            raise InputError(f"{path}: checkpoint is of detector '{ckpt.detector}', not '{self.name}'")
        theirs = dict(ckpt.config)
        for key in self.runtime_fields:
            theirs.pop(key, None)
        mine = self.identity()
        if theirs != mine:
            diff = sorted(k for k in set(theirs) | set(mine) if theirs.get(k) != mine.get(k))
            raise InputError(f"{path}: checkpoint config differs from this detector's in {', '.join(diff)}")
        self._load_state(ckpt.state_dict, path)
        self.extra = ckpt.extra
        self.model_id = model_id_of(path)
        return self

    def _load_state(self, state: Mapping[str, torch.Tensor], path: Path) -> None:
        try:
            self.module.load_state_dict(state, strict=True)
        except RuntimeError as exc:
            first = (str(exc).strip().splitlines() or ["mismatch"])[0]
            raise InputError(f"{path}: weights do not fit detector '{self.name}' ({first[:200]})") from None

    # -- hooks
    def make_batch(self, samples: Sequence[Sample]) -> Any:  # pragma: no cover - abstract
        raise NotImplementedError

    def loss(self, batch: Any) -> tuple[torch.Tensor, dict[str, float]]:  # pragma: no cover - abstract
        raise NotImplementedError

    def detect(self, points, score_thresh, nms, nms_iou, max_dets, scene_ids=None) -> list[Detections]:  # pragma: no cover
        raise NotImplementedError

    def autocast(self):
        """Context manager for the forward pass (e.g. bf16 autocast); default: none."""
        import contextlib

        return contextlib.nullcontext()

    @property
    def point_range(self) -> tuple[float, float, float, float, float, float] | None:
        """``(x_min, y_min, z_min, x_max, y_max, z_max)`` the detector sees, if it has one."""
        return None
