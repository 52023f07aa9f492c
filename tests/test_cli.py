"""The CLI: help everywhere, fast start, one-line errors, and the sparsify path end to end."""

from __future__ import annotations

import subprocess
import sys

import click
import pytest
from click.testing import CliRunner

from ss3dctl import __version__
from ss3dctl.cli import main


def all_commands(group: click.Group, prefix=()):
    for name, cmd in group.commands.items():
        yield prefix + (name,), cmd
        if isinstance(cmd, click.Group):
            yield from all_commands(cmd, prefix + (name,))


def test_every_command_has_help():
    runner = CliRunner()
    commands = list(all_commands(main))
    assert len(commands) >= 9
    for path, cmd in commands:
        assert cmd.help, f"{' '.join(path)} has no help text"
        for flag in ("-h", "--help"):
            result = runner.invoke(main, [*path, flag])
            assert result.exit_code == 0, (path, result.output)
            assert "Usage:" in result.output


def test_version():
    result = CliRunner().invoke(main, ["--version"])
    assert result.exit_code == 0 and __version__ in result.output


def test_help_imports_no_heavy_modules():
    code = "import sys; from ss3dctl.cli import main\ntry:\n    main(['--help'])\nexcept SystemExit:\n    pass\nprint(sorted(m for m in ('torch','numba','pyarrow','numpy','matplotlib') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip().splitlines()[-1] == "[]"


def test_missing_input_is_one_line(tmp_path):
    result = CliRunner().invoke(main, ["sparsify", str(tmp_path / "nope"), "--out", str(tmp_path / "o")])
    assert result.exit_code == 2
    assert result.output.startswith("error: ") and len(result.output.strip().splitlines()) == 1
    assert "nope" in result.output and "Traceback" not in result.output
    assert not (tmp_path / "o").exists()


def test_wrong_table_file_is_one_line(tmp_path, toy_data_dir):
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(toy_data_dir, bad)
    # a boxes shard where the scenes shard should be
    shutil.copy(bad / "boxes" / "part-00000.parquet", bad / "scenes" / "part-00000.parquet")
    from helpers import write_manifest

    write_manifest(bad)  # the manifest agrees with the files: the schema check must catch it
    result = CliRunner().invoke(main, ["sparsify", str(bad), "--out", str(tmp_path / "o")])
    assert result.exit_code == 2, result.output
    assert "part-00000.parquet" in result.output and "expected 'scenes'" in result.output
    assert not (tmp_path / "o").exists()


def test_sparsify_and_view(tmp_path, toy_data_dir):
    runner = CliRunner()
    result = runner.invoke(main, ["--quiet", "sparsify", str(toy_data_dir), "--out", str(tmp_path / "s"), "--seed", "1"])
    assert result.exit_code == 0, result.output
    assert "kept 6 of" in result.output
    png = tmp_path / "scene.png"
    result = runner.invoke(main, ["view", str(tmp_path / "s"), "--out", str(png), "--table", "boxes", "--table", "gt_boxes"])
    assert result.exit_code == 0, result.output
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    result = runner.invoke(main, ["view", str(tmp_path / "s"), "--scene", "missing", "--out", str(png)])
    assert result.exit_code == 2 and "no scene 'missing'" in result.output


def test_bad_option_values(tmp_path, toy_data_dir):
    result = CliRunner().invoke(main, ["sparsify", str(toy_data_dir), "--out", str(tmp_path / "o"), "--labeled-fraction", "0"])
    assert result.exit_code == 2 and "labeled-fraction" in result.output
    assert not (tmp_path / "o").exists()
