"""E episodes' own copies of the adapted parameters, for episodes that share every predictor call.

The frozen predictor is the cost of a planning cycle and does not care which episode a candidate
belongs to, so E episodes can share its batches while what belongs to an episode stays its own:

- :class:`StackedResiduals` holds E copies of an arm's Sandwich-Residuals as stacked weights
  ``(E, ...)``; a tensor whose leading dimension is episode-major (``E * B`` rows, episode by
  episode) is corrected row block by row block with its episode's weights.
- :class:`EpisodeAdam` is Adam over those stacked weights with one optimiser state per episode
  (moments and step count per row block), so E episodes adapt exactly as E separate Adams.

:class:`~sandwich_rl.TestTimeAdapter` (``episodes=E``) builds them with :func:`stacked_model`.
Which arms (:func:`can_batch`): ``frozen`` and the Sandwich family in one Adam per episode. The
AdaJEPA and LoRA arms adapt the predictor itself, which then differs per episode.
"""
from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from sandwich_rl.arms import ARM_SPECS, BATCHABLE_ARMS, Arm
from sandwich_rl.residuals import SandwichResiduals

__all__ = ["EpisodeAdam", "StackedResiduals", "can_batch", "require_batchable", "stacked_model"]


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

    @torch.no_grad()
    def reset_from(self, template: SandwichResiduals) -> None:
        """Sets every copy back to ``template``'s values, in place (a new batch of episodes)."""
        source = dict(template.named_parameters())
        for name, p in self.named_parameters():
            p.copy_(source[name].detach().expand_as(p))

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

    def reset(self) -> None:
        """Drops every episode's moments and step count (fresh optimisers)."""
        for _, _, m, v in self.params:
            m.zero_()
            v.zero_()
        self.steps.zero_()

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
    """Whether ``arm``'s episodes can be played together: its spec is batchable (the pretrained
    weights are the same in every episode) and it keeps one Adam per episode."""
    return ARM_SPECS[arm.name].batchable and not arm.fresh_optimizer


def require_batchable(arm: Arm) -> None:
    """Raises ``NotImplementedError``, naming the arms that can, unless :func:`can_batch` ``(arm)``."""
    if not can_batch(arm):
        raise NotImplementedError(
            f"arm {arm.name!r} adapts the predictor itself or steps in AdaJEPA's loop (a fresh Adam every "
            f"step, the predictor in train mode): play its episodes one at a time (episode batching "
            f"supports {BATCHABLE_ARMS} with update_schedule='episode')"
        )


def stacked_model(arm: Arm, copies: int):
    """``(model, stacked, optimizer)``: the arm's model with its residuals stacked ``copies`` times,
    the :class:`StackedResiduals` and their :class:`EpisodeAdam` (the arm's model and two ``None``
    for an arm that adapts nothing)."""
    require_batchable(arm)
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
