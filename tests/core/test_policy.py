import math

import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs import InitTracker, StepCounter, TransformedEnv

from sandwich_rl import AdaptivePlanningPolicy, JEPAWorldModel, LatentCEMPlanner, TestTimeAdapter, WorldModelConfig, make_arm
from sandwich_rl.policy import episode_seed
from tests.core.mock_env import MockGoalEnv


def make_env(max_steps=4):
    return TransformedEnv(MockGoalEnv(), StepCounter(max_steps=max_steps)).append_transform(InitTracker())


def make_policy(arm_name="sandwich", seed=0, wm=None):
    wm = wm if wm is not None else JEPAWorldModel("tiny").eval()
    arm = make_arm(arm_name, wm)
    planner = LatentCEMPlanner(arm.model, num_candidates=8, top_k=2, optim_steps=2, horizon=3)
    return AdaptivePlanningPolicy(planner, TestTimeAdapter(arm), seed=seed), arm


def test_runs_inside_env_rollout_and_adapts_after_every_block():
    policy, arm = make_policy()
    initial = [p.detach().clone() for p in arm.parameters()]
    rollout = make_env(max_steps=4).rollout(4, policy)
    assert rollout["action"].shape == (4, 5, 2)
    loss = rollout["adapt_loss"][:, 0]
    assert math.isnan(loss[0]) and torch.isfinite(loss[1:]).all()  # no transition before the first plan
    assert torch.isfinite(rollout["prediction_error"][1:]).all()
    assert policy.adapter.steps == 3
    assert any(not torch.equal(p, q) for p, q in zip(arm.parameters(), initial))


def test_runs_inside_a_collector_under_no_grad_and_resets_each_episode():
    policy, arm = make_policy()
    collector = Collector(
        make_env(max_steps=3), policy, frames_per_batch=6, total_frames=6,
        traj_format="padded", auto_register_policy_transforms=False,
    )
    batches = list(collector)
    collector.shutdown()
    data = batches[0]
    assert data["action"].shape[-2:] == (5, 2)
    is_init = data["is_init"][..., 0]
    assert int(is_init.sum()) == 2  # two episodes of 3 blocks
    assert policy.adapter.steps == 4  # 2 steps per episode: before blocks 2 and 3
    loss = data["adapt_loss"][..., 0]
    assert torch.isnan(loss[is_init]).all() and torch.isfinite(loss[~is_init]).all()


def test_paired_episodes_get_the_same_planner_noise_across_arms():
    actions = []
    wm = JEPAWorldModel("tiny").eval()
    for arm_name in ("frozen", "sandwich"):
        policy, _ = make_policy(arm_name, seed=7, wm=wm)
        env = make_env(max_steps=1)
        env.set_seed(3)
        actions.append(env.rollout(1, policy)["action"])
    # Without an adaptation step yet (first block), the arms plan identically.
    torch.testing.assert_close(actions[0], actions[1], atol=1e-2, rtol=0)


def test_the_base_seed_and_the_episode_number_seed_the_planner_noise():
    """Episode ``e`` of a policy seeded ``s`` draws its noise from ``episode_seed(s, e)``: another
    base seed plans other first actions in the same env, an explicit seed overrides both."""
    wm = JEPAWorldModel("tiny").eval()
    actions = {}
    for seed in (0, 7):
        policy, _ = make_policy("frozen", seed=seed, wm=wm)
        for e in range(2):
            policy.reset()
            assert policy.planner.generator.initial_seed() == episode_seed(seed, e)
        env = make_env(max_steps=1)
        env.set_seed(3)
        actions[seed] = env.rollout(1, policy)["action"]
        policy.reset(seed=123)
        assert policy.planner.generator.initial_seed() == 123
    assert not torch.equal(actions[0], actions[7])


def test_episodes_played_together_follow_the_episodes_played_alone():
    """The same policy code on a batch of episodes (``episode_row``) plans and adapts each one
    as a policy of its own would, to float rounding; an episode that ends leaves the batch."""
    from torchrl.envs.utils import step_mdp

    wm = JEPAWorldModel("tiny").eval()
    seeds, cycles = [5, 6], [4, 2]  # episode 1 ends after two cycles

    def alone(i):
        policy, _ = make_policy("sandwich", wm=wm)
        env = make_env(max_steps=10)
        env.set_seed(i + 1)
        policy.reset(seed=seeds[i])
        td, out = env.reset(), []
        for _ in range(cycles[i]):
            td = policy(td)
            out.append((td["action"].clone(), float(td["adapt_loss"])))
            td = step_mdp(env.step(td))
        return out

    arm = make_arm("sandwich", wm)
    adapter = TestTimeAdapter(arm, episodes=2)
    policy = AdaptivePlanningPolicy(LatentCEMPlanner(adapter.model, num_candidates=8, top_k=2, optim_steps=2, horizon=3),
                                    adapter)
    policy.reset(seeds=seeds)
    envs = [make_env(max_steps=10) for _ in range(2)]
    tds = []
    for i, env in enumerate(envs):
        env.set_seed(i + 1)
        tds.append(env.reset())
    together = {0: [], 1: []}
    for t in range(4):
        active = [0, 1] if t < 2 else [0]
        batch = policy(torch.stack([tds[i] for i in active]).set("episode_row", torch.tensor(active)))
        for j, i in enumerate(active):
            together[i].append((batch["action"][j].clone(), float(batch["adapt_loss"][j])))
            tds[i] = step_mdp(envs[i].step(tds[i].set("action", batch["action"][j])))
    for i in range(2):
        expected = alone(i)
        assert len(together[i]) == len(expected)
        for (a, loss), (a_alone, loss_alone) in zip(together[i], expected):
            torch.testing.assert_close(a, a_alone, atol=1e-4, rtol=0)
            assert loss == pytest.approx(loss_alone, rel=1e-4, nan_ok=True)
    with pytest.raises(KeyError) as refused:
        policy(torch.stack(tds))
    assert refused.value.args[0] == "a batched tensordict needs an 'episode_row' entry: which episode each row is"
    with pytest.raises(ValueError, match=r"^this policy plays 2 episodes together, got 3 seeds$"):
        policy.reset(seeds=[1, 2, 3])


def test_missing_is_init_has_a_clear_error():
    policy, _ = make_policy()
    env = MockGoalEnv()
    with pytest.raises(KeyError) as refused:
        policy(env.reset())
    assert refused.value.args[0] == ("AdaptivePlanningPolicy needs an 'is_init' entry to detect episode starts; "
                                     "append torchrl.envs.InitTracker() to the environment's transforms")


def test_a_policy_is_seeded_from_0_per_episode_and_imagines_nothing_by_default():
    """Without ``seed`` episode ``e`` draws its noise from ``episode_seed(0, e)``; a seed is
    ``seed * 100000 + episode``; no ``imagined_proprio`` is written unless asked for."""
    assert episode_seed(1, 7) == 100007 and episode_seed(0, 3) == 3 and episode_seed(2, 0) == 200000
    wm = JEPAWorldModel("tiny").eval()
    arm = make_arm("frozen", wm)
    policy = AdaptivePlanningPolicy(LatentCEMPlanner(arm.model, num_candidates=8, top_k=2, optim_steps=1, horizon=3))
    assert policy.seed == 0 and policy.imagine is False
    td = policy(make_env(max_steps=2).reset())  # the is_init of the first step starts episode 0
    assert policy.episode == 0 and policy.planner.generator.initial_seed() == 0
    assert "imagined_proprio" not in td.keys()
    policy.reset()
    assert policy.planner.generator.initial_seed() == 1


def test_the_frames_an_env_gives_before_the_start_enter_the_first_plans_history():
    from tensordict import TensorDict

    from sandwich_rl.policy import context_history

    frames = torch.randint(0, 255, (2, 16, 16, 3), dtype=torch.uint8)
    td = TensorDict({"context_pixels": frames, "context_action": torch.randn(2, 5, 2),
                     "context_proprio": torch.randn(2, 4)}, [])
    pairs = context_history(td, has_proprio=True)
    assert len(pairs) == 2
    for j, (obs, action) in enumerate(pairs):
        assert torch.equal(obs["pixels"], frames[j]) and torch.equal(obs["proprio"], td["context_proprio"][j])
        assert torch.equal(action, td["context_action"][j])
        assert obs["pixels"].data_ptr() != frames[j].data_ptr()  # copies: the env may reuse its buffers
    assert set(context_history(td, has_proprio=False)[0][0].keys()) == {"pixels"}
    assert context_history(TensorDict({"pixels": frames[0]}, []), has_proprio=True) == []

    policy, _ = make_policy("frozen")
    env = make_env(max_steps=2)
    start = env.reset()
    start.update(td)
    policy(start)  # the context, then the start's own frame: the history keeps the last K - 1 = 2
    kept = [a for _, a in policy._history]
    assert len(kept) == 2 and torch.equal(kept[0], td["context_action"][1])


def test_an_explicit_reset_is_not_undone_by_the_is_init_that_follows():
    policy, _ = make_policy("frozen", seed=3)
    policy.reset(seed=99)
    env = make_env(max_steps=2)
    env.set_seed(0)
    td = policy(env.reset())
    assert policy.planner.generator.initial_seed() == 99 and policy.episode == 0
    assert td["plan_cost"].shape == (1,) and td["plan_cost"][0] == policy.planner.last_costs[0].float()
    assert math.isnan(float(td["adapt_loss"])) and math.isnan(float(td["prediction_error"]))
    assert policy.out_keys == ["action", "adapt_loss", "prediction_error", "plan_cost"]
    assert policy.in_keys[-1] == "is_init" and "goal_pixels" in policy.in_keys


def test_the_frozen_arm_never_adapts_and_a_batch_of_episodes_counts_as_many():
    from sandwich_rl import LatentCEMPlanner

    policy, _ = make_policy("frozen")
    frozen = AdaptivePlanningPolicy(policy.planner, None)
    assert frozen.episodes == 1 and frozen.adapter is None
    rollout = make_env(max_steps=3).rollout(3, frozen)
    assert torch.isnan(rollout["adapt_loss"]).all() and torch.isnan(rollout["prediction_error"]).all()
    arm = make_arm("sandwich", JEPAWorldModel("tiny").eval())
    adapter = TestTimeAdapter(arm, episodes=3)
    together = AdaptivePlanningPolicy(LatentCEMPlanner(adapter.model, num_candidates=8, top_k=2, optim_steps=1), adapter)
    together.reset(seeds=[4, 5, 6])
    assert together.episode == 2  # episodes 0, 1 and 2 have started
    together.reset(seeds=[7, 8, 9])
    assert together.episode == 5


def test_the_measured_loss_and_error_are_the_adapters_and_the_action_is_in_the_envs_bounds():
    policy, _ = make_policy("sandwich")
    rollout = make_env(max_steps=3).rollout(3, policy)
    assert float(rollout["prediction_error"][-1]) == pytest.approx(policy.adapter.last_prediction_errors[0], rel=1e-6)
    assert rollout["action"].abs().max() <= 1.0
    assert rollout["adapt_loss"].dtype == torch.float32 and rollout["adapt_loss"].shape == (3, 1)


def test_imagining_decodes_the_proprio_along_the_whole_plan():
    policy, _ = make_policy("frozen")
    policy.imagine = True
    env = make_env(max_steps=2)
    first = policy(env.reset())
    assert first["imagined_proprio"].shape == (3, 4)  # horizon 3 blocks, the raw proprio's 4 numbers
    _, pred_p = policy.planner.predict_sequences(first.select(*policy.planner.in_keys).clone(False),
                                                 policy.planner.plan.unsqueeze(0))
    torch.testing.assert_close(first["imagined_proprio"], policy.planner.model.decode_proprio(pred_p[0]))
    policy.imagine = False
    assert "imagined_proprio" not in policy(make_env(max_steps=2).reset()).keys()


def test_imagining_after_the_first_block_rolls_out_from_the_executed_context():
    policy, _ = make_policy("frozen")
    policy.imagine = True
    rollout = make_env(max_steps=2).rollout(2, policy)
    (h0, a0), _ = policy._history  # the first step's frame and block: the second plan's context
    second = rollout[1].select(*policy.planner.in_keys).clone(False)
    alone = policy.planner.predict_sequences(second, policy.planner.plan.unsqueeze(0))[1]
    second["context"] = torch.stack([h0.clone().set("action", a0)])
    _, pred_p = policy.planner.predict_sequences(second, policy.planner.plan.unsqueeze(0))
    torch.testing.assert_close(rollout[1]["imagined_proprio"], policy.planner.model.decode_proprio(pred_p[0]))
    assert not torch.allclose(pred_p, alone)  # the context changes what is imagined
    assert "context" not in rollout[1].keys()


def _steps(policy, env, n, view=lambda td: td):
    """Plays ``n`` blocks of ``env`` by hand, ``policy`` seeing ``view`` of each observation."""
    td, actions = env.reset().set("is_init", torch.ones(1, dtype=torch.bool)), []
    for _ in range(n):
        actions.append(policy(view(td.clone()))["action"])
        td = env.step(td.set("action", actions[-1]))["next"].set("is_init", torch.zeros(1, dtype=torch.bool))
    return torch.stack(actions)


def test_nested_observation_keys_plan_as_the_flat_ones():
    wm = JEPAWorldModel("tiny").eval()
    flat, _ = make_policy("frozen", wm=wm)
    planner = LatentCEMPlanner(make_arm("frozen", wm).model, num_candidates=8, top_k=2, optim_steps=2, horizon=3)
    key = lambda name: ("obs", "camera", name)  # noqa: E731  three levels: the last names the observation
    nested = AdaptivePlanningPolicy(planner, TestTimeAdapter(make_arm("frozen", wm)), pixels_key=key("pixels"),
                                    proprio_key=key("proprio"))
    assert nested._names == ["pixels", "proprio"]

    def moved(td):
        for name in ("pixels", "proprio"):
            td.set(key(name), td.pop(name))
        return td

    torch.testing.assert_close(_steps(nested, MockGoalEnv(), 3, moved), _steps(flat, MockGoalEnv(), 3))


def test_a_model_without_proprio_plans_from_pixels_alone():
    wm = JEPAWorldModel(WorldModelConfig.preset("tiny", proprio_in=0)).eval()
    policy, _ = make_policy("frozen", wm=wm)
    assert policy.obs_keys == ["pixels"]
    blind = lambda td: td.exclude("proprio", "goal_proprio")  # noqa: E731
    actions = _steps(policy, MockGoalEnv(), 3, blind)
    again, _ = make_policy("frozen", wm=wm)
    torch.testing.assert_close(_steps(again, MockGoalEnv(), 3), actions)  # the env's proprio, unread
    assert actions.shape == (3, 5, 2) and actions.abs().max() <= 1.0


def test_the_executed_block_is_the_plans_first_and_episodes_start_at_is_init():
    policy, _ = make_policy("frozen")
    env = MockGoalEnv()
    first = policy(env.reset().set("is_init", torch.ones(1, dtype=torch.bool)))
    torch.testing.assert_close(first["action"], policy.planner.action_spec.project(policy.planner.plan[0]))
    started = policy.episode
    policy(env.reset().set("is_init", torch.ones(1, dtype=torch.bool)))  # the next episode, no explicit reset
    assert policy.episode == started + 1 and len(policy._history) == 1  # this block alone, the last episode's dropped
    fresh, _ = make_policy("frozen")
    fresh(env.reset().set("is_init", torch.zeros(1, dtype=torch.bool)))  # a policy's first call starts an episode
    assert fresh.episode == started
