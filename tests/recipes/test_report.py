import json
import runpy
import sys
from pathlib import Path

import pytest

from sandwich_rl.evaluation import RecordStore

SCRIPT = Path(__file__).resolve().parents[2] / "recipes" / "report.py"


def fake_record(condition, arm, seed, episode, success, final_distance=0.1):
    states = [[0.0, 0.0, 1.0, 1.0, 0, 0, 0], [1.0, 1.0, 2.0, 2.0, 0, 0, 0]]
    return {"condition": condition, "arm": arm, "seed": seed, "episode": episode, "success": success,
            "cycles_used": 2, "final_distance": final_distance, "adapt_loss": [None, 0.5], "prediction_error": [None, 0.4],
            "wall_time": 1.0, "num_trainable": {"frozen": 0, "sandwich": 99_520, "predfirst": 3_660_000}[arm],
            "skipped_steps": 0, "checkpoint_hash": "x", "code_version": "y", "start_state": states[0],
            "goal_state": states[1], "states": states,
            **({"success_tests": {"block": success}} if condition.startswith("push") else {})}


def test_report_writes_tables_and_figures_with_hand_computed_numbers(tmp_path, monkeypatch, capsys):
    store = RecordStore(tmp_path)
    outcomes = {"frozen": [[True, False], [True, True]], "sandwich": [[True, True], [True, True]],
                "predfirst": [[False, False], [True, False]]}
    for arm, seeds in outcomes.items():
        for seed, eps in enumerate(seeds):
            for e, ok in enumerate(eps):
                store.write(fake_record("pusht/kv2x", arm, seed, e, ok, final_distance=0.2 if ok else 1.0))
    monkeypatch.setattr(sys, "argv", ["report.py", "--runs", str(tmp_path)])
    runpy.run_path(str(SCRIPT), run_name="__main__")
    report = (tmp_path / "report" / "report.md").read_text()
    # frozen: seeds 50, 100 -> 75.0 ± 35.4; sandwich 100 ± 0 (best, bold); predfirst 0, 50 -> 25.0 ± 35.4
    assert "| pusht/kv2x | 75.0 ± 35.4 | 25.0 ± 35.4 | **100.0 ± 0.0** | +25.0 | 53.2 / 80.8 / 91.2 / 88.4 |" in report
    # paired: sandwich - frozen per seed = 50, 0 -> 25.0 ± 25.0 over 2 pairs
    assert "| All 1 primary | +25.0 ± 25.0 |" in report
    # by shift type: kv2x is a dynamics condition; Ours − pf per seed = 100, 50 -> +75.0 ± 25.0, two wins
    assert "| dynamics (1) | +25.0 ± 25.0 (1 / 1 / 0) | +75.0 ± 25.0 (2 / 0 / 0) | 2 | +0.5 ± 1.3 |" in report
    assert "(2.7%)" in report
    # final distance, 0.2 on a success and 1.0 on a failure: frozen (3 x 0.2 + 1) / 4, predfirst (0.2 + 3) / 4
    assert "| pusht/kv2x | 0.4 | 0.8 | 0.2 |" in report
    for fig in ("success.png", "prediction_error.png", "trajectories.png", "benchmark.png"):
        assert (tmp_path / "report" / fig).stat().st_size > 1000
    assert "tabular" in (tmp_path / "report" / "tables.tex").read_text()


def test_cube_records_make_table_iv_with_the_redrawn_starts_counted(tmp_path, monkeypatch):
    store = RecordStore(tmp_path)
    for arm, wins in {"frozen": [True, False], "sandwich": [True, True]}.items():
        for e, ok in enumerate(wins):
            for condition in ("cube/camera10", "cube/none"):
                record = fake_record(condition, arm, 0, e, ok)
                record["states"] = [[0.0] * 48, [0.1] * 48]
                store.write({**record, "start_state": record["states"][0], "goal_state": record["states"][1],
                             "excluded_starts": e})  # 0 and 1 per pair of episodes
    monkeypatch.setattr(sys, "argv", ["report.py", "--runs", str(tmp_path)])
    runpy.run_path(str(SCRIPT), run_name="__main__")
    report = (tmp_path / "report" / "report.md").read_text()
    table = report[report.index("Table IV: OGBench-Cube"):]
    assert table.index("| cube/none |") < table.index("| cube/camera10 |")  # no shift first
    assert "| cube/none | 50.0 | **100.0** | +50.0 | 62.7 / 60.7 / 64.0 / 60.7 |" in table
    # the paper column of the average row: (62.7 + 54.0) / 2, (60.7 + 51.3) / 2, (64.0 + 52.0) / 2, (60.7 + 56.0) / 2
    assert "| *average* | *50.0* | *100.0* | *+50.0* | 58.4 / 56.0 / 58.0 / 58.4 |" in table
    assert "redrawn before the episode (LeWorldModel protocol): 4 over 8 episodes" in report
    assert "| Cube (2) | +50.0 ± 0.0 | 2 |" in report
    assert "OGBench-Cube" in (tmp_path / "report" / "tables.tex").read_text()


def test_an_interim_report_marks_the_cells_still_running(tmp_path, monkeypatch):
    store = RecordStore(tmp_path)
    (tmp_path / "grid.json").write_text(json.dumps({
        "conditions": ["pusht/kv2x"], "arms": ["frozen", "sandwich"], "settings": {"episodes": 2, "seeds": [0, 1]}}))
    for seed in (0, 1):
        for e in (0, 1):
            store.write(fake_record("pusht/kv2x", "frozen", seed, e, True))
    store.write(fake_record("pusht/kv2x", "sandwich", 0, 0, False))  # 1 of its 4 episodes
    monkeypatch.setattr(sys, "argv", ["report.py", "--runs", str(tmp_path)])
    runpy.run_path(str(SCRIPT), run_name="__main__")
    report = (tmp_path / "report" / "report.md").read_text()
    assert "**Interim:** 5 of the 8 episodes the grids plan." in report
    assert "| pusht/kv2x | **100.0 ± 0.0** | 0.0 (1/4) | -100.0 |" in report  # finished cells carry no mark
    assert "wall time per episode: mean 1.0 s, 0.1 core-minutes in all." in report  # a short run in minutes
    assert "By CPU" not in report  # these records name no machine
    # --arms reports the finished arms alone: no interim mark, no column for the running arm
    monkeypatch.setattr(sys, "argv", ["report.py", "--runs", str(tmp_path), "--arms", "frozen", "--out", str(tmp_path / "f")])
    runpy.run_path(str(SCRIPT), run_name="__main__")
    report = (tmp_path / "f" / "report.md").read_text()
    assert "4 episodes; seeds [0, 1]; arms ['frozen']" in report and "Interim" not in report
    assert "| pusht/kv2x | 100.0 ± 0.0 | – |" in report  # one arm: nothing is best, nothing bold
    # --seeds reports those seeds alone, and what the grid plans for them
    monkeypatch.setattr(sys, "argv", ["report.py", "--runs", str(tmp_path), "--seeds", "1", "--arms", "frozen",
                                      "--out", str(tmp_path / "s")])
    runpy.run_path(str(SCRIPT), run_name="__main__")
    report = (tmp_path / "s" / "report.md").read_text()
    assert "2 episodes; seeds [1]; arms ['frozen']" in report and "Interim" not in report
    monkeypatch.setattr(sys, "argv", ["report.py", "--runs", str(tmp_path), "--seeds", "0", "--out", str(tmp_path / "z")])
    runpy.run_path(str(SCRIPT), run_name="__main__")
    assert "**Interim:** 3 of the 4 episodes the grids plan." in (tmp_path / "z" / "report.md").read_text()
    # a filter that leaves nothing says what the runs do hold
    monkeypatch.setattr(sys, "argv", ["report.py", "--runs", str(tmp_path), "--seeds", "7", "--out", str(tmp_path / "n")])
    with pytest.raises(SystemExit, match=r"seeds \[7\] under .*: they hold arms \['frozen', 'sandwich'\], seeds \[0, 1\]"):
        runpy.run_path(str(SCRIPT), run_name="__main__")


def test_push_records_of_the_old_block_only_test_are_rescored_and_shown_under_both(tmp_path, monkeypatch):
    store = RecordStore(tmp_path)
    for e, ok in enumerate([True, True, False, False]):
        old = fake_record("pusht/none", "frozen", 0, e, ok)
        del old["success_tests"]
        if e == 0:  # agent and block both on the goal after the first block
            old["states"] = [old["states"][0], old["goal_state"]]
        else:  # the block on the goal, the agent 100 px away
            old["states"] = [old["states"][0], [101.0, 1.0, *old["goal_state"][2:]]]
        store.write(old)
    monkeypatch.setattr(sys, "argv", ["report.py", "--runs", str(tmp_path)])
    runpy.run_path(str(SCRIPT), run_name="__main__")
    report = (tmp_path / "report" / "report.md").read_text()
    assert "| pusht/none | 25.0 |" in report  # AdaJEPA's test re-scored: only episode 0; one arm, none bold
    assert "4 of these 4 episodes were recorded while the block-only test" in report and "lower bound" in report
    block = report.split("### Push conditions under the block-only test")[1]
    assert "| pusht/none | 50.0 |" in block  # the block-only test, as recorded


def test_table_v_pairs_each_ablation_with_full_and_shows_the_papers_column(tmp_path, monkeypatch):
    store = RecordStore(tmp_path)
    cond = "medium_maze/blur0.57+damping50x"
    outcomes = {"sandwich": [[True, True, False], [True, False, False]],
                "sandwich-no-out": [[False, True, False], [False, False, True]],
                "frozen": [[False, False, False], [False, False, False]]}
    for arm, seeds in outcomes.items():
        for seed, eps in enumerate(seeds):
            for e, ok in enumerate(eps):
                store.write({**fake_record(cond, "frozen" if arm == "frozen" else "sandwich", seed, e, ok), "arm": arm})
    monkeypatch.setattr(sys, "argv", ["report.py", "--runs", str(tmp_path)])
    runpy.run_path(str(SCRIPT), run_name="__main__")
    report = (tmp_path / "report" / "report.md").read_text()
    table = report[report.index(f"### Table V: residual-pathway ablation, {cond}"):]
    # Full: seeds 66.7, 33.3 -> 50.0 ± 16.7; -r_out: 33.3, 33.3 -> 33.3 ± 0.0, per-seed Δ -33.3, 0 -> -16.7 ± 16.7;
    # episodes: -r_out won (seed 1, ep 2), lost (seed 0, ep 0) and (seed 1, ep 0) -> +1 / -2 of 6, p = 1.00
    assert "| Full (Ours) | 50.0 ± 16.7 | – | – | 65.6 ± 6.2 |" in table
    assert "| −r_out | 33.3 ± 0.0 | -16.7 ± 16.7 | +1 / −2 of 6 (1.00) | 56.4 ± 2.2 |" in table
    assert "| Frozen | 0.0 ± 0.0 | -50.0 ± 16.7 | +0 / −3 of 6 (0.25) | – |" in table


def test_compound_shifts_at_the_papers_blur_scale_are_table_ii_rows_with_the_papers_ratio(tmp_path, monkeypatch):
    store = RecordStore(tmp_path)
    outcomes = {  # (condition, arm) -> seeds of episodes
        ("medium_maze/blur0.57+damping50x", "frozen"): [[False, False], [True, False]],
        ("medium_maze/blur0.57+damping50x", "predfirst"): [[True, False], [False, False]],
        ("medium_maze/blur0.57+damping50x", "sandwich"): [[True, True], [True, False]],
        ("medium_maze/blur0.57+density10x", "frozen"): [[True, False], [True, False]],
        ("medium_maze/blur0.57+density10x", "predfirst"): [[False, False], [False, False]],
        ("medium_maze/blur0.57+density10x", "sandwich"): [[True, False], [True, True]],
    }
    for (cond, arm), seeds in outcomes.items():
        for seed, eps in enumerate(seeds):
            for e, ok in enumerate(eps):
                store.write(fake_record(cond, arm, seed, e, ok))
    monkeypatch.setattr(sys, "argv", ["report.py", "--runs", str(tmp_path)])
    runpy.run_path(str(SCRIPT), run_name="__main__")
    report = (tmp_path / "report" / "report.md").read_text()
    table = report[report.index("### Table II: compound conditions"):]
    # damping: frozen 0, 50 -> 25.0 ± 35.4; predfirst 50, 0; sandwich 100, 50 -> 75.0 ± 35.4; the paper's σ = 2 row
    assert ("| medium_maze/blur0.57+damping50x | 25.0 ± 35.4 | 25.0 ± 35.4 | **75.0 ± 35.4** | +50.0 "
            "| 46.8 / 54.0 / 56.0 / 65.6 |") in table
    assert "| medium_maze/blur0.57+density10x | 50.0 ± 0.0 | 0.0 ± 0.0 | **75.0 ± 35.4** |" in table
    assert "medium_maze/blur0.57+density10x: shown beside the paper's σ = 2 px row" in table
    assert "Other conditions" not in report
    # by episode (damping d, density D; seed, episode): Ours beats Frozen on d00, d01, D11 and loses none;
    # it beats predfirst on d01, d10, D00, D10, D11 and loses none. McNemar: 2 / 2^3, 2 / 2^5
    assert "| Compound (2) | +3 / −0 of 8 (0.25) | +5 / −0 of 8 (0.06) |" in report
    # and each compound shift on a row of its own after their pool: damping d00, d01 won against Frozen;
    # density D11; per seed, damping 100 - 0 and 50 - 50, density 50 - 50 and 100 - 50
    assert "| medium_maze/blur0.57+damping50x | +2 / −0 of 4 (0.50) |" in report
    assert "| medium_maze/blur0.57+density10x | +1 / −0 of 4 (1.00) |" in report
    assert "| medium_maze/blur0.57+damping50x | +50.0 ± 50.0 |" in report
    assert "| medium_maze/blur0.57+density10x | +25.0 ± 25.0 |" in report
    # averages: Sandwich 75.0, Frozen 37.5, predfirst 12.5; the paper's rows: 53.2 / 42.8 and 53.2 / 46.6
    assert "- compound: Sandwich ÷ Frozen = 2.00 over 2 conditions (the paper on the same rows: 1.24)" in report
    assert "- compound: Sandwich ÷ best AdaJEPA arm = 6.00 over 2 conditions (the paper: 1.14)" in report


def test_the_best_arm_is_bold_with_its_ties_and_a_row_where_all_tie_has_none():
    success_rows = runpy.run_path(str(SCRIPT))["success_rows"]
    stats = {("pusht/none", "frozen"): (0.0, 0.0, 2), ("pusht/none", "sandwich"): (0.0, 0.0, 2),
             ("pusht/kv2x", "frozen"): (40.0, 5.0, 2), ("pusht/kv2x", "predfirst"): (60.0, 5.0, 2),
             ("pusht/kv2x", "sandwich"): (60.0, 0.0, 2)}
    none, kv = success_rows(stats, ["pusht/none", "pusht/kv2x"], ["frozen", "predfirst", "sandwich"], {})
    assert none == "| pusht/none | 0.0 ± 0.0 | – | 0.0 ± 0.0 | +0.0 | – |"
    assert kv == "| pusht/kv2x | 40.0 ± 5.0 | **60.0 ± 5.0** | **60.0 ± 0.0** | +20.0 | – |"


def test_pushobj_unseen_shapes_are_pooled_apart_and_each_row_is_paired_on_request(tmp_path, monkeypatch):
    store = RecordStore(tmp_path)
    outcomes = {  # (condition, arm) -> one seed of episodes
        ("pushobj/T", "frozen"): [False, False], ("pushobj/T", "sandwich"): [True, True],
        ("pushobj/I", "frozen"): [True, False], ("pushobj/I", "sandwich"): [False, True],
        ("pushobj/square", "frozen"): [False, False], ("pushobj/square", "sandwich"): [True, False],
    }
    for (cond, arm), eps in outcomes.items():
        for e, ok in enumerate(eps):
            store.write(fake_record(cond, arm, 0, e, ok))
    monkeypatch.setattr(sys, "argv", ["report.py", "--runs", str(tmp_path)])
    runpy.run_path(str(SCRIPT), run_name="__main__")
    report = (tmp_path / "report" / "report.md").read_text()
    # T is a training shape; I and square are not. Unseen pairs: I (+1 on episode 1, −1 on 0), square (+1)
    # -> +2 / −1 of 4; per (condition, seed): I 50 − 50 = 0, square 50 − 0 = 50 -> +25.0 ± 25.0
    assert "| pushobj, unseen variants (2) | +2 / −1 of 4 (1.00) |" in report
    assert "| pushobj, unseen variants (2) | +25.0 ± 25.0 | 2 |" in report
    assert "(row)" not in report  # per-condition rows only on request
    monkeypatch.setattr(sys, "argv", ["report.py", "--runs", str(tmp_path), "--per-condition"])
    runpy.run_path(str(SCRIPT), run_name="__main__")
    report = (tmp_path / "report" / "report.md").read_text()
    assert "| pushobj/T (row) | +2 / −0 of 2 (0.50) |" in report
    assert "| pushobj/I (row) | +1 / −1 of 2 (1.00) |" in report
    assert "| pushobj/T (row) | +100.0 | 1 |" in report
