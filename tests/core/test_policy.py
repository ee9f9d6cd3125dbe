import math

import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs import InitTracker, StepCounter, TransformedEnv

from sandwich_rl import AdaptivePlanningPolicy, JEPAWorldModel, LatentCEMPlanner, TestTimeAdapter, make_arm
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
    with pytest.raises(KeyError, match="episode_row"):
        policy(torch.stack(tds))
    with pytest.raises(ValueError, match="2 episodes together, got 3 seeds"):
        policy.reset(seeds=[1, 2, 3])


def test_missing_is_init_has_a_clear_error():
    policy, _ = make_policy()
    env = MockGoalEnv()
    with pytest.raises(KeyError, match="InitTracker"):
        policy(env.reset())
