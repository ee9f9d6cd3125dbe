"""Online test-time adaptation from the model's own latent prediction error (paper Eq. 5)."""
from __future__ import annotations

import logging
import math

import torch
from tensordict import TensorDictBase

from sandwich_rl.arms import Arm
from sandwich_rl.buffer import ADAPTATION_BUFFER_SIZE, AdaptationBuffer
from sandwich_rl.stacked import stacked_model
from sandwich_rl.world_model import check_finite, device_of

__all__ = ["TestTimeAdapter", "finite_backward", "latent_prediction_errors"]

log = logging.getLogger(__name__)


def _sq_err(pred: torch.Tensor, target: torch.Tensor, lead: int) -> tuple[torch.Tensor, int]:
    diff = (pred - target).pow(2).flatten(lead)
    return diff.sum(-1), diff.shape[-1]


def finite_backward(loss: torch.Tensor, params, rows: torch.Tensor | None = None) -> torch.Tensor:
    """Backpropagates ``loss`` and says which adaptation steps may be taken: the one guard
    against a non-finite loss or gradient (online, batched and offline adaptation all use it).

    ``loss`` is a scalar, or one loss per episode ``(E,)`` when ``params`` are stacked per episode
    (their rows ``rows`` belong to those losses: :class:`~sandwich_rl.stacked.StackedResiduals`).
    Non-finite losses are not backpropagated. Returns a bool tensor shaped like ``loss``: True
    where the loss and every gradient of its parameters are finite. Gradients are accumulated
    into ``p.grad``; the caller zeroes them and steps only what is True.

    Examples:
        >>> w = torch.ones(2, requires_grad=True)
        >>> bool(finite_backward((w * 3).sum(), [w])), w.grad.tolist()
        (True, [3.0, 3.0])
        >>> bool(finite_backward(w.sum() * float("nan"), [w]))
        False
    """
    finite = torch.isfinite(loss.detach())
    if not finite.any():
        return finite
    if rows is None and loss.dim() == 0:
        loss.backward()
    else:
        torch.where(finite, loss, torch.zeros_like(loss)).sum().backward()
    ok = finite.clone()
    for p in params:
        if p.grad is None:
            continue
        grad = p.grad if rows is None else p.grad[rows]
        ok &= torch.isfinite(grad).all() if rows is None else torch.isfinite(grad).flatten(1).all(1)
    return ok


def encode_frames(model, frames: TensorDictBase):
    """``(z_v, z_p)`` of frames that carry ``pixels``, or a frozen image encoder's ``z_v`` computed
    beforehand (pretraining on encoded frames), through the arm's corrected model."""
    proprio = frames.get("proprio", None)
    if "z_v" in frames.keys():
        return model.encode_obs(None, proprio, z_v=frames["z_v"])
    return model.encode_obs(frames["pixels"], proprio)


def latent_prediction_errors(
    model, frames: TensorDictBase, windows: TensorDictBase, *, detach_targets: bool = True, return_latents: bool = False
):
    """MSE over the visual + proprio features of every window position, ``(W, K)``.

    Inputs go through the arm's corrected model; targets are the encoded next frames
    (``r_v_in``-corrected for Sandwich arms), under stop-gradient unless ``detach_targets`` is
    False (end-to-end pretraining). With ``return_latents``, also returns ``(z_v, z_p)`` of
    all frames (for regularisers).
    """
    device = device_of(model)  # the buffer's frames (from the env) go to the model's device
    frames, windows = frames.to(device), windows.to(device)
    z_v, z_p = encode_frames(model, frames)  # (F, [P,] Dv), (F, Dp)
    z_a_raw = model.encode_action_raw(frames["action"])  # (F, Da)
    index = windows["index"]  # (W, K)
    target = (index + 1).clamp(max=z_v.shape[0] - 1)
    in_p = z_p[index] if z_p is not None else None
    pred_v, pred_p = model.predict(z_v[index], in_p, model.correct_action(z_a_raw[index], in_p))
    sg = (lambda x: x.detach()) if detach_targets else (lambda x: x)
    sq, n = _sq_err(pred_v, sg(z_v[target]), 2)
    if pred_p is not None:
        sq_p, n_p = _sq_err(pred_p, sg(z_p[target]), 2)
        sq, n = sq + sq_p, n + n_p
    errors = sq / n
    return (errors, (z_v, z_p)) if return_latents else errors


class TestTimeAdapter:
    """One Adam step on the latent prediction loss after every executed action block.

    Args:
        arm: the :class:`~sandwich_rl.Arm` whose parameters are adapted.
        buffer: the :class:`~sandwich_rl.AdaptationBuffer` (a 5-transition one by default).
        reset: ``"episode"`` restores the arm's initial parameters and a fresh optimiser at every
            :meth:`reset` (the paper's protocol); ``"never"`` keeps them across episodes (the
            buffer is still cleared, so windows never cross episodes).
        update: False measures the prediction error (:meth:`step` still returns the loss and
            sets :attr:`last_prediction_error`) without changing any parameter or switching
            ``arm.train_modules`` to train mode: the arm is a fixed correction, e.g. parameters
            fitted offline.
        episodes: adapt this many episodes together (they share every predictor call): each has
            its own buffer, its own copy of the arm's parameters
            (:class:`~sandwich_rl.stacked.StackedResiduals`, starting from the arm's values) and its
            own Adam state (:class:`~sandwich_rl.stacked.EpisodeAdam`); plan with :attr:`model`.
            Only for arms :func:`~sandwich_rl.stacked.can_batch` accepts, with ``reset="episode"``.
            With 1 (the default) the arm itself is adapted.

    A loss or gradient that is not finite skips the step: the parameters stay as they were,
    :attr:`skipped_steps` counts it (per episode in :attr:`episode_skips`) and a warning is logged.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from sandwich_rl import JEPAWorldModel, WorldModelConfig, make_arm
        >>> wm = JEPAWorldModel(WorldModelConfig.preset("tiny")).eval()
        >>> adapter = TestTimeAdapter(make_arm("sandwich", wm))
        >>> obs = lambda: TensorDict({"pixels": torch.randint(0, 255, (16, 16, 3), dtype=torch.uint8),
        ...                           "proprio": torch.randn(4)}, [])
        >>> adapter.observe(obs(), torch.zeros(5, 2), obs())
        >>> loss = adapter.step()
        >>> loss > 0
        True

        Two episodes at once, each adapting its own copy:

        >>> two = TestTimeAdapter(make_arm("sandwich", wm), episodes=2)
        >>> for i in range(2):
        ...     two.observe(obs(), torch.zeros(5, 2), obs(), episode=i)
        >>> len(two.step_episodes(torch.arange(2)))
        2
    """

    __test__ = False  # not a pytest class, whatever its name says

    def __init__(self, arm: Arm, buffer: AdaptationBuffer | None = None, reset: str = "episode", update: bool = True,
                 *, episodes: int = 1):
        if reset not in ("episode", "never"):
            raise ValueError(f"reset must be 'episode' or 'never', got {reset!r}")
        if episodes < 1:
            raise ValueError(f"episodes must be at least 1, got {episodes}")
        if episodes > 1 and reset != "episode":
            raise ValueError("episodes adapted together start from the arm's values: they need reset='episode'")
        if episodes > 1 and buffer is not None:
            raise ValueError("episodes adapted together each get their own buffer: do not pass one")
        self.arm = arm
        self.episodes = episodes
        size, k = ADAPTATION_BUFFER_SIZE, arm.model.config.history
        self.buffers = [buffer if buffer is not None else AdaptationBuffer(size, k)] + [
            AdaptationBuffer(size, k) for _ in range(episodes - 1)]
        if episodes > 1:
            self.model, self.stacked, self._episode_adam = stacked_model(arm, episodes)
        else:
            self.model, self.stacked, self._episode_adam = arm.model, None, None
        self.reset_mode = reset
        self.update = update
        self.optimizer: torch.optim.Optimizer | None = None
        self.skipped_steps = 0
        self.episode_skips = [0] * episodes
        self.steps = 0
        self.last_prediction_error = math.nan
        self.last_prediction_errors = [math.nan] * episodes
        self._episode = 0
        self._step_in_episode = [0] * episodes

    @property
    def buffer(self) -> AdaptationBuffer:
        """The (first) episode's buffer."""
        return self.buffers[0]

    def reset(self) -> None:
        """Starts a new episode (or batch of episodes): clears the buffers; with ``reset="episode"``
        also restores the arm's parameters exactly (every copy of them) and drops the optimiser state."""
        for b in self.buffers:
            b.empty()
        if self.reset_mode == "episode":
            self.arm.reset()
            self.optimizer = None
            if self.stacked is not None:
                self.stacked.reset_from(self.arm.model.residuals)
                self._episode_adam.reset()
        self._episode += 1
        self._step_in_episode = [0] * self.episodes
        self.episode_skips = [0] * self.episodes
        self.last_prediction_error = math.nan
        self.last_prediction_errors = [math.nan] * self.episodes

    def observe(self, obs: TensorDictBase, action: torch.Tensor, next_obs: TensorDictBase, episode: int = 0) -> None:
        """Pushes one executed transition into the buffer (of episode ``episode`` of those adapted together).

        Raises ``ValueError`` for an action block or a frame of another shape than the model's,
        or NaN/inf in the action or a proprio reading: they would reach the loss silently.
        """
        cfg = self.arm.model.config
        block = (cfg.frameskip, cfg.action_in)
        if tuple(action.shape) != block:
            raise ValueError(f"action block must have shape {block}, got {tuple(action.shape)}")
        check_finite("the executed action block", action)
        frame = (cfg.image_size, cfg.image_size, 3)
        for name, o in (("obs", obs), ("next_obs", next_obs)):
            if "pixels" in o.keys() and tuple(o["pixels"].shape) != frame:
                raise ValueError(f"{name}['pixels'] must have shape {frame}, got {tuple(o['pixels'].shape)}")
            if "proprio" in o.keys():
                check_finite(f"{name}['proprio']", o["proprio"])
        self.buffers[episode].add_transition(obs, action, next_obs, episode=self._episode,
                                             step=self._step_in_episode[episode])
        self._step_in_episode[episode] += 1

    def _optimizer(self) -> torch.optim.Optimizer:
        if self.optimizer is None or self.arm.fresh_optimizer:
            groups = [{"params": g["params"], "lr": g["lr"]} for g in self.arm.param_groups]
            self.optimizer = torch.optim.Adam(groups)
        return self.optimizer

    def step(self) -> float:
        """One adaptation step on the buffer; returns the loss before the step (NaN if skipped).

        With ``update=False`` only the loss is computed: no step is taken.

        Also sets :attr:`last_prediction_error`: the error of the prediction of the newest frame
        from its full context, before this step.
        """
        if self.episodes > 1:
            raise RuntimeError(f"this adapter adapts {self.episodes} episodes together: use step_episodes(rows)")
        return self.step_episodes(torch.zeros(1, dtype=torch.long))[0]

    def step_episodes(self, rows: torch.Tensor) -> list[float]:
        """One adaptation step for each of the episodes ``rows`` (indices among :attr:`episodes`),
        their losses in one batch; returns each one's loss before its step (NaN if skipped) and
        sets :attr:`last_prediction_errors` for them (:attr:`last_prediction_error` for the first).

        The episodes' buffers must hold as many transitions each (they step in lockstep).
        """
        rows = torch.as_tensor(rows, dtype=torch.long).reshape(-1)
        buffers = [self.buffers[int(i)] for i in rows]
        if any(len(b) == 0 for b in buffers):
            raise RuntimeError("nothing to adapt on: observe() a transition first")
        parts = [b.windows() for b in buffers]
        n_frames = parts[0][0].shape[0]
        if any(f.shape[0] != n_frames for f, _ in parts):
            raise ValueError("episodes adapted together must hold as many transitions each")
        if len(parts) == 1:
            frames, windows = parts[0]
        else:  # episode-major: episode j's frames are rows [j F, (j + 1) F), its windows index them
            frames = torch.cat([f for f, _ in parts])
            windows = torch.cat([w.clone().set("index", w["index"] + j * n_frames) for j, (_, w) in enumerate(parts)])
        if self.stacked is not None:
            self.stacked.active = rows
        e = len(rows)
        train_modules = self.arm.train_modules if self.update else ()
        with torch.enable_grad() if self.update else torch.no_grad():
            modes = [m.training for m in train_modules]
            for m in train_modules:
                m.train()
            try:
                errors = latent_prediction_errors(self.model, frames, windows)  # (e W, K)
            finally:
                for m, mode in zip(train_modules, modes):
                    m.train(mode)
            err, mask = errors.reshape(e, -1, errors.shape[-1]), windows["mask"].reshape(e, -1, errors.shape[-1])
            offset = torch.arange(e, device=mask.device)[:, None, None] * n_frames
            newest = (windows["index"].reshape(mask.shape) - offset + 1 == n_frames - 1) & mask
            per_episode = [err[j][mask[j]].mean() for j in range(e)]
            losses = [float(loss.detach()) for loss in per_episode]
            for j, i in enumerate(rows.tolist()):
                self.last_prediction_errors[i] = float(err[j][newest[j]][0].detach()) if newest[j].any() else math.nan
            self.last_prediction_error = self.last_prediction_errors[int(rows[0])]
            if not self.arm.adapts or not self.update:
                return losses
            if self.stacked is None:  # the arm itself, with torch's Adam
                optimizer = self._optimizer()
                optimizer.zero_grad(set_to_none=True)
                ok = [bool(finite_backward(per_episode[0], self.arm.parameters()))]
                if ok[0]:
                    optimizer.step()
                optimizer.zero_grad(set_to_none=True)
            else:  # each episode's copy, with its own Adam state
                adam = self._episode_adam
                adam.zero_grad()
                finite = finite_backward(torch.stack(per_episode), [p for p, *_ in adam.params], rows).cpu()
                adam.step(rows[finite])
                adam.zero_grad()
                ok = finite.tolist()
        for j, i in enumerate(rows.tolist()):
            if ok[j]:
                self.steps += 1
            else:
                losses[j] = self._skip(i, f"non-finite loss or gradient (loss {losses[j]})")
        return losses

    def _skip(self, episode: int, why: str) -> float:
        self.skipped_steps += 1
        self.episode_skips[episode] += 1
        log.warning("adaptation step skipped (%s); %d skipped so far", why, self.skipped_steps)
        return math.nan
