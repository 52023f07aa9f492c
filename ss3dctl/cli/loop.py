"""Commands of the loop: init-density, mine, refine-temporal, break-background, compose, report, curate, stream, loop, check-run."""

from __future__ import annotations

import dataclasses
import functools
import sys
from pathlib import Path

import click

from ss3dctl.cli.base import (CONTEXT, ConfigDefault, FiniteFloatRange, StepFailed, _SAMPLING, engine_options, finished, main, print_summary,
                              quiet_option, reports_errors)


# ------------------------------------------------------------------ the loop


_MINE = "ss3dctl.steps.mine:MineConfig"  # mine's defaults
_CURRICULUM = "ss3dctl.mining.curriculum:DEFAULT_D_MIN"  # d_min per class (mine's and init-density's)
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


_GUARDS = "ss3dctl.mining.guards:GuardConfig"  # mine's clutter and weak-teacher guards


def guard_options(fn):
    """mine's guards, passed on as ``guards`` (a GuardConfig): --no-clutter-guard, --clutter-z,
    --no-teacher-guard, --teacher-guard-score and one --min-teacher-recall-CLASS per class."""
    names = {c: f"min_teacher_recall_{c.lower()}" for c in _CLASS_NAMES}

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        from ss3dctl.mining.guards import GuardConfig

        recall = tuple((c, float(kwargs.pop(n))) for c, n in names.items())
        kwargs["guards"] = GuardConfig(use_clutter_guard=not kwargs.pop("no_clutter_guard"), clutter_z=kwargs.pop("clutter_z"),
                                       use_teacher_guard=not kwargs.pop("no_teacher_guard"), min_teacher_recall=recall,
                                       teacher_score=kwargs.pop("teacher_guard_score"))
        return fn(*args, **kwargs)

    for c in reversed(_CLASS_NAMES):
        wrapper = click.option(f"--min-teacher-recall-{c.lower()}", names[c], type=FiniteFloatRange(0, 1), default=ConfigDefault(_GUARDS, "min_teacher_recall", key=c),
                               show_default=True, help=f"Weak-teacher guard: mine no {c} unless the teacher reproduces this share of the annotated {c} boxes.")(wrapper)
    options = [
        click.option("--no-clutter-guard", is_flag=True, help="Switch off the clutter guard (priors from the annotated instances)."),
        click.option("--clutter-z", type=FiniteFloatRange(min=0, min_open=True), default=ConfigDefault(_GUARDS, "clutter_z"), show_default=True,
                     help="Clutter guard: reject a candidate with a robust z-score above this on any feature."),
        click.option("--no-teacher-guard", is_flag=True, help="Switch off the weak-teacher guard (every class mines)."),
        click.option("--teacher-guard-score", type=FiniteFloatRange(0, 1, min_open=True), default=ConfigDefault(_GUARDS, "teacher_score"),
                     help="Weak-teacher guard: count an annotated box reproduced by a prediction scoring at least this "
                          "(a fixed operating point) instead of at the round's DLF threshold."),
    ]
    for option in reversed(options):
        wrapper = option(wrapper)
    return wrapper


@main.command("init-density", context_settings=CONTEXT)
@click.argument("predictions", type=click.Path(path_type=Path))
@click.option("--dataset", required=True, type=click.Path(path_type=Path), help="The sparse dataset the predictions are of.")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="d0.json to write.")
@click.option("--min-score", type=float, default=ConfigDefault("ss3dctl.steps.init_density:MIN_SCORE"), show_default=True,
              help="Boxes counted in the mean (0: every box of the predictions).")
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
    from ss3dctl.engine.outputs import file_output
    from ss3dctl.engine.executor import ExecutorConfig
    from ss3dctl.steps.init_density import init_density

    executor = ExecutorConfig(workers=workers, kind=executor_kind, ray_address=ray_address)
    with file_output(out, force):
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
              help="Cap on the adaptive lambda_u; inf: no cap (the paper).")
@click.option("--max-reg-loss", type=click.FloatRange(min=0, min_open=True), default=ConfigDefault("ss3dctl.steps.mine:MineConfig", "max_reg_loss"), show_default=True,
              help="Cap on the adaptive lambda_v (1 - paired IoU); inf: no cap (the paper).")
@click.option("--teacher", type=click.Path(path_type=Path), default=None,
              help="The round's teacher checkpoint: refuse predictions another model made.")
@click.option("--down-fraction", type=click.FloatRange(0, 1, min_open=True), default=ConfigDefault(_MINE, "down_fraction"), show_default=True,
              help="T_down = this share of --rounds: lambda_k falls from d0 to d_min over rounds 0..T_down.")
@click.option("--revise/--no-revise", default=ConfigDefault(_MINE, "revise"), show_default=True,
              help="Re-check every mined bank instance with this teacher and retire those it no longer supports.")
@click.option("--revise-iou", type=click.FloatRange(0, 1, min_open=True), default=ConfigDefault(_MINE, "revise_iou"), show_default=True,
              help="3D IoU at which a same-class candidate supports a bank instance.")
@click.option("--retire-after", type=click.IntRange(min=1), default=ConfigDefault(_MINE, "retire_after"), show_default=True,
              help="Retire a mined instance once this many rounds running have not supported it (until then: on probation).")
@click.option("--fuse-twin/--no-fuse-twin", default=ConfigDefault(_MINE, "fuse_twin"), show_default=True,
              help="Mine the mean of each candidate's box and its augmented twin mapped back (DCS's pair) instead of the plain box.")
@d_min_options
@guard_options
@quiet_option
@reports_errors
@engine_options
def mine(dataset, bank, plain, aug, d0_path, out, round_, total_rounds, no_dlf, no_dcs, no_dcf, min_score, max_cls_loss, max_reg_loss, teacher,
         down_fraction, revise, revise_iou, retire_after, fuse_twin, d_min, guards, executor, force):
    """Mine confident missing-annotated instances into the bank (Algorithm 2)."""
    from ss3dctl.tables.predictions import teacher_model_id
    from ss3dctl.mining.guards import guard_lines
    from ss3dctl.steps.mine import MineConfig, mine as run

    config = MineConfig(round=round_, total_rounds=total_rounds, use_dlf=not no_dlf, use_dcs=not no_dcs, use_dcf=not no_dcf, min_score=min_score,
                        max_cls_loss=max_cls_loss, max_reg_loss=max_reg_loss, teacher_id=teacher_model_id(teacher), revise=revise,
                        revise_iou=revise_iou, retire_after=retire_after, fuse_twin=fuse_twin)
    config = dataclasses.replace(config, d_min=d_min, down_fraction=down_fraction, guards=guards)  # DCF; the guards (ss3dctl.mining.guards)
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
@click.option("--pred", required=True, type=click.Path(path_type=Path), help="No-NMS predictions (predict --no-nms, at tau_low).")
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
    from ss3dctl.mining.gt_sampling import SamplingConfig
    from ss3dctl.steps.compose import ComposeConfig, compose as run

    sampling = SamplingConfig(targets=(("Car", cars), ("Pedestrian", pedestrians), ("Cyclist", cyclists)), min_points=min_points)
    summary = run(broken, bank, out, ComposeConfig(variants=variants, seed=seed, sampling=sampling, round=round_), executor=executor, force=force)
    if not finished(summary):
        return
    click.echo(f"composed {summary['scenes_out']} scenes from {summary['scenes_in']} into {out}")
    print_summary(summary, ["bank_instances", "pasted", "shards_skipped"])


@main.command(context_settings=CONTEXT)
@click.argument("run_dir", type=click.Path(path_type=Path))
@click.option("--dataset", type=click.Path(path_type=Path), help="Sparse dataset with gt_boxes (default: RUN/run.json).")
@quiet_option
@reports_errors
def report(run_dir, dataset):
    """Round table of a run (val AP, bank precision/recall, removal) and its PNGs in RUN/report."""
    from ss3dctl.run.report import format_rounds, write_report

    result = write_report(run_dir, dataset)
    click.echo(format_rounds(result))
    click.echo(f"wrote {run_dir}/report/report.json and {len(result['pictures'])} pictures")


_CURATE = "ss3dctl.steps.curate:CurateConfig"  # curate's defaults


@main.command(context_settings=CONTEXT)
@click.argument("run_dir", type=click.Path(path_type=Path))
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Output dataset folder (make curate: RUN/curated).")
@click.option("--round", "round_", type=click.IntRange(1), default=ConfigDefault(_CURATE, "round"),
              help="The round whose bank (and teacher) to take (default: the run's last finished round).")
@click.option("--harvest-score", type=click.FloatRange(0, 1, max_open=True), default=ConfigDefault(_CURATE, "harvest_score"),
              help="Also add the round's teacher's predictions scoring at least this that overlap no kept box (source harvested).")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True, help="Where the harvest's teacher runs.")
@quiet_option
@reports_errors
@engine_options
def curate(run_dir, out, round_, harvest_score, device, executor, force):
    """The run's curated dataset: its own scenes with every annotated box, the round's bank and, optionally, a harvest."""
    from ss3dctl.steps.curate import CurateConfig, curate as run, format_curated

    summary = run(run_dir, out, CurateConfig(round=round_, harvest_score=harvest_score), executor=executor, force=force, device=device)
    if finished(summary):
        click.echo(format_curated(summary))


@main.command("run-init", context_settings=CONTEXT)
@click.argument("run_dir", type=click.Path(path_type=Path))
@click.option("--sparse", required=True, type=click.Path(path_type=Path), help="The run's sparse dataset (sparsify's output).")
@click.option("--val", type=click.Path(path_type=Path), help="The run's validation dataset.")
@click.option("--rounds", type=click.IntRange(0), help="Rounds of the run (T).")
@click.option("--size", help="Detector size of the run.")
@click.option("--force", is_flag=True, help="Replace a run.json whose rounds were made from datasets of other content.")
@reports_errors
def run_init(run_dir, sparse, val, rounds, size, force):
    """Write RUN/run.json: the run's datasets with their content digests (report and check-run refuse a changed one)."""
    from ss3dctl.run.layout import init_run

    init_run(run_dir, sparse, val, rounds, size, force=force)
    click.echo(f"wrote {run_dir}/run.json")


_STREAM = "ss3dctl.run.stream:StreamConfig"  # the stream's defaults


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
@click.option("--set", "settings", multiple=True, metavar="KEY=VALUE",
              help="A loop setting for the batches' rounds (ss3dctl loop --print-config lists them), e.g. TRAIN_EPOCHS=3.")
@quiet_option
@reports_errors
def stream(sparse, val, out, initial, batch_size, memory, rounds, initial_rounds, seed, max_batches, offline, settings):
    """SS3D++ on streaming unlabeled scenes with a bounded memory (paper: the online setting)."""
    from ss3dctl.engine.progress import is_quiet
    from ss3dctl.run.stream import StreamConfig, format_entry, parse_settings, run_stream

    config = StreamConfig(initial=initial, batch_size=batch_size, memory=memory, rounds=rounds, initial_rounds=initial_rounds,
                          seed=seed, max_batches=max_batches)
    run_stream(sparse, val, out, config, parse_settings(settings), offline, quiet=is_quiet(),
               progress=lambda entry: click.echo(format_entry(entry)))
    click.echo(f"wrote {out}/stream.json and {out}/stream.png")


@main.command("loop", context_settings=CONTEXT)
@click.argument("config", required=False, metavar="[CONFIG]")
@click.option("--set", "sets", multiple=True, metavar="KEY=VALUE", help="A setting over the config file's, e.g. --set rounds=3 (repeatable).")
@click.option("--target", default="rounds", show_default=True, help="What to make: rounds, round-N, pretrain-round, curate, report or stream.")
@click.option("--dry-run", is_flag=True, help="Print the commands make would run, and run nothing.")
@click.option("--print-config", is_flag=True, help="Print the resolved settings with their defaults, and run nothing.")
@click.option("--format", "fmt", type=click.Choice(["toml", "make", "make-args"]), default=None,
              help="--print-config's format: toml (default: a config file), make (?= lines), make-args (what CONFIG and --set give).")
@reports_errors
def loop_cmd(config, sets, target, dry_run, print_config, fmt):
    """Run the SS3D++ loop (the make rules shipped with ss3dctl) with the settings of one config file.

    CONFIG is a TOML (or YAML) file of `key = value` settings, or the name of an example shipped with
    the package: smoke, demo, kitti, av2. Paths are relative to the current folder. The run folder keeps
    the resolved settings (RUN/config.toml); a later call with other settings is refused.
    """
    from ss3dctl.run.loop import FORMATS, config_path, resolve, run_loop

    if fmt is not None and not print_config:
        raise click.UsageError("--format goes with --print-config")
    path = config_path(config)
    if print_config:
        click.echo(FORMATS[fmt or "toml"](resolve(path, sets)), nl=False)
        return
    run_loop(path, sets, target, dry_run)


@main.command("check-run", context_settings=CONTEXT)
@click.argument("run_dir", type=click.Path(path_type=Path))
@reports_errors
def check_run_cmd(run_dir):
    """Verify a run: manifests and checksums, every file's schema, JSON files, checkpoints, a bank that only grows."""
    from ss3dctl.errors import one_line
    from ss3dctl.run.checks import check_run

    result = check_run(run_dir)
    for problem in result["problems"]:
        click.echo(f"problem: {one_line(problem)}", err=True)
    if result["problems"]:
        raise StepFailed(f"{run_dir}: {len(result['problems'])} problem(s) found")
    click.echo(f"run {run_dir} is sound: {result['parquet_files']} Parquet files, {result['manifests']} manifests, "
               f"{result['json_files']} JSON files, {result['checkpoints']} checkpoints, bank sizes by round {result['bank_sizes']}")


@main.group("layout", context_settings=CONTEXT, hidden=True)
def layout_group() -> None:
    """The run layout, for pipelines/loop.mk (internal)."""


@layout_group.command("banks", context_settings=CONTEXT)
@click.option("--run", "run_dir", required=True, help="The run folder (RUN).")
@click.option("--sparse", required=True, help="The sparse dataset (SPARSE).")
@click.option("--rounds", type=click.IntRange(1), required=True, help="Rounds 1..N.")
@click.option("--mine", type=click.Choice(["0", "1"]), required=True, help="MINE.")
@click.option("--temporal", type=click.Choice(["0", "1"]), required=True, help="TEMPORAL.")
@reports_errors
def layout_banks(run_dir, sparse, rounds, mine, temporal):
    """Print the bank folder of rounds 1..N, space-separated (ss3dctl.run.layout.RunLayout.bank_dir)."""
    from ss3dctl.run.layout import RunLayout

    layout = RunLayout(Path(run_dir))
    banks = [layout.bank_dir(t, Path(sparse), mine=mine == "1", temporal=temporal == "1") for t in range(1, rounds + 1)]
    # Spelled as given (make compares targets as text): SPARSE itself, or RUN followed by the round's folder.
    click.echo(" ".join(sparse if b == Path(sparse) else f"{run_dir}/{b.relative_to(layout.root)}" for b in banks))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
