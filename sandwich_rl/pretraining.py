"""The JEPA pretraining objective: teacher-forced next-step latent prediction + VCReg."""
from __future__ import annotations

import torch
from einops import rearrange
from tensordict import TensorDictBase
from torch import nn

from sandwich_rl.adapter import encode_frames, latent_prediction_errors
from sandwich_rl.data import window_frames

__all__ = ["vcreg", "straightening", "rollout_error", "pretraining_loss", "PixelDecoder", "mlp_dynamics_loss"]


class PixelDecoder(nn.Module):
    """Training-only decoder ``z_v (N, visual_dim)`` → frames ``(N, 3, size, size)`` in [0, 1].

    An auxiliary reconstruction term for the end-to-end encoder: the prediction loss alone lets
    the encoder keep what is easy to predict (the pusher, which moves with the action) and drop
    what is small and moves only under contact (the block, whose pose is the task); pixels push
    the block back into ``z_v``. It is not part of the world model and not in the checkpoint.

    Args:
        visual_dim (int): width of the visual latent.
        image_size (int): side of the reconstructed frame, a multiple of 8.
        channels (tuple of int, optional): widths at 1/8, 1/4 and 1/2 resolution.

    Examples:
        >>> dec = PixelDecoder(384, 64)
        >>> dec(torch.zeros(2, 384)).shape
        torch.Size([2, 3, 64, 64])
    """

    def __init__(self, visual_dim: int, image_size: int, channels: tuple[int, int, int] = (128, 64, 32)):
        super().__init__()
        if image_size % 8:
            raise ValueError(f"image_size must be a multiple of 8, got {image_size}")
        self.grid = image_size // 8
        c0, c1, c2 = channels
        self.inp = nn.Linear(visual_dim, c0 * self.grid**2)
        up = lambda a, b: [nn.Upsample(scale_factor=2), nn.Conv2d(a, b, 3, padding=1)]  # noqa: E731
        self.net = nn.Sequential(
            nn.GELU(), *up(c0, c1), nn.GELU(), *up(c1, c2), nn.GELU(), *up(c2, 3), nn.Sigmoid()
        )

    def forward(self, z_v: torch.Tensor) -> torch.Tensor:
        x = self.inp(z_v).reshape(z_v.shape[0], -1, self.grid, self.grid)
        return self.net(x)


def reconstruction_loss(decoder: PixelDecoder, z_v: torch.Tensor, pixels: torch.Tensor) -> torch.Tensor:
    """Pixel MSE of ``decoder(z_v)`` against uint8 frames ``(N, H, W, 3)``."""
    target = rearrange(pixels.float() / 255.0, "n h w c -> n c h w")
    return (decoder(z_v) - target).pow(2).mean()


def vcreg(z: torch.Tensor, eps: float = 1e-4, groups: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Variance and covariance terms of VICReg on embeddings ``(N, D)``.

    Variance: mean hinge ``relu(1 - std)`` per dimension; covariance: sum of squared
    off-diagonal covariances divided by ``D``. Together they keep an end-to-end encoder from
    collapsing to a constant, which would make the prediction loss trivially zero.

    ``groups`` ``(N,)`` (integer scene ids, e.g. maze layouts) centres each group on its own
    mean first, so that the spread is measured *within* scenes: with many scenes, features that
    only tell the scenes apart would otherwise satisfy the variance term while the encoder
    drops what moves inside a scene (the agent).

    Examples:
        >>> z = torch.cat([torch.zeros(8, 4), torch.full((8, 4), 5.0)])  # two constant scenes
        >>> round(vcreg(z)[0].item(), 2), round(vcreg(z, groups=torch.arange(16) // 8)[0].item(), 2)
        (0.0, 0.99)
    """
    if groups is None:
        z = z - z.mean(0)
        dof = z.shape[0] - 1
        std = torch.sqrt(z.var(0) + eps)
    else:
        ids, inverse = torch.unique(groups, return_inverse=True)
        sums = torch.zeros(len(ids), z.shape[1], dtype=z.dtype).index_add_(0, inverse, z)
        counts = torch.bincount(inverse, minlength=len(ids)).to(z.dtype)
        z = z - (sums / counts[:, None])[inverse]  # (N, D), each row minus its group's mean
        dof = max(z.shape[0] - len(ids), 1)  # pooled within-group variance
        std = torch.sqrt(z.pow(2).sum(0) / dof + eps)
    variance = torch.relu(1.0 - std).mean()
    d = z.shape[1]
    cov = (z.T @ z) / dof
    off = cov - torch.diag(torch.diagonal(cov))
    return variance, off.pow(2).sum() / d


def straightening(z: torch.Tensor) -> torch.Tensor:
    """Temporal-straightening term on latent trajectories ``(B, T, ...)``, ``T >= 3``: the mean of
    ``1 - cos(z[t+1] - z[t], z[t+2] - z[t+1])`` over consecutive differences (arXiv 2603.12231),
    0 when each trajectory moves along a straight line at any speed, 2 when it turns back.

    Examples:
        >>> line = torch.tensor([[[0.0, 0.0], [1.0, 1.0], [3.0, 3.0]]])
        >>> turn = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]]])
        >>> [round(straightening(z).item(), 4) for z in (line, turn)]
        [0.0, 1.0]
    """
    if z.shape[1] < 3:
        raise ValueError(f"straightening needs at least 3 frames per trajectory, got shape {tuple(z.shape)}")
    d = (z[:, 1:] - z[:, :-1]).flatten(2)  # (B, T - 1, D)
    return (1.0 - torch.nn.functional.cosine_similarity(d[:, 1:], d[:, :-1], dim=-1, eps=1e-8)).mean()


def rollout_error(model, windows: TensorDictBase, horizon: int, proprio_weight: float = 1.0) -> torch.Tensor:
    """Latent MSE (visual + proprio) of an open-loop rollout, as the planner imagines one.

    From the first frame of each window ``(B, >= horizon + 1)``, :meth:`JEPAWorldModel.rollout`
    predicts ``horizon`` frames from the window's executed action blocks, each prediction fed
    back as the next input; they are compared with the encoded frames that followed (under
    stop-gradient). Teacher forcing trains one step from true latents only; a plan is scored on
    the model's own predictions ``horizon`` blocks deep, where errors compound.

    The mean runs over ``z_v``'s and ``z_p``'s features alike, so ``z_p`` weighs ``Dp / (Dv + Dp)``
    of it (10 of 394 for ``cpu-push``); ``proprio_weight`` multiplies each ``z_p`` feature's squared
    error (1: the plain mean), e.g. ``Dv / Dp`` to weigh the proprio as much as the image.
    """
    if windows.shape[1] < horizon + 1:
        raise ValueError(f"a {horizon}-step rollout needs windows of {horizon + 1} frames, got {windows.shape[1]}")
    windows = windows[:, : horizon + 1]
    z_v, z_p = encode_frames(model, windows)  # (B, H + 1, ...)
    z_a = model.encode_action_raw(windows["action"][:, :horizon])  # (B, H, Da)
    pred_v, pred_p = model.rollout(z_v[:, :1], z_p[:, :1] if z_p is not None else None, z_a, horizon)
    sq = (pred_v - z_v[:, 1:].detach()).pow(2).flatten(2)  # (B, H, Dv)
    if pred_p is not None:
        sq = torch.cat([sq, proprio_weight * (pred_p - z_p[:, 1:].detach()).pow(2)], -1)
    return sq.mean()


def pretraining_loss(
    model,
    windows: TensorDictBase,
    *,
    variance_weight: float = 10.0,
    covariance_weight: float = 1.0,
    visual_variance_weight: float | None = None,
    visual_covariance_weight: float | None = None,
    group_key: str | None = None,
    detach_targets: bool = False,
    decoder: PixelDecoder | None = None,
    reconstruction_weight: float = 0.0,
    reconstruction_frames: int = 64,
    straightening_weight: float = 0.0,
    rollout_steps: int = 0,
    rollout_weight: float = 1.0,
    rollout_proprio_weight: float = 1.0,
    object_weight: float = 0.0,
    object_key: str = "object",
) -> tuple[torch.Tensor, dict[str, float]]:
    """Loss on dense windows ``(B, K + 1)`` of ``pixels``, ``proprio``, ``action``.

    Returns the total loss and its parts (``pred``: the latent prediction MSE over visual +
    proprio features, ``var``, ``cov``; with a ``decoder``, ``recon``: the pixel MSE of the
    ``reconstruction_frames`` frames spread over the batch, added with ``reconstruction_weight``).
    ``visual_variance_weight`` / ``visual_covariance_weight`` weigh the VCReg terms of ``z_v``
    apart from those of ``z_p`` (``None``: the shared weights), so that reconstruction alone can
    shape ``z_v`` while VCReg keeps ``z_p`` spread. ``group_key`` (e.g. ``"layout"``) names a
    per-frame scene id in ``windows``: VCReg then measures spread within scenes (:func:`vcreg`).
    ``straightening_weight`` adds :func:`straightening` of each window's ``z_v`` (part ``straight``).
    Windows may carry a frozen encoder's precomputed ``z_v`` instead of ``pixels``.
    ``rollout_steps`` ``H > 0`` adds ``rollout_weight`` times :func:`rollout_error` of an
    ``H``-step open-loop rollout (part ``rollout``); the windows then hold ``max(K, H) + 1``
    frames, of which the teacher-forced terms use the first ``K + 1``; ``rollout_proprio_weight``
    weighs its ``z_p`` features (:func:`rollout_error`'s ``proprio_weight``).
    """
    full = windows
    windows = windows[:, : model.config.history + 1]
    frames, index = window_frames(windows, model.config.history)
    errors, (z_v, z_p) = latent_prediction_errors(
        model, frames, index, detach_targets=detach_targets, return_latents=True
    )
    pred = errors.mean()
    groups = frames[group_key] if group_key is not None else None  # (F,)
    token_groups = groups
    if groups is not None and z_v.dim() == 3:  # patch tokens (F, P, Dv): every token of a frame is in its scene
        token_groups = groups.repeat_interleave(z_v.shape[1])
    n_obj = model.config.object_dims
    var_v, cov_v = vcreg(z_v.flatten(0, -2)[:, : z_v.shape[-1] - n_obj], groups=token_groups)
    wv = variance_weight if visual_variance_weight is None else visual_variance_weight
    wc = covariance_weight if visual_covariance_weight is None else visual_covariance_weight
    loss = pred + wv * var_v + wc * cov_v
    var, cov = var_v, cov_v
    if z_p is not None:
        var_p, cov_p = vcreg(z_p, groups=groups)
        loss = loss + variance_weight * var_p + covariance_weight * cov_p
        var, cov = var + var_p, cov + cov_p
    parts = {"pred": float(pred.detach()), "var": float(var.detach()), "cov": float(cov.detach())}
    if object_weight:
        if not n_obj or object_key not in frames.keys():
            raise ValueError(f"object_weight needs a model with an object block and {object_key!r} targets in the windows")
        target = frames[object_key].to(z_v.dtype)  # (F, object_dims)
        obj = (model.object_block(z_v) - target).pow(2).mean()
        loss = loss + object_weight * obj
        parts["object"] = float(obj.detach())
    if straightening_weight:
        straight = straightening(z_v.reshape(windows.shape[0], windows.shape[1], *z_v.shape[1:]))
        loss = loss + straightening_weight * straight
        parts["straight"] = float(straight.detach())
    if rollout_steps:
        rollout = rollout_error(model, full, rollout_steps, rollout_proprio_weight)
        loss = loss + rollout_weight * rollout
        parts["rollout"] = float(rollout.detach())
    if decoder is not None:
        pick = torch.linspace(0, z_v.shape[0] - 1, min(reconstruction_frames, z_v.shape[0])).long()
        recon = reconstruction_loss(decoder, z_v[pick], frames["pixels"][pick])
        loss = loss + reconstruction_weight * recon
        parts["recon"] = float(recon.detach())
    return loss, parts


def mlp_dynamics_loss(predictor: nn.Module, obj: torch.Tensor, z_p: torch.Tensor, z_a: torch.Tensor,
                      next_obj: torch.Tensor, next_z_p: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
    """One-step loss of a predictor's MLP dynamics on block transitions of frozen latents.

    ``obj (N, object_dims)`` is the object block as ``z_v`` holds it (scaled), ``z_p (N, Dp)``,
    ``z_a (N, Da)`` the encoded action block, ``next_*`` the latents one block later. The object
    MLP (:class:`~sandwich_rl.networks.ObjectDynamics`) is scored on the block's change in its
    grounded units (divided by the scale, as the state reference learns the state's change), the
    proprio MLP (``object_dynamics == "mlp+proprio"``), when the predictor has one, on ``z_p``'s
    change. Neither reads the transformer, so the pair is fitted on transitions alone, as cheaply
    as the state reference (``recipes/fit_dynamics.py``).

    Returns the summed loss and its parts (``object``, ``proprio``).

    Examples:
        >>> from sandwich_rl import WorldModelConfig
        >>> from sandwich_rl.networks import Predictor
        >>> cfg = WorldModelConfig.preset("tiny", object_dims=2, object_dynamics="mlp+proprio")
        >>> pred = Predictor(cfg)
        >>> obj, z_p, z_a = torch.zeros(8, 2), torch.zeros(8, cfg.proprio_dim), torch.zeros(8, cfg.action_dim)
        >>> loss, parts = mlp_dynamics_loss(pred, obj, z_p, z_a, obj, z_p)
        >>> sorted(parts), bool(loss >= 0)
        (['object', 'proprio'], True)
    """
    dyn = getattr(predictor, "object_dynamics", None)
    if dyn is None:
        raise ValueError("this predictor has no MLP dynamics to fit (its config's object_dynamics is 'transformer')")
    scale = dyn.scale.to(obj.dtype)
    parts = {}
    object_loss = ((dyn(obj, torch.cat([z_p, z_a], -1)) - next_obj) / scale).pow(2).mean()  # as readout calls it
    loss, parts["object"] = object_loss, float(object_loss.detach())
    proprio = getattr(predictor, "proprio_dynamics", None)
    if proprio is not None:
        proprio_loss = (proprio(z_p, torch.cat([obj / scale, z_a], -1)) - next_z_p).pow(2).mean()
        loss = loss + proprio_loss
        parts["proprio"] = float(proprio_loss.detach())
    return loss, parts
