"""The append-only bank (tables.bank.resolve_bank) and its self-correction (bank_revision, mine --no-revise)."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pytest

from helpers import assert_mine_option_refused, predictions_table, write_manifest, write_predictions
from ss3dctl.run.layout import init_run
from ss3dctl.tables.dataset import read_boxes
from ss3dctl.errors import InputError
from ss3dctl.geometry.augment import GlobalAugment
from ss3dctl.engine.shards import list_shards, read_shard, read_table
from ss3dctl.steps.break_background import BackgroundConfig, break_background
from ss3dctl.steps.compose import ComposeConfig, compose
from ss3dctl.steps.mine import Candidates, MineConfig, init_density, mine
from ss3dctl.steps.sparsify import SparsifyConfig, sparsify
from ss3dctl.tables.bank import bank_to_table, read_bank_table, resolve_bank

AUGMENT = {"flip_x": True, "flip_y": False, "scale": 1.05, "rotation": 0.2}
CLASSES = ["Car", "Pedestrian", "Cyclist"]
# A "Car" on empty ground (the toy scenes' objects lie at |y| <= 15): what a wrong mined instance is.
PLANTED = np.array([50.0, 35.0, -0.95, 3.9, 1.6, 1.55, 0.0])
SHIFTED = PLANTED + np.array([1.95, 0, 0, 0, 0, 0, 0])  # half a length along x: BEV IoU 1/3 with PLANTED


@pytest.fixture
def sparse_dir(tmp_path, toy_data_dir):
    out = tmp_path / "sparse"
    sparsify(toy_data_dir, out, SparsifyConfig(seed=0))
    return out


def predictions(sparse_dir, out, round_, extra=(), drop_annotated=False):
    """The hidden truth's class boxes (what a perfect teacher says), plain and augmented, plus ``extra``
    (scene, label, box) boxes; ``drop_annotated``: not the objects the sparse labels annotate."""
    gt = read_boxes(sparse_dir, "gt_boxes")
    keep = np.isin(gt.label, CLASSES)
    if drop_annotated:
        sparse = read_boxes(sparse_dir)
        annotated = set(zip(sparse.scene_id, sparse.box_index.tolist()))
        keep &= np.array([(s, int(b)) not in annotated for s, b in zip(gt.scene_id, gt.box_index)])
    rows = np.nonzero(keep)[0]
    scenes = list(gt.scene_id[rows]) + [e[0] for e in extra]
    labels = list(gt.label[rows]) + [e[1] for e in extra]
    boxes = np.concatenate([gt.boxes[rows], np.array([e[2] for e in extra]).reshape(-1, 7)])
    scores = np.full(len(labels), 0.95, np.float32)
    aug = GlobalAugment(**AUGMENT)
    return write_predictions(out, [predictions_table(scenes, labels, boxes, scores, round_=round_),
                                   predictions_table(scenes, labels, aug.apply_boxes(boxes), scores, frame="augmented", augment=AUGMENT,
                                                     round_=round_, pass_id="aug")], round_=round_)


def config(round_, **kw):
    """DCS alone decides (the planted Car has no points); the guards are off: they are not under test here."""
    from ss3dctl.mining.guards import GuardConfig

    return MineConfig(round=round_, total_rounds=10, use_dlf=False, use_dcf=False,
                      guards=GuardConfig(use_clutter_guard=False, use_teacher_guard=False), **kw)


@pytest.fixture
def round2(tmp_path, sparse_dir):
    """Round 2 mined the truth's missing objects and one planted wrong Car in scene toy-0000."""
    init_density(sparse_dir, predictions(sparse_dir, tmp_path / "pred1", 1), tmp_path / "d0.json", round_=1)
    plain = predictions(sparse_dir, tmp_path / "plain2", 2, extra=[("toy-0000", "Car", PLANTED)])
    summary = mine(sparse_dir, sparse_dir, plain, plain, tmp_path / "d0.json", tmp_path / "mined2", config(2))
    bank = read_bank_table(tmp_path / "mined2")
    planted = [r["instance_id"] for r in bank.to_pylist() if abs(r["x"] - PLANTED[0]) < 1e-3 and abs(r["y"] - PLANTED[1]) < 1e-3]
    assert len(planted) == 1 and summary["selected_total"] > 1
    return {"sparse": sparse_dir, "mined": tmp_path / "mined2", "planted": planted[0], "d0": tmp_path / "d0.json", "summary": summary}


def round3(tmp_path, r2, name, **kw):
    """Round 3: the teacher no longer predicts the planted Car (a box half a length off instead) nor
    the annotated objects; it still predicts every object round 2 mined."""
    plain = predictions(r2["sparse"], tmp_path / f"plain-{name}", 3, extra=[("toy-0000", "Car", SHIFTED)], drop_annotated=True)
    summary = mine(r2["sparse"], r2["mined"], plain, plain, r2["d0"], tmp_path / name, config(3, **kw))
    return summary, resolve_bank(tmp_path / name)


def test_the_bank_is_appended_not_rewritten(round2):
    sparse, mined = round2["sparse"], round2["mined"]
    delta = read_table(mined, "bank")
    assert set(delta.column("round_added").to_pylist()) == {2}  # only what round 2 added is stored in round 2
    assert [p.name for p in list_shards(mined, "bank")] == [p.name for p in list_shards(sparse, "scenes")]  # aligned with the scenes
    assert json.loads((mined / "bank" / "_base.json").read_text())["dataset"] == "../sparse"
    # resolved, it is the whole bank as one folder would hold it: each shard's earlier instances, then its new ones
    expected = pa.concat_tables([t for name in ("part-00000.parquet", "part-00001.parquet")
                                 for t in (read_shard(sparse / "bank" / name, "bank"), read_shard(mined / "bank" / name, "bank"))])
    resolved = resolve_bank(mined)
    assert resolved.table().equals(expected)
    assert resolved.instances == expected.num_rows == round2["summary"]["bank_after"]
    assert [f.resolve() for f in resolved.folders] == [sparse.resolve(), mined.resolve()] and resolved.max_round == 2


def test_a_changed_base_is_refused(round2):
    base = round2["mined"] / "bank" / "_base.json"
    base.write_text(json.dumps({**json.loads(base.read_text()), "digest": "0" * 64}))
    with pytest.raises(InputError, match="changed since"):
        resolve_bank(round2["mined"])


def test_check_run_sees_a_base_bank_remade_after_the_round(round2, toy_data_dir):
    from ss3dctl.tables.bank import changed_base

    assert changed_base(round2["mined"]) is None
    sparsify(toy_data_dir, round2["sparse"], SparsifyConfig(seed=1))  # the base remade, its manifest consistent
    line = changed_base(round2["mined"])
    assert line is not None and str(round2["mined"]) in line and "changed since" in line
    with pytest.raises(InputError, match="changed since"):
        resolve_bank(round2["mined"])


def test_unsupported_mined_instance_is_retired_with_its_history(tmp_path, round2):
    summary, bank = round3(tmp_path, round2, "mined3")
    assert bank.retired_ids == {round2["planted"]}
    assert summary["retired"] == {"Car": 1, "Pedestrian": 0, "Cyclist": 0} and summary["retired_by_reason"] == {"no_prediction": 1}
    retired = bank.retirements().to_pylist()
    assert len(retired) == 1 and retired[0]["retired_round"] == 3 and retired[0]["retire_reason"] == "no_prediction"
    # the history keeps it, with round and reason; the active bank does not
    history = {r["instance_id"]: r for r in bank.table(history=True).to_pylist()}
    assert history[round2["planted"]]["retired_round"] == 3 and history[round2["planted"]]["retire_reason"] == "no_prediction"
    active = bank.table().column("instance_id").to_pylist()
    assert round2["planted"] not in active and len(active) == len(history) - 1
    # annotated instances had no prediction either, and stay; every supported mined instance stays
    before = read_bank_table(round2["mined"])
    kept = set(before.column("instance_id").to_pylist()) - {round2["planted"]}
    assert kept <= set(active)
    assert any(s == "sparse_annotation" for s in before.column("source").to_pylist())
    # no longer blocking: the box half a length off the retired one is mined now
    new = read_table(tmp_path / "mined3", "bank").to_pylist()
    assert len(new) == 1 and abs(new[0]["x"] - SHIFTED[0]) < 1e-3 and new[0]["round_added"] == 3


def test_no_revise_keeps_everything(tmp_path, round2):
    summary, bank = round3(tmp_path, round2, "kept", revise=False)
    assert not bank.retired_ids and summary["retired"] == {"Car": 0, "Pedestrian": 0, "Cyclist": 0}
    assert round2["planted"] in bank.table().column("instance_id").to_pylist()
    assert read_table(tmp_path / "kept", "bank").num_rows == 0  # the shifted box overlaps the planted one: blocked


def test_retire_after_two_rounds_keeps_it_on_probation_first(tmp_path, round2):
    """--retire-after 2: round 3's teacher does not support the planted Car, which stays active (it
    still blocks the shifted box) with one strike; round 4's does not either and retires it; an
    instance supported again in round 4 leaves probation."""
    summary, bank = round3(tmp_path, round2, "mined3", retire_after=2)
    planted = round2["planted"]
    assert not bank.retired_ids and summary["retired"]["Car"] == 0 and summary["on_probation"] == {"Car": 1, "Pedestrian": 0, "Cyclist": 0}
    assert planted in bank.table().column("instance_id").to_pylist()
    assert read_table(tmp_path / "mined3", "bank").num_rows == 0  # the shifted box is still blocked
    (row,) = read_table(tmp_path / "mined3", "probation").to_pylist()
    assert row["instance_id"] == planted and row["strikes"] == 1 and row["round"] == 3 and row["reason"] == "no_prediction"

    def round4(name, extra):
        plain = predictions(round2["sparse"], tmp_path / f"plain4-{name}", 4, extra=extra, drop_annotated=True)
        s = mine(round2["sparse"], tmp_path / "mined3", plain, plain, round2["d0"], tmp_path / name, config(4, retire_after=2))
        return s, resolve_bank(tmp_path / name)

    summary, bank = round4("again", [("toy-0000", "Car", SHIFTED)])  # unsupported a second time: retired
    assert bank.retired_ids == {planted} and summary["retired"]["Car"] == 1 and read_table(tmp_path / "again", "probation").num_rows == 0
    (gone,) = bank.retirements().to_pylist()
    assert gone["retired_round"] == 4 and gone["retire_reason"] == "no_prediction" and gone["round_added"] == 2
    new = read_table(tmp_path / "again", "bank").to_pylist()
    assert len(new) == 1 and abs(new[0]["x"] - SHIFTED[0]) < 1e-3  # no longer blocked
    summary, bank = round4("back", [("toy-0000", "Car", PLANTED)])  # supported again: off probation, kept
    assert not bank.retired_ids and read_table(tmp_path / "back", "probation").num_rows == 0
    assert planted in bank.table().column("instance_id").to_pylist()


def test_a_probation_row_naming_an_instance_not_in_the_bank_is_refused(tmp_path, round2):
    from ss3dctl.engine.shards import write_parquet
    from ss3dctl.tables.probation import probation_to_table

    round3(tmp_path, round2, "mined3", retire_after=2)
    path = tmp_path / "mined3" / "probation" / "part-00000.parquet"
    write_parquet(path, probation_to_table({"instance_id": ["toy-0000/p99/r2"], "scene_id": ["toy-0000"], "label": ["Car"], "round": [3], "strikes": [1],
                                           "reason": ["dcs"], "match_iou": [0.4]}), "probation", "mine", 3)
    write_manifest(tmp_path / "mined3", "mine", 3)
    plain = predictions(round2["sparse"], tmp_path / "plain4", 4, drop_annotated=True)
    with pytest.raises(InputError, match="probation names instance 'toy-0000/p99/r2', which the bank does not hold active"):
        mine(round2["sparse"], tmp_path / "mined3", plain, plain, round2["d0"], tmp_path / "mined4", config(4, retire_after=2))
    assert not (tmp_path / "mined4" / "manifest.json").exists()


def test_break_background_compose_and_training_skip_retired(tmp_path, round2):
    from ss3dctl.detector.fit import read_bank

    round3(tmp_path, round2, "mined3")
    planted, mined3 = round2["planted"], tmp_path / "mined3"
    nonms = predictions(round2["sparse"], tmp_path / "nonms3", 3)
    break_background(round2["sparse"], nonms, mined3, tmp_path / "broken", BackgroundConfig(round=3))
    broken = read_boxes(tmp_path / "broken")
    assert planted not in set(broken.instance_id) and len(broken) == resolve_bank(mined3).instances
    # with the bank of round 2 (before the retirement) it is restored as foreground
    break_background(round2["sparse"], predictions(round2["sparse"], tmp_path / "nonms2", 2), round2["mined"], tmp_path / "broken2",
                     BackgroundConfig(round=2))
    assert planted in set(read_boxes(tmp_path / "broken2").instance_id)
    compose(tmp_path / "broken", mined3, tmp_path / "composed", ComposeConfig(variants=3, round=3))
    composed = read_boxes(tmp_path / "composed")
    assert (composed.source == "sampled").any() and planted not in set(composed.instance_id)
    active = lambda folder: set(read_bank_table(folder, columns=["instance_id"]).column("instance_id").to_pylist())  # noqa: E731
    assert planted not in active(mined3) and planted in active(round2["mined"])
    assert planted not in set(read_bank(mined3).instance_id)  # GT-sampling in training


def test_report_counts_retired_and_how_many_were_wrong(tmp_path, round2):
    from ss3dctl.run.bank_quality import retired_errors

    round3(tmp_path, round2, "mined3")
    out = retired_errors(tmp_path / "mined3", read_boxes(round2["sparse"], "gt_boxes"), 3)
    assert out["Car"]["retired"] == 1 and out["Car"]["background"] == 1 and out["Car"]["wrong_share"] == 1.0
    assert out["Car"]["by_reason"] == {"no_prediction": 1}
    assert out["Pedestrian"]["retired"] == 0 and out["Pedestrian"]["wrong_share"] is None
    assert retired_errors(round2["mined"], read_boxes(round2["sparse"], "gt_boxes"), 2)["Car"]["retired"] == 0


def test_revise_instances_reasons():
    """Pure: supported kept, unsupported retired with the failing criterion, annotations never."""
    from ss3dctl.mining.revision import criterion_failures, revise_instances

    car = [10.0, 0.0, -0.8, 4.0, 1.8, 1.5, 0.0]
    far = [30.0, 5.0, -0.8, 4.0, 1.8, 1.5, 0.0]
    other = [20.0, -5.0, -0.8, 4.0, 1.8, 1.5, 0.0]
    bank = bank_to_table(["a", "m1", "m2", "m3"], "s0", ["Car"] * 4, np.array([car, car, far, other]),
                         ["sparse_annotation", "pseudo", "pseudo", "pseudo"], round_added=[0, 2, 2, 2], score=0.9, num_points=10,
                         difficulty=-1, points=[np.zeros((10, 4), np.float32)] * 4)
    cand = Candidates(scene_id=["s0", "s0"], label=["Car", "Car"], boxes=[np.array(car), np.array(far)], score=[0.9, 0.3],
                      cls_loss=[0.1, 1.2], consistency=[0.9, 0.9], num_points=[10, 10])
    report = {c: {"dlf": {"lambda_u": 0.69}, "dcs": {"lambda_v": 0.5}, "dcf": {"lambda_k": 5.0}} for c in CLASSES}
    fails = criterion_failures(cand.label, cand.cls_loss, cand.consistency, cand.num_points, report, MineConfig(round=3, total_rounds=10))
    assert fails["dlf"].tolist() == [False, True] and not fails["dcs"].any() and not fails["dcf"].any()
    supported = ~(fails["dlf"] | fails["dcs"] | fails["dcf"])
    retire, table, probation = revise_instances(bank, cand, supported, fails, 3, 0.5)
    assert retire.tolist() == [False, False, True, True]  # m1 supported; m2's match fails DLF; m3 has no match
    assert probation.num_rows == 0
    rows = {r["instance_id"]: r for r in table.to_pylist()}
    assert rows["m2"]["retire_reason"] == "dlf" and rows["m2"]["match_iou"] == pytest.approx(1.0)
    assert rows["m2"]["cls_loss"] == pytest.approx(1.2)
    assert rows["m3"]["retire_reason"] == "no_prediction" and rows["m3"]["cls_loss"] is None
    # a class withheld by the weak-teacher guard is not revised
    retire, table, _ = revise_instances(bank, cand, supported, fails, 3, 0.5, skip_classes=("Car",))
    assert not retire.any() and table.num_rows == 0
    # retire after 3 rounds: m2 and m3 wait on probation (m3 already had one strike), nothing retired
    before = {"m3": {"instance_id": "m3", "scene_id": "s0", "label": "Car", "round": 2, "strikes": 1, "reason": "dcs", "match_iou": 0.6}}
    retire, table, probation = revise_instances(bank, cand, supported, fails, 3, 0.5, probation_before=before, retire_after=3)
    assert not retire.any() and table.num_rows == 0
    rows = {r["instance_id"]: r for r in probation.to_pylist()}
    assert set(rows) == {"m2", "m3"} and rows["m2"]["strikes"] == 1 and rows["m3"]["strikes"] == 2
    assert rows["m2"]["reason"] == "dlf" and rows["m3"]["reason"] == "no_prediction" and rows["m3"]["round"] == 3
    # the third strike retires m3; a withheld class keeps its probation rows as they were
    retire, table, probation = revise_instances(bank, cand, supported, fails, 4, 0.5, probation_before=rows, retire_after=3)
    assert retire.tolist() == [False, False, False, True] and table.column("instance_id").to_pylist() == ["m3"]
    assert probation.to_pylist() == [{**rows["m2"], "round": 4, "strikes": 2}]
    _, table, probation = revise_instances(bank, cand, supported, fails, 4, 0.5, skip_classes=("Car",), probation_before=rows, retire_after=3)
    assert table.num_rows == 0 and sorted(probation.to_pylist(), key=str) == sorted(rows.values(), key=str)


def test_check_run_command_names_the_round_whose_base_was_remade(tmp_path, toy_data_dir):
    """check-run on a run folder whose sparse bank was remade after round 2 mined from it: exit 2, one
    problem line naming run.json (its sparse changed) and one naming round 2's bank; before the remake the run is sound."""
    from click.testing import CliRunner

    from ss3dctl.cli import main
    from ss3dctl.run.layout import RunLayout

    run = tmp_path / "run"
    layout = RunLayout(run)
    sparsify(toy_data_dir, run / "sparse", SparsifyConfig(seed=0))
    init_run(run, run / "sparse", toy_data_dir, rounds=2)
    init_density(run / "sparse", predictions(run / "sparse", tmp_path / "pred1", 1), layout.d0, round_=1)
    plain = predictions(run / "sparse", tmp_path / "plain2", 2)
    mined = layout.round(2).folder / "mined"
    mine(run / "sparse", run / "sparse", plain, plain, layout.d0, mined, config(2))

    def check():
        r = CliRunner().invoke(main, ["--quiet", "check-run", str(run)])
        assert "Traceback" not in r.output
        return r.exit_code, [line for line in r.stderr.splitlines() if line.startswith("problem: ")]

    assert check() == (0, [])
    sparsify(toy_data_dir, run / "sparse", SparsifyConfig(seed=1))  # the base remade, its manifest consistent
    code, lines = check()
    # run.json's sparse dataset and round 2's base bank both changed since they were recorded
    assert code == 2 and len(lines) == 2, lines
    assert str(layout.run_json) in lines[0] and "changed since" in lines[0]
    assert str(mined) in lines[1] and "changed since" in lines[1]


@pytest.mark.parametrize("value", ["0", "-1"])
def test_mine_cli_refuses_retire_after_below_1_and_writes_nothing(tmp_path, value):
    assert_mine_option_refused(tmp_path, "--retire-after", value)


def test_mine_cli_retire_after_reaches_the_step(tmp_path, round2):
    from click.testing import CliRunner

    from ss3dctl.cli import main

    plain = predictions(round2["sparse"], tmp_path / "plain3", 3, extra=[("toy-0000", "Car", SHIFTED)], drop_annotated=True)
    out = tmp_path / "mined3"
    result = CliRunner().invoke(main, ["--quiet", "mine", str(round2["sparse"]), "--bank", str(round2["mined"]), "--plain", str(plain),
                                       "--aug", str(plain), "--d0", str(round2["d0"]), "--out", str(out), "--round", "3", "--rounds", "10",
                                       "--no-dlf", "--no-dcf", "--no-clutter-guard", "--no-teacher-guard", "--retire-after", "2"])
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["retire_after"] == 2 and summary["on_probation"]["Car"] == 1 and summary["retired"]["Car"] == 0
    assert read_table(out, "probation").column("instance_id").to_pylist() == [round2["planted"]]


def test_report_text_shows_what_waits_on_probation():
    from ss3dctl.run.report import format_rounds

    retired = {c: {"retired": n, "wrong": 0, "wrong_share": 0.0 if n else None} for c, n in zip(CLASSES, (3, 0, 1))}
    rows = [{"round": 3, "retired": retired}, {"round": 4, "retired": retired, "on_probation": {"Car": 7, "Pedestrian": 0, "Cyclist": 2}}]
    lines = [line for line in format_rounds({"rounds": rows}).splitlines() if line.startswith(("    3 |", "    4 |")) and "Car 3/0" in line]
    assert len(lines) == 2 and "probation" not in lines[0]
    assert lines[1].endswith("| on probation Car 7 Ped 0 Cyc 2")


def test_retired_returns_finds_a_retired_instance_mined_again(tmp_path, round2, capsys):
    """Round 3 retires the planted Car and mines the shifted box; round 4's teacher predicts the planted
    Car again (not the shifted one): the shifted box is retired, the planted Car mined again at its
    place, so round 3's retirement came back the next round and round 4's did not."""
    import importlib.util
    from pathlib import Path

    from ss3dctl.run.bank_quality import retired_returns
    from ss3dctl.run.layout import RunLayout

    run = tmp_path / "run"
    layout = RunLayout(run)
    sparse = round2["sparse"]
    plain3 = predictions(sparse, tmp_path / "plain3", 3, extra=[("toy-0000", "Car", SHIFTED)], drop_annotated=True)
    mine(sparse, round2["mined"], plain3, plain3, round2["d0"], layout.round(3).folder / "mined", config(3))
    plain4 = predictions(sparse, tmp_path / "plain4", 4, extra=[("toy-0000", "Car", PLANTED)], drop_annotated=True)
    summary = mine(sparse, layout.round(3).folder / "mined", plain4, plain4, round2["d0"], layout.round(4).folder / "mined", config(4))
    assert summary["retired"]["Car"] == 1
    out = retired_returns(layout.round(4).folder / "mined", read_boxes(sparse, "gt_boxes"))
    assert sorted(out) == [3, 4]
    total = lambda when: sum(n for kinds in when.values() for n in kinds.values())  # noqa: E731
    assert out[3]["next_round"]["Car"]["background"] == 1 and total(out[3]["next_round"]) == 1  # the planted Car, wrong, back
    assert total(out[3]["later"]) == 0 and total(out[3]["never"]) == 0
    assert out[4]["never"]["Car"]["background"] == 1 and total(out[4]["never"]) == 1 and total(out[4]["next_round"]) == 0
    # the bench script reads the run's newest mine output and the sparse split's hidden truth
    (run / "sparse").symlink_to(sparse.resolve())
    spec = importlib.util.spec_from_file_location("retired_returns", Path(__file__).resolve().parents[1] / "bench" / "retired_returns.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    returns_main = script.main
    assert returns_main([str(run)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[1].split()[:5] == ["3", "|", "1", "|", "1"] and lines[3].startswith("  all |       1 |       1     1 100.0%")
    assert returns_main([str(tmp_path / "nowhere")]) == 2
