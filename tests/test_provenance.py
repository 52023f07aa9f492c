"""Every manifest says what made it (ss3dctl.engine.provenance), and that record never keys a shard."""

from __future__ import annotations

import json
import subprocess
import sys
from importlib import metadata
from pathlib import Path

from click.testing import CliRunner

from ss3dctl.cli import main
from ss3dctl.engine import provenance as prov

REPO = Path(__file__).resolve().parents[1]


def cli(*args):
    result = CliRunner().invoke(main, [*map(str, args), "--quiet"])
    assert result.exit_code == 0, result.output
    return result


def test_a_model_free_step_records_versions_and_commit_without_importing_torch(tmp_path):
    code = ("import sys, json; from click.testing import CliRunner; from ss3dctl.cli import main\n"
            f"r = CliRunner().invoke(main, ['synth', '--scenes', '1', '--out', {str(tmp_path / 's')!r}, '--quiet'])\n"
            "assert r.exit_code == 0, r.output\nprint(json.dumps('torch' in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env={"PYTHONPATH": str(REPO)})
    assert json.loads(out.stdout.strip().splitlines()[-1]) is False
    made = json.loads((tmp_path / "s" / "manifest.json").read_text())["provenance"]
    for name in ("torch", "numba", "pyarrow"):
        assert made[name] == metadata.version(name)
    assert made["ss3dctl_version"] and "precision" not in made
    head = subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True, text=True)
    if head.returncode == 0:
        assert made["git_commit"] == head.stdout.strip()


def test_a_network_step_records_its_resolved_precision_and_device(tmp_path, toy_data_dir):
    from ss3dctl.detector.fit import TrainConfig

    TrainConfig(size="micro", precision="fp32").build_detector().save(tmp_path / "m.pt")
    cli("predict", toy_data_dir, "--model", tmp_path / "m.pt", "--out", tmp_path / "p", "--device", "cpu")
    made = json.loads((tmp_path / "p" / "manifest.json").read_text())["provenance"]
    assert made["precision"] == "fp32" and made["device"] == "cpu" and made["torch"] == metadata.version("torch")
    cli("pretrain", toy_data_dir, "--out", tmp_path / "run", "--epochs", "1", "--detector-size", "micro", "--device", "cpu",
        "--precision", "fp32")
    made = json.loads((tmp_path / "run" / "train_summary.json").read_text())["provenance"]
    assert made["precision"] == "fp32" and made["device"] == "cpu" and made["ss3dctl_version"]
    assert "provenance" not in json.loads((tmp_path / "run" / "train_config.json").read_text())  # the run's identity


def test_a_new_version_reuses_the_shards_and_the_manifest_names_both(tmp_path, toy_data_dir, monkeypatch):
    import ss3dctl.engine.pipeline as pipeline

    from ss3dctl.steps.sparsify import SparsifyConfig, sparsify

    out = tmp_path / "sp"
    shards = sparsify(toy_data_dir, out, SparsifyConfig())["shards"]
    newer = {**prov.provenance(), "ss3dctl_version": "9.9.9", "git_commit": "f" * 40}
    monkeypatch.setattr(pipeline, "provenance", lambda: newer)
    assert sparsify(toy_data_dir, out, SparsifyConfig())["shards_reused"] == shards  # the version keys nothing
    (out / "boxes" / "part-00000.parquet").unlink()  # one shard is remade by the new version
    summary = sparsify(toy_data_dir, out, SparsifyConfig())
    assert summary["shards_written"] == 1 and summary["shards_reused"] == shards - 1
    made = json.loads((out / "manifest.json").read_text())["provenance"]
    assert made["ss3dctl_version"] == sorted({prov.provenance()["ss3dctl_version"], "9.9.9"})


def _git(root: Path, head: str, **files: str) -> Path:
    git = root / ".git"
    git.mkdir(parents=True)
    (git / "HEAD").write_text(head + "\n")
    for rel, text in files.items():
        (git / rel.replace("__", "/")).parent.mkdir(parents=True, exist_ok=True)
        (git / rel.replace("__", "/")).write_text(text)
    return git


def test_git_commit_reads_branches_packed_refs_detached_heads_and_worktrees(tmp_path):
    sha, other = "a" * 40, "b" * 40
    _git(tmp_path / "loose", "ref: refs/heads/main", refs__heads__main=sha + "\n")
    assert prov.git_commit(tmp_path / "loose") == sha
    _git(tmp_path / "packed", "ref: refs/heads/main", **{"packed-refs": f"# pack-refs\n{other} refs/heads/main\n"})
    assert prov.git_commit(tmp_path / "packed") == other
    _git(tmp_path / "detached", sha)
    assert prov.git_commit(tmp_path / "detached") == sha
    main_git = _git(tmp_path / "repo", "ref: refs/heads/main", refs__heads__wt=other + "\n")
    wt_git = main_git / "worktrees" / "wt"
    wt_git.mkdir(parents=True)
    (wt_git / "HEAD").write_text("ref: refs/heads/wt\n")
    (wt_git / "commondir").write_text("../..\n")
    (tmp_path / "wt").mkdir()
    (tmp_path / "wt" / ".git").write_text(f"gitdir: {wt_git}\n")
    assert prov.git_commit(tmp_path / "wt") == other
    (tmp_path / "none").mkdir()
    assert prov.git_commit(tmp_path / "none") is None  # not a checkout
    _git(tmp_path / "garbled", "ref: refs/heads/gone")
    assert prov.git_commit(tmp_path / "garbled") is None
    (tmp_path / "odd").mkdir()
    (tmp_path / "odd" / ".git").write_bytes(b"\xff\xfe")
    assert prov.git_commit(tmp_path / "odd") is None
