"""The README's quickstart, command by command, on the real KITTI frames of ../shared/data.

The commands are read from the README itself, so the guide and this test cannot drift apart. Only
what a small machine cannot afford is changed: the KITTI root is the shared frames with a train/val
split of them, and the loop runs one round of the micro detector (``--set``) instead of the example's
ten rounds of the small one, so ``round-10`` becomes ``round-01``.
"""

from __future__ import annotations

import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SMALL = ["--set", "rounds=1", "--set", "size=micro", "--set", "pretrain_epochs=1", "--set", "train_epochs=1", "--set", "batch=2"]


def quickstart_commands() -> list[str]:
    """The ss3dctl lines of the README's first code block under "## Quickstart", comments dropped."""
    text = (REPO / "README.md").read_text()
    section = text[text.index("## Quickstart"):]
    block = re.search(r"```bash\n(.*?)```", section, re.S).group(1)
    lines = [line.split("  #")[0].strip() for line in block.splitlines()]
    return [line for line in lines if line]


def test_the_quickstart_is_a_list_of_ss3dctl_commands():
    commands = quickstart_commands()
    assert commands and all(c.startswith("ss3dctl ") for c in commands)
    steps = [shlex.split(c)[1] for c in commands]
    # the guide's promise: ingest -> (sparsify inside) loop -> curate -> export -> review
    for step in ("ingest", "loop", "curate", "export", "review"):
        assert step in steps, f"the quickstart lost its '{step}' step"


@pytest.mark.slow
def test_every_quickstart_command_runs_on_real_kitti_frames(shared_data, tmp_path):
    frames = shared_data / "kitti-object-samples" / "training"
    ids = sorted(p.stem for p in (frames / "velodyne").glob("*.bin"))
    root = tmp_path / "kitti"
    (root / "ImageSets").mkdir(parents=True)
    (root / "training").symlink_to(frames)
    (root / "ImageSets" / "train.txt").write_text("\n".join(ids[:12]) + "\n")
    (root / "ImageSets" / "val.txt").write_text("\n".join(ids[12:]) + "\n")
    work = tmp_path / "work"
    work.mkdir()
    for line in quickstart_commands():
        argv = shlex.split(line.replace("/data/kitti", str(root)).replace("round-10", "round-01"))[1:]
        if argv[0] == "loop":
            argv += SMALL
        if argv[0] == "curate":
            argv += ["--device", "cpu"]
        proc = subprocess.run([sys.executable, "-m", "ss3dctl", "--quiet", *argv], cwd=work, capture_output=True, text=True,
                              timeout=1800)
        assert proc.returncode == 0, f"{line}\n{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}"
    run = work / "runs" / "kitti"
    assert (run / "config.toml").is_file() and (run / "curated" / "manifest.json").is_file()
    assert (run / "curated-harvest" / "summary.json").is_file()
    labels = sorted((work / "kitti-curated" / "training" / "label_2").glob("*.txt"))
    assert len(labels) == 12  # every training scene, fully labelled
    assert (run / "review" / "index.html").is_file()
