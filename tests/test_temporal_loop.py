"""TEMPORAL=1 in the loop: refine-temporal runs after mine, and its refined bank is what
break-background, compose and the next round's mine read (make -n; the layout of ss3dctl.run.layout)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from ss3dctl.run.layout import RunLayout, init_run
from ss3dctl.engine.tables_step import write_tables
from test_layout import expected, loop_commands, option, outputs, targets


def _rounds(run, temporal: int | None, **settings) -> list[list[str]]:
    """`make -n rounds T=3`'s commands, each once (the round-N sub-makes of -n each print the rounds before theirs)."""
    settings = settings if temporal is None else {"TEMPORAL": temporal, **settings}
    commands = loop_commands(run, ["rounds"], T=3, **settings)
    return [argv for i, argv in enumerate(commands) if argv not in commands[:i]]


def test_make_n_rounds_temporal_refines_every_mining_round(tmp_path):
    layout = RunLayout(tmp_path / "run")
    commands = _rounds(layout.root, 1)
    steps = [argv[0] for argv in commands]
    refines = [argv for argv in commands if argv[0] == "refine-temporal"]
    assert [int(option(a, "--round")) for a in refines] == [2, 3]  # round 1 mines nothing, so nothing to refine
    sparse = str(layout.default_sparse)
    for argv in refines:
        t = int(option(argv, "--round"))
        assert argv[1] == sparse and option(argv, "--bank") == str(layout.round(t).mined)
        assert option(argv, "--out") == str(layout.round(t).refined) == str(layout.bank_dir(t, sparse, temporal=True))
        # it runs after the round's mine and before its break-background
        mine_at = next(i for i, a in enumerate(commands) if a[0] == "mine" and option(a, "--round") == str(t))
        break_at = next(i for i, a in enumerate(commands) if a[0] == "break-background" and option(a, "--round") == str(t))
        assert mine_at < commands.index(argv) < break_at
    for t in (2, 3):
        for step in ("break-background", "compose"):
            argv = next(a for a in commands if a[0] == step and option(a, "--round") == str(t))
            assert option(argv, "--bank") == str(layout.round(t).refined)
    mine3 = next(a for a in commands if a[0] == "mine" and option(a, "--round") == "3")
    assert option(mine3, "--bank") == str(layout.round(2).refined)  # the previous bank is the refined one
    assert steps[-1] == "report"


def test_make_n_rounds_without_temporal_is_unchanged(tmp_path):
    layout = RunLayout(tmp_path / "run")
    plain, off = _rounds(layout.root, 0), _rounds(layout.root, None)
    assert plain == off and not any(a[0] == "refine-temporal" for a in plain)
    for argv in plain:
        if argv[0] in ("break-background", "compose", "mine") and option(argv, "--round") != "1":
            assert "/refined" not in option(argv, "--bank")


def test_temporal_with_mine_0_keeps_the_sparse_bank(tmp_path):
    layout = RunLayout(tmp_path / "run")
    commands = _rounds(layout.root, 1, MINE=0)
    assert not any(a[0] in ("mine", "refine-temporal") for a in commands)
    assert {option(a, "--bank") for a in commands if a[0] in ("break-background", "compose")} == {str(layout.default_sparse)}


def test_loop_mk_writes_the_temporal_layout(tmp_path):
    """Every step's folders, as layout.py says, with the refined bank in place of the mined one."""
    layout = RunLayout(tmp_path / "run")
    sparse = layout.default_sparse
    want = expected(layout)
    for t in (1, 2):
        for step in ("break-background", "compose"):
            want[(step, t, "bank")] = str(layout.bank_dir(t, sparse, temporal=True))
    want[("refine-temporal", 2, "")] = str(layout.round(2).refined)
    want[("refine-temporal", 2, "bank")] = str(layout.round(2).mined)
    got = outputs(loop_commands(layout.root, targets(layout), TEMPORAL=1), tmp_path / "val")
    assert got == want
    assert got[("break-background", 2, "bank")] == str(layout.round(2).refined) != str(layout.round(2).mined)
    loop_commands(layout.root, [layout.round(2).refined / "manifest.json"])  # a make target, with TEMPORAL=0 too


def test_layout_temporal_paths():
    tmp = Path("/r")
    layout = RunLayout(tmp)
    assert layout.round(2).refined == tmp / "round-02" / "refined"
    assert layout.bank_dir(1, tmp / "s", temporal=True) == tmp / "s"
    assert layout.bank_dir(2, tmp / "s", temporal=True) == tmp / "round-02" / "refined"
    assert layout.bank_dir(2, tmp / "s", mine=False, temporal=True) == tmp / "s"
    assert list(layout.round(2).step_folders(temporal=True)) == ["pred/plain", "pred/aug", "pred/nonms", "mined", "refined",
                                                                   "broken", "composed", "val-pred"]
    assert "refined" not in layout.round(1).step_folders(temporal=True)


def _bank_folder(folder, step, ids, scene="s0", round_=2):
    from ss3dctl.tables.bank import bank_to_table

    n = len(ids)
    boxes = np.tile([10.0, 0.0, -0.9, 4.0, 1.8, 1.5, 0.0], (n, 1))
    table = bank_to_table(ids, [scene] * n, ["Car"] * n, boxes, "pseudo", round_added=round_, score=0.9, num_points=0,
                          difficulty=-1, points=[np.zeros((0, 4), np.float32)] * n, cls_loss=0.1, consistency=0.9)
    write_tables(folder, step, [{"bank": table}], round_=round_)
    return table


def test_report_and_check_run_read_the_refined_bank(tmp_path):
    """What report and check-run take as a round's bank (layout.bank_dir with the settings read from
    the run folder): the refined one where refine-temporal made it."""
    layout = RunLayout(tmp_path / "run")
    held = lambda t, sparse: layout.bank_dir(t, sparse, mine=None, temporal=None)  # noqa: E731
    sparse = tmp_path / "sparse"
    _bank_folder(sparse, "sparsify", ["a"], round_=0)
    for t in (1, 2):
        layout.round(t).folder.mkdir(parents=True)
    _bank_folder(layout.round(2).mined, "mine", ["a", "b"])
    assert held(0, sparse) is None
    assert held(1, sparse) == sparse
    assert held(2, sparse) == layout.round(2).mined  # TEMPORAL=0
    _bank_folder(layout.round(2).refined, "refine-temporal", ["a", "b", "c"])
    assert held(2, sparse) == layout.round(2).refined

    from ss3dctl.run.checks import check_run

    init_run(layout.root, sparse)
    _bank_folder(layout.round(3).mined, "mine", ["a", "b", "c", "d"], round_=3)
    result = check_run(layout.root)
    assert result["bank_sizes"] == [(1, 1), (2, 3), (3, 4)]  # round 2: the refined bank's size, not the mined one's (2)
    assert result["problems"] == []
    (layout.round(4).folder / "pred").mkdir(parents=True)  # a round stopped before its mine: no bank yet, not the sparse one
    assert held(4, sparse) is None
    result = check_run(layout.root)
    assert result["bank_sizes"] == [(1, 1), (2, 3), (3, 4)] and result["problems"] == []
    shutil.rmtree(layout.round(4).folder)
    _bank_folder(layout.round(3).refined, "refine-temporal", ["a", "d"], round_=3)  # drops b, c of round 2
    problems = check_run(layout.root)["problems"]
    assert any(str(layout.round(3).refined) in line and "does not keep every instance" in line for line in problems), problems


def test_report_measures_the_refined_bank_and_the_bank_as_mined(tmp_path):
    from ss3dctl.run.report import build_report, format_rounds
    from ss3dctl.tables.bank import bank_to_table
    from ss3dctl.tables.boxes import boxes_to_table, make_boxes

    truth = np.array([[10.0, 0.0, -0.9, 4.0, 1.8, 1.5, 0.0], [20.0, 5.0, -0.9, 4.2, 1.9, 1.6, 0.5]])
    sparse = tmp_path / "sparse"
    write_tables(sparse, "sparsify", [{
        "gt_boxes": boxes_to_table(make_boxes(["s0", "s0"], ["Car", "Car"], truth, difficulty=[0, 0], num_points=[50, 50])),
        "bank": bank_to_table(["a"], ["s0"], ["Car"], truth[:1], "sparse_annotation", round_added=0, score=1.0,
                              num_points=0, difficulty=0, points=[np.zeros((0, 4), np.float32)])}], round_=0)
    layout = RunLayout(tmp_path / "run")
    layout.root.mkdir()
    init_run(layout.root, sparse)

    def bank(folder, step, second):
        write_tables(folder, step, [{"bank": bank_to_table(["a", "b"], ["s0", "s0"], ["Car", "Car"], np.stack([truth[0], second]),
                                                           ["sparse_annotation", "pseudo"], round_added=[0, 2], score=[1.0, 0.8], num_points=0,
                                                           difficulty=[0, -1], points=[np.zeros((0, 4), np.float32)] * 2)}], round_=2)

    small = truth[1].copy()
    small[3:6] *= 0.75  # as mined: too small (3D IoU 0.42 < 0.7); refined: the true size
    bank(layout.round(2).mined, "mine", small)
    bank(layout.round(2).refined, "refine-temporal", truth[1])
    report = build_report(layout.root)
    r2 = next(r for r in report["rounds"] if r["round"] == 2)
    assert r2["bank"]["Car"]["precision"] == 1.0 and r2["bank_before_refinement"]["Car"]["precision"] == 0.5
    assert "after refine-temporal" in format_rounds(report)
    shutil.rmtree(layout.round(2).refined)  # TEMPORAL=0: the mined bank, and nothing before refinement
    r2 = next(r for r in build_report(layout.root)["rounds"] if r["round"] == 2)
    assert r2["bank"]["Car"]["precision"] == 0.5 and "bank_before_refinement" not in r2

    # A round stopped before its mine (only its predictions so far) has no bank yet: it is not shown as the sparse one.
    (layout.round(3).folder / "pred").mkdir(parents=True)
    r3 = next(r for r in build_report(layout.root)["rounds"] if r["round"] == 3)
    assert "bank" not in r3 and "mined" not in r3
    # A finished round that mined nothing (MINE=0) holds the sparse bank.
    shutil.rmtree(layout.round(2).mined)
    layout.round(2).eval_json.write_text("{}")
    r2 = next(r for r in build_report(layout.root)["rounds"] if r["round"] == 2)
    assert r2["bank"]["Car"]["instances"] == 1 and r2["bank"]["Car"]["precision"] == 1.0 and "mined" not in r2
