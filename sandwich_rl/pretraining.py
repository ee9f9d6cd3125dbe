"""The JEPA pretraining objective: teacher-forced next-step latent prediction + VCReg."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase

from sandwich_rl.adapter import latent_prediction_errors
from sandwich_rl.data import window_frames

__all__ = ["vcreg", "pretraining_loss"]


def vcreg(z: torch.Tensor, eps: float = 1e-4) -> tuple[torch.Tensor, torch.Tensor]:
    """Variance and covariance terms of VICReg on embeddings ``(N, D)``.

    Variance: mean hinge ``relu(1 - std)`` per dimension; covariance: sum of squared
    off-diagonal covariances divided by ``D``. Together they keep an end-to-end encoder from
    collapsing to a constant, which would make the prediction loss trivially zero.
    """
    z = z - z.mean(0)
    std = torch.sqrt(z.var(0) + eps)
    variance = torch.relu(1.0 - std).mean()
    n, d = z.shape
    cov = (z.T @ z) / (n - 1)
    off = cov - torch.diag(torch.diagonal(cov))
    return variance, off.pow(2).sum() / d


def pretraining_loss(
    model,
    windows: TensorDictBase,
    *,
    variance_weight: float = 10.0,
    covariance_weight: float = 1.0,
    detach_targets: bool = False,
) -> tuple[torch.Tensor, dict[str, float]]:
    """Loss on dense windows ``(B, K + 1)`` of ``pixels``, ``proprio``, ``action``.

    Returns the total loss and its parts (``pred``: the latent prediction MSE over visual +
    proprio features, ``var``, ``cov``).
    """
    frames, index = window_frames(windows, model.config.history)
    errors, (z_v, z_p) = latent_prediction_errors(
        model, frames, index, detach_targets=detach_targets, return_latents=True
    )
    pred = errors.mean()
    var, cov = vcreg(z_v.flatten(0, -2))
    if z_p is not None:
        var_p, cov_p = vcreg(z_p)
        var, cov = var + var_p, cov + cov_p
    loss = pred + variance_weight * var + covariance_weight * cov
    return loss, {"pred": float(pred.detach()), "var": float(var.detach()), "cov": float(cov.detach())}
