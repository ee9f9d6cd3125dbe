"""Episode-batched planning and adaptation: E episodes share every predictor call.

The frozen predictor is the cost of a cycle, and it does not care which episode a candidate
belongs to. Here E episodes run in lockstep: their 200 candidates each go through the predictor
as one batch of ``E * 200``, while everything that belongs to an episode stays its own:

- :class:`StackedResiduals` holds E copies of an arm's Sandwich-Residuals as stacked weights
  ``(E, ...)``; a tensor whose leading dimension is episode-major (``E * B`` rows, episode by
  episode) is corrected row block by row block with its episode's weights.
- :class:`EpisodeAdam` is Adam over those stacked weights with one optimiser state per episode
  (moments and step count per row block), so E episodes adapt exactly as E separate Adams.
- the planner itself keeps E episodes' noise generators (seeded as the sequential planner's
  would be) and warm starts, and plans them in one call of its CEM
  (:meth:`~sandwich_rl.LatentCEMPlanner.optimize_episodes`, the one CEM of the library).
- :func:`play_episodes` plays E environments with all of the above and returns the same
  measurements as :func:`sandwich_rl.evaluation.run_episode` does for each one.

Which arms: ``frozen`` and the Sandwich family (the paper's method and its ablations). The
AdaJEPA and LoRA arms adapt the predictor itself, which then differs per episode; they run
sequentially. Records equal those of sequential episodes to floating-point tolerance (the
batched products round differently; ``tests/core/test_batched.py`` checks it).
"""
from __future__ import annotations

import math
import time

import torch
from tensordict import TensorDict
from torch import nn
from torch.nn import functional as F
from torchrl.envs.utils import step_mdp

from sandwich_rl.arms import ARM_SPECS, BATCHABLE_ARMS, Arm
from sandwich_rl.buffer import ADAPTATION_BUFFER_SIZE, AdaptationBuffer
from sandwich_rl.evaluation import episode_record
from sandwich_rl.adapter import finite_backward, latent_prediction_errors
from sandwich_rl.planner import LatentCEMPlanner
from sandwich_rl.policy import context_history
from sandwich_rl.residuals import SandwichResiduals
from sandwich_rl.world_model import device_of

__all__ = ["StackedResiduals", "EpisodeAdam", "play_episodes", "can_batch", "BATCHABLE_ARMS"]


class _StackedLinear(nn.Module):
    """``E`` copies of an ``nn.Linear``: ``weight (E, out, in)``, ``bias (E, out)``."""

    def __init__(self, layer: nn.Linear, copies: int):
        super().__init__()
        self.weight = nn.Parameter(layer.weight.detach().expand(copies, -1, -1).clone())
        self.bias = nn.Parameter(layer.bias.detach().expand(copies, -1).clone())

    def forward(self, x: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        """``x (e, M, in)`` for the episodes ``rows`` (``e`` indices) → ``(e, M, out)``."""
        return torch.baddbmm(self.bias[rows].unsqueeze(1), x, self.weight[rows].transpose(1, 2))


class _StackedMLP(nn.Module):
    def __init__(self, mlp: nn.Module, copies: int):
        super().__init__()
        self.fc1 = _StackedLinear(mlp.fc1, copies)
        self.fc2 = _StackedLinear(mlp.fc2, copies)

    def forward(self, x: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x, rows)), rows)


class StackedResiduals(nn.Module):
    """``E`` independent copies of a :class:`SandwichResiduals`, applied episode by episode.

    Drop-in for the ``residuals`` of a :class:`~sandwich_rl.JEPAWorldModel` (same four methods):
    every input's leading dimension must be episode-major over the episodes in :attr:`active`
    (``len(active) * B`` rows, the first ``B`` of the first active episode, and so on). Every
    copy starts from ``template``'s current values.

    Args:
        template: the residuals to copy (the arm's, at their initial values).
        copies: the number of episodes ``E``.

    Examples:
        >>> res = SandwichResiduals(384, 10, 10)
        >>> stacked = StackedResiduals(res, copies=3)
        >>> sum(p.numel() for p in stacked.parameters())
        298560
        >>> z = torch.randn(3 * 4, 384)  # 4 latents of each of 3 episodes
        >>> torch.allclose(stacked.visual_in(z)[:4], res.visual_in(z[:4]), atol=1e-6)
        True
    """

    def __init__(self, template: SandwichResiduals, copies: int):
        super().__init__()
        self.proprio_dim = template.proprio_dim
        self.copies = copies
        self.r_a = _StackedLinear(template.r_a, copies) if template.r_a is not None else None
        self.r_v_in = _StackedMLP(template.r_v_in, copies) if template.r_v_in is not None else None
        self.r_v_out = _StackedMLP(template.r_v_out, copies) if template.r_v_out is not None else None
        self.r_p_out = _StackedLinear(template.r_p_out, copies) if template.r_p_out is not None else None
        self.active = torch.arange(copies)

    def _per_episode(self, module: nn.Module, x: torch.Tensor) -> torch.Tensor:
        e = len(self.active)
        if x.shape[0] % e:
            raise ValueError(f"leading dimension {x.shape[0]} is not a multiple of the {e} active episodes")
        y = module(x.reshape(e, -1, x.shape[-1]), self.active)
        return y.reshape(*x.shape[:-1], y.shape[-1])

    def visual_in(self, z_v: torch.Tensor) -> torch.Tensor:
        return z_v if self.r_v_in is None else z_v + self._per_episode(self.r_v_in, z_v)

    def action_in(self, z_a: torch.Tensor, z_p: torch.Tensor | None = None) -> torch.Tensor:
        if self.r_a is None:
            return z_a
        x = z_a if self.proprio_dim == 0 else torch.cat([z_a, z_p], dim=-1)
        return z_a + self._per_episode(self.r_a, x)

    def visual_out(self, pred_z_v: torch.Tensor) -> torch.Tensor:
        return pred_z_v if self.r_v_out is None else pred_z_v + self._per_episode(self.r_v_out, pred_z_v)

    def proprio_out(self, pred_z_p: torch.Tensor) -> torch.Tensor:
        return pred_z_p if self.r_p_out is None else pred_z_p + self._per_episode(self.r_p_out, pred_z_p)

    def episode_state(self, episode: int) -> dict[str, torch.Tensor]:
        """Episode ``episode``'s parameters, named as in the template."""
        return {name: p[episode].detach().clone() for name, p in self.named_parameters()}


class EpisodeAdam:
    """Adam over stacked parameters ``(E, ...)`` with an independent state per episode.

    Mirrors ``torch.optim.Adam`` (no weight decay, no amsgrad) per row block: each episode has
    its own first and second moments and its own step count, and :meth:`step` updates only the
    episodes it is given, so E episodes adapt as E separate optimisers would.

    Args:
        groups: ``[(parameters, lr)]``; every parameter's first dimension is the episode.
        copies: the number of episodes ``E``.
        betas, eps: Adam's constants (PyTorch's defaults).

    Examples:
        >>> import torch
        >>> w = torch.zeros(2, 3)  # two episodes' copies of one parameter
        >>> opt = EpisodeAdam([([w], 0.1)], copies=2)
        >>> w.grad = torch.ones(2, 3)
        >>> opt.step(torch.tensor([0]))  # only episode 0 steps
        >>> w
        tensor([[-0.1000, -0.1000, -0.1000],
                [ 0.0000,  0.0000,  0.0000]])
    """

    def __init__(self, groups: list[tuple[list[torch.Tensor], float]], copies: int,
                 betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8):
        self.params = [(p, lr, torch.zeros_like(p), torch.zeros_like(p)) for ps, lr in groups for p in ps]
        self.betas, self.eps = betas, eps
        self.steps = torch.zeros(copies, dtype=torch.float64, device=self.params[0][0].device if self.params else None)

    def zero_grad(self) -> None:
        for p, *_ in self.params:
            p.grad = None

    @torch.no_grad()
    def step(self, rows: torch.Tensor) -> None:
        """One Adam step for the episodes ``rows`` (indices into the ``E`` copies)."""
        if not len(rows):
            return
        b1, b2 = self.betas
        self.steps[rows] += 1
        t = self.steps[rows]
        for p, lr, m, v in self.params:
            if p.grad is None:
                continue
            g = p.grad[rows]
            shape = (-1,) + (1,) * (p.dim() - 1)
            bc1, bc2_sqrt = 1 - b1**t, (1 - b2**t).sqrt()
            step_size = (lr / bc1).to(p.dtype).reshape(shape)
            m_r = torch.lerp(m[rows], g, 1 - b1)
            v_r = v[rows].mul(b2).addcmul_(g, g, value=1 - b2)
            m[rows], v[rows] = m_r, v_r
            denom = (v_r.sqrt() / bc2_sqrt.to(p.dtype).reshape(shape)).add_(self.eps)
            p[rows] = p[rows] - step_size * m_r / denom


def can_batch(arm: Arm) -> bool:
    """Whether :func:`play_episodes` can play ``arm``: its spec is batchable (the pretrained
    weights are the same in every episode) and it keeps one Adam per episode."""
    return ARM_SPECS[arm.name].batchable and not arm.fresh_optimizer


def _batched_model(arm: Arm, copies: int):
    """The arm's model with its residuals stacked ``copies`` times (the model itself if frozen)."""
    if not can_batch(arm):
        raise NotImplementedError(
            f"arm {arm.name!r} adapts the predictor itself or steps in AdaJEPA's loop (a fresh Adam every "
            f"step, the predictor in train mode): play its episodes one at a time (episode batching "
            f"supports {BATCHABLE_ARMS} with update_schedule='episode')"
        )
    if not arm.adapts:
        return arm.model, None, None
    stacked = StackedResiduals(arm.model.residuals, copies)
    lr_of = {id(p): g["lr"] for g in arm.param_groups for p in g["params"]}
    template = dict(arm.model.residuals.named_parameters())
    stacked_params = dict(stacked.named_parameters())
    by_lr: dict[float, list] = {}
    for name, p in template.items():
        by_lr.setdefault(lr_of[id(p)], []).append(stacked_params[name])
    optimizer = EpisodeAdam([(ps, lr) for lr, ps in by_lr.items()], copies)
    return arm.model.with_residuals(stacked), stacked, optimizer


def _obs(td, keys) -> TensorDict:
    return TensorDict({k: td.get(k).clone() for k in keys}, [])


def play_episodes(envs, arm: Arm, planner: LatentCEMPlanner, seeds: list[int], *, cycles: int,
                  early_stop: bool = True, online: bool = True) -> list[dict]:
    """Plays one episode in each of ``envs`` together; returns what ``run_episode`` measures.

    Args:
        envs: E environments of the same condition (each seeded with its episode's seed here).
        arm: a ``frozen`` or Sandwich arm (see :data:`BATCHABLE_ARMS`); its current parameters
            are every episode's start, as the per-episode reset would make them.
        planner: a :class:`LatentCEMPlanner` on ``arm.model`` giving the CEM settings and cost.
        seeds: the episodes' seeds (env reset and planner noise, as in ``run_episode``).
        cycles: the cycle budget.
        early_stop: an episode ends at its first success.
        online: False measures the adaptation loss without stepping (a fixed correction).

    Returns:
        One dict per episode with ``success``, ``cycles_used``, ``final_distance``,
        ``adapt_loss``, ``prediction_error``, ``wall_time`` (the batch's time divided by E),
        ``skipped_steps``, ``start_state``, ``goal_state``, ``states``.
    """
    copies = len(envs)
    if len(seeds) != copies:
        raise ValueError(f"{copies} envs but {len(seeds)} seeds")
    model, stacked, optimizer = _batched_model(arm, copies)
    device = device_of(model)
    kw = {k: getattr(planner, k) for k in ("num_candidates", "top_k", "optim_steps", "horizon", "cost",
                                             "proprio_weight", "terminal_cycles", "warm_start", "autocast_dtype")}
    batch_planner = LatentCEMPlanner(model, **kw)
    batch_planner.reset(seeds=seeds)
    cfg = model.config
    k, has_p = cfg.history, cfg.has_proprio
    obs_keys = ["pixels"] + (["proprio"] if has_p else [])
    buffers = [AdaptationBuffer(ADAPTATION_BUFFER_SIZE, k) for _ in range(copies)]
    t0 = time.perf_counter()
    tds = []
    for env, seed in zip(envs, seeds):
        env.set_seed(seed)
        tds.append(env.reset())
    out = [{"success": [], "distance": [], "adapt_loss": [], "prediction_error": [], "plan_cost": [], "skipped_steps": 0,
            "goal_state": tds[i]["goal_state"].tolist(),
            "states": [tds[i]["state"].tolist()],
            **({"excluded_starts": int(tds[i]["excluded_starts"])} if "excluded_starts" in tds[i].keys() else {})}
           for i in range(copies)]
    history: list[list] = [[] for _ in range(copies)]  # (obs, action) of the last K - 1 steps
    for i, td in enumerate(tds):  # preceding frames given by the env, as AdaptivePlanningPolicy takes them
        history[i] = context_history(td, has_p)[-(k - 1):] if k > 1 else []
    last: list = [None] * copies
    active = list(range(copies))
    for _ in range(cycles):
        if not active:
            break
        rows = torch.tensor(active)
        if stacked is not None:
            stacked.active = rows
        obs = {i: _obs(tds[i], obs_keys) for i in active}
        # (1) adapt on the transition the previous action produced
        losses = {i: math.nan for i in active}
        errors = dict(losses)
        if last[active[0]] is not None:
            for i in active:
                buffers[i].add_transition(last[i][0], last[i][1], obs[i], episode=0, step=len(out[i]["success"]) - 1)
            losses, errors = _adapt(model, stacked, optimizer, [buffers[i] for i in active], rows,
                                    update=online and stacked is not None, out=[out[i] for i in active])
        # (2) plan from the last K frames
        with torch.inference_mode():  # the envs' observations go to the model's device
            pixels = torch.stack([torch.stack([h[0]["pixels"] for h in history[i]] + [obs[i]["pixels"]]) for i in active])
            proprio = (torch.stack([torch.stack([h[0]["proprio"] for h in history[i]] + [obs[i]["proprio"]])
                                    for i in active]).flatten(0, 1).to(device) if has_p else None)
            z_v, z_p = model.encode_obs(pixels.flatten(0, 1).to(device), proprio)
            t = pixels.shape[1]
            z_v = z_v.reshape(len(active), t, *z_v.shape[1:])
            z_p = z_p.reshape(len(active), t, -1) if z_p is not None else None
            goal_v, goal_p = model.encode_obs(torch.stack([tds[i]["goal_pixels"] for i in active]).to(device),
                                              torch.stack([tds[i]["goal_proprio"] for i in active]).to(device) if has_p else None)
        past = torch.stack([torch.stack([h[1] for h in history[i]]) if history[i] else
                            torch.zeros(0, *planner.action_spec.shape) for i in active]).to(device)
        plans = batch_planner.optimize_episodes(z_v, z_p, past, goal_v, goal_p, rows).cpu()  # the envs step on the CPU
        costs = batch_planner.last_costs.tolist()  # (e,) on the CPU for the records
        # (3) act
        still = []
        for j, i in enumerate(active):
            action = planner.action_spec.project(plans[j, 0].clone())
            history[i] = (history[i] + [(obs[i], action)])[-(k - 1):] if k > 1 else []
            last[i] = (obs[i], action)
            td = tds[i].set("action", action)
            td = envs[i].step(td)
            nxt = td["next"]
            rec = out[i]
            rec["success"].append(bool(nxt["success"].any()))
            rec["distance"].append(float(nxt["distance"].reshape(-1)[-1]))
            rec["adapt_loss"].append(losses[i])
            rec["prediction_error"].append(errors[i])
            rec["plan_cost"].append(costs[j])
            rec["states"].append(nxt["state"].tolist())
            tds[i] = step_mdp(td)
            if not (early_stop and bool(nxt["done"].any())):
                still.append(i)
        active = still
    wall = (time.perf_counter() - t0) / copies
    return [episode_record(rec["success"], rec["distance"][-1], rec["adapt_loss"], rec["prediction_error"],
                           rec["states"], rec["goal_state"], wall_time=wall, skipped_steps=rec["skipped_steps"],
                           excluded_starts=rec.get("excluded_starts"), plan_cost=rec["plan_cost"])
            for rec in out]


def _adapt(model, stacked, optimizer, buffers, rows, *, update: bool, out: list[dict]):
    """One adaptation step for each active episode; returns their losses and newest-frame errors."""
    parts = [b.windows() for b in buffers]
    n_frames = parts[0][0].shape[0]
    frames = torch.cat([f for f, _ in parts])
    windows = torch.cat([w.clone().set("index", w["index"] + j * n_frames) for j, (_, w) in enumerate(parts)])
    windows = windows.to(device_of(model))
    e, n_win = len(buffers), parts[0][1].shape[0]
    with torch.enable_grad() if update else torch.no_grad():
        err = latent_prediction_errors(model, frames, windows).reshape(e, n_win, -1)  # (e, W, K)
        mask = windows["mask"].reshape(e, n_win, -1)
        newest = (windows["index"].reshape(e, n_win, -1) - torch.arange(e, device=mask.device)[:, None, None] * n_frames + 1
                  == n_frames - 1) & mask
        loss = (err * mask).sum((1, 2)) / mask.sum((1, 2))  # (e,) each episode's mean over its windows
        losses, errors = {}, {}
        for j, i in enumerate(rows.tolist()):
            losses[i] = float(loss[j].detach())
            errors[i] = float(err[j][newest[j]][0].detach()) if newest[j].any() else math.nan
        if not update:
            return losses, errors
        optimizer.zero_grad()
        ok = finite_backward(loss, [p for p, *_ in optimizer.params], rows).cpu()
        for j, i in enumerate(rows.tolist()):
            if not bool(ok[j]):
                losses[i] = math.nan
                out[j]["skipped_steps"] += 1
        optimizer.step(rows[ok])
        optimizer.zero_grad()
    return losses, errors
