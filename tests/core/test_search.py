"""The planner's search options (iCEM's pieces): colored noise, elite memory, population schedule."""
import copy
import math

import pytest
import torch
from tensordict import TensorDict

from sandwich_rl import JEPAWorldModel, LatentCEMPlanner, WorldModelConfig, make_arm
from sandwich_rl.evaluation import EVAL_PRESETS, build_policy
from sandwich_rl.planner import ICEM, colored_noise, plan_noise, population_sizes
from tests.core.test_planner import GOAL, ToyLatentModel


class ToyModel(ToyLatentModel):
    """test_planner's toy model (predicted frame t = the mean low-level action of block t, goal
    GOAL), noting every batch of candidates it rolls out as plans ``(N, H, 5, 2)``."""

    def rollout(self, z_v, z_p, z_a_raw, horizon, **kwargs):
        pred_v, _ = super().rollout(z_v, z_p, z_a_raw, horizon)
        self.seen[-1] = z_a_raw[:, -horizon:].unflatten(-1, (5, 2)).clone()
        return pred_v, None


def task():
    frame = torch.zeros(16, 16, 3, dtype=torch.uint8)
    return TensorDict({"pixels": frame, "goal_pixels": frame}, [])


def toy_cost(planner, plans):
    return planner.rollout_cost(plans.mean(-2), None, GOAL[None], None)


def draw(seed):
    g = torch.Generator().manual_seed(seed)
    return lambda *size: torch.randn(*size, generator=g)


def test_white_noise_is_the_papers_cem_draw_exactly():
    """beta = 0 draws torch.randn of the seed, and a planner given the default search explicitly
    plans bit for bit as the paper's CEM planner does."""
    assert torch.equal(plan_noise(0.0, 7, 5, (5, 2), draw(3)),
                       torch.randn(7, 5, 5, 2, generator=torch.Generator().manual_seed(3)))
    wm = JEPAWorldModel("tiny").eval()
    frame = torch.randint(0, 256, (16, 16, 3), dtype=torch.uint8)
    td = TensorDict(pixels=frame, proprio=torch.randn(4), goal_pixels=frame.flip(0), goal_proprio=torch.randn(4))
    kw = dict(num_candidates=16, top_k=4, optim_steps=3)
    paper = LatentCEMPlanner(wm, **kw)
    explicit = LatentCEMPlanner(wm, noise_beta=0.0, keep_elites=0.0, shift_elites=False, population_decay=1.0,
                                plan_from="mean", **kw)
    for _ in range(3):  # warm-started cycles too
        assert torch.equal(paper(td.clone())["action"], explicit(td.clone())["action"])


@pytest.mark.parametrize("beta", [0.5, 1.0, 2.0, 3.0])
def test_the_noise_power_spectrum_falls_as_f_to_the_minus_beta(beta):
    noise = colored_noise(beta, (2000, 256), draw(0))
    assert noise.pow(2).mean() == pytest.approx(1.0, rel=0.1)  # unit variance per sample, in expectation
    power = torch.fft.rfft(noise.double(), dim=-1).abs().pow(2).mean(0)[1:-1]  # no DC, no Nyquist
    freqs = torch.fft.rfftfreq(256, dtype=torch.float64)[1:-1]
    x, y = freqs.log(), power.log()
    slope = float(((x - x.mean()) * (y - y.mean())).sum() / (x - x.mean()).pow(2).sum())
    assert slope == pytest.approx(-beta, abs=0.1)


def test_colored_plans_are_correlated_in_time_and_independent_across_action_dimensions():
    noise = plan_noise(2.0, 4000, 5, (5, 2), draw(1)).reshape(4000, 25, 2)
    steps = torch.corrcoef(torch.stack([noise[:, 0, 0], noise[:, 1, 0]]))[0, 1]
    dims = torch.corrcoef(torch.stack([noise[:, 0, 0], noise[:, 0, 1]]))[0, 1]
    assert steps > 0.8 and abs(dims) < 0.05
    white = plan_noise(0.0, 4000, 5, (5, 2), draw(1)).reshape(4000, 25, 2)
    assert abs(torch.corrcoef(torch.stack([white[:, 0, 0], white[:, 1, 0]]))[0, 1]) < 0.05


def test_the_best_plan_is_the_cheapest_candidate_scored_so_a_kept_elite_is_never_beaten():
    model = ToyModel()
    planner = LatentCEMPlanner(model, num_candidates=24, top_k=6, optim_steps=4, horizon=3, noise_beta=2.0,
                               keep_elites=0.5, plan_from="best")
    planner(task())
    scored = torch.cat(model.seen)
    costs = toy_cost(planner, scored)
    returned = toy_cost(planner, planner.plan[None])
    assert float(returned) == pytest.approx(float(costs.min()), abs=1e-7)
    assert planner.last_cost == pytest.approx(float(costs.min()), abs=1e-7)
    # the elites kept from iteration i are scored again in iteration i + 1's last places
    first = model.seen[0]
    elites = first[torch.topk(toy_cost(planner, first), 6, largest=False).indices[:3]]
    torch.testing.assert_close(model.seen[1][-3:], elites)


def test_shifted_elites_start_the_next_cycle_and_reset_forgets_them():
    model = ToyModel()
    planner = LatentCEMPlanner(model, num_candidates=20, top_k=4, optim_steps=2, horizon=3, keep_elites=0.5,
                               shift_elites=True)
    planner(task())
    last = model.seen[-1]
    kept = last[torch.topk(toy_cost(planner, last), 4, largest=False).indices[:2]]
    planner(task())
    shifted = torch.cat([kept[:, 1:], torch.zeros(2, 1, 5, 2)], 1)
    torch.testing.assert_close(model.seen[2][-2:], shifted)
    planner.reset()
    planner(task())
    assert not torch.allclose(model.seen[4][-2:], model.seen[3][-2:])  # fresh noise, no memory


def test_the_population_shrinks_by_the_decay_to_twice_the_elites():
    model = ToyModel()
    planner = LatentCEMPlanner(model, num_candidates=100, top_k=10, optim_steps=6, horizon=2, population_decay=1.5)
    planner(task())
    assert [len(s) for s in model.seen] == population_sizes(100, 10, 6, 1.5) == [100, 67, 44, 30, 20, 20]


def two_episodes(cfg):
    """Two episodes' encoded contexts ``(2, 2, ...)``, executed blocks and goals, drawn from torch's generator."""
    z_v, z_p = torch.randn(2, 2, cfg.visual_dim), torch.randn(2, 2, cfg.proprio_dim)
    past, goal_v, goal_p = torch.rand(2, 1, 5, 2) * 2 - 1, torch.randn(2, cfg.visual_dim), torch.randn(2, cfg.proprio_dim)
    return z_v, z_p, past, goal_v, goal_p


def assert_episodes_together_plan_as_each_alone(wm, kw, cycles):
    """Two episodes planned in one call for ``cycles`` cycles plan what each planned alone plans."""
    z_v, z_p, past, goal_v, goal_p = two_episodes(wm.config)
    together = LatentCEMPlanner(wm, **kw)
    together.reset(seeds=[5, 6])
    plans = [together.optimize_episodes(z_v, z_p, past, goal_v, goal_p, torch.arange(2)) for _ in range(cycles)]
    for i, seed in enumerate([5, 6]):
        alone = LatentCEMPlanner(wm, **kw)
        alone.reset(seed=seed)
        for cycle in range(cycles):  # a second cycle starts from the shifted elites of the first
            plan = alone.optimize(z_v[i : i + 1], z_p[i : i + 1], past[i], goal_v[i : i + 1], goal_p[i : i + 1])
            torch.testing.assert_close(plans[cycle][i], plan, atol=1e-5, rtol=0)


def test_episodes_planned_together_with_icem_plan_as_each_alone():
    torch.manual_seed(0)
    wm = JEPAWorldModel("tiny").eval()
    assert_episodes_together_plan_as_each_alone(wm, dict(num_candidates=16, top_k=4, optim_steps=3, horizon=3, **ICEM), 2)


@pytest.mark.parametrize("setting, message", [
    ({"noise_beta": -1.0}, "noise_beta must be a finite number >= 0"),
    ({"noise_beta": math.inf}, "noise_beta must be a finite number >= 0"),
    ({"keep_elites": 1.5}, "keep_elites is the fraction of the top_k elites carried to the next iteration"),
    ({"keep_elites": -0.1}, "keep_elites is the fraction"),
    ({"shift_elites": True}, "shift_elites carries the kept elites into the next cycle: it needs keep_elites > 0"),
    ({"plan_from": "median"}, "plan_from must be one of ('mean', 'best')"),
    ({"population_decay": 0.8}, "population_decay must be a finite number >= 1"),
    ({"rest_weight": -0.5}, "rest_weight must be a finite number >= 0 (1: the paper's cost), got -0.5"),
    ({"rest_weight": math.nan}, "rest_weight must be a finite number >= 0"),
    ({"rest_weight": 0.0}, "rest_weight weighs z_v outside its object block, and this model's latent has none "
                           "(its config has object_dims = 0)"),
    ({"object_weights": [1.0]}, "object_weights weighs the object block's features, and this model's latent has none"),
])
def test_bad_search_settings_are_refused_naming_the_setting(setting, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        LatentCEMPlanner(JEPAWorldModel("tiny"), **setting)


def test_the_grids_planning_settings_may_set_a_stronger_search():
    arm = make_arm("frozen", JEPAWorldModel("tiny"))
    policy = build_policy(arm, EVAL_PRESETS["smoke"], seed=0, planning={"cost": "all"})
    assert (policy.planner.num_candidates, policy.planner.optim_steps) == (16, 2)
    from dataclasses import replace

    settings = replace(EVAL_PRESETS["smoke"], planning=(("num_candidates", 30), ("optim_steps", 4), ("noise_beta", 2.0)))
    policy = build_policy(arm, settings, seed=0, planning={"cost": "all"})
    assert (policy.planner.num_candidates, policy.planner.optim_steps, policy.planner.noise_beta) == (30, 4, 2.0)
    assert policy.planner.top_k == 4 and policy.planner.cost == "all"


def test_a_planners_settings_build_it_again_with_every_option():
    """``settings()`` covers every constructor argument but the model and the seed, so a copy on
    another model (the batched player's) plans as the original was asked to."""
    import inspect

    wm = JEPAWorldModel(WorldModelConfig.preset("tiny", object_dims=2))
    changed = dict(num_candidates=40, top_k=5, optim_steps=3, horizon=4, cost="staged", proprio_weight=2.0,
                   rest_weight=0.25, object_weights=[1.0, 0.0], terminal_cycles=2, warm_start=False, noise_beta=1.5,
                   keep_elites=0.4, shift_elites=True,
                   population_decay=1.25, plan_from="best", ensemble=[copy.deepcopy(wm)], disagreement_weight=0.5,
                   autocast_dtype=torch.bfloat16, compile=True,
                   action_key="act", pixels_key="px", proprio_key="pp", goal_pixels_key="gpx",
                   goal_proprio_key="gpp", context_key="ctx")
    assert set(changed) == set(inspect.signature(LatentCEMPlanner).parameters) - {"model", "seed"}
    assert LatentCEMPlanner(wm, **LatentCEMPlanner(wm, **changed).settings()).settings() == changed


@pytest.mark.parametrize("preset, frame", [("tiny", (32,)), ("tiny-cube", (5, 32))])
def test_rest_weight_prices_the_object_block_alone_at_zero_and_is_the_papers_cost_at_one(preset, frame):
    """A one-token model's block is its last features; a patch model's, its object token's last
    ones. At 0 the cost is the block's squared error over all of z_v's features (its own price
    unchanged); at 1 the paper's cost bit for bit; between, the rest at that weight."""
    wm = JEPAWorldModel.for_config(WorldModelConfig.preset(preset, object_dims=3, visual_dim=32)).eval()
    g = torch.Generator().manual_seed(0)
    pred, goal = torch.randn(6, 5, *frame, generator=g), torch.randn(*frame, generator=g)
    d = (pred - goal.unsqueeze(0).unsqueeze(1)).pow(2)[:, -1]  # the terminal step's
    block = d[..., -1, -3:] if len(frame) > 1 else d[..., -3:]
    plain = LatentCEMPlanner(wm, cost="terminal")
    torch.testing.assert_close(plain.rollout_cost(pred, None, goal[None], None), d.flatten(1).mean(-1), rtol=0, atol=0)
    torch.testing.assert_close(LatentCEMPlanner(wm, cost="terminal", rest_weight=1.0).rollout_cost(pred, None, goal[None], None),
                               plain.rollout_cost(pred, None, goal[None], None), rtol=0, atol=0)
    alone = LatentCEMPlanner(wm, cost="terminal", rest_weight=0.0).rollout_cost(pred, None, goal[None], None)
    torch.testing.assert_close(alone, block.sum(-1) / d[0].numel())
    half = LatentCEMPlanner(wm, cost="terminal", rest_weight=0.5).rollout_cost(pred, None, goal[None], None)
    rest = d.flatten(1).sum(-1) - block.sum(-1)
    torch.testing.assert_close(half, (block.sum(-1) + 0.5 * rest) / d[0].numel())


@pytest.mark.parametrize("preset, frame", [("tiny", (32,)), ("tiny-cube", (5, 32))])
def test_object_weights_price_the_blocks_features_in_grounded_units(preset, frame):
    """Each block feature's squared error divided by its scale squared, times its weight: the
    error ``object_block`` reads; a weight of 0 leaves a feature unpriced."""
    cfg = WorldModelConfig.preset(preset, object_dims=3, visual_dim=32, object_scale=(2.0, 4.0, 5.0))
    wm = JEPAWorldModel.for_config(cfg).eval()
    g = torch.Generator().manual_seed(0)
    pred, goal = torch.randn(6, 5, *frame, generator=g), torch.randn(*frame, generator=g)
    d = (pred - goal.unsqueeze(0).unsqueeze(1)).pow(2)[:, -1]
    block = d[..., -1, -3:] if len(frame) > 1 else d[..., -3:]
    planner = LatentCEMPlanner(wm, cost="terminal", rest_weight=0.0, object_weights=[1.0, 0.0, 2.0])
    got = planner.rollout_cost(pred, None, goal[None], None)
    torch.testing.assert_close(got, (block[:, 0] / 4.0 + 2.0 * block[:, 2] / 25.0) / d[0].numel())
    read = lambda v: wm.object_block(v)  # noqa: E731  (the grounded units)
    grounded = (read(pred[:, -1]) - read(goal)).pow(2)
    torch.testing.assert_close(got, (grounded[:, 0] + 2.0 * grounded[:, 2]) / d[0].numel())
    with_rest = LatentCEMPlanner(wm, cost="terminal", rest_weight=0.5, object_weights=[1.0, 0.0, 2.0])
    rest = d.flatten(1).sum(-1) - block.sum(-1)
    torch.testing.assert_close(with_rest.rollout_cost(pred, None, goal[None], None), got + 0.5 * rest / d[0].numel())
    for bad, message in (([1.0, 1.0], r"one weight per feature of the object block \(3\), got \[1.0, 1.0\]"),
                         ("abc", "one weight per feature"), ([1.0, -1.0, 0.0], "finite numbers >= 0"),
                         ([1.0, math.nan, 0.0], "finite numbers >= 0")):
        with pytest.raises(ValueError, match=message):
            LatentCEMPlanner(wm, object_weights=bad)


def other_predictor(wm, seed=1):
    """A copy of ``wm`` (its encoders) with a fresh predictor: what a fine-tune on ``wm``'s frozen latents is."""
    member = copy.deepcopy(wm)
    torch.manual_seed(seed)
    fresh = JEPAWorldModel(wm.config)
    member.predictor.load_state_dict(fresh.predictor.state_dict())
    return member.eval()


def test_an_ensemble_of_the_models_copies_plans_what_the_model_plans():
    wm = JEPAWorldModel("tiny").eval()
    kw = dict(num_candidates=16, top_k=4, optim_steps=3, horizon=3, **ICEM)
    torch.manual_seed(0)
    z_v, z_p, past, goal_v, goal_p = two_episodes(wm.config)
    plans = {}
    for name, extra in [("alone", {}), ("copies", {"ensemble": [copy.deepcopy(wm), copy.deepcopy(wm)]}),
                        ("copies, priced", {"ensemble": [copy.deepcopy(wm)], "disagreement_weight": 3.0})]:
        planner = LatentCEMPlanner(wm, **kw, **extra)
        planner.reset(seeds=[5, 6])
        plans[name] = planner.optimize_episodes(z_v, z_p, past, goal_v, goal_p, torch.arange(2))
    torch.testing.assert_close(plans["copies"], plans["alone"], atol=1e-6, rtol=0)  # the same costs, so the same search
    torch.testing.assert_close(plans["copies, priced"], plans["alone"], atol=1e-6, rtol=0)  # copies never disagree


def test_an_ensembles_cost_is_its_members_mean_cost_plus_their_priced_disagreement():
    wm = JEPAWorldModel("tiny").eval()
    members = [other_predictor(wm, 1), other_predictor(wm, 2)]
    frame = torch.zeros(16, 16, 3, dtype=torch.uint8)
    td = TensorDict(pixels=frame, proprio=torch.zeros(4), goal_pixels=frame + 40, goal_proprio=torch.ones(4))
    actions = torch.rand(6, 5, 5, 2) * 2 - 1
    alone = [LatentCEMPlanner(m, cost="all") for m in [wm, *members]]
    costs = torch.stack([p.sequence_cost(td, actions) for p in alone])
    preds = torch.stack([p.predict_sequences(td, actions)[0] for p in alone])  # (3, 6, H, Dv)
    weights = alone[0].step_weights()
    disagreement = (preds.var(0, unbiased=False).mean(-1) * weights).sum(-1)
    assert disagreement.min() > 0
    for w in (0.0, 2.5):
        planner = LatentCEMPlanner(wm, cost="all", ensemble=members, disagreement_weight=w)
        torch.testing.assert_close(planner.sequence_cost(td, actions), costs.mean(0) + w * disagreement)
    # episodes planned together with an ensemble plan as each alone
    kw = dict(num_candidates=16, top_k=4, optim_steps=2, horizon=3, ensemble=members, disagreement_weight=1.0, **ICEM)
    assert_episodes_together_plan_as_each_alone(wm, kw, 2)


def test_ensemble_members_load_from_checkpoints_and_must_share_the_models_encoder(tmp_path):
    wm = JEPAWorldModel("tiny").eval()
    other_predictor(wm).save(tmp_path / "member")
    planner = LatentCEMPlanner(wm, ensemble=[str(tmp_path / "member")], disagreement_weight=1.0)
    assert planner.settings()["ensemble"] == [str(tmp_path / "member")]  # a record names the members it planned with
    assert len(LatentCEMPlanner(wm, **planner.settings()).ensemble) == 1
    with pytest.raises(ValueError, match="its image encoder differs from the model's"):
        LatentCEMPlanner(wm, ensemble=[JEPAWorldModel("tiny")])
    with pytest.raises(ValueError, match="ensemble member 0 has another config than the model"):
        LatentCEMPlanner(wm, ensemble=[JEPAWorldModel(WorldModelConfig.preset("tiny", object_dims=2))])
    with pytest.raises(ValueError, match="disagreement_weight prices an ensemble's disagreement"):
        LatentCEMPlanner(wm, disagreement_weight=1.0)
    with pytest.raises(ValueError, match="disagreement_weight must be a finite number >= 0"):
        LatentCEMPlanner(wm, ensemble=[copy.deepcopy(wm)], disagreement_weight=-1.0)
    with pytest.raises(ValueError, match="put it in a list"):
        LatentCEMPlanner(wm, ensemble=str(tmp_path / "member"))
    with pytest.raises(ValueError, match="a world model or a checkpoint directory, got int"):
        LatentCEMPlanner(wm, ensemble=[3])
