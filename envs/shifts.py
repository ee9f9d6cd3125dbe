"""Test-time shifts (paper §IV-A, "Test-time shifts"; the cube's: §IV-B) as TorchRL transforms.

Two families:

- **Appearance filters** (:class:`GaussianBlur`, :class:`SaltAndPepper`, :class:`Brightness`)
  act on uint8 ``(..., H, W, 3)`` frames, observed and goal frames alike, at reset and at every
  step.
- **Simulator settings** (:class:`Recolor`, :class:`DynamicsShift`) call the env's hooks
  (``set_color``, ``scale_dynamics``, see ``docs/environments.md``) in
  ``_reset_env_preprocess``, i.e. before the base env resets, so the reset frame and the goal
  frame are already shifted. The hooks set values relative to the env's nominal ones, so a shift
  applied on every reset never compounds.

TorchRL 0.14's ``TransformedEnv.set_seed`` seeds only the base env, never the transforms. Use
:class:`ShiftedEnv` (what ``envs.make_env`` returns) so that ``set_seed`` also reseeds the
transforms that draw noise, and the same env seed gives the same frames.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Composite
from torchrl.envs import EnvBase
from torchrl.envs.transforms import Compose, ObservationTransform, Transform, TransformedEnv
from torchrl.envs.transforms.utils import _set_missing_tolerance

__all__ = [
    "Brightness",
    "CameraShift",
    "DynamicsShift",
    "FrameTransform",
    "GaussianBlur",
    "LightShift",
    "Recolor",
    "SaltAndPepper",
    "ShiftedEnv",
]

FRAME_KEYS: tuple[NestedKey, ...] = ("pixels", "goal_pixels")


def _base_env(transform: Transform) -> EnvBase:
    env = transform.container
    if env is None:
        raise RuntimeError(f"{type(transform).__name__} must be attached to an env before reset.")
    while isinstance(env, TransformedEnv):
        env = env.base_env
    return env


class FrameTransform(ObservationTransform):
    """A pixel filter on uint8 channels-last frames, applied at reset and at every step.

    Subclasses implement ``_filter(frames) -> frames`` (same shape, uint8); the observed and the
    goal frame are filtered alike (``docs/extending.md`` writes one).
    """

    def __init__(
        self,
        in_keys: Sequence[NestedKey] = FRAME_KEYS,
        out_keys: Sequence[NestedKey] | None = None,
    ):
        in_keys = list(in_keys)
        super().__init__(in_keys=in_keys, out_keys=list(out_keys) if out_keys else in_keys)

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        with _set_missing_tolerance(self, True):
            return self._call(tensordict_reset)

    def _apply_transform(self, frames: torch.Tensor) -> torch.Tensor:
        if frames.dtype != torch.uint8 or frames.ndim < 3:
            raise TypeError(
                f"{type(self).__name__} expects uint8 frames of shape (..., H, W, C), "
                f"got {frames.dtype} {tuple(frames.shape)}."
            )
        return self._filter(frames)

    def _filter(self, frames: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        # The filters keep shape, dtype and range: only a renamed output needs a new entry.
        for in_key, out_key in zip(self.in_keys, self.out_keys):
            spec = observation_spec.get(in_key, None)
            if spec is None:
                continue
            if spec.dtype != torch.uint8:
                raise TypeError(f"{type(self).__name__}: '{in_key}' must be uint8, spec is {spec}.")
            if out_key != in_key:
                observation_spec[out_key] = spec.clone()
        return observation_spec


def gaussian_kernel1d(sigma: float, kernel_size: int) -> torch.Tensor:
    """Normalised samples of N(0, sigma^2) at the ``kernel_size`` integer offsets around 0."""
    x = torch.arange(kernel_size, dtype=torch.float64) - (kernel_size - 1) / 2
    kernel = torch.exp(-0.5 * (x / sigma) ** 2)
    return kernel / kernel.sum()


class GaussianBlur(FrameTransform):
    """Separable Gaussian blur of uint8 frames, rounded back to uint8.

    The definition is torchvision's ``gaussian_blur`` (and OpenCV's ``GaussianBlur``): a normalised
    kernel of ``kernel_size`` taps per axis, reflect padding without repeating the edge pixel
    (``scipy.ndimage`` mode ``"mirror"``), channels blurred independently, round to nearest.
    ``sigma=2, kernel_size=13`` is ``scipy.ndimage.gaussian_filter(sigma=(2, 2, 0), truncate=3,
    mode="mirror")``.

    Args:
        sigma (float): standard deviation in pixels. Defaults to 2.0.
        kernel_size (int): odd number of taps per axis. Defaults to 13.
        in_keys (sequence of NestedKey): frames to blur. Defaults to ``("pixels", "goal_pixels")``.
        out_keys (sequence of NestedKey, optional): where to write them. Defaults to ``in_keys``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> frame = torch.zeros(32, 32, 3, dtype=torch.uint8)
        >>> frame[16, 16] = 255
        >>> blur = GaussianBlur(sigma=2.0, kernel_size=13)
        >>> td = blur(TensorDict(pixels=frame, goal_pixels=frame))
        >>> td["pixels"].dtype, td["pixels"][16, 16, 0].item(), td["pixels"].sum() > 0
        (torch.uint8, 10, tensor(True))
    """

    def __init__(
        self,
        sigma: float = 2.0,
        kernel_size: int = 13,
        in_keys: Sequence[NestedKey] = FRAME_KEYS,
        out_keys: Sequence[NestedKey] | None = None,
    ):
        if sigma <= 0 or kernel_size < 1 or kernel_size % 2 == 0:
            raise ValueError(f"need sigma > 0 and an odd kernel_size, got {sigma}, {kernel_size}.")
        super().__init__(in_keys, out_keys)
        self.sigma = float(sigma)
        self.kernel_size = int(kernel_size)
        self.register_buffer("kernel", gaussian_kernel1d(sigma, kernel_size).float())

    def _filter(self, frames: torch.Tensor) -> torch.Tensor:
        *lead, h, w, c = frames.shape
        x = frames.reshape(-1, h, w, c).permute(0, 3, 1, 2).float()  # (N, C, H, W)
        pad = self.kernel_size // 2
        x = F.pad(x, (pad, pad, pad, pad), mode="reflect")  # (N, C, H + 2p, W + 2p)
        k = self.kernel.to(x.device)
        x = F.conv2d(x, k.view(1, 1, 1, -1).expand(c, 1, 1, -1), groups=c)  # along W
        x = F.conv2d(x, k.view(1, 1, -1, 1).expand(c, 1, -1, 1), groups=c)  # along H
        x = x.round_().clamp_(0, 255).to(torch.uint8)  # (N, C, H, W)
        return x.permute(0, 2, 3, 1).reshape(*lead, h, w, c)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(sigma={self.sigma}, kernel_size={self.kernel_size}, "
            f"in_keys={self.in_keys})"
        )


class SaltAndPepper(FrameTransform):
    """Impulse noise: ``n = round(amount * H * W)`` pixels set to 255 and ``n`` others set to 0.

    All channels of a chosen pixel are set, the ``2n`` pixels are distinct, and every frame (each
    key, each step, each leading batch index) gets fresh noise. The noise comes from a generator
    the transform owns; :class:`ShiftedEnv` reseeds it from ``env.set_seed``, so the same env seed
    gives the same noise.

    Args:
        amount (float): fraction of pixels set to 255 (and, separately, to 0). Defaults to 0.01.
        in_keys (sequence of NestedKey): frames to corrupt. Defaults to
            ``("pixels", "goal_pixels")``.
        out_keys (sequence of NestedKey, optional): where to write them. Defaults to ``in_keys``.
        seed (int, optional): initial seed of the generator; ``None`` draws one from the OS.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> frame = torch.full((64, 64, 3), 128, dtype=torch.uint8)
        >>> td = SaltAndPepper(0.01, seed=0)(TensorDict(pixels=frame, goal_pixels=frame))
        >>> (td["pixels"] == 255).all(-1).sum().item(), (td["pixels"] == 0).all(-1).sum().item()
        (41, 41)
    """

    def __init__(
        self,
        amount: float = 0.01,
        in_keys: Sequence[NestedKey] = FRAME_KEYS,
        out_keys: Sequence[NestedKey] | None = None,
        seed: int | None = None,
    ):
        if not 0 <= amount <= 0.5:
            raise ValueError(f"amount must be in [0, 0.5], got {amount}.")
        super().__init__(in_keys, out_keys)
        self.amount = float(amount)
        self.generator = torch.Generator()
        self._set_seed(seed)

    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            self.generator.seed()
        else:
            self.generator.manual_seed(int(seed))

    def _filter(self, frames: torch.Tensor) -> torch.Tensor:
        *lead, h, w, c = frames.shape
        n = round(self.amount * h * w)
        out = frames.reshape(-1, h * w, c).clone()  # (N, H*W, C)
        scores = torch.rand(out.shape[:2], generator=self.generator)  # (N, H*W)
        idx = scores.argsort(dim=-1)[:, : 2 * n].to(frames.device)  # (N, 2n): n salt, then n pepper
        values = torch.cat([torch.full((n,), 255), torch.zeros(n)]).to(torch.uint8)  # (2n,)
        values = values.to(frames.device).view(1, -1, 1).expand(out.shape[0], -1, c)
        out.scatter_(1, idx.unsqueeze(-1).expand(-1, -1, c), values)
        return out.reshape(*lead, h, w, c)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(amount={self.amount}, in_keys={self.in_keys})"


class Brightness(FrameTransform):
    """Scales intensities: ``round(x * factor)`` clipped to 0..255.

    Computed in float64 with ties to even, so it equals Python's ``round(x * factor)`` for every
    uint8 value.

    Args:
        factor (float): multiplier. Defaults to 0.9.
        in_keys (sequence of NestedKey): frames to scale. Defaults to ``("pixels", "goal_pixels")``.
        out_keys (sequence of NestedKey, optional): where to write them. Defaults to ``in_keys``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> frame = torch.tensor([0, 10, 15, 255], dtype=torch.uint8).view(1, 4, 1).expand(4, 4, 3)
        >>> Brightness(0.9)(TensorDict(pixels=frame, goal_pixels=frame))["pixels"][0, :, 0]
        tensor([  0,   9,  14, 230], dtype=torch.uint8)
    """

    def __init__(
        self,
        factor: float = 0.9,
        in_keys: Sequence[NestedKey] = FRAME_KEYS,
        out_keys: Sequence[NestedKey] | None = None,
    ):
        if factor < 0:
            raise ValueError(f"factor must be >= 0, got {factor}.")
        super().__init__(in_keys, out_keys)
        self.factor = float(factor)

    def _filter(self, frames: torch.Tensor) -> torch.Tensor:
        return (frames.double() * self.factor).round_().clamp_(0, 255).to(torch.uint8)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(factor={self.factor}, in_keys={self.in_keys})"


class Recolor(Transform):
    """Renders one object in another colour (a renderer setting, not a pixel filter).

    Calls ``base_env.set_color(name, rgb)`` before every reset, so the reset frame, the goal frame
    and every later frame use the new colour.

    Args:
        name (str): a key of ``base_env.render_colors`` (maze: ``"agent"``, ``"wall"``, ``"floor"``;
            push: ``"agent"``, ``"block"``, ``"anchor"``).
        rgb (tuple of 3 ints): the colour, 0..255. Defaults to red ``(255, 0, 0)``.

    Examples:
        >>> from envs.push import PushEnv
        >>> env = ShiftedEnv(PushEnv(shape="T"), Recolor("block"))
        >>> td = env.reset()
        >>> env.base_env.render_colors["block"]
        (255, 0, 0)
    """

    def __init__(self, name: str, rgb: Sequence[int] = (255, 0, 0)):
        super().__init__(in_keys=[], out_keys=[])
        if len(rgb) != 3 or not all(0 <= int(v) <= 255 for v in rgb):
            raise ValueError(f"rgb must be 3 ints in 0..255, got {rgb}.")
        self.name = name
        self.rgb = tuple(int(v) for v in rgb)

    def _reset_env_preprocess(self, tensordict: TensorDictBase | None) -> TensorDictBase | None:
        env = _base_env(self)
        if self.name not in env.render_colors:
            raise KeyError(
                f"{type(env).__name__} has no colour {self.name!r}; it has {sorted(env.render_colors)}."
            )
        env.set_color(self.name, self.rgb)
        return super()._reset_env_preprocess(tensordict)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, rgb={self.rgb})"


class DynamicsShift(Transform):
    """Sets a simulator parameter to ``factor`` times its nominal value before every reset.

    The env scales from the nominal value it kept at construction, so the shift never compounds
    over resets; two shifts of the same parameter do not multiply either (the later one wins).

    Args:
        name (str): one of ``base_env.dynamics_params`` (maze: ``"damping"``, ``"density"``;
            push: ``"k_p"``, ``"k_v"``).
        factor (float): multiplier of the nominal value.

    Examples:
        >>> from envs.maze import PointMazeEnv
        >>> env = ShiftedEnv(PointMazeEnv(layout="medium"), DynamicsShift("damping", 50.0))
        >>> td = env.reset()
        >>> env.base_env.dynamics_value("damping")  # per degree of freedom
        array([50., 50.])
    """

    def __init__(self, name: str, factor: float):
        super().__init__(in_keys=[], out_keys=[])
        if factor <= 0:
            raise ValueError(f"factor must be > 0, got {factor}.")
        self.name = name
        self.factor = float(factor)

    def _reset_env_preprocess(self, tensordict: TensorDictBase | None) -> TensorDictBase | None:
        env = _base_env(self)
        if self.name not in env.dynamics_params:
            raise KeyError(
                f"{type(env).__name__} cannot scale {self.name!r}; it scales {list(env.dynamics_params)}."
            )
        env.scale_dynamics(self.name, self.factor)
        return super()._reset_env_preprocess(tensordict)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, factor={self.factor})"


def _leaf_transforms(transform: Transform) -> Iterator[Transform]:
    if isinstance(transform, Compose):
        for t in transform.transforms:
            yield from _leaf_transforms(t)
    else:
        yield transform


class ShiftedEnv(TransformedEnv):
    """A ``TransformedEnv`` that seeds its transforms and passes given start/goal states to reset.

    Two gaps of ``TransformedEnv`` in TorchRL 0.14 that the shifts would otherwise fall into:

    - ``set_seed`` seeds only the base env; here every transform with a ``_set_seed(seed)`` method
      (e.g. :class:`SaltAndPepper`) gets the same seed, so ``set_seed(s)`` followed by
      ``reset()`` gives identical frames every time.
    - ``reset(td)`` forwards only reset and ``state_spec`` keys, so the ``"start_state"`` /
      ``"goal_state"`` (and maze ``"layout_index"``) inputs of ``docs/environments.md`` would be
      dropped silently and random states drawn instead; here they reach the base env.
      (A further ``TransformedEnv`` around this one, e.g. ``StepCounter``, drops them again.)

    Args:
        env (EnvBase): the base env.
        transform (Transform, optional): the shift transforms (a single one or a ``Compose``).
        **kwargs: passed to ``TransformedEnv``.

    Examples:
        >>> from envs.push import PushEnv
        >>> env = ShiftedEnv(PushEnv(shape="T", image_size=32), SaltAndPepper(0.01))
        >>> _ = env.set_seed(0); a = env.reset()["pixels"]
        >>> _ = env.set_seed(0); b = env.reset()["pixels"]
        >>> bool((a == b).all())
        True
    """

    reset_state_keys: tuple[NestedKey, ...] = ("start_state", "goal_state", "layout_index")

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        # TransformedEnv._reset, with the given states kept in the selection.
        if tensordict is not None:
            state_keys = list(self.state_spec.keys(True, True))
            tensordict = tensordict.select(
                *self.reset_keys, *state_keys, *self.reset_state_keys, strict=False
            )
        tensordict = self.transform._reset_env_preprocess(tensordict)
        tensordict_reset = self.base_env._reset(tensordict, **kwargs)
        if tensordict is None:
            tensordict = tensordict_reset.empty()
        self.base_env._complete_done(self.base_env.full_done_spec, tensordict_reset)
        return self.transform._reset(tensordict, tensordict_reset)

    def set_seed(self, seed: int | None = None, static_seed: bool = False) -> int | None:
        next_seed = self.base_env.set_seed(seed, static_seed=static_seed)
        for t in _leaf_transforms(self.transform):
            set_transform_seed = getattr(t, "_set_seed", None)
            if callable(set_transform_seed):
                set_transform_seed(seed)
        return next_seed


class LightShift(Transform):
    """Sets the scene light's diffuse intensity before every reset (a renderer setting).

    Calls ``base_env.set_light(diffuse)``, which sets the value itself (not a multiple), so the
    shift never compounds; reset and goal frames are rendered with it.

    Args:
        diffuse (float): the intensity (OGBench-Cube: nominal 0.7, shifted 0.3).

    Examples:
        >>> LightShift(0.3)
        LightShift(diffuse=0.3)
    """

    def __init__(self, diffuse: float):
        super().__init__(in_keys=[], out_keys=[])
        if diffuse < 0:
            raise ValueError(f"diffuse must be >= 0, got {diffuse}.")
        self.diffuse = float(diffuse)

    def _reset_env_preprocess(self, tensordict: TensorDictBase | None) -> TensorDictBase | None:
        env = _base_env(self)
        if not callable(getattr(env, "set_light", None)):
            raise TypeError(f"{type(env).__name__} has no set_light(diffuse) hook.")
        env.set_light(self.diffuse)
        return super()._reset_env_preprocess(tensordict)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(diffuse={self.diffuse})"


class CameraShift(Transform):
    """Rotates the observation camera before every reset (a renderer setting).

    Calls ``base_env.rotate_camera(yaw_deg, pitch_deg)``, which rotates from the nominal
    orientation, so the shift never compounds; reset and goal frames see the rotated view.

    Args:
        yaw_deg (float): rotation about the world vertical, in degrees.
        pitch_deg (float): rotation about the camera's horizontal axis, in degrees.

    Examples:
        >>> CameraShift(10.0, 10.0)
        CameraShift(yaw_deg=10.0, pitch_deg=10.0)
    """

    def __init__(self, yaw_deg: float, pitch_deg: float):
        super().__init__(in_keys=[], out_keys=[])
        self.yaw_deg, self.pitch_deg = float(yaw_deg), float(pitch_deg)

    def _reset_env_preprocess(self, tensordict: TensorDictBase | None) -> TensorDictBase | None:
        env = _base_env(self)
        if not callable(getattr(env, "rotate_camera", None)):
            raise TypeError(f"{type(env).__name__} has no rotate_camera(yaw_deg, pitch_deg) hook.")
        env.rotate_camera(self.yaw_deg, self.pitch_deg)
        return super()._reset_env_preprocess(tensordict)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(yaw_deg={self.yaw_deg}, pitch_deg={self.pitch_deg})"
