"""Episode batching: E episodes together give what E sequential episodes give."""
import math

import pytest
import torch
from torchrl.data import Bounded, Unbounded
from torchrl.envs import InitTracker, TransformedEnv

from sandwich_rl import JEPAWorldModel, WorldModelConfig
from sandwich_rl.stacked import EpisodeAdam, StackedResiduals
from envs.benchmark import run_cell
from sandwich_rl.evaluation import EVAL_PRESETS, RecordStore
from sandwich_rl.residuals import SandwichResiduals
from tests.core.mock_env import MockGoalEnv


def _randomised(res: SandwichResiduals, seed: int) -> SandwichResiduals:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in res.parameters():
            p.copy_(0.1 * torch.randn(p.shape, generator=g))
    return res


def test_stacked_residuals_apply_each_episodes_own_weights():
    copies = [_randomised(SandwichResiduals(32, 10, 10, hidden=8), s) for s in range(3)]
    stacked = StackedResiduals(copies[0], 3)
    with torch.no_grad():
        for name, p in stacked.named_parameters():
            for e, res in enumerate(copies):
                p[e] = dict(res.named_parameters())[name]
    z_v, z_a, z_p = torch.randn(3 * 4, 2, 32), torch.randn(3 * 4, 10), torch.randn(3 * 4, 10)
    for e, res in enumerate(copies):
        rows = slice(4 * e, 4 * e + 4)
        torch.testing.assert_close(stacked.visual_in(z_v)[rows], res.visual_in(z_v[rows]))
        torch.testing.assert_close(stacked.visual_out(z_v)[rows], res.visual_out(z_v[rows]))
        torch.testing.assert_close(stacked.action_in(z_a, z_p)[rows], res.action_in(z_a[rows], z_p[rows]))
        torch.testing.assert_close(stacked.proprio_out(z_p)[rows], res.proprio_out(z_p[rows]))
    stacked.active = torch.tensor([2, 0])  # a subset of the episodes, in the order of the rows
    torch.testing.assert_close(stacked.visual_in(z_v[:8])[:4], copies[2].visual_in(z_v[:4]))
    torch.testing.assert_close(stacked.visual_in(z_v[:8])[4:], copies[0].visual_in(z_v[4:8]))


@pytest.mark.parametrize("flags", [dict(action=False), dict(inputs=False), dict(outputs=False)])
@pytest.mark.parametrize("proprio_dim", [10, 0])
def test_stacked_ablations_and_models_without_proprio_correct_as_their_template(flags, proprio_dim):
    """The ablation arms batch too: a residual the template lacks is absent from the copies and
    the identity there; without proprio, ``r_a`` reads the action latent alone."""
    template = _randomised(SandwichResiduals(32, proprio_dim, 10, hidden=8, **flags), 0)
    stacked = StackedResiduals(template, 2)
    for name in ("r_a", "r_v_in", "r_v_out", "r_p_out"):
        assert (getattr(stacked, name) is None) == (getattr(template, name) is None)
    z_v, z_a = torch.randn(2 * 3, 32), torch.randn(2 * 3, 10)
    z_p = torch.randn(2 * 3, proprio_dim) if proprio_dim else None
    torch.testing.assert_close(stacked.visual_in(z_v), template.visual_in(z_v))
    torch.testing.assert_close(stacked.visual_out(z_v), template.visual_out(z_v))
    torch.testing.assert_close(stacked.action_in(z_a, z_p), template.action_in(z_a, z_p))
    if proprio_dim:
        torch.testing.assert_close(stacked.proprio_out(z_p), template.proprio_out(z_p))


def test_rows_that_do_not_divide_among_the_active_episodes_are_refused():
    stacked = StackedResiduals(SandwichResiduals(32, 10, 10, hidden=8), 3)
    with pytest.raises(ValueError) as info:
        stacked.visual_in(torch.randn(7, 32))
    assert str(info.value) == "leading dimension 7 is not a multiple of the 3 active episodes"


def test_episode_adam_counts_each_episodes_steps_in_double_and_takes_no_parameters_too():
    """Step counts per episode, in float64 as ``torch.optim.Adam``'s bias correction is computed;
    an optimiser over nothing (an arm without parameters) steps nothing."""
    w = torch.zeros(2, 3)
    opt = EpisodeAdam([([w], 0.1)], copies=2)
    assert opt.steps.dtype == torch.float64
    w.grad = torch.ones(2, 3)
    opt.step(torch.tensor([0]))
    opt.step(torch.tensor([0, 1]))
    assert opt.steps.tolist() == [2.0, 1.0]
    empty = EpisodeAdam([], copies=2)
    empty.step(torch.tensor([0]))
    assert empty.steps.tolist() == [1.0, 0.0]


def test_episode_adam_equals_one_torch_adam_per_episode():
    torch.manual_seed(0)
    init = [torch.randn(3, 5, 4), torch.randn(3, 5)]
    stacked = [torch.nn.Parameter(t.clone()) for t in init]
    opt = EpisodeAdam([([stacked[0]], 1e-2), ([stacked[1]], 5e-4)], copies=3)
    singles = [[torch.nn.Parameter(t[e].clone()) for t in init] for e in range(3)]
    adams = [torch.optim.Adam([{"params": [p0], "lr": 1e-2}, {"params": [p1], "lr": 5e-4}]) for p0, p1 in singles]
    schedule = [[0, 1, 2], [0, 2], [0, 1, 2], [1], [0, 1, 2]]  # episode 1 skips a step, 2 another
    for rows in schedule:
        grads = [torch.randn_like(t) for t in init]
        for p, g in zip(stacked, grads):
            p.grad = g.clone()
        opt.step(torch.tensor(rows))
        for e in rows:
            for p, g in zip(singles[e], grads):
                p.grad = g[e].clone()
            adams[e].step()
    for e in range(3):
        for p, single in zip(stacked, singles[e]):
            torch.testing.assert_close(p[e], single, rtol=1e-5, atol=1e-6)


def test_grouped_rollout_equals_one_rollout_per_episode():
    wm = JEPAWorldModel(WorldModelConfig.preset("tiny")).eval()
    cfg = wm.config
    e, n, t, h = 3, 4, cfg.history, 5
    z_v, z_p = torch.randn(e, 1, t, cfg.visual_dim), torch.randn(e, 1, t, cfg.proprio_dim)
    past = torch.randn(e, 1, t - 1, cfg.action_dim)
    plans = torch.randn(e, n, h, cfg.action_dim)
    z_a = torch.cat([past.expand(e, n, -1, -1), plans], 2)
    with torch.inference_mode():
        v, p = wm.rollout(z_v.expand(e, n, -1, -1).flatten(0, 1), z_p.expand(e, n, -1, -1).flatten(0, 1),
                          z_a.flatten(0, 1), h, groups=e)
        for i in range(e):
            vi, pi = wm.rollout(z_v[i], z_p[i], z_a[i], h)
            torch.testing.assert_close(v[i * n : (i + 1) * n], vi, rtol=1e-5, atol=1e-5)
            torch.testing.assert_close(p[i * n : (i + 1) * n], pi, rtol=1e-5, atol=1e-5)


def _close(a: dict, b: dict) -> None:
    assert a["success"] == b["success"] and a["cycles_used"] == b["cycles_used"]
    assert a["start_state"] == b["start_state"] and a["goal_state"] == b["goal_state"]
    assert a["skipped_steps"] == b["skipped_steps"] and a.get("excluded_starts") == b.get("excluded_starts")
    assert a["final_distance"] == pytest.approx(b["final_distance"], rel=1e-4, abs=1e-4)
    assert len(a["states"]) == len(b["states"])
    torch.testing.assert_close(torch.tensor(a["states"]), torch.tensor(b["states"]), rtol=1e-4, atol=1e-4)
    for key in ("adapt_loss", "prediction_error", "plan_cost"):
        xs = [math.nan if x is None else x for x in a[key]]
        ys = [math.nan if y is None else y for y in b[key]]
        torch.testing.assert_close(torch.tensor(xs), torch.tensor(ys), rtol=1e-4, atol=1e-5, equal_nan=True)


@pytest.mark.parametrize("arm", ["frozen", "sandwich", "sandwich-no-in"])
@pytest.mark.parametrize("condition", ["medium_maze/damping50x", "pusht/kv2x"])
def test_batched_episodes_give_the_records_of_sequential_ones(tmp_path, checkpoints, arm, condition):
    from dataclasses import replace

    # one Adam per episode: the schedule under which the Sandwich arms batch (AdaJEPA's loop plays one at a time)
    settings = replace(EVAL_PRESETS["smoke"], seeds=(0,), episodes=3, cycles=4, update_schedule="episode")
    run_cell(condition, arm, 0, settings, checkpoints, tmp_path / "seq")
    run_cell(condition, arm, 0, settings, checkpoints, tmp_path / "bat", batch_episodes=2)  # a batch of 2, then 1
    seq, bat = RecordStore(tmp_path / "seq").load(), RecordStore(tmp_path / "bat").load()
    assert len(seq) == len(bat) == 3
    for a, b in zip(seq, bat):
        _close(a, b)
    assert bat[0]["wall_time"] == bat[1]["wall_time"] > 0  # played together: the batch's time, shared
    assert seq[0]["wall_time"] != seq[1]["wall_time"]
    if arm != "frozen":
        assert all(x is not None for r in bat for x in r["adapt_loss"][1:])


def test_a_grids_icem_settings_reach_the_batched_planner(tmp_path, checkpoints):
    """The planning settings a grid records are the ones its batched episodes plan with: with
    iCEM's, batched episodes give the sequential ones' records, and not the paper CEM's."""
    from dataclasses import replace

    from sandwich_rl.planner import ICEM

    settings = replace(EVAL_PRESETS["smoke"], seeds=(0,), episodes=2, cycles=3)
    icem = replace(settings, planning=tuple(sorted(ICEM.items())))
    run_cell("pusht/kv2x", "frozen", 0, settings, checkpoints, tmp_path / "cem", batch_episodes=2)
    run_cell("pusht/kv2x", "frozen", 0, icem, checkpoints, tmp_path / "seq")
    run_cell("pusht/kv2x", "frozen", 0, icem, checkpoints, tmp_path / "bat", batch_episodes=2)
    cem, seq, bat = (RecordStore(tmp_path / d).load() for d in ("cem", "seq", "bat"))
    for a, b in zip(seq, bat):
        _close(a, b)
    assert all(a["states"] != c["states"] for a, c in zip(bat, cem))


@pytest.mark.parametrize("early_stop, online", [(False, True), (True, False)])
def test_batched_episodes_play_every_cycle_or_adapt_offline_as_sequential_ones(tmp_path, checkpoints, early_stop, online):
    """Without early stopping every episode plays its whole budget; with ``online=False`` the
    loss is measured and nothing steps: both as the sequential episodes do."""
    from dataclasses import replace

    settings = replace(EVAL_PRESETS["smoke"], seeds=(0,), episodes=2, cycles=3, early_stop=early_stop, online=online,
                       update_schedule="episode")
    run_cell("pusht/kv2x", "sandwich", 0, settings, checkpoints, tmp_path / "seq")
    run_cell("pusht/kv2x", "sandwich", 0, settings, checkpoints, tmp_path / "bat", batch_episodes=2)
    seq, bat = RecordStore(tmp_path / "seq").load(), RecordStore(tmp_path / "bat").load()
    for a, b in zip(seq, bat):
        _close(a, b)
    assert bat[0]["wall_time"] == bat[1]["wall_time"] > 0  # one batch
    if not early_stop:
        assert all(r["cycles_used"] == 3 and len(r["states"]) == 4 for r in bat)


def test_batched_episodes_refuse_seeds_that_do_not_match_the_envs(checkpoints):
    from sandwich_rl import JEPAWorldModel, LatentCEMPlanner
    from sandwich_rl.arms import make_arm
    from sandwich_rl.batched import play_episodes

    arm = make_arm("frozen", JEPAWorldModel.from_checkpoint(checkpoints / "pusht"))
    with pytest.raises(ValueError, match=r"^2 envs but 3 seeds$"):
        play_episodes([None, None], arm, LatentCEMPlanner(arm.model), [0, 1, 2], cycles=1)


class ReachEnv(MockGoalEnv):
    """A :class:`MockGoalEnv` that reports what the evaluation records (state, goal, distance,
    success within ``radius``, the starts it redrew) and ends at a success."""

    def __init__(self, radius: float):
        super().__init__()
        self.radius = radius
        for key, shape in (("state", (2,)), ("goal_state", (2,)), ("distance", (1,))):
            self.observation_spec[key] = Unbounded(shape)
        self.observation_spec["success"] = Bounded(0, 1, (1,), dtype=torch.bool)
        self.observation_spec["excluded_starts"] = Unbounded((), dtype=torch.int64)

    def _obs(self):
        d = (self.pos - self.goal).norm().reshape(1)
        return {**super()._obs(), "state": self.pos.clone(), "goal_state": self.goal.clone(), "distance": d,
                "success": d < self.radius, "excluded_starts": torch.tensor(2)}

    def _step(self, tensordict):
        out = super()._step(tensordict)
        out["done"] = out["terminated"] = out["success"].clone()
        return out


def reach_envs(radius: float, n: int = 2) -> list:
    return [TransformedEnv(ReachEnv(radius), InitTracker()) for _ in range(n)]


def test_played_together_episodes_end_at_their_first_success_unless_told_otherwise():
    from sandwich_rl import JEPAWorldModel, LatentCEMPlanner
    from sandwich_rl.arms import make_arm
    from sandwich_rl.batched import play_episodes

    arm = make_arm("frozen", JEPAWorldModel("tiny").eval())
    planner = LatentCEMPlanner(arm.model, num_candidates=8, top_k=2, optim_steps=1, horizon=2)
    ended = play_episodes(reach_envs(10.0), arm, planner, [1, 2], cycles=4)
    assert [r["cycles_used"] for r in ended] == [1, 1] and all(r["success"] for r in ended)
    assert all(len(r["states"]) == 2 and r["excluded_starts"] == 2 for r in ended)
    assert ended[0]["final_distance"] == pytest.approx(float(torch.tensor(ended[0]["states"][-1]).sub(
        torch.tensor(ended[0]["goal_state"])).norm()), rel=1e-5)
    full = play_episodes(reach_envs(10.0), arm, planner, [1, 2], cycles=4,
                         early_stop=False)
    assert [len(r["states"]) for r in full] == [5, 5] and [r["cycles_used"] for r in full] == [1, 1]
    never = play_episodes(reach_envs(0.0), arm, planner, [1, 2], cycles=3)
    assert [r["cycles_used"] for r in never] == [3, 3] and not any(r["success"] for r in never)


def test_played_together_episodes_adapt_online_by_default_and_share_the_batchs_time():
    import time

    from sandwich_rl import LatentCEMPlanner
    from sandwich_rl.arms import make_arm
    from sandwich_rl.batched import play_episodes

    torch.manual_seed(0)
    wm = JEPAWorldModel("tiny").eval()
    arm = make_arm("sandwich", wm, update_schedule="episode")
    with torch.no_grad():
        for p in arm.parameters():
            p.normal_(0, 0.05)  # a correction whose gradient moves the plans
    planner = LatentCEMPlanner(arm.model, num_candidates=8, top_k=2, optim_steps=1, horizon=2)
    t0 = time.perf_counter()
    default = play_episodes(reach_envs(0.0), arm, planner, [1, 2], cycles=4)
    elapsed = time.perf_counter() - t0
    online = play_episodes(reach_envs(0.0), arm, planner, [1, 2], cycles=4, online=True)
    offline = play_episodes(reach_envs(0.0), arm, planner, [1, 2], cycles=4, online=False)
    assert [r["adapt_loss"] for r in default] == [r["adapt_loss"] for r in online]
    assert [r["adapt_loss"][2:] for r in default] != [r["adapt_loss"][2:] for r in offline]  # no steps: other losses
    assert 0 < default[0]["wall_time"] == default[1]["wall_time"] <= elapsed / 2
