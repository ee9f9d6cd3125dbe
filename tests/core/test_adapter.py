"""The adaptation loss and its guard, function by function (the adapter's loop: test_arms.py, test_policy.py)."""
import logging
import math

import torch
from tensordict import TensorDict

from sandwich_rl import JEPAWorldModel, TestTimeAdapter, make_arm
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
