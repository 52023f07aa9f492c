"""What made an output: the ss3dctl version, its git commit (from a checkout) and the library versions.

Every manifest (and a training run's ``train_summary.json``) records :func:`provenance` under
``"provenance"``; a step that runs the network adds the precision and device it resolved to. It is a
record, not a key: no shard fingerprint includes it, so a new release, commit or library version
reuses the shards an earlier one made from the same inputs and settings (a rerun after an upgrade
does not recompute a whole run; a change that alters results changes the step's settings or is
caught by the tests, not by the version string). Each shard's sidecar keeps the provenance of the
run that made it, and the manifest lists every value when its shards came from different runs.

Cheap and never failing: versions come from the installed packages' metadata (torch is not
imported), the commit from ``.git`` read as files (no subprocess); outside a checkout it is None.
"""

from __future__ import annotations

import functools
import platform
from pathlib import Path

from ss3dctl import __version__

LIBRARIES = ("torch", "numba", "pyarrow", "numpy")


@functools.lru_cache(maxsize=1)
def provenance() -> dict:
    from importlib import metadata

    out = {"ss3dctl_version": __version__, "git_commit": git_commit(Path(__file__).resolve().parents[2]),
           "python": platform.python_version()}
    for name in LIBRARIES:
        try:
            out[name] = metadata.version(name)
        except Exception:  # noqa: BLE001 - a missing or odd distribution is recorded as unknown, never a failure
            out[name] = None
    return out


def git_commit(root: Path) -> str | None:
    """The commit checked out at ``root`` (``.git`` a folder, or a worktree's ``gitdir:`` file), else None."""
    try:
        git = Path(root) / ".git"
        if git.is_file():
            text = git.read_text().strip()
            if not text.startswith("gitdir:"):
                return None
            gitdir = Path(text[len("gitdir:"):].strip())
            git = gitdir if gitdir.is_absolute() else (root / gitdir).resolve()
        if not (git / "HEAD").is_file():
            return None
        head = (git / "HEAD").read_text().strip()
        if not head.startswith("ref:"):
            return head if _is_sha(head) else None
        ref = head[len("ref:"):].strip()
        common = git
        if (git / "commondir").is_file():  # a worktree: branches live in the main repository
            common = (git / (git / "commondir").read_text().strip()).resolve()
        for folder in (git, common):
            if (folder / ref).is_file():
                sha = (folder / ref).read_text().strip()
                return sha if _is_sha(sha) else None
        packed = common / "packed-refs"
        if packed.is_file():
            for line in packed.read_text().splitlines():
                parts = line.split()
                if len(parts) == 2 and parts[1] == ref and _is_sha(parts[0]):
                    return parts[0]
    except (OSError, UnicodeDecodeError, ValueError):
        return None
    return None


def _is_sha(text: str) -> bool:
    return len(text) in (40, 64) and all(c in "0123456789abcdef" for c in text)


def merge_shard_provenance(records: list[dict]) -> dict:
    """One value per key when every shard agrees, else the sorted list of the values seen."""
    keys = sorted({k for r in records for k in r})
    out = {}
    for key in keys:
        values = sorted({str(r[key]) for r in records if key in r})  # a record without the key says nothing of it
        out[key] = next(r[key] for r in records if key in r) if len(values) == 1 else values
    return out
