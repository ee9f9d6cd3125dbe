import mujoco
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from envs.maze import (
    DIVERSE_TEST_LAYOUTS,
    DIVERSE_TRAIN_LAYOUTS,
    MEDIUM_LAYOUT,
    PointMazeEnv,
    _maze_xml,
    bfs_distances,
    free_cells,
    is_connected,
    random_exploration_actions,
)

SIZE = 32


@pytest.fixture(scope="module")
def env():
    return PointMazeEnv("medium", image_size=SIZE, seed=0)


def _cell(pos):
    return int(round(float(pos[0]))), int(round(float(pos[1])))


def test_keys_shapes_dtypes(env):
    check_env_specs(env)
    td = env.reset()
    expected = {
        "pixels": ((SIZE, SIZE, 3), torch.uint8),
        "goal_pixels": ((SIZE, SIZE, 3), torch.uint8),
        "proprio": ((4,), torch.float32),
        "goal_proprio": ((4,), torch.float32),
        "state": ((4,), torch.float32),
        "goal_state": ((4,), torch.float32),
        "success": ((1,), torch.bool),
        "distance": ((1,), torch.float32),
        "done": ((1,), torch.bool),
        "terminated": ((1,), torch.bool),
        "truncated": ((1,), torch.bool),
    }
    for key, (shape, dtype) in expected.items():
        assert td[key].shape == shape and td[key].dtype == dtype, key
    td["action"] = torch.zeros(5, 2)
    nxt = env.step(td)["next"]
    for key, (shape, dtype) in {**expected, "reward": ((1,), torch.float32)}.items():
        assert nxt[key].shape == shape and nxt[key].dtype == dtype, key
    assert env.action_spec.shape == (5, 2)
    assert not nxt["terminated"].item() and not nxt["done"].item()


def test_same_seed_same_episode(env):
    actions = torch.as_tensor(random_exploration_actions(np.random.default_rng(1), 3))

    def run():
        env.set_seed(7)
        td = env.reset()
        frames, states = [td["pixels"], td["goal_pixels"]], [td["state"]]
        for a in actions:
            td = env.step(td.set("action", a))["next"]
            frames.append(td["pixels"])
            states.append(td["state"])
        return torch.stack(frames), torch.stack(states)

    f1, s1 = run()
    f2, s2 = run()
    assert torch.equal(f1, f2) and torch.equal(s1, s2)
    # something actually moved and was drawn
    assert not torch.equal(f1[0], f1[-1])


def test_success_predicate(env):
    goal = np.array([3.0, 4.0, 0.0, 0.0])
    assert env.is_success(np.array([3.0, 4.49, 0.0, 0.0]), goal)
    assert not env.is_success(np.array([3.0, 4.51, 0.0, 0.0]), goal)
    for offset, success in ((0.49, True), (0.51, False)):
        start = torch.tensor([3.0 + offset * 0.6, 4.0 + offset * 0.8, 0.0, 0.0])
        td = env.reset(TensorDict({"start_state": start, "goal_state": torch.tensor(goal)}, []))
        assert td["success"].item() is success
        assert td["distance"].item() == pytest.approx(offset, abs=1e-6)
    strict = PointMazeEnv("medium", image_size=SIZE, terminate_on_success=True, seed=0)
    td = strict.reset(TensorDict({"start_state": torch.tensor([3.0, 4.2, 0, 0.0]),
                                  "goal_state": torch.tensor(goal)}, []))
    nxt = strict.step(td.set("action", torch.zeros(5, 2)))["next"]
    assert nxt["terminated"].item() and nxt["reward"].item() == 1.0


def test_dynamics_scaling_exact_and_not_compounding():
    env = PointMazeEnv("medium", image_size=SIZE, seed=0)
    model = env._maze.model
    body = env._maze.agent_body
    mass0, inertia0 = model.body_mass[body], model.body_inertia[body].copy()
    for _ in range(3):
        env.scale_dynamics("damping", 50.0)
        env.scale_dynamics("density", 0.2)
    np.testing.assert_array_equal(env.dynamics_value("damping"), [50.0, 50.0])
    assert env.dynamics_value("density") == pytest.approx(200.0, rel=1e-12)
    # identical to recompiling the MJCF with density x 0.2
    ref = mujoco.MjModel.from_xml_string(
        _maze_xml(MEDIUM_LAYOUT, SIZE, 0.2).replace('density="1000"', 'density="200"')
    )
    np.testing.assert_allclose(model.body_mass[body], ref.body_mass[body], rtol=1e-12)
    np.testing.assert_allclose(model.body_inertia[body], ref.body_inertia[body], rtol=1e-12)
    env.scale_dynamics("damping", 1.0)
    env.scale_dynamics("density", 1.0)
    np.testing.assert_array_equal(env.dynamics_value("damping"), [1.0, 1.0])
    assert model.body_mass[body] == mass0
    np.testing.assert_array_equal(model.body_inertia[body], inertia0)
    with pytest.raises(ValueError, match="unknown dynamics parameter"):
        env.scale_dynamics("friction", 2.0)


def test_damping_slows_the_agent():
    env = PointMazeEnv("medium", image_size=SIZE, seed=0)

    def displacement():
        # cell (2, 4) -> (2, 6) is an open corridor in the medium maze
        env.set_state([2.0, 4.0, 0.0, 0.0])
        for _ in range(10):
            env.step_low_level([0.0, 0.3])
        return env.get_state()[1] - 4.0

    nominal = displacement()
    env.scale_dynamics("damping", 50.0)
    damped = displacement()
    assert 0 < damped < 0.5 * nominal


def test_velocity_clipping(env):
    env.set_state([2.0, 4.0, 0.0, 0.0])
    speeds = []
    for _ in range(10):
        env.step_low_level([0.0, 1.0])
        speeds.append(env.get_state()[3])
    assert max(speeds) == pytest.approx(5.0) and all(s <= 5.0 for s in speeds)
    env.set_state([2.0, 4.0, 5.226, -5.226])
    env.step_low_level([0.0, 0.0])
    assert np.all(np.abs(env.get_state()[2:]) <= 5.0)


def test_medium_layout_and_starts(env):
    assert len(free_cells(MEDIUM_LAYOUT)) == 26
    rng = np.random.default_rng(0)
    for _ in range(50):
        start, goal = env.sample_start_goal(rng)
        (a, b), (c, d) = _cell(start), _cell(goal)
        assert MEDIUM_LAYOUT[a][b] == "O" and MEDIUM_LAYOUT[c][d] == "O"
        assert np.hypot(a - c, b - d) >= 3
        assert np.all(np.abs(start[:2] - (a, b)) <= 0.25) and np.all(np.abs(start[2:]) <= 5.226)
        assert np.all(goal[2:] == 0)


def test_diverse_splits_disjoint_and_connected():
    assert len(DIVERSE_TRAIN_LAYOUTS) == 20 and len(DIVERSE_TEST_LAYOUTS) == 5
    assert not set(DIVERSE_TRAIN_LAYOUTS) & set(DIVERSE_TEST_LAYOUTS)
    assert len(set(DIVERSE_TRAIN_LAYOUTS)) == 20
    for layout in DIVERSE_TRAIN_LAYOUTS + DIVERSE_TEST_LAYOUTS:
        assert is_connected(layout)
        assert set(layout[0] + layout[-1] + "".join(r[0] + r[-1] for r in layout)) == {"#"}


def test_diverse_goals_at_bfs_distance_3_to_5():
    env = PointMazeEnv("diverse_test", image_size=SIZE, seed=0)
    seen = set()
    for _ in range(30):
        td = env.reset()
        layout = env.layouts[env.layout_index]
        seen.add(env.layout_index)
        start, goal = _cell(td["state"]), _cell(td["goal_state"])
        assert 3 <= bfs_distances(layout, start)[goal] <= 5
        assert torch.all(td["state"][2:] == 0)
        assert torch.all((td["state"][:2] - torch.tensor(start)).abs() <= 0.1 + 1e-6)
    assert len(seen) > 1
    # a reset to given states on a given layout
    td = env.reset(TensorDict({"start_state": td["state"], "goal_state": td["goal_state"],
                               "layout_index": torch.tensor(2)}, []))
    assert env.layout_index == 2


def test_recolouring_agent_changes_only_agent_pixels(env):
    state = np.array([3.0, 4.0, 0.0, 0.0])
    env.set_state(state)
    before = env.render_frame().copy()
    original = env.render_colors["agent"]
    env.set_color("agent", (255, 0, 0))
    after = env.render_frame()
    env.set_color("agent", original)
    changed = np.argwhere(np.any(before != after, axis=-1))
    assert len(changed) > 0
    # pixel centre of the agent: cell (row, col) spans pixels [(row) * s, (row + 1) * s)
    scale = SIZE / len(MEDIUM_LAYOUT)
    centre = (state[:2] + 0.5) * scale
    radius_px = env.agent_render_radius * scale
    assert np.all(np.linalg.norm(changed + 0.5 - centre, axis=1) <= radius_px + 1.0)
    assert np.all(after[tuple(changed.T)][:, 0] > after[tuple(changed.T)][:, 2])
    np.testing.assert_array_equal(env.render_frame(), before)


def _agent_centroid(frame: np.ndarray, rgb) -> tuple[float, float]:
    """(column, row) of the agent's pixels' centres, the frame spanning [0, size]."""
    rows, cols = np.nonzero(np.abs(frame.astype(int) - np.array(rgb)).sum(-1) < 60)
    assert len(rows) > 0
    return cols.mean() + 0.5, rows.mean() + 0.5


@pytest.mark.parametrize("layout", ["medium", "diverse_test"])
def test_proprio_pixels_is_where_the_agent_is_drawn(layout):
    env = PointMazeEnv(layout, image_size=64, seed=0)
    rng = np.random.default_rng(1)
    for _ in range(6):
        env.set_state(env.sample_random_start(rng))
        centroid = _agent_centroid(env.render_frame(), env.render_colors["agent"])
        assert np.abs(env.proprio_pixels(env.proprio()) - centroid).max() < 0.75
    batch = np.stack([env.proprio(), env.proprio() + 1.0])
    assert env.proprio_pixels(batch).shape == (2, 2)
