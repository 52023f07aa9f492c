"""The folders of a loop run: the one place in the library that knows where each step's output lies.

``pipelines/loop.mk`` writes this layout (``tests/test_layout.py`` proves the make rules agree), and
``report`` and ``check-run`` read it only through :class:`RunLayout`::

    RUN/run.json                         {"sparse": SPARSE_DIR, "val": VAL_DIR, "rounds": T, "size": SIZE,
                                          "digests": {"sparse": ..., "val": ...}} (``ss3dctl run-init``)
    RUN/sparse                           sparsify (the default SPARSE; the loop may be given another)
    RUN/round-00/model/{student,teacher}.pt   pretrain (+ train_config.json, train_log.jsonl, ...)
    RUN/round-00/d0.json                 init-density, from round 1's plain predictions
    RUN/round-00/{val-pred, eval.json}   the pretrained student on VAL
    RUN/round-TT/pred/{plain,aug,nonms}  predict (aug only where the round mines, t > 1)
    RUN/round-TT/mined                   mine (t > 1): the bank of round t (append-only: what the round added
                                         and retired, bank/_base.json -> the bank of round t-1), thresholds.json
    RUN/round-TT/refined                 refine-temporal (t > 1, TEMPORAL=1): the mined bank refined
    RUN/round-TT/broken                  break-background
    RUN/round-TT/composed                compose (not made with TRAIN_SOURCE=broken+bank)
    RUN/round-TT/model/{student,teacher}.pt   train
    RUN/round-TT/model/{external.json, checkpoint/}   or, with DETECTOR=external, external train (also round 0)
    RUN/kitti, RUN/round-TT/pred/<pass>-results  DETECTOR=external: the KITTI exports and the raw results
    RUN/round-TT/{val-pred, eval.json}   the round's student on VAL
    RUN/curated                          curate: the sparse split's own scenes with every box the run found
    RUN/report                           report (report.json and PNGs)

run.json records the content digest of the sparse and val datasets (:mod:`ss3dctl.engine.refs`);
:meth:`RunLayout.sparse` and :meth:`RunLayout.val` refuse a dataset that changed since, so a report
never mixes rounds made from one sparse split with the ground truth of another.

The bank of round t is the sparse annotations in round 1 (and in every round with ``MINE=0``),
else ``RUN/round-TT/mined``, or with ``TEMPORAL=1`` ``RUN/round-TT/refined`` (what break-background,
compose and the next round's mine then read): :meth:`RunLayout.bank_dir` is that rule, for the
loop's make rules (``ss3dctl layout banks``) and every reader alike.
"""

from __future__ import annotations

import enum
import json
import re
from dataclasses import dataclass
from pathlib import Path

from ss3dctl.errors import InputError

RUN_JSON = "run.json"
REPORT = "report"
CURATED = "curated"
PRED_PASSES = ("plain", "aug", "nonms")
# The passes a round predicts: the augmented pass serves only mining, which starts in round 2.
_ROUND_DIR = re.compile(r"round-(\d+)")


class TrainSource(enum.StrEnum):
    """What a round's ``train`` reads (Algorithm 1, lines 10-14; ``TRAIN_SOURCE`` of the loop)."""

    COMPOSED = "composed"  # compose's fixed variants, as they are (they hold no bank: no GT-sampling in train)
    BROKEN_BANK = "broken+bank"  # the broken scenes, GT-sampled from the round's bank at every step; no compose
    BOTH = "both"  # the composed variants and the broken scenes, every scene GT-sampled from the bank at every step

    @property
    def reads_composed(self) -> bool:
        return self is not TrainSource.BROKEN_BANK

    @property
    def samples_bank(self) -> bool:
        return self is not TrainSource.COMPOSED


def round_name(t: int) -> str:
    return f"round-{t:02d}"


@dataclass(frozen=True)
class RoundLayout:
    """The folders and files of round ``t`` (0 = pretraining) of a run."""

    folder: Path
    t: int

    def pred(self, pass_id: str) -> Path:
        if pass_id not in PRED_PASSES:
            raise ValueError(f"unknown prediction pass '{pass_id}'")
        return self.folder / "pred" / pass_id

    @property
    def passes(self) -> tuple[str, ...]:
        """The prediction passes the loop makes in this round."""
        if self.t == 0:
            return ()
        return PRED_PASSES if self.t >= 2 else ("plain", "nonms")

    @property
    def mined(self) -> Path:
        return self.folder / "mined"

    @property
    def thresholds(self) -> Path:
        return self.mined / "thresholds.json"

    @property
    def refined(self) -> Path:
        return self.folder / "refined"

    @property
    def broken(self) -> Path:
        return self.folder / "broken"

    @property
    def composed(self) -> Path:
        return self.folder / "composed"

    @property
    def model(self) -> Path:
        return self.folder / "model"

    @property
    def student(self) -> Path:
        return self.model / "student.pt"

    @property
    def teacher(self) -> Path:
        return self.model / "teacher.pt"

    @property
    def external(self) -> Path:
        """The record of an external detector's checkpoint (:mod:`ss3dctl.detector.external`)."""
        return self.model / "external.json"

    @property
    def trained(self) -> bool:
        """Whether the round's training finished, by the built-in or an external detector."""
        return self.student.exists() or self.external.exists()

    @property
    def val_pred(self) -> Path:
        return self.folder / "val-pred"

    @property
    def eval_json(self) -> Path:
        return self.folder / "eval.json"

    def train_data(self, source: "TrainSource | str") -> tuple[Path, ...]:
        """The folders the round's ``train`` reads with ``source`` (a :class:`TrainSource`); with
        ``source.samples_bank`` it also reads the round's bank (:meth:`RunLayout.bank_dir`)."""
        source = TrainSource(source)
        return ((self.composed,) if source.reads_composed else ()) + ((self.broken,) if source.samples_bank else ())

    def step_folders(self, temporal: bool = False) -> dict[str, Path]:
        """The step output folders of this round (each holds a manifest.json when done), in the
        order the loop makes them (``temporal``: with ``TEMPORAL=1``); a name maps to the step that
        writes it."""
        if self.t == 0:
            return {"val-pred": self.val_pred}
        out = {f"pred/{p}": self.pred(p) for p in self.passes}
        if self.t >= 2:
            out["mined"] = self.mined
            if temporal:
                out["refined"] = self.refined
        out.update({"broken": self.broken, "composed": self.composed, "val-pred": self.val_pred})
        return out


@dataclass(frozen=True)
class RunLayout:
    """A run folder of the SS3D++ loop (what ``pipelines/loop.mk`` writes)."""

    root: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))

    @property
    def run_json(self) -> Path:
        return self.root / RUN_JSON

    @property
    def default_sparse(self) -> Path:
        return self.root / "sparse"

    @property
    def report(self) -> Path:
        return self.root / REPORT

    @property
    def curated(self) -> Path:
        return self.root / CURATED

    @property
    def d0(self) -> Path:
        return self.round(0).folder / "d0.json"

    def round(self, t: int) -> RoundLayout:
        return RoundLayout(self.root / round_name(t), t)

    def rounds(self) -> dict[int, RoundLayout]:
        """The rounds present in the run folder, by number."""
        out = {}
        for p in sorted(self.root.glob("round-*")):
            m = _ROUND_DIR.fullmatch(p.name)
            if m and p.is_dir():
                out[int(m.group(1))] = RoundLayout(p, int(m.group(1)))
        return dict(sorted(out.items()))

    def bank_dir(self, t: int, sparse: Path | None, mine: bool | None = True, temporal: bool | None = False) -> Path | None:
        """The folder holding the bank of round ``t``: the one rule (``pipelines/loop.mk`` takes its
        banks from it too, through ``ss3dctl layout banks``). Round 0 has none; round 1, and every
        round with ``mine`` False (MINE=0, the "RBMM only" ablation), has the sparse annotations
        ``sparse``; a later round what it mined (``RUN/round-TT/mined``), refined with ``temporal``
        (TEMPORAL=1: ``RUN/round-TT/refined``).

        A setting given as None is read from the run folder, for readers that do not know the
        loop's settings (report, check-run, the stream, the benches): ``mine`` is whether round t
        holds a finished mine (or refine-temporal) output, ``temporal`` whether it holds a finished
        refined one. A round >= 2 that holds neither and is not finished (no eval.json: stopped,
        or still running, before its mine) has no bank yet: None."""
        if t < 1:
            return None
        r = self.round(t)
        if mine is None:
            mine = _finished(r.mined) or _finished(r.refined)
            if t >= 2 and not mine and not r.eval_json.exists():
                return None
        if temporal is None:
            temporal = _finished(r.refined)
        if t == 1 or not mine:
            return None if sparse is None else Path(sparse)
        return r.refined if temporal else r.mined

    def meta(self) -> dict:
        """``run.json`` (``{}`` if absent); a garbled one is an InputError."""
        if not self.run_json.exists():
            return {}
        data = read_json(self.run_json)
        if not isinstance(data, dict):
            raise InputError(f"{self.run_json}: is not a JSON object")
        return data

    def input_path(self, name: str) -> Path | None:
        """run.json's ``name`` dataset (``sparse`` or ``val``) as recorded, unchecked; None if absent."""
        value = self.meta().get(name)
        return Path(value) if isinstance(value, str) and value else None

    def check_input(self, name: str) -> None:
        """Refuse (StaleReferenceError) run.json's ``name`` dataset when its content differs from the
        digest run.json recorded, or none was recorded; an absent dataset is left to the caller."""
        from ss3dctl.engine.refs import check_digest, dataset_digest

        path = self.input_path(name)
        if path is None or not path.is_dir():
            return
        meta = self.meta()
        digests = meta.get("digests") if isinstance(meta.get("digests"), dict) else {}
        again = " ".join(["ss3dctl run-init", str(self.root), *(f"--{k} {meta[k]}" for k in (*RUN_INPUTS, "rounds", "size") if k in meta)])
        check_digest(self.run_json, digests.get(name), dataset_digest(path, rehash=False), path,
                     f"rerun `{again}` if that is what the run was made from, else start a new run")

    def sparse(self, override: Path | None = None) -> Path | None:
        """The run's sparse dataset: ``override``, else run.json's ``sparse`` (checked against its
        recorded digest: :meth:`check_input`), else None."""
        if override is not None:
            return Path(override)
        self.check_input("sparse")
        return self.input_path("sparse")

    def val(self) -> Path | None:
        """The run's validation dataset from run.json (checked like :meth:`sparse`), else None."""
        self.check_input("val")
        return self.input_path("val")


RUN_INPUTS = ("sparse", "val")


def init_run(run: Path, sparse: Path, val: Path | None = None, rounds: int | None = None, size: str | None = None,
             force: bool = False) -> dict:
    """Write ``RUN/run.json``: the run's sparse and val datasets with their content digests (both
    verified against their manifests), and its rounds and detector size. A run.json whose rounds were
    made from datasets of other content is not replaced unless ``force``."""
    from ss3dctl.engine.refs import dataset_digest
    from ss3dctl.engine.shards import atomic_write_json

    layout = RunLayout(run)
    paths = {"sparse": Path(sparse), **({"val": Path(val)} if val is not None else {})}
    digests = {name: dataset_digest(path) for name, path in paths.items()}
    if layout.run_json.exists() and layout.rounds() and not force:
        held = layout.meta().get("digests")
        for name, digest in digests.items():
            if isinstance(held, dict) and held.get(name) not in (None, digest):
                raise InputError(f"{layout.run_json}: the run's rounds were made from a {name} dataset of other content than "
                                 f"{paths[name]} holds now; use another run folder (or --force to record the new content)")
    record = {**{name: str(path.resolve()) for name, path in paths.items()},
              **({"rounds": int(rounds)} if rounds is not None else {}), **({"size": size} if size is not None else {}),
              "digests": digests}
    atomic_write_json(layout.run_json, record)
    return record


def _finished(folder: Path) -> bool:
    return (Path(folder) / "manifest.json").is_file()  # a step output counts once its step finished


def read_json(path: Path):
    """A JSON file's content; a missing, unreadable or garbled file is one InputError line."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: unreadable ({getattr(exc, 'strerror', None) or exc})") from None
    try:
        return json.loads(text)
    except ValueError as exc:
        raise InputError(f"{path}: not valid JSON ({exc})") from None
