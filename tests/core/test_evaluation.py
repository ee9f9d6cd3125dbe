"""The protocol's settings and the record store: what a grid pins, writes and reads back."""
import gzip
import json
import math
import re
import subprocess
import time
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from torchrl.data import Bounded, Unbounded
from torchrl.envs import InitTracker, TransformedEnv

from sandwich_rl import evaluation
from sandwich_rl.evaluation import (EVAL_PRESETS, RECORD_FIELDS, EvalSettings, RecordStore, build_policy,
                                    code_version, episode_record, record_line, run_episode)
from tests.core.mock_env import MockGoalEnv


def test_settings_refuse_unknown_dtypes_and_schedules_word_for_word():
    with pytest.raises(ValueError) as refused:
        EvalSettings(episodes=1, seeds=(0,), planning_dtype="float16")
    assert str(refused.value) == "planning_dtype must be one of ('auto', 'float32', 'bfloat16'), got 'float16'"
    with pytest.raises(ValueError) as refused:
        EvalSettings(episodes=1, seeds=(0,), update_schedule="sometimes")
    assert str(refused.value) == "update_schedule must be one of ('adajepa', 'episode'), got 'sometimes'"
    assert EvalSettings(episodes=1, seeds=(0,)).autocast_dtype is None
    assert EvalSettings(episodes=1, seeds=(0,), planning_dtype="bfloat16").autocast_dtype is torch.bfloat16
    with pytest.raises(ValueError, match=r'^planning_dtype "auto" is made a dtype by EvalSettings.resolve\(\) when a run starts$'):
        EvalSettings(episodes=1, seeds=(0,), planning_dtype="auto").autocast_dtype


def test_the_paper_protocol_is_the_default_and_the_presets_are_its_sizes():
    s = EvalSettings(episodes=1, seeds=(0,))
    assert (s.cycles, s.num_candidates, s.top_k, s.optim_steps, s.horizon) == (20, 200, 30, 10, 5)
    assert (s.early_stop, s.reset, s.threads, s.init_params, s.online) == (True, "episode", 1, None, True)
    assert (s.planning, s.planning_dtype, s.planning_compile, s.update_schedule) == ((), "float32", False, "adajepa")
    assert EVAL_PRESETS["paper"].episodes == 50 and EVAL_PRESETS["paper"].seeds == (0, 1, 2, 3, 4)
    assert EVAL_PRESETS["cpu"].episodes == 10 and EVAL_PRESETS["cpu"].seeds == (0, 1)
    assert EVAL_PRESETS["cpu"].planning_dtype == "auto"
    smoke = EVAL_PRESETS["smoke"]
    assert (smoke.episodes, smoke.seeds, smoke.cycles, smoke.num_candidates, smoke.top_k, smoke.optim_steps,
            smoke.horizon) == (2, (0,), 3, 16, 4, 2, 3)
    assert RECORD_FIELDS[-1] == "machine" and len(set(RECORD_FIELDS)) == len(RECORD_FIELDS) == 23


def test_auto_resolves_to_the_devices_dtype_and_an_explicit_one_is_kept(cpu_reports, caplog):
    cpu_reports("AVX512", amx=True)
    with caplog.at_level("INFO", logger="sandwich_rl.hardware"):
        assert EVAL_PRESETS["cpu"].resolve().planning_dtype == "bfloat16"
    assert caplog.messages[-1].startswith("planning in bfloat16: ")
    cpu_reports("AVX2")
    resolved = EVAL_PRESETS["cpu"].resolve()
    assert resolved.planning_dtype == "float32" and resolved.episodes == 10  # the rest unchanged
    explicit = EvalSettings(episodes=1, seeds=(0,), planning_dtype="bfloat16")
    assert explicit.resolve() is explicit


def test_to_dict_leaves_out_only_the_values_grids_were_pinned_with_before_an_option_existed():
    base = EvalSettings(episodes=3, seeds=(0, 1))
    d = base.to_dict()
    assert d["seeds"] == [0, 1] and d["update_schedule"] == "adajepa"  # not the pinned "episode": kept
    for key in ("init_params", "online", "planning", "planning_dtype", "planning_compile"):
        assert key not in d
    full = EvalSettings(episodes=3, seeds=(0,), init_params="p", online=False, planning=(("proprio_weight", 2.0),),
                        planning_dtype="bfloat16", planning_compile=True, update_schedule="episode").to_dict()
    assert full["planning"] == {"proprio_weight": 2.0} and full["init_params"] == "p" and full["online"] is False
    assert full["planning_dtype"] == "bfloat16" and full["planning_compile"] is True and "update_schedule" not in full
    assert json.loads(json.dumps(full)) == full


def test_the_code_version_names_the_commit_or_only_the_package_without_git(monkeypatch):
    from sandwich_rl import __version__

    if (Path(evaluation.__file__).resolve().parents[1] / ".git").exists():  # a checkout (not a scratch copy)
        assert re.fullmatch(re.escape(__version__) + r"\+[0-9a-f]{4,40}(\.dirty)?", code_version())

    def no_git(*args, **kwargs):
        raise OSError("git: not found")

    monkeypatch.setattr(evaluation.subprocess, "run", no_git)
    assert code_version() == __version__

    def failing(cmd, **kwargs):
        raise subprocess.CalledProcessError(128, cmd)

    monkeypatch.setattr(evaluation.subprocess, "run", failing)
    assert code_version() == __version__

    class Done:
        def __init__(self, out):
            self.stdout = out

    calls = []
    answers = iter([Done("abc1234\n"), Done(" M sandwich_rl/x.py\n")])
    monkeypatch.setattr(evaluation.subprocess, "run", lambda cmd, **kw: calls.append((cmd, kw)) or next(answers))
    assert code_version() == f"{__version__}+abc1234.dirty"
    root = Path(evaluation.__file__).resolve().parents[1]  # git asked of the package's checkout, text captured
    assert calls == [(["git", "rev-parse", "--short", "HEAD"], {"cwd": root, "capture_output": True, "text": True,
                                                                 "check": True}),
                     (["git", "status", "--porcelain", "--untracked-files=no"],
                      {"cwd": root, "capture_output": True, "text": True})]
    answers = iter([Done("abc1234\n"), Done("")])
    assert code_version() == f"{__version__}+abc1234"


def test_records_are_written_at_float32_precision_all_the_way_down():
    record = {"d": 0.10000000149011612, "nested": {"xs": [0.30000001192092896, (0.5, 2)]}, "n": 3, "ok": True,
              "nan": math.nan, "inf": math.inf, "s": "0.10000000149011612"}
    line = record_line(record)
    back = json.loads(line)
    assert back["d"] == 0.1 and back["nested"] == {"xs": [0.3, [0.5, 2]]} and back["n"] == 3 and back["ok"] is True
    assert math.isnan(back["nan"]) and back["inf"] == math.inf and back["s"] == "0.10000000149011612"
    assert type(back["n"]) is int


def test_the_store_lays_out_cells_and_reads_archives_then_plain_lines(tmp_path):
    store = RecordStore(tmp_path)
    file = store.cell_file("pusht/kv2x", "sandwich", 2)
    assert file == tmp_path / "records" / "pusht__kv2x" / "sandwich" / "seed2.jsonl"
    assert store.legacy_path("pusht/kv2x", "sandwich", 2, 7) == file.with_suffix("") / "ep0007.json"
    assert RecordStore.archive_file(file) == file.parent / "seed2.jsonl.gz"
    assert not RecordStore.has_cell(file)
    file.parent.mkdir(parents=True)
    RecordStore.archive_file(file).write_bytes(gzip.compress(b'{"episode": 0, "v": "archived"}\n'))
    assert RecordStore.has_cell(file) and not file.exists()
    file.write_text('{"episode": 1, "v": "plain"}\n{"episode": 2, "v": "to')  # the last line torn by a kill
    assert [r["v"] for r in RecordStore.read_cell(file)] == ["archived", "plain"]
    assert [r["v"] for r in RecordStore.read_cell(file, archived=False)] == ["plain"]
    assert [r["v"] for r in RecordStore.read_cell(RecordStore.archive_file(file))] == ["archived"]
    assert RecordStore.read_cell(tmp_path / "none.jsonl") == []


def test_a_write_cuts_a_torn_line_and_is_fsynced_before_it_returns(tmp_path, monkeypatch):
    synced = []
    real_fsync = evaluation.os.fsync
    monkeypatch.setattr(evaluation.os, "fsync", lambda fd: synced.append(fd) or real_fsync(fd))
    store = RecordStore(tmp_path)
    rec = {"condition": "medium_maze/none", "arm": "frozen", "seed": 0, "episode": 0, "x": 0.10000000149011612}
    assert store.write(rec)["x"] == 0.1 and len(synced) == 1
    file = store.cell_file("medium_maze/none", "frozen", 0)
    with open(file, "ab") as f:
        f.write(b'{"condition": "medium_maze/none", "episo')  # killed mid-line
    store.write({**rec, "episode": 1})
    assert file.read_bytes().count(b"\n") == 2 and file.read_bytes().endswith(b"\n")
    assert [json.loads(line)["episode"] for line in file.read_text().splitlines()] == [0, 1]
    store.write({**rec, "episode": 2})  # a whole file: nothing cut
    assert [r["episode"] for r in store.load()] == [0, 1, 2] and len(synced) == 3


def test_a_line_that_does_not_parse_is_left_out_wherever_it_is(tmp_path):
    file = tmp_path / "seed0.jsonl"  # two runs appended to it, the first killed mid-line by an older writer
    file.write_text('{"episode": 0}\n{"episode": 1, "v": "to\n{"episode": 1}\n{"episode": 2}\n')
    assert [r["episode"] for r in RecordStore.read_cell(file)] == [0, 1, 2]


def test_an_archived_cell_is_found_and_stray_files_beside_cells_are_not_cells(tmp_path):
    store = RecordStore(tmp_path)
    store.write({"condition": "pusht/none", "arm": "frozen", "seed": 0, "episode": 0, "v": "plain"})
    cell = store.cell_file("pusht/none", "frozen", 3)  # archived by pack_records --archive, its .jsonl removed
    RecordStore.archive_file(cell).write_bytes(gzip.compress(b'{"episode": 0, "v": "archived"}\n'))
    (cell.parent / "seed7.jsonl.tmp").write_text('{"episode": 0, "v": "half-packed"}\n')  # a pack killed mid-way
    (cell.parent / "seed9.notes").write_text("not a cell")
    assert store._cells() == [("pusht__none", "frozen", 0), ("pusht__none", "frozen", 3)]
    assert [r["v"] for r in store.load()] == ["plain", "archived"]


def test_cells_merge_legacy_packed_and_archived_records_in_episode_order(tmp_path):
    store = RecordStore(tmp_path)
    legacy = store.legacy_path("medium_maze/none", "frozen", 1, 0)
    legacy.parent.mkdir(parents=True)
    for e, v in ((0, "legacy"), (3, "legacy")):
        store.legacy_path("medium_maze/none", "frozen", 1, e).write_text(json.dumps({"episode": e, "v": v}))
    store.write({"condition": "medium_maze/none", "arm": "frozen", "seed": 1, "episode": 3, "v": "packed"})
    store.write({"condition": "medium_maze/none", "arm": "frozen", "seed": 1, "episode": 1, "v": "packed"})
    store.write({"condition": "medium_maze/none", "arm": "frozen", "seed": 10, "episode": 0, "v": "ten"})
    store.write({"condition": "medium_maze/none", "arm": "adajepa", "seed": 0, "episode": 0, "v": "other arm"})
    cell = store.cell("medium_maze/none", "frozen", 1)
    assert {e: r["v"] for e, r in cell.items()} == {0: "legacy", 3: "packed", 1: "packed"}  # packed wins
    assert store.exists("medium_maze/none", "frozen", 1, 1) and not store.exists("medium_maze/none", "frozen", 1, 2)
    assert store._cells() == [("medium_maze__none", "adajepa", 0), ("medium_maze__none", "frozen", 1),
                              ("medium_maze__none", "frozen", 10)]
    assert [(r["episode"], r["v"]) for r in store.load()] == [(0, "other arm"), (0, "legacy"), (1, "packed"),
                                                            (3, "packed"), (0, "ten")]


def test_a_condition_keeps_one_checkpoint_and_a_mix_is_refused_word_for_word(tmp_path):
    store = RecordStore(tmp_path)
    assert store.checkpoint_hash("pusht/kv2x") is None
    store.write({"condition": "pusht/none", "arm": "frozen", "seed": 0, "episode": 0, "checkpoint_hash": "aaa"})
    assert store.checkpoint_hash("pusht/kv2x") is None  # another condition's records say nothing
    store.write({"condition": "pusht/kv2x", "arm": "sandwich", "seed": 1, "episode": 0, "checkpoint_hash": "bbb"})
    assert store.checkpoint_hash("pusht/kv2x") == "bbb"
    store.require_checkpoint("pusht/kv2x", "bbb", "checkpoints/pusht")
    store.require_checkpoint("medium_maze/none", "zzz", "checkpoints/medium_maze")  # nothing recorded yet
    with pytest.raises(ValueError) as refused:
        store.require_checkpoint("pusht/kv2x", "ccc", "checkpoints/pusht")
    assert str(refused.value) == (f"{tmp_path} holds pusht/kv2x episodes of checkpoint bbb, but checkpoints/pusht is "
                                  "now ccc: finishing the grid would mix two models' records; evaluate into another directory")


def test_an_episode_record_counts_cycles_to_the_first_success_and_keeps_optional_fields_optional():
    r = episode_record([False, True, True], 0.25, [math.nan, 0.5, math.nan], [math.nan, 0.4, 0.3],
                       [[0.0], [1.0], [2.0], [3.0]], [3.0], wall_time=2.0, skipped_steps=1)
    assert r == {"success": True, "cycles_used": 2, "final_distance": 0.25, "adapt_loss": [None, 0.5, None],
                 "prediction_error": [None, 0.4, 0.3], "wall_time": 2.0, "skipped_steps": 1, "start_state": [0.0],
                 "goal_state": [3.0], "states": [[0.0], [1.0], [2.0], [3.0]]}
    failed = episode_record([False, False], 1.0, [math.nan, 0.1], [math.nan, 0.2], [[0.0]] * 3, [1.0],
                            wall_time=1.0, skipped_steps=0, excluded_starts=0, plan_cost=[0.5, 0.25])
    assert failed["success"] is False and failed["cycles_used"] == 2
    assert failed["excluded_starts"] == 0 and failed["plan_cost"] == [0.5, 0.25]


def test_the_policy_plans_with_the_presets_cem_the_tasks_cost_and_the_grids_overrides():
    from dataclasses import replace

    from sandwich_rl import JEPAWorldModel, WorldModelConfig, make_arm

    arm = make_arm("sandwich", JEPAWorldModel(WorldModelConfig.preset("tiny")))
    settings = replace(EVAL_PRESETS["smoke"], planning=(("top_k", 3),), online=False, reset="never",
                       planning_dtype="bfloat16")
    policy = build_policy(arm, settings, seed=7, planning={"cost": "all", "top_k": 2, "num_candidates": 12})
    planner = policy.planner
    assert (planner.num_candidates, planner.top_k, planner.optim_steps, planner.horizon) == (12, 3, 2, 3)
    assert planner.cost == "all" and planner.autocast_dtype is torch.bfloat16 and policy.seed == 7
    assert policy.adapter.reset_mode == "never" and policy.adapter.update is False
    searched = build_policy(arm, replace(EVAL_PRESETS["smoke"], num_candidates=9, planning_compile=True), seed=0)
    assert searched.planner.num_candidates == 9 and searched.planner.compile is True  # the settings' own CEM
    assert build_policy(arm, EVAL_PRESETS["smoke"], seed=0).planner.compile is False


class ReachEnv(MockGoalEnv):
    """The mock env with the benchmark's task keys: success within ``radius`` of the goal, ending
    the episode there unless told otherwise (as the benchmark's envs are built)."""

    def __init__(self, radius, terminate_on_success=True, excluded_starts=None):
        super().__init__()
        self.radius, self.terminate_on_success, self.excluded_starts = radius, terminate_on_success, excluded_starts
        for key, shape in (("state", (2,)), ("goal_state", (2,)), ("distance", (1,))):
            self.observation_spec[key] = Unbounded(shape)
        self.observation_spec["success"] = Bounded(0, 1, (1,), dtype=torch.bool)
        if excluded_starts is not None:  # the cube's count of redrawn starts
            self.observation_spec["excluded_starts"] = Unbounded((1,), dtype=torch.int64)

    def _obs(self):
        d = (self.pos - self.goal).norm().reshape(1)
        out = {**super()._obs(), "state": self.pos.clone(), "goal_state": self.goal.clone(), "distance": d,
               "success": d < self.radius}
        if self.excluded_starts is not None:
            out["excluded_starts"] = torch.tensor([self.excluded_starts])
        return out

    def _step(self, tensordict):
        out = super()._step(tensordict)
        if self.terminate_on_success:
            out["done"] = out["terminated"] = out["success"].clone()
        return out


def _frozen_tiny():
    from sandwich_rl import JEPAWorldModel, WorldModelConfig, make_arm

    return make_arm("frozen", JEPAWorldModel(WorldModelConfig.preset("tiny")).eval())


def test_an_episode_is_seeded_whole_ends_at_its_first_success_and_films_nothing_by_default():
    """``run_episode`` seeds the env, the global RNG and the planner with the episode's seed, ends at
    the first success unless ``early_stop`` is off (then it plays every cycle), and records the
    start, each cycle's state and the plan costs; it leaves the policy not imagining."""
    settings = replace(EVAL_PRESETS["smoke"], cycles=2, num_candidates=8, top_k=2, optim_steps=1)
    policy = build_policy(_frozen_tiny(), settings, seed=0)
    reached = run_episode(TransformedEnv(ReachEnv(10.0), InitTracker()), policy, 5, settings)
    assert torch.initial_seed() == 5 and policy.planner.generator.initial_seed() == 5 and policy.imagine is False
    assert reached["success"] is True and reached["cycles_used"] == 1 and len(reached["states"]) == 2
    assert reached["adapt_loss"] == [None] and len(reached["plan_cost"]) == 1 and "excluded_starts" not in reached
    assert reached["goal_state"] == [0.5, -0.5] and reached["skipped_steps"] == 0 and reached["wall_time"] > 0
    again = run_episode(TransformedEnv(ReachEnv(10.0), InitTracker()), policy, 5, settings)
    assert again["states"] == reached["states"] and again["plan_cost"] == reached["plan_cost"]
    full = run_episode(TransformedEnv(ReachEnv(10.0, terminate_on_success=False), InitTracker()), policy, 5,
                       replace(settings, early_stop=False))
    assert full["cycles_used"] == 1 and len(full["states"]) == 3 and full["states"][:2] == reached["states"]
    never = run_episode(TransformedEnv(ReachEnv(0.0), InitTracker()), policy, 5, settings)
    assert never["success"] is False and never["cycles_used"] == 2 and len(never["states"]) == 3
    assert never["start_state"] == reached["start_state"] == never["states"][0]
    assert never["final_distance"] == pytest.approx(float(torch.tensor(never["states"][-1]).sub(
        torch.tensor([0.5, -0.5])).norm()), rel=1e-5)


def test_without_early_stop_an_episode_plays_every_cycle_even_where_success_ends_the_env():
    settings = replace(EVAL_PRESETS["smoke"], cycles=2, num_candidates=8, top_k=2, optim_steps=1, early_stop=False)
    policy = build_policy(_frozen_tiny(), settings, seed=0)
    record = run_episode(TransformedEnv(ReachEnv(10.0), InitTracker()), policy, 5, settings)
    assert record["success"] is True and record["cycles_used"] == 1 and len(record["states"]) == 3


def test_an_episode_records_its_own_skips_its_wall_time_and_the_starts_its_env_redrew():
    settings = replace(EVAL_PRESETS["smoke"], cycles=2, num_candidates=8, top_k=2, optim_steps=1)
    policy = build_policy(_frozen_tiny(), settings, seed=0)
    policy.adapter.skipped_steps = 4  # skipped in earlier episodes of this policy
    start = time.perf_counter()
    record = run_episode(TransformedEnv(ReachEnv(0.0, excluded_starts=3), InitTracker()), policy, 5, settings)
    assert 0 < record["wall_time"] <= time.perf_counter() - start
    assert record["skipped_steps"] == 0 and record["excluded_starts"] == 3 and len(record["plan_cost"]) == 2
    at_once = run_episode(TransformedEnv(ReachEnv(10.0, excluded_starts=2), InitTracker()), policy, 5, settings)
    assert at_once["cycles_used"] == 1 and at_once["excluded_starts"] == 2  # a one-cycle episode too


def test_a_filmed_episode_imagines_along_its_plan_and_films_with_the_envs_proprio_pixels(tmp_path, monkeypatch):
    import sandwich_rl.video as video

    class PixelEnv(ReachEnv):
        def proprio_pixels(self, proprio):
            return proprio[..., :2]

        def _step(self, tensordict):
            imagining.append(policy.imagine)  # what the policy did while it planned this block
            return super()._step(tensordict)

    class BarePixelEnv(PixelEnv):  # an env that marks its own episode starts, played without transforms
        def __init__(self, radius):
            super().__init__(radius)
            self.observation_spec["is_init"] = Bounded(0, 1, (1,), dtype=torch.bool)

        def _reset(self, tensordict=None):
            return super()._reset(tensordict).set("is_init", torch.ones(1, dtype=torch.bool))

        def _step(self, tensordict):
            return super()._step(tensordict).set("is_init", torch.zeros(1, dtype=torch.bool))

    class PlainEnv(ReachEnv):
        def _step(self, tensordict):
            imagining.append(policy.imagine)
            return super()._step(tensordict)

    imagining, filmed = [], []
    monkeypatch.setattr(video, "episode_frames",
                        lambda rollout, title, to_pixels=None: filmed.append((title, to_pixels)) or ["frames"])
    monkeypatch.setattr(video, "write_gif", lambda path, frames: filmed.append((path, frames)))
    settings = replace(EVAL_PRESETS["smoke"], cycles=2, num_candidates=8, top_k=2, optim_steps=1)
    policy = build_policy(_frozen_tiny(), settings, seed=0)
    for env in (TransformedEnv(PixelEnv(0.0), InitTracker()), BarePixelEnv(0.0)):  # wrapped, as the benchmark's, or bare
        base = getattr(env, "base_env", env)
        filmed.clear(), imagining.clear()
        record = run_episode(env, policy, 5, settings, video=tmp_path / "ep.gif", title="frozen, seed 5")
        assert imagining == [True, True] and policy.imagine is False
        assert filmed == [("frozen, seed 5", base.proprio_pixels), (tmp_path / "ep.gif", ["frames"])]
        assert record["cycles_used"] == 2
    imagining.clear(), filmed.clear()
    run_episode(TransformedEnv(PlainEnv(0.0), InitTracker()), policy, 5, settings, video=tmp_path / "plain.gif")
    assert imagining == [False, False]  # an env that cannot draw proprio: filmed without the imagined path
    assert filmed[0] == ("", None)  # and without a caption unless one is given
    imagining.clear()
    run_episode(TransformedEnv(PixelEnv(0.0), InitTracker()), policy, 5, settings)
    assert imagining == [False, False]  # not filmed: nothing imagined
