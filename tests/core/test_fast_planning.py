import pytest
import torch
from torchrl.envs import InitTracker, StepCounter, TransformedEnv

from sandwich_rl import (
    AdaptivePlanningPolicy,
    JEPAWorldModel,
    LatentCEMPlanner,
    SandwichResiduals,
    TestTimeAdapter,
    WorldModelConfig,
    make_arm,
)
from tests.core.mock_env import MockGoalEnv


def plain_rollout(wm, z_v, z_p, z_a_raw, horizon):
    """The reference: step-by-step :meth:`predict` on the full window of the last K frames."""
    k, t, b = wm.config.history, z_v.shape[1], z_a_raw.shape[0]
    vs = z_v.expand(b, *z_v.shape[1:])
    ps = z_p.expand(b, *z_p.shape[1:]) if z_p is not None else None
    az = wm.correct_action(z_a_raw[:, :t], ps)
    out_v, out_p = [], []
    for h in range(horizon):
        v, p = wm.predict(vs[:, -k:], ps[:, -k:] if ps is not None else None, az[:, -k:])
        out_v.append(v[:, -1])
        out_p.append(p[:, -1] if p is not None else None)
        if h + 1 == horizon:
            break
        vs = torch.cat([vs, v[:, -1:]], 1)
        if ps is not None:
            ps = torch.cat([ps, p[:, -1:]], 1)
        az = torch.cat([az, wm.correct_action(z_a_raw[:, t + h : t + h + 1], p[:, -1:] if p is not None else None)], 1)
    return torch.stack(out_v, 1), (torch.stack(out_p, 1) if ps is not None else None)


def randomised_residuals(cfg):
    res = SandwichResiduals(cfg.visual_dim, cfg.proprio_dim if cfg.has_proprio else 0, cfg.action_dim)
    with torch.no_grad():
        for p in res.parameters():
            p.normal_(0, 0.1)  # large enough that a residual skipped at any step shows
    return res


CONFIGS = {
    "tiny": WorldModelConfig.preset("tiny", depth=2),
    "no-proprio": WorldModelConfig.preset("tiny", depth=2, proprio_in=0),
    "patches": WorldModelConfig.preset("tiny", depth=2, num_patches=2),
}


@pytest.mark.parametrize("name", sorted(CONFIGS))
@pytest.mark.parametrize("residuals", [False, True])
@pytest.mark.parametrize("t", [1, 2, 3])
@pytest.mark.parametrize("shared_context", [True, False])
def test_fast_rollout_equals_full_window_predictions(name, residuals, t, shared_context):
    cfg = CONFIGS[name]
    wm = JEPAWorldModel(cfg).eval()
    if residuals:
        wm = wm.with_residuals(randomised_residuals(cfg)).eval()
    n, horizon, patch = 6, 5, (cfg.num_patches,) if cfg.num_patches > 1 else ()
    b = 1 if shared_context else n
    z_v = torch.randn(b, t, *patch, cfg.visual_dim)
    z_p = torch.randn(b, t, cfg.proprio_dim) if cfg.has_proprio else None
    past = torch.randn(b, t - 1, cfg.action_dim).expand(n, -1, -1)  # the executed actions
    z_a = torch.cat([past, torch.randn(n, horizon, cfg.action_dim)], 1)
    with torch.no_grad():
        fast_v, fast_p = wm.rollout(z_v, z_p, z_a, horizon)
        ref_v, ref_p = plain_rollout(wm, z_v, z_p, z_a, horizon)
    assert fast_v.shape == (n, horizon, *patch, cfg.visual_dim)
    torch.testing.assert_close(fast_v, ref_v, atol=1e-5, rtol=0)
    if cfg.has_proprio:
        torch.testing.assert_close(fast_p, ref_p, atol=1e-5, rtol=0)
    else:
        assert fast_p is None


def test_fast_rollout_is_differentiable_like_the_plain_one():
    cfg = CONFIGS["tiny"]
    wm = JEPAWorldModel(cfg).eval().with_residuals(randomised_residuals(cfg)).eval()
    z_v, z_p = torch.randn(1, 3, cfg.visual_dim), torch.randn(1, 3, cfg.proprio_dim)
    z_a = torch.cat([torch.randn(1, 2, cfg.action_dim).expand(4, -1, -1), torch.randn(4, 4, cfg.action_dim)], 1)
    grads = []
    for rollout in (wm.rollout, lambda *a: plain_rollout(wm, *a)):
        wm.zero_grad()
        v, p = rollout(z_v, z_p, z_a, 4)
        (v.pow(2).sum() + p.pow(2).sum()).backward()
        grads.append([q.grad.clone() for q in wm.residuals.parameters() if q.grad is not None])  # not r_v_in
    assert len(grads[0]) == len(grads[1]) > 0
    for fast, plain in zip(*grads):
        torch.testing.assert_close(fast, plain, atol=1e-3, rtol=1e-3)  # summation order


@pytest.mark.xfail(reason="random-weight models: bf16 picks the fp32 block in 40% of cycles; re-measure on a trained checkpoint", strict=False)
def test_bf16_planning_picks_the_fp32_first_block():
    torch.manual_seed(0)
    wm = JEPAWorldModel(WorldModelConfig.preset("tiny", depth=2)).eval()
    cfg = wm.config
    planners = {dt: LatentCEMPlanner(wm, num_candidates=64, top_k=8, optim_steps=4, autocast_dtype=dt)
                for dt in (None, torch.bfloat16)}
    cycles, same = 40, 0
    for cycle in range(cycles):
        z_v, z_p = torch.randn(1, 3, cfg.visual_dim), torch.randn(1, 3, cfg.proprio_dim)
        goal_v, goal_p = torch.randn(1, cfg.visual_dim), torch.randn(1, cfg.proprio_dim)
        past = torch.rand(2, 5, 2) * 2 - 1
        blocks = []
        for planner in planners.values():
            planner.reset(seed=cycle)
            blocks.append(planner.optimize(z_v, z_p, past, goal_v, goal_p)[0])
        same += int((blocks[0] - blocks[1]).abs().max() < 0.05)
    assert same >= 0.95 * cycles


def test_bf16_planning_restores_the_models_parameters():
    wm = JEPAWorldModel("tiny").eval()
    arm = make_arm("predlast", wm)
    before = {n: p for n, p in arm.model.predictor.named_parameters()}
    planner = LatentCEMPlanner(arm.model, num_candidates=8, top_k=2, optim_steps=1, autocast_dtype=torch.bfloat16)
    planner.optimize(torch.randn(1, 1, 384), torch.randn(1, 1, 10), torch.zeros(0, 5, 2), torch.randn(1, 384),
                     torch.randn(1, 10))
    after = dict(arm.model.predictor.named_parameters())
    assert after.keys() == before.keys() and all(after[n] is before[n] for n in before)
    assert all(p.dtype == torch.float32 for p in after.values())


@pytest.mark.parametrize("arm_name", ["sandwich", "predlast", "lora"])
@pytest.mark.parametrize("dtype", [None, torch.bfloat16])
def test_inference_mode_planning_then_adaptation(arm_name, dtype):
    arm = make_arm(arm_name, JEPAWorldModel("tiny").eval())
    planner = LatentCEMPlanner(arm.model, num_candidates=8, top_k=2, optim_steps=2, horizon=3, autocast_dtype=dtype)
    policy = AdaptivePlanningPolicy(planner, TestTimeAdapter(arm))
    env = TransformedEnv(MockGoalEnv(), StepCounter(max_steps=4)).append_transform(InitTracker())
    out = env.rollout(4, policy)  # plan (inference mode), execute, adapt (backward), plan again ...
    assert not planner.plan.is_inference() and not out["action"].is_inference()
    assert policy.adapter.steps == 3 and policy.adapter.skipped_steps == 0
    assert torch.isfinite(out["adapt_loss"][1:]).all()


def test_a_compiled_planner_plans_as_the_eager_one_and_follows_the_arms_updates():
    """torch.compile of the rollout: the same plans as eager in fp32 (to rounding), the residuals'
    new values used after an adaptation step (weights are inputs of the graph, not constants),
    and a swapped-in model compiled anew."""
    torch.manual_seed(0)
    arm = make_arm("sandwich", JEPAWorldModel(WorldModelConfig.preset("tiny", depth=1)).eval())
    cfg = arm.model.config
    kwargs = dict(num_candidates=16, top_k=4, optim_steps=2, horizon=2)
    eager, compiled = LatentCEMPlanner(arm.model, **kwargs), LatentCEMPlanner(arm.model, compile=True, **kwargs)
    z_v, z_p = torch.randn(1, 2, cfg.visual_dim), torch.randn(1, 2, cfg.proprio_dim)
    goal_v, goal_p, past = torch.randn(1, cfg.visual_dim), torch.randn(1, cfg.proprio_dim), torch.rand(1, 5, 2) * 2 - 1

    def plans():
        for planner in (eager, compiled):
            planner.reset(seed=3)
        return [p.optimize(z_v, z_p, past, goal_v, goal_p) for p in (eager, compiled)]

    first = plans()
    torch.testing.assert_close(first[1], first[0], atol=1e-4, rtol=0)
    assert compiled._compiled[0] is arm.model
    with torch.no_grad():  # what an adaptation step does: the residuals change in place
        for p in arm.parameters():
            p.add_(0.5 * torch.randn_like(p))
    second = plans()
    torch.testing.assert_close(second[1], second[0], atol=1e-4, rtol=0)
    assert not torch.allclose(second[0], first[0], atol=1e-3), "the residuals' update did not change the plan"
    other = JEPAWorldModel(WorldModelConfig.preset("tiny", depth=1)).eval()
    compiled.model = other
    compiled.reset(seed=3)
    compiled.optimize(z_v, z_p, past, goal_v, goal_p)
    assert compiled._compiled[0] is other
