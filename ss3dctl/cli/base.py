"""The command line's shared parts: the ``main`` group, one-line errors, config defaults, the engine options."""

from __future__ import annotations

import functools
from pathlib import Path

import click

from ss3dctl import __version__

_SAMPLING = "ss3dctl.mining.gt_sampling:SamplingConfig"  # train's and compose's GT-sampling defaults
_EXECUTOR = "ss3dctl.engine.executor:ExecutorConfig"  # where a step's shards run
CONTEXT = {"help_option_names": ["-h", "--help"], "max_content_width": 100}


class StepFailed(click.ClickException):
    """A library error shown as one line, exit code 2."""

    exit_code = 2

    def show(self, file=None) -> None:
        from ss3dctl.errors import one_line

        click.echo(f"error: {one_line(self.format_message())}", err=True)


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


class FiniteFloatRange(click.FloatRange):
    """click's FloatRange, refusing NaN and infinity too (NaN passes every comparison of FloatRange)."""

    name = "finite float range"

    def convert(self, value, param, ctx):
        import math

        value = super().convert(value, param, ctx)
        if not math.isfinite(value):
            self.fail(f"{value} is not a finite number.", param, ctx)
        return value


class ConfigDefault:
    """A click default read from a library config (a dataclass, or a typed instance of one) when
    click needs it, so the library stays the one place for each default and ``ss3dctl --help``
    imports no torch. ``ConfigDefault("ss3dctl.steps.train:ROUND_TRAINING", "epochs")``; without a
    field, the module constant itself; with ``key``, that entry of the field's (key, value) pairs."""

    def __init__(self, target: str, field: str | None = None, key: str | None = None):
        self.target, self.field, self.key = target, field, key

    def __call__(self):
        from ss3dctl.configs import config_value

        return config_value(self.target, self.field, self.key)  # an enum as its value: click compares a Choice default by it

    def __str__(self) -> str:  # what --help shows
        return str(self())

    def __bool__(self) -> bool:  # --help of an on/off flag pair names the side that is truthy
        return bool(self())


def quiet_option(fn):
    def set_quiet(ctx, param, value):
        if value:
            from ss3dctl.engine.progress import set_quiet as _set

            _set(True)
        return value

    return click.option("--quiet", "-q", is_flag=True, expose_value=False, callback=set_quiet, is_eager=True, help="No progress bars.")(fn)


def engine_options(fn):
    """The step engine's options (every sharded step), passed on as ``executor`` (an ExecutorConfig)
    and ``force``. Goes below ``reports_errors`` so a bad combination is one line, exit 2."""
    options = [
        click.option("--workers", type=click.IntRange(1, 256), default=ConfigDefault(_EXECUTOR, "workers"), show_default=True,
                     help="Local worker processes; each gets cores/N torch, numba and BLAS threads."),
        click.option("--executor", "executor_kind", type=click.Choice(["local", "ray"]), default=ConfigDefault(_EXECUTOR, "kind"), show_default=True,
                     help="Run shards here, or as Ray tasks (pip install -e '.[ray]')."),
        click.option("--ray-address", default=None, help="Ray cluster to join (default: start a local Ray)."),
        click.option("--rank", type=click.IntRange(0), default=0, show_default=True, help="Run only shards[rank::world-size]."),
        click.option("--world-size", type=click.IntRange(1), default=1, show_default=True,
                     help="Machines sharing this step; it finalizes in the run that finds every shard present."),
        click.option("--force", is_flag=True, help="Replace an --out that holds files this step did not make."),
    ]

    @functools.wraps(fn)
    def wrapper(*args, workers, executor_kind, ray_address, rank, world_size, **kwargs):
        from ss3dctl.engine.executor import ExecutorConfig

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
    predict -> mine -> break-background -> compose -> train; curate puts every box found on the
    run's own scenes; eval and report measure the result.
    """
