import math
import pytest
import torch
from tensordict import TensorDict

from sandwich_rl import ARM_SPECS, ARMS, JEPAWorldModel, TestTimeAdapter, make_arm


def obs(cfg, g):
    s = cfg.image_size
    return TensorDict(
        {"pixels": torch.randint(0, 256, (s, s, 3), dtype=torch.uint8, generator=g),
         "proprio": torch.randn(4, generator=g)}, []
    )


def run_steps(adapter, cfg, n=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    o = obs(cfg, g)
    losses = []
    for _ in range(n):
        nxt = obs(cfg, g)
        adapter.observe(o, torch.rand(5, 2, generator=g) * 2 - 1, nxt)
        losses.append(adapter.step())
        o = nxt
    return losses


@pytest.fixture
def wm():
    return JEPAWorldModel("tiny").eval()


def snapshot(module):
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def test_sandwich_at_init_predicts_what_the_frozen_model_predicts(wm):
    arm = make_arm("sandwich", wm)
    td = TensorDict({
        "pixels": torch.randint(0, 256, (4, 3, 16, 16, 3), dtype=torch.uint8),
        "proprio": torch.randn(4, 3, 4), "action": torch.rand(4, 3, 5, 2)}, [4, 3])
    ref, out = wm(td.clone()), arm.model(td.clone())
    diff_v = ref["pred_z_v"] - out["pred_z_v"]
    # Residual MLPs start at N(0, (1e-4)^2): ~4e-4 rms per feature, ~2e-3 at the worst of 4.6k.
    assert diff_v.pow(2).mean().sqrt() < 1e-3 and diff_v.abs().max() < 3e-3
    assert (ref["pred_z_p"] - out["pred_z_p"]).abs().max() < 1e-3
    with torch.no_grad():
        z_v, z_p = wm.encode_obs(td["pixels"], td["proprio"])
        za = wm.encode_action_raw(torch.rand(4, 5, 5, 2))
        rv, _ = wm.rollout(z_v, z_p, za, horizon=3)
        z_v2, z_p2 = arm.model.encode_obs(td["pixels"], td["proprio"])
        av, _ = arm.model.rollout(z_v2, z_p2, za, horizon=3)
    assert (rv - av).pow(2).mean().sqrt() < 1e-3


@pytest.mark.parametrize("name", [a for a in ARMS if a != "frozen"])
def test_adaptation_moves_only_the_arms_parameters(wm, name):
    before = snapshot(wm)
    arm = make_arm(name, wm)
    trainable = {id(p) for p in arm.parameters()}
    others = {n: p.detach().clone() for n, p in arm.model.named_parameters() if id(p) not in trainable}
    mine = [p.detach().clone() for p in arm.parameters()]
    adapter = TestTimeAdapter(arm)
    losses = run_steps(adapter, wm.config)
    assert all(torch.isfinite(torch.tensor(losses)))
    after = snapshot(wm)
    assert all(torch.equal(before[k], after[k]) for k in before), "the caller's world model changed"
    for n, p in arm.model.named_parameters():
        if id(p) not in trainable:
            assert torch.equal(p, others[n]), f"{n} is not the arm's but moved"
    assert any(not torch.equal(p, m) for p, m in zip(arm.parameters(), mine)), "nothing was adapted"


@pytest.mark.parametrize("name", ["sandwich", "predfirst", "lora"])
def test_episode_reset_restores_exact_initial_parameters(wm, name):
    arm = make_arm(name, wm)
    initial = [p.detach().clone() for p in arm.parameters()]
    adapter = TestTimeAdapter(arm)
    run_steps(adapter, wm.config)
    adapter.reset()
    assert all(torch.equal(p, q) for p, q in zip(arm.parameters(), initial))
    assert adapter.optimizer is None and len(adapter.buffer) == 0
    # An episode after the reset is the same as the first one.
    first = run_steps(adapter, wm.config)
    adapter.reset()
    second = run_steps(adapter, wm.config)
    assert first == second


def test_reset_never_keeps_parameters(wm):
    arm = make_arm("sandwich", wm)
    adapter = TestTimeAdapter(arm, reset="never")
    run_steps(adapter, wm.config)
    moved = [p.detach().clone() for p in arm.parameters()]
    adapter.reset()
    assert all(torch.equal(p, q) for p, q in zip(arm.parameters(), moved))
    assert len(adapter.buffer) == 0


def test_adaptation_lowers_the_loss_on_a_repeated_transition(wm):
    arm = make_arm("sandwich", wm)
    adapter = TestTimeAdapter(arm)
    g = torch.Generator().manual_seed(1)
    o, nxt, a = obs(wm.config, g), obs(wm.config, g), torch.zeros(5, 2)
    adapter.observe(o, a, nxt)
    losses = [adapter.step() for _ in range(30)]
    assert losses[-1] < 0.5 * losses[0]


def test_non_finite_loss_skips_the_step_and_is_counted(wm, caplog):
    arm = make_arm("sandwich", wm)
    adapter = TestTimeAdapter(arm)
    g = torch.Generator().manual_seed(0)
    bad = obs(wm.config, g)
    bad["proprio"][0] = float("nan")
    with pytest.raises(ValueError, match="next_obs\\['proprio'\\] holds 1 non-finite"):
        adapter.observe(obs(wm.config, g), torch.zeros(5, 2), bad)  # bad input is refused at the door
    # a non-finite loss from past the door (here a transition pushed around the check) is skipped
    adapter.buffer.add_transition(obs(wm.config, g), torch.zeros(5, 2), bad, episode=0, step=0)
    before = [p.detach().clone() for p in arm.parameters()]
    loss = adapter.step()
    assert loss != loss  # NaN
    assert adapter.skipped_steps == 1 and adapter.steps == 0
    assert all(torch.equal(p, q) for p, q in zip(arm.parameters(), before))
    assert "skipped" in caplog.text


def test_frozen_arm_reports_its_error_but_changes_nothing(wm):
    arm = make_arm("frozen", wm)
    assert arm.num_trainable == 0
    adapter = TestTimeAdapter(arm)
    before = snapshot(wm)
    losses = run_steps(adapter, wm.config)
    assert all(l > 0 for l in losses) and adapter.last_prediction_error > 0
    assert all(torch.equal(before[k], v) for k, v in snapshot(wm).items())


def test_unknown_arm_is_refused(wm):
    with pytest.raises(ValueError, match="unknown arm 'predmiddle'"):
        make_arm("predmiddle", wm)


@pytest.mark.parametrize("name", ARMS)
def test_each_arm_is_built_as_its_spec_says(wm, name):
    spec = ARM_SPECS[name]
    arm = make_arm(name, wm)
    assert arm.fresh_optimizer == spec.fresh_optimizer
    assert bool(arm.train_modules) == spec.train_mode
    assert [g["lr"] for g in arm.param_groups] == list(spec.lrs)[: len(arm.param_groups)]
    assert arm.adapts == (spec.kind != "frozen")


@pytest.mark.parametrize("name, schedule, adajepa", [
    ("sandwich", None, False), ("sandwich-adajepa", None, True),
    ("sandwich", "adajepa", True), ("sandwich", "episode", False), ("sandwich-no-in", "adajepa", True),
    ("sandwich-adajepa", "episode", True),  # pinned to AdaJEPA's loop whatever the schedule
])
def test_the_update_schedule_sets_a_fresh_adam_per_step_and_dropout_on(wm, name, schedule, adajepa):
    """AdaJEPA's schedule (the paper's): a new Adam per step, predictor in train mode; "episode":
    one Adam per episode, eval mode. The same residuals either way."""
    assert make_arm(name, wm, update_schedule=schedule).num_trainable == make_arm(name, wm).num_trainable
    assert make_arm(name, wm, update_schedule=schedule).update_schedule == ("adajepa" if adajepa else "episode")
    modes = []
    hook = wm.predictor.register_forward_pre_hook(lambda m, _: modes.append(m.training))
    try:
        for _ in (0,):
            adapter = TestTimeAdapter(make_arm(name, wm, update_schedule=schedule))
            optimizers = []  # the objects themselves: a freed one's id can be reused
            g = torch.Generator().manual_seed(0)
            o = obs(wm.config, g)
            for _ in range(3):
                nxt = obs(wm.config, g)
                adapter.observe(o, torch.rand(5, 2, generator=g) * 2 - 1, nxt)
                modes.clear()
                adapter.step()
                if not any(adapter.optimizer is seen for seen in optimizers):
                    optimizers.append(adapter.optimizer)
                o = nxt
            assert len(optimizers) == (3 if adajepa else 1)
            assert set(modes) == {adajepa}
    finally:
        hook.remove()
    assert not wm.predictor.training  # the step restores eval mode


def test_an_unknown_update_schedule_is_refused(wm):
    with pytest.raises(ValueError, match="update_schedule must be one of"):
        make_arm("sandwich", wm, update_schedule="paper")


def test_episodes_adapted_together_each_adapt_as_their_own_adapter_would(wm):
    """E episodes in one adapter (stacked copies, one Adam state each) against E sequential adapters:
    equal to float rounding (the stacked products round differently; Adam divides by small gradients)."""
    streams = []  # each episode's transitions, and episode 1 stops after two steps (it ended)
    for seed in range(3):
        g = torch.Generator().manual_seed(seed)
        o = obs(wm.config, g)
        steps = []
        for _ in range(4):
            nxt = obs(wm.config, g)
            steps.append((o, torch.rand(5, 2, generator=g) * 2 - 1, nxt))
            o = nxt
        streams.append(steps)
    together = TestTimeAdapter(make_arm("sandwich", wm), episodes=3)
    losses_together = {i: [] for i in range(3)}
    for t in range(4):
        rows = [0, 1, 2] if t < 2 else [0, 2]
        for i in rows:
            together.observe(*streams[i][t], episode=i)
        for i, loss in zip(rows, together.step_episodes(torch.tensor(rows))):
            losses_together[i] += [loss, together.last_prediction_errors[i]]
    for i in range(3):
        arm = make_arm("sandwich", wm)
        alone = TestTimeAdapter(arm)
        losses = []
        for o, a, nxt in streams[i][: 2 if i == 1 else 4]:
            alone.observe(o, a, nxt)
            losses += [alone.step(), alone.last_prediction_error]  # and each one's newest-frame error
        assert losses_together[i] == pytest.approx(losses, rel=1e-4)
        for name, p in together.stacked.episode_state(i).items():
            torch.testing.assert_close(p, dict(arm.model.residuals.named_parameters())[name].detach(), rtol=0, atol=2e-5)
    together.reset()  # every copy back to the arm's values, fresh Adam states
    fresh = dict(make_arm("sandwich", wm).model.residuals.named_parameters())
    for i in range(3):
        assert all(torch.equal(p, fresh[n].detach()) for n, p in together.stacked.episode_state(i).items())
    assert not together._episode_adam.steps.any()


def test_episodes_together_refuse_what_they_cannot_do(wm):
    with pytest.raises(RuntimeError, match="use step_episodes"):
        TestTimeAdapter(make_arm("sandwich", wm), episodes=2).step()
    with pytest.raises(ValueError, match="reset='episode'"):
        TestTimeAdapter(make_arm("sandwich", wm), reset="never", episodes=2)
    with pytest.raises(NotImplementedError, match="adapts the predictor itself"):
        TestTimeAdapter(make_arm("predlast", wm), episodes=2)


def test_a_sandwich_spec_keeps_the_residuals_its_flags_name():
    from sandwich_rl.arms import LINEAR_LR, MLP_LR, ArmSpec, _sandwich

    full = _sandwich("s", "S", "all four")
    assert full == ArmSpec("s", "S", "sandwich", "all four", (LINEAR_LR, MLP_LR), batchable=True,
                           ablation=False, options=(), follows_schedule=True)
    ablated = _sandwich("s-", "S-", "two", outputs=False, action=True)
    assert ablated.ablation and ablated.options == (("action", True), ("outputs", False))
    assert ablated.kind == "sandwich" and ablated.batchable and ablated.follows_schedule
    assert ARM_SPECS["sandwich-no-out"].options == (("outputs", False),)


@pytest.mark.parametrize("name", ["sandwich", "predfirst", "lora"])
def test_an_arms_state_dict_round_trips_its_trainable_parameters_only(wm, name):
    arm = make_arm(name, wm)
    with torch.no_grad():
        for i, p in enumerate(arm.parameters()):
            p.add_(0.01 * (i + 1))
    state = arm.state_dict()
    names = {n for n, p in arm.model.named_parameters() if any(p is q for q in arm.parameters())}
    assert set(state) == names and len(state) == len(arm.parameters())
    assert all(torch.equal(state[n], p) for n, p in arm.model.named_parameters() if n in names)
    saved = {n: v.clone() for n, v in state.items()}
    with torch.no_grad():
        for p in arm.parameters():
            p.zero_()
    assert all(torch.equal(state[n], saved[n]) for n in saved), "the state dict is a view of the parameters"
    arm.load_state_dict(saved)
    assert all(torch.equal(p, saved[n]) for n, p in arm.model.named_parameters() if n in names)


def test_loading_another_arms_state_is_refused_naming_keys_and_shapes(wm):
    arm = make_arm("sandwich", wm)
    state = arm.state_dict()
    first, *_ = sorted(state)
    with pytest.raises(ValueError, match=r"arm 'sandwich' parameters do not match: missing \['" + first.replace(".", r"\.")
                       + r"'\], unexpected \['extra'\]"):
        arm.load_state_dict({**{k: v for k, v in state.items() if k != first}, "extra": torch.zeros(1)})
    expected = str(tuple(state[first].shape)).replace("(", r"\(").replace(")", r"\)")
    with pytest.raises(ValueError, match=rf"{first}: expected shape {expected}, got \(3,\)"):
        arm.load_state_dict({**state, first: torch.zeros(3)})
    assert all(torch.equal(v, state[k]) for k, v in arm.state_dict().items()), "a refused load changed parameters"


def test_set_initial_state_is_what_reset_restores(wm):
    arm = make_arm("sandwich", wm)
    original = [p.detach().clone() for p in arm.parameters()]
    with torch.no_grad():
        for p in arm.parameters():
            p.add_(1.0)
    moved = [p.detach().clone() for p in arm.parameters()]
    arm.set_initial_state()
    with torch.no_grad():
        for p in arm.parameters():
            p.mul_(0.0)
    arm.reset()
    assert all(torch.equal(p, m) for p, m in zip(arm.parameters(), moved))
    assert not any(torch.equal(p, o) for p, o in zip(arm.parameters(), original))


def trainable(arm):
    return {id(p) for p in arm.parameters()}


def ids(*modules):
    return {id(p) for m in modules for p in m.parameters()}


def test_each_arm_adapts_exactly_the_parameters_its_description_names():
    from sandwich_rl import WorldModelConfig
    from sandwich_rl.arms import LoRALinear

    wm = JEPAWorldModel(WorldModelConfig.preset("tiny", depth=3)).eval()  # first, middle and last blocks differ
    wm.checkpoint_hash = "0123abcd"
    for name, expected in {
        "predlast": lambda m: ids(m.predictor.blocks[-1], m.predictor.norm, m.image_encoder.head),
        "predfirst": lambda m: ids(m.predictor.blocks[0], m.image_encoder.head),
        "sandwich": lambda m: ids(m.residuals),
        "lora": lambda m: {id(p) for mod in m.modules() if isinstance(mod, LoRALinear) for p in (mod.lora_a, mod.lora_b)},
    }.items():
        arm = make_arm(name, wm)
        assert trainable(arm) == expected(arm.model), name
        for p in arm.model.parameters():  # the rest of the model stays frozen: no gradients computed for it
            assert p.requires_grad == (id(p) in trainable(arm)), name
        assert arm.name == name and arm.model.checkpoint_hash == "0123abcd"
    assert make_arm("frozen", wm).name == "frozen"
    assert not any(p.requires_grad for p in wm.parameters()), "the caller's model is left trainable"


def test_lora_wraps_every_linear_of_the_predictor_and_the_encoder_head():
    from sandwich_rl.arms import LORA_ALPHA, LORA_RANK, LoRALinear

    wm = JEPAWorldModel("tiny").eval()
    linears = sum(isinstance(m, torch.nn.Linear) for part in (wm.predictor, wm.image_encoder.head) for m in part.modules())
    arm = make_arm("lora", wm)
    loras = [m for part in (arm.model.predictor, arm.model.image_encoder.head) for m in part.modules()
             if isinstance(m, LoRALinear)]
    assert len(loras) == linears and arm.num_trainable == sum(m.lora_a.numel() + m.lora_b.numel() for m in loras)
    layer = loras[0]
    assert not layer.base.weight.requires_grad and layer.scale == LORA_ALPHA / LORA_RANK
    bound = 1 / layer.base.in_features ** 0.5  # kaiming_uniform with a = sqrt(5): U(-1/sqrt(fan_in), 1/sqrt(fan_in))
    assert 0.95 * bound < float(layer.lora_a.detach().abs().max()) <= bound
    with torch.no_grad():
        layer.lora_b.normal_()
    x = torch.randn(3, layer.base.in_features)
    torch.testing.assert_close(layer(x), layer.base(x) + layer.scale * (x @ layer.lora_a.t() @ layer.lora_b.t()))


def test_a_sandwich_arm_sizes_its_residuals_from_the_model_and_keeps_its_ablation():
    from sandwich_rl import WorldModelConfig

    wm = JEPAWorldModel("tiny").eval()
    cfg = wm.config
    res = make_arm("sandwich", wm).model.residuals
    assert (res.r_a.in_features, res.r_a.out_features) == (cfg.action_dim + cfg.proprio_dim, cfg.action_dim)
    assert res.r_v_in.fc1.in_features == cfg.visual_dim and res.r_p_out.in_features == cfg.proprio_dim
    blind = make_arm("sandwich", JEPAWorldModel(WorldModelConfig.preset("tiny", proprio_in=0)).eval()).model.residuals
    assert blind.r_a.in_features == cfg.action_dim and blind.r_p_out is None
    ablated = make_arm("sandwich-no-out", wm).model.residuals
    assert ablated.r_v_out is None and ablated.r_p_out is None and ablated.r_v_in is not None


def test_the_default_init_seed_is_zero_and_another_seed_draws_other_values(wm):
    default, zero, one = (make_arm("sandwich", wm, **kw).parameters() for kw in ({}, {"init_seed": 0}, {"init_seed": 1}))
    assert all(torch.equal(a, b) for a, b in zip(default, zero))
    assert not all(torch.equal(a, b) for a, b in zip(default, one))


def test_the_adapter_numbers_its_transitions_by_episode_and_step(wm):
    adapter = TestTimeAdapter(make_arm("sandwich", wm))
    g = torch.Generator().manual_seed(0)

    def play(n):
        o = obs(wm.config, g)
        for _ in range(n):
            nxt = obs(wm.config, g)
            adapter.observe(o, torch.zeros(5, 2), nxt)
            o = nxt
        t = adapter.buffer.transitions()
        return t["episode"].tolist(), t["step"].tolist()

    assert play(3) == ([0, 0, 0], [0, 1, 2])
    for episode in (1, 2):
        adapter.reset()
        assert play(2) == ([episode] * 2, [0, 1])


def test_skipped_steps_are_counted_per_episode_and_logged_with_their_reason(wm, caplog):
    adapter = TestTimeAdapter(make_arm("sandwich", wm))
    g = torch.Generator().manual_seed(0)
    bad = obs(wm.config, g)
    bad["proprio"][0] = float("nan")
    for step in range(2):  # two non-finite losses (the transitions pushed past observe's check)
        adapter.buffer.add_transition(obs(wm.config, g), torch.zeros(5, 2), bad, episode=0, step=step)
        assert math.isnan(adapter.step())
    assert adapter.skipped_steps == 2 and adapter.episode_skips == [2]
    assert "adaptation step skipped (non-finite loss or gradient (loss nan)); 2 skipped so far" in caplog.text
    adapter.reset()
    assert adapter.episode_skips == [0] and adapter.skipped_steps == 2  # per episode, and in all
    assert math.isnan(adapter.last_prediction_error) and all(math.isnan(e) for e in adapter.last_prediction_errors)
