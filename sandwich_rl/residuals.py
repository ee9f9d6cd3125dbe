"""Sandwich-Residuals (paper §III-B): small corrections before and after a frozen predictor."""
from __future__ import annotations

import torch
from torch import nn

__all__ = ["SandwichResiduals", "ResidualMLP"]


class ResidualMLP(nn.Module):
    """``dim → hidden → dim`` GELU MLP whose last layer starts at N(0, ``init_std``²), bias 0.

    The paper writes the init as N(0, 10⁻⁴) without saying whether 10⁻⁴ is the variance or the
    standard deviation; we read it as the standard deviation, so a residual's initial output is
    ~4e-4 per feature and the corrected model starts within 1e-3 of the frozen one.

    Examples:
        >>> import torch
        >>> r = ResidualMLP(384)
        >>> bool(r(torch.randn(10, 384)).abs().max() < 1e-2)  # starts close to zero
        True
    """

    def __init__(self, dim: int, hidden: int = 64, init_std: float = 1e-4):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)
        nn.init.normal_(self.fc2.weight, std=init_std)
        nn.init.zeros_(self.fc2.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


def _zero_linear(n_in: int, n_out: int) -> nn.Linear:
    layer = nn.Linear(n_in, n_out)
    nn.init.zeros_(layer.weight)
    nn.init.zeros_(layer.bias)
    return layer


class SandwichResiduals(nn.Module):
    """The four residual modules of Sandwich-Residuals.

    - ``r_a``: linear ``[z_a; z_p] → z_a`` (Eq. 6), zero init; without proprio ``z_a → z_a``.
    - ``r_v_in``: MLP on every encoded image (Eq. 7): context, adaptation target and goal.
    - ``r_v_out``: MLP on the predicted visual latent (Eq. 9).
    - ``r_p_out``: linear on the predicted proprio latent (Eq. 10), zero init.

    Visual residuals act on the last dimension, so patch tokens ``(..., P, 384)`` are corrected
    per token.

    Args:
        visual_dim: width of ``z_v`` (384).
        proprio_dim: width of ``z_p`` (10), or 0 for models without proprio (DINO-WM).
        action_dim: width of ``z_a`` (10).
        hidden: hidden width of the visual MLPs (64).
        action: keep ``r_a`` (the ``-r_a`` ablation sets False).
        inputs: keep the input residuals ``r_a`` and ``r_v_in`` (``-r_in`` sets False).
        outputs: keep the output residuals ``r_v_out`` and ``r_p_out`` (``-r_out`` sets False).
        init_std: standard deviation of the MLPs' last-layer init.

    Examples:
        >>> sum(p.numel() for p in SandwichResiduals(384, 10, 10).parameters())
        99520
        >>> sum(p.numel() for p in SandwichResiduals(384, 0, 10).parameters())
        99310
        >>> res = SandwichResiduals(384, 10, 10)
        >>> res.visual_in(torch.zeros(2, 384)).shape
        torch.Size([2, 384])
    """

    def __init__(
        self,
        visual_dim: int = 384,
        proprio_dim: int = 10,
        action_dim: int = 10,
        hidden: int = 64,
        *,
        action: bool = True,
        inputs: bool = True,
        outputs: bool = True,
        init_std: float = 1e-4,
    ):
        super().__init__()
        self.proprio_dim = proprio_dim
        self.r_a = _zero_linear(action_dim + proprio_dim, action_dim) if (action and inputs) else None
        self.r_v_in = ResidualMLP(visual_dim, hidden, init_std) if inputs else None
        self.r_v_out = ResidualMLP(visual_dim, hidden, init_std) if outputs else None
        self.r_p_out = _zero_linear(proprio_dim, proprio_dim) if (outputs and proprio_dim > 0) else None

    def visual_in(self, z_v: torch.Tensor) -> torch.Tensor:
        return z_v if self.r_v_in is None else z_v + self.r_v_in(z_v)

    def action_in(self, z_a: torch.Tensor, z_p: torch.Tensor | None = None) -> torch.Tensor:
        if self.r_a is None:
            return z_a
        x = z_a if self.proprio_dim == 0 else torch.cat([z_a, z_p], dim=-1)
        return z_a + self.r_a(x)

    def visual_out(self, pred_z_v: torch.Tensor) -> torch.Tensor:
        return pred_z_v if self.r_v_out is None else pred_z_v + self.r_v_out(pred_z_v)

    def proprio_out(self, pred_z_p: torch.Tensor) -> torch.Tensor:
        return pred_z_p if self.r_p_out is None else pred_z_p + self.r_p_out(pred_z_p)

    def linear_parameters(self) -> list[nn.Parameter]:
        """Parameters of the linear residuals (``r_a``, ``r_p_out``; lr 1e-2 in the paper)."""
        return [p for m in (self.r_a, self.r_p_out) if m is not None for p in m.parameters()]

    def mlp_parameters(self) -> list[nn.Parameter]:
        """Parameters of the visual MLP residuals (lr 5e-4 in the paper)."""
        return [p for m in (self.r_v_in, self.r_v_out) if m is not None for p in m.parameters()]
