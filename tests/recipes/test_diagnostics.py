"""The scripts of scripts/diagnostics and scripts/tools: what a planning failure is made of."""
import json
import runpy
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from envs.push import PushEnv
from envs.push_explorer import ExploratoryPusher
from sandwich_rl import JEPAWorldModel, WorldModelConfig

RECIPES = Path(__file__).resolve().parents[2] / "recipes"


def collect(*argv):
    """Runs ``recipes/collect.py`` with ``argv`` in this process."""
    mp = pytest.MonkeyPatch()
    mp.setattr(sys, "argv", ["collect.py", *map(str, argv)])
    try:
        runpy.run_path(str(RECIPES / "collect.py"), run_name="__main__")
    finally:
        mp.undo()


def expert_pair(seed=0):
    """A start, the pusher's 5 blocks from it and the state they reach (the protocol's goal)."""
    env, rng = PushEnv(seed=seed), np.random.default_rng(seed)
    start = env.random_state(rng)
    env.set_state(start)
    pusher, plan = ExploratoryPusher(seed=seed), []
    for _ in range(5):
        plan.append(pusher.actions(env, rng))
        for a in plan[-1]:
            env.step_low_level(a)
    return start, np.stack(plan), env.get_state()


def test_state_cost_ranks_the_experts_plan_above_standing_still():
    from scripts.diagnostics.oracle_planning import state_costs

    start, plan, goal = expert_pair()
    assert np.linalg.norm(goal[2:4] - start[2:4]) > 5, "the pusher moved the block"
    costs = state_costs(PushEnv(), start, goal, np.stack([plan, np.zeros_like(plan)]))
    assert costs[0] < 0.5 * costs[1]


def test_latent_cost_is_zero_where_a_plan_ends_on_the_goal():
    from scripts.diagnostics.oracle_planning import LatentCost

    start, plan, goal = expert_pair(1)
    wm = JEPAWorldModel(WorldModelConfig.preset("tiny", image_size=16)).eval()
    sim = PushEnv(image_size=16)
    costs = LatentCost(wm, goal, sim)(sim, start, goal, np.stack([plan, np.zeros_like(plan)]))
    assert costs[0] == pytest.approx(0.0, abs=1e-10) and costs[1] > 1e-6


def test_oracle_replays_recorded_pairs(tmp_path, capsys):
    from scripts.diagnostics.oracle_planning import main

    start, _, _ = expert_pair(2)
    goal = start.copy()
    goal[2] += 15.0  # within 20 px already: solved whatever the first block does to the pusher
    cell = tmp_path / "seed0.jsonl"  # one cell's records (recipes/evaluate.py)
    cell.write_text(json.dumps(
        {"episode": 0, "success": False, "start_state": start.tolist(), "goal_state": goal.tolist()}) + "\n")
    main(["--pairs", str(cell), "--cost", "state", "--episodes", "1"])
    assert "1/1 block-only; the recorded episodes: 0/1 (block-only: records made before AdaJEPA's test)\n" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="no episode records"):
        main(["--pairs", str(tmp_path / "none.jsonl"), "--cost", "state"])
    with pytest.raises(SystemExit, match="needs --checkpoint"):
        main(["--pairs", str(cell), "--cost", "latent"])


def test_the_simulator_cost_prices_the_states_the_simulator_reaches_as_the_reference_prices_them(tmp_path, capsys):
    from scripts.diagnostics.oracle_planning import SimulatorCost, main, pose_price

    start, plan, goal = expert_pair(4)
    sim = PushEnv()
    costs = SimulatorCost(agent_weight=1.0, schedule="terminal")(sim, start, goal, np.stack([plan, np.zeros_like(plan)]))
    assert costs[0] == pytest.approx(0.0, abs=1e-6)  # the expert's plan ends on its own goal
    still = SimulatorCost(agent_weight=1.0, schedule="terminal")(sim, start, start, np.zeros((1, 5, 5, 2)))
    assert still[0] == pytest.approx(0.0, abs=1e-6)  # standing still where it started
    angle = np.degrees(abs((goal[4] - start[4] + np.pi) % (2 * np.pi) - np.pi))
    expected = pose_price(np.linalg.norm(goal[2:4] - start[2:4]), angle, np.linalg.norm(goal[0:2] - start[0:2]))
    assert costs[1] == pytest.approx(expected, rel=1e-3)  # zero actions: the start's error to the goal
    cell = tmp_path / "seed0.jsonl"
    near = start.copy()
    near[2] += 15.0  # within 20 px of the block, the pusher where it is: solved at once
    cell.write_text(json.dumps({"episode": 0, "success": False, "start_state": start.tolist(),
                                "goal_state": near.tolist(), "success_tests": {"block": False}}) + "\n")
    main(["--pairs", str(cell), "--cost", "simulator", "--episodes", "1", "--search",
          '{"num_candidates": 4, "top_k": 2, "optim_steps": 1}', "--json", str(tmp_path / "out.json")])
    assert "simulator, the reference's cost (agent weight 1.0, staged), search" in capsys.readouterr().out
    run = json.loads((tmp_path / "out.json").read_text())["runs"][0]
    assert run["totals"]["block_success"] == 1 and run["agent_weight"] == 1.0


def test_a_resumed_sweep_plays_only_the_runs_its_file_lacks_and_refuses_other_settings(tmp_path, capsys):
    from scripts.diagnostics.oracle_planning import main, same_reference

    start, _, _ = expert_pair(4)
    near = start.copy()
    near[2] += 15.0  # solved at once: each run is one cycle
    cell = tmp_path / "seed0.jsonl"
    cell.write_text(json.dumps({"episode": 0, "success": False, "start_state": start.tolist(),
                                "goal_state": near.tolist(), "success_tests": {"block": False}}) + "\n")
    out, small, other = tmp_path / "sweep.json", '{"num_candidates": 4, "top_k": 2, "optim_steps": 1}', \
        '{"num_candidates": 6, "top_k": 2, "optim_steps": 1}'
    common = ["--pairs", str(cell), "--cost", "simulator", "--episodes", "1", "--json", str(out)]
    main(common + ["--search", small])
    first = json.loads(out.read_text())["runs"][0]
    capsys.readouterr()
    main(common + ["--search", other, small, "--resume"])
    printed = capsys.readouterr().out
    assert printed.count("kept") == 1 and f"finished in {out}, kept" in printed
    runs = json.loads(out.read_text())["runs"]
    assert [r["search"]["num_candidates"] for r in runs] == [6, 4]  # in the order asked, the finished one as it was
    assert runs[1] == first
    with pytest.raises(SystemExit, match=r"--resume: .* was written with other settings: episodes 1 there, 2 here"):
        main(common[:4] + ["--episodes", "2", "--json", str(out), "--search", small, "--resume"])
    with pytest.raises(SystemExit, match="--resume reads the finished runs of --json"):
        main(common[:-2] + ["--search", small, "--resume"])
    saved = {"runs": {"k": {}}, "reference": {"transitions": 10, "heldout": [
        {"buffer": "h", "block_px": 26.5, "agent_px": 2.7}]}}
    same_reference(saved, {"transitions": 10, "heldout": [{"buffer": "h", "block_px": 26.5, "agent_px": 2.7}]}, out)
    with pytest.raises(SystemExit, match=r"the refitted state reference differs .*\(10 transitions and held-out errors "
                                         r"\[\('h', 26.6, 2.7\)\] here"):
        same_reference(saved, {"transitions": 10, "heldout": [{"buffer": "h", "block_px": 26.6, "agent_px": 2.7}]}, out)
    with pytest.raises(SystemExit, match="11 transitions"):
        same_reference(saved, {"transitions": 11, "heldout": saved["reference"]["heldout"]}, out)


def test_a_sweep_stopped_mid_run_keeps_its_played_episodes_and_plays_the_rest(tmp_path, capsys):
    from scripts.diagnostics.oracle_planning import main

    start, _, _ = expert_pair(4)
    near = start.copy()
    near[2] += 15.0
    cell = tmp_path / "seed0.jsonl"
    cell.write_text("".join(json.dumps({"seed": 0, "episode": e, "success": False, "start_state": start.tolist(),
                                        "goal_state": near.tolist(), "success_tests": {"block": False}}) + "\n"
                            for e in range(2)))
    out = tmp_path / "sweep.json"
    common = ["--pairs", str(cell), "--cost", "simulator", "--episodes", "2", "--json", str(out),
              "--search", '{"num_candidates": 4, "top_k": 2, "optim_steps": 1}']
    main(common)
    whole = json.loads(out.read_text())
    assert "unfinished" not in whole and len(whole["runs"][0]["episodes"]) == 2
    stopped = dict(whole, runs=[])  # as the file stood after the run's first episode
    stopped["unfinished"] = {"key": json.dumps([{"num_candidates": 4, "optim_steps": 1, "top_k": 2},
                                                {"agent_weight": 1.0, "schedule": "staged", "velocity_weight": 0.0,
                                                 "goal_velocity": "goal", "angle_weight": 1.0}], sort_keys=True),
                             "episodes": whole["runs"][0]["episodes"][:1]}
    out.write_text(json.dumps(stopped))
    capsys.readouterr()
    main(common + ["--resume"])
    printed = capsys.readouterr().out
    assert "holds 0 finished run(s) and 1 episode(s) of an unfinished one" in printed
    assert printed.count("played before, kept") == 1
    resumed = json.loads(out.read_text())
    assert "unfinished" not in resumed
    first, second = resumed["runs"][0]["episodes"]
    assert first == whole["runs"][0]["episodes"][0]  # kept as it was, its time too
    drop = lambda o: {k: v for k, v in o.items() if k != "seconds"}  # noqa: E731
    assert drop(second) == drop(whole["runs"][0]["episodes"][1])  # the rest replayed as the whole run played it


def test_probe_cost_reports_both_cost_terms_per_perturbation():
    from scripts.diagnostics.probe_cost import PERTURBATIONS, cost_sensitivity

    wm = JEPAWorldModel(WorldModelConfig.preset("tiny", image_size=16)).eval()
    costs = cost_sensitivity(wm, goals=3)
    assert set(costs) == set(PERTURBATIONS)
    # z_p encodes the pusher alone: moving or turning the block leaves the proprio term at 0
    assert all(costs[name][1] == 0.0 for name in PERTURBATIONS if name.startswith("block"))
    assert costs["pusher moved 80 px"][1] > costs["pusher moved 30 px"][1] > 0
    # a velocity is in the proprio alone: the frame, so z_v, does not change
    assert costs["pusher at 100 px/s"][0] == 0.0 and costs["pusher at 100 px/s"][1] > 0
    assert all(visual > 0 for name, (visual, _) in costs.items() if name != "pusher at 100 px/s")
    cube = JEPAWorldModel.for_config(WorldModelConfig.preset("tiny-cube", image_size=16))
    with pytest.raises(ValueError, match="push tasks"):
        cost_sensitivity(cube, goals=1)


def test_push_motion_measures_paths_displacements_and_goal_progress(tmp_path, capsys):
    from sandwich_rl.evaluation import RecordStore
    from scripts.diagnostics.push_motion import main, motion_by_arm

    base = {"condition": "pusht/kv2x", "seed": 0, "goal_state": [0, 0, 13, 10, 0, 0, 0]}
    records = [
        # agent 3-4-5 steps twice (path 10); block 10,10 -> 13,14 (moved 5), goal distance 3 -> 4 (+1)
        {**base, "arm": "frozen", "episode": 0, "success": False,
         "states": [[0, 0, 10, 10, 0, 0, 0], [3, 4, 13, 14, 0, 0, 0], [6, 8, 13, 14, 0, 0, 0]]},
        # the block reaches the goal: moved 3, distance 3 -> 0 (-3)
        {**base, "arm": "sandwich", "episode": 0, "success": True,
         "states": [[0, 0, 10, 10, 0, 0, 0], [0, 0, 13, 10, 0, 0, 0]]},
        {**base, "condition": "medium_maze/none", "arm": "frozen", "episode": 1, "success": True,
         "states": [[0, 0, 0, 0], [1, 1, 0, 0]], "goal_state": [1, 1, 0, 0]},  # not a push task: ignored
    ]
    got = motion_by_arm(records)
    assert got["frozen"] == {"episodes": 1, "agent_path": 10.0, "block_moved": 5.0, "goal_distance_change": 1.0,
                             "success": 0.0}
    assert got["sandwich"]["goal_distance_change"] == -3.0 and got["sandwich"]["success"] == 1.0
    store = RecordStore(tmp_path)
    for r in records:
        store.write(r)
    main([str(tmp_path)])
    assert "| sandwich | 1 | 0 | 3.0 | -3.0 | 100.0% |" in capsys.readouterr().out


def test_push_starts_counts_each_pair_once_per_condition(tmp_path, capsys):
    from sandwich_rl.evaluation import RecordStore
    from scripts.diagnostics.push_motion import main, start_distances

    pair = {"condition": "pushobj/square", "seed": 0, "episode": 0, "success": False,
            "start_state": [0, 0, 0, 0, 0, 0, 0], "goal_state": [0, 0, 30, 40, np.pi / 2, 0, 0]}
    far = {**pair, "episode": 1, "start_state": [0, 0, 0, 0, -np.pi / 2, 0, 0], "goal_state": [0, 0, 0, 150, 0, 0, 0]}
    records = [{**pair, "arm": "frozen"}, {**pair, "arm": "sandwich"}, {**far, "arm": "frozen"}]
    assert start_distances(records) == {"pushobj/square": {"episodes": 2, "block_goal_px": 100.0, "angle_deg": 90.0}}
    store = RecordStore(tmp_path)
    for r in records:
        store.write(r)
    main([str(tmp_path), "--starts"])
    assert "| pushobj/square | 2 | 100.0 | 90.0 |" in capsys.readouterr().out


def test_cube_outcomes_splits_episodes_by_where_the_cube_starts_and_ends(tmp_path, capsys):
    from sandwich_rl.evaluation import RecordStore
    from scripts.diagnostics.cube_outcomes import main, outcomes

    def state(x, z):
        return [0.0] * 14 + [x, 0.0, z] + [0.0] * 31  # [qpos (21); qvel (20); ctrl (7)]

    records = [
        # held at the start, dropped 0.1 m away next to a goal on the table: success
        {"condition": "cube/none", "arm": "frozen", "seed": 0, "episode": 0, "success": True,
         "states": [state(0.3, 0.15), state(0.4, 0.02)], "goal_state": state(0.41, 0.02)},
        # on the table, goal in the air: lifted once, put back where it was
        {"condition": "cube/light0.3", "arm": "frozen", "seed": 0, "episode": 1, "success": False,
         "states": [state(0.3, 0.02), state(0.3, 0.1), state(0.3, 0.02)], "goal_state": state(0.5, 0.18)},
    ]
    got = outcomes(records)
    assert got[("frozen", "air -> table")] == {"episodes": 1, "success": 1.0, "ends_on_table": 1.0, "lifted": 0.0,
                                               "dropped_at_once": 1.0, "travel": 0.1}
    assert got[("frozen", "table -> air")]["lifted"] == 1.0 and got[("frozen", "table -> air")]["travel"] == 0.0
    store = RecordStore(tmp_path)
    for r in records:
        store.write(r)
    main([str(tmp_path)])
    out = capsys.readouterr().out
    assert "| frozen | table -> air | 1 | 0% | 100% | 100% | – | 0.000 |" in out
    assert "| frozen | air -> table | 1 | 100% | 100% | 0% | 100% | 0.100 |" in out


def test_cube_outcomes_counts_starts_on_training_trajectories_apart(tmp_path, capsys, monkeypatch):
    import scripts.diagnostics.cube_outcomes as co
    from sandwich_rl.evaluation import RecordStore

    def state(x):
        return [0.0] * 14 + [x, 0.0, 0.02] + [0.0] * 31

    store = RecordStore(tmp_path / "run")
    for e, (x, ok) in enumerate([(0.3, True), (0.4, False), (0.5, True)]):
        store.write({"condition": "cube/none", "arm": "frozen", "seed": 0, "episode": e, "success": ok,
                     "start_state": state(x), "states": [state(x), state(x)], "goal_state": state(x + 0.01)})
    training = np.array([state(0.4), state(0.5 + 1e-6), state(0.9)], np.float32)  # 0.5 up to JSON rounding
    monkeypatch.setattr(co, "training_states", lambda data: training if data.name == "train" else training[:0])
    co.main([str(tmp_path / "run"), "--seen", str(tmp_path / "train"), str(tmp_path / "other")])
    out = capsys.readouterr().out
    assert "| frozen | held out | 1 | 1/1 |" in out
    assert "| frozen | on a training trajectory | 2 | 1/2 |" in out

    reference = {"runs": [{"episodes": [{"seed": 0, "episode": e, "success": ok, "kind": "table -> table"}
                                        for e, ok in ((0, False), (1, True))]}]}  # episode 2: not played there
    (tmp_path / "ref.json").write_text(json.dumps(reference))
    co.main([str(tmp_path / "run"), "--reference", str(tmp_path / "ref.json")])
    out = capsys.readouterr().out
    assert "| table -> table | 2 | 1/2 | 1/2 | +1 / −1 (p = 1.00) |" in out
    assert "| all | 2 | 1/2 | 1/2 | +1 / −1 (p = 1.00) |" in out
    (tmp_path / "far.json").write_text(json.dumps({"runs": [{"episodes": [{**reference["runs"][0]["episodes"][0], "seed": 9}]}]}))
    with pytest.raises(SystemExit, match="is on a pair of"):
        co.main([str(tmp_path / "run"), "--reference", str(tmp_path / "far.json")])


def test_ladder_table_pairs_each_rung_with_the_one_above(tmp_path, capsys):
    import json

    from sandwich_rl.evaluation import RecordStore
    from scripts.tools.ladder import main

    def rung(name, successes, seconds, checkpoint):
        store = RecordStore(tmp_path / name)
        for e, ok in enumerate(successes):
            store.write({"condition": "pusht/none", "arm": "frozen", "seed": 0, "episode": e, "success": ok,
                         "final_distance": 10.0 * (e + 1), "wall_time": seconds, "checkpoint_hash": checkpoint})
        store.write({"condition": "pusht/kv2x", "arm": "frozen", "seed": 0, "episode": 0, "success": True,
                     "final_distance": 0.0, "wall_time": 1.0, "checkpoint_hash": checkpoint})  # another condition
        (tmp_path / name / "model_config.json").write_text(json.dumps({"metadata": {"steps": 3000, "train_seconds": 600, "final_val_pred_mse": 0.0594}}))

    rung("a", [False, True, False], 20.0, "h1")
    rung("b", [True, False, True], 30.0, "h2")
    (tmp_path / "ladder.json").write_text(json.dumps({"condition": "pusht/none", "rungs": [
        {"rung": "a", "lever": "base"}, {"rung": "b", "lever": "more", "steps": "0"}, {"rung": "missing"},
        {"rung": "c", "lever": "branch", "vs": "a"},
        {"rung": "a_shifted", "run": str(tmp_path / "a"), "condition": "pusht/kv2x", "vs": "a"}]}))
    rung("c", [True], 5.0, "h3")
    (tmp_path / "a_shifted").mkdir()
    main([str(tmp_path)])
    out = capsys.readouterr().out.splitlines()
    assert len(out) == 6  # header, rule, the four rungs with records
    assert out[2] == "| `a` | base |  | 3,000 | 10 | 0.059 | 1/3 (33%) | – | 20.0 | 20.0 | `h1` |"
    assert out[3] == "| `b` | more |  | 0 | 10 | 0.059 | 2/3 (67%) | `a`: +2 / −1 of 3 (p = 1.00) | 20.0 | 30.0 | `h2` |"
    assert out[4] == "| `c` | branch |  | 3,000 | 10 | 0.059 | 1/1 (100%) | `a`: +1 / −0 of 1 (p = 1.00) | 10.0 | nan | `h3` |"
    # the same model under a shift, paired with its unshifted episodes; its metadata from its run
    assert out[5] == "| `a_shifted` |  |  | 3,000 | 10 | 0.059 | 1/1 (100%) | `a`: +1 / −0 of 1 (p = 1.00) | 0.0 | nan | `h1` |"
    main([str(tmp_path), "--first", "1"])
    assert capsys.readouterr().out.splitlines()[2] == "| `a` | base |  | 3,000 | 10 | 0.059 | 0/1 (0%) | – | 10.0 | 20.0 | `h1` |"
    # a run directory of several arms: a rung names its arm, and without one it is refused
    RecordStore(tmp_path / "a").write({"condition": "pusht/none", "arm": "sandwich", "seed": 0, "episode": 0,
                                       "success": True, "final_distance": 1.0, "wall_time": 1.0, "checkpoint_hash": "h1"})
    with pytest.raises(SystemExit, match=r"arms \['frozen', 'sandwich'\]: name the rung's \"arm\""):
        main([str(tmp_path)])
    (tmp_path / "ladder.json").write_text(json.dumps({"condition": "pusht/none", "rungs": [
        {"rung": "a", "lever": "base", "arm": "frozen"}, {"rung": "a_sw", "run": str(tmp_path / "a"), "arm": "sandwich"}]}))
    main([str(tmp_path)])
    out = capsys.readouterr().out.splitlines()
    assert out[2] == "| `a` | base |  | 3,000 | 10 | 0.059 | 1/3 (33%) | – | 20.0 | 20.0 | `h1` |"
    assert out[3].startswith("| `a_sw` |  |  | 3,000 | 10 | 0.059 | 1/1 (100%) | `a`: +1 / −0 of 1 (p = 1.00) |")


def test_ladder_says_where_push_episodes_end_paired_against_the_rung_above(tmp_path, capsys):
    import json

    from sandwich_rl.evaluation import RecordStore
    from scripts.tools.ladder import main

    goal = [100.0, 100.0, 200.0, 200.0, 0.0, 0.0, 0.0]

    def rung(name, ends):  # (pusher's, block's) x offsets from their goal positions at the last state
        store = RecordStore(tmp_path / name)
        for e, (agent, block) in enumerate(ends):
            last = [100.0 + agent, 100.0, 200.0 + block, 200.0, 0.0, 0.0, 0.0]
            store.write({"condition": "pusht/none", "arm": "frozen", "seed": 0, "episode": e, "success": False,
                         "success_tests": {"block": False}, "final_distance": block, "wall_time": 1.0,
                         "checkpoint_hash": name, "start_state": goal, "goal_state": goal, "states": [goal, last]})

    rung("a", [(30.0, 10.0), (50.0, 20.0), (10.0, 30.0)])
    rung("b", [(20.0, 40.0), (40.0, 20.0), (40.0, 60.0)])
    (tmp_path / "ladder.json").write_text(json.dumps({"condition": "pusht/none", "rungs": [{"rung": "a"}, {"rung": "b"}]}))
    main([str(tmp_path)])
    out = capsys.readouterr().out.splitlines()
    assert out[out.index("Where the episodes end:") + 4] == "| `a` | 30 | 20 | – | – |"
    # b − a: pusher −10, −10, +30 -> +3.3 ± 13.3, closer on 2, further on 1; block +30, 0, +30 -> +20.0 ± 10.0
    assert out[out.index("Where the episodes end:") + 5] == "| `b` | 40 | 40 | `a`: +3.3 ± 13.3; 2 / 1 | `a`: +20.0 ± 10.0; 0 / 2 |"


def test_ladder_pairs_a_state_reference_run_and_reads_the_endgame(tmp_path, capsys):
    import json

    from sandwich_rl.evaluation import RecordStore
    from scripts.tools.ladder import main

    goal = [100.0, 100.0, 200.0, 200.0, 0.0, 30.0, 40.0]  # the goal's pusher moves at 50 px/s
    store = RecordStore(tmp_path / "model")
    # episode 0: the block in place with the pusher 10 px off, then 40 px off at the end
    # episode 1: the block in place with the pusher 30 px off; episode 2: the block never in place
    trajectories = [[[160.0, 100.0, 200.0, 200.0, 0.0, 0.0, 0.0], [110.0, 100.0, 205.0, 200.0, 0.0, 0.0, 0.0],
                     [140.0, 100.0, 205.0, 200.0, 0.0, 0.0, 0.0]],
                    [[130.0, 100.0, 200.0, 200.0, 0.0, 0.0, 0.0]],
                    [[100.0, 100.0, 260.0, 200.0, 0.0, 0.0, 0.0]]]
    for e, states in enumerate(trajectories):
        store.write({"condition": "pusht/none", "arm": "frozen", "seed": 0, "episode": e, "success": False,
                     "success_tests": {"block": e < 2}, "final_distance": 1.0, "wall_time": 2.0,
                     "checkpoint_hash": "m", "start_state": goal, "goal_state": goal, "states": states})
    pairs = RecordStore(tmp_path / "model").cell_file("pusht/none", "frozen", 0)
    episodes = [{"episode": e, "success": e == 2, "block_success": e == 2, "block_err_px": 5.0, "agent_err_px": 10.0,
                 "seconds": 3.0} for e in range(3)]
    (tmp_path / "ref.json").write_text(json.dumps({"args": {"pairs": str(pairs), "data": "d", "model_steps": "6"},
                                                   "runs": [{"cost": "c", "episodes": episodes}]}))
    (tmp_path / "ladder.json").write_text(json.dumps({"condition": "pusht/none", "rungs": [
        {"rung": "model"}, {"rung": "ref", "reference": str(tmp_path / "ref.json"), "cost": 0}]}))
    main([str(tmp_path)])
    out = capsys.readouterr().out.splitlines()
    ref = next(line for line in out if line.startswith("| `ref` | c |"))
    assert "1/3 (33%) | `model`: +1 / −0 of 3" in ref and "1/3 (33%); +1 / −2 of 3" in ref and "`state reference`" in ref
    # of the two block-only successes one brought the pusher within 20 px; approaches 10 and 30, ends 40 and 30
    assert out[out.index("The endgame of the block-only successes:") + 4] == "| `model` | 2 | 1 | 20 | 35 |"
    assert out[-1].startswith("The goal states' pusher speed, which a proprio term prices: median 50 px/s")
    (tmp_path / "ladder.json").write_text(json.dumps({"condition": "pusht/none", "rungs": [
        {"rung": "ref", "reference": str(tmp_path / "ref.json"), "cost": 3}]}))
    with pytest.raises(SystemExit, match="out of range, the file holds 1 costs"):
        main([str(tmp_path)])
    # one run's pairs split between two processes' files, pooled into one rung
    for name, part in (("a.json", episodes[:2]), ("b.json", episodes[2:])):
        (tmp_path / name).write_text(json.dumps({"args": {"pairs": str(pairs), "data": "d", "model_steps": "6"},
                                                 "runs": [{"cost": "c", "episodes": part}]}))
    (tmp_path / "ladder.json").write_text(json.dumps({"condition": "pusht/none", "rungs": [
        {"rung": "model"}, {"rung": "ref", "reference": [str(tmp_path / "a.json"), str(tmp_path / "b.json")]}]}))
    main([str(tmp_path)])
    pooled = next(line for line in capsys.readouterr().out.splitlines() if line.startswith("| `ref` | c |"))
    assert "1/3 (33%) | `model`: +1 / −0 of 3" in pooled


def test_rollout_errors_score_every_checkpoint_on_the_same_windows(tmp_path, capsys):
    from scripts.diagnostics.rollout_errors import main, rollout_errors

    collect("--task", "pusht", "--episodes", "2", "--blocks-per-episode", "6", "--image-size", "16",
            "--out", tmp_path / "data")
    torch.manual_seed(0)
    for name in ("a", "b"):
        JEPAWorldModel(WorldModelConfig.preset("tiny")).eval().save(tmp_path / name)
    got = rollout_errors([tmp_path / "a", tmp_path / "b"], [tmp_path / "data"], horizons=(1, 5), windows=4)
    assert len(got) == 2 and all(len(v) == 2 and all(e > 0 for e in v) for v in got.values())
    again = rollout_errors([tmp_path / "a"], [tmp_path / "data"], horizons=(1, 5), windows=4)
    assert again[(str(tmp_path / "data"), str(tmp_path / "a"))] == got[(str(tmp_path / "data"), str(tmp_path / "a"))]
    main(["--buffers", str(tmp_path / "data"), "--checkpoints", str(tmp_path / "a"), "--horizons", "1", "5"])
    assert "| 1-block error | 5-block error |" in capsys.readouterr().out


def test_grid_cost_prices_a_grids_cycles_at_each_variants_measured_cycle(tmp_path, capsys):
    import json

    from sandwich_rl.evaluation import RecordStore
    from scripts.tools.grid_cost import main

    store = RecordStore(tmp_path / "grid" / "maze")
    for e, cycles in enumerate([20, 10]):  # 30 cycles that took 3600 s: 120 s per cycle
        store.write({"condition": "medium_maze/none", "arm": "frozen", "seed": 0, "episode": e, "success": cycles < 20,
                     "cycles_used": cycles, "wall_time": 120.0 * cycles})
    RecordStore(tmp_path / "grid" / "push").write({"condition": "pusht/none", "arm": "frozen", "seed": 0, "episode": 0,
                                                   "success": False, "cycles_used": 20, "wall_time": 7200.0})
    rows = [{"condition": "medium_maze/damping50x", "arm": a, "dtype": d, "ms_per_cycle": ms}
            for a, d, ms in [("frozen", "float32", 100e3), ("sandwich", "float32", 140e3),
                             ("frozen", "bfloat16", 60e3), ("sandwich", "bfloat16", 84e3)]]
    (tmp_path / "bench.json").write_text(json.dumps({"rows": rows}))
    totals = main([str(tmp_path / "grid"), "--bench", str(tmp_path / "bench.json")])
    out = capsys.readouterr().out.splitlines()
    # maze: 30 cycles at the mean of 100 and 140 s = 1 h in fp32, at 72 s = 0.6 h in bf16 (measured)
    assert out[2] == "| medium_maze | 2 | 30 | 1.00 | 1.00 | 0.60 |"
    # pusht was not benchmarked: its recorded 2 h at the measured ratio 0.6, marked
    assert out[3] == "| pusht | 1 | 20 | 2.00 | 2.00* | 1.20* |"
    assert totals == pytest.approx({"recorded": 3.0, "float32": 3.0, "bfloat16": 1.8})
    main([str(tmp_path / "grid"), "--bench", str(tmp_path / "bench.json"), "--tasks", "pusht"])
    assert capsys.readouterr().out.splitlines()[-1] == "| all | 1 | 20 | 2.00 | 2.00 | 1.20 |"
    with pytest.raises(SystemExit, match=r"--tasks \['cube'\]: not in"):
        main([str(tmp_path / "grid"), "--bench", str(tmp_path / "bench.json"), "--tasks", "cube"])


def test_the_episode_benchmarks_timers_see_every_part_of_a_cycle():
    """bench_episode.py splits an episode by wrapping the methods a cycle runs through: each part
    must be reached by the policy's path (a refactor that reroutes a call must not leave a part
    silently at zero), and nothing may count twice."""
    from collections import defaultdict

    from torchrl.envs import InitTracker, StepCounter, TransformedEnv

    from benchmarks.bench_episode import timers
    from sandwich_rl import AdaptivePlanningPolicy, JEPAWorldModel, LatentCEMPlanner, TestTimeAdapter, make_arm
    from tests.core.mock_env import MockGoalEnv

    arm = make_arm("sandwich", JEPAWorldModel("tiny").eval())
    policy = AdaptivePlanningPolicy(LatentCEMPlanner(arm.model, num_candidates=8, top_k=2, optim_steps=2, horizon=3),
                                    TestTimeAdapter(arm), seed=0)
    env = TransformedEnv(MockGoalEnv(), StepCounter(max_steps=4)).append_transform(InitTracker())
    totals, calls = defaultdict(float), {}
    with timers(totals, ["medium_maze/none"], calls):
        env.rollout(4, policy)
    assert {k for k, v in totals.items() if v > 0} == {"planning", "encoding", "adaptation"}
    # four cycles: four plans (one cem call each); three transitions observed and stepped on
    assert calls == {"LatentCEMPlanner.cem": 4, "LatentCEMPlanner._encode_episodes": 4,
                     "TestTimeAdapter.observe": 3, "TestTimeAdapter.step_episodes": 3}
    assert LatentCEMPlanner.cem.__name__ == "cem"  # unwrapped again


def test_the_state_reference_learns_block_dynamics_and_its_cost_follows_the_schedule(tmp_path):
    from scripts.diagnostics.oracle_planning import (ReferenceCost, StateDynamics, block_pose_errors, block_transitions,
                                                     fit_state_dynamics, state_features)

    out = tmp_path / "pusht"
    collect("--task", "pusht", "--episodes", "4", "--blocks-per-episode", "5", "--image-size", "16", "--out", out)
    model = fit_state_dynamics(out, steps=200, batch=32, width=32, shape="T")  # a PushT buffer: all of it
    with pytest.raises(ValueError, match="no block transitions of the shape 'L'"):
        block_transitions(out, shape="L")
    start, plan, goal = expert_pair(3)
    feats = state_features(torch.tensor(np.stack([start, goal])))
    assert feats.shape == (2, 8) and torch.allclose(feats[0, 4:6].norm(), torch.tensor(1.0, dtype=feats.dtype))
    px, deg = block_pose_errors(feats[:1].float(), feats[1:].float())
    assert px.item() == pytest.approx(np.linalg.norm(goal[2:4] - start[2:4]), rel=1e-4)
    # a cost that sees only the last block in its first cycles (staged), every block after them
    zero = StateDynamics(width=4)
    for p in zero.parameters():
        torch.nn.init.zeros_(p)
    plans = np.zeros((2, 5, 5, 2))
    staged = ReferenceCost(zero, agent_weight=0.0, schedule="staged")
    here = staged(None, goal, goal, plans, cycle=1)
    assert np.allclose(here, 0.0)  # a model that predicts no change, from the goal itself
    there = staged(None, start, goal, plans, cycle=1)
    expected = (np.linalg.norm(goal[2:4] - start[2:4]) / 20) ** 2 + (deg.item() / 20) ** 2
    assert there == pytest.approx(np.full(2, expected), rel=1e-4)
    assert ReferenceCost(zero, 0.0, "all")(None, start, goal, plans) == pytest.approx(there, rel=1e-4)
    agent = ReferenceCost(zero, agent_weight=1.0, schedule="terminal")(None, start, goal, plans)
    assert agent[0] == pytest.approx(expected + (np.linalg.norm(goal[0:2] - start[0:2]) / 20) ** 2, rel=1e-4)
    # the angle's term alone scales with its weight (a model's cost may price the angle more)
    angle = ReferenceCost(zero, 0.0, "terminal", angle_weight=3.0)(None, start, goal, plans)
    assert angle[0] - there[0] == pytest.approx(2.0 * (deg.item() / 20) ** 2, rel=1e-3)
    # the agent's velocity, priced against the goal state's or against rest, per 100 px/s
    moving = goal.copy()
    moving[5:7] = [30.0, 40.0]  # 50 px/s
    to_goal = ReferenceCost(zero, 0.0, "terminal", velocity_weight=2.0)(None, moving, goal, plans)
    to_rest = ReferenceCost(zero, 0.0, "terminal", velocity_weight=2.0, goal_velocity="rest")(None, moving, moving, plans)
    assert to_goal[0] == pytest.approx(2.0 * (np.linalg.norm(goal[5:7] - moving[5:7]) / 100) ** 2, rel=1e-4)
    assert to_rest[0] == pytest.approx(2.0 * 0.5 ** 2, rel=1e-4)
    with pytest.raises(ValueError, match="goal_velocity must be"):
        ReferenceCost(zero, 1.0, "staged", goal_velocity="still")
    assert model.rollout(feats[:1].float(), torch.tensor(plan[None], dtype=torch.float32)).shape == (1, 5, 8)
    # the same reference on a model's own object block: its transitions read the buffer's frames
    from sandwich_rl import JEPAWorldModel, WorldModelConfig
    from sandwich_rl.data import load_buffer, read_rows
    from scripts.diagnostics.pose_probe import object_block_features

    wm = JEPAWorldModel(WorldModelConfig.preset("tiny", object_dims=4, object_scale=5.0)).eval()
    x, a, y = block_transitions(out, object_block_features(wm), keys=("pixels",))
    rows = read_rows(load_buffer(out), ["pixels", "proprio", "action_valid", "episode"])
    ok = rows["action_valid"][:-1] & (rows["episode"][:-1] == rows["episode"][1:])
    with torch.no_grad():
        z_v, _ = wm.encode_obs(rows["pixels"], rows["proprio"])
    torch.testing.assert_close(x[:, :4], z_v[:-1][ok][:, -4:] / 5.0)
    torch.testing.assert_close(y[:, :4], z_v[1:][ok][:, -4:] / 5.0)
    assert fit_state_dynamics(out, steps=2, batch=8, width=8, features=object_block_features(wm),
                              keys=("pixels",))(x[:2], a[:2]).shape == (2, 8)
    with pytest.raises(ValueError, match="schedule must be"):
        ReferenceCost(zero, 1.0, "sometimes")


def test_the_pose_probe_reads_a_latent_that_is_the_pose():
    from scripts.diagnostics.pose_probe import fit_ridge, pose_errors, pose_share, pose_targets, predict_ridge

    rng = np.random.default_rng(0)
    env = PushEnv(seed=0)
    states = np.stack([env.random_state(rng) for _ in range(300)])
    y = pose_targets(states)
    z = np.c_[y, rng.normal(size=(300, 20)) * 0.01]  # the pose itself plus small noise features
    lin = fit_ridge(z[:250], y[:250], alpha=1e-6)
    err = pose_errors(predict_ridge(lin, z[250:]), y[250:])
    assert err["block_px"] < 1e-2 and err["angle_deg"] < 1e-2 and err["agent_px"] < 1e-2
    # the pose explains the block's four columns, and of the agent's only what random states tie
    # to the block (the agent is drawn clear of it)
    zc = z - z.mean(0)
    share = pose_share(z, y[:, :4])
    assert share == pytest.approx((zc[:, :4] ** 2).sum() / (zc**2).sum(), abs=0.02)
    assert pose_share(z[:, 4:], y[:, :4]) < 0.05


def test_the_object_reference_reads_the_models_object_block_and_the_pushers_proprio():
    from sandwich_rl import JEPAWorldModel, WorldModelConfig
    from scripts.diagnostics.oracle_planning import StateDynamics, state_features
    from scripts.diagnostics.pose_probe import object_block_features

    torch.manual_seed(0)
    wm = JEPAWorldModel(WorldModelConfig.preset("tiny", object_dims=4, object_scale=5.0)).eval()
    pixels = torch.randint(0, 256, (3, 16, 16, 3), dtype=torch.uint8)
    state = torch.tensor([[156.0, 306.0, 0, 0, 0, 50.0, -100.0]] * 3)
    proprio = state[:, [0, 1, 5, 6]]
    feats = object_block_features(wm)({"pixels": pixels, "proprio": proprio})
    with torch.no_grad():
        z_v, _ = wm.encode_obs(pixels, proprio)
    torch.testing.assert_close(feats[:, :4], z_v[:, -4:] / 5.0)
    # the pusher as the state reference's features hold it: x, y per 100 px about the centre, then velocity
    torch.testing.assert_close(feats[:, 4:], state_features(state)[:, [0, 1, 6, 7]])
    assert StateDynamics(width=8, features=feats.shape[-1])(feats, torch.zeros(3, 5, 2)).shape == (3, 8)


def test_the_dynamics_diagnostic_scores_the_block_and_the_pusher_after_five_blocks(tmp_path):
    from sandwich_rl import JEPAWorldModel, WorldModelConfig
    from sandwich_rl.data import load_buffer, read_rows
    from scripts.diagnostics.oracle_planning import fit_state_dynamics
    from scripts.diagnostics.pose_probe import pose_dynamics

    out = tmp_path / "pusht"
    collect("--task", "pusht", "--episodes", "4", "--blocks-per-episode", "8", "--image-size", "16", "--out", out)
    torch.manual_seed(0)
    wm = JEPAWorldModel(WorldModelConfig.preset("tiny")).eval()
    dim = wm.config.visual_dim * wm.config.num_patches
    centre = np.array([256.0, 256.0, 1.0, 0.0, 256.0, 256.0])
    lin = (np.zeros((dim, 6)), centre, np.zeros(dim))  # a probe that reads every latent as the canvas's centre
    reference = fit_state_dynamics(out, steps=2, batch=8, width=8)
    got = pose_dynamics(wm, lin, out, windows=3, reference=reference, shape="T")
    assert {"agent_encoder_px", "agent_rollout_px", "agent_proprio_rollout_px", "agent_speed_rollout",
            "agent_stays_px", "agent_reference_px", "agent_speed_reference"} <= set(got)
    assert got["agent_encoder_px"] == got["agent_rollout_px"]  # the constant probe: the same reading
    states = read_rows(load_buffer(out), ["state"])["state"].double().numpy()
    assert 0.0 <= got["agent_stays_px"] <= np.ptp(states[:, 0:2], axis=0).max() * 2 ** 0.5
    assert got["agent_encoder_px"] <= np.linalg.norm(np.abs(states[:, 0:2] - 256.0).max(0)) + 1e-6
    with pytest.raises(ValueError, match="no held-out window in which the L block moves"):
        pose_dynamics(wm, lin, out, windows=3, shape="L")  # a PushT buffer holds no L


def test_the_pose_probe_refuses_a_buffer_that_is_not_a_push_collection(tmp_path, capsys):
    from scripts.diagnostics.pose_probe import main

    with pytest.raises(SystemExit):
        main(["checkpoints/pusht", "--buffer", str(tmp_path / "nothing")])
    assert "not a push buffer of recipes/collect.py" in capsys.readouterr().err


def test_the_cube_reference_plans_with_learned_state_dynamics_and_replays_the_experts_plan(tmp_path, capsys):
    pytest.importorskip("ogbench")
    from sandwich_rl.data import load_buffer, trajectory_arrays
    from scripts.diagnostics.cube_reference import EFFECTOR, cube_features, data_summary, main, positions

    out = tmp_path / "cube"
    collect("--task", "cube", "--episodes", "2", "--blocks-per-episode", "6", "--heldout-fraction", "0.5",
            "--image-size", "16", "--out", out)
    summary = data_summary(out)
    assert (summary["trajectories"], summary["rows"], summary["windows"]) == (1, 7, 2)
    held = trajectory_arrays(load_buffer(out / "heldout"), ["state", "proprio", "action"])
    state, proprio = (torch.as_tensor(held[k][0]) for k in ("state", "proprio"))
    feats = cube_features(state, proprio)  # (7, 29)
    assert torch.allclose(positions(feats), state[:, 14:17], atol=1e-6)
    assert torch.allclose(positions(feats, EFFECTOR), proprio[:, 0:3], atol=1e-6) and feats.shape == (7, 29)
    expert = tmp_path / "goal_trajectories.npz"  # the held-out trajectory the pairs are drawn from
    np.savez(expert, states=held["state"], actions=held["action"])
    start, goal = held["state"][0, 0], held["state"][0, 5]
    cell = tmp_path / "seed0.jsonl"
    cell.write_text("".join(json.dumps({"seed": 0, "episode": e, "success": False, "start_state": start.tolist(),
                                        "goal_state": g.tolist()}) + "\n" for e, g in enumerate([goal, start])))
    result = tmp_path / "reference.json"
    main(["--pairs", str(cell), "--data", str(out), "--heldout", str(expert), "--model-steps", "20", "--width", "16",
          "--cycles", "1", "--json", str(result)])
    assert "expert's plans: " in capsys.readouterr().out
    written = json.loads(result.read_text())
    assert written["heldout_errors"]["windows"] == 2  # one held-out trajectory of 6 blocks: two 5-block windows
    run = written["runs"][0]
    # the expert's own 5 blocks, played from the recorded start, end on the goal
    assert run["totals"]["episodes"] == 2 and run["episodes"][0]["plans"]["expert"]["played_error"] < 0.01
    assert run["episodes"][1]["success"] and run["episodes"][1]["cycles"] == 1  # the goal is the start
    with pytest.raises(SystemExit, match="no episode records"):
        main(["--pairs", str(tmp_path / "none.jsonl"), "--data", str(out), "--heldout", str(expert)])
    # stopped after its first episode: --resume keeps it and plays the second
    args = ["--pairs", str(cell), "--data", str(out), "--heldout", str(expert), "--model-steps", "20", "--width", "16",
            "--cycles", "1", "--json", str(result)]
    stopped = dict(written, runs=[], unfinished={"key": json.dumps([{}, 0.0]), "episodes": run["episodes"][:1]})
    result.write_text(json.dumps(stopped))
    capsys.readouterr()
    main(args + ["--resume"])
    assert capsys.readouterr().out.count("played before, kept") == 1
    resumed = json.loads(result.read_text())["runs"]
    assert len(resumed) == 1 and resumed[0]["episodes"][0] == run["episodes"][0]
    assert resumed[0]["totals"]["episodes"] == 2 and resumed[0]["episodes"][1]["success"]
    main(args + ["--resume", "--effector-weight", "0", "1"])  # a finished run kept, a new one played
    assert [r["effector_weight"] for r in json.loads(result.read_text())["runs"]] == [0.0, 1.0]
    tampered = json.loads(result.read_text())
    tampered["heldout_errors"]["cube_after_1"] += 1e-3
    result.write_text(json.dumps(tampered))
    with pytest.raises(SystemExit, match=r"^--resume: the refitted cube reference differs from the one"):
        main(args + ["--resume"])
    with pytest.raises(SystemExit, match=r"--resume: .* was written with other settings: cycles 1 there, 2 here"):
        main(args[:-4] + ["--cycles", "2", "--json", str(result), "--resume"])
    # --features grasp: the reference sees what a cube model's object token holds, the rest held at 0
    import scripts.diagnostics.cube_reference as reference
    from sandwich_rl.data import read_rows

    load_rows = lambda path: read_rows(load_buffer(path), ["state", "proprio"])  # noqa: E731
    seen = []
    fit = reference.fit_state_dynamics
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(reference, "fit_state_dynamics",
                   lambda *a, features, **k: seen.append(features(load_rows(out))) or fit(*a, features=features, **k))
        main(args[:-2] + ["--features", "grasp", "--json", str(tmp_path / "grasp.json")])
    assert seen[0].abs().sum(0).nonzero().flatten().tolist() == [12, 13, 14, 17, 19, 20, 21]
    assert json.loads((tmp_path / "grasp.json").read_text())["args"]["features"] == "grasp"
    assert reference.KEPT is None  # every feature again after the run
    # --reading-noise: the goal read once with noise, the state once per cycle, the simulator untouched
    goals, reads = [], []
    with pytest.MonkeyPatch.context() as mp:
        cost_class, noise_class = reference.CubeReferenceCost, reference.ReadingNoise
        mp.setattr(reference, "CubeReferenceCost", lambda m, goal, *a: goals.append(goal) or cost_class(m, goal, *a))

        class Counted(noise_class):
            def __call__(self, feats):
                reads.append(feats)
                return super().__call__(feats)

        mp.setattr(reference, "ReadingNoise", Counted)
        main(args[:-2] + ["--reading-noise", "6", "12", "--json", str(tmp_path / "noisy.json")])
    noisy = json.loads((tmp_path / "noisy.json").read_text())
    assert noisy["args"]["reading_noise"] == "[6.0, 12.0]" and noisy["runs"][0]["totals"]["episodes"] == 2
    assert noisy["runs"][0]["episodes"][1]["success"]  # the goal is the start: the simulator says so, not the reading
    assert len(goals) == 2 and len(reads) == 2 + 2  # each episode: its goal, then its one cycle's state
    assert not torch.equal(positions(goals[0]), positions(reads[0])) and torch.equal(goals[0][:12], reads[0][:12])
    with pytest.raises(ValueError, match="--reading-noise takes two finite millimetres >= 0, got -1.0 and 12.0"):
        reference.ReadingNoise(-1.0, 12.0, seed=0)


def test_ladder_paired_count_never_prints_a_p_that_reads_as_zero():
    from scripts.tools.ladder import paired_count

    base = {e: False for e in range(12)}
    assert paired_count({e: True for e in range(12)}, base) == "+12 / −0 of 12 (p < 0.01)"
    assert paired_count({0: True, 1: True, **{e: False for e in range(2, 12)}}, base) == "+2 / −0 of 12 (p = 0.50)"


def _papers_cem(cost, mean, rng, candidates=200, elites=30, iterations=10, cycle=1):
    """The reference's CEM before its search had options: the specification its default keeps."""
    std = np.ones_like(mean)
    for _ in range(iterations):
        plans = np.clip(mean + std * rng.normal(size=(candidates, *mean.shape)), -1.0, 1.0)
        plans[0] = np.clip(mean, -1.0, 1.0)
        elite = plans[np.argsort(cost(plans, cycle))[:elites]]
        mean, std = elite.mean(0), elite.std(0)
    return mean


def test_the_references_cem_is_the_papers_by_default_and_takes_the_planners_search():
    from scripts.diagnostics.oracle_planning import cem_plan, search_settings

    target = np.full((3, 5, 2), 0.4)
    cost = lambda plans, cycle: ((plans - target) ** 2).sum(axis=(1, 2, 3))  # noqa: E731
    mean = np.zeros((3, 5, 2))
    assert np.array_equal(cem_plan(cost, mean, np.random.default_rng(7), candidates=20, elites=5, iterations=3),
                          _papers_cem(cost, mean, np.random.default_rng(7), 20, 5, 3))
    icem = search_settings({"num_candidates": 20, "top_k": 5, "optim_steps": 3, "noise_beta": 2.0,
                            "keep_elites": 0.4, "shift_elites": True, "plan_from": "best"})
    assert (icem["candidates"], icem["elites"], icem["iterations"]) == (20, 5, 3)
    scored = []
    recording = lambda plans, cycle: scored.append(plans.copy()) or cost(plans, cycle)  # noqa: E731
    memory = {}
    best = cem_plan(recording, mean, np.random.default_rng(7), memory=memory, **icem)
    assert cost(best[None], 1)[0] == min(cost(p, 1).min() for p in scored)  # never costlier than a kept elite
    assert memory["elites"].shape == (2, 3, 5, 2)  # 40% of 5 elites, for the next cycle
    with pytest.raises(ValueError, match=r"unknown search setting\(s\) \['sampler'\]"):
        search_settings({"sampler": "icem"})
    with pytest.raises(ValueError, match="noise_beta must be a finite number >= 0"):
        search_settings({"noise_beta": -2})


def test_the_reference_pools_several_buffers_and_refuses_one_without_simulator_states(tmp_path):
    from tensordict import TensorDict
    from torchrl.data import LazyMemmapStorage, ReplayBuffer

    from scripts.diagnostics.oracle_planning import block_transitions, fit_state_dynamics, heldout_errors

    a, b = tmp_path / "a", tmp_path / "b"
    collect("--task", "pusht", "--episodes", "3", "--blocks-per-episode", "4", "--image-size", "16", "--out", a)
    collect("--task", "pusht", "--episodes", "2", "--blocks-per-episode", "6", "--image-size", "16", "--seed", "1",
            "--heldout-fraction", "0.5", "--out", b)
    xa, xb, pooled = block_transitions(a), block_transitions(b), block_transitions([a, b])
    assert len(xa[0]) == 3 * 4 and len(xb[0]) == 1 * 6 and len(pooled[0]) == 18
    assert all(torch.equal(p, torch.cat([x, y])) for p, x, y in zip(pooled, xa, xb))
    model = fit_state_dynamics([a, b], steps=3, batch=8, width=8)
    assert model.transitions == 18
    errors = heldout_errors(model, b / "heldout", windows=4)
    assert errors["windows"] >= 1 and errors["block_px"] >= 0 and errors["agent_px"] >= 0
    stateless = tmp_path / "stateless"
    rb = ReplayBuffer(storage=LazyMemmapStorage(2, scratch_dir=stateless / "storage"))
    rb.extend(TensorDict(pixels=torch.zeros(2, 16, 16, 3, dtype=torch.uint8), proprio=torch.zeros(2, 4),
                         action=torch.zeros(2, 5, 2), action_valid=torch.ones(2, dtype=torch.bool),
                         episode=torch.zeros(2, dtype=torch.int64), batch_size=[2]))
    rb.dumps(stateless)
    with pytest.raises(ValueError, match=r"its rows hold no \['state'\].*records the simulator state"):
        block_transitions([a, stateless])


def test_reference_runs_pairs_the_runs_of_several_references_and_plots_them(tmp_path, capsys):
    from scripts.tools.reference_runs import main as reference_runs

    def write(name, transitions, searches):
        runs = [{"search": search, "totals": {"episodes": 4, "success": sum(s), "block_success": sum(b),
                                              "seconds_per_failing_episode": 2.0},
                 "episodes": [{"seed": 0, "episode": i, "success": s[i], "block_success": b[i]} for i in range(4)]}
                for search, s, b in searches]
        path = tmp_path / f"{name}.json"
        path.write_text(json.dumps({"reference": {"transitions": transitions, "fit_steps": 100, "fit_seconds": 1.0,
                                                  "heldout": [{"block_px": 33.2, "agent_px": 5.8, "windows": 512}]},
                                    "runs": runs}))
        return path

    small = write("x1", 1000, [({}, [1, 0, 0, 0], [1, 1, 0, 0]), ({"optim_steps": 30}, [1, 1, 0, 0], [1, 1, 1, 0])])
    big = write("x4", 4000, [({}, [0, 1, 1, 1], [1, 1, 1, 1]), ({"optim_steps": 30}, [1, 1, 1, 1], [1, 1, 1, 1])])
    reference_runs([str(small), str(big), "--plot", str(tmp_path / "curve.png")])
    out = capsys.readouterr().out
    assert "| 2 | 4,000 | 100 | 33 / 6 | the paper's CEM | 3/4 | 4/4 | +3 / −1 (p = 0.62); +2 / −0 (p = 0.50) | 2.0 |" in out
    assert "| 1 | 1,000 | 100 | 33 / 6 | optim_steps 30 | 2/4 | 3/4 | +1 / −0" in out
    assert (tmp_path / "curve.png").stat().st_size > 0
    other = tmp_path / "other.json"
    other.write_text(json.dumps({"args": {}, "runs": []}))
    with pytest.raises(SystemExit, match="not a state reference's runs"):
        reference_runs([str(other)])


def test_reference_runs_count_the_cubes_pick_ups_apart(tmp_path, capsys):
    from scripts.tools.reference_runs import main as reference_runs

    kinds = ["table -> air", "table -> air", "air -> table", "air -> table"]

    def run(search, success):
        kind = {}
        for k, s in zip(kinds, success):
            kind.setdefault(k, {"episodes": 0, "success": 0, "lifted": 0})
            kind[k]["episodes"] += 1
            kind[k]["success"] += s
        return {"effector_weight": 1.0, "search": search, "episodes": [
            {"seed": 0, "episode": i, "success": bool(s), "kind": kinds[i]} for i, s in enumerate(success)],
            "totals": {"episodes": 4, "success": sum(success), "lifted": 1, "kinds": kind,
                       "seconds_per_failing_episode": 3.0}}

    path, grasp = tmp_path / "cube.json", tmp_path / "grasp.json"
    path.write_text(json.dumps({"args": {"data": "data/cube"}, "heldout_errors": {"cube_after_5": 0.0033}, "runs": [
        run({}, [0, 0, 1, 0]), run({"noise_beta": 2}, [1, 1, 1, 1])]}))  # written before --features existed
    grasp.write_text(json.dumps({"args": {"data": "data/cube", "features": "grasp", "model_steps": "150",
                                          "reading_noise": "[6.0, 12.0]"},
                                 "heldout_errors": {"cube_after_5": 0.0041}, "runs": [run({}, [1, 0, 1, 0])]}))
    reference_runs([str(path), str(grasp)])
    out = capsys.readouterr().out
    assert "| 0 | data/cube, all | 3 | 1 | the paper's CEM | 1/4 | 0/2 | 1/4 | – | 3.0 |" in out
    assert "| 1 | data/cube, all | 3 | 1 | noise_beta 2 | 4/4 | 2/2 | 1/4 | +3 / −0 (p = 0.25); +2 / −0 (p = 0.50) | 3.0 |" in out
    assert "| 2 | data/cube, grasp | 4 | 1 | the paper's CEM | 2/4 | 1/2 | 1/4 | +1 / −0 (p = 1.00); +1 / −0 (p = 1.00) | 3.0 |" in out
    assert out.count("| 3.0 | –; – |") == 2 and out.count("| 3.0 | 150; 6 / 12 |") == 1  # how each was fitted and read
    push = tmp_path / "push.json"
    push.write_text(json.dumps({"reference": {"transitions": 1, "fit_steps": 1, "heldout": []}, "runs": [
        {"search": {}, "totals": {"episodes": 0, "success": 0, "block_success": 0}, "episodes": []}]}))
    with pytest.raises(SystemExit, match="^the files mix the cube reference's runs with a push reference's"):
        reference_runs([str(path), str(push)])


def test_a_model_card_names_the_pooled_data_the_fitted_dynamics_and_both_push_tests(tmp_path, capsys):
    import json

    from scripts.tools.model_card import main as model_card
    from sandwich_rl import JEPAWorldModel
    from sandwich_rl.evaluation import RecordStore

    meta = {"data": "data/a", "extra_data": ["data/b"], "train_rows": 1000, "heldout_rows": 50, "steps": 10,
            "batch_windows": 4, "train_seconds": 60, "final_train_pred_mse": 0.5, "final_val_pred_mse": 0.6,
            "recipe": "recipes/pretrain.py --data data/a",
            "dynamics_fit": {"fresh": ["proprio_dynamics"], "transitions": 1234, "data": ["data/a", "data/b"],
                             "steps": 100, "batch": 512, "source": "ckpt/src", "source_hash": "abc",
                             "val_object": 0.0123, "val_proprio": 0.0045, "recipe": "recipes/fit_dynamics.py --proprio"}}
    JEPAWorldModel("tiny").save(tmp_path / "pusht", metadata=meta)
    run = tmp_path / "eval"
    store = RecordStore(run)
    for e, (joint, block) in enumerate([(True, True), (False, True), (False, False), (False, True)]):
        store.write({"condition": "pusht/none", "arm": "frozen", "seed": 0, "episode": e, "success": joint,
                     "success_tests": {"block": block}, "checkpoint_hash": "h"})
    settings = {"num_candidates": 200, "top_k": 30, "optim_steps": 10, "horizon": 5, "cycles": 20, "seeds": [0],
                "planning": {"noise_beta": 2}}
    (run / "grid.json").write_text(json.dumps({"settings": settings}))
    (run / "command.txt").write_text("python recipes/evaluate.py --planning '{\"noise_beta\": 2}'\n")
    model_card([str(tmp_path / "pusht"), "--eval", str(run)])
    card = (tmp_path / "pusht" / "README.md").read_text()
    assert "- data: `data/a` + `data/b`: 1,000 training rows" in card
    assert ("fitted on 1,234 block transitions of `data/a`, `data/b` as frozen latents, 100 steps of 512, from "
            "`ckpt/src` (hash `abc`); held-out one-step loss: object 0.0123, proprio 0.0045") in card
    assert "| `pusht/none` | frozen | 25.0 | 4 | 75.0 |" in card
    assert "planner options over them `{\"noise_beta\": 2}`" in card


def test_a_model_card_names_the_machine_each_stage_ran_on_and_appends_its_notes(tmp_path):
    from scripts.tools.model_card import main as model_card
    from sandwich_rl import JEPAWorldModel

    meta = {"data": "data/a", "train_rows": 1000, "heldout_rows": 50, "steps": 10, "batch_windows": 4,
            "train_seconds": 600, "machine": "AMD EPYC: native bf16 (AVX-512 BF16, AVX512)",
            "final_train_pred_mse": 0.5, "final_val_pred_mse": 0.6, "recipe": "recipes/pretrain.py --data data/a",
            "dynamics_fit": {"fresh": [], "transitions": 10, "data": ["data/a"], "steps": 100, "batch": 512,
                             "seconds": 1200, "machine": "Intel Xeon: native bf16 (AMX)", "source": "s",
                             "source_hash": "abc", "val_object": 0.01, "recipe": "recipes/fit_dynamics.py"}}
    JEPAWorldModel("tiny").save(tmp_path / "pusht", metadata=meta)
    notes = tmp_path / "notes.md"
    notes.write_text("## Departures\n\nThe object block is grounded in the simulator state.\n")
    model_card([str(tmp_path / "pusht"), "--notes", str(notes)])
    card = (tmp_path / "pusht" / "README.md").read_text()
    assert "10 min on AMD EPYC: native bf16 (AVX-512 BF16, AVX512) (2 cores)" in card
    assert "100 steps of 512 (20 min on Intel Xeon: native bf16 (AMX)), from `s`" in card
    assert card.rstrip().endswith("## Departures\n\nThe object block is grounded in the simulator state.")
    with pytest.raises(SystemExit):
        model_card([str(tmp_path / "pusht"), "--notes", str(tmp_path / "missing.md")])


def test_diagnose_planning_on_the_cube_keeps_one_kind_of_window_and_executes_both_plans(tmp_path, capsys):
    pytest.importorskip("ogbench")
    from sandwich_rl import PatchWorldModel
    from scripts.diagnostics.diagnose_planning import main as diagnose, window_kind

    data = tmp_path / "cube"
    collect("--task", "cube", "--episodes", "3", "--blocks-per-episode", "8", "--heldout-fraction", "0.34",
            "--image-size", "16", "--out", data)
    PatchWorldModel("tiny-cube").eval().save(tmp_path / "ckpt")
    args = [str(tmp_path / "ckpt"), "--buffer", str(data / "heldout"), "--task", "cube", "--pairs", "2",
            "--planning", '{"num_candidates": 8, "top_k": 2, "optim_steps": 1}', "--json", str(tmp_path / "d.json")]
    diagnose(args)
    out = capsys.readouterr().out
    assert "CEM's plan executed open-loop: success" in out and "the expert's executed open-loop: success" in out
    rows = json.loads((tmp_path / "d.json").read_text())["pairs"]
    assert len(rows) == 2 and {"cube_err_m", "in_air", "success"} <= set(rows[0]["expert_outcome"])
    assert all(r["window"][1] in (2, 3) for r in rows)  # the start is row 2 of a window from row 0 or 1
    assert np.asarray(rows[0]["plan"]).shape == (5, 5, 5)  # CEM's whole plan: horizon × frameskip × action
    # the expert's 5 blocks, replayed from the window's start, end where the recorded goal is
    assert all(r["expert_outcome"]["cube_err_m"] < 0.01 and r["expert_outcome"]["success"] for r in rows)
    # where the expert's plan leaves the cube is where the goal holds it
    assert all(r["expert_outcome"]["in_air"] == r["kind"].endswith("air") for r in rows)
    assert "effector's closest approach to the cube" in out
    from sandwich_rl.data import load_buffer

    # the saved plans replayed: the expert's blocks from the window's start retrace the recorded trajectory
    from envs.cube import CUBE_QPOS
    from scripts.diagnostics.cube_plan_replay import main as replay

    held = load_buffer(data / "heldout").storage.get(torch.arange(9))  # one trajectory: windows from rows 0 and 1
    replayed = replay([str(tmp_path / "d.json"), "--buffer", str(data / "heldout")])
    assert len(replayed["cem"]) == len(replayed["expert"]) == len(rows)
    for r, run, cem in zip(rows, replayed["expert"], replayed["cem"]):
        recorded = held["state"][r["window"][1] + 1 : r["window"][1] + 6, CUBE_QPOS][:, 2]  # the cube's height after each block
        assert run["highest_m"] == pytest.approx(float(recorded.max()), abs=1e-3)
        # the diagnosis recorded the same approach when it played both plans (CEM's is saved to 4 decimals)
        assert r["expert_outcome"]["closest_m"] == pytest.approx(run["closest_m"])
        assert r["closest_m"] == pytest.approx(cem["closest_m"], abs=1e-4)
    assert "closest approach to the cube" in capsys.readouterr().out
    from scripts.diagnostics.diagnose_planning import read_diagnosis, write_diagnosis

    packed = tmp_path / "d.json.gz"  # a gzip-compressed diagnosis replays as the plain file does
    write_diagnosis(packed, read_diagnosis(tmp_path / "d.json"))
    assert packed.read_bytes()[:2] == b"\x1f\x8b" and replay([str(packed), "--buffer", str(data / "heldout")]) == replayed
    (tmp_path / "bare.json").write_text(json.dumps({"pairs": [{"cem": 1.0}]}))
    with pytest.raises(SystemExit, match="no saved plans"):
        replay([str(tmp_path / "bare.json"), "--buffer", str(data / "heldout")])
    diagnose(args + ["--bang-gripper"])  # the sampled gripper commands snapped to -1 / +1
    assert {abs(step[-1]) for r in json.loads((tmp_path / "d.json").read_text())["pairs"]
            for block in r["plan"] for step in block} == {1.0}
    kinds = {window_kind(held[s : s + 8]) for s in (0, 1)}
    kind = sorted(kinds)[0]
    diagnose(args + ["--kind", kind])
    kept = json.loads((tmp_path / "d.json").read_text())["pairs"]
    assert {r["kind"] for r in kept} == {kind} and len({tuple(r["window"]) for r in kept}) == len(kept)  # distinct
    absent = sorted({"table -> table", "table -> air", "air -> table", "air -> air"} - kinds)[0]
    with pytest.raises(SystemExit, match=f"no '{absent}' window among 16 drawn"):
        diagnose(args + ["--kind", absent])
    with pytest.raises(SystemExit):
        diagnose(args[:5] + ["--kind", "table -> air", "--task", "pusht"])
    assert "--kind reads where the cube is: it needs --task cube" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        diagnose(args[:5] + ["--bang-gripper", "--task", "pusht"])
    assert "--bang-gripper snaps the cube's gripper command: it needs --task cube" in capsys.readouterr().err


def test_compare_diagnoses_pairs_models_window_by_window(tmp_path, capsys):
    from scripts.diagnostics.compare_diagnoses import main as compare
    from scripts.diagnostics.diagnose_planning import write_diagnosis

    def row(episode, closest, success=False):
        return {"window": [episode, 2], "closest_m": closest, "success": success}

    write_diagnosis(tmp_path / "a.json.gz", {"pairs": [row(0, 0.05), row(1, 0.02, True)]})
    write_diagnosis(tmp_path / "a1.json", {"pairs": [row(1, 0.9), row(2, 0.01)]})  # window 1 again: the first file's counts
    write_diagnosis(tmp_path / "b.json", {"pairs": [row(0, 0.09), row(1, 0.04), row(2, 0.03), row(3, 0.2)]})
    out = compare([f"a={tmp_path / 'a.json.gz'},{tmp_path / 'a1.json'}", f"b={tmp_path / 'b.json'}"])
    r = out[("a", "b")]
    # a − b on windows 0, 1, 2: −40, −20, −20 mm
    assert r["windows"] == 3 and r["mean_mm"] == pytest.approx(-80 / 3) and (r["closer"], r["further"]) == (3, 0)
    assert r["success"] == (1, 0)
    printed = capsys.readouterr().out
    assert "a: 3 windows, CEM's plan succeeds in 1" in printed and "a − b: 3 windows, closest approach -26.7 ± 6.7 mm" in printed
    with pytest.raises(SystemExit):
        compare([f"a={tmp_path / 'b.json'}"])
    assert "name at least two models" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        compare(["a", f"b={tmp_path / 'b.json'}"])
    assert "give NAME=FILE" in capsys.readouterr().err
    write_diagnosis(tmp_path / "push.json", {"pairs": [{"cem": 1.0}]})
    with pytest.raises(SystemExit, match="without its window or closest approach"):
        compare([f"a={tmp_path / 'push.json'}", f"b={tmp_path / 'b.json'}"])
