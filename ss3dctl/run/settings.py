"""The loop's settings, in one place: every setting of ``ss3dctl loop`` and of ``make rounds``.

Each :class:`Setting` has its config-file key, its make variable, its type, its default, one line of
help and its group. Where a library config holds the default (MineConfig, GuardConfig, SamplingConfig,
ROUND_TRAINING, TrainConfig, BackgroundConfig, ComposeConfig, SparsifyConfig, StreamConfig, ...) the
setting reads it from there (:class:`Ref`, through :func:`ss3dctl.configs.config_value`, as the CLI's
``ConfigDefault`` does), so the loop and the step commands cannot disagree. A preset is one more layer
of defaults (:data:`PRESETS`; ``paper`` runs Algorithms 1-3 as the paper writes them).

The make side reads this module too: the checkout's Makefile includes the output of ``ss3dctl loop
--print-config --format make`` (``?=`` lines, remade when a module they are read from changes), and
``ss3dctl loop`` passes every resolved setting to the packaged make rules (ss3dctl.run.loop).

Values come typed from a TOML/YAML file or as text (``--set KEY=VALUE``, make); :func:`coerce` turns
either into the setting's type or raises one ConfigError line naming the key.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

from ss3dctl.configs import config_value
from ss3dctl.errors import ConfigError

GROUPS = ("run", "data", "engine", "sparsify", "detector", "mining", "background", "temporal", "training", "curate", "stream")
SYNTH = re.compile(r"^synth:(\d+)$")
_TRUE, _FALSE = ("1", "true", "yes", "on"), ("0", "false", "no", "off")


@dataclass(frozen=True)
class Ref:
    """A default held by a library config: ``Ref("ss3dctl.steps.mine:MineConfig", "min_score")``."""

    target: str
    field: str | None = None
    key: str | None = None

    def value(self):
        return config_value(self.target, self.field, self.key)

    def module(self) -> str:
        return self.target.split(":")[0]


@dataclass(frozen=True)
class InRun:
    """A default inside the run folder (``RUN/sparse``): make writes it as ``$(RUN)/sparse``."""

    name: str


@dataclass(frozen=True)
class Setting:
    key: str  # the config-file key (and --set KEY)
    var: str  # the make variable
    type: type  # int, float, bool or str
    default: object  # a value, a Ref or an InRun
    help: str
    group: str
    choices: tuple[str, ...] | Ref = ()
    minimum: float | None = None
    maximum: float | None = None
    runtime: bool = False  # where a run runs, not what it computes: may change between calls of one run
    dataset: bool = False  # a dataset folder, or synth:N
    path: bool = False  # a folder (recorded as an absolute path)

    def default_value(self):
        if isinstance(self.default, Ref):
            return self.default.value()
        return self.default

    def choice_values(self) -> tuple[str, ...]:
        if isinstance(self.choices, Ref):
            return tuple(str(c.value) if hasattr(c, "value") else str(c) for c in self.choices.value())
        return self.choices


def _s(key, var, type_, default, help_, group, **kw) -> Setting:
    return Setting(key, var, type_, default, help_, group, **kw)


_MINE, _GUARDS, _BACKGROUND = "ss3dctl.steps.mine:MineConfig", "ss3dctl.mining.guards:GuardConfig", "ss3dctl.steps.break_background:BackgroundConfig"
_SAMPLING, _PRETRAIN, _TRAIN = "ss3dctl.mining.gt_sampling:SamplingConfig", "ss3dctl.detector.fit:TrainConfig", "ss3dctl.steps.train:ROUND_TRAINING"
_SPARSIFY, _STREAM, _EXECUTOR = "ss3dctl.steps.sparsify:SparsifyConfig", "ss3dctl.run.stream:StreamConfig", "ss3dctl.engine.executor:ExecutorConfig"
_REFINE = "ss3dctl.steps.refine_temporal:RefineConfig"

SETTINGS: tuple[Setting, ...] = (
    # run
    _s("preset", "PRESET", str, "default", "default: this project's loop; paper: Algorithms 1-3 as the paper writes them (other settings still override)",
       "run", choices=("default", "paper")),
    _s("run", "RUN", str, "runs/default", "the run folder: RUN/sparse, RUN/round-00 (pretraining), RUN/round-01 ..., RUN/report", "run", path=True),
    # data
    _s("data", "DATA", str, "synth:200", "the fully annotated training dataset (a folder made by ingest or synth; its truth is hidden by "
       "sparsify), or synth:N: N synthetic scenes made in SYNTH_DIR/train", "data", dataset=True),
    _s("val", "VAL", str, "synth:100", "the validation dataset (AP only): a folder, or synth:N made in SYNTH_DIR/val", "data", dataset=True),
    _s("synth_dir", "SYNTH_DIR", str, InRun("data"), "where synth:N datasets are made (train/ and val/ inside it)", "data", path=True),
    _s("data_seed", "DATA_SEED", int, 1, "synth seed of the training scenes", "data"),
    _s("val_seed", "VAL_SEED", int, 2, "synth seed of the validation scenes", "data"),
    _s("synth_fov", "SYNTH_FOV", float, 180.0, "synthetic sweeps' azimuth field of view in degrees (the built-in detector looks forward, "
       "x in [0, 70.4]: the front half is all it sees)", "data", minimum=1, maximum=360),
    _s("world", "WORLD", str, "kind", "the synthetic world: kind (the original), street (ignored vans/trucks/buses, parked rows, "
       "unlabeled bicycles and clutter, far objects, crowds), yard (a second world: other clutter, a 32-beam sensor, denser) or "
       "yard-crowded (20-40 objects a scene)", "data", choices=Ref("ss3dctl.datasets.world:WORLDS")),
    # engine
    _s("workers", "WORKERS", int, Ref(_EXECUTOR, "workers"), "local worker processes of the sharded steps (each gets cores/N threads)",
       "engine", minimum=1, runtime=True),
    _s("executor", "EXECUTOR", str, Ref(_EXECUTOR, "kind"), "local, or ray (pip install 'ss3dctl[ray]')", "engine", choices=("local", "ray"),
       runtime=True),
    _s("ray_address", "RAY_ADDRESS", str, "", "Ray cluster to join (empty: a local Ray starts)", "engine", runtime=True),
    _s("device", "DEVICE", str, Ref(_PRETRAIN, "device"), "where pretrain, train and predict run: auto (CUDA when torch sees one), cpu, cuda",
       "engine", choices=("auto", "cpu", "cuda"), runtime=True),
    # sparsify
    _s("sparse", "SPARSE", str, InRun("sparse"), "the sparse split (sparsify's output; an existing one is shared, not remade)", "sparsify", path=True),
    _s("per_scene", "PER_SCENE", int, Ref(_SPARSIFY, "per_scene"), "boxes kept per labeled scene", "sparsify", minimum=1),
    _s("strategy", "STRATEGY", str, Ref(_SPARSIFY, "strategy"), "which boxes sparsify keeps", "sparsify",
       choices=Ref("ss3dctl.steps.sparsify:STRATEGIES")),
    _s("labeled_fraction", "LABELED_FRACTION", float, Ref(_SPARSIFY, "labeled_fraction"), "share of scenes that keep boxes (the rest: unlabeled)",
       "sparsify", minimum=0, maximum=1),
    _s("noise_ratio", "NOISE_RATIO", float, Ref(_SPARSIFY, "noise_ratio"), "share of kept boxes perturbed to IoU 0.45-0.55", "sparsify",
       minimum=0, maximum=1),
    _s("sparse_seed", "SPARSE_SEED", int, Ref(_SPARSIFY, "seed"), "sparsify's seed", "sparsify"),
    _s("run_seed", "RUN_SEED", int, 0, "the run's own randomness: pretraining's weights and order, each round's augmented pass, "
       "compose's variants and training (round t uses seed t + 1000 * RUN_SEED; the data and the sparse split keep their own "
       "seeds, so two runs differing only here measure run-to-run noise)", "run", minimum=0),
    # detector
    _s("rounds", "T", int, 10, "SS3D++ rounds T (the paper's KITTI schedule: 10)", "detector", minimum=1),
    _s("size", "SIZE", str, Ref(_PRETRAIN, "size"), "size of the built-in pillar detector", "detector", choices=("micro", "tiny", "small")),
    _s("pretrain_epochs", "PRETRAIN_EPOCHS", int, Ref(_PRETRAIN, "epochs"), "pretraining epochs on the sparse split", "detector", minimum=1),
    _s("train_epochs", "TRAIN_EPOCHS", int, Ref(_TRAIN, "epochs"), "training epochs of each round", "detector", minimum=1),
    _s("batch", "BATCH", int, Ref(_PRETRAIN, "batch_size"), "batch size of pretrain and train", "detector", minimum=1),
    _s("pretrain_lr", "PRETRAIN_LR", float, Ref(_PRETRAIN, "lr"), "pretraining learning rate", "detector", minimum=0),
    _s("train_lr", "TRAIN_LR", float, Ref(_TRAIN, "lr"), "a round's learning rate", "detector", minimum=0),
    _s("ema", "EMA", float, Ref(_TRAIN, "ema_alpha"), "the teacher's EMA coefficient alpha (a round trains ~1000 steps: 0.99 is a "
       "~100-step window)", "detector", minimum=0, maximum=1),
    _s("kernels", "KERNELS", str, "", "alternative CPU kernels of the pillar detector for pretrain and train, the same arithmetic up to "
       "rounding (bench/train_cost.py measures them): e.g. \"gemm-wgrad sparse-first-conv\"; empty: none", "detector"),
    _s("eval_model", "EVAL_MODEL", str, "teacher", "which detector each round's eval scores on VAL: the EMA teacher (the one the round hands "
       "on) or the student", "detector", choices=("teacher", "student")),
    _s("detector", "DETECTOR", str, "builtin", "the detector in the loop: builtin (ss3dctl's pillar detector), or external: every "
       "round's training and prediction passes run train_cmd and predict_cmd through KITTI roots under RUN/kitti", "detector",
       choices=("builtin", "external")),
    _s("train_cmd", "TRAIN_CMD", str, "", "DETECTOR=external: TRAIN_CMD ROOT INIT OUT trains on a KITTI root (empty: the built-in "
       "detector behind the contract, ss3dctl/adapters/builtin.py)", "detector"),
    _s("predict_cmd", "PREDICT_CMD", str, "", "DETECTOR=external: PREDICT_CMD CHECKPOINT ROOT OUT writes KITTI result files "
       "(empty: the built-in detector behind the contract)", "detector"),
    _s("external_fov", "EXTERNAL_FOV", str, Ref("ss3dctl.detector.external:ExternalConfig", "fov"), "DETECTOR=external: training "
       "labels of every box (all), or only those in the camera image (camera: a detector that crops its points to it)", "detector",
       choices=Ref("ss3dctl.detector.external:FOV_CHOICES")),
    # mining (Algorithm 2)
    _s("score_thresh", "SCORE_THRESH", float, Ref("ss3dctl.detector.infer:PredictConfig", "score_thresh"),
       "predict's score threshold (the plain and augmented passes, and eval)", "mining", minimum=0, maximum=1),
    _s("mine", "MINE", bool, True, "mine at all (false: the bank stays the sparse annotations, the \"RBMM only\" ablation)", "mining"),
    _s("mine_min_score", "MINE_MIN_SCORE", float, Ref(_MINE, "min_score"), "mine's candidates need at least this score", "mining",
       minimum=0, maximum=1),
    _s("d0_min_score", "D0_MIN_SCORE", float, Ref("ss3dctl.steps.init_density:MIN_SCORE"),
       "init-density averages d0 over the pretrained detector's boxes scoring at least this (0: every box)", "mining", minimum=0, maximum=1),
    _s("max_cls_loss", "MAX_CLS_LOSS", float, Ref(_MINE, "max_cls_loss"), "cap on DLF's adaptive lambda_u (-ln 0.5: a mined box scores >= "
       "~0.5); inf: no cap", "mining", minimum=0),
    _s("max_reg_loss", "MAX_REG_LOSS", float, Ref(_MINE, "max_reg_loss"), "cap on DCS's adaptive lambda_v (0.5: paired IoU >= 0.5); inf: "
       "no cap", "mining", minimum=0),
    _s("down_fraction", "DOWN_FRACTION", float, Ref(_MINE, "down_fraction"), "the density curriculum falls from d0 to d_min over rounds "
       "0..T_down, T_down = this share of T (the paper: 4/5)", "mining", minimum=0, maximum=1),
    _s("d_min_car", "D_MIN_CAR", float, Ref("ss3dctl.mining.curriculum:DEFAULT_D_MIN", key="Car"), "d_min of Car (points in the box)",
       "mining", minimum=0),
    _s("d_min_pedestrian", "D_MIN_PEDESTRIAN", float, Ref("ss3dctl.mining.curriculum:DEFAULT_D_MIN", key="Pedestrian"),
       "d_min of Pedestrian", "mining", minimum=0),
    _s("d_min_cyclist", "D_MIN_CYCLIST", float, Ref("ss3dctl.mining.curriculum:DEFAULT_D_MIN", key="Cyclist"), "d_min of Cyclist",
       "mining", minimum=0),
    _s("revise", "REVISE", bool, Ref(_MINE, "revise"), "bank self-correction: each mining round re-checks every mined instance with its "
       "teacher and retires those it no longer supports", "mining"),
    _s("revise_iou", "REVISE_IOU", float, Ref(_MINE, "revise_iou"), "3D IoU at which a same-class candidate supports a bank instance",
       "mining", minimum=0, maximum=1),
    _s("retire_after", "RETIRE_AFTER", int, Ref(_MINE, "retire_after"), "retire a mined instance once this many rounds running have not "
       "supported it", "mining", minimum=1),
    _s("fuse_twin", "FUSE_TWIN", bool, Ref(_MINE, "fuse_twin"), "mine the mean of each candidate's box and its augmented twin mapped "
       "back instead of the plain box", "mining"),
    _s("clutter_guard", "CLUTTER_GUARD", bool, Ref(_GUARDS, "use_clutter_guard"), "reject candidates far from the size, "
       "height-above-ground and point-spread priors of their class's annotated instances", "mining"),
    _s("teacher_guard", "TEACHER_GUARD", bool, Ref(_GUARDS, "use_teacher_guard"), "skip a class in a round whose teacher does not "
       "reproduce its annotated boxes", "mining"),
    _s("mine_flags", "MINE_FLAGS", str, "", "more mine options, e.g. --no-dlf, --no-dcs, --no-dcf, --teacher-guard-score 0.5", "mining"),
    # background (Algorithm 3)
    _s("tau_low", "TAU_LOW", float, Ref("ss3dctl.steps.break_background:TAU_LOW"), "break-background deletes the points of every no-NMS "
       "prediction scoring at least this", "background", minimum=0, maximum=1),
    _s("margin", "MARGIN", float, Ref(_BACKGROUND, "margin"), "metres added around each predicted box before deleting its points",
       "background", minimum=0),
    _s("break_flags", "BREAK_FLAGS", str, "", "more break-background options, e.g. --keep-points (the \"CMIM only\" ablation)", "background"),
    # temporal
    _s("temporal", "TEMPORAL", bool, False, "refine each round's mined bank along the sequences (refine-temporal, the paper's appendix)",
       "temporal"),
    _s("motion", "MOTION", str, Ref(_REFINE, "motion"), "refine-temporal: linear also puts each pseudo instance on its track's "
       "constant-velocity fit; none is the paper's algorithm", "temporal", choices=Ref("ss3dctl.steps.refine_temporal:MOTIONS")),
    _s("refine_flags", "REFINE_FLAGS", str, "", "more refine-temporal options, e.g. --size-from median", "temporal"),
    # training (Algorithm 1, lines 10-14)
    _s("train_source", "TRAIN_SOURCE", str, Ref("ss3dctl.steps.train:ROUND_INPUT", "source"), "what a round trains on: composed "
       "(compose's variants), broken+bank (the broken scenes, GT-sampled from the bank at every step), or both", "training",
       choices=Ref("ss3dctl.run.layout:TrainSource")),
    _s("variants", "VARIANTS", int, Ref("ss3dctl.steps.compose:ComposeConfig", "variants"), "composed scenes per broken scene", "training",
       minimum=1),
    _s("min_points", "MIN_POINTS", int, Ref(_SAMPLING, "min_points"), "GT-sampled instances need this many points", "training", minimum=0),
    _s("cars", "CARS", int, Ref(_SAMPLING, "targets", "Car"), "Cars wanted per scene after GT-sampling", "training", minimum=0),
    _s("pedestrians", "PEDESTRIANS", int, Ref(_SAMPLING, "targets", "Pedestrian"), "Pedestrians wanted per scene", "training", minimum=0),
    _s("cyclists", "CYCLISTS", int, Ref(_SAMPLING, "targets", "Cyclist"), "Cyclists wanted per scene", "training", minimum=0),
    # curate (make curate: the last step of make rounds)
    _s("curate_round", "CURATE_ROUND", str, "", "the round whose bank curate puts back onto the scenes (empty: the run's last finished "
       "round)", "curate"),
    _s("harvest_score", "HARVEST_SCORE", str, "", "curate also adds the final teacher's predictions scoring at least this that overlap no "
       "kept box (source harvested: recall bought with precision); empty: no harvest", "curate"),
    # stream (make stream, --target stream)
    _s("stream_run", "STREAM_RUN", str, "runs/stream", "the stream's folder: data/, sparse/, offline/ and stream/", "stream", path=True),
    _s("stream_initial", "STREAM_INITIAL", int, Ref(_STREAM, "initial"), "labeled scenes the stream starts from", "stream", minimum=1),
    _s("stream_batch", "STREAM_BATCH", int, Ref(_STREAM, "batch_size"), "unlabeled scenes per batch", "stream", minimum=1),
    _s("stream_memory", "STREAM_MEMORY", int, Ref(_STREAM, "memory"), "scenes the memory keeps between batches", "stream", minimum=1),
    _s("stream_rounds", "STREAM_ROUNDS", int, Ref(_STREAM, "rounds"), "SS3D++ rounds per batch", "stream", minimum=1),
    _s("stream_initial_rounds", "STREAM_INITIAL_ROUNDS", int, Ref(_STREAM, "initial_rounds"), "rounds of the initial stage", "stream",
       minimum=0),
    _s("stream_seed", "STREAM_SEED", int, Ref(_STREAM, "seed"), "the memory's draws", "stream"),
    _s("stream_batches", "STREAM_BATCHES", int, 10, "batches of unlabeled scenes the stream's data holds", "stream", minimum=1),
    _s("stream_offline_rounds", "STREAM_OFFLINE_ROUNDS", int, 3, "T of the offline run on the same scenes (make stream-offline)", "stream",
       minimum=1),
)

BY_KEY: dict[str, Setting] = {s.key: s for s in SETTINGS}
_NAMES: dict[str, Setting] = {**{s.key: s for s in SETTINGS}, **{s.var.lower(): s for s in SETTINGS}}

# Presets: more defaults, over the settings' own. "paper" is Algorithms 1-3 exactly as the paper
# writes them: every addition of this project that the paper has no counterpart for is off, and
# every threshold it gives is its value. Everything else stays the default.
PRESETS: dict[str, dict[str, object]] = {
    "default": {},
    "paper": {
        "max_cls_loss": math.inf,  # DLF's lambda_u is the histogram breakpoint, uncapped
        "max_reg_loss": math.inf,  # DCS's lambda_v likewise
        "revise": False,  # the bank only grows (Algorithm 2, line 7)
        "clutter_guard": False,
        "teacher_guard": False,
        "fuse_twin": False,  # the pseudo instance is the teacher's prediction (Eq. pseudo)
        "d0_min_score": 0.0,  # Eq. (con:init): every box the pretrained detector outputs
        "tau_low": 0.01,  # "We set the low score threshold tau_l as 0.01"
        "margin": 0.0,  # Algorithm 3 deletes the points of the predicted boxes themselves
        "train_source": "broken+bank",  # Algorithm 1, lines 10-12: scene generation inside the training loop
        "motion": "none",  # the appendix's Algorithm "refine" aligns sizes only
    },
}


def lookup(name: str, where: str) -> Setting:
    """The setting named by a config key or its make variable (any case); unknown: one line."""
    setting = _NAMES.get(str(name).lower())
    if setting is None:
        import difflib

        close = difflib.get_close_matches(str(name).lower(), list(_NAMES), n=1)
        hint = f" (did you mean '{_NAMES[close[0]].key}'?)" if close else " (ss3dctl loop --print-config lists them)"
        raise ConfigError(f"{where}: unknown setting '{name}'{hint}")
    return setting


def coerce(setting: Setting, value, where: str):
    """``value`` (typed, from a file, or text, from --set or make) as ``setting``'s type, checked."""
    name = f"{where}: {setting.key}"
    text = isinstance(value, str)
    if setting.type is bool:
        if isinstance(value, bool):
            out = value
        elif text and value.strip().lower() in _TRUE + _FALSE:
            out = value.strip().lower() in _TRUE
        else:
            raise ConfigError(f"{name} must be true or false (1 or 0), got {value!r}")
    elif setting.type is int:
        if isinstance(value, int) and not isinstance(value, bool):
            out = value
        elif text and re.fullmatch(r"\s*[+-]?\d+\s*", value):
            out = int(value)
        else:
            raise ConfigError(f"{name} must be an integer, got {value!r}")
    elif setting.type is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            out = float(value)
        else:
            try:
                out = float(value) if text else None
            except ValueError:
                out = None
            if out is None or math.isnan(out):
                raise ConfigError(f"{name} must be a number, got {value!r}")
    else:
        if not text:
            raise ConfigError(f"{name} must be a string, got {value!r}")
        out = value
    choices = setting.choice_values()
    if choices and out not in choices:
        raise ConfigError(f"{name} must be one of {', '.join(choices)}, got {out!r}")
    if setting.minimum is not None and out < setting.minimum or setting.maximum is not None and out > setting.maximum:
        bounds = f">= {setting.minimum:g}" if setting.maximum is None else f"in [{setting.minimum:g}, {setting.maximum:g}]"
        raise ConfigError(f"{name} must be {bounds}, got {out!r}")
    if setting.dataset:
        m = SYNTH.match(out)
        if out.startswith("synth:") and (m is None or int(m.group(1)) < 1):
            raise ConfigError(f"{name}: {out!r} is not synth:N with N >= 1 scenes")
        if not out:
            raise ConfigError(f"{name} must be a dataset folder or synth:N")
    if setting.path and not out and not isinstance(setting.default, InRun):
        raise ConfigError(f"{name} must be a folder")
    return out


def synth_count(value: str) -> int | None:
    """N of a dataset setting's ``synth:N``; None for a folder."""
    m = SYNTH.match(str(value))
    return int(m.group(1)) if m else None


def defaults(preset: str = "default") -> dict[str, object]:
    """Every setting's default under ``preset`` (InRun defaults left as they are)."""
    if preset not in PRESETS:
        raise ConfigError(f"preset must be one of {', '.join(PRESETS)}, got {preset!r}")
    return {**{s.key: s.default_value() for s in SETTINGS}, **PRESETS[preset]}


def in_run(value, run: str) -> str:
    """A value with an InRun default placed in ``run``; any other value as it is."""
    return str(Path(run) / value.name) if isinstance(value, InRun) else value


def make_text(value) -> str:
    """A typed value as make and the step commands read it (bools as 1/0, inf as inf)."""
    if isinstance(value, bool):
        return "1" if value else "0"
    if isinstance(value, float):
        return "inf" if math.isinf(value) and value > 0 else repr(value)
    if isinstance(value, InRun):
        return f"$(RUN)/{value.name}"
    return str(value)


def source_modules() -> list[str]:
    """The modules the defaults are read from (what a generated make defaults file depends on)."""
    mods = {__name__}
    for s in SETTINGS:
        for ref in (s.default, s.choices):
            if isinstance(ref, Ref):
                mods.add(ref.module())
    return sorted(mods)
