"""The network blocks of the world models: image and vector encoders, attention, block, predictor.

:class:`~sandwich_rl.JEPAWorldModel` and :class:`~sandwich_rl.PatchWorldModel` are built from
these; the models themselves (their stages, rollout and checkpoint format) are in
``sandwich_rl.world_model`` and ``sandwich_rl.patch_model``. The attribute names of each block
are the checkpoints' state-dict keys (``predictor.blocks.0.attn.to_qkv.weight``).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import nn

from sandwich_rl.config import WorldModelConfig

__all__ = ["Attention", "Block", "ImageEncoder", "ObjectBlockHead", "ObjectDynamics", "ObjectToken", "Predictor", "ResBlock", "VectorEncoder",
           "check_trailing_shape", "conv_stage", "image_batch"]


def check_trailing_shape(name: str, x: torch.Tensor, expected: tuple[int, ...]) -> None:
    if x.dim() < len(expected) or tuple(x.shape[x.dim() - len(expected):]) != expected:
        raise ValueError(
            f"{name} must have trailing shape {expected}, got tensor of shape {tuple(x.shape)}"
        )


def image_batch(pixels: torch.Tensor, size: int) -> tuple[torch.Tensor, torch.Size]:
    """Frames ``(..., size, size, 3)`` (uint8, or float in [0, 1]) → ``(B, 3, H, W)`` floats in
    [0, 1] and the leading shape ``(...)``; a frame of another shape raises a ``ValueError``."""
    check_trailing_shape("pixels", pixels, (size, size, 3))
    lead = pixels.shape[:-3]
    x = pixels.reshape(-1, size, size, 3)
    if x.dtype == torch.uint8:
        x = x.float() / 255.0
    else:
        x = x.float()
        if x.device.type != "meta" and x.numel() and not (x.min() >= 0 and x.max() <= 1):
            raise ValueError(f"float pixels must lie in [0, 1], got values in [{float(x.min()):.4g}, {float(x.max()):.4g}]"
                             " (frames of 0-255 intensities: pass them as uint8)")
    return rearrange(x, "b h w c -> b c h w"), lead


class ResBlock(nn.Module):
    """Downsampling residual block (AdaJEPA's ResNet stage): BatchNorm and LeakyReLU."""

    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride=2, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.shortcut = nn.Sequential(nn.Conv2d(cin, cout, 1, stride=2, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x):
        h = F.leaky_relu(self.bn1(self.conv1(x)), 0.2)
        return F.leaky_relu(self.bn2(self.conv2(h)) + self.shortcut(x), 0.2)


def conv_stage(cin: int, cout: int) -> nn.Module:
    return nn.Sequential(nn.Conv2d(cin, cout, 4, stride=2, padding=1), nn.GroupNorm(min(8, cout), cout), nn.SiLU())


class ObjectBlockHead(nn.Module):
    """A projection head whose output ends in an object block: ``[rest(h); scale * object(h)]``
    (``scale``: one factor, or one per object feature).

    ``rest`` is the usual head (ending in LayerNorm); ``object`` a small MLP without a norm, whose
    output pretraining grounds in the task's object state (the push block's pose), so that the
    latent holds the object in a form the predictor's loss and the planner's distance weigh by
    ``scale``. Both are the encoder's head: the ``enclast`` arms adapt them together.

    Examples:
        >>> head = ObjectBlockHead(nn.Linear(8, 6), nn.Linear(8, 2), scale=10.0)
        >>> head(torch.zeros(3, 8)).shape
        torch.Size([3, 8])
    """

    def __init__(self, rest: nn.Module, object_head: nn.Module, scale: float | tuple[float, ...]):
        super().__init__()
        self.rest, self.object = rest, object_head
        self.register_buffer("scale", torch.as_tensor(scale, dtype=torch.float32), persistent=False)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        obj = self.object(h)
        return torch.cat([self.rest(h), self.scale.to(obj.dtype) * obj], -1)  # (B, visual_dim)


class ObjectToken(nn.Module):
    """A patch encoder's object token: flattened backbone features ``(B, F)`` → one token
    ``(B, 1, visual_dim)`` = ``[0, ..., 0; scale * mlp(h)]``.

    The patch-token counterpart of :class:`ObjectBlockHead`: the last ``object_dims`` features
    hold the object block pretraining grounds in the task's object state, the rest are zeros so
    that the token weighs in the prediction loss and the planner's distance through its block
    alone.

    Examples:
        >>> token = ObjectToken(nn.Linear(8, 2), visual_dim=6, scale=10.0)
        >>> token(torch.ones(3, 8)).shape
        torch.Size([3, 1, 6])
        >>> bool((token(torch.ones(3, 8))[..., :4] == 0).all())
        True
    """

    def __init__(self, mlp: nn.Module, visual_dim: int, scale: float | tuple[float, ...]):
        super().__init__()
        self.mlp, self.visual_dim = mlp, visual_dim
        self.register_buffer("scale", torch.as_tensor(scale, dtype=torch.float32), persistent=False)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        obj = self.scale.to(h.dtype) * self.mlp(h)  # (B, object_dims)
        return F.pad(obj, (self.visual_dim - obj.shape[-1], 0)).unsqueeze(-2)


class ImageEncoder(nn.Module):
    """Frames ``(..., H, W, 3)`` (uint8, or float in [0, 1]) → one ``visual_dim`` token per frame.

    A backbone of downsampling stages, then the projection head
    ``Linear(flat, head_hidden) → GELU → Linear(head_hidden, visual_dim) → LayerNorm``
    (the "enclast" part AdaJEPA adapts). Pixels are normalised with mean 0.5 and std 0.5.

    Examples:
        >>> import torch
        >>> encoder = ImageEncoder(WorldModelConfig.preset("tiny"))
        >>> encoder(torch.zeros(2, 5, 16, 16, 3, dtype=torch.uint8)).shape  # any leading dims
        torch.Size([2, 5, 384])
    """

    def __init__(self, config: WorldModelConfig):
        super().__init__()
        if config.encoder not in ("resnet", "conv"):
            raise ValueError(f"encoder {config.encoder!r} gives patch tokens: build a sandwich_rl.PatchWorldModel")
        self.image_size = config.image_size
        chans = (3, *config.encoder_channels)
        stage = ResBlock if config.encoder == "resnet" else conv_stage
        self.backbone = nn.Sequential(*(stage(a, b) for a, b in zip(chans[:-1], chans[1:])))
        flat = chans[-1] * config.encoder_grid**2
        self.spatial = config.head == "spatial"
        if self.spatial:  # (B, C, g, g) → (B, visual_dim / g², g, g) → (B, visual_dim)
            cells = config.visual_dim // config.encoder_grid**2
            self.head = nn.Sequential(nn.Conv2d(chans[-1], cells, 1), nn.Flatten(1), nn.LayerNorm(config.visual_dim))
            return
        mlp = lambda out: [nn.Linear(flat, config.head_hidden), nn.GELU(), nn.Linear(config.head_hidden, out)]  # noqa: E731
        rest = config.visual_dim - config.object_dims
        self.head = nn.Sequential(*mlp(rest), nn.LayerNorm(rest))
        if config.object_dims:
            self.head = ObjectBlockHead(self.head, nn.Sequential(*mlp(config.object_dims)), config.object_scale)

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        x, lead = image_batch(pixels, self.image_size)
        h = self.backbone((x - 0.5) / 0.5)  # (B, C, g, g)
        z = self.head(h if self.spatial else h.flatten(1))  # (B, visual_dim)
        return z.reshape(*lead, -1)


class VectorEncoder(nn.Module):
    """Per-frame linear map + LayerNorm (a Conv1d with kernel 1 in AdaJEPA).

    ``mean``/``std`` buffers standardise the raw input; pretraining fits them from data.
    """

    def __init__(self, in_shape: tuple[int, ...], out_dim: int, name: str):
        super().__init__()
        self.in_shape = tuple(in_shape)
        self.name = name
        n = 1
        for s in self.in_shape:
            n *= s
        self.register_buffer("mean", torch.zeros(n))
        self.register_buffer("std", torch.ones(n))
        self.proj = nn.Linear(n, out_dim)
        self.norm = nn.LayerNorm(out_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        check_trailing_shape(self.name, x, self.in_shape)
        x = x.flatten(x.dim() - len(self.in_shape)).float()
        return self.norm(self.proj((x - self.mean) / self.std))

    @torch.no_grad()
    def invert(self, z: torch.Tensor) -> torch.Tensor:
        """The raw input ``(..., *in_shape)`` whose encoding is nearest ``z (..., out_dim)``.

        LayerNorm drops its input's mean ``m`` and scale ``s``, but with ``u = (z - beta) / gamma``
        the pre-norm features are ``s u + m``, and ``proj(x) = s u + m`` is linear in
        ``(x, s, m)``: one least-squares solve per vector. It is exact for an encoding
        (``out_dim >= n + 2``) and the nearest reading for a predicted latent, which need not be
        an encoding of anything.
        """
        w, b = self.proj.weight.float(), self.proj.bias.float()  # (D, n), (D,)
        d, n = w.shape
        if d < n + 2:
            raise ValueError(f"{self.name} encoder of width {d} cannot be inverted for {n} inputs (needs {n + 2})")
        lead = z.shape[:-1]
        u = ((z.float() - self.norm.bias) / self.norm.weight).reshape(-1, d, 1)
        a = torch.cat([w.expand(u.shape[0], d, n), -u, -torch.ones_like(u)], -1)  # (B, D, n + 2)
        sol = torch.linalg.lstsq(a, (-b).expand(u.shape[0], d).unsqueeze(-1)).solution[..., :n, 0]
        return (sol * self.std + self.mean).reshape(*lead, *self.in_shape)

    @torch.no_grad()
    def restandardise(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        """Sets new ``mean``/``std`` buffers and refolds ``proj`` so the encoder's output is unchanged.

        ``W ((x - m0) / s0) + b == W' ((x - m1) / s1) + b'`` with ``W' = W s1 / s0`` and
        ``b' = b + W (m1 - m0) / s0``: a trained encoder keeps its function while its input units
        change (e.g. the planner's action units, :attr:`JEPAWorldModel.action_statistics`).
        """
        mean = torch.as_tensor(mean, dtype=self.mean.dtype, device=self.mean.device).reshape(self.mean.shape)
        std = torch.as_tensor(std, dtype=self.std.dtype, device=self.std.device).reshape(self.std.shape)
        if not (torch.isfinite(mean).all() and torch.isfinite(std).all() and (std > 0).all()):
            raise ValueError(f"{self.name} statistics must be finite with std > 0, got mean {mean}, std {std}")
        self.proj.bias.add_(self.proj.weight @ ((mean - self.mean) / self.std))
        self.proj.weight.mul_(std / self.std)
        self.mean.copy_(mean)
        self.std.copy_(std)


class Attention(nn.Module):
    """Pre-LN multi-head attention over the tokens of a context and the cached keys and values of earlier ones."""

    def __init__(self, dim: int, heads: int, head_dim: int, dropout: float):
        super().__init__()
        self.heads = heads
        self.dropout = dropout
        self.norm = nn.LayerNorm(dim)
        self.to_qkv = nn.Linear(dim, 3 * heads * head_dim, bias=False)
        self.to_out = nn.Sequential(nn.Linear(heads * head_dim, dim), nn.Dropout(dropout))

    def forward(self, x, mask, num_queries=None, past=None):
        """Attention of ``x``'s tokens (the last ``num_queries`` of them) over ``past`` and ``x``.

        ``past`` holds the keys and values ``(B, H, n, d)`` of earlier tokens, or ``(G, H, n, d)``
        shared by each of ``G`` contiguous row blocks of the batch (``G = 1``: by all of it). Returns the output and the keys and values of all the tokens seen.
        """
        q, k, v = (rearrange(t, "b n (h d) -> b h n d", h=self.heads) for t in self.to_qkv(self.norm(x)).chunk(3, -1))
        if past is not None:
            b, pb = x.shape[0], past[0].shape[0]
            grow = (lambda t: t.expand(b, -1, -1, -1)) if pb == 1 else (lambda t: t.repeat_interleave(b // pb, 0))
            k = torch.cat([grow(past[0]), k], dim=2)  # (B, H, n_past + n, d)
            v = torch.cat([grow(past[1]), v], dim=2)
        if num_queries is not None:
            q = q[:, :, -num_queries:]
        out = F.scaled_dot_product_attention(
            q, k, v, attn_mask=mask, dropout_p=self.dropout if self.training else 0.0
        )
        return self.to_out(rearrange(out, "b h n d -> b n (h d)")), (k, v)


class Block(nn.Module):
    """Pre-LN transformer block: ``x + attn(LN x)``, then ``x + mlp(LN x)``."""

    def __init__(self, dim: int, heads: int, head_dim: int, mlp_dim: int, dropout: float):
        super().__init__()
        self.attn = Attention(dim, heads, head_dim, dropout)
        self.mlp = nn.Sequential(
            nn.LayerNorm(dim),
            nn.Linear(dim, mlp_dim),
            nn.GELU(),
            nn.Dropout(dropout),
            nn.Linear(mlp_dim, dim),
            nn.Dropout(dropout),
        )

    def forward(self, x, mask=None, num_queries=None, past=None):
        skip = x if num_queries is None else x[:, -num_queries:]
        h, kv = self.attn(x, mask, num_queries, past)
        x = skip + h
        return x + self.mlp(x), kv


class ObjectDynamics(nn.Module):
    """The object block's dynamics: a frame's object block (divided by ``scale``), ``z_p`` and
    ``z_a`` → the block's next value, ``obj + scale * mlp(obj / scale, z_p, z_a)``.

    An MLP with three hidden layers that predicts the *change* of the block over one action
    block, the form in which the push tasks' state reference learns the same transitions
    (``scripts/diagnostics/oracle_planning.py``: a 5-block rollout error of 33 px on held-out
    windows, 37 px when it reads a grounded encoder's object block instead of the state, against
    53 px for the transformer predictor on that block; see ``docs/pushing.md``).

    Examples:
        >>> dyn = ObjectDynamics(object_dims=6, context_dims=20, width=16, scale=24.0)
        >>> obj, ctx = torch.zeros(4, 3, 6), torch.zeros(4, 3, 20)
        >>> dyn(obj, ctx).shape
        torch.Size([4, 3, 6])
    """

    def __init__(self, object_dims: int, context_dims: int, width: int, scale: float | tuple[float, ...]):
        super().__init__()
        self.register_buffer("scale", torch.as_tensor(scale, dtype=torch.float32), persistent=False)
        self.net = nn.Sequential(nn.Linear(object_dims + context_dims, width), nn.GELU(),
                                 nn.Linear(width, width), nn.GELU(),
                                 nn.Linear(width, width), nn.GELU(), nn.Linear(width, object_dims))

    def forward(self, obj: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        """``obj (..., object_dims)`` (as ``z_v`` holds it), ``context (..., context_dims)`` → next ``obj``."""
        scale = self.scale.to(obj.dtype)  # the factors keep the block's dtype (bf16 under autocast)
        return obj + scale * self.net(torch.cat([obj / scale, context], -1))


class Predictor(nn.Module):
    """Frame-causal transformer over up to ``K`` frames of ``P`` tokens each.

    ``forward(z_v, z_p, z_a)`` builds tokens ``[z_v; z_p; z_a]`` (``z_p``/``z_a`` tiled over
    patches), adds a learned position embedding, and returns the visual and proprio parts of
    the prediction at every position: ``pred[t]`` predicts frame ``t + 1``. A frame's tokens see
    the tokens of all frames up to its own. With ``last_only=True`` only the last frame's
    prediction is computed (the final block evaluates queries for that frame alone). With
    ``config.object_dynamics == "mlp"`` the object block of each prediction comes from
    :class:`ObjectDynamics` on the frame's own tokens instead of the transformer's output; with
    ``"mlp+proprio"`` ``pred_z_p`` too, from a second one.

    Examples:
        >>> import torch
        >>> cfg = WorldModelConfig.preset("tiny")
        >>> predictor = Predictor(cfg).eval()
        >>> z_v, z_p, z_a = (torch.randn(4, 3, d) for d in (cfg.visual_dim, cfg.proprio_dim, cfg.action_dim))
        >>> pred_v, pred_p = predictor(z_v, z_p, z_a)
        >>> pred_v.shape, pred_p.shape
        (torch.Size([4, 3, 384]), torch.Size([4, 3, 10]))
        >>> last_v, _ = predictor(z_v, z_p, z_a, last_only=True)
        >>> torch.allclose(last_v[:, -1], pred_v[:, -1], atol=1e-5)
        True
    """

    def __init__(self, config: WorldModelConfig):
        super().__init__()
        self.config = config
        dim = config.token_dim
        self.pos_embedding = nn.Parameter(0.02 * torch.randn(1, config.history * config.num_patches, dim))
        # a patch model's object token: its own positions, so that adding it leaves the cells' as trained
        self.object_pos_embedding = (nn.Parameter(0.02 * torch.randn(1, config.history, dim))
                                     if config.object_token else None)
        self.dropout = nn.Dropout(config.dropout)
        self.blocks = nn.ModuleList(
            Block(dim, config.heads, config.head_dim, config.mlp_dim, config.dropout) for _ in range(config.depth)
        )
        self.norm = nn.LayerNorm(dim)
        if config.object_dynamics in ("mlp", "mlp+proprio"):
            self.object_dynamics = ObjectDynamics(config.object_dims, dim - config.visual_dim,
                                                  config.object_dynamics_width, config.object_scales)
        if config.object_dynamics == "mlp+proprio":  # z_p's change from z_p, the object block / scale and z_a
            self.proprio_dynamics = ObjectDynamics(config.proprio_dim, config.object_dims + config.action_dim,
                                                   config.object_dynamics_width, 1.0)

    def tokens(self, z_v, z_p, z_a) -> torch.Tensor:
        """``(B, T, [P,] ·)`` latents → tokens ``(B, T, P, D)``."""
        cfg = self.config
        if cfg.num_patches == 1:
            z_v = z_v.unsqueeze(-2)  # (B, T, 1, Dv)
        patches = z_v.shape[-2]
        parts = [z_v]
        if cfg.has_proprio:
            parts.append(z_p.unsqueeze(-2).expand(*z_p.shape[:-1], patches, z_p.shape[-1]))
        parts.append(z_a.unsqueeze(-2).expand(*z_a.shape[:-1], patches, z_a.shape[-1]))
        return torch.cat(parts, dim=-1)

    def forward(self, z_v, z_p, z_a, last_only: bool = False):
        tok = self.tokens(z_v, z_p, z_a)  # (B, T, P, D)
        if tok.shape[1] > self.config.history:
            raise ValueError(f"predictor context is at most {self.config.history} frames, got {tok.shape[1]}")
        x, _ = self.attend(tok, last_only=last_only)
        return self.readout(x, tok[:, -1:] if last_only else tok)

    def attend(self, tok: torch.Tensor, past: list | None = None, last_only: bool = False):
        """Runs the blocks on the tokens ``(B, n, P, D)`` of ``n`` frames that follow ``past``.

        ``past`` is what an earlier call returned for the frames before these (per block, their
        keys and values, batch ``B`` or 1); the new frames take the next positions. This is how
        a rollout computes each token once: frames keep their hidden states while the window
        grows, and frames shared by every candidate are computed once (batch 1, or one row per
        episode block).

        Returns the normalised outputs ``(B, n or 1, P, D)`` and the keys and values of all the
        frames seen, for the next call.
        """
        b, n, p, _ = tok.shape
        start = 0 if past is None else past[0][0].shape[2] // p  # frames before these
        x = self.dropout(rearrange(tok, "b t p d -> b (t p) d") + self.positions()[:, start * p : (start + n) * p])
        key_frame = torch.arange(start + n, device=x.device).repeat_interleave(p)
        mask = key_frame[None, :] <= key_frame[start * p :, None]  # (n*P, (start+n)*P): query frame ≥ key frame
        mask = mask if n > 1 else None  # the last frame's queries see every key
        caches = []
        for i, block in enumerate(self.blocks):
            kv = None if past is None else past[i]
            if last_only and i == len(self.blocks) - 1:
                x, kv = block(x, None, num_queries=p, past=kv)
            else:
                x, kv = block(x, mask, past=kv)
            caches.append(kv)
        return rearrange(self.norm(x), "b (t p) d -> b t p d", p=p), caches

    def positions(self) -> torch.Tensor:
        """The position embedding of a full context ``(1, K * frame_tokens, D)``, frame by frame."""
        if self.object_pos_embedding is None:
            return self.pos_embedding
        cells = rearrange(self.pos_embedding, "1 (k p) d -> 1 k p d", k=self.config.history)
        return rearrange(torch.cat([cells, self.object_pos_embedding.unsqueeze(-2)], -2), "1 k p d -> 1 (k p) d")

    def readout(self, x: torch.Tensor, tok: torch.Tensor | None = None):
        """Normalised outputs ``(B, T, P, D)`` → ``pred_z_v`` ``(B, T, [P,] Dv)``, ``pred_z_p`` ``(B, T, Dp)``.

        ``tok`` are the input tokens of the same frames, which :class:`ObjectDynamics` reads
        (needed with ``object_dynamics == "mlp"``).
        """
        cfg = self.config
        pred_v = x[..., : cfg.visual_dim]
        if cfg.object_dynamics != "transformer":
            if tok is None:
                raise ValueError(f"a predictor with object_dynamics {cfg.object_dynamics!r} reads the input tokens: pass tok")
            d, v = cfg.object_dims, cfg.visual_dim
            if cfg.object_token:  # the object token's block alone; the cells stay the transformer's
                obj = self.object_dynamics(tok[..., -1:, v - d : v], tok[..., -1:, v:])
                pred_v = torch.cat([pred_v[..., :-1, :], F.pad(obj, (v - d, 0))], -2)
            else:
                obj = self.object_dynamics(tok[..., v - d : v], tok[..., v:])
                pred_v = torch.cat([pred_v[..., : v - d], obj], -1)
        elif cfg.object_token:  # the object token's rest is zero by construction
            d, v = cfg.object_dims, cfg.visual_dim
            pred_v = torch.cat([pred_v[..., :-1, :], F.pad(pred_v[..., -1:, v - d :], (v - d, 0))], -2)
        pred_p = None
        if cfg.has_proprio and cfg.object_dynamics != "mlp+proprio":
            pred_p = x[..., cfg.visual_dim : cfg.observation_dim].mean(-2)
        if cfg.object_dynamics == "mlp+proprio":
            d, v, o = cfg.object_dims, cfg.visual_dim, cfg.observation_dim
            frame = tok.mean(-2)  # z_v's object block, z_p and z_a are the same in every patch token
            pred_p = self.proprio_dynamics(frame[..., v:o], torch.cat([frame[..., v - d : v] / self.object_dynamics.scale.to(frame.dtype),
                                                                        frame[..., o:]], -1))
        if cfg.num_patches == 1:
            pred_v = pred_v.squeeze(-2)
        return pred_v, pred_p
