"""References between folders, tied to the content they refer to.

A folder refers to another in three places: a table's ``_ref.json`` ("this table is that dataset's":
sparsify's ``scenes``), a bank's ``bank/_base.json`` ("this bank grew from that one") and a run's
``run.json`` (its sparse and val datasets). Each records, beside the path, the *content digest* of
what it refers to, ``{"dataset": PATH, "digest": DIGEST}``, and every reader compares it with the
referenced folder as it is now: a folder regenerated with other settings, or a reference edited to
point at another dataset, is one :class:`~ss3dctl.errors.StaleReferenceError` line naming the
reference and what to rerun, never old data mixed with new.

The digest is taken over the referenced tables' *file list* (table, shard name and sha256 of every
file, as the verified manifest lists them: :meth:`VerifiedFolder.table_digest`), not over the bytes of
``manifest.json``: a manifest also holds the command line and when the step finished, so a step
rerun that remakes the same files (resumed, or repeated) would break every reference to a folder
whose content did not change. The file list changes exactly when the content does, costs no extra
hashing (verify_folder checks those sha256s anyway), and does not depend on where the folders lie.

A reference without a digest (written before digests were recorded) is refused too: it cannot be
told from a stale one, which is the case this check exists for, and the fix is cheap (rerun the
step that wrote it: sparsify takes seconds, ``run-init`` none).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Callable

from ss3dctl.errors import InputError, StaleReferenceError

DIGEST = "digest"


def reference(target: Path, base: Path, digest: str) -> dict:
    """The record of a reference from folder ``base`` to ``target`` (path relative to ``base``)."""
    return {"dataset": os.path.relpath(Path(target).resolve(), Path(base).resolve()), DIGEST: digest}


def read_reference(path: Path, base: Path | None = None, what: str = "table reference") -> tuple[Path, str | None]:
    """``(target, recorded digest or None)`` of the reference file ``path``; a relative target is
    taken from ``base`` (default: the folder holding the table folder ``path`` lies in, ``DATASET`` of
    ``DATASET/TABLE/_ref.json`` and of ``DATASET/bank/_base.json``). A garbled file is one InputError line."""
    path = Path(path)
    try:
        record = json.loads(path.read_text())
        target = Path(record["dataset"])
        digest = record.get(DIGEST)
        if digest is not None and not isinstance(digest, str):
            raise TypeError
    except (ValueError, KeyError, TypeError, AttributeError, OSError, UnicodeDecodeError):
        raise InputError(f"{path}: unreadable {what}") from None
    if not target.is_absolute():
        target = (Path(base if base is not None else path.parent.parent) / target).resolve()
    return target, digest


def check_digest(where: Path, recorded: str | None, actual: str, target: Path, rerun: str) -> None:
    """Refuse (StaleReferenceError naming ``where``) a reference whose recorded digest is missing or
    differs from ``actual``, the digest of ``target`` now; ``rerun`` says what makes it right."""
    if recorded is None:
        raise StaleReferenceError(f"{where}: records no content digest of {target} (written before references carried one); {rerun}")
    if recorded != actual:
        raise StaleReferenceError(f"{where}: {target} changed since this reference was made (its content digest differs); {rerun}")


def dataset_tables(folder: Path) -> list[str]:
    """The tables a dataset folder holds (shards of its own, or a ``_ref.json``)."""
    from ss3dctl.engine.shards import REF_FILE

    folder = Path(folder)
    return sorted({p.parent.name for p in folder.glob("*/part-*.parquet")} | {p.parent.name for p in folder.glob(f"*/{REF_FILE}")})


def dataset_digest(folder: Path, rehash: bool = True) -> str:
    """The content digest of every table of the dataset ``folder`` (references followed and checked);
    ``rehash=False`` trusts its manifest's sha256s (for check-run and report, which do not rehash)."""
    from ss3dctl.engine.shards import verify_folder

    return verify_folder(folder, rehash=rehash).table_digest(*dataset_tables(folder))


def follow_table_reference(ref: Path, rehash: bool = True):
    """The verified dataset a table's ``_ref.json`` refers to, once its recorded digest of that table
    holds (StaleReferenceError otherwise)."""
    from ss3dctl.engine.shards import table_dir, verify_folder

    ref = Path(ref)
    table, folder = ref.parent.name, ref.parent.parent
    table_dir(folder, table)  # the whole chain first: a reference cycle is one line, not an endless verification
    target, recorded = read_reference(ref, base=folder)
    if not (target / table).is_dir():
        raise InputError(f"{ref}: refers to {target / table}, which does not exist")
    verified = verify_folder(target, rehash=rehash)
    check_digest(ref, recorded, verified.table_digest(table), target / table, f"rerun the step that made {folder}")
    return verified


def stale_line(check: Callable[[], object]) -> str | None:
    """check-run's view of a reference check: the StaleReferenceError line, or None when the
    reference holds or another problem stopped the check (check-run reports that one on its own)."""
    try:
        check()
    except StaleReferenceError as exc:
        return str(exc)
    except InputError:
        return None
    return None
