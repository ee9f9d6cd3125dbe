"""The DINO-WM-style world model (paper §III-A): patch tokens per frame, no proprio, no projection head.

:class:`PatchWorldModel` is a :class:`~sandwich_rl.JEPAWorldModel` whose image encoder returns
``P`` tokens of 384 per frame instead of one; the action block is encoded to 10 dims and tiled
onto every token, and the same frame-causal predictor, rollout, planning cost and checkpoint
format apply to the ``K x P`` tokens of a context::

    pixels (H, W, 3) uint8 ─ image_encoder ─→ z_v (P, 384) ─┐
    action (5, 5)          ─ action_encoder ─→ z_a (10)     ─┴─ predictor ─→ pred_z_v (P, 384)

Two patch encoders:

- ``encoder="dinov2"``: DINOv2 ViT-S/14 (:class:`DINOv2ViT`), frozen, 256 patches at 224 px.
  No weights can be downloaded here: :func:`load_dinov2` reads a local torch-hub or Hugging Face
  file, and :meth:`PatchWorldModel.load_dinov2` puts it into a model.
- ``encoder="patch"``: a small conv encoder this project trains itself (the CPU default): the
  stride-2 GroupNorm stages of the maze model, then a per-cell ``Linear → LayerNorm`` to 384.
"""
from __future__ import annotations

import re
from pathlib import Path

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import nn

from sandwich_rl.config import DINOV2_PATCH, PATCH_ENCODERS, WorldModelConfig
from sandwich_rl.networks import ObjectToken, Predictor, VectorEncoder, conv_stage, image_batch
from sandwich_rl.world_model import CheckpointError, JEPAWorldModel, read_safetensors

__all__ = ["PatchWorldModel", "DINOv2ViT", "DINOv2Encoder", "ConvPatchEncoder", "load_dinov2"]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
VIT_WIDTHS = {384: "ViT-S", 768: "ViT-B", 1024: "ViT-L", 1536: "ViT-g"}
IGNORED_KEYS = ("mask_token",)  # DINOv2's masked-image-modelling token: unused for features


class _LayerScale(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.gamma = nn.Parameter(1e-5 * torch.ones(dim))

    def forward(self, x):
        return x * self.gamma


class _ViTAttention(nn.Module):
    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x):
        q, k, v = rearrange(self.qkv(x), "b n (three h d) -> three b h n d", three=3, h=self.heads)
        return self.proj(rearrange(F.scaled_dot_product_attention(q, k, v), "b h n d -> b n (h d)"))


class _ViTMlp(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x):
        return self.fc2(self.act(self.fc1(x)))


class _ViTBlock(nn.Module):
    def __init__(self, dim: int, heads: int, mlp_ratio: int):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = _ViTAttention(dim, heads)
        self.ls1 = _LayerScale(dim)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = _ViTMlp(dim, mlp_ratio * dim)
        self.ls2 = _LayerScale(dim)

    def forward(self, x):
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class _PatchEmbed(nn.Module):
    def __init__(self, patch: int, dim: int):
        super().__init__()
        self.proj = nn.Conv2d(3, dim, patch, stride=patch)

    def forward(self, x):
        return rearrange(self.proj(x), "b c h w -> b (h w) c")


class DINOv2ViT(nn.Module):
    """DINOv2 ViT-S/14 without registers, named as the torch-hub state dict names its weights.

    Patch embedding 14 px, width 384, 12 blocks of 6 heads, MLP 1536, layer scale, a cls token,
    LayerNorm eps 1e-6. The learned position embedding is stored for the 37 x 37 grid of the
    released checkpoints (518 px) and resized bicubically to the input's grid (16 x 16 at
    224 px); the released model does the same with a slightly different scale-factor rounding.

    ``forward`` takes normalised images ``(B, 3, H, W)`` and returns the final-LayerNorm patch
    tokens ``(B, (H/14)(W/14), 384)`` (DINOv2's ``x_norm_patchtokens``, what DINO-WM uses).

    Examples:
        >>> vit = DINOv2ViT()
        >>> sum(p.numel() for p in vit.parameters())
        22056192
        >>> vit(torch.zeros(1, 3, 28, 42)).shape
        torch.Size([1, 6, 384])
    """

    def __init__(self, dim: int = 384, depth: int = 12, heads: int = 6, mlp_ratio: int = 4,
                 patch: int = DINOV2_PATCH, pos_grid: int = 37):
        super().__init__()
        self.patch, self.pos_grid = patch, pos_grid
        self.patch_embed = _PatchEmbed(patch, dim)
        self.cls_token = nn.Parameter(1e-6 * torch.randn(1, 1, dim))
        self.pos_embed = nn.Parameter(0.02 * torch.randn(1, 1 + pos_grid**2, dim))
        self.blocks = nn.ModuleList(_ViTBlock(dim, heads, mlp_ratio) for _ in range(depth))
        self.norm = nn.LayerNorm(dim, eps=1e-6)

    def position_embedding(self, grid_h: int, grid_w: int) -> torch.Tensor:
        """The position embedding ``(1, 1 + grid_h * grid_w, dim)`` for an input grid."""
        cls_pos, patch_pos = self.pos_embed[:, :1], self.pos_embed[:, 1:]
        if (grid_h, grid_w) == (self.pos_grid, self.pos_grid):
            return self.pos_embed
        grid = rearrange(patch_pos, "1 (h w) d -> 1 d h w", h=self.pos_grid)
        grid = F.interpolate(grid, size=(grid_h, grid_w), mode="bicubic", align_corners=False)
        return torch.cat([cls_pos, rearrange(grid, "1 d h w -> 1 (h w) d")], dim=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h, w = x.shape[-2] // self.patch, x.shape[-1] // self.patch
        tok = self.patch_embed(x)  # (B, h*w, D)
        tok = torch.cat([self.cls_token.expand(tok.shape[0], -1, -1), tok], dim=1)  # (B, 1 + h*w, D)
        tok = tok + self.position_embedding(h, w)
        for block in self.blocks:
            tok = block(tok)
        return self.norm(tok)[:, 1:]  # (B, h*w, D)


def _hf_to_hub(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Renames a Hugging Face ``Dinov2Model`` state dict to torch-hub names; ``q, k, v`` → ``qkv``.

    Keys it does not know keep their names, so the check that follows reports them.
    """
    fixed = {
        "embeddings.cls_token": "cls_token",
        "embeddings.mask_token": "mask_token",
        "embeddings.position_embeddings": "pos_embed",
        "embeddings.patch_embeddings.projection.weight": "patch_embed.proj.weight",
        "embeddings.patch_embeddings.projection.bias": "patch_embed.proj.bias",
        "layernorm.weight": "norm.weight",
        "layernorm.bias": "norm.bias",
    }
    per_layer = {
        "norm1": "norm1", "norm2": "norm2", "mlp.fc1": "mlp.fc1", "mlp.fc2": "mlp.fc2",
        "attention.output.dense": "attn.proj",
        "layer_scale1.lambda1": "ls1.gamma", "layer_scale2.lambda1": "ls2.gamma",
    }
    out, qkv = {}, {}
    for key, value in state.items():
        key = key.removeprefix("dinov2.")
        match = re.fullmatch(r"encoder\.layer\.(\d+)\.(.+)", key)
        if key in fixed:
            out[fixed[key]] = value
        elif match is None:
            out[key] = value
        else:
            i, rest = match.groups()
            qkv_match = re.fullmatch(r"attention\.attention\.(query|key|value)\.(weight|bias)", rest)
            name, _, leaf = rest.rpartition(".")
            if qkv_match:
                qkv.setdefault((i, qkv_match.group(2)), {})[qkv_match.group(1)] = (key, value)
            elif rest in per_layer:
                out[f"blocks.{i}.{per_layer[rest]}"] = value
            elif name in per_layer:
                out[f"blocks.{i}.{per_layer[name]}.{leaf}"] = value
            else:
                out[key] = value
    for (i, leaf), parts in qkv.items():
        if set(parts) == {"query", "key", "value"}:
            out[f"blocks.{i}.attn.qkv.{leaf}"] = torch.cat([parts[p][1] for p in ("query", "key", "value")])
        else:  # incomplete: keep the pieces under their own names, reported as unexpected
            out.update(dict(parts.values()))
    return out


def _read_state_dict(path: Path) -> dict[str, torch.Tensor]:
    if not path.is_file():
        raise CheckpointError(f"{path}: no such file")
    if path.suffix == ".safetensors":
        return read_safetensors(path)
    if path.suffix not in (".pth", ".pt", ".bin"):
        raise CheckpointError(f"{path}: expected a .pth, .pt, .bin or .safetensors file")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # a pickle with classes, or not a torch file at all
        raise CheckpointError(f"{path} is not a plain torch state dict: {err}") from err
    for wrapper in ("model", "state_dict", "teacher"):  # training checkpoints wrap the weights
        if isinstance(state, dict) and isinstance(state.get(wrapper), dict) and len(state) <= 3:
            state = state[wrapper]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise CheckpointError(f"{path} does not hold a state dict of tensors")
    return _backbone_of(state)


# DINOv2's own training checkpoints (``teacher_checkpoint.pth``) hold the teacher's backbone beside its heads
TRAINING_HEADS = ("dino_head.", "ibot_head.")


def _backbone_of(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """A DINOv2 training state ``backbone.* / dino_head.* / ibot_head.*`` → the backbone's weights
    under their own names (the heads dropped); any other state as it is.

    Examples:
        >>> sorted(_backbone_of({"backbone.pos_embed": torch.zeros(1), "dino_head.mlp.0.weight": torch.zeros(1)}))
        ['pos_embed']
        >>> sorted(_backbone_of({"pos_embed": torch.zeros(1), "backbone.x": torch.zeros(1)}))
        ['backbone.x', 'pos_embed']
    """
    if state and all(k.startswith(("backbone.", *TRAINING_HEADS)) for k in state) and any(
            k.startswith("backbone.") for k in state):
        return {k.removeprefix("backbone."): v for k, v in state.items() if k.startswith("backbone.")}
    return state


def _check_vit_state(state: dict[str, torch.Tensor], own: dict[str, torch.Tensor], source: str) -> None:
    width = state.get("patch_embed.proj.weight")
    if width is not None and width.shape[0] != own["patch_embed.proj.weight"].shape[0]:
        name = VIT_WIDTHS.get(width.shape[0], f"width {width.shape[0]}")
        raise CheckpointError(
            f"{source} is a {name} (patch_embed.proj.weight {tuple(width.shape)}), not the ViT-S/14 "
            f"(width 384) this encoder is"
        )
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own) - set(IGNORED_KEYS))
    if missing or unexpected:
        raise CheckpointError(
            f"{source} is not a DINOv2 ViT-S/14 state dict (torch-hub or Hugging Face Dinov2Model "
            f"names, no registers): missing {missing[:5]}{'...' if len(missing) > 5 else ''} "
            f"({len(missing)}), unexpected {unexpected[:5]}{'...' if len(unexpected) > 5 else ''} "
            f"({len(unexpected)})"
        )
    wrong = [(k, tuple(state[k].shape), tuple(v.shape)) for k, v in own.items() if state[k].shape != v.shape]
    if wrong:
        raise CheckpointError(f"{source}: wrong shapes (key, file, expected): {wrong[:5]}"
                              f"{'...' if len(wrong) > 5 else ''} ({len(wrong)})")


def load_dinov2(path: str | Path, model: DINOv2ViT | None = None) -> DINOv2ViT:
    """Loads DINOv2 ViT-S/14 weights from a local file into ``model`` (a new one by default).

    Reads ``.pth``/``.pt``/``.bin`` (``torch.load(weights_only=True)``) or ``.safetensors``, with
    torch-hub names (``blocks.0.attn.qkv.weight``, ``blocks.0.ls1.gamma``, ``pos_embed``; also
    under ``backbone.`` beside DINOv2's training heads, as its ``teacher_checkpoint.pth`` holds them) or
    Hugging Face ``Dinov2Model`` names (``encoder.layer.0.attention.attention.query.weight``,
    ``...layer_scale1.lambda1``, optionally under ``dinov2.``). ``mask_token`` is ignored.

    Raises:
        CheckpointError: naming what does not match (another ViT width, missing or unexpected
            keys, wrong shapes, an unreadable file).

    Examples:
        >>> import tempfile, os
        >>> vit = DINOv2ViT()
        >>> path = os.path.join(tempfile.mkdtemp(), "dinov2_vits14.pth")
        >>> torch.save(vit.state_dict(), path)
        >>> bool(torch.equal(load_dinov2(path).pos_embed, vit.pos_embed))
        True
    """
    path = Path(path)
    state = _read_state_dict(path)
    if any(k.removeprefix("dinov2.").startswith(("embeddings.", "encoder.layer.")) for k in state):
        state = _hf_to_hub(state)
    model = model if model is not None else DINOv2ViT()
    own = model.state_dict()
    _check_vit_state(state, own, str(path))
    with torch.no_grad():
        for key, value in own.items():
            value.copy_(state[key])
    return model


class DINOv2Encoder(nn.Module):
    """Frozen DINOv2 ViT-S/14: frames ``(..., H, W, 3)`` → patch tokens ``(..., P, 384)``.

    Pixels (uint8, or float in [0, 1]) are normalised with the ImageNet mean and std DINOv2 was
    trained with. Its parameters never require grad.

    Examples:
        >>> import torch
        >>> encoder = DINOv2Encoder(WorldModelConfig.preset("paper-cube"))  # random weights; see load_dinov2
        >>> encoder(torch.zeros(1, 224, 224, 3, dtype=torch.uint8)).shape  # 16 x 16 patches of 14 px
        torch.Size([1, 256, 384])
    """

    def __init__(self, config: WorldModelConfig):
        super().__init__()
        if config.visual_dim != 384:
            raise ValueError(f"DINOv2 ViT-S/14 tokens are 384-d, config.visual_dim is {config.visual_dim}")
        self.image_size = config.image_size
        self.vit = DINOv2ViT()
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self.requires_grad_(False)

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        x, lead = image_batch(pixels, self.image_size)
        x = (x - self.mean) / self.std
        return self.vit(x).reshape(*lead, -1, self.vit.norm.normalized_shape[0])  # (..., P, 384)


class ConvPatchEncoder(nn.Module):
    """Frames ``(..., H, W, 3)`` → one token per cell of a conv grid: ``(..., P, visual_dim)``.

    The stride-2 GroupNorm stages of ``encoder_channels`` (64 px → 4 x 4 for 4 stages), then
    ``Linear(channels, visual_dim) → LayerNorm`` per cell. Pixels are normalised with mean 0.5
    and std 0.5. Unlike the DINOv2 encoder it is trained by pretraining, then frozen like it.

    With ``config.object_dims`` an :class:`~sandwich_rl.networks.ObjectToken` follows the cells:
    an MLP (``Linear(flat, head_hidden) → GELU → Linear(head_hidden, object_dims)``) on the whole
    grid's features, whose output pretraining grounds in the object's state.

    Examples:
        >>> import torch
        >>> encoder = ConvPatchEncoder(WorldModelConfig.preset("cpu-cube"))
        >>> encoder(torch.zeros(2, 64, 64, 3, dtype=torch.uint8)).shape  # 4 x 4 cells
        torch.Size([2, 16, 384])
        >>> ConvPatchEncoder(WorldModelConfig.preset("tiny-cube", object_dims=10))(
        ...     torch.zeros(2, 16, 16, 3, dtype=torch.uint8)).shape  # the cells, then the object token
        torch.Size([2, 17, 384])
    """

    def __init__(self, config: WorldModelConfig):
        super().__init__()
        self.image_size = config.image_size
        chans = (3, *config.encoder_channels)
        self.backbone = nn.Sequential(*(conv_stage(a, b) for a, b in zip(chans[:-1], chans[1:])))
        self.proj = nn.Linear(chans[-1], config.visual_dim)
        self.norm = nn.LayerNorm(config.visual_dim)
        self.object_token = None
        if config.object_dims:
            flat = chans[-1] * config.encoder_grid**2
            mlp = nn.Sequential(nn.Linear(flat, config.head_hidden), nn.GELU(), nn.Linear(config.head_hidden, config.object_dims))
            self.object_token = ObjectToken(mlp, config.visual_dim, config.object_scale)

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        x, lead = image_batch(pixels, self.image_size)
        h = self.backbone((x - 0.5) / 0.5)  # (B, C, g, g)
        tokens = self.norm(self.proj(rearrange(h, "b c h w -> b (h w) c")))  # (B, P, Dv)
        if self.object_token is not None:
            tokens = torch.cat([tokens, self.object_token(h.flatten(1))], -2)  # (B, P + 1, Dv)
        return tokens.reshape(*lead, *tokens.shape[1:])  # (..., P[+1], Dv)


class PatchWorldModel(JEPAWorldModel, encoders=PATCH_ENCODERS):
    """DINO-WM-style world model (paper §III-A): :class:`JEPAWorldModel` with a patch-token encoder.

    Everything but the image encoder is :class:`JEPAWorldModel`'s: the frame-causal predictor
    over ``K x P`` tokens (a frame's tokens see all tokens of frames up to its own), the cached
    :meth:`rollout`, the checkpoint format. There is no proprio and no projection head, so the
    ``predlast``/``predfirst`` arms change predictor weights only and ``sandwich`` has 99,310
    parameters (``r_a`` 10 → 10, ``r_v_in``/``r_v_out`` per patch token, no ``r_p_out``).

    Args:
        config: a :class:`WorldModelConfig` with ``encoder="dinov2"`` or ``"patch"`` (or a
            preset name: ``"paper-cube"``, ``"cpu-cube"``, ``"tiny-cube"``).
        residuals: optional :class:`~sandwich_rl.SandwichResiduals` (prefer
            :meth:`with_residuals`).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> wm = PatchWorldModel("tiny-cube")
        >>> td = TensorDict({
        ...     "pixels": torch.zeros(2, 3, 16, 16, 3, dtype=torch.uint8),
        ...     "action": torch.zeros(2, 3, 5, 5)}, [2, 3])
        >>> wm(td)["pred_z_v"].shape  # (B, T, P, 384)
        torch.Size([2, 3, 16, 384])
    """

    @staticmethod
    def _build_parts(config: WorldModelConfig) -> dict[str, nn.Module]:
        if config.has_proprio:
            raise ValueError("a patch-token world model has no proprio input: set proprio_in=0")
        encoders = {"dinov2": DINOv2Encoder, "patch": ConvPatchEncoder}
        if config.encoder not in encoders:
            raise ValueError(f"PatchWorldModel needs encoder 'dinov2' or 'patch', got {config.encoder!r}")
        return {
            "image_encoder": encoders[config.encoder](config),
            "action_encoder": VectorEncoder((config.frameskip, config.action_in), config.action_dim, "action"),
            "predictor": Predictor(config),
        }

    def load_dinov2(self, path: str | Path) -> PatchWorldModel:
        """Loads DINOv2 ViT-S/14 weights (see :func:`load_dinov2`) into the frozen encoder."""
        if not isinstance(self.image_encoder, DINOv2Encoder):
            raise ValueError(f"this model's encoder is {self.config.encoder!r}, not 'dinov2'")
        load_dinov2(path, self.image_encoder.vit)
        return self
