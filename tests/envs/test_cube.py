import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

pytest.importorskip("ogbench")

from envs import registry  # noqa: E402
from envs.cube import CubeEnv, NoisyCubeExpert, cube_explorer, register_cube  # noqa: E402
from envs.shifts import CameraShift, DynamicsShift, LightShift, ShiftedEnv  # noqa: E402

SIZE = 32
FIELDS = ("actuator_gainprm", "actuator_biasprm", "light_diffuse", "cam_quat")


@pytest.fixture(scope="module")
def env():
    return CubeEnv(image_size=SIZE, seed=0)


@pytest.fixture(scope="module")
def pair(env):
    return env.sample_start_goal(np.random.default_rng(0))


@pytest.fixture
def nominal(env):
    yield {f: getattr(env.model, f).copy() for f in FIELDS}
    env.scale_dynamics("arm_gain", 1.0)
    env.set_light(0.7)
    env.rotate_camera(0.0, 0.0)


def test_keys_shapes_after_reset_and_step(env):
    check_env_specs(env)
    td = env.reset()
    expected = {
        "pixels": ((SIZE, SIZE, 3), torch.uint8),
        "goal_pixels": ((SIZE, SIZE, 3), torch.uint8),
        "state": ((48,), torch.float32),
        "goal_state": ((48,), torch.float32),
        "success": ((1,), torch.bool),
        "distance": ((1,), torch.float32),
        "done": ((1,), torch.bool),
    }
    for key, (shape, dtype) in expected.items():
        assert td[key].shape == shape and td[key].dtype == dtype, key
    assert "proprio" not in td.keys() and env.action_spec.shape == (5, 5)
    # the drawn pair is not won at step 0 (the LeWorldModel-protocol pitfall)
    assert not td["success"] and td["distance"] > env.success_radius
    td["action"] = torch.zeros(5, 5)
    out = env.step(td)["next"]
    for key, (shape, dtype) in expected.items():
        assert out[key].shape == shape and out[key].dtype == dtype, key
    assert out["reward"].shape == (1,)


def test_same_seed_same_pixels_and_given_states_are_used(env, pair):
    frames = []
    for _ in range(2):
        env.set_seed(5)
        td = env.reset()
        frames.append((td["pixels"], td["goal_pixels"], td["state"]))
    assert all(torch.equal(a, b) for a, b in zip(*frames))
    start, goal, *_ = pair
    td = env.reset(TensorDict(start_state=torch.as_tensor(start), goal_state=torch.as_tensor(goal)))
    np.testing.assert_allclose(td["state"].numpy(), start, atol=1e-6)
    assert torch.isclose(td["distance"], torch.tensor([np.linalg.norm(start[env.cube_pos] - goal[env.cube_pos])],
                                                       dtype=torch.float32)).all()
    assert env.is_success(goal, goal) and not env.is_success(start, goal)


@pytest.mark.parametrize("shift, changed", [
    (DynamicsShift("arm_gain", 0.5), ("actuator_gainprm", "actuator_biasprm")),
    (LightShift(0.3), ("light_diffuse",)),
    (CameraShift(10.0, 10.0), ("cam_quat",)),
])
def test_each_shift_changes_exactly_its_field_and_never_compounds(env, pair, nominal, shift, changed):
    shifted = ShiftedEnv(env, shift)
    start, goal = (torch.as_tensor(s) for s in pair[:2])
    plain = env.reset(TensorDict(start_state=start, goal_state=goal))["pixels"]
    values = []
    for _ in range(3):
        td = shifted.reset(TensorDict(start_state=start, goal_state=goal))
        values.append({f: getattr(env.model, f).copy() for f in FIELDS})
    for f in FIELDS:
        for v in values:
            np.testing.assert_array_equal(v[f], values[0][f])  # the same after every reset
        if f not in changed:
            np.testing.assert_array_equal(values[0][f], nominal[f])
    arm, light, cam = env._arm, env._light, env._cam
    after = values[0]
    if "actuator_gainprm" in changed:
        np.testing.assert_allclose(after["actuator_gainprm"][arm, 0], 0.5 * nominal["actuator_gainprm"][arm, 0])
        np.testing.assert_allclose(after["actuator_biasprm"][arm, 1], 0.5 * nominal["actuator_biasprm"][arm, 1])
        other = np.ones_like(after["actuator_gainprm"], dtype=bool)
        other[arm, 0] = False
        np.testing.assert_array_equal(after["actuator_gainprm"][other], nominal["actuator_gainprm"][other])
        np.testing.assert_array_equal(env.dynamics_value("arm_gain"), [2250, 2250, 2250, 1000, 1000, 250])
    if "light_diffuse" in changed:
        np.testing.assert_allclose(after["light_diffuse"][light], 0.3)
        np.testing.assert_array_equal(np.delete(after["light_diffuse"], light, 0), np.delete(nominal["light_diffuse"], light, 0))
        assert td["pixels"].float().mean() < plain.float().mean()  # darker frames
    if "cam_quat" in changed:
        q0, q1 = nominal["cam_quat"][cam], after["cam_quat"][cam]
        angle = np.degrees(2 * np.arccos(min(1.0, abs(float(np.dot(q0, q1))))))
        assert 10.0 < angle < 20.0  # 10 deg yaw then 10 deg pitch: ~14.1 deg in all
        np.testing.assert_array_equal(np.delete(after["cam_quat"], cam, 0), np.delete(nominal["cam_quat"], cam, 0))
        assert not torch.equal(td["pixels"], plain) and not torch.equal(td["goal_pixels"], plain)


def test_expert_blocks_replay_exactly_and_feed_the_collector(env):
    rng = np.random.default_rng(1)
    _, start, next_block = cube_explorer([env], rng, 3)
    env.set_state(start)
    saved = env.save_sim()
    block = next_block(env)
    assert block.shape == (5, 5) and np.abs(block).max() <= 1
    np.testing.assert_array_equal(env.save_sim(), saved)  # planning the block left no trace
    expert = NoisyCubeExpert(env, np.random.default_rng(2))
    env.set_state(start)
    planned = expert.actions(env)
    for action in planned:
        env.step_low_level(action)
    assert env.get_state().shape == (48,) and env.proprio().shape == (5,)


def test_a_feint_closes_and_lifts_beside_the_cube_without_raising_it_then_the_oracle_picks_it(env):
    from envs.cube import CUBE_QPOS, effector_positions

    rng = np.random.default_rng(0)
    env.set_state(env.sample_random_start(rng))
    expert = NoisyCubeExpert(env, rng, feint=1.0)
    table = env.get_state()[CUBE_QPOS][2]
    closed_away, phases = 0, []
    while expert.feinting:
        phases.append(expert._feint["phase"])
        action = expert.act()
        env.step_low_level(action)
        state = env.get_state()
        effector, cube = effector_positions(state[None])[0], state[CUBE_QPOS]
        assert cube[2] < table + 0.005  # the cube never leaves the table during the feint
        closed_away += action[4] > 0.5 and np.linalg.norm(effector[:2] - cube[:2]) >= 0.03
    assert sorted(set(phases), key=phases.index) == ["above", "down", "close", "lift"]
    assert closed_away >= NoisyCubeExpert.FEINT_STEPS["close"]  # it closed beside the cube, on nothing
    assert len(phases) <= sum(NoisyCubeExpert.FEINT_STEPS.values())
    highest = table
    for _ in range(120):  # then the oracle picks the cube up as it would have
        env.step_low_level(expert.act())
        highest = max(highest, env.get_state()[CUBE_QPOS][2])
    assert highest > table + 0.05


def test_no_feint_and_no_wander_leave_the_oracles_draws_as_they_were_and_a_bad_probability_is_refused(env):
    start = env.sample_random_start(np.random.default_rng(3))
    blocks = []
    for kwargs in ({}, {"feint": 0.0, "wander": 0.0}):
        env.set_state(start)
        expert = NoisyCubeExpert(env, np.random.default_rng(4), **kwargs)
        blocks.append(np.stack([expert.actions() for _ in range(3)]))
    np.testing.assert_array_equal(*blocks)
    for name in ("feint", "wander"):
        with pytest.raises(ValueError, match=rf"{name} is a probability in \[0, 1\], got 1.5"):
            NoisyCubeExpert(env, np.random.default_rng(0), **{name: 1.5})


def test_wandering_plays_a_plans_length_of_cems_colored_noise_then_the_oracle_again(env):
    from sandwich_rl.planner import plan_noise

    env.set_state(env.sample_random_start(np.random.default_rng(5)))
    expert = NoisyCubeExpert(env, np.random.default_rng(6), wander=1.0)
    probe = np.random.default_rng(6)  # the same draws: the oracle's construction, the coin, the noise
    probe.uniform(size=3), probe.uniform(-np.pi, np.pi), probe.random()
    randn = lambda *size: torch.from_numpy(probe.standard_normal(size))  # noqa: E731
    expected = np.clip(plan_noise(2.0, 1, 5, (5, 5), randn)[0].numpy(), -1, 1)
    played = np.stack([expert.actions() for _ in range(NoisyCubeExpert.WANDER_BLOCKS)])
    np.testing.assert_allclose(played, expected, atol=1e-6)
    assert (np.abs(played) == 1).mean() > 0.1  # unit-variance noise, clipped: CEM's first samples
    # low-level steps are correlated across blocks (colored, not white)
    steps = played.reshape(-1, 5)
    assert np.mean([np.corrcoef(steps[:-1, d], steps[1:, d])[0, 1] for d in range(5)]) > 0.5
    expert.wander = 0.0
    saved = env.save_sim()
    expert.actions()
    np.testing.assert_array_equal(env.save_sim(), saved)  # the oracle's block again: planned and undone


def test_register_cube_adds_the_four_table_iv_conditions(monkeypatch):
    monkeypatch.setattr(registry, "_CONDITIONS", dict(registry._CONDITIONS))
    monkeypatch.setattr(registry, "_ON_DEMAND", dict(registry._ON_DEMAND))  # the real registry stays on demand
    monkeypatch.setattr(registry, "_TASKS", dict(registry._TASKS))
    names = register_cube()
    assert register_cube() == names  # idempotent
    assert registry.list_conditions("cube/*") == ["cube/none", "cube/light0.3", "cube/camera10", "cube/armgain0.5"]
    kinds = {n: registry.get_condition(n).kind for n in names}
    assert kinds == {"cube/none": "none", "cube/light0.3": "appearance", "cube/camera10": "appearance",
                     "cube/armgain0.5": "dynamics"}
    assert {registry.get_condition(n).table for n in names} == {"IV"}
    assert registry.get_condition("cube/armgain0.5").shifts[0].build().factor == 0.5
    assert "cube/none" not in registry.list_conditions("primary")


def test_context_is_the_two_expert_blocks_before_the_start(env, pair):
    start, goal, ctx_states, ctx_actions = pair
    assert ctx_states.shape == (2, 48) and ctx_actions.shape == (2, 5, 5)
    # replaying the context blocks from the first context state leads to the start (to ~1e-3:
    # a state restores qpos, qvel and ctrl but not the contact solver's warm start)
    env.set_state(ctx_states[0])
    for block in ctx_actions:
        for action in block:
            env.step_low_level(action)
    np.testing.assert_allclose(env.get_state(), start, atol=5e-3)
    td = env.reset(TensorDict(start_state=torch.as_tensor(start), goal_state=torch.as_tensor(goal),
                              context_state=torch.as_tensor(ctx_states), context_action=torch.as_tensor(ctx_actions)))
    assert td["context_pixels"].shape == (2, SIZE, SIZE, 3) and td["context_action"].shape == (2, 5, 5)
    env.set_state(ctx_states[1])
    assert torch.equal(td["context_pixels"][1], torch.from_numpy(env.render_frame()))
    td["action"] = torch.zeros(5, 5)
    assert torch.equal(env.step(td)["next", "context_pixels"], td["context_pixels"])  # fixed for the episode


def test_policy_plans_its_first_cycle_from_the_context():
    from torchrl.envs import InitTracker, TransformedEnv

    from sandwich_rl import AdaptivePlanningPolicy, LatentCEMPlanner, PatchWorldModel, TestTimeAdapter, make_arm

    wm = PatchWorldModel("tiny-cube").eval()
    arm = make_arm("sandwich", wm)
    policy = AdaptivePlanningPolicy(LatentCEMPlanner(arm.model, num_candidates=8, top_k=2, optim_steps=1),
                                    TestTimeAdapter(arm))
    env = TransformedEnv(CubeEnv(image_size=16, seed=1), InitTracker())
    seen = []
    real = policy.planner.optimize_episodes  # every plan goes through it
    policy.planner.optimize_episodes = lambda z_v, *a: seen.append(z_v.shape[1]) or real(z_v, *a)
    env.rollout(2, policy)
    assert seen == [3, 3]  # a full K = 3 window from the first cycle


def test_held_out_trajectories_give_starts_goals_and_context(env):
    rng = np.random.default_rng(0)
    states, actions = [], []
    for _ in range(2):  # two short expert trajectories, as recipes/collect.py records them
        env.set_state(env.sample_random_start(rng))
        expert = NoisyCubeExpert(env, rng)
        traj, acts = [env.get_state()], []
        for _ in range(9):
            block = expert.actions()
            for a in block:
                env.step_low_level(a)
            traj.append(env.get_state())
            acts.append(block)
        states.append(traj)
        acts.append(np.zeros((5, 5)))
        actions.append(acts)
    states, actions = np.asarray(states), np.asarray(actions)
    held = CubeEnv(image_size=16, seed=3, goal_source=(states, actions))
    start, goal, ctx_states, ctx_actions = held.sample_start_goal(np.random.default_rng(1))
    n, t = next((n, t) for n in range(2) for t in range(2, 5) if np.array_equal(states[n, t], start))
    np.testing.assert_array_equal(goal, states[n, t + 5])
    np.testing.assert_array_equal(ctx_states, states[n, t - 2 : t])
    np.testing.assert_array_equal(ctx_actions, actions[n, t - 2 : t])
    assert held.reset()["excluded_starts"].item() == held.excluded_starts >= 0
    with pytest.raises(ValueError, match="goal_source"):
        CubeEnv(image_size=16, goal_source=(states[:, :6], actions[:, :6]))


def test_render_quality_sets_the_scene_fields_and_is_checked(env):
    assert (env.model.vis.quality.shadowsize, env.model.vis.quality.offsamples) == (0, 0)  # "fast"
    full = CubeEnv(image_size=SIZE, seed=0, render_quality="full")
    assert full.model.vis.quality.shadowsize > 0 and full.model.vis.quality.offsamples > 0
    state = env.get_state()
    full.set_state(state)
    frames = env.render_frame(), full.render_frame()
    assert frames[0].shape == frames[1].shape == (SIZE, SIZE, 3)
    assert not np.array_equal(*frames)  # shadows and antialiasing change the picture
    with pytest.raises(ValueError, match="render_quality"):
        CubeEnv(image_size=SIZE, render_quality="ultra")
