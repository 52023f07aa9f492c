"""Single-file outputs refuse to replace a file (unless --force) or to land in a dataset; a failing
command is one line and a non-zero exit, never a traceback and exit 0."""

from __future__ import annotations

import json

import pytest
from click.testing import CliRunner

from ss3dctl.cli import main


def invoke(*args):
    return CliRunner().invoke(main, ["--quiet", *map(str, args)])


def one_error_line(result) -> str:
    assert "Traceback" not in result.output
    lines = result.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    return lines[0]


@pytest.fixture
def kitti_dirs(tmp_path, toy_data_dir):
    """KITTI label and result folders of the toy dataset (eval --format kitti needs nothing else)."""
    from helpers import toy_kitti_dirs

    return toy_kitti_dirs(tmp_path, toy_data_dir)


def eval_json(kitti_dirs, target, *extra):
    labels, results = kitti_dirs
    return invoke("eval", "--format", "kitti", "--gt", labels, "--pred", results, "--json", target, *extra)


def test_eval_json_refuses_to_replace_a_file_unless_forced(tmp_path, kitti_dirs):
    target = tmp_path / "ap.json"
    target.write_text("mine")
    r = eval_json(kitti_dirs, target)
    assert r.exit_code == 2
    assert one_error_line(r) == f"error: {target}: exists; pass --force to replace it"
    assert target.read_text() == "mine"
    r = eval_json(kitti_dirs, target, "--force")
    assert r.exit_code == 0, r.output
    assert "Car" in json.loads(target.read_text())


def test_eval_json_writes_a_new_file(tmp_path, kitti_dirs):
    r = eval_json(kitti_dirs, tmp_path / "new" / "ap.json")
    assert r.exit_code == 0, r.output
    assert "Car" in json.loads((tmp_path / "new" / "ap.json").read_text())


@pytest.mark.parametrize("where", ["manifest.json", "boxes/ap.json", "ap.json", "deep/er/ap.json"])
def test_eval_json_refuses_a_target_inside_a_dataset(toy_data_dir, kitti_dirs, where):
    manifest = (toy_data_dir / "manifest.json").read_bytes()
    files = sorted(p for p in toy_data_dir.rglob("*"))
    r = eval_json(kitti_dirs, toy_data_dir / where, "--force")
    assert r.exit_code == 2
    assert f"is inside {toy_data_dir}, the output folder of an ss3dctl step" in one_error_line(r)
    assert (toy_data_dir / "manifest.json").read_bytes() == manifest
    assert sorted(p for p in toy_data_dir.rglob("*")) == files


def test_eval_json_refuses_a_folder(tmp_path, kitti_dirs):
    (tmp_path / "out").mkdir()
    r = eval_json(kitti_dirs, tmp_path / "out", "--force")
    assert r.exit_code == 2 and "is a folder" in one_error_line(r)


def test_init_density_refuses_an_existing_file_and_a_dataset(tmp_path, toy_data_dir):
    """Refused before anything is read: the predictions and dataset need not even exist."""
    target = tmp_path / "d0.json"
    target.write_text("{}")
    r = invoke("init-density", tmp_path / "pred", "--dataset", tmp_path / "sparse", "--out", target)
    assert r.exit_code == 2 and one_error_line(r) == f"error: {target}: exists; pass --force to replace it"
    assert target.read_text() == "{}"
    r = invoke("init-density", tmp_path / "pred", "--dataset", tmp_path / "sparse", "--out", toy_data_dir / "d0.json", "--force")
    assert r.exit_code == 2 and "the output folder of an ss3dctl step" in one_error_line(r)
    assert not (toy_data_dir / "d0.json").exists()
    # --force gets past the guard (and then fails on the missing predictions, as it should)
    r = invoke("init-density", tmp_path / "pred", "--dataset", tmp_path / "sparse", "--out", target, "--force")
    assert r.exit_code == 2 and "exists" not in one_error_line(r)


def test_another_tools_manifest_is_no_dataset(tmp_path):
    from ss3dctl.engine.outputs import check_file_output

    (tmp_path / "manifest.json").write_text(json.dumps({"name": "a web app"}))
    assert check_file_output(tmp_path / "ap.json") == tmp_path / "ap.json"


# ---------------------------------------------------------------- a failure is never exit 0


def test_a_failing_export_is_one_line_and_exit_2(tmp_path, toy_data_dir, monkeypatch):
    import trimesh

    def broken_export(self, *args, **kwargs):
        raise ValueError("exporter exploded\nsecond line of detail")

    monkeypatch.setattr(trimesh.Scene, "export", broken_export)
    r = invoke("view", toy_data_dir, "--out", tmp_path / "x.glb")
    assert r.exit_code == 2
    line = one_error_line(r)
    assert "unexpected ValueError" in line and "exporter exploded" in line and "second line" not in line
    assert not (tmp_path / "x.glb").exists()


def test_a_missing_dependency_is_one_line_and_exit_2(tmp_path, toy_data_dir, monkeypatch):
    def no_scipy(*args, **kwargs):
        raise ModuleNotFoundError("No module named 'scipy'", name="scipy")

    monkeypatch.setattr("ss3dctl.viz.mesh.scene_geometry", no_scipy)
    r = invoke("view", toy_data_dir, "--out", tmp_path / "x.glb")
    assert r.exit_code == 2
    assert "a dependency is missing (No module named 'scipy')" in one_error_line(r)


def test_3d_output_without_the_mesh_extra_is_one_line_with_the_pip_command(tmp_path, toy_data_dir, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "trimesh", None)  # what an install without the extra gives: ImportError
    for name in ("x.glb", "x.ply"):
        r = invoke("view", toy_data_dir, "--out", tmp_path / name)
        assert r.exit_code == 2
        line = one_error_line(r)
        assert "needs the 'trimesh' package" in line and "pip install 'trimesh>=4.0'" in line and "ss3dctl[mesh]" in line
        assert not (tmp_path / name).exists()
    # the PNG path does not need it
    r = invoke("view", toy_data_dir, "--out", tmp_path / "x.png")
    assert r.exit_code == 0, r.output
    assert (tmp_path / "x.png").stat().st_size > 0


def test_the_traceback_is_there_when_asked_for(tmp_path, toy_data_dir, monkeypatch):
    import trimesh

    def broken_export(self, *args, **kwargs):
        raise ValueError("exporter exploded")

    monkeypatch.setattr(trimesh.Scene, "export", broken_export)
    monkeypatch.setenv("SS3DCTL_TRACEBACK", "1")
    r = invoke("view", toy_data_dir, "--out", tmp_path / "x.glb")
    assert r.exit_code != 0 and isinstance(r.exception, ValueError)


def test_view_glb_works(tmp_path, toy_data_dir):
    r = invoke("view", toy_data_dir, "--out", tmp_path / "x.glb")
    assert r.exit_code == 0, r.output
    assert (tmp_path / "x.glb").read_bytes()[:4] == b"glTF"
