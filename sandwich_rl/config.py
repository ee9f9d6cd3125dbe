"""World-model configuration and its named presets."""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any

__all__ = ["WorldModelConfig"]

ENCODERS = ("resnet", "conv", "patch", "dinov2")
PATCH_ENCODERS = ("patch", "dinov2")
DINOV2_PATCH = 14


@dataclass(frozen=True)
class WorldModelConfig:
    """Sizes of a JEPA world model or a patch-token (DINO-WM) model (paper §III-A).

    A token per frame is ``[z_v (visual_dim); z_p (proprio_dim); z_a (action_dim)]``.

    Args:
        image_size: side of the square input frames, in pixels.
        encoder: ``"resnet"`` (AdaJEPA: 5 downsampling residual blocks with BatchNorm and
            LeakyReLU) or ``"conv"`` (stride-2 convolutions with GroupNorm, the CPU default) for
            one token per frame; for patch tokens (:class:`~sandwich_rl.PatchWorldModel`),
            ``"dinov2"`` (frozen DINOv2 ViT-S/14, one token per 14 px patch) or ``"patch"`` (the
            ``"conv"`` stages, one token per cell of their output grid).
        encoder_channels: output channels of each downsampling stage (``"dinov2"``: unused).
        head_hidden: hidden width of the projection head ``Linear(flat, head_hidden) → GELU →
            Linear(head_hidden, visual_dim) → LayerNorm``.
        head: ``"mlp"`` (that head: one global vector) or ``"spatial"`` (a 1×1 convolution of the
            backbone's grid to ``visual_dim / grid²`` channels, flattened, then LayerNorm: the
            latent keeps where things are, as the temporal-straightening paper's spatial latent;
            the token, predictor and residuals are unchanged).
        visual_dim: width of the visual latent ``z_v``.
        proprio_in: proprio input size (0: no proprio, as in DINO-WM).
        proprio_dim: width of ``z_p``.
        action_in: low-level action size.
        frameskip: low-level actions per action block; the action encoder sees
            ``frameskip * action_in`` numbers.
        action_dim: width of ``z_a``.
        history: context length ``K`` of the predictor, in frames.
        depth, heads, head_dim, mlp_dim, dropout: predictor transformer sizes.
        num_patches: tokens per frame (1 for the JEPA model; ``encoder_grid ** 2`` for the
            patch encoders).
        object_dims: the last ``object_dims`` features of ``z_v`` form an *object block*: a
            separate head (no LayerNorm) that pretraining grounds in the task's object state
            (``recipes/pretrain.py --object-weight``; the push tasks: the block's pose), times
            ``object_scale``. 0: none (the paper's encoder). On the ``"patch"`` encoder the block
            is one extra token per frame after the cells (:attr:`object_token`; the cube:
            ``envs.cube:grasp_features``).
        object_scale: the object block's factor. It sets the block's share of ``z_v``'s energy,
            hence how much the prediction loss and the planner's squared distance weigh it. A
            sequence of ``object_dims`` factors scales each feature on its own: the push tasks'
            object features at one scale price a 20° turn of the block ~3× a 20 px move
            (``scripts/diagnostics/probe_cost.py``), where the success test gives both the same
            tolerance; a smaller factor on the angle's two features evens them (``docs/pushing.md``).
        object_dynamics: how the predictor predicts the object block. ``"transformer"``: as the
            rest of ``z_v``, from its output token. ``"mlp"``: an MLP of ``object_dynamics_width``
            (:class:`~sandwich_rl.networks.ObjectDynamics`) on the frame's own object block,
            ``z_p`` and ``z_a`` predicts the block's *change*, as the push tasks' state reference
            does (``scripts/diagnostics/oracle_planning.py``); the transformer predicts the rest.
            ``"mlp+proprio"``: the same, and a second MLP of that width predicts ``z_p``'s change
            from ``z_p``, the object block and ``z_a`` (the pusher's velocity, which the
            transformer's ``z_p`` does not carry; ``docs/pushing.md``).
        object_dynamics_width: hidden width of that MLP (three hidden layers).

    Examples:
        >>> cfg = WorldModelConfig.preset("paper-maze")
        >>> cfg.token_dim, cfg.image_size
        (404, 224)
        >>> WorldModelConfig.from_dict(cfg.to_dict()) == cfg
        True
    """

    image_size: int = 64
    encoder: str = "conv"
    encoder_channels: tuple[int, ...] = (32, 64, 128, 128)
    head_hidden: int = 512
    head: str = "mlp"
    visual_dim: int = 384
    proprio_in: int = 4
    proprio_dim: int = 10
    action_in: int = 2
    frameskip: int = 5
    action_dim: int = 10
    history: int = 3
    depth: int = 3
    heads: int = 4
    head_dim: int = 32
    mlp_dim: int = 512
    dropout: float = 0.1
    num_patches: int = 1
    object_dims: int = 0
    object_scale: float | tuple[float, ...] = 1.0
    object_dynamics: str = "transformer"
    object_dynamics_width: int = 512
    extra: dict[str, Any] = field(default_factory=dict, compare=False)

    def __post_init__(self):
        object.__setattr__(self, "encoder_channels", tuple(self.encoder_channels))
        if isinstance(self.object_scale, (list, tuple)):
            object.__setattr__(self, "object_scale", tuple(float(x) for x in self.object_scale))
            if len(self.object_scale) != self.object_dims:
                raise ValueError(f"object_scale has {len(self.object_scale)} factors for {self.object_dims} object_dims")
        if min(self.object_scales, default=1.0) <= 0:
            raise ValueError(f"object_scale must be positive, got {self.object_scale}")
        if self.encoder not in ENCODERS:
            raise ValueError(f"encoder must be one of {ENCODERS}, got {self.encoder!r}")
        stages = len(self.encoder_channels)
        if self.encoder == "dinov2":
            if self.image_size % DINOV2_PATCH:
                raise ValueError(f"image_size {self.image_size} is not a multiple of the {DINOV2_PATCH} px ViT patch")
        elif self.image_size % (2**stages):
            raise ValueError(
                f"image_size {self.image_size} is not divisible by 2**{stages} "
                f"(one halving per encoder stage)"
            )
        if self.encoder in PATCH_ENCODERS and self.num_patches != self.encoder_grid**2:
            raise ValueError(
                f"a {self.encoder!r} encoder at {self.image_size} px gives {self.encoder_grid**2} patches, "
                f"but num_patches is {self.num_patches}"
            )
        if self.head not in ("mlp", "spatial"):
            raise ValueError(f"head must be 'mlp' or 'spatial', got {self.head!r}")
        if self.head == "spatial" and (self.encoder not in ("conv", "resnet") or self.visual_dim % self.encoder_grid**2):
            raise ValueError(f"a spatial head needs a conv/resnet encoder and visual_dim divisible by its "
                             f"{self.encoder_grid}x{self.encoder_grid} grid, got {self.encoder!r}, {self.visual_dim}")
        one_token = self.head == "mlp" and self.num_patches == 1
        if not 0 <= self.object_dims < self.visual_dim or (self.object_dims and not (one_token or self.encoder == "patch")):
            raise ValueError(f"object_dims must be in [0, visual_dim) and needs the one-token mlp head or the "
                             f"'patch' encoder (an object token), got {self.object_dims} with encoder "
                             f"{self.encoder!r}, head {self.head!r}, {self.num_patches} patches")
        if self.object_dynamics not in ("transformer", "mlp", "mlp+proprio"):
            raise ValueError(f"object_dynamics must be 'transformer', 'mlp' or 'mlp+proprio', got {self.object_dynamics!r}")
        if self.object_dynamics != "transformer" and not self.object_dims:
            raise ValueError(f"object_dynamics {self.object_dynamics!r} predicts the object block: it needs object_dims > 0")
        if self.object_dynamics == "mlp+proprio" and not self.has_proprio:
            raise ValueError("object_dynamics 'mlp+proprio' predicts z_p as well: it needs proprio_in > 0")
        if self.history < 1 or self.depth < 1:
            raise ValueError("history and depth must be at least 1")

    @property
    def object_scales(self) -> tuple[float, ...]:
        """The factor of each of the ``object_dims`` object features (``object_scale`` per feature).

        Examples:
            >>> WorldModelConfig.preset("tiny", object_dims=3, object_scale=2.0).object_scales
            (2.0, 2.0, 2.0)
        """
        if isinstance(self.object_scale, tuple):
            return self.object_scale
        return (float(self.object_scale),) * self.object_dims

    @property
    def has_proprio(self) -> bool:
        return self.proprio_in > 0

    @property
    def token_dim(self) -> int:
        return self.visual_dim + (self.proprio_dim if self.has_proprio else 0) + self.action_dim

    @property
    def observation_dim(self) -> int:
        """Width of the part of a token that is predicted and compared (visual + proprio)."""
        return self.token_dim - self.action_dim

    @property
    def object_token(self) -> bool:
        """Whether each frame's ``z_v`` ends in an *object token*: a patch-token model with
        ``object_dims`` holds its object block in one token after the ``num_patches`` cells,
        ``[0, ..., 0; object block]``.

        Examples:
            >>> cfg = WorldModelConfig.preset("tiny-cube", object_dims=10)
            >>> cfg.object_token, cfg.frame_tokens
            (True, 17)
        """
        return self.object_dims > 0 and self.encoder in PATCH_ENCODERS

    @property
    def frame_tokens(self) -> int:
        """Tokens per frame in the predictor: the ``num_patches`` cells and the object token if any."""
        return self.num_patches + int(self.object_token)

    @property
    def encoder_grid(self) -> int:
        """Side of the encoder's output grid (patch encoders: ``sqrt(num_patches)``)."""
        if self.encoder == "dinov2":
            return self.image_size // DINOV2_PATCH
        return self.image_size // (2 ** len(self.encoder_channels))

    def replace(self, **changes) -> WorldModelConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["encoder_channels"] = list(self.encoder_channels)
        if isinstance(self.object_scale, tuple):
            out["object_scale"] = list(self.object_scale)
        return out

    def differences(self, other: WorldModelConfig) -> dict[str, tuple[Any, Any]]:
        """The fields where ``other`` differs: ``{name: (self's, other's)}`` (as :meth:`to_dict` holds them).

        Examples:
            >>> a = WorldModelConfig.preset("tiny")
            >>> a.differences(a.replace(history=2))
            {'history': (3, 2)}
        """
        ours, theirs = self.to_dict(), other.to_dict()
        return {k: (v, theirs[k]) for k, v in ours.items() if theirs[k] != v}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> WorldModelConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown WorldModelConfig fields {unknown}; known: {sorted(known)}")
        return cls(**data)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def preset(cls, name: str, **overrides) -> WorldModelConfig:
        """A named configuration (see :data:`PRESETS`), with optional field overrides."""
        if name not in PRESETS:
            raise KeyError(f"unknown preset {name!r}; choose from {sorted(PRESETS)}")
        return cls(**{**PRESETS[name], **overrides})


_PAPER = dict(
    image_size=224,
    encoder="resnet",
    encoder_channels=(16, 32, 64, 128, 256),
    head_hidden=512,
    depth=6,
    heads=16,
    head_dim=64,
    mlp_dim=2048,
    dropout=0.1,
)
# CPU defaults. A CEM cycle is 10 iterations x 5 rollout steps x 200 candidates x K=3 tokens
# through the predictor (30k tokens), so its cost is ~2 FLOP per predictor parameter per token:
# the 3.7M-parameter predictor of the first run that planned the maze on a CPU cost ~2 s per cycle on 2 cores.
# 3 blocks at MLP 512 with 4 x 32 heads (1.9M) keeps the depth that planned while cutting the
# per-token cost in half; 64 px frames and a GroupNorm conv encoder are what that run used.
_CPU = dict(
    image_size=64,
    encoder="conv",
    encoder_channels=(32, 64, 128, 128),
    head_hidden=512,
    depth=3,
    heads=4,
    head_dim=32,
    mlp_dim=512,
    dropout=0.1,
)
_TINY = dict(
    image_size=16,
    encoder="conv",
    encoder_channels=(8, 8),
    head_hidden=32,
    depth=1,
    heads=2,
    head_dim=8,
    mlp_dim=32,
    dropout=0.0,
)
PRESETS: dict[str, dict[str, Any]] = {
    "paper-maze": dict(_PAPER),
    "paper-push": dict(_PAPER),
    "cpu-maze": dict(_CPU),
    # The T block is ~10 px wide at 64 px and the success tolerance (20 px of 512) is 2.5 px: at
    # 64 px PushT did not plan in that first run (1 of 10 episodes), so the pushing default sees 96 px frames.
    "cpu-push": dict(_CPU, image_size=96),
    # OGBench-Cube, DINO-WM style (paper §IV-B): frozen DINOv2 ViT-S/14 at 224 px (16 x 16 = 256
    # patch tokens of 384), no proprio, action blocks of 5 x 5-d, the paper's predictor.
    "paper-cube": dict(
        _PAPER, encoder="dinov2", encoder_channels=(), num_patches=256, proprio_in=0, action_in=5
    ),
    # CPU default for the cube. A CEM cycle runs 10 iterations x 5 rollout steps x 200
    # candidates, and the cached rollout computes each new frame's P tokens once: 10k x P token
    # passes through the predictor at ~2 FLOP per parameter each (attention over <= K x P keys
    # adds ~4 K P x inner FLOP per token per block, small next to that at P = 16). The 3-block
    # CPU predictor at width 394 has 1.8M parameters (0.6M per block), so P = 16 tokens is
    # 160k x 3.7 MFLOP = 0.6 TFLOP per cycle; one 200-candidate rollout measured 1.7 s fp32 and
    # 0.9 s bf16 on one thread of a loaded 2-core machine (17 s / 9 s per cycle there), i.e. a
    # few seconds per cycle with both cores free; P = 64 would be four times that (the paper's
    # 256 patches need a GPU). Hence 64 px frames, the four stride-2 GroupNorm conv
    # stages of the maze model (64 px -> a 4 x 4 grid of 256 channels) and a per-cell Linear +
    # LayerNorm to 384: 16 patch tokens of 16 x 16 px each, a 0.8M-parameter encoder trained
    # here (no DINOv2 weights can be downloaded) and frozen before adaptation.
    "cpu-cube": dict(
        _CPU, encoder="patch", encoder_channels=(32, 64, 128, 256), num_patches=16, proprio_in=0, action_in=5
    ),
    # A few-thousand-parameter model for tests and smoke runs, and its patch-token twin.
    "tiny": dict(_TINY),
    "tiny-cube": dict(_TINY, encoder="patch", num_patches=16, proprio_in=0, action_in=5),
}
