import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from torchrl.modules.planners import MPCPlannerBase

from sandwich_rl import JEPAWorldModel, LatentCEMPlanner, WorldModelConfig

GOAL = torch.tensor([0.5, -0.3])


class ToyLatentModel:
    """A latent model whose optimum is known: predicted frame t = mean low-level action of block t.

    The goal latent is GOAL, so the best plan repeats GOAL in every low-level action.
    """

    config = WorldModelConfig.preset("tiny", proprio_in=0)

    def __init__(self):
        self.seen = []

    def encode_obs(self, pixels, proprio=None):
        return GOAL.expand(*pixels.shape[:-3], 2).clone(), None

    def encode_action_raw(self, action):
        return action.flatten(-2)

    def rollout(self, z_v, z_p, z_a_raw, horizon):
        self.seen.append(z_a_raw)
        blocks = z_a_raw[:, -horizon:].unflatten(-1, (5, 2))
        return blocks.mean(-2), None


def task(k=1, size=16):
    frame = torch.zeros(size, size, 3, dtype=torch.uint8)
    return TensorDict({"pixels": frame, "goal_pixels": frame}, [])


def test_cem_finds_the_known_optimum():
    planner = LatentCEMPlanner(ToyLatentModel(), num_candidates=200, top_k=30, optim_steps=10, horizon=3)
    action = planner(task())["action"]
    assert action.shape == (5, 2)
    torch.testing.assert_close(action.mean(0), GOAL, atol=0.05, rtol=0)
    torch.testing.assert_close(planner.plan.mean(1), GOAL.expand(3, 2), atol=0.08, rtol=0)


def test_sequence_cost_scores_given_plans_with_the_planners_cost():
    planner = LatentCEMPlanner(ToyLatentModel(), num_candidates=200, top_k=30, optim_steps=10, horizon=3)
    best = GOAL.expand(1, 3, 5, 2)
    zero = torch.zeros(1, 3, 5, 2)
    costs = planner.sequence_cost(task(), torch.cat([best, zero]))
    torch.testing.assert_close(costs, torch.tensor([0.0, GOAL.pow(2).mean().item()]))  # weights sum to 1
    planner(task())
    random = torch.rand(64, 3, 5, 2) * 2 - 1
    assert planner.sequence_cost(task(), planner.plan[None]) < planner.sequence_cost(task(), random).min()


def test_warm_start_shifts_the_plan_and_reset_clears_it():
    model = ToyLatentModel()
    planner = LatentCEMPlanner(model, num_candidates=16, top_k=4, optim_steps=2, horizon=3)
    planner(task())
    plan = planner.plan.clone()
    planner(task())
    first_candidate = model.seen[2][0].unflatten(-1, (5, 2))  # sample 0 of the next call = mean
    expected = torch.cat([plan[1:], torch.zeros(1, 5, 2)])
    torch.testing.assert_close(first_candidate, expected.clamp(-1, 1))
    planner.reset()
    planner(task())
    torch.testing.assert_close(model.seen[4][0], torch.zeros(3, 10))


def test_episodes_planned_together_plan_as_each_alone_and_keep_their_own_warm_starts():
    torch.manual_seed(0)
    wm = JEPAWorldModel(WorldModelConfig.preset("tiny")).eval()
    cfg, kw = wm.config, dict(num_candidates=16, top_k=4, optim_steps=2, horizon=3)
    z_v, z_p = torch.randn(3, 2, cfg.visual_dim), torch.randn(3, 2, cfg.proprio_dim)
    past, goal_v, goal_p = torch.rand(3, 1, 5, 2) * 2 - 1, torch.randn(3, cfg.visual_dim), torch.randn(3, cfg.proprio_dim)
    seeds = [11, 12, 13]
    together = LatentCEMPlanner(wm, **kw)
    together.reset(seeds=seeds)
    first = together.optimize_episodes(z_v, z_p, past, goal_v, goal_p, torch.arange(3))
    second = together.optimize_episodes(z_v[[0, 2]], z_p[[0, 2]], past[[0, 2]], goal_v[[0, 2]], goal_p[[0, 2]],
                                        torch.tensor([0, 2]))  # episode 1 ended
    alone = []
    for i, seed in enumerate(seeds):
        planner = LatentCEMPlanner(wm, **kw)
        planner.reset(seed=seed)
        plans = [planner.optimize(z_v[i : i + 1], z_p[i : i + 1], past[i], goal_v[i : i + 1], goal_p[i : i + 1])]
        if i != 1:
            plans.append(planner.optimize(z_v[i : i + 1], z_p[i : i + 1], past[i], goal_v[i : i + 1], goal_p[i : i + 1]))
        alone.append(plans)
    for i in range(3):
        torch.testing.assert_close(first[i], alone[i][0], atol=1e-5, rtol=0)
    torch.testing.assert_close(second, torch.stack([alone[0][1], alone[2][1]]), atol=1e-5, rtol=0)
    assert together.plan is not None and torch.equal(together.plan, second[0])
    together.reset(seed=11)  # back to one episode
    assert len(together.generators) == 1 and together.plan is None


def test_cost_weights():
    planner = LatentCEMPlanner(ToyLatentModel(), horizon=5, cost="all")
    torch.testing.assert_close(planner.step_weights(), torch.tensor([1, 2, 4, 8, 16.0]) / 31)
    staged = LatentCEMPlanner(ToyLatentModel(), horizon=5, cost="staged", terminal_cycles=2)
    assert staged.step_weights().tolist() == [0, 0, 0, 0, 1]
    staged.cycle = 2
    torch.testing.assert_close(staged.step_weights(), planner.step_weights())
    with pytest.raises(ValueError, match="cost"):
        LatentCEMPlanner(ToyLatentModel(), cost="median")


def test_is_an_mpc_planner_and_plans_with_a_world_model_and_context():
    wm = JEPAWorldModel("tiny").eval()
    planner = LatentCEMPlanner(wm, num_candidates=8, top_k=2, optim_steps=2, proprio_weight=1.0)
    assert isinstance(planner, MPCPlannerBase) and isinstance(planner, TensorDictModuleBase)
    td = task()
    td["proprio"] = torch.zeros(4)
    td["goal_proprio"] = torch.ones(4)
    td["context"] = TensorDict(
        {"pixels": torch.zeros(2, 16, 16, 3, dtype=torch.uint8), "proprio": torch.zeros(2, 4),
         "action": torch.zeros(2, 5, 2)}, [2])
    action = planner(td)["action"]
    assert action.shape == (5, 2) and action.abs().max() <= 1
    with pytest.raises(ValueError, match="one episode at a time"):
        planner.planning(td.expand(2))


@pytest.mark.parametrize("history", [1, 2, 3])
@pytest.mark.parametrize("context_len", [1, 3])
@pytest.mark.parametrize("proprio", [True, False])
def test_the_context_frames_and_executed_blocks_reach_the_model(history, context_len, proprio):
    """The last ``history`` frames (context, then the current one) are encoded and the executed
    blocks between them condition the rollout; a longer context is cut to the model's window, and
    a one-frame model plans from the current frame alone."""
    torch.manual_seed(0)
    wm = JEPAWorldModel(WorldModelConfig.preset("tiny", history=history, proprio_in=4 if proprio else 0)).eval()
    planner = LatentCEMPlanner(wm, num_candidates=8, top_k=2, optim_steps=2, proprio_weight=1.0)
    frames = torch.randint(0, 256, (context_len + 1, 16, 16, 3), dtype=torch.uint8)  # the context, then the current frame
    states, blocks = torch.randn(context_len + 1, 4), torch.rand(context_len, 5, 2) * 2 - 1
    td = task()
    td["pixels"] = frames[-1]
    context = {"pixels": frames[:-1], "action": blocks}
    if proprio:
        td["proprio"], td["goal_proprio"], context["proprio"] = states[-1], torch.ones(4), states[:-1]
    td["context"] = TensorDict(context, [context_len])
    z_v, z_p, past, _, _ = planner._encode(td)
    n = min(history, context_len + 1)  # frames in the window
    with torch.inference_mode():
        want_v, want_p = wm.encode_obs(frames[-n:], states[-n:] if proprio else None)
    torch.testing.assert_close(z_v, want_v)
    if proprio:
        torch.testing.assert_close(z_p, want_p)
    else:
        assert z_p is None
    torch.testing.assert_close(past, blocks[context_len - (n - 1):])  # the blocks executed between them
    # the plan's cost depends on the context exactly when the window holds more than the current frame
    planner.reset(seed=3)
    planner(td.clone())
    with_context = planner.last_cost
    del td["context"]
    planner.reset(seed=3)
    planner(td)
    assert (planner.last_cost == with_context) == (history == 1)


def test_the_cost_is_the_step_weighted_visual_and_proprio_distance():
    """By hand: every predicted coordinate of step h is off by a[n, h] (visual) and b[n, h]
    (proprio), so the step's cost is a² + w · b²; the steps weigh 1, 2, 4 / 7."""
    planner = LatentCEMPlanner(ToyLatentModel(), horizon=3, proprio_weight=0.5)
    a = torch.tensor([[1.0, 2.0, 3.0], [0.0, 1.0, -1.0]])
    b = torch.tensor([[2.0, 0.0, 1.0], [3.0, -2.0, 0.5]])
    goal_v, goal_p = torch.full((2, 4), 0.25), torch.full((2, 2), -1.5)
    pred_v = goal_v[:, None] + a[..., None].expand(2, 3, 4)
    pred_p = goal_p[:, None] + b[..., None].expand(2, 3, 2)
    weights = torch.tensor([1.0, 2.0, 4.0]) / 7
    want = ((a**2 + 0.5 * b**2) * weights).sum(-1)  # [(1+2)/7 + 2*4/7 + 4*(9+0.5)/7, ...]
    torch.testing.assert_close(planner.rollout_cost(pred_v, pred_p, goal_v, goal_p), want)
    visual = (a**2 * weights).sum(-1)
    torch.testing.assert_close(planner.rollout_cost(pred_v, None, goal_v, None), visual)  # a model without proprio
    planner.proprio_weight = 0.0
    torch.testing.assert_close(planner.rollout_cost(pred_v, pred_p, goal_v, goal_p), visual)


def test_predicted_sequences_are_the_models_rollout_after_the_context():
    torch.manual_seed(0)
    wm = JEPAWorldModel("tiny").eval()
    planner = LatentCEMPlanner(wm, horizon=2, proprio_weight=1.0)
    frames, states = torch.randint(0, 256, (3, 16, 16, 3), dtype=torch.uint8), torch.randn(3, 4)
    blocks, goal = torch.rand(2, 5, 2) * 2 - 1, torch.randint(0, 256, (16, 16, 3), dtype=torch.uint8)
    td = TensorDict({"pixels": frames[-1], "proprio": states[-1], "goal_pixels": goal, "goal_proprio": torch.ones(4),
                     "context": TensorDict({"pixels": frames[:2], "proprio": states[:2], "action": blocks}, [2])}, [])
    actions = torch.rand(3, 2, 5, 2) * 2 - 1  # three sequences of two blocks
    pred_v, pred_p = planner.predict_sequences(td, actions)
    assert pred_v.shape == (3, 2, wm.config.visual_dim) and pred_p.shape == (3, 2, wm.config.proprio_dim)
    with torch.inference_mode():
        z_v, z_p = wm.encode_obs(frames, states)
        goal_v, goal_p = wm.encode_obs(goal[None], torch.ones(1, 4))
        for m in range(3):
            z_a = wm.encode_action_raw(torch.cat([blocks, actions[m]])[None])
            want_v, want_p = wm.rollout(z_v[None], z_p[None], z_a, 2)
            torch.testing.assert_close(pred_v[m], want_v[0], atol=1e-5, rtol=0)
            torch.testing.assert_close(pred_p[m], want_p[0], atol=1e-5, rtol=0)
    torch.testing.assert_close(planner.sequence_cost(td, actions), planner.rollout_cost(pred_v, pred_p, goal_v, goal_p))


def test_episodes_planned_from_observations_together_plan_as_each_alone():
    """:meth:`plan_episodes` with proprio goals (cost weight 1) gives each episode the first block
    the single-episode call plans with the same seed."""
    torch.manual_seed(0)
    wm = JEPAWorldModel("tiny").eval()
    kw = dict(num_candidates=16, top_k=4, optim_steps=2, proprio_weight=1.0)
    frames, states = torch.randint(0, 256, (2, 2, 16, 16, 3), dtype=torch.uint8), torch.randn(2, 2, 4)
    past, goals = torch.rand(2, 1, 5, 2) * 2 - 1, torch.randint(0, 256, (2, 16, 16, 3), dtype=torch.uint8)
    goal_p = torch.randn(2, 4)
    together = LatentCEMPlanner(wm, **kw)
    together.reset(seeds=[4, 5])
    plans = together.plan_episodes(frames, states, past, goals, goal_p, torch.arange(2))
    for i, seed in enumerate([4, 5]):
        alone = LatentCEMPlanner(wm, **kw)
        alone.reset(seed=seed)
        td = TensorDict({"pixels": frames[i, 1], "proprio": states[i, 1], "goal_pixels": goals[i], "goal_proprio": goal_p[i],
                         "context": TensorDict({"pixels": frames[i, :1], "proprio": states[i, :1], "action": past[i]}, [1])}, [])
        torch.testing.assert_close(alone(td)["action"], plans[i, 0], atol=1e-5, rtol=0)


def test_cycles_are_counted_per_call_and_reset_starts_one_episode_at_cycle_zero():
    planner = LatentCEMPlanner(ToyLatentModel(), num_candidates=8, top_k=2, optim_steps=1, horizon=3)
    assert (planner.num_candidates, planner.top_k, planner.optim_steps) == (8, 2, 1)
    assert planner.cycle == 0
    planner(task())
    planner(task())
    assert planner.cycle == 2  # the staged cost reads it
    planner.reset(seeds=[1, 2, 3])
    assert planner.cycle == 0 and len(planner.generators) == 3
    planner.cycle = 4
    planner.reset()  # back to one episode, its generator kept
    assert planner.cycle == 0 and planner.generators == planner.generators[:1] and len(planner.generators) == 1
    default = LatentCEMPlanner(ToyLatentModel())  # the paper's CEM: 200 candidates, 30 elites, 10 iterations, 5 blocks
    assert (default.num_candidates, default.top_k, default.optim_steps, default.horizon) == (200, 30, 10, 5)


def test_bf16_planning_casts_the_predictors_matrices_for_the_call_only():
    wm = JEPAWorldModel("tiny").eval()
    planner = LatentCEMPlanner(wm, autocast_dtype=torch.bfloat16)
    with planner._low_precision_weights():
        dtypes = {p.dtype for p in wm.predictor.parameters() if p.dim() == 2}
    assert dtypes == {torch.bfloat16}
    assert {p.dtype for p in wm.predictor.parameters()} == {torch.float32}


class RecordingToyModel(ToyLatentModel):
    """The toy model, noting each rollout's keyword arguments and autocast state; with
    ``proprio``, its proprio prediction is the blocks' mean action and its visual one constant."""

    def __init__(self, proprio=False):
        super().__init__()
        self.proprio, self.calls = proprio, []
        if proprio:  # an instance attribute: the class's config stays without proprio
            self.config = WorldModelConfig.preset("tiny", proprio_in=2)

    def encode_obs(self, pixels, proprio=None):
        z_v, _ = super().encode_obs(pixels)
        return (torch.zeros_like(z_v), z_v) if self.proprio else (z_v, None)

    def rollout(self, z_v, z_p, z_a_raw, horizon, **kwargs):
        enabled = torch.is_autocast_enabled("cpu")
        self.calls.append((kwargs, enabled, torch.get_autocast_dtype("cpu") if enabled else None))
        pred_v, _ = super().rollout(z_v, z_p, z_a_raw, horizon)
        if not self.proprio:
            return pred_v, None
        return torch.zeros_like(pred_v), pred_v


def test_the_planners_env_has_the_models_specs_and_no_dynamics():
    wm = JEPAWorldModel("tiny")
    env = LatentCEMPlanner(wm).env
    for key in ("pixels", "goal_pixels"):
        assert env.observation_spec[key].shape == (16, 16, 3) and env.observation_spec[key].dtype == torch.uint8
    for key in ("proprio", "goal_proprio"):
        assert env.observation_spec[key].shape == (4,)
    assert env.action_spec.shape == (5, 2) and env.reward_spec.shape == (1,)
    with pytest.raises(NotImplementedError) as info:
        env.reset()
    assert str(info.value) == "the latent planner imagines rollouts with JEPAWorldModel.rollout"
    assert "proprio" not in LatentCEMPlanner(JEPAWorldModel(WorldModelConfig.preset("tiny", proprio_in=0))).env.observation_spec.keys()


def test_the_defaults_and_the_first_candidates_drawn_from_the_seed():
    """Default: seed 0, the all-step cost, warm starts, no proprio term, fp32, no compilation;
    the first call's candidates are the mean (0) and then the seed's unit noise, clipped to [-1, 1]."""
    model = RecordingToyModel()
    planner = LatentCEMPlanner(model, num_candidates=6, top_k=2, optim_steps=1, horizon=2)
    assert (planner.cost, planner.warm_start, planner.proprio_weight, planner.terminal_cycles) == ("all", True, 0.0, 5)
    assert planner.autocast_dtype is None and planner.compile is False and math.isnan(planner.last_cost)
    planner(task())
    noise = torch.randn(6, 2, 5, 2, generator=torch.Generator().manual_seed(0)).clamp(-1, 1)
    noise[0] = 0
    torch.testing.assert_close(model.seen[0].unflatten(-1, (5, 2)), noise)
    assert model.calls == [({}, False, None)]  # one episode: no groups; fp32: no autocast


def test_the_last_cost_is_the_cheapest_candidate_of_the_last_iteration():
    model = ToyLatentModel()
    planner = LatentCEMPlanner(model, num_candidates=16, top_k=4, optim_steps=3, horizon=3)
    planner(task())
    pred_v, _ = ToyLatentModel.rollout(ToyLatentModel(), None, None, model.seen[-1], 3)
    costs = planner.rollout_cost(pred_v, None, GOAL[None], None)
    assert planner.last_cost == pytest.approx(float(costs.min()))


def test_a_weighted_proprio_goal_steers_the_plan():
    """The proprio prediction is the only thing that moves: CEM finds its goal when it is weighted."""
    planner = LatentCEMPlanner(RecordingToyModel(proprio=True), num_candidates=200, top_k=30, optim_steps=10,
                               horizon=3, proprio_weight=1.0)
    td = task()
    td["proprio"], td["goal_proprio"] = torch.zeros(2), torch.zeros(2)  # the toy encodes every proprio as GOAL
    action = planner(td)["action"]
    torch.testing.assert_close(action.mean(0), GOAL, atol=0.05, rtol=0)


def test_episodes_planned_together_share_the_rollout_as_groups():
    """Several episodes go to the model as one batch with ``groups`` (its shared-context cache),
    one episode without; a model without proprio plans several too."""
    model = RecordingToyModel()
    planner = LatentCEMPlanner(model, num_candidates=8, top_k=2, optim_steps=1, horizon=2)
    planner.reset(seeds=[0, 1])
    z = GOAL.expand(2, 1, 2)
    plans = planner.optimize_episodes(z, None, torch.zeros(2, 0, 5, 2), GOAL.expand(2, 2), None, torch.arange(2))
    assert plans.shape == (2, 2, 5, 2) and model.calls[-1][0] == {"groups": 2}


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_the_rollout_runs_under_autocast_in_the_planning_dtype(dtype):
    model = RecordingToyModel()
    planner = LatentCEMPlanner(model, num_candidates=8, top_k=2, optim_steps=1, horizon=2, autocast_dtype=dtype)
    planner(task())
    assert model.calls == [({}, True, dtype)]


def test_a_compiled_rollout_is_made_once_per_model():
    """(Compilation itself happens at the first call: this only builds the wrappers.)"""
    planner = LatentCEMPlanner(JEPAWorldModel("tiny").eval(), compile=True)
    first = planner._rollout()
    assert planner._rollout() is first
    planner.model = JEPAWorldModel("tiny").eval()
    assert planner._rollout() is not first
    assert LatentCEMPlanner(planner.model)._rollout() == planner.model.rollout  # eager by default


def test_steps_weigh_the_last_block_only_with_the_terminal_cost():
    planner = LatentCEMPlanner(ToyLatentModel(), horizon=4, cost="terminal")
    assert planner.step_weights().tolist() == [0, 0, 0, 1]
    planner.cycle = 10
    assert planner.step_weights().tolist() == [0, 0, 0, 1]


def test_the_plan_is_written_under_the_action_key_given():
    out = LatentCEMPlanner(ToyLatentModel(), num_candidates=8, top_k=2, optim_steps=1, action_key="block")(task())
    assert out["block"].shape == (5, 2) and "action" not in out.keys()


class UnitsToyModel(ToyLatentModel):
    """The toy model with action statistics: the planner samples in their units."""

    def __init__(self, goal, loc, scale):
        super().__init__()
        self.goal = torch.as_tensor(goal)
        self.action_statistics = (torch.as_tensor(loc).expand(5, 2), torch.as_tensor(scale).expand(5, 2))

    def encode_obs(self, pixels, proprio=None):
        return self.goal.expand(*pixels.shape[:-3], 2).clone(), None


def test_identity_action_statistics_plan_exactly_as_raw_units():
    raw = LatentCEMPlanner(ToyLatentModel(), num_candidates=32, top_k=4, optim_steps=3, horizon=3)
    units = LatentCEMPlanner(UnitsToyModel(GOAL, [0.0, 0.0], [1.0, 1.0]), num_candidates=32, top_k=4,
                             optim_steps=3, horizon=3)
    for _ in range(2):  # the second call is warm-started
        assert torch.equal(raw(task())["action"], units(task())["action"])
    assert torch.equal(raw.plan, units.plan)


def test_cem_samples_in_the_data_units_and_returns_the_denormalised_clipped_block():
    model = UnitsToyModel([2.0, -0.3], loc=[0.9, -0.3], scale=[0.5, 0.05])
    planner = LatentCEMPlanner(model, num_candidates=200, top_k=30, optim_steps=10, horizon=3)
    action = planner(task())["action"]
    first = model.seen[0][:, -3:].unflatten(-1, (5, 2))  # the first iteration's raw candidates
    torch.testing.assert_close(first[..., 1].std(), torch.tensor(0.05), atol=0.005, rtol=0)  # std 1 in units
    assert first.max() <= 1.0
    # the goal (2.0) is out of the action range: the plan climbs from the mean 0.9 to the bound
    assert (action[:, 0] > 0.95).all() and (action[:, 0] <= 1.0).all()
    torch.testing.assert_close(action[:, 1], torch.full((5,), -0.3), atol=0.05, rtol=0)  # within 1 data std
    assert action.max() <= 1.0 and torch.equal(planner.plan[0], action)
    units, back = planner.to_actions(planner.to_planning_units(planner.plan))
    assert torch.equal(back, planner.plan)  # the stored plan is already de-normalised and clipped


def test_the_env_receives_the_denormalised_plan():
    from sandwich_rl import AdaptivePlanningPolicy

    wm = JEPAWorldModel(WorldModelConfig.preset("tiny")).eval()
    wm.set_action_statistics(torch.tensor([0.6, -0.2]), torch.tensor([0.8, 0.1]))
    planner = LatentCEMPlanner(wm, num_candidates=16, top_k=4, optim_steps=2, horizon=2)
    policy = AdaptivePlanningPolicy(planner)
    frame = torch.zeros(16, 16, 3, dtype=torch.uint8)
    td = TensorDict({"pixels": frame, "proprio": torch.zeros(4), "goal_pixels": frame + 50,
                     "goal_proprio": torch.ones(4), "is_init": torch.ones(1, dtype=torch.bool)}, [])
    action = policy(td)["action"]
    assert torch.equal(action, planner.plan[0])
    loc, scale = wm.action_statistics
    units = planner.to_planning_units(action)
    torch.testing.assert_close(action, (loc + scale * units).clamp(-1, 1))
    assert (action[:, 1] - (-0.2)).abs().max() < 0.5  # std 0.1 around -0.2, not the [-1, 1] range
