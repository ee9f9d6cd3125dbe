import math

import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs import InitTracker, StepCounter, TransformedEnv

from sandwich_rl import AdaptivePlanningPolicy, JEPAWorldModel, LatentCEMPlanner, TestTimeAdapter, make_arm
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


def test_missing_is_init_has_a_clear_error():
    policy, _ = make_policy()
    env = MockGoalEnv()
    with pytest.raises(KeyError, match="InitTracker"):
        policy(env.reset())
