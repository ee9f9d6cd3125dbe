import importlib.util
import json
import logging
import os
import runpy
import sys
from pathlib import Path

import numpy as np
import pytest

from sandwich_rl import JEPAWorldModel
from envs.benchmark import run_cell
from sandwich_rl.evaluation import EVAL_PRESETS, RecordStore

SCRIPT = Path(__file__).resolve().parents[2] / "recipes" / "evaluate.py"
VOLATILE = ("wall_time", "code_version")


def evaluate(monkeypatch, *argv):
    monkeypatch.setattr(sys, "argv", ["evaluate.py", *map(str, argv)])
    runpy.run_path(str(SCRIPT), run_name="__main__")


def stable(records):
    return [{k: v for k, v in r.items() if k not in VOLATILE} for r in records]


def test_smoke_grid_runs_end_to_end_and_resumes_exactly(monkeypatch, tmp_path, checkpoints):
    args = ["--conditions", "medium_maze/none", "pusht/kv2x", "--arms", "frozen", "sandwich",
            "--preset", "smoke", "--checkpoints", checkpoints]
    evaluate(monkeypatch, *args, "--out", tmp_path / "full")
    full = RecordStore(tmp_path / "full").load()
    assert len(full) == 2 * 2 * EVAL_PRESETS["smoke"].episodes
    assert all(r["num_trainable"] == (99_520 if r["arm"] == "sandwich" else 0) for r in full)
    # An interrupted run: only part of the records exist, then the same command is run again.
    part = RecordStore(tmp_path / "part")
    evaluate(monkeypatch, *args, "--out", tmp_path / "part")
    cells = sorted((tmp_path / "part" / "records").rglob("seed*.jsonl"))
    for file in cells[:4]:  # episode 1 of four cells never got written
        file.write_text("".join(line + "\n" for line in file.read_text().splitlines() if json.loads(line)["episode"] != 1))
    with open(cells[3], "a") as f:  # the fourth cell's run was killed while writing it
        f.write('{"condition": "pusht/kv2x", "arm": "sand')
    assert len(part.load()) == len(full) - 4  # the torn line is not a record
    evaluate(monkeypatch, *args, "--out", tmp_path / "part")
    assert stable(part.load()) == stable(full)
    assert all(line.startswith("{") and line.endswith("}") for f in cells for line in f.read_text().splitlines())


def test_cells_are_played_seed_by_seed(monkeypatch, tmp_path, checkpoints):
    played = []
    monkeypatch.setattr("envs.benchmark.run_cell", lambda c, a, s, *_, **__: played.append((c.name, a, s)))
    evaluate(monkeypatch, "--conditions", "medium_maze/none", "pusht/kv2x", "--arms", "frozen", "sandwich",
             "--seeds", 0, 1, "--preset", "smoke", "--checkpoints", checkpoints, "--out", tmp_path)
    assert [s for *_, s in played] == [0, 0, 0, 0, 1, 1, 1, 1]  # every cell of seed 0 before any of seed 1
    assert played[:4] == [("medium_maze/none", "frozen", 0), ("medium_maze/none", "sandwich", 0),
                          ("pusht/kv2x", "frozen", 0), ("pusht/kv2x", "sandwich", 0)]


def test_a_different_grid_into_the_same_directory_is_refused(monkeypatch, tmp_path, checkpoints):
    base = ["--arms", "frozen", "--preset", "smoke", "--checkpoints", checkpoints, "--out", tmp_path]
    evaluate(monkeypatch, "--conditions", "medium_maze/none", *base)
    with pytest.raises(SystemExit, match="another grid"):  # another protocol
        evaluate(monkeypatch, "--conditions", "medium_maze/none", "--cycles", "2", *base)


def test_a_grid_grows_by_episodes_and_conditions_and_keeps_its_records(monkeypatch, tmp_path, checkpoints):
    base = ["--arms", "frozen", "--preset", "smoke", "--checkpoints", checkpoints, "--out", tmp_path]
    evaluate(monkeypatch, "--conditions", "medium_maze/none", "--episodes", "1", *base)
    first = RecordStore(tmp_path).load()
    evaluate(monkeypatch, "--conditions", "medium_maze/none", "--episodes", "2", *base)
    evaluate(monkeypatch, "--conditions", "medium_maze/damping50x", "--episodes", "1", *base)
    records = RecordStore(tmp_path).load()
    assert sorted((r["condition"], r["episode"]) for r in records) == [
        ("medium_maze/damping50x", 0), ("medium_maze/none", 0), ("medium_maze/none", 1)]
    assert [r for r in records if r["condition"] == "medium_maze/none" and r["episode"] == 0] == first
    grid = json.loads((tmp_path / "grid.json").read_text())
    assert grid["conditions"] == ["medium_maze/none", "medium_maze/damping50x"] and grid["settings"]["episodes"] == 2


def test_a_grid_grows_by_seeds_and_lists_every_command(monkeypatch, tmp_path, checkpoints):
    base = ["--conditions", "medium_maze/none", "--arms", "frozen", "--preset", "smoke", "--episodes", "1",
            "--checkpoints", checkpoints, "--out", tmp_path]
    evaluate(monkeypatch, *base, "--seeds", "0")
    first = RecordStore(tmp_path).load()
    evaluate(monkeypatch, *base, "--seeds", "1")
    records = RecordStore(tmp_path).load()
    assert sorted(r["seed"] for r in records) == [0, 1] and [r for r in records if r["seed"] == 0] == first
    assert json.loads((tmp_path / "grid.json").read_text())["settings"]["seeds"] == [0, 1]
    commands = (tmp_path / "command.txt").read_text().splitlines()
    assert len(commands) == 2 and commands[0].endswith("--seeds 0") and commands[1].endswith("--seeds 1")


def test_the_listed_command_pastes_back_with_its_planning_json(monkeypatch, tmp_path, checkpoints):
    import shlex

    planning = '{"num_candidates": 20, "noise_beta": 2}'
    evaluate(monkeypatch, "--conditions", "medium_maze/none", "--arms", "frozen", "--preset", "smoke", "--episodes", "1",
             "--seeds", "0", "--planning", planning, "--checkpoints", checkpoints, "--out", tmp_path)
    words = shlex.split((tmp_path / "command.txt").read_text().splitlines()[0])
    assert words[:2] == ["python", "recipes/evaluate.py"] and words[words.index("--planning") + 1] == planning


def test_resuming_after_the_checkpoint_changed_is_refused(tmp_path):
    import torch

    settings = EVAL_PRESETS["smoke"]
    ckpt = tmp_path / "ckpt" / "medium_maze"
    wm = JEPAWorldModel("tiny")
    wm.save(ckpt)
    run_cell("medium_maze/none", "frozen", 0, settings, ckpt.parent, tmp_path / "run")
    with torch.no_grad():
        next(wm.parameters()).add_(1.0)  # the checkpoint is trained further and saved again
    wm.save(ckpt)
    with pytest.raises(ValueError, match="mix two models' records"):
        run_cell("medium_maze/none", "sandwich", 0, settings, ckpt.parent, tmp_path / "run")
    assert run_cell("medium_maze/none", "sandwich", 0, settings, ckpt.parent, tmp_path / "other") == settings.episodes


def test_the_recipe_refuses_a_changed_checkpoint_before_playing(monkeypatch, tmp_path):
    import torch

    ckpt = tmp_path / "ckpt"
    wm = JEPAWorldModel("tiny")
    wm.save(ckpt / "medium_maze")
    args = ["--conditions", "medium_maze/none", "--arms", "frozen", "--preset", "smoke", "--checkpoints", ckpt,
            "--out", tmp_path / "run"]
    evaluate(monkeypatch, *args)
    with torch.no_grad():
        next(wm.parameters()).add_(1.0)
    wm.save(ckpt / "medium_maze")
    with pytest.raises(SystemExit, match="is now"):
        evaluate(monkeypatch, *args)


def test_planning_overrides_reach_the_planner_and_are_pinned(monkeypatch, tmp_path, checkpoints):
    from dataclasses import replace

    from sandwich_rl.arms import make_arm
    from envs import get_task
    from sandwich_rl.evaluation import build_policy

    settings = replace(EVAL_PRESETS["smoke"], planning=(("proprio_weight", 7.0),))
    planner = build_policy(make_arm("frozen", JEPAWorldModel("tiny")), settings, seed=0, planning=dict(get_task("pusht").planning)).planner
    assert planner.proprio_weight == 7.0 and planner.cost == "staged"  # the task's own cost stays
    base = ["--conditions", "pusht/none", "--arms", "frozen", "--preset", "smoke", "--checkpoints", checkpoints,
            "--out", tmp_path]
    evaluate(monkeypatch, *base, "--planning", '{"proprio_weight": 7.0}')
    assert json.loads((tmp_path / "grid.json").read_text())["settings"]["planning"] == {"proprio_weight": 7.0}
    with pytest.raises(SystemExit, match="another grid"):
        evaluate(monkeypatch, *base)
    with pytest.raises(SystemExit, match="--planning"):
        evaluate(monkeypatch, *base[:-1], tmp_path / "typo", "--planning", '{"proprio_wieght": 7.0}')
    # an option the checkpoint cannot take is refused before any cell runs, naming the checkpoint
    with pytest.raises(SystemExit, match=r'--planning \{"rest_weight": 0\} on .*pusht: rest_weight weighs z_v outside '
                                         r"its object block, and this model's latent has none"):
        evaluate(monkeypatch, *base[:-1], tmp_path / "no_block", "--planning", '{"rest_weight": 0}')
    assert not (tmp_path / "no_block" / "records").exists()
    # object_weights of any length pass the typo check; the checkpoint's block decides (this one has none)
    with pytest.raises(SystemExit, match=r"on .*pusht: object_weights weighs the object block's features"):
        evaluate(monkeypatch, *base[:-1], tmp_path / "weights", "--planning", '{"object_weights": [1, 0, 1, 1, 1, 1, 1]}')
    with pytest.raises(SystemExit, match=r"--planning .*object_weights must be finite numbers >= 0"):
        evaluate(monkeypatch, *base[:-1], tmp_path / "negative", "--planning", '{"object_weights": [1, -1]}')


def test_the_planning_dtype_reaches_the_planner_is_recorded_and_pinned(monkeypatch, tmp_path, checkpoints, cpu_reports):
    import torch

    cpu_reports("AVX512", amx=True)  # bf16 without the warning of a CPU that emulates it (tested below)
    from dataclasses import replace

    from sandwich_rl.arms import make_arm
    from sandwich_rl.evaluation import build_policy

    bf16 = replace(EVAL_PRESETS["smoke"], planning_dtype="bfloat16")
    assert build_policy(make_arm("frozen", JEPAWorldModel("tiny")), bf16, seed=0).planner.autocast_dtype == torch.bfloat16
    assert "planning_dtype" not in EVAL_PRESETS["smoke"].to_dict()  # fp32 grids pinned before it existed resume
    with pytest.raises(ValueError, match="planning_dtype"):
        replace(EVAL_PRESETS["smoke"], planning_dtype="float16")
    base = ["--conditions", "medium_maze/none", "--arms", "frozen", "--preset", "smoke", "--episodes", 1,
            "--checkpoints", checkpoints, "--out", tmp_path]
    evaluate(monkeypatch, *base)
    with pytest.raises(SystemExit, match=r"differs in settings\.planning_dtype 'float32' -> 'bfloat16'\)"):
        evaluate(monkeypatch, *base, "--planning-dtype", "bfloat16")  # only what may not grow is named
    evaluate(monkeypatch, *base[:-1], tmp_path / "bf16", "--planning-dtype", "bfloat16")
    assert [r["planning_dtype"] for r in RecordStore(tmp_path).load()] == ["float32"]
    assert [r["planning_dtype"] for r in RecordStore(tmp_path / "bf16").load()] == ["bfloat16"]
    from sandwich_rl.hardware import describe

    assert {r["machine"] for r in RecordStore(tmp_path).load()} == {describe()}  # what the time was spent on


def test_the_default_dtype_follows_the_cpu_and_a_grid_resumes_in_the_one_it_pins(
        monkeypatch, tmp_path, checkpoints, cpu_reports, caplog):
    def grid(out, episodes=1, dtype="auto"):
        evaluate(monkeypatch, "--conditions", "medium_maze/none", "--arms", "frozen", "--preset", "smoke",
                 "--episodes", episodes, "--checkpoints", checkpoints, "--planning-dtype", dtype, "--out", tmp_path / out)
        return [r["planning_dtype"] for r in RecordStore(tmp_path / out).load()]

    caplog.set_level(logging.INFO)
    cpu_reports("AVX512", amx=True)
    assert grid("amx") == ["bfloat16"]
    assert "planning in bfloat16: this CPU has native bf16 (AMX" in caplog.text
    cpu_reports("AVX2")
    assert grid("avx2") == ["float32"]
    assert "planning in float32: this CPU has no native bf16 (AVX2" in caplog.text
    # the AMX machine's grid, grown on the AVX2 one: its records pin bf16, which plans slowly here
    with pytest.warns(UserWarning, match=r"planning in bfloat16 although this CPU has no native bf16 \(AVX2.*"
                                         r"several times slower.*records pin bfloat16, so --planning-dtype float32 "
                                         r"starts a new grid in another --out"):
        assert grid("amx", episodes=2) == ["bfloat16"] * 2
    with pytest.raises(SystemExit, match=r"differs in settings\.planning_dtype 'bfloat16' -> 'float32'"):
        grid("amx", dtype="float32")


@pytest.mark.parametrize("option, value", [("--episodes", 0), ("--cycles", 0), ("--workers", 0), ("--threads", 0),
                                           ("--batch-episodes", 0), ("--video", -1), ("--seeds", -1)])
def test_counts_that_cannot_mean_anything_are_refused_naming_the_option(monkeypatch, tmp_path, capsys, option, value):
    with pytest.raises(SystemExit) as e:
        evaluate(monkeypatch, option, value, "--out", tmp_path)
    assert e.value.code == 2 and f"argument {option}" in capsys.readouterr().err
    assert not (tmp_path / "grid.json").exists()


def test_a_compiled_planner_is_asked_for_recorded_and_pinned(monkeypatch, tmp_path, checkpoints):
    import torch

    compiled = []

    def fake_compile(fn, **kwargs):  # compiling is tested in tests/core/test_fast_planning.py
        compiled.append(kwargs)
        return fn

    monkeypatch.setattr(torch, "compile", fake_compile)
    assert "planning_compile" not in EVAL_PRESETS["smoke"].to_dict()  # grids pinned before it existed resume
    base = ["--conditions", "medium_maze/none", "--arms", "frozen", "--preset", "smoke", "--episodes", 1,
            "--checkpoints", checkpoints, "--out", tmp_path]
    evaluate(monkeypatch, *base)
    assert not compiled and "planning_compile" not in RecordStore(tmp_path).load()[0]
    with pytest.raises(SystemExit, match=r"differs in settings\.planning_compile False -> True\)"):
        evaluate(monkeypatch, *base, "--compile-planner")
    evaluate(monkeypatch, *base[:-1], tmp_path / "compiled", "--compile-planner")
    assert compiled and all(kw == {"dynamic": False} for kw in compiled)
    assert [r["planning_compile"] for r in RecordStore(tmp_path / "compiled").load()] == [True]
    evaluate(monkeypatch, *base[:-1], tmp_path / "compiled", "--compile-planner", "--episodes", 2)  # resumes
    assert len(RecordStore(tmp_path / "compiled").load()) == 2


def test_the_csv_logger_holds_every_episode_once_after_a_resume(monkeypatch, tmp_path, checkpoints):
    from sandwich_rl.loggers import read_csv

    base = ["--conditions", "medium_maze/none", "--arms", "frozen", "--preset", "smoke",
            "--checkpoints", checkpoints, "--out", tmp_path]
    evaluate(monkeypatch, *base, "--episodes", 1)
    evaluate(monkeypatch, *base, "--episodes", 2)  # grown: the first episode is not logged twice
    records = sorted(RecordStore(tmp_path).load(), key=lambda r: r["episode"])
    prefix = "medium_maze/none/frozen/seed0"
    assert read_csv(tmp_path, f"{prefix}/success") == [(r["episode"], float(r["success"])) for r in records]
    assert [s for s, _ in read_csv(tmp_path, f"{prefix}/final_distance")] == [0, 1]
    assert read_csv(tmp_path, f"{prefix}/plan_cost_last") == [(r["episode"], r["plan_cost"][-1]) for r in records]
    assert all(len(r["plan_cost"]) == len(r["states"]) - 1 and all(c >= 0 for c in r["plan_cost"]) for r in records)
    with pytest.raises(SystemExit, match="pip install tensorboard"):
        monkeypatch.setattr("importlib.util.find_spec", lambda name, *a: None)
        evaluate(monkeypatch, *base, "--logger", "tensorboard")


def test_video_writes_a_decodable_gif_per_filmed_episode(monkeypatch, tmp_path, checkpoints):
    from envs.benchmark import video_path
    from sandwich_rl.video import count_frames

    evaluate(monkeypatch, "--conditions", "medium_maze/none", "--arms", "frozen", "sandwich", "--preset", "smoke",
             "--no-early-stop", "--video", 1, "--batch-episodes", 2, "--checkpoints", checkpoints, "--out", tmp_path)
    for arm in ("frozen", "sandwich"):
        gif = video_path(tmp_path, "medium_maze/none", arm, 0, 0)
        assert count_frames(gif) == EVAL_PRESETS["smoke"].cycles + 1  # every observation, the last one too
        assert not video_path(tmp_path, "medium_maze/none", arm, 0, 1).exists()  # only the first episode
    records = RecordStore(tmp_path).load()
    assert len(records) == 4  # the filmed episode played alone, the other batched: all recorded
    from scripts.tools.side_by_side_videos import main as side_by_side

    side_by_side([str(video_path(tmp_path, "medium_maze/none", a, 0, 0)) for a in ("frozen", "sandwich")]
                 + ["--out", str(tmp_path / "both.gif")])
    assert count_frames(tmp_path / "both.gif") == EVAL_PRESETS["smoke"].cycles + 1


def test_a_filmed_episode_shows_the_imagined_path_and_records_what_an_unfilmed_one_does(tmp_path, checkpoints):
    from PIL import Image

    from envs.benchmark import video_path
    from sandwich_rl.video import _PATH

    settings = EVAL_PRESETS["smoke"]
    for arm in ("frozen", "sandwich"):
        for film in (0, 1):
            run_cell("medium_maze/none", arm, 0, settings, checkpoints, tmp_path / f"film{film}", video=film)
        filmed, plain = (stable(RecordStore(tmp_path / f"film{f}").load()) for f in (1, 0))
        assert filmed == plain  # decoding the imagined path consumes no noise and changes no state
        with Image.open(video_path(tmp_path / "film1", "medium_maze/none", arm, 0, 0)) as gif:
            first = np.asarray(gif.convert("RGB"))
        magenta = (np.abs(first.astype(int) - np.array(_PATH)).sum(-1) < 60).sum()
        assert magenta > 20  # the path is drawn on the first planning frame


def test_paired_design_same_starts_and_goals_across_arms(tmp_path, checkpoints):
    settings = EVAL_PRESETS["smoke"]
    for arm in ("frozen", "sandwich", "predfirst"):
        run_cell("pusht/kv2x", arm, 0, settings, checkpoints, tmp_path)
    by_arm = {}
    for r in RecordStore(tmp_path).load():
        by_arm.setdefault(r["arm"], {})[r["episode"]] = (r["start_state"], r["goal_state"])
    assert by_arm["frozen"] == by_arm["sandwich"] == by_arm["predfirst"]
    starts = [v[0] for v in by_arm["frozen"].values()]
    assert starts[0] != starts[1]
    # the pairs written without playing them are the played ones, in the records' float32
    from scripts.tools.pairs import main as pairs

    pairs(["--conditions", "pusht/kv2x", "--episodes", str(settings.episodes), "--checkpoints", str(checkpoints),
           "--out", str(tmp_path / "pairs")])
    written = RecordStore(tmp_path / "pairs").cell("pusht/kv2x", "pairs", 0)
    assert {e: (p["start_state"], p["goal_state"]) for e, p in written.items()} == by_arm["frozen"]
    assert set(written[0]) == {"condition", "arm", "seed", "episode", "start_state", "goal_state"}
    before = (tmp_path / "pairs" / "records" / "pusht__kv2x" / "pairs" / "seed0.jsonl").read_bytes()
    pairs(["--conditions", "pusht/kv2x", "--episodes", str(settings.episodes), "--checkpoints", str(checkpoints),
           "--out", str(tmp_path / "pairs")])  # a cell already written is kept as it is
    assert (tmp_path / "pairs" / "records" / "pusht__kv2x" / "pairs" / "seed0.jsonl").read_bytes() == before


def test_process_backend_gives_the_same_records(monkeypatch, tmp_path, checkpoints):
    args = ["--conditions", "medium_maze/none", "--arms", "frozen", "sandwich", "--preset", "smoke",
            "--checkpoints", checkpoints]
    evaluate(monkeypatch, *args, "--out", tmp_path / "a")
    evaluate(monkeypatch, *args, "--backend", "process", "--workers", "2", "--out", tmp_path / "b")
    assert stable(RecordStore(tmp_path / "a").load()) == stable(RecordStore(tmp_path / "b").load())
    assert json.loads((tmp_path / "a" / "grid.json").read_text())["arms"] == ["frozen", "sandwich"]


@pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="needs ray (the test extra installs it)")
def test_ray_backend_gives_the_same_records(monkeypatch, tmp_path, checkpoints):
    args = ["--conditions", "medium_maze/none", "pusht/kv2x", "--arms", "frozen", "sandwich", "--preset", "smoke",
            "--checkpoints", checkpoints]
    evaluate(monkeypatch, *args, "--out", tmp_path / "a")
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    evaluate(monkeypatch, *args, "--backend", "ray", "--out", tmp_path / "b")
    a, b = RecordStore(tmp_path / "a").load(), RecordStore(tmp_path / "b").load()
    assert len(a) == 2 * 2 * EVAL_PRESETS["smoke"].episodes
    assert stable(a) == stable(b)


SHIPPED = Path(__file__).resolve().parents[2] / "checkpoints"


@pytest.mark.skipif(not (SHIPPED / "medium_maze").is_dir(), reason="needs the shipped medium_maze checkpoint")
def test_early_stop_does_not_change_success(tmp_path):
    from dataclasses import replace

    # The shipped model with a small CEM solves some episodes early and fails others.
    settings = replace(EVAL_PRESETS["smoke"], episodes=4, cycles=10, num_candidates=32, top_k=6)
    outcome = {}
    for early in (True, False):
        out = tmp_path / f"early{early}"
        for arm in ("frozen", "sandwich"):
            run_cell("medium_maze/none", arm, 0, replace(settings, early_stop=early), SHIPPED, out)
        outcome[early] = {(r["arm"], r["episode"]): (r["success"], r["cycles_used"]) for r in RecordStore(out).load()}
    assert outcome[True] == outcome[False]
    assert any(ok and cycles < settings.cycles for ok, cycles in outcome[True].values()), "no episode stopped early"


def _goal_file(path, push_speed=None):
    from envs.push import SHAPES

    states = np.zeros((2, 21, 7))
    extra = {} if push_speed is None else {"push_speed": np.asarray(push_speed, dtype=float)}
    np.savez(path / "goal_trajectories.npz", states=states, actions=np.zeros((2, 21, 5, 2)),
             shape=np.full(2, SHAPES.index("T")), goal_offset=np.int64(5), **extra)


def test_an_unseen_shape_draws_its_pairs_at_the_held_out_push_speed(tmp_path, caplog):
    import envs
    from envs.push_explorer import ExploratoryGoalSource
    from envs.benchmark import goal_source

    _goal_file(tmp_path, push_speed=(3.0, 8.0))
    seen = goal_source(envs.get_condition("pushobj/T"), tmp_path)
    assert seen["goal_source"].shape == (2, 21, 7) and seen["goal_offset"] == 5
    unseen = goal_source(envs.get_condition("pushobj/square"), tmp_path)["goal_source"]
    assert isinstance(unseen, ExploratoryGoalSource) and unseen.push_speed == (3.0, 8.0)

    _goal_file(tmp_path)  # an older file, without the speed
    assert goal_source(envs.get_condition("pushobj/square"), tmp_path) == {}
    assert "does not say the speed" in caplog.text


def test_goal_trajectories_script_adds_the_speed_and_refuses_another_buffer(monkeypatch, tmp_path):
    from scripts.tools.goal_trajectories import rewrite

    def collect(argv):
        monkeypatch.setattr(sys, "argv", ["collect.py", *argv])
        runpy.run_path(str(SCRIPT.with_name("collect.py")), run_name="__main__")

    collect(["--task", "pushobj", "--episodes", "4", "--blocks-per-episode", "6", "--heldout-fraction", "0.5",
             "--image-size", "16", "--push-speed", "3", "8", "--out", str(tmp_path / "data")])
    collect(["--task", "pushobj", "--episodes", "4", "--blocks-per-episode", "6", "--heldout-fraction", "0.5",
             "--image-size", "16", "--push-speed", "3", "8", "--seed", "1", "--out", str(tmp_path / "other")])
    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    rewrite(ckpt, tmp_path / "data" / "heldout")
    first = dict(np.load(ckpt / "goal_trajectories.npz"))
    assert first["push_speed"].tolist() == [3.0, 8.0]
    rewrite(ckpt, tmp_path / "data" / "heldout")  # same buffer: allowed, same file
    assert np.array_equal(np.load(ckpt / "goal_trajectories.npz")["states"], first["states"])
    with pytest.raises(SystemExit, match="other trajectories"):
        rewrite(ckpt, tmp_path / "other" / "heldout")


def _children(pid):
    kids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:  # fields: state, ppid, ...
            kids.append(int(stat.parent.name))
    return kids


def _alive(pid):
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads the process table from /proc")
def test_killing_a_process_backend_run_ends_its_workers(tmp_path, checkpoints):
    import signal
    import subprocess
    import time

    run = subprocess.Popen([sys.executable, str(SCRIPT), "--conditions", "medium_maze/none", "--arms", "frozen",
                            "sandwich", "--preset", "smoke", "--episodes", "200", "--checkpoints", str(checkpoints),
                            "--backend", "process", "--workers", "2", "--out", str(tmp_path / "run")],
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    workers = []
    try:
        deadline = time.time() + 300
        while not list((tmp_path / "run").glob("records/*/*/seed0.jsonl")) and time.time() < deadline:
            time.sleep(0.5)  # the workers are playing once a record exists
        workers = _children(run.pid)
        assert workers, "the pool did not start"
        run.send_signal(signal.SIGKILL)
        run.wait()
        deadline = time.time() + 60
        while any(map(_alive, workers)) and time.time() < deadline:
            time.sleep(0.5)
        assert not any(map(_alive, workers)), "workers kept playing after the grid was killed"
    finally:
        workers += _children(run.pid)  # those of a run that failed before the kill
        run.kill()
        for pid in workers:  # once the run is gone they are no longer its children
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass


def test_sandwich_steps_in_the_papers_schedule_by_default_and_records_name_it(monkeypatch, tmp_path, checkpoints):
    base = ["--conditions", "medium_maze/damping50x", "--preset", "smoke", "--episodes", 1,
            "--checkpoints", checkpoints]
    evaluate(monkeypatch, *base, "--arms", "frozen", "sandwich", "predfirst", "--out", tmp_path / "paper")
    schedule = {r["arm"]: r.get("update_schedule") for r in RecordStore(tmp_path / "paper").load()}
    assert schedule == {"frozen": None, "sandwich": "adajepa", "predfirst": "adajepa"}
    assert json.loads((tmp_path / "paper" / "grid.json").read_text())["settings"]["update_schedule"] == "adajepa"
    evaluate(monkeypatch, *base, "--arms", "predlast", "--out", tmp_path / "paper")  # an arm it does not bind joins
    assert json.loads((tmp_path / "paper" / "grid.json").read_text())["settings"]["update_schedule"] == "adajepa"
    assert {r["arm"] for r in RecordStore(tmp_path / "paper").load()} == {"frozen", "sandwich", "predfirst", "predlast"}
    evaluate(monkeypatch, *base, "--arms", "sandwich", "--update-schedule", "episode", "--out", tmp_path / "ep")
    assert [r["update_schedule"] for r in RecordStore(tmp_path / "ep").load()] == ["episode"]
    # a grid pinned without the option was played one Adam per episode: it resumes only so
    assert "update_schedule" not in json.loads((tmp_path / "ep" / "grid.json").read_text())["settings"]
    with pytest.raises(SystemExit, match=r"settings\.update_schedule"):
        evaluate(monkeypatch, *base, "--arms", "sandwich", "--out", tmp_path / "ep")
    evaluate(monkeypatch, *base, "--arms", "frozen", "--out", tmp_path / "frozen")  # no arm follows it: not pinned
    assert "update_schedule" not in json.loads((tmp_path / "frozen" / "grid.json").read_text())["settings"]
    evaluate(monkeypatch, *base, "--arms", "sandwich", "--out", tmp_path / "frozen")  # the first arm it binds pins it
    assert json.loads((tmp_path / "frozen" / "grid.json").read_text())["settings"]["update_schedule"] == "adajepa"
