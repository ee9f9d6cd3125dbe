"""The adaptation loss and its guard, function by function (the adapter's loop: test_arms.py, test_policy.py)."""
import logging
import math

import pytest
import torch
from tensordict import TensorDict

from sandwich_rl import AdaptationBuffer, JEPAWorldModel, TestTimeAdapter, WorldModelConfig, make_arm
from sandwich_rl.adapter import encode_frames, finite_backward, latent_prediction_errors


def test_a_finite_loss_with_a_non_finite_gradient_is_not_stepped():
    w = torch.zeros(3, requires_grad=True)
    ok = finite_backward(w.sqrt().sum(), [w])  # sqrt(0) = 0, its derivative infinite
    assert ok.dim() == 0 and not bool(ok)
    v = torch.ones(3, requires_grad=True)
    assert bool(finite_backward(v.sqrt().sum(), [v])) and torch.equal(v.grad, torch.full((3,), 0.5))


def test_per_episode_losses_are_judged_per_episode():
    """Stacked parameters: row ``i`` belongs to loss ``i``; one episode's infinite gradient or NaN
    loss stops that episode's step only; the others' gradients are theirs alone."""
    p = torch.tensor([[1.0, 4.0], [0.0, 1.0], [1.0, 1.0]], requires_grad=True)  # row 1 has sqrt'(0)
    ok = finite_backward(p.sqrt().sum(1), [p], torch.arange(3))
    assert ok.tolist() == [True, False, True]
    torch.testing.assert_close(p.grad[[0, 2]], torch.tensor([[0.5, 0.25], [0.5, 0.5]]))
    q = torch.ones(2, 2, requires_grad=True)
    losses = (q * torch.tensor([[1.0], [math.nan]])).sum(1)
    assert finite_backward(losses, [q], torch.arange(2)).tolist() == [True, False]
    torch.testing.assert_close(q.grad[0], torch.ones(2))  # the other episode's gradient is its own


def frames_of(wm, n, g):
    s = wm.config.image_size
    return TensorDict({"pixels": torch.randint(0, 256, (n, s, s, 3), dtype=torch.uint8, generator=g),
                       "proprio": torch.randn(n, 4, generator=g), "action": torch.rand(n, 5, 2, generator=g) * 2 - 1}, [n])


def observe(adapter, frames, t, episode=0):
    """Pushes the transition from frame ``t`` to ``t + 1`` (with block ``t``) of ``frames_of``."""
    adapter.observe(frames[t].exclude("action"), frames["action"][t], frames[t + 1].exclude("action"), episode=episode)


def test_frames_encoded_beforehand_give_the_latents_of_their_pixels():
    torch.manual_seed(0)
    wm = JEPAWorldModel("tiny").eval()
    frames = frames_of(wm, 4, torch.Generator().manual_seed(0))
    want_v, want_p = encode_frames(wm, frames)
    encoded = frames.exclude("pixels").set("z_v", wm.image_encoder(frames["pixels"]))
    got_v, got_p = encode_frames(wm, encoded)
    torch.testing.assert_close(got_v, want_v)
    torch.testing.assert_close(got_p, want_p)


def test_a_masked_window_position_at_the_last_frame_has_no_target_and_counts_for_nothing():
    """Padding positions may point at the last frame (it has no next one): their target is
    clamped into the frames, the valid positions' errors are unchanged."""
    torch.manual_seed(0)
    wm = JEPAWorldModel("tiny").eval()
    frames = frames_of(wm, 3, torch.Generator().manual_seed(1))
    valid = TensorDict({"index": torch.tensor([[0, 1, 0]]), "mask": torch.tensor([[True, True, False]])}, [1, 3])
    padded = TensorDict({"index": torch.tensor([[0, 1, 2]]), "mask": torch.tensor([[True, True, False]])}, [1, 3])
    with torch.no_grad():
        a, b = latent_prediction_errors(wm, frames, valid), latent_prediction_errors(wm, frames, padded)
    torch.testing.assert_close(a[:, :2], b[:, :2])
    assert torch.isfinite(b).all()


def test_targets_carry_gradient_only_when_not_detached():
    """End-to-end pretraining trains the encoder through the targets too; adaptation does not."""
    torch.manual_seed(0)
    wm = JEPAWorldModel("tiny")
    frames = frames_of(wm, 3, torch.Generator().manual_seed(2))
    windows = TensorDict({"index": torch.tensor([[0, 1, 0]]), "mask": torch.tensor([[True, True, False]])}, [1, 3])
    grads = {}
    for detach in (True, False):
        wm.zero_grad(set_to_none=True)
        latent_prediction_errors(wm, frames, windows, detach_targets=detach)[:, :2].sum().backward()
        grads[detach] = torch.cat([p.grad.flatten() for p in wm.image_encoder.parameters()])
    assert not torch.allclose(grads[True], grads[False])


def test_a_skipped_step_logs_its_reason_and_count(caplog):
    adapter = TestTimeAdapter(make_arm("sandwich", JEPAWorldModel("tiny").eval()))
    with caplog.at_level(logging.WARNING, logger="sandwich_rl.adapter"):
        assert math.isnan(adapter._skip(0, "why"))
    assert caplog.messages == ["adaptation step skipped (why); 1 skipped so far"]


def test_a_parameter_without_gradient_is_skipped_and_every_other_one_is_checked():
    unused, bad, fine = (torch.ones(2, requires_grad=True) for _ in range(3))
    bad.data.zero_()
    loss = bad.sqrt().sum() + fine.sum()  # finite; bad's gradient is infinite, fine's is not
    assert not bool(finite_backward(loss, [unused, bad, fine]))
    assert unused.grad is None


def reference_errors(wm, frames, windows):
    """The loss by its definition: at each window position, the squared error of the predicted
    next latents against the encoded next frame, averaged over the visual and proprio features."""
    z_v, z_p = wm.encode_obs(frames["pixels"], frames.get("proprio", None))
    errors = torch.zeros(windows.batch_size)
    for w in range(windows.batch_size[0]):
        idx = windows["index"][w]
        z_a = wm.encode_action_raw(frames["action"][idx])[None]
        pred_v, pred_p = wm.predict(z_v[idx][None], z_p[idx][None] if z_p is not None else None, z_a)
        for k in range(windows.batch_size[1]):
            t = min(int(idx[k]) + 1, len(z_v) - 1)
            sq, n = (pred_v[0, k] - z_v[t]).pow(2).sum(), z_v[t].numel()
            if z_p is not None:
                sq, n = sq + (pred_p[0, k] - z_p[t]).pow(2).sum(), n + z_p[t].numel()
            errors[w, k] = sq / n
    return errors, (z_v, z_p)


@pytest.mark.parametrize("proprio", [True, False])
def test_the_prediction_errors_are_the_mean_squared_latent_error_of_each_position(proprio):
    torch.manual_seed(0)
    wm = JEPAWorldModel(WorldModelConfig.preset("tiny", proprio_in=4 if proprio else 0)).eval()
    frames = frames_of(wm, 5, torch.Generator().manual_seed(3))
    if not proprio:
        frames = frames.exclude("proprio")
    windows = TensorDict({"index": torch.tensor([[0, 1, 2], [1, 2, 3]]), "mask": torch.ones(2, 3, dtype=torch.bool)}, [2, 3])
    with torch.no_grad():
        errors, (z_v, z_p) = latent_prediction_errors(wm, frames, windows, return_latents=True)
        want, (want_v, want_p) = reference_errors(wm, frames, windows)
    torch.testing.assert_close(errors, want)
    torch.testing.assert_close(z_v, want_v)
    assert (z_p is None) == (not proprio)
    assert torch.is_tensor(latent_prediction_errors(wm, frames, windows))  # without the latents: the errors alone


def test_the_last_prediction_error_is_the_newest_frames_from_its_full_context():
    torch.manual_seed(0)
    wm = JEPAWorldModel("tiny").eval()
    adapter = TestTimeAdapter(make_arm("frozen", wm))
    g = torch.Generator().manual_seed(4)
    frames = frames_of(wm, 5, g)
    for t in range(4):
        observe(adapter, frames, t)
        adapter.step()
    # the newest frame (4) predicted from the model's three frames before it and the blocks after them
    windows = TensorDict({"index": torch.tensor([[1, 2, 3]]), "mask": torch.ones(1, 3, dtype=torch.bool)}, [1, 3])
    with torch.no_grad():
        want = reference_errors(wm, frames, windows)[0][0, 2]
    assert adapter.last_prediction_error == pytest.approx(float(want), rel=1e-5)
    assert adapter.last_prediction_errors == [adapter.last_prediction_error]


@pytest.mark.parametrize("kwargs, error, message", [
    (dict(reset="sometimes"), ValueError, "reset must be 'episode' or 'never', got 'sometimes'"),
    (dict(episodes=0), ValueError, "episodes must be at least 1, got 0"),
    (dict(episodes=2, reset="never"), ValueError,
     "episodes adapted together start from the arm's values: they need reset='episode'"),
    (dict(episodes=2, buffer=AdaptationBuffer()), ValueError,
     "episodes adapted together each get their own buffer: do not pass one"),
])
def test_adapter_settings_that_cannot_work_are_refused_with_their_reason(kwargs, error, message):
    with pytest.raises(error) as info:
        TestTimeAdapter(make_arm("sandwich", JEPAWorldModel("tiny").eval()), **kwargs)
    assert str(info.value) == message


def test_one_episode_uses_the_buffer_given_and_several_get_one_each_of_the_models_history():
    wm = JEPAWorldModel(WorldModelConfig.preset("tiny", history=2)).eval()
    mine = AdaptationBuffer(history=2)
    adapter = TestTimeAdapter(make_arm("sandwich", wm), buffer=mine)
    assert adapter.buffer is mine and adapter.buffers == [mine] and math.isnan(adapter.last_prediction_error)
    together = TestTimeAdapter(make_arm("sandwich", wm), episodes=2)
    assert len(together.buffers) == 2 and together.buffers[0] is not together.buffers[1]
    assert [b.history for b in together.buffers] == [2, 2]
    assert TestTimeAdapter(make_arm("sandwich", wm)).buffer.history == 2


def test_stepping_without_transitions_or_with_unequal_ones_says_why():
    wm = JEPAWorldModel("tiny").eval()
    with pytest.raises(RuntimeError) as info:
        TestTimeAdapter(make_arm("sandwich", wm)).step()
    assert str(info.value) == "nothing to adapt on: observe() a transition first"
    together = TestTimeAdapter(make_arm("sandwich", wm), episodes=2)
    frames = frames_of(wm, 3, torch.Generator().manual_seed(5))
    observe(together, frames, 0, episode=0)
    observe(together, frames, 1, episode=0)
    observe(together, frames, 0, episode=1)
    with pytest.raises(ValueError) as info:
        together.step_episodes(torch.tensor([0, 1]))
    assert str(info.value) == "episodes adapted together must hold as many transitions each"


def test_measuring_only_keeps_the_modules_mode_and_builds_no_graph():
    """``update=False``: the error is computed in the arm's eval mode, without gradients (an arm
    that trains in train mode: AdaJEPA's predictor)."""
    wm = JEPAWorldModel("tiny").eval()
    arm = make_arm("predlast", wm)
    assert arm.train_modules
    seen = []
    hooks = [m.register_forward_pre_hook(lambda m, _: seen.append((m.training, torch.is_grad_enabled())))
             for m in arm.train_modules]
    frames = frames_of(wm, 2, torch.Generator().manual_seed(6))
    for update in (False, True):
        adapter = TestTimeAdapter(arm, update=update)
        observe(adapter, frames, 0)
        seen.clear()
        adapter.step()
        assert seen and set(seen) == {(update, update)}
    for h in hooks:
        h.remove()


def test_one_episodes_non_finite_gradient_skips_only_its_step():
    """Episodes adapted together: a finite loss whose gradient is infinite in episode 1's copy of
    the residuals (injected by a hook) skips that episode's step and takes episode 0's."""
    torch.manual_seed(0)
    wm = JEPAWorldModel("tiny").eval()
    together = TestTimeAdapter(make_arm("sandwich", wm), episodes=2)
    params = [p for p, *_ in together._episode_adam.params]

    def poison(grad):
        grad = grad.clone()
        grad[1] = math.inf
        return grad

    handle = params[0].register_hook(poison)
    frames = frames_of(wm, 2, torch.Generator().manual_seed(7))
    for i in range(2):
        observe(together, frames, 0, episode=i)
    before = [p.detach().clone() for p in params]
    losses = together.step_episodes(torch.tensor([0, 1]))
    handle.remove()
    assert not math.isnan(losses[0]) and math.isnan(losses[1])
    assert together.episode_skips == [0, 1] and together.steps == 1
    assert not torch.equal(params[0][0], before[0][0]) and torch.equal(params[0][1], before[0][1])
