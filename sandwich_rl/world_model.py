"""The JEPA world model: image, proprio and action encoders feeding a frame-causal predictor.

The model is a :class:`~tensordict.nn.TensorDictSequential` whose modules read and write these
keys (leading dims are ``(*batch, time)``)::

    pixels (H, W, 3) uint8 ─ image_encoder ─→ z_v (384)   ─┐
    proprio (4)            ─ proprio_encoder → z_p (10)   ─┼─ predictor ─→ pred_z_v, pred_z_p
    action (5, 2)          ─ action_encoder ─→ z_a (10)   ─┘

``pred_*[t]`` is the teacher-forced prediction of frame ``t + 1``. When Sandwich-Residuals are
attached (:meth:`JEPAWorldModel.with_residuals`), their modules sit between these stages and
overwrite the same keys, so the data flow stays readable from the module list.

The stage methods (:meth:`encode_obs`, :meth:`encode_action`, :meth:`predict`,
:meth:`rollout`) are the one implementation used by pretraining, planning and adaptation.
The network blocks (encoders, attention, predictor) are in ``sandwich_rl.networks``; this
module holds the model, its rollout and its checkpoint format.
"""
from __future__ import annotations

import hashlib
import json
import logging
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn

from sandwich_rl.config import WorldModelConfig
from sandwich_rl.networks import ImageEncoder, ObjectBlockHead, Predictor, VectorEncoder

__all__ = ["JEPAWorldModel", "CheckpointError", "check_finite", "device_of", "read_safetensors"]

log = logging.getLogger(__name__)

WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"


class CheckpointError(ValueError):
    """A checkpoint that is missing, malformed, or does not match the expected configuration.

    Examples:
        >>> import tempfile
        >>> JEPAWorldModel.from_checkpoint(tempfile.mkdtemp())
        Traceback (most recent call last):
        ...
        sandwich_rl.world_model.CheckpointError: ... is not a checkpoint: expected model.safetensors and config.json in it
    """


def device_of(module) -> torch.device:
    """The device of a module's parameters (or buffers); CPU for an object that has neither, such
    as a model stand-in with only the rollout interface. Planner, adapter and batcher make their
    tensors there and move the env's observations to it, so a model moved to a GPU plans on it.

    Examples:
        >>> device_of(torch.nn.Linear(2, 2)), device_of(object())
        (device(type='cpu'), device(type='cpu'))
    """
    for tensors in ("parameters", "buffers"):
        for t in getattr(module, tensors, lambda: ())():
            return t.device
    return torch.device("cpu")


def read_safetensors(path: str | Path) -> dict[str, torch.Tensor]:
    """The tensors of a ``.safetensors`` file; a truncated, empty or foreign file raises a
    :class:`CheckpointError` naming it (not the library's bare header error).

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> bad = Path(tempfile.mkdtemp()) / "model.safetensors"
        >>> _ = bad.write_bytes(b"not a tensor file")
        >>> read_safetensors(bad)
        Traceback (most recent call last):
        ...
        sandwich_rl.world_model.CheckpointError: ... is not a readable safetensors file (truncated, empty or another format): ...
    """
    from safetensors import SafetensorError

    try:
        return load_file(str(path))
    except (SafetensorError, OSError) as e:
        raise CheckpointError(f"{path} is not a readable safetensors file (truncated, empty or another format): {e}") from None


def check_finite(name: str, x: torch.Tensor | None) -> None:
    """Raises a ``ValueError`` naming ``name`` if a float tensor holds NaN or inf (an env's
    observation or action, before it reaches a latent, a plan or an adaptation step)."""
    if x is not None and x.is_floating_point() and x.device.type != "meta" and not bool(torch.isfinite(x).all()):
        bad = int((~torch.isfinite(x)).sum())
        raise ValueError(f"{name} holds {bad} non-finite value(s) (NaN or inf) in a tensor of shape {tuple(x.shape)}")


class _TDPredictor(nn.Module):
    """Gives the predictor a fixed arity so that a TensorDictModule can call it without proprio."""

    def __init__(self, predictor: Predictor):
        super().__init__()
        self.predictor = predictor

    def forward(self, z_v, z_a):
        pred_v, _ = self.predictor(z_v, None, z_a)
        return pred_v


@torch.compiler.disable
def _all_equal(a: torch.Tensor, b: torch.Tensor) -> bool:
    """``a == b`` everywhere: a data-dependent branch, so a compiled rollout calls it eagerly
    (the one break in its graph) instead of warning about ``Tensor.item``."""
    return bool((a == b).all())


class JEPAWorldModel(TensorDictSequential):
    """AdaJEPA-style latent world model (paper §III-A) as a TensorDictSequential.

    Args:
        config: a :class:`WorldModelConfig` (or a preset name).
        residuals: optional :class:`~sandwich_rl.SandwichResiduals` to wrap around the
            predictor. Prefer :meth:`with_residuals`, which shares the frozen modules.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> wm = JEPAWorldModel(WorldModelConfig.preset("tiny"))
        >>> td = TensorDict({
        ...     "pixels": torch.zeros(2, 3, 16, 16, 3, dtype=torch.uint8),
        ...     "proprio": torch.zeros(2, 3, 4),
        ...     "action": torch.zeros(2, 3, 5, 2)}, [2, 3])
        >>> wm(td)["pred_z_v"].shape
        torch.Size([2, 3, 384])
    """

    _by_encoder: dict[str, type[JEPAWorldModel]] = {}  # subclasses by the encoders they build (for_config)

    def __init_subclass__(cls, encoders: tuple[str, ...] = (), **kwargs):
        super().__init_subclass__(**kwargs)
        JEPAWorldModel._by_encoder.update(dict.fromkeys(encoders, cls))

    def __init__(self, config: WorldModelConfig | str, residuals: nn.Module | None = None, *, _parts=None):
        if isinstance(config, str):
            config = WorldModelConfig.preset(config)
        parts = _parts if _parts is not None else self._build_parts(config)
        has_p = config.has_proprio
        modules = [TensorDictModule(parts["image_encoder"], ["pixels"], ["z_v"])]
        names = ["image_encoder"]
        if residuals is not None and residuals.r_v_in is not None:
            modules.append(TensorDictModule(residuals.visual_in, ["z_v"], ["z_v"]))
            names.append("r_v_in")
        if has_p:
            modules.append(TensorDictModule(parts["proprio_encoder"], ["proprio"], ["z_p"]))
            names.append("proprio_encoder")
        modules.append(TensorDictModule(parts["action_encoder"], ["action"], ["z_a"]))
        names.append("action_encoder")
        if residuals is not None and residuals.r_a is not None:
            keys = ["z_a", "z_p"] if has_p else ["z_a"]
            modules.append(TensorDictModule(residuals.action_in, keys, ["z_a"]))
            names.append("r_a")
        if has_p:
            modules.append(TensorDictModule(parts["predictor"], ["z_v", "z_p", "z_a"], ["pred_z_v", "pred_z_p"]))
        else:
            modules.append(TensorDictModule(_TDPredictor(parts["predictor"]), ["z_v", "z_a"], ["pred_z_v"]))
        names.append("predictor")
        if residuals is not None and residuals.r_v_out is not None:
            modules.append(TensorDictModule(residuals.visual_out, ["pred_z_v"], ["pred_z_v"]))
            names.append("r_v_out")
        if residuals is not None and residuals.r_p_out is not None and has_p:
            modules.append(TensorDictModule(residuals.proprio_out, ["pred_z_p"], ["pred_z_p"]))
            names.append("r_p_out")
        super().__init__(*modules)
        self.config = config
        self.residuals = residuals
        self.stage_names = tuple(names)
        self._parts = dict(parts)  # plain dict: the modules are registered once, through self.module
        self.checkpoint_hash: str | None = None

    @staticmethod
    def _build_parts(config: WorldModelConfig) -> dict[str, nn.Module]:
        parts = {
            "image_encoder": ImageEncoder(config),
            "action_encoder": VectorEncoder((config.frameskip, config.action_in), config.action_dim, "action"),
            "predictor": Predictor(config),
        }
        if config.has_proprio:
            parts["proprio_encoder"] = VectorEncoder((config.proprio_in,), config.proprio_dim, "proprio")
        return parts

    # -- the frozen parts -------------------------------------------------------------------
    @property
    def image_encoder(self) -> ImageEncoder:
        return self._parts["image_encoder"]

    def object_block(self, z_v: torch.Tensor) -> torch.Tensor:
        """The object block of visual latents ``z_v`` ``(..., visual_dim)`` (a patch model's
        ``(..., P + 1, visual_dim)``: its object token's) in the units pretraining grounds it in:
        its last ``config.object_dims`` features divided by the encoder head's scale.

        Examples:
            >>> wm = JEPAWorldModel(WorldModelConfig.preset("tiny", object_dims=2, object_scale=(4.0, 2.0)))
            >>> wm.object_block(torch.full((3, wm.config.visual_dim), 8.0)).tolist()[0]
            [2.0, 4.0]
        """
        if self.config.object_token:  # a patch model's: the last token of each frame
            head, z_v = self.image_encoder.object_token, z_v[..., -1, :]
        else:
            head = self.image_encoder.head
            if not isinstance(head, ObjectBlockHead):
                raise ValueError("this model's latent has no object block (its config has object_dims = 0)")
        return z_v[..., -self.config.object_dims :] / head.scale.to(z_v.dtype)

    @property
    def proprio_encoder(self) -> nn.Module | None:
        return self._parts.get("proprio_encoder")

    @property
    def action_encoder(self) -> nn.Module:
        return self._parts["action_encoder"]

    @property
    def predictor(self) -> Predictor:
        return self._parts["predictor"]

    def pretrained_modules(self) -> dict[str, nn.Module]:
        """The modules a checkpoint holds (no residuals)."""
        return dict(self._parts)

    def with_residuals(self, residuals: nn.Module | None) -> JEPAWorldModel:
        """A model that shares this one's frozen modules and applies ``residuals`` around them."""
        model = type(self)(self.config, residuals, _parts=self._parts)
        model.checkpoint_hash = self.checkpoint_hash
        return model

    # -- stages -----------------------------------------------------------------------------
    def encode_obs(self, pixels: torch.Tensor | None, proprio: torch.Tensor | None = None, *, z_v=None):
        """Encodes observations: ``z_v`` (``r_v_in``-corrected when attached) and ``z_p``.

        ``z_v``, when given, is the frozen image encoder's output for these frames, computed
        beforehand (``pixels`` is then not read): training a predictor on a frozen encoder
        encodes each frame of a data set once.
        """
        if z_v is None:
            z_v = self.image_encoder(pixels)
        if self.residuals is not None:
            z_v = self.residuals.visual_in(z_v)
        z_p = None
        if self.config.has_proprio:
            if proprio is None:
                raise ValueError("this world model needs proprio observations")
            z_p = self.proprio_encoder(proprio)
        return z_v, z_p

    def decode_proprio(self, z_p: torch.Tensor) -> torch.Tensor:
        """The proprio readings ``(..., proprio_in)`` nearest to latents ``z_p (..., proprio_dim)``
        (the frozen proprio encoder inverted by least squares): what the model imagines the
        agent's position and velocity to be, e.g. along a plan (episode videos draw it).

        Examples:
            >>> import torch
            >>> wm = JEPAWorldModel("tiny").eval()
            >>> proprio = torch.tensor([[1.0, 2.0, -0.5, 0.25]])
            >>> torch.allclose(wm.decode_proprio(wm.proprio_encoder(proprio)), proprio, atol=1e-3)
            True
        """
        if not self.config.has_proprio:
            raise ValueError("this world model has no proprio encoder (proprio_in = 0)")
        return self.proprio_encoder.invert(z_p)

    @property
    def action_statistics(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and std ``(frameskip, action_in)`` of the training data's action blocks.

        The action encoder standardises raw blocks with them, and :class:`~sandwich_rl.LatentCEMPlanner`
        samples in those units (as DINO-WM and AdaJEPA plan in the data's normalised action space)
        and de-normalises before the env gets a block. A checkpoint trained before they were fitted
        holds 0 and 1: raw units, as it was evaluated.
        """
        enc = self.action_encoder
        return enc.mean.reshape(enc.in_shape), enc.std.reshape(enc.in_shape)

    def set_action_statistics(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        """Sets :attr:`action_statistics` (broadcast to ``(frameskip, action_in)``, e.g. per action
        dimension ``(action_in,)``) without changing what the action encoder computes.

        Examples:
            >>> import torch
            >>> wm = JEPAWorldModel(WorldModelConfig.preset("tiny"))
            >>> block = torch.rand(5, 2)
            >>> before = wm.encode_action_raw(block)
            >>> wm.set_action_statistics(torch.tensor([0.1, -0.2]), torch.tensor([0.3, 0.5]))
            >>> torch.allclose(wm.encode_action_raw(block), before, atol=1e-5), wm.action_statistics[1][0].tolist()
            (True, [0.30000001192092896, 0.5])
        """
        shape = self.action_encoder.in_shape
        mean, std = (torch.as_tensor(x, dtype=torch.float32).expand(shape) for x in (mean, std))
        self.action_encoder.restandardise(mean, std)

    def encode_action_raw(self, action: torch.Tensor) -> torch.Tensor:
        """Encodes action blocks ``(..., frameskip, action_in)`` with the frozen action encoder."""
        return self.action_encoder(action)

    def correct_action(self, z_a: torch.Tensor, z_p: torch.Tensor | None) -> torch.Tensor:
        """Applies ``r_a`` (Eq. 6) to encoded actions; identity without residuals."""
        if self.residuals is None:
            return z_a
        return self.residuals.action_in(z_a, z_p)

    def encode_action(self, action: torch.Tensor, z_p: torch.Tensor | None = None) -> torch.Tensor:
        return self.correct_action(self.encode_action_raw(action), z_p)

    def predict(self, z_v, z_p, z_a, last_only: bool = False):
        """Predictor + output residuals on a context of ``T <= K`` frames, ``(B, T, ...)``.

        Returns ``(pred_z_v, pred_z_p)`` for every position (or the last one, ``last_only``).
        """
        return self._correct_prediction(*self.predictor(z_v, z_p, z_a, last_only=last_only))

    def _correct_prediction(self, pred_v, pred_p):
        """Applies ``r_v_out`` (Eq. 9) and ``r_p_out`` (Eq. 10); identity without residuals."""
        if self.residuals is None:
            return pred_v, pred_p
        return self.residuals.visual_out(pred_v), (self.residuals.proprio_out(pred_p) if pred_p is not None else None)

    def rollout(self, z_v, z_p, z_a_raw, horizon: int, groups: int = 1):
        """Autoregressive latent rollout over a sliding window of the last ``K`` frames.

        Args:
            z_v: encoded context frames ``(B, T, [P,] Dv)`` (``B`` may be 1 and broadcast).
            z_p: encoded context proprio ``(B, T, Dp)`` or ``None``.
            z_a_raw: raw action embeddings ``(B, T + horizon - 1, Da)``: the executed actions of
                the first ``T - 1`` context frames, then the ``horizon`` actions to evaluate.
            horizon: number of frames to predict.
            groups: the batch is this many contiguous row blocks of equal size, one per episode
                (episode-batched planning); executed context frames are shared within a block.

        Returns:
            ``(pred_z_v, pred_z_p)`` of shapes ``(B, horizon, [P,] Dv)`` and ``(B, horizon, Dp)``.
            Each predicted frame's action part is the encoded next action (corrected by ``r_a``
            with the predicted proprio), as in AdaJEPA's rollout.

        Step ``h`` is :meth:`predict` on the window of the last ``K`` frames, computed without
        repeating work: while the window grows, earlier frames keep their positions and their
        keys and values are reused; after it slides, the executed context frames still in it
        (identical for every candidate of an episode) go through the predictor once per
        episode. Dropout masks of reused frames are therefore shared between steps in train mode.
        """
        cfg = self.config
        k, t, b = cfg.history, z_v.shape[1], z_a_raw.shape[0]
        if z_a_raw.shape[1] != t + horizon - 1:
            raise ValueError(
                f"z_a_raw must hold {t + horizon - 1} actions (T={t} context + horizon={horizon} - 1), "
                f"got {z_a_raw.shape[1]}"
            )
        if t > k:
            raise ValueError(f"predictor context is at most {k} frames, got {t}")
        predictor = self.predictor
        z_v = z_v.expand(b, *z_v.shape[1:])
        z_p = z_p.expand(b, *z_p.shape[1:]) if z_p is not None else None
        if b % groups:
            raise ValueError(f"batch {b} is not {groups} equal blocks")
        per = b // groups  # rows per block
        ctx = predictor.tokens(z_v, z_p, self.correct_action(z_a_raw[:, :t], z_p))  # (B, T, P, D)
        tok = ctx.new_empty(b, t + horizon - 1, *ctx.shape[2:])  # every frame's tokens, filled as predicted
        tok[:, :t] = ctx
        # Frames whose action was executed are the same for every candidate of a block (checked,
        # not assumed).
        ref = ctx[::per, : t - 1].repeat_interleave(per, 0) if groups > 1 else ctx[:1, : t - 1]
        shared = t - 1 if t > 1 and _all_equal(ctx[:, : t - 1], ref) else 0
        out_v = z_v.new_empty(b, horizon, *z_v.shape[2:])
        out_p = z_p.new_empty(b, horizon, z_p.shape[-1]) if z_p is not None else None
        cache, first = None, -1  # keys/values of window frames [first, end) from the last step
        for h in range(horizon):
            start, end = max(0, t + h - k), t + h  # the window
            if start == first:
                new = end - 1  # the window grew by one frame
            else:
                cache, new = None, start
                if shared > start:
                    _, cache = predictor.attend(tok[::per, start:shared], last_only=True)
                    new = shared
            x, cache = predictor.attend(tok[:, new:end], cache, last_only=True)  # (B, 1, P, D)
            first = start
            pv, pp = predictor.readout(x, tok[:, end - 1 : end])
            pv, pp = self._correct_prediction(pv[:, -1], pp[:, -1] if pp is not None else None)
            out_v[:, h] = pv
            if out_p is not None:
                out_p[:, h] = pp
            if h + 1 < horizon:
                a = self.correct_action(z_a_raw[:, end : end + 1], pp.unsqueeze(1) if pp is not None else None)
                tok[:, end : end + 1] = predictor.tokens(pv.unsqueeze(1), pp.unsqueeze(1) if pp is not None else None, a)
        return out_v, out_p

    # -- checkpoints ------------------------------------------------------------------------
    def save(self, path: str | Path, metadata: dict | None = None) -> Path:
        """Writes ``path/model.safetensors`` and ``path/config.json`` (config + ``metadata``)."""
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        state = {
            f"{name}.{key}": value.detach().contiguous()
            for name, module in self._parts.items()
            for key, value in module.state_dict().items()
        }
        save_file(state, str(path / WEIGHTS_FILE))
        payload = {"config": self.config.to_dict(), "metadata": metadata or {}}
        (path / CONFIG_FILE).write_text(json.dumps(payload, indent=2, sort_keys=True))
        self.checkpoint_hash = file_hash(path / WEIGHTS_FILE)
        return path

    @classmethod
    def for_config(cls, config: WorldModelConfig) -> JEPAWorldModel:
        """A new model for ``config``: from ``JEPAWorldModel``, a :class:`~sandwich_rl.PatchWorldModel`
        when the config's encoder is a patch-token one.

        Examples:
            >>> type(JEPAWorldModel.for_config(WorldModelConfig.preset("tiny-cube"))).__name__
            'PatchWorldModel'
        """
        if cls is JEPAWorldModel:  # a subclass names its encoders: class PatchWorldModel(JEPAWorldModel, encoders=...)
            cls = JEPAWorldModel._by_encoder.get(config.encoder, cls)
        return cls(config)

    @classmethod
    def from_checkpoint(cls, path: str | Path, config: WorldModelConfig | None = None) -> JEPAWorldModel:
        """Loads a checkpoint written by :meth:`save`, in eval mode.

        ``JEPAWorldModel.from_checkpoint`` of a patch-token checkpoint returns a
        :class:`~sandwich_rl.PatchWorldModel`.

        Args:
            path: the checkpoint directory.
            config: if given, the checkpoint must have been made with this configuration.
        """
        path = Path(path)
        weights = path / WEIGHTS_FILE
        stored = cls.read_config(path)
        if config is not None and config != stored:
            raise CheckpointError(f"checkpoint {path} was made with another config; (expected, stored): "
                                  f"{config.differences(stored)}")
        model = cls.for_config(stored)
        model.load_weights(read_safetensors(weights), source=str(weights))
        model.checkpoint_hash = file_hash(weights)
        return model.eval()

    @staticmethod
    def read_config(path: str | Path) -> WorldModelConfig:
        """The configuration a checkpoint directory written by :meth:`save` was made with, read
        without its weights (refused as :meth:`from_checkpoint` refuses a directory that is not one).

        Examples:
            >>> JEPAWorldModel.read_config("checkpoints/pusht").image_size
            64
        """
        path = Path(path)
        weights, cfg_file = path / WEIGHTS_FILE, path / CONFIG_FILE
        if not weights.is_file() or not cfg_file.is_file():
            raise CheckpointError(f"{path} is not a checkpoint: expected {WEIGHTS_FILE} and {CONFIG_FILE} in it")
        try:
            return WorldModelConfig.from_dict(json.loads(cfg_file.read_text())["config"])
        except (KeyError, ValueError, TypeError) as err:
            raise CheckpointError(f"{cfg_file} does not hold a valid world-model config: {err}") from err

    def load_weights(self, state: dict[str, torch.Tensor], source: str = "state dict") -> None:
        """Loads a flat state dict keyed ``<part>.<param>``, checking names and shapes."""
        own = {
            f"{name}.{key}": value
            for name, module in self._parts.items()
            for key, value in module.state_dict().items()
        }
        missing = sorted(set(own) - set(state))
        unexpected = sorted(set(state) - set(own))
        if missing or unexpected:
            raise CheckpointError(
                f"{source} does not match this world model: missing {missing[:5]}"
                f"{'...' if len(missing) > 5 else ''}, unexpected {unexpected[:5]}"
                f"{'...' if len(unexpected) > 5 else ''}"
            )
        for key, value in state.items():
            if own[key].shape != value.shape:
                raise CheckpointError(
                    f"{source}: parameter {key} has shape {tuple(value.shape)}, "
                    f"this model expects {tuple(own[key].shape)}"
                )
        with torch.no_grad():
            for key, value in state.items():
                own[key].copy_(value)


def file_hash(path: str | Path) -> str:
    """Short SHA-256 of a file: the identity of a checkpoint in records and saved arm parameters."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()[:16]
