"""The stream's two sharded steps as commands, for tests that run them as processes (kill and rerun).

``ss3dctl stream`` runs them inside its batches; they have no command of their own. Usage:
``python tests/stream_steps.py stream-input SOURCE --scenes ID,ID --memory M --per-shard N --out OUT`` and
``python tests/stream_steps.py stream-memory DATASET --bank B --size N --seed S --batch K --per-shard N --out OUT``.
"""

from __future__ import annotations

from pathlib import Path

import click

from ss3dctl.cli.base import quiet_option, reports_errors


@click.group()
def steps() -> None:
    """The stream's steps."""


@steps.command("stream-input")
@click.argument("source", type=click.Path(path_type=Path))
@click.option("--scenes", required=True, help="Comma-separated scene ids of the batch.")
@click.option("--memory", type=click.Path(path_type=Path), default=None)
@click.option("--per-shard", type=int, default=2)
@click.option("--out", required=True, type=click.Path(path_type=Path))
@quiet_option
@reports_errors
def stream_input_cmd(source, scenes, memory, per_shard, out):
    from ss3dctl.engine.pipeline import run_step
    from ss3dctl.steps.stream import StreamInputStep

    run_step(StreamInputStep(source, scenes.split(","), memory, out, per_shard=per_shard))


@steps.command("stream-memory")
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--bank", required=True, type=click.Path(path_type=Path))
@click.option("--size", type=int, required=True)
@click.option("--seed", type=int, default=0)
@click.option("--batch", type=int, default=1)
@click.option("--per-shard", type=int, default=2)
@click.option("--out", required=True, type=click.Path(path_type=Path))
@quiet_option
@reports_errors
def stream_memory_cmd(dataset, bank, size, seed, batch, per_shard, out):
    from ss3dctl.engine.pipeline import run_step
    from ss3dctl.steps.stream import MemoryStep

    run_step(MemoryStep(dataset, bank, out, size, seed, batch, per_shard=per_shard))


if __name__ == "__main__":
    steps()
