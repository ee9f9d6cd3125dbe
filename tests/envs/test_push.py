import ast
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from envs.push import GOAL_OFFSET, SHAPES, PushEnv, block_and_agent_features, block_success, object_features, push_success
from envs.push_explorer import ExploratoryPusher

KEYS = {
    "pixels": ((64, 64, 3), torch.uint8),
    "goal_pixels": ((64, 64, 3), torch.uint8),
    "proprio": ((4,), torch.float32),
    "goal_proprio": ((4,), torch.float32),
    "state": ((7,), torch.float32),
    "goal_state": ((7,), torch.float32),
    "success": ((1,), torch.bool),
    "distance": ((1,), torch.float32),
    "done": ((1,), torch.bool),
    "terminated": ((1,), torch.bool),
    "truncated": ((1,), torch.bool),
}


def _state(agent=(100.0, 100.0), block=(300.0, 300.0, 0.5), vel=(0.0, 0.0)):
    return np.array([*agent, *block, *vel])


@pytest.fixture(scope="module")
def env():
    return PushEnv(shape="T", image_size=64, seed=0)


def test_keys_shapes_dtypes_after_reset_and_step(env):
    td = env.reset()
    for key, (shape, dtype) in KEYS.items():
        assert td[key].shape == shape and td[key].dtype == dtype, key
    td = env.rand_step(td)
    for key, (shape, dtype) in {**KEYS, "reward": ((1,), torch.float32)}.items():
        assert td["next", key].shape == shape and td["next", key].dtype == dtype, key
    assert env.action_spec.shape == (5, 2)
    assert not td["next", "terminated"].any()
    check_env_specs(env)


def test_step_runs_five_low_level_actions(env):
    env.reset()
    start = env.get_state()
    actions = torch.rand(5, 2) * 2 - 1
    td = env.step(TensorDict({"action": actions}, []))
    env.set_state(start)
    for a in actions.numpy():
        env.step_low_level(a)
    np.testing.assert_allclose(td["next", "state"].numpy(), env.get_state(), rtol=1e-5, atol=1e-3)
    np.testing.assert_array_equal(td["next", "pixels"].numpy(), env.render_frame())
    np.testing.assert_allclose(td["next", "proprio"].numpy(), env.proprio(), atol=1e-3)


def test_a_flattened_action_block_steps_like_the_block(env):
    env.reset()
    start = env.get_state()
    actions = torch.rand(5, 2) * 2 - 1
    block = env.step(TensorDict({"action": actions}, []))["next", "state"]
    env.set_state(start)
    flat = env.step(TensorDict({"action": actions.flatten()}, []))["next", "state"]
    torch.testing.assert_close(flat, block)


def test_same_seed_gives_identical_pixels():
    a, b = PushEnv(seed=0), PushEnv(seed=1)
    frames = []
    for env in (a, b, a):
        env.set_seed(7)
        td = env.reset()
        frames.append((td["pixels"].clone(), td["goal_pixels"].clone(), td["state"].clone()))
    for x, y in zip(frames[0], frames[1]):
        assert torch.equal(x, y)
    for x, y in zip(frames[0], frames[2]):
        assert torch.equal(x, y)
    a.set_seed(8)
    assert not torch.equal(a.reset()["state"], frames[0][2])


def test_success_predicate_on_hand_built_states(env):
    goal = _state(block=(300.0, 300.0, 1.0))
    assert env.is_success(_state(block=(319.0, 300.0, 1.0)), goal)
    assert not env.is_success(_state(block=(321.0, 300.0, 1.0)), goal)
    assert env.is_success(_state(block=(300.0, 300.0, 1.0 + math.pi / 9 - 0.01)), goal)
    assert not env.is_success(_state(block=(300.0, 300.0, 1.0 + math.pi / 9 + 0.01)), goal)
    assert not env.is_success(_state(block=(300.0, 300.0, 1.0 - math.pi / 9 - 0.01)), goal)
    # Angles wrap around the circle.
    near_zero = _state(block=(300.0, 300.0, 0.05))
    assert env.is_success(near_zero, _state(block=(300.0, 300.0, 2 * math.pi - 0.05)))
    assert env.is_success(_state(block=(300.0, 300.0, 3.1)), _state(block=(300.0, 300.0, -3.1)))
    assert not env.is_success(near_zero, _state(block=(300.0, 300.0, math.pi)))
    batch = push_success(np.stack([near_zero, goal]), np.stack([goal, goal]))
    assert batch.tolist() == [False, True]


def test_success_is_adajepas_joint_agent_and_block_test():
    goal = _state(agent=(100.0, 100.0), block=(300.0, 300.0, 1.0))
    # the four positions jointly: agent and block 15 px off each is 21.2 px off together
    both_off = _state(agent=(115.0, 100.0), block=(315.0, 300.0, 1.0))
    assert not push_success(both_off, goal) and block_success(both_off, goal)
    assert push_success(_state(agent=(110.0, 100.0), block=(310.0, 300.0, 1.0)), goal)  # 14.1 px
    far_agent = _state(agent=(400.0, 100.0), block=(300.0, 300.0, 1.0))
    assert not push_success(far_agent, goal) and block_success(far_agent, goal)
    assert bool(PushEnv(seed=0).is_success(far_agent, goal)) is False  # the env reports the benchmark's test
    turned = _state(block=(300.0, 300.0, 1.0 + math.pi / 9 + 0.01))
    assert not push_success(turned, goal) and not block_success(turned, goal)
    # velocities do not count (DINO-WM's eval_state compares the first four numbers)
    assert push_success(_state(block=(300.0, 300.0, 1.0), vel=(50.0, -50.0)), goal)


def test_object_features_are_the_block_pose_about_the_centre():
    feats = object_features(torch.from_numpy(_state(block=(456.0, 156.0, math.pi / 2))[None]))
    assert torch.allclose(feats, torch.tensor([[2.0, -1.0, 0.0, 1.0]], dtype=feats.dtype), atol=1e-6)


def test_block_and_agent_features_append_the_agent_at_the_blocks_scale():
    state = torch.from_numpy(_state(agent=(156.0, 406.0), block=(456.0, 156.0, math.pi / 2))[None])
    feats = block_and_agent_features(state)
    assert torch.equal(feats[..., :4], object_features(state))
    assert torch.allclose(feats[..., 4:], torch.tensor([[-1.0, 1.5]], dtype=feats.dtype), atol=1e-6)


def test_success_and_termination_in_the_tensordict():
    env = PushEnv(seed=0, terminate_on_success=True)
    start = _state(block=(300.0, 300.0, 0.5))
    goal = _state(block=(310.0, 300.0, 0.6))
    td = env.reset(TensorDict({"start_state": start, "goal_state": goal}, []))
    assert td["success"].item() and td["distance"].item() == pytest.approx(10.0, abs=1e-3)
    td = env.step(td.set("action", torch.zeros(5, 2)))
    assert td["next", "terminated"].item() and td["next", "done"].item()
    assert td["next", "reward"].item() == 1.0
    far = env.reset(TensorDict({"start_state": start, "goal_state": _state(agent=(400.0, 100.0), block=(310.0, 300.0, 0.6))}, []))
    assert not far["success"].item()  # the block is there, the agent 300 px off


def test_k_v_scaling_is_exact_and_never_compounds(env):
    assert env.dynamics_params == ("k_p", "k_v")
    for _ in range(3):
        env.scale_dynamics("k_v", 2.0)
    assert env.dynamics_value("k_v") == 40.0
    assert env.dynamics_value("k_p") == 100.0
    env.scale_dynamics("k_v", 1.0)
    assert env.dynamics_value("k_v") == 20.0
    with pytest.raises(ValueError, match="Unknown dynamics parameter"):
        env.scale_dynamics("damping", 2.0)


def test_k_v_scaling_changes_the_agent_motion():
    env = PushEnv(seed=0)
    start = _state(agent=(100.0, 100.0), block=(400.0, 400.0, 0.0))
    moved = []
    for factor in (1.0, 2.0):
        env.scale_dynamics("k_v", factor)
        env.set_state(start)
        env.step_low_level([1.0, 0.0])
        moved.append(env.get_state()[0] - 100.0)
    assert moved[1] < moved[0]


def test_recolouring_the_block_changes_only_block_pixels():
    env = PushEnv(seed=0)
    state = _state(agent=(100.0, 400.0), block=(300.0, 250.0, 0.3))
    env.set_state(state)
    before = env.render_frame().astype(int)
    env.set_color("block", (255, 0, 0))
    after = env.render_frame().astype(int)
    env.set_color("block", (119, 136, 153))
    changed = (before != after).any(-1)
    colors = env.render_colors
    pure = {name: (before == np.array(colors[name])).all(-1) for name in colors}
    assert pure["agent"].any() and pure["anchor"].any() and pure["block"].any()
    assert not changed[pure["agent"]].any()
    assert not changed[pure["anchor"]].any()
    assert not changed[(before == 255).all(-1)].any()
    assert (after[pure["block"]] == (255, 0, 0)).all()
    with pytest.raises(ValueError, match="Unknown colour"):
        env.set_color("floor", (0, 0, 0))


def test_recolouring_reaches_the_goal_frame():
    env = PushEnv(seed=0)
    env.set_seed(3)
    goal_before = env.reset()["goal_pixels"]
    env.set_color("anchor", (255, 0, 0))
    env.set_seed(3)
    goal_after = env.reset()["goal_pixels"]
    assert not torch.equal(goal_before, goal_after)


@pytest.mark.parametrize("shape", SHAPES)
def test_each_shape_builds_and_renders(shape):
    env = PushEnv(shape=shape, image_size=48, seed=0)
    env.set_state(_state(agent=(60.0, 60.0), block=(300.0, 300.0, 1.0)))
    frame = env.render_frame()
    assert frame.shape == (48, 48, 3) and frame.dtype == np.uint8
    block = np.array(env.render_colors["block"])
    assert (frame == block).all(-1).sum() > 10
    assert env._block.mass == pytest.approx(1.0)
    # The body origin is the state's reference point; pymunk's centre of gravity is the centroid.
    np.testing.assert_allclose(env._block.center_of_gravity, env.geometry.centroid, atol=1e-9)


def test_start_and_goal_are_25_low_level_steps_apart():
    rng = np.random.default_rng(0)
    trajs = np.zeros((3, 40, 7))
    trajs[..., 0] = np.arange(40)  # agent x tags the low-level step index
    trajs[..., 1] = np.arange(3)[:, None]  # agent y tags the trajectory
    trajs[..., 2:4] = rng.uniform(100, 400, (3, 40, 2))
    trajs[..., 4] = rng.uniform(0, 2 * np.pi, (3, 40))
    env = PushEnv(goal_source=trajs, seed=0)
    for _ in range(5):
        td = env.reset()
        start, goal = td["state"].numpy(), td["goal_state"].numpy()
        assert goal[0] - start[0] == GOAL_OFFSET and goal[1] == start[1]
        n, t = int(start[1]), int(start[0])
        np.testing.assert_allclose(start, trajs[n, t], rtol=1e-6)
        np.testing.assert_allclose(goal, trajs[n, t + GOAL_OFFSET], rtol=1e-6)
    with pytest.raises(ValueError, match="goal_source"):
        PushEnv(goal_source=np.zeros((2, 20, 7)))


def test_default_goal_source_gives_unsolved_pairs_25_steps_apart():
    env = PushEnv(seed=0)
    trajs = env.goal_source(env, np.random.default_rng(0))
    assert trajs.shape[0] == 1 and trajs.shape[1] > GOAL_OFFSET and trajs.shape[2] == 7
    for _ in range(3):
        td = env.reset()
        assert not td["success"].item()


def test_set_state_get_state_round_trip():
    for shape in ("T", "L"):
        env = PushEnv(shape=shape, seed=0)
        state = _state(agent=(120.0, 80.0), block=(250.0, 310.0, 2.0), vel=(30.0, -40.0))
        env.set_state(state)
        np.testing.assert_allclose(env.get_state(), state, atol=1e-9)
        np.testing.assert_allclose(env.proprio(), state[[0, 1, 5, 6]], atol=1e-9)
        frame = env.render_frame()
        np.testing.assert_array_equal(env.render_frame(state), frame)


def test_exploratory_pusher_moves_the_block():
    env = PushEnv(seed=0)
    rng = np.random.default_rng(0)
    pusher = ExploratoryPusher(seed=0)
    moved = 0
    for _ in range(3):
        env.set_state(env.random_state(rng))
        pusher.reset()
        for _ in range(10):
            before = env.get_state()
            block = pusher.actions(env, rng)
            assert block.shape == (5, 2) and np.abs(block).max() <= 1.0
            for a in block:
                env.step_low_level(a)
            moved += np.linalg.norm(env.get_state()[2:4] - before[2:4]) > 1.0
    assert moved >= 12


def _block_travel(push_speed, starts=6, blocks=10):
    env = PushEnv(seed=0)
    rng = np.random.default_rng(0)
    pusher = ExploratoryPusher(seed=0, push_speed=push_speed)
    travel = 0.0
    for _ in range(starts):
        env.set_state(env.random_state(rng))
        pusher.reset()
        start = env.get_state()[2:4]
        for _ in range(blocks):
            for a in pusher.actions(env, rng):
                env.step_low_level(a)
        travel += np.linalg.norm(env.get_state()[2:4] - start)
    return travel / starts


def test_slower_pushes_move_the_block_less():
    assert _block_travel((3.0, 8.0)) < 0.7 * _block_travel((15.0, 40.0))


def test_push_speed_must_be_a_positive_range():
    with pytest.raises(ValueError, match="push_speed"):
        ExploratoryPusher(push_speed=(10.0, 5.0))


def test_action_noise_jitters_the_blocks_and_the_pusher_still_pushes():
    def run(noise):
        env, rng = PushEnv(seed=0), np.random.default_rng(0)
        pusher = ExploratoryPusher(seed=0, action_noise=noise)
        moved, jerk = 0, []
        for _ in range(6):
            env.set_state(env.random_state(rng))
            pusher.reset()
            for _ in range(10):
                before, block = env.get_state(), pusher.actions(env, rng)
                assert np.abs(block).max() <= 1.0
                for a in block:
                    env.step_low_level(a)
                jerk.append(np.abs(np.diff(block, axis=0)).mean())
                moved += np.linalg.norm(env.get_state()[2:4] - before[2:4]) > 1.0
        return moved / 60, float(np.mean(jerk))

    (moved0, jerk0), (moved1, jerk1) = run(0.0), run(1.0)
    assert jerk1 > 1.5 * jerk0
    # the plan follows the agent: noisy pushes are corrected, not abandoned
    assert moved1 > 0.6 * moved0
    with pytest.raises(ValueError, match="action_noise"):
        ExploratoryPusher(action_noise=-0.1)


def test_proprio_pixels_is_where_the_agent_is_drawn(env):
    rng = np.random.default_rng(1)
    for _ in range(6):
        state = env.random_state(rng)
        env.set_state(state)
        frame = env.render_frame().astype(int)
        rows, cols = np.nonzero(np.abs(frame - np.array(env.render_colors["agent"])).sum(-1) < 60)
        centroid = (cols.mean() + 0.5, rows.mean() + 0.5)
        assert np.abs(env.proprio_pixels(env.proprio()) - centroid).max() < 0.75


def test_the_push_modules_import_one_way():
    """``envs.push`` -> ``envs.push_explorer`` -> ``envs.push_physics``, never back: the explorer and
    the physics import no module above them, at any depth (function-level imports too)."""
    code = (
        "import sys, envs.push_physics\n"
        "print(sorted(m for m in ('envs.push', 'envs.push_explorer') if m in sys.modules))\n"
        "import envs.push_explorer\n"
        "print('envs.push' in sys.modules)\n"
    )
    root = Path(__file__).resolve().parents[2]
    out = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True, check=True)
    assert out.stdout.split("\n")[:2] == ["[]", "False"], out.stdout
    above = {"push_explorer": {"envs.push"}, "push_physics": {"envs.push", "envs.push_explorer"}}
    for module, forbidden in above.items():
        for node in ast.walk(ast.parse((root / "envs" / f"{module}.py").read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
            if isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module]
            assert not forbidden & set(names), f"envs/{module}.py imports {forbidden & set(names)}"


def test_the_shared_physics_is_defined_once():
    import envs.push
    import envs.push_explorer
    import envs.push_physics

    assert envs.push.BlockGeometry is envs.push_physics.BlockGeometry
    assert envs.push.SHAPES is envs.push_physics.SHAPES
    assert envs.push.PushEnv(seed=0).goal_source.__class__ is envs.push_explorer.ExploratoryGoalSource
