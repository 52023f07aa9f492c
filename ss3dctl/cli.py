"""The ``ss3dctl`` command line: one thin function per step over the library.

click is imported only here, and library modules are imported inside each command so that
``ss3dctl --help`` starts fast (no numba, torch or pyarrow at start-up).
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import sys
from pathlib import Path

import click

from ss3dctl import __version__

CONTEXT = {"help_option_names": ["-h", "--help"], "max_content_width": 100}


class StepFailed(click.ClickException):
    """A library error shown as one line, exit code 2."""

    exit_code = 2

    def show(self, file=None) -> None:
        click.echo(f"error: {self.format_message()}", err=True)


def reports_errors(fn):
    """Turn every failure into one clear line and exit code 2: a command never prints a traceback,
    and never exits 0 after one. SS3DCTL_TRACEBACK=1 re-raises unexpected errors (for debugging)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        from ss3dctl.errors import SS3DError

        try:
            return fn(*args, **kwargs)
        except (click.ClickException, click.exceptions.Exit, click.Abort):
            raise
        except SS3DError as exc:
            raise StepFailed(str(exc)) from None
        except OSError as exc:
            where = f"{exc.filename}: " if getattr(exc, "filename", None) else ""
            raise StepFailed(f"{where}{exc.strerror or exc}") from None
        except ImportError as exc:
            raise StepFailed(f"a dependency is missing ({exc}); reinstall with `make install`") from None
        except Exception as exc:
            import os
            import traceback

            if os.environ.get("SS3DCTL_TRACEBACK") == "1":
                raise
            frame = traceback.extract_tb(exc.__traceback__)[-1]
            text = (str(exc).strip().splitlines() or [""])[0][:300]
            raise StepFailed(f"unexpected {type(exc).__name__} at {Path(frame.filename).name}:{frame.lineno}: {text} "
                             "(SS3DCTL_TRACEBACK=1 shows the traceback)") from None

    return wrapper


class ConfigDefault:
    """A click default read from a library config (a dataclass, or a typed instance of one) when
    click needs it, so the library stays the one place for each default and ``ss3dctl --help``
    imports no torch. ``ConfigDefault("ss3dctl.steps.train:ROUND_TRAINING", "epochs")``; without a
    field, the module constant itself; with ``key``, that entry of the field's (key, value) pairs."""

    def __init__(self, target: str, field: str | None = None, key: str | None = None):
        self.target, self.field, self.key = target, field, key

    def __call__(self):
        import importlib

        module, name = self.target.split(":")
        value = getattr(importlib.import_module(module), name)
        value = value if self.field is None else getattr(value, self.field)
        value = value if self.key is None else dict(value)[self.key]
        return value.value if isinstance(value, enum.Enum) else value  # click compares a Choice default by its value

    def __str__(self) -> str:  # what --help shows
        return str(self())


def quiet_option(fn):
    def set_quiet(ctx, param, value):
        if value:
            from ss3dctl.progress import set_quiet as _set

            _set(True)
        return value

    return click.option("--quiet", "-q", is_flag=True, expose_value=False, callback=set_quiet, is_eager=True, help="No progress bars.")(fn)


def engine_options(fn):
    """The step engine's options (every sharded step), passed on as ``executor`` (an ExecutorConfig)
    and ``force``. Goes below ``reports_errors`` so a bad combination is one line, exit 2."""
    options = [
        click.option("--workers", type=click.IntRange(1, 256), default=1, show_default=True,
                     help="Local worker processes; each gets cores/N torch, numba and BLAS threads."),
        click.option("--executor", "executor_kind", type=click.Choice(["local", "ray"]), default="local", show_default=True,
                     help="Run shards here, or as Ray tasks (pip install -e '.[ray]')."),
        click.option("--ray-address", default=None, help="Ray cluster to join (default: start a local Ray)."),
        click.option("--rank", type=click.IntRange(0), default=0, show_default=True, help="Run only shards[rank::world-size]."),
        click.option("--world-size", type=click.IntRange(1), default=1, show_default=True,
                     help="Machines sharing this step; it finalizes in the run that finds every shard present."),
        click.option("--force", is_flag=True, help="Replace an --out that holds files this step did not make."),
    ]

    @functools.wraps(fn)
    def wrapper(*args, workers, executor_kind, ray_address, rank, world_size, **kwargs):
        from ss3dctl.executor import ExecutorConfig

        kwargs["executor"] = ExecutorConfig(workers=workers, kind=executor_kind, ray_address=ray_address, rank=rank, world_size=world_size)
        return fn(*args, **kwargs)

    for option in reversed(options):
        wrapper = option(wrapper)
    return wrapper


def finished(summary: dict) -> bool:
    """False, after saying which shards other ranks still owe, when the step could not finalize yet."""
    if summary.get("finalized", True):
        return True
    missing = summary["missing"]
    shown = ", ".join(missing[:4]) + (", ..." if len(missing) > 4 else "")
    click.echo(f"rank {summary['rank']} of {summary['world_size']}: wrote {summary['shards_written']} shard(s), reused "
               f"{summary['shards_reused']}; {len(missing)} of {summary['shards']} still missing ({shown}); "
               "the step finalizes in the run that finds every shard present")
    return False


def print_summary(summary: dict, keys: list[str] | None = None) -> None:
    shown = {k: summary[k] for k in (keys or summary.keys()) if k in summary}
    for key, value in shown.items():
        if isinstance(value, dict):
            value = ", ".join(f"{k}={v}" for k, v in value.items())
        elif isinstance(value, float):
            value = f"{value:.4g}"
        click.echo(f"  {key}: {value}")


@click.group(context_settings=CONTEXT)
@click.version_option(__version__, "--version", "-V", prog_name="ss3dctl")
@quiet_option
def main() -> None:
    """ss3dctl: curate a one-box-per-scene LiDAR dataset into fully-annotated training scenes (SS3D++).

    Steps read and write Parquet shards: ingest/synth -> sparsify -> pretrain -> rounds of
    predict -> mine -> break-background -> compose -> train; eval and report measure the result.
    """


# ------------------------------------------------------------------ data


@main.group(context_settings=CONTEXT)
def ingest() -> None:
    """Convert a public dataset into ss3dctl tables (DIR/scenes, DIR/boxes)."""


@ingest.command("kitti", context_settings=CONTEXT)
@click.argument("root", type=click.Path(path_type=Path))
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Output dataset folder.")
@click.option("--split", type=click.Path(path_type=Path), help="File of frame ids, one per line (default: every frame).")
@click.option("--per-shard", type=click.IntRange(1), default=32, show_default=True, help="Scenes per shard.")
@quiet_option
@reports_errors
@engine_options
def ingest_kitti_cmd(root, out, split, per_shard, executor, force):
    """Ingest a KITTI object ROOT (training/{velodyne|velodyne_reduced,label_2,calib})."""
    from ss3dctl.datasets.kitti import ingest_kitti

    summary = ingest_kitti(root, out, split=split, per_shard=per_shard, executor=executor, force=force)
    if not finished(summary):
        return
    click.echo(f"ingested KITTI into {out}")
    print_summary(summary)


@ingest.command("av2", context_settings=CONTEXT)
@click.argument("root", type=click.Path(path_type=Path))
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Output dataset folder.")
@click.option("--per-shard", type=click.IntRange(1), default=32, show_default=True, help="Scenes per shard.")
@quiet_option
@reports_errors
@engine_options
def ingest_av2_cmd(root, out, per_shard, executor, force):
    """Ingest Argoverse 2 sensor logs: ROOT/<log>/{lidar/<ts>.bin, labels/<ts>.json, poses.json}."""
    from ss3dctl.datasets.av2 import ingest_av2

    summary = ingest_av2(root, out, per_shard=per_shard, executor=executor, force=force)
    if not finished(summary):
        return
    click.echo(f"ingested Argoverse 2 into {out}")
    print_summary(summary)


@main.command(context_settings=CONTEXT)
@click.option("--scenes", type=click.IntRange(1), default=100, show_default=True, help="Number of scenes.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Output dataset folder.")
@click.option("--frames-per-sequence", type=click.IntRange(1), default=5, show_default=True)
@click.option("--azimuth-fov", type=click.FloatRange(1, 360), default=360.0, show_default=True,
              help="Horizontal field of view in degrees, centred on +x (180 = the front half).")
@click.option("--per-shard", type=click.IntRange(1), default=32, show_default=True, help="Scenes per shard.")
@click.option("--world", type=click.Choice(["kind", "street"]), default="kind", show_default=True,
              help="kind = the original world; street = the harder one (ignored vans/trucks/buses, parked rows, "
                   "unlabeled bicycles and pedestrian-sized clutter, far objects, crowded scenes).")
@quiet_option
@reports_errors
@engine_options
def synth(scenes, seed, out, frames_per_sequence, azimuth_fov, per_shard, world, executor, force):
    """Generate synthetic LiDAR scenes with full ground truth (ray-cast, 64 beams)."""
    from ss3dctl.datasets.synth import SynthConfig, synthesize
    from ss3dctl.datasets.world import world_named

    config = SynthConfig(scenes=scenes, seed=seed, frames_per_sequence=frames_per_sequence, azimuth_fov_deg=azimuth_fov,
                         scenes_per_shard=per_shard, world=world_named(world))
    summary = synthesize(out, config, executor=executor, force=force)
    if not finished(summary):
        return
    click.echo(f"synthesised {scenes} scenes into {out}")
    print_summary(summary)


@main.command(context_settings=CONTEXT)
@click.argument("in_dir", type=click.Path(path_type=Path))
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Output (sparse) dataset folder.")
@click.option("--per-scene", type=int, default=ConfigDefault("ss3dctl.steps.sparsify:SparsifyConfig", "per_scene"), show_default=True, help="Boxes kept per labeled scene (K).")
@click.option("--strategy", type=click.Choice(["random", "easy", "hard"]), default=ConfigDefault("ss3dctl.steps.sparsify:SparsifyConfig", "strategy"), show_default=True)
@click.option("--labeled-fraction", type=float, default=ConfigDefault("ss3dctl.steps.sparsify:SparsifyConfig", "labeled_fraction"), show_default=True, help="Share of scenes that keep boxes.")
@click.option("--noise-ratio", type=float, default=ConfigDefault("ss3dctl.steps.sparsify:SparsifyConfig", "noise_ratio"), show_default=True, help="Share of kept boxes perturbed to IoU 0.45-0.55.")
@click.option("--seed", type=int, default=0, show_default=True)
@quiet_option
@reports_errors
@engine_options
def sparsify(in_dir, out, per_scene, strategy, labeled_fraction, noise_ratio, seed, executor, force):
    """Keep K boxes per scene (the sparse split), write the initial instance bank and cost report."""
    from ss3dctl.steps.sparsify import SparsifyConfig, sparsify as run

    config = SparsifyConfig(per_scene=per_scene, strategy=strategy, labeled_fraction=labeled_fraction, noise_ratio=noise_ratio, seed=seed)
    summary = run(in_dir, out, config, executor=executor, force=force)
    if not finished(summary):
        return
    click.echo(f"sparse split in {out}: kept {summary['kept_total']} of {summary['class_boxes_total']} boxes "
               f"(annotation cost {100 * summary['annotation_cost']:.1f}%)")
    print_summary(summary, ["scenes", "labeled_scenes", "unlabeled_scenes", "kept", "dropped", "perturbed", "shards_skipped"])


@main.command(context_settings=CONTEXT)
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--scene", "scene_id", help="Scene id (default: the first scene).")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Output file: .png (BEV) or .glb/.ply (3D).")
@click.option("--table", "tables", multiple=True, default=("boxes",), show_default=True, help="Box tables to draw (repeatable).")
@quiet_option
@reports_errors
def view(dataset, scene_id, out, tables):
    """Draw one scene with its boxes: a BEV PNG, or a GLB/PLY to open in a 3D viewer."""
    from ss3dctl.views import view_scene

    path = view_scene(dataset, out, scene_id=scene_id, tables=tables)
    click.echo(f"wrote {path}")


@main.command("schemas", context_settings=CONTEXT)
@click.option("--out", type=click.Path(path_type=Path), default=Path("schemas"), show_default=True)
@reports_errors
def schemas_cmd(out):
    """Write the Arrow schema of every table as JSON (the machine-readable data contract)."""
    from ss3dctl.tables.common import schema_as_json
    from ss3dctl.tables.registry import TABLES

    out.mkdir(parents=True, exist_ok=True)
    for name in TABLES:
        (out / f"{name}.schema.json").write_text(schema_as_json(name) + "\n")
    click.echo(f"wrote {len(TABLES)} schemas to {out}")


# ------------------------------------------------------------------ detector

_PRETRAIN = "ss3dctl.detector.fit:TrainConfig"  # pretrain's defaults
_TRAIN = "ss3dctl.steps.train:ROUND_TRAINING"  # a round's training defaults
_ROUND_INPUT = "ss3dctl.steps.train:ROUND_INPUT"  # what a round trains on
_SAMPLING = "ss3dctl.gt_sampling:SamplingConfig"  # compose's GT-sampling defaults


@main.command(context_settings=CONTEXT)
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Run folder (student.pt, teacher.pt, logs).")
@click.option("--epochs", type=click.IntRange(1), default=ConfigDefault(_PRETRAIN, "epochs"), show_default=True)
@click.option("--detector-size", type=click.Choice(["micro", "tiny", "small"]), default=ConfigDefault(_PRETRAIN, "size"), show_default=True)
@click.option("--batch-size", type=click.IntRange(1), default=ConfigDefault(_PRETRAIN, "batch_size"), show_default=True)
@click.option("--lr", type=float, default=ConfigDefault(_PRETRAIN, "lr"), show_default=True)
@click.option("--seed", type=int, default=ConfigDefault(_PRETRAIN, "seed"), show_default=True)
@click.option("--precision", type=click.Choice(["auto", "bf16", "fp32"]), default=ConfigDefault(_PRETRAIN, "precision"), show_default=True)
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default=ConfigDefault(_PRETRAIN, "device"), show_default=True,
              help="auto: CUDA when torch sees one.")
@quiet_option
@reports_errors
def pretrain(dataset, out, epochs, detector_size, batch_size, lr, seed, precision, device):
    """Train the detector from scratch on a (sparse) dataset (Algorithm 1, line 2)."""
    from ss3dctl.steps.pretrain import TrainConfig, pretrain as run

    config = TrainConfig(epochs=epochs, size=detector_size, batch_size=batch_size, lr=lr, seed=seed, precision=precision, device=device)
    summary = run(dataset, out, config)
    click.echo(f"pretrained detector in {out}")
    print_summary(summary)


@main.command(context_settings=CONTEXT)
@click.argument("datasets", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--init", required=True, type=click.Path(path_type=Path),
              help="Run folder with student.pt and teacher.pt to continue (or one checkpoint for both).")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Run folder.")
@click.option("--epochs", type=click.IntRange(1), default=ConfigDefault(_TRAIN, "epochs"), show_default=True)
@click.option("--batch-size", type=click.IntRange(1), default=ConfigDefault(_TRAIN, "batch_size"), show_default=True)
@click.option("--lr", type=float, default=ConfigDefault(_TRAIN, "lr"), show_default=True)
@click.option("--ema", "ema_alpha", type=float, default=ConfigDefault(_TRAIN, "ema_alpha"), show_default=True,
              help="Teacher EMA coefficient alpha.")
@click.option("--seed", type=int, default=ConfigDefault(_TRAIN, "seed"), show_default=True)
@click.option("--precision", type=click.Choice(["auto", "bf16", "fp32"]), default=ConfigDefault(_TRAIN, "precision"), show_default=True)
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default=ConfigDefault(_TRAIN, "device"), show_default=True,
              help="auto: CUDA when torch sees one.")
@click.option("--source", type=click.Choice(["composed", "broken+bank", "both"]), default=ConfigDefault(_ROUND_INPUT, "source"),
              show_default=True, help="composed: DATASETS are compose's variants; broken+bank: break-background's scenes, "
              "GT-sampled from --bank at every step; both: the two, all GT-sampled.")
@click.option("--bank", type=click.Path(path_type=Path), default=None, help="Folder holding the round's bank (--source broken+bank or both).")
@click.option("--min-points", type=click.IntRange(0), default=ConfigDefault(_TRAIN, "gt_min_points"), show_default=True,
              help="GT-sampled instances need this many points.")
@click.option("--cars", type=click.IntRange(0), default=ConfigDefault(_TRAIN, "gt_sampling", "Car"), show_default=True,
              help="Cars wanted per scene after GT-sampling.")
@click.option("--pedestrians", type=click.IntRange(0), default=ConfigDefault(_TRAIN, "gt_sampling", "Pedestrian"), show_default=True)
@click.option("--cyclists", type=click.IntRange(0), default=ConfigDefault(_TRAIN, "gt_sampling", "Cyclist"), show_default=True)
@quiet_option
@reports_errors
def train(datasets, init, out, epochs, batch_size, lr, ema_alpha, seed, precision, device, source, bank, min_points, cars, pedestrians, cyclists):
    """Train the student on a round's scenes, keeping the teacher as its EMA (architecture from --init)."""
    from ss3dctl.steps.train import ROUND_TRAINING, train as run

    config = dataclasses.replace(ROUND_TRAINING, epochs=epochs, batch_size=batch_size, lr=lr, seed=seed, precision=precision,
                                 ema_alpha=ema_alpha, device=device, gt_min_points=min_points,
                                 gt_sampling={"Car": cars, "Pedestrian": pedestrians, "Cyclist": cyclists})
    summary = run(list(datasets), out, init, config, bank=bank, source=source)
    click.echo(f"trained student/teacher in {out}")
    print_summary(summary)


@main.command(context_settings=CONTEXT)
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--model", required=True, type=click.Path(path_type=Path), help="Checkpoint (.pt).")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Output folder (OUT/predictions).")
@click.option("--no-nms", is_flag=True, help="Keep near-duplicate boxes (for background mining).")
@click.option("--score-thresh", type=float, default=ConfigDefault("ss3dctl.detector.infer:PredictConfig", "score_thresh"), show_default=True)
@click.option("--augment-seed", type=int, default=None, help="Predict on A(P) with this seed; store both frames.")
@click.option("--round", "round_", type=int, default=0, show_default=True)
@click.option("--pass-id", default=None, help="Pass name stored with each row (default: plain/aug/nonms).")
@click.option("--max-dets", type=click.IntRange(1), default=None, help="Boxes kept per scene (default 100; with --no-nms no cap).")
@click.option("--no-nms-out", type=click.Path(path_type=Path), default=None,
              help="Also write the no-NMS predictions of the same forward pass here (for break-background).")
@click.option("--no-nms-score-thresh", type=float, default=ConfigDefault("ss3dctl.steps.break_background:TAU_LOW"),
              show_default=True, help="Score threshold of --no-nms-out (tau_low).")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True, help="auto: CUDA when torch sees one.")
@quiet_option
@reports_errors
@engine_options
def predict(dataset, model, out, no_nms, score_thresh, augment_seed, round_, pass_id, max_dets, no_nms_out, no_nms_score_thresh, device,
            executor, force):
    """Run a checkpoint on a dataset's scenes and write the predictions table."""
    from ss3dctl.steps.predict import PredictConfig, predict as run

    if pass_id is None:
        pass_id = "nonms" if no_nms else ("aug" if augment_seed is not None else "plain")
    caps = {} if max_dets is None else ({"nonms_max_dets": max_dets} if no_nms else {"max_dets": max_dets})
    config = PredictConfig(score_thresh=score_thresh, nms=not no_nms, augment_seed=augment_seed, round=round_, pass_id=pass_id, **caps)
    summary = run(dataset, model, out, config, nonms_out=no_nms_out, nonms_score_thresh=no_nms_score_thresh, executor=executor,
                  force=force, device=device)
    if not finished(summary):
        return
    click.echo(f"wrote predictions to {out}/predictions" + (f" and {no_nms_out}/predictions (no NMS)" if no_nms_out else ""))
    print_summary(summary)


@main.command("eval", context_settings=CONTEXT)
@click.option("--gt", required=True, type=click.Path(path_type=Path), help="Dataset (gt_boxes or boxes), or KITTI label dir.")
@click.option("--pred", required=True, type=click.Path(path_type=Path), help="Predictions folder, or KITTI result dir.")
@click.option("--format", "fmt", type=click.Choice(["ss3dctl", "kitti"]), default="ss3dctl", show_default=True)
@click.option("--split", type=click.Path(path_type=Path), help="KITTI: file of frame ids to evaluate.")
@click.option("--pass-id", default=None, help="Only predictions of this pass (default: all rows in the original frame).")
@click.option("--json", "json_out", type=click.Path(path_type=Path), help="Write the AP table as JSON here.")
@click.option("--force", is_flag=True, help="Replace an existing --json file.")
@quiet_option
@reports_errors
def eval_cmd(gt, pred, fmt, split, pass_id, json_out, force):
    """KITTI-protocol AP (3D and BEV, R40 and R11, easy/moderate/hard) for Car, Pedestrian, Cyclist."""
    from ss3dctl.eval.entry import evaluate_kitti_dirs, evaluate_dataset
    from ss3dctl.eval.ap import format_table
    from ss3dctl.outputs import check_file_output

    if json_out:
        check_file_output(json_out, force)
    if fmt == "kitti":
        results = evaluate_kitti_dirs(gt, pred, split)
    else:
        results = evaluate_dataset(gt, pred, pass_id=pass_id)
    click.echo(format_table(results))
    if json_out:
        from ss3dctl.shards import atomic_write_json

        atomic_write_json(json_out, results)
        click.echo(f"wrote {json_out}")


@main.command(context_settings=CONTEXT)
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--model", required=True, type=click.Path(path_type=Path), help="Checkpoint (.pt) of the detector to review with.")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Output folder (review table, index.html, items/).")
@click.option("--bank", type=click.Path(path_type=Path), default=None, help="Review this bank's instances (on DATASET's scenes) instead of the labels.")
@click.option("--top", type=click.IntRange(1), default=None, help="Items on the page (default 200; the table holds all).")
@click.option("--min-missing-score", type=click.FloatRange(0, 1), default=None, help="Detections listed as missing labels need this score (default 0.3).")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True, help="auto: CUDA when torch sees one.")
@quiet_option
@reports_errors
@engine_options
def review(dataset, model, out, bank, top, min_missing_score, device, executor, force):
    """Rank suspected label errors (missing labels, labels the detector does not support) into a table and an offline page."""
    from ss3dctl.steps.review import ReviewConfig, review as run

    given = {k: v for k, v in {"top": top, "min_missing_score": min_missing_score}.items() if v is not None}
    summary = run(dataset, model, out, ReviewConfig(**given), bank=bank, device=device, executor=executor, force=force)
    if not finished(summary):
        return
    click.echo(f"review: {summary['items']} items, top {summary['shown']} on {summary['page']}")
    print_summary(summary, ["by_reason", "labels_reviewed", "labels_not_reviewed", "detections", "shards_reused"])


# ------------------------------------------------------------------ the loop


_MINE = "ss3dctl.steps.mine:MineConfig"  # mine's defaults
_CURRICULUM = "ss3dctl.curriculum:DEFAULT_D_MIN"  # d_min per class (mine's and init-density's)
_CLASS_NAMES = ("Car", "Pedestrian", "Cyclist")  # ss3dctl.tables.common.CLASSES, not imported here (pyarrow at start-up)


def d_min_options(fn):
    """``--d-min-car/--d-min-pedestrian/--d-min-cyclist``, passed on as ``d_min`` ((class, value) pairs):
    one typed option per class, like compose's --cars/--pedestrians/--cyclists."""
    names = {c: f"d_min_{c.lower()}" for c in _CLASS_NAMES}

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        kwargs["d_min"] = tuple((c, float(kwargs.pop(n))) for c, n in names.items())
        return fn(*args, **kwargs)

    for c in reversed(_CLASS_NAMES):
        wrapper = click.option(f"--d-min-{c.lower()}", names[c], type=click.FloatRange(min=0), default=ConfigDefault(_CURRICULUM, key=c),
                               show_default=True, help=f"d_min of {c}: the density curriculum's end (points in the box).")(wrapper)
    return wrapper


_GUARDS = "ss3dctl.guards:GuardConfig"  # mine's clutter and weak-teacher guards


def guard_options(fn):
    """mine's guards (issue 9), passed on as ``guards`` (a GuardConfig): --no-clutter-guard, --clutter-z,
    --no-teacher-guard and one --min-teacher-recall-CLASS per class."""
    names = {c: f"min_teacher_recall_{c.lower()}" for c in _CLASS_NAMES}

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        from ss3dctl.guards import GuardConfig

        recall = tuple((c, float(kwargs.pop(n))) for c, n in names.items())
        kwargs["guards"] = GuardConfig(use_clutter_guard=not kwargs.pop("no_clutter_guard"), clutter_z=kwargs.pop("clutter_z"),
                                       use_teacher_guard=not kwargs.pop("no_teacher_guard"), min_teacher_recall=recall)
        return fn(*args, **kwargs)

    for c in reversed(_CLASS_NAMES):
        wrapper = click.option(f"--min-teacher-recall-{c.lower()}", names[c], type=click.FloatRange(0, 1), default=ConfigDefault(_GUARDS, "min_teacher_recall", key=c),
                               show_default=True, help=f"Weak-teacher guard: mine no {c} unless the teacher reproduces this share of the annotated {c} boxes.")(wrapper)
    options = [
        click.option("--no-clutter-guard", is_flag=True, help="Switch off the clutter guard (priors from the annotated instances)."),
        click.option("--clutter-z", type=click.FloatRange(min=0, min_open=True), default=ConfigDefault(_GUARDS, "clutter_z"), show_default=True,
                     help="Clutter guard: reject a candidate with a robust z-score above this on any feature."),
        click.option("--no-teacher-guard", is_flag=True, help="Switch off the weak-teacher guard (every class mines)."),
    ]
    for option in reversed(options):
        wrapper = option(wrapper)
    return wrapper


@main.command("init-density", context_settings=CONTEXT)
@click.argument("predictions", type=click.Path(path_type=Path))
@click.option("--dataset", required=True, type=click.Path(path_type=Path), help="The sparse dataset the predictions are of.")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="d0.json to write.")
@click.option("--min-score", type=float, default=0.3, show_default=True, help="Boxes counted in the mean.")
@click.option("--round", "round_", type=int, default=None, help="Require predictions of this round.")
@click.option("--force", is_flag=True, help="Replace an existing --out file.")
@click.option("--workers", type=click.IntRange(1, 256), default=1, show_default=True, help="Local worker processes (cores/N threads each).")
@click.option("--executor", "executor_kind", type=click.Choice(["local", "ray"]), default="local", show_default=True)
@click.option("--ray-address", default=None, help="Ray cluster to join (default: start a local Ray).")
@d_min_options
@quiet_option
@reports_errors
def init_density_cmd(predictions, dataset, out, min_score, round_, force, workers, executor_kind, ray_address, d_min):
    """d0 per class: mean points in the pretrained detector's boxes (Eq. con:init, once after pretrain)."""
    from ss3dctl.outputs import check_file_output
    from ss3dctl.executor import ExecutorConfig
    from ss3dctl.steps.init_density import init_density

    check_file_output(out, force)
    executor = ExecutorConfig(workers=workers, kind=executor_kind, ray_address=ray_address)
    result = init_density(dataset, predictions, out, min_score=min_score, round_=round_, executor=executor, d_min=d_min)
    click.echo(f"wrote {out}")
    print_summary(result, ["d0", "d0_source", "boxes"])


@main.command(context_settings=CONTEXT)
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--bank", required=True, type=click.Path(path_type=Path), help="Folder holding the bank of round t-1.")
@click.option("--plain", required=True, type=click.Path(path_type=Path), help="Predictions on P (the teacher's).")
@click.option("--aug", required=True, type=click.Path(path_type=Path), help="Predictions on A(P) (predict --augment-seed).")
@click.option("--d0", "d0_path", required=True, type=click.Path(path_type=Path), help="d0.json from init-density.")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Output folder (OUT/bank, thresholds).")
@click.option("--round", "round_", required=True, type=click.IntRange(2), help="This round t (mining starts at 2).")
@click.option("--rounds", "total_rounds", required=True, type=click.IntRange(1), help="Total rounds T.")
@click.option("--no-dlf", is_flag=True, help="Switch off dynamic loss-based filtering.")
@click.option("--no-dcs", is_flag=True, help="Switch off dynamic consistency-guided suppression.")
@click.option("--no-dcf", is_flag=True, help="Switch off density-aware curriculum filtering.")
@click.option("--min-score", type=float, default=ConfigDefault("ss3dctl.steps.mine:MineConfig", "min_score"), show_default=True, help="Candidates need at least this score.")
@click.option("--max-cls-loss", type=click.FloatRange(min=0, min_open=True), default=ConfigDefault("ss3dctl.steps.mine:MineConfig", "max_cls_loss"), show_default="0.693 = -ln 0.5",
              help="Cap on the adaptive lambda_u.")
@click.option("--max-reg-loss", type=click.FloatRange(0, 1, min_open=True), default=ConfigDefault("ss3dctl.steps.mine:MineConfig", "max_reg_loss"), show_default=True,
              help="Cap on the adaptive lambda_v (1 - paired IoU).")
@click.option("--teacher", type=click.Path(path_type=Path), default=None,
              help="The round's teacher checkpoint: refuse predictions another model made.")
@click.option("--down-fraction", type=click.FloatRange(0, 1, min_open=True), default=ConfigDefault(_MINE, "down_fraction"), show_default=True,
              help="T_down = this share of --rounds: lambda_k falls from d0 to d_min over rounds 0..T_down.")
@click.option("--revise/--no-revise", default=ConfigDefault(_MINE, "revise"), show_default=True,
              help="Re-check every mined bank instance with this teacher and retire those it no longer supports.")
@click.option("--revise-iou", type=click.FloatRange(0, 1, min_open=True), default=ConfigDefault(_MINE, "revise_iou"), show_default=True,
              help="3D IoU at which a same-class candidate supports a bank instance.")
@d_min_options
@guard_options
@quiet_option
@reports_errors
@engine_options
def mine(dataset, bank, plain, aug, d0_path, out, round_, total_rounds, no_dlf, no_dcs, no_dcf, min_score, max_cls_loss, max_reg_loss, teacher,
         down_fraction, revise, revise_iou, d_min, guards, executor, force):
    """Mine confident missing-annotated instances into the bank (Algorithm 2)."""
    from ss3dctl.tables.predictions import teacher_model_id
    from ss3dctl.guards import guard_lines
    from ss3dctl.steps.mine import MineConfig, mine as run

    config = MineConfig(round=round_, total_rounds=total_rounds, use_dlf=not no_dlf, use_dcs=not no_dcs, use_dcf=not no_dcf, min_score=min_score,
                        max_cls_loss=max_cls_loss, max_reg_loss=max_reg_loss, teacher_id=teacher_model_id(teacher), revise=revise,
                        revise_iou=revise_iou)
    config = dataclasses.replace(config, d_min=d_min, down_fraction=down_fraction, guards=guards)  # DCF; the guards (ss3dctl.guards)
    summary = run(dataset, bank, plain, aug, d0_path, out, config, executor=executor, force=force)
    if not finished(summary):
        return
    click.echo(f"round {round_}: mined {summary['selected_total']} of {summary['candidates']} candidates; bank {summary['bank_before']} -> {summary['bank_after']}")
    print_summary(summary, ["selected", "dropped", "retired"])
    click.echo("\n".join(guard_lines(summary["guards"])))


@main.command("refine-temporal", context_settings=CONTEXT)
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--bank", required=True, type=click.Path(path_type=Path), help="Folder holding the bank of this round (mine's output).")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Output folder (OUT/bank, OUT/refinement).")
@click.option("--round", "round_", required=True, type=click.IntRange(1), help="This round t.")
@click.option("--iou-threshold", type=click.FloatRange(0, 1, min_open=True), default=ConfigDefault("ss3dctl.tracking:TrackerConfig", "iou_threshold"),
              show_default=True, help="BEV IoU a track match needs.")
@click.option("--max-age", type=click.IntRange(0), default=ConfigDefault("ss3dctl.tracking:TrackerConfig", "max_age"), show_default=True,
              help="Frames a track may go unmatched.")
@click.option("--anchor", type=click.Choice(["centre", "near_face"]), default=ConfigDefault("ss3dctl.steps.refine_temporal:RefineConfig", "anchor"),
              show_default=True, help="What stays in place when a box is resized (then clamped to cover its points).")
@click.option("--size-from", type=click.Choice(["confident", "median"]), default=ConfigDefault("ss3dctl.steps.refine_temporal:RefineConfig", "size_from"),
              show_default=True, help="Size of a track without an annotation: its most confident instance's (the paper) or the score-weighted median.")
@click.option("--motion", type=click.Choice(["none", "linear"]), default=ConfigDefault("ss3dctl.steps.refine_temporal:RefineConfig", "motion"),
              show_default=True, help="linear: also move centres and headings onto the track's constant-velocity fit (beyond the paper); none: the paper's algorithm.")
@quiet_option
@reports_errors
@engine_options
def refine_temporal_cmd(dataset, bank, out, round_, iou_threshold, max_age, anchor, size_from, motion, executor, force):
    """Track bank instances across each sequence and align their sizes within a track (appendix, Algorithm "refine")."""
    from ss3dctl.steps.refine_temporal import RefineConfig, TrackerConfig, refine_temporal

    config = RefineConfig(round=round_, tracker=TrackerConfig(iou_threshold=iou_threshold, max_age=max_age), anchor=anchor,
                          size_from=size_from, motion=motion)
    summary = refine_temporal(dataset, bank, out, config, executor=executor, force=force)
    if not finished(summary):
        return
    click.echo(f"round {round_}: {summary['tracks']} tracks; resized {summary['resized']}, moved {summary['moved']}, "
               f"unchanged {summary['unchanged']} of {summary['instances']} instances")
    print_summary(summary, ["tracks_per_class", "tracks_with_annotation", "by_reason", "points_do_not_fit"])


@main.command("break-background", context_settings=CONTEXT)
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--pred", required=True, type=click.Path(path_type=Path), help="No-NMS predictions (predict --no-nms --score-thresh 0.01).")
@click.option("--bank", required=True, type=click.Path(path_type=Path), help="Folder holding the bank of this round.")
@click.option("--out", required=True, type=click.Path(path_type=Path))
@click.option("--round", "round_", required=True, type=click.IntRange(1))
@click.option("--margin", type=float, default=ConfigDefault("ss3dctl.steps.break_background:BackgroundConfig", "margin"), show_default=True, help="Metres added around predicted boxes.")
@click.option("--score-thresh", type=float, default=ConfigDefault("ss3dctl.steps.break_background:BackgroundConfig", "score_thresh"), show_default=True, help="tau_low.")
@click.option("--keep-points", is_flag=True, help="Delete nothing (ablation: no reliable background mining).")
@click.option("--teacher", type=click.Path(path_type=Path), default=None,
              help="The round's teacher checkpoint: refuse predictions another model made.")
@quiet_option
@reports_errors
@engine_options
def break_background_cmd(dataset, pred, bank, out, round_, margin, score_thresh, keep_points, teacher, executor, force):
    """Delete points in every low-threshold prediction, put the bank's instances back (Algorithm 3)."""
    from ss3dctl.tables.predictions import teacher_model_id
    from ss3dctl.steps.break_background import BackgroundConfig, break_background

    config = BackgroundConfig(score_thresh=score_thresh, margin=margin, round=round_, delete_predicted=not keep_points,
                              teacher_id=teacher_model_id(teacher))
    summary = break_background(dataset, pred, bank, out, config, executor=executor, force=force)
    if not finished(summary):
        return
    click.echo(f"broke {summary['scenes']} scenes into {out}: deleted {summary['points_deleted']} points, restored {summary['points_restored']}")
    print_summary(summary, ["predicted_boxes", "bank_instances", "deleted_share", "shards_skipped"])


@main.command(context_settings=CONTEXT)
@click.argument("broken", type=click.Path(path_type=Path))
@click.option("--bank", required=True, type=click.Path(path_type=Path), help="Folder holding the bank of this round.")
@click.option("--out", required=True, type=click.Path(path_type=Path))
@click.option("--round", "round_", required=True, type=click.IntRange(1))
@click.option("--variants", type=click.IntRange(1), default=ConfigDefault("ss3dctl.steps.compose:ComposeConfig", "variants"), show_default=True, help="Composed scenes per broken scene.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--min-points", type=click.IntRange(0), default=ConfigDefault(_SAMPLING, "min_points"), show_default=True, help="Sampled instances need this many points.")
@click.option("--cars", type=click.IntRange(0), default=ConfigDefault(_SAMPLING, "targets", "Car"), show_default=True, help="Cars wanted per scene.")
@click.option("--pedestrians", type=click.IntRange(0), default=ConfigDefault(_SAMPLING, "targets", "Pedestrian"), show_default=True)
@click.option("--cyclists", type=click.IntRange(0), default=ConfigDefault(_SAMPLING, "targets", "Cyclist"), show_default=True)
@quiet_option
@reports_errors
@engine_options
def compose(broken, bank, out, round_, variants, seed, min_points, cars, pedestrians, cyclists, executor, force):
    """GT-sample bank instances into broken scenes: confident fully-annotated scenes."""
    from ss3dctl.gt_sampling import SamplingConfig
    from ss3dctl.steps.compose import ComposeConfig, compose as run

    sampling = SamplingConfig(targets=(("Car", cars), ("Pedestrian", pedestrians), ("Cyclist", cyclists)), min_points=min_points)
    summary = run(broken, bank, out, ComposeConfig(variants=variants, seed=seed, sampling=sampling, round=round_), executor=executor, force=force)
    if not finished(summary):
        return
    click.echo(f"composed {summary['scenes_out']} scenes from {summary['scenes_in']} into {out}")
    print_summary(summary, ["bank_instances", "pasted", "shards_skipped"])


@main.group(context_settings=CONTEXT)
def export() -> None:
    """Write a curated dataset in another tool's format."""


@export.command("kitti", context_settings=CONTEXT)
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--out", required=True, type=click.Path(path_type=Path), help="KITTI object root to write.")
@click.option("--table", default="boxes", show_default=True, help="Box table to write as labels.")
@click.option("--augment-seed", type=int, default=None, help="Write A(P) (no labels) for an external augmented pass.")
@click.option("--allow-x-flip", is_flag=True, help="Let A flip x (only for a 360-degree external detector).")
@click.option("--split", "split_file", type=click.Path(path_type=Path), help="Lines '<scene_id> train|val|test', every scene once.")
@click.option("--val-fraction", type=float, default=None, help="Share of scene groups for val.txt without --split (default 0.1).")
@click.option("--fov", type=click.Choice(["camera", "all"]), default=None, help="camera (default): leave out boxes outside the image; all: keep them.")
@quiet_option
@reports_errors
@engine_options
def export_kitti_cmd(dataset, out, table, augment_seed, allow_x_flip, split_file, val_fraction, fov, executor, force):
    """Export scenes and boxes as training/{velodyne,label_2,calib,image_2} + ImageSets (OpenPCDet)."""
    from ss3dctl.steps.export_kitti import ExportConfig, export_kitti

    given = {"val_fraction": val_fraction, "fov": fov, "split_file": None if split_file is None else str(split_file)}
    config = ExportConfig(table=table, augment_seed=augment_seed, forward_only=not allow_x_flip, **{k: v for k, v in given.items() if v is not None})
    summary = export_kitti(dataset, out, config, executor=executor, force=force)
    if not finished(summary):
        return
    click.echo(f"exported {summary['scenes']} scenes to {out}")
    print_summary(summary, ["splits", "boxes", "outside_camera", "empty_scenes", "difficulty_differs_from_table", "ids"])


@main.group("import-predictions", context_settings=CONTEXT)
def import_predictions() -> None:
    """Turn another detector's results into the predictions table."""


@import_predictions.command("kitti", context_settings=CONTEXT)
@click.argument("result_dir", type=click.Path(path_type=Path))
@click.option("--dataset", required=True, type=click.Path(path_type=Path), help="The dataset the results are of.")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Output folder (OUT/predictions).")
@click.option("--round", "round_", type=int, default=0, show_default=True)
@click.option("--model-id", default=None, help="Identity stored with each row.")
@click.option("--augment-seed", type=int, default=None, help="Results are on A(P) exported with this seed.")
@click.option("--id-map", type=click.Path(path_type=Path), help="scene_ids.txt written by export kitti.")
@click.option("--allow-x-flip", is_flag=True, help="The export used --allow-x-flip.")
@quiet_option
@reports_errors
@engine_options
def import_predictions_kitti(result_dir, dataset, out, round_, model_id, augment_seed, id_map, allow_x_flip, executor, force):
    """Import KITTI-format result files (OpenPCDet output: 15 label columns + score)."""
    from ss3dctl.steps.import_predictions import import_kitti_predictions

    summary = import_kitti_predictions(result_dir, dataset, out, round_=round_, model_id=model_id, augment_seed=augment_seed, id_map=id_map,
                                       forward_only=not allow_x_flip, executor=executor, force=force)
    if not finished(summary):
        return
    click.echo(f"imported {summary['files']} result files into {out}/predictions")
    print_summary(summary, ["boxes", "dropped_other_classes"])


@main.command(context_settings=CONTEXT)
@click.argument("run_dir", type=click.Path(path_type=Path))
@click.option("--dataset", type=click.Path(path_type=Path), help="Sparse dataset with gt_boxes (default: RUN/run.json).")
@quiet_option
@reports_errors
def report(run_dir, dataset):
    """Round table of a run (val AP, bank precision/recall, removal) and its PNGs in RUN/report."""
    from ss3dctl.report import format_rounds, write_report

    result = write_report(run_dir, dataset)
    click.echo(format_rounds(result))
    click.echo(f"wrote {run_dir}/report/report.json and {len(result['pictures'])} pictures")


_STREAM = "ss3dctl.stream:StreamConfig"  # the stream's defaults


@main.command(context_settings=CONTEXT)
@click.argument("sparse", type=click.Path(path_type=Path))
@click.option("--val", required=True, type=click.Path(path_type=Path), help="Validation dataset (AP after every batch).")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Stream folder (stream.json, stream.png, memory, detector).")
@click.option("--initial", type=click.IntRange(1), default=ConfigDefault(_STREAM, "initial"), show_default=True, help="Labeled scenes of the split.")
@click.option("--batch-size", type=click.IntRange(1), default=ConfigDefault(_STREAM, "batch_size"), show_default=True, help="Unlabeled scenes per batch.")
@click.option("--memory", type=click.IntRange(1), default=ConfigDefault(_STREAM, "memory"), show_default=True, help="Scenes kept between batches.")
@click.option("--rounds", type=click.IntRange(1), default=ConfigDefault(_STREAM, "rounds"), show_default=True, help="SS3D++ rounds per batch.")
@click.option("--initial-rounds", type=click.IntRange(0), default=ConfigDefault(_STREAM, "initial_rounds"), show_default=True)
@click.option("--seed", type=int, default=ConfigDefault(_STREAM, "seed"), show_default=True, help="The memory's draws.")
@click.option("--max-batches", type=click.IntRange(0), default=ConfigDefault(_STREAM, "max_batches"), show_default=True, help="0: all.")
@click.option("--offline", type=click.Path(path_type=Path), help="eval.json of the offline run on the same split (the dashed line).")
@click.option("--set", "settings", multiple=True, metavar="KEY=VALUE", help="A loop setting (pipelines/defaults.mk), e.g. TRAIN_EPOCHS=3.")
@quiet_option
@reports_errors
def stream(sparse, val, out, initial, batch_size, memory, rounds, initial_rounds, seed, max_batches, offline, settings):
    """SS3D++ on streaming unlabeled scenes with a bounded memory (paper: the online setting)."""
    from ss3dctl.progress import is_quiet
    from ss3dctl.stream import StreamConfig, format_entry, parse_settings, run_stream

    config = StreamConfig(initial=initial, batch_size=batch_size, memory=memory, rounds=rounds, initial_rounds=initial_rounds,
                          seed=seed, max_batches=max_batches)
    run_stream(sparse, val, out, config, parse_settings(settings), offline, quiet=is_quiet(),
               progress=lambda entry: click.echo(format_entry(entry)))
    click.echo(f"wrote {out}/stream.json and {out}/stream.png")


@main.command("check-run", context_settings=CONTEXT)
@click.argument("run_dir", type=click.Path(path_type=Path))
@reports_errors
def check_run_cmd(run_dir):
    """Verify a run: manifests and checksums, every file's schema, JSON files, checkpoints, a bank that only grows."""
    from ss3dctl.checks import check_run

    result = check_run(run_dir)
    for problem in result["problems"]:
        click.echo(f"problem: {problem}", err=True)
    if result["problems"]:
        raise StepFailed(f"{run_dir}: {len(result['problems'])} problem(s) found")
    click.echo(f"run {run_dir} is sound: {result['parquet_files']} Parquet files, {result['manifests']} manifests, "
               f"{result['json_files']} JSON files, {result['checkpoints']} checkpoints, bank sizes by round {result['bank_sizes']}")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
