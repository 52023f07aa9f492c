"""``check-run``: verify every artifact of a loop run (what CI's smoke run asserts).

- every Parquet file under the run passes the schema check of the table its folder names;
- every ``manifest.json`` lists files that exist with the recorded row count and sha256;
- the bank only grows: each round's bank holds every instance of the previous round's, unchanged;
- every round that has a model also has its eval.json, and training losses are finite.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from ss3dctl.errors import InputError
from ss3dctl.schema import TABLES


def check_run(run: Path) -> dict:
    from ss3dctl.report import round_dirs
    from ss3dctl.shards import read_shard, read_table, sha256_file

    run = Path(run)
    if not run.is_dir():
        raise InputError(f"{run}: no such run folder")
    files = 0
    for path in sorted(run.rglob("part-*.parquet")):
        table = path.parent.name
        if table not in TABLES:
            raise InputError(f"{path}: in a folder named '{table}', which is not a table")
        read_shard(path, table)
        files += 1
    manifests = 0
    for manifest in sorted(run.rglob("manifest.json")):
        data = json.loads(manifest.read_text())
        for entry in data.get("files", []):
            path = manifest.parent / entry["path"]
            if not path.exists():
                raise InputError(f"{manifest}: lists {entry['path']}, which is missing")
            if pq.ParquetFile(path).metadata.num_rows != entry["rows"] or sha256_file(path) != entry["sha256"]:
                raise InputError(f"{path}: differs from what {manifest} recorded")
        manifests += 1
    meta = json.loads((run / "run.json").read_text()) if (run / "run.json").exists() else {}
    sparse = Path(meta["sparse"]) if "sparse" in meta else None
    previous_ids: list[str] | None = None
    bank_sizes = []
    for t, folder in round_dirs(run).items():
        if t == 0:
            continue
        bank_dir = folder / "mined" if (folder / "mined" / "bank").is_dir() else sparse
        if bank_dir is None:
            continue
        bank = read_table(bank_dir, "bank")
        ids = bank.column("instance_id").to_pylist()
        if previous_ids is not None and ids[: len(previous_ids)] != previous_ids:
            raise InputError(f"{bank_dir}: the bank of round {t} does not keep every instance of round {t - 1}")
        if len(set(ids)) != len(ids):
            raise InputError(f"{bank_dir}: duplicate instance ids in the bank")
        previous_ids = ids
        bank_sizes.append((t, len(ids)))
        if (folder / "model" / "student.pt").exists() and not (folder / "eval.json").exists():
            raise InputError(f"{folder}: has a model but no eval.json")
    losses = []
    for log in sorted(run.rglob("train_log.jsonl")):
        for line in log.read_text().splitlines():
            entry = json.loads(line)
            if "loss" in entry:
                if not np.isfinite(entry["loss"]):
                    raise InputError(f"{log}: non-finite training loss")
                losses.append(entry["loss"])
    return {"run": str(run), "parquet_files": files, "manifests": manifests, "bank_sizes": bank_sizes, "epochs_logged": len(losses)}
