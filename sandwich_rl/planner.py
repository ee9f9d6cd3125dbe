"""Warm-started latent CEM (paper §IV-A) as a TorchRL :class:`~torchrl.modules.planners.MPCPlannerBase`."""
from __future__ import annotations

import contextlib
import functools
import math
from collections.abc import Sequence
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase
from torchrl.modules.planners import MPCPlannerBase

from sandwich_rl.world_model import JEPAWorldModel, check_finite, device_of

__all__ = ["LatentCEMPlanner", "COSTS", "PLAN_FROM", "ICEM", "colored_noise", "plan_noise", "population_sizes"]

COSTS = ("all", "terminal", "staged")
PLAN_FROM = ("mean", "best")  # what a cycle returns: the final CEM mean, or the cheapest candidate it scored
# iCEM's pieces at the settings of Pinneri et al. (CoRL 2020, arXiv 2008.06389): colored noise of
# exponent 2, 30% of the elites kept within and across cycles, a population shrinking by 1.25 per
# iteration, the best candidate executed. Passed as planner keywords (``--planning`` of the grid).
ICEM = {"noise_beta": 2.0, "keep_elites": 0.3, "shift_elites": True, "population_decay": 1.25, "plan_from": "best"}


def colored_noise(beta: float, shape: tuple[int, ...], randn) -> torch.Tensor:
    """Gaussian noise ``shape`` whose power spectrum along the last dimension falls as ``f^-beta``,
    each sample of unit variance in expectation (Timmer & König's method, as iCEM samples).

    ``randn(*size)`` draws standard normals (a seeded generator's), so the noise is reproducible
    and ``beta = 0`` is that draw itself: white noise, exactly.

    Examples:
        >>> g = torch.Generator().manual_seed(0)
        >>> white = colored_noise(0.0, (2, 25), lambda *s: torch.randn(*s, generator=g))
        >>> torch.equal(white, torch.randn(2, 25, generator=torch.Generator().manual_seed(0)))
        True
        >>> pink = colored_noise(2.0, (4000, 25), lambda *s: torch.randn(*s, generator=g))
        >>> round(float(pink.var()), 1)
        1.0
    """
    if beta < 0 or not math.isfinite(beta):
        raise ValueError(f"noise_beta must be a finite number >= 0, got {beta}")
    if beta == 0:
        return randn(*shape)
    steps = shape[-1]
    freqs = torch.fft.rfftfreq(steps, dtype=torch.float64)
    freqs[0] = 1.0 / steps  # the lowest frequency stands in for 0 (no infinite power at DC)
    scale = freqs.pow(-beta / 2.0)
    real, imag = randn(*shape[:-1], 2, len(freqs)).to(torch.float64).unbind(-2)
    real, imag = real * scale, imag * scale
    imag[..., 0] = 0.0  # the DC and (even length) Nyquist terms of a real signal are real
    real[..., 0] *= math.sqrt(2.0)
    if steps % 2 == 0:
        imag[..., -1] = 0.0
        real[..., -1] *= math.sqrt(2.0)
    # the expected variance of the signal this spectrum makes, to normalise it to one
    power = scale.pow(2)
    power[1: -1 if steps % 2 == 0 else None] *= 2.0
    sigma = math.sqrt(float(power.sum()) * 2.0) / steps
    noise = torch.fft.irfft(torch.complex(real, imag), n=steps) / sigma
    return noise.to(torch.get_default_dtype())


def plan_noise(beta: float, count: int, horizon: int, block_shape: tuple[int, int], randn) -> torch.Tensor:
    """CEM's noise for ``count`` plans ``(count, horizon, frameskip, action_dim)``: white for
    ``beta = 0`` (the draw ``randn(count, horizon, frameskip, action_dim)``, as the paper's CEM
    samples), else :func:`colored_noise` over the plan's ``horizon * frameskip`` low-level steps,
    each action dimension its own signal (temporally correlated within a plan, not across dimensions).

    Examples:
        >>> g = torch.Generator().manual_seed(0)
        >>> plan_noise(1.0, 8, 5, (5, 2), lambda *s: torch.randn(*s, generator=g)).shape
        torch.Size([8, 5, 5, 2])
    """
    frameskip, action_dim = block_shape
    if beta == 0:
        return randn(count, horizon, frameskip, action_dim)
    noise = colored_noise(beta, (count, action_dim, horizon * frameskip), randn)
    return noise.transpose(1, 2).reshape(count, horizon, frameskip, action_dim)


def population_sizes(num_candidates: int, top_k: int, iterations: int, decay: float = 1.0) -> list[int]:
    """Candidates per CEM iteration: ``num_candidates`` shrunk by ``decay`` each iteration, never
    below ``2 * top_k`` (iCEM's schedule; ``decay = 1`` keeps the population, as the paper's CEM).

    Examples:
        >>> population_sizes(200, 30, 5, decay=1.25)
        [200, 160, 128, 102, 82]
        >>> population_sizes(200, 30, 3)
        [200, 200, 200]
    """
    if decay < 1 or not math.isfinite(decay):
        raise ValueError(f"population_decay must be a finite number >= 1, got {decay}")
    return [max(int(round(num_candidates * decay ** -i)), min(2 * top_k, num_candidates)) for i in range(iterations)]


class _TaskSpecs(EnvBase):
    """The observation/action specs the planner reads and writes.

    :class:`MPCPlannerBase` takes an environment to learn its keys and action bounds from.
    Imagined rollouts here run in latent space (:meth:`JEPAWorldModel.rollout`), never through
    ``env.rollout``, so this env has specs but no dynamics of its own.
    """

    batch_locked = False

    def __init__(self, model: JEPAWorldModel, keys: dict[str, NestedKey]):
        super().__init__(batch_size=torch.Size([]))
        cfg = model.config
        image = (cfg.image_size, cfg.image_size, 3)
        obs = {keys["pixels"]: Unbounded(image, dtype=torch.uint8), keys["goal_pixels"]: Unbounded(image, dtype=torch.uint8)}
        if cfg.has_proprio:
            obs[keys["proprio"]] = Unbounded((cfg.proprio_in,))
            obs[keys["goal_proprio"]] = Unbounded((cfg.proprio_in,))
        self.observation_spec = Composite(obs)
        self.action_spec = Bounded(-1.0, 1.0, (cfg.frameskip, cfg.action_in))
        self.reward_spec = Unbounded((1,))

    def _reset(self, tensordict):
        raise NotImplementedError("the latent planner imagines rollouts with JEPAWorldModel.rollout")

    _step = _reset

    def _set_seed(self, seed):
        return seed


class LatentCEMPlanner(MPCPlannerBase):
    """Cross-entropy-method planning through a latent world model, warm-started across cycles.

    Every call samples ``num_candidates`` action sequences of ``horizon`` blocks around the
    current mean (sample 0 *is* the mean), rolls all of them out in one batch, keeps the
    ``top_k`` of lowest cost, refits mean and std, repeats ``optim_steps`` times, and returns
    the first block of the final mean. The other blocks, shifted by one and padded with a zero
    block, are the next call's initial mean (cleared by :meth:`reset`); the std restarts at 1.

    The cost of a rollout is ``Σ_t w_t [MSE(ẑ_v,t, g_v) + α MSE(ẑ_p,t, g_p)]`` against the
    encoded goal, with ``w_t ∝ 2^t`` (``"all"``), only the last step (``"terminal"``), or
    ``"staged"``: terminal for the first ``terminal_cycles`` calls of an episode, then all.

    CEM samples in the data's normalised action units (the model's
    :attr:`~sandwich_rl.JEPAWorldModel.action_statistics`: std 1 there is the data's std) and the
    returned block is de-normalised and clipped to ``[-1, 1]`` (:meth:`to_actions`). A model whose
    statistics are 0 and 1 plans in raw units.

    Reads ``pixels``, ``proprio``, ``goal_pixels``, ``goal_proprio`` and, when present, a
    ``context`` sub-tensordict with up to ``K - 1`` earlier frames (``pixels``, ``proprio``)
    and the action blocks executed from them (``action``).

    Args:
        model: the (possibly residual-corrected) world model; :attr:`model` can be swapped.
        num_candidates, top_k, optim_steps, horizon: CEM settings (200, 30, 10, 5).
        cost: ``"all"``, ``"terminal"`` or ``"staged"``.
        proprio_weight: α, the weight of the proprio term.
        rest_weight: the weight of ``z_v``'s features outside its object block (a model with
            ``object_dims``; the patch models': every feature but the object token's block); 1
            weighs every feature alike (the paper's cost), 0 prices the object block alone, as
            a state reference prices the object's pose. The mean over ``z_v``'s features is kept,
            so the block's own price does not move.
        object_weights: one weight per feature of the object block (``object_dims`` of them), in
            the block's grounded units: feature ``i`` costs ``w_i × (error_i / scale_i)²``, its
            squared error as :meth:`JEPAWorldModel.object_block` reads it, instead of its squared
            error as ``z_v`` holds it (``None``, the default). The cube's token holds the
            effector, the gripper's opening and the cube (``envs.cube:grasp_features``):
            ``[1, 1, 1, 0, 1, 1, 1]`` prices the cube and the effector alike, in decimetres, and
            leaves the opening free, as the cube's state reference does.
        terminal_cycles: calls that use the terminal cost under ``"staged"``.
        warm_start: reuse the previous plan as the initial mean.
        noise_beta: exponent of the candidates' noise spectrum over a plan's low-level steps
            (:func:`colored_noise`): 0 is white noise (the paper's CEM, exactly); iCEM uses 2-3.
        keep_elites: fraction of the ``top_k`` elites carried into the next iteration in place
            of the last samples (iCEM keeps 0.3; 0: none).
        shift_elites: carry the last iteration's kept elites, shifted one block, into the next
            cycle's first iteration (needs ``keep_elites``).
        population_decay: candidates shrink by this factor each iteration, to no fewer than
            ``2 top_k`` (:func:`population_sizes`; 1: a fixed population).
        plan_from: ``"mean"`` returns the final CEM mean (the paper's CEM); ``"best"`` the cheapest
            candidate scored in the cycle (iCEM). :data:`ICEM` holds the iCEM settings together.
        ensemble: more world models that share ``model``'s image encoder (fine-tunes of one model
            with its encoder frozen, e.g. ``recipes/pretrain.py --freeze-encoder``), or their
            checkpoint directories: every candidate is rolled out by each from ``model``'s latents
            with its own action encoder and predictor, and its cost is the members' mean cost plus
            ``disagreement_weight`` times their disagreement (:meth:`ensemble_cost`). Empty: the
            model alone, exactly as without it.
        disagreement_weight: the price of the members' disagreement (the variance of their
            predicted ``z_v`` across members, weighed over features and steps as the cost is);
            0 with an ensemble prices the mean cost alone.
        autocast_dtype: run the imagined rollouts under CPU autocast in this dtype (e.g.
            ``torch.bfloat16``; ``None``: full precision). Costs are compared in fp32.
        compile: run the imagined rollouts through :func:`torch.compile` (fixed shapes: one
            compilation per context length and batch, tens of seconds each, the first time a
            process plans with them). Equal to the eager rollout to float rounding, not bitwise.
        seed: seed of the planner's own noise generator (see :meth:`reset`).
        action_key, pixels_key, proprio_key, goal_pixels_key, goal_proprio_key, context_key:
            tensordict keys.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from sandwich_rl import JEPAWorldModel, WorldModelConfig
        >>> wm = JEPAWorldModel(WorldModelConfig.preset("tiny")).eval()
        >>> planner = LatentCEMPlanner(wm, num_candidates=16, top_k=4, optim_steps=2)
        >>> frame = torch.zeros(16, 16, 3, dtype=torch.uint8)
        >>> td = TensorDict({"pixels": frame, "proprio": torch.zeros(4),
        ...                  "goal_pixels": frame, "goal_proprio": torch.zeros(4)}, [])
        >>> planner(td)["action"].shape
        torch.Size([5, 2])
    """

    def __init__(
        self,
        model: JEPAWorldModel,
        *,
        num_candidates: int = 200,
        top_k: int = 30,
        optim_steps: int = 10,
        horizon: int = 5,
        cost: str = "all",
        proprio_weight: float = 0.0,
        rest_weight: float = 1.0,
        object_weights: Sequence[float] | None = None,
        terminal_cycles: int = 5,
        warm_start: bool = True,
        noise_beta: float = 0.0,
        keep_elites: float = 0.0,
        shift_elites: bool = False,
        population_decay: float = 1.0,
        plan_from: str = "mean",
        ensemble: Sequence[JEPAWorldModel | str | Path] = (),
        disagreement_weight: float = 0.0,
        autocast_dtype: torch.dtype | None = None,
        compile: bool = False,
        seed: int = 0,
        action_key: NestedKey = "action",
        pixels_key: NestedKey = "pixels",
        proprio_key: NestedKey = "proprio",
        goal_pixels_key: NestedKey = "goal_pixels",
        goal_proprio_key: NestedKey = "goal_proprio",
        context_key: NestedKey = "context",
    ):
        if cost not in COSTS:
            raise ValueError(f"cost must be one of {COSTS}, got {cost!r}")
        if not (isinstance(rest_weight, (int, float)) and math.isfinite(rest_weight) and rest_weight >= 0):
            raise ValueError(f"rest_weight must be a finite number >= 0 (1: the paper's cost), got {rest_weight!r}")
        if rest_weight != 1 and not model.config.object_dims:
            raise ValueError("rest_weight weighs z_v outside its object block, and this model's latent has none "
                             "(its config has object_dims = 0)")
        if object_weights is not None:
            dims = model.config.object_dims
            if not dims:
                raise ValueError("object_weights weighs the object block's features, and this model's latent has none "
                                 "(its config has object_dims = 0)")
            if isinstance(object_weights, (str, bytes)) or not hasattr(object_weights, "__len__") or len(object_weights) != dims:
                raise ValueError(f"object_weights needs one weight per feature of the object block ({dims}), "
                                 f"got {object_weights!r}")
            if not all(isinstance(w, (int, float)) and math.isfinite(w) and w >= 0 for w in object_weights):
                raise ValueError(f"object_weights must be finite numbers >= 0, got {list(object_weights)!r}")
            object_weights = tuple(float(w) for w in object_weights)
        if not 0 < top_k <= num_candidates:
            raise ValueError(f"need 0 < top_k <= num_candidates, got top_k={top_k}, num_candidates={num_candidates}")
        if not (isinstance(noise_beta, (int, float)) and math.isfinite(noise_beta) and noise_beta >= 0):
            raise ValueError(f"noise_beta must be a finite number >= 0 (0: white noise, the paper's CEM), got {noise_beta!r}")
        if not (isinstance(keep_elites, (int, float)) and 0.0 <= keep_elites <= 1.0):
            raise ValueError(f"keep_elites is the fraction of the top_k elites carried to the next iteration: it must "
                             f"be in [0, 1], got {keep_elites!r}")
        if shift_elites and not keep_elites:
            raise ValueError("shift_elites carries the kept elites into the next cycle: it needs keep_elites > 0")
        if plan_from not in PLAN_FROM:
            raise ValueError(f"plan_from must be one of {PLAN_FROM}, got {plan_from!r}")
        population_sizes(num_candidates, top_k, 1, population_decay)  # refuses a decay below 1
        if not (isinstance(disagreement_weight, (int, float)) and math.isfinite(disagreement_weight)
                and disagreement_weight >= 0):
            raise ValueError(f"disagreement_weight must be a finite number >= 0, got {disagreement_weight!r}")
        if isinstance(ensemble, (str, Path)):
            raise ValueError(f"ensemble is a list of world models or checkpoint directories, got one path {ensemble!r}: "
                             "put it in a list")
        if disagreement_weight and not ensemble:
            raise ValueError("disagreement_weight prices an ensemble's disagreement: give the ensemble's members")
        members = [_ensemble_member(model, m, i) for i, m in enumerate(ensemble)]
        self.keys = dict(
            pixels=pixels_key, proprio=proprio_key, goal_pixels=goal_pixels_key, goal_proprio=goal_proprio_key
        )
        super().__init__(_TaskSpecs(model, self.keys), action_key=action_key)
        self.model = model
        self.num_candidates, self.top_k, self.optim_steps, self.horizon = num_candidates, top_k, optim_steps, horizon
        self.cost, self.proprio_weight, self.terminal_cycles = cost, proprio_weight, terminal_cycles
        self.rest_weight = float(rest_weight)
        self.object_weights = object_weights
        self.warm_start = warm_start
        self.noise_beta, self.keep_elites, self.shift_elites = float(noise_beta), float(keep_elites), shift_elites
        self.population_decay, self.plan_from = float(population_decay), plan_from
        self.ensemble = members
        self._ensemble_sources = [str(m) if isinstance(m, (str, Path)) else m for m in ensemble]
        self.disagreement_weight = float(disagreement_weight)
        self.autocast_dtype = autocast_dtype
        self.compile = compile
        self._compiled = None  # (model, its compiled rollout)
        self.context_key = context_key
        self.generators = [torch.Generator().manual_seed(seed)]  # one per episode planned together
        self._plans: torch.Tensor | None = None  # (E, horizon, frameskip, action_in): the warm starts
        self._elites: torch.Tensor | None = None  # (E, kept, horizon, ...) in planning units: shift_elites' memory
        self.cycle = 0
        self.last_costs = torch.full((1,), math.nan)  # per episode of the last cem() call: see last_cost

    def reset(self, seed: int | None = None, *, seeds: list[int] | None = None) -> None:
        """Starts an episode: clears the warm start and the cycle count; reseeds if given.

        With ``seeds``, starts ``len(seeds)`` episodes planned together (:meth:`optimize_episodes`),
        episode ``i`` drawing its noise from its own generator seeded ``seeds[i]``: the noise the
        sequential planner reset with that seed draws.
        """
        self._plans = None
        self._elites = None
        self.cycle = 0
        if seeds is not None:
            self.generators = [torch.Generator().manual_seed(int(s)) for s in seeds]
        elif seed is not None:
            self.generators = [self.generators[0].manual_seed(seed)]
        else:
            self.generators = self.generators[:1]

    def settings(self) -> dict:
        """The keyword arguments that build this planner again on another model: every
        constructor argument but ``model`` and ``seed`` (the noise is reseeded by :meth:`reset`).

        Examples:
            >>> from sandwich_rl import JEPAWorldModel
            >>> wm = JEPAWorldModel("tiny").eval()
            >>> planner = LatentCEMPlanner(wm, num_candidates=8, top_k=2, noise_beta=2.0, plan_from="best")
            >>> copy = LatentCEMPlanner(wm, **planner.settings())
            >>> copy.noise_beta, copy.plan_from, copy.num_candidates
            (2.0, 'best', 8)
        """
        keys = {f"{name}_key": key for name, key in self.keys.items()}
        return dict(
            num_candidates=self.num_candidates, top_k=self.top_k, optim_steps=self.optim_steps, horizon=self.horizon,
            cost=self.cost, proprio_weight=self.proprio_weight, rest_weight=self.rest_weight,
            **({"object_weights": list(self.object_weights)} if self.object_weights is not None else {}),
            terminal_cycles=self.terminal_cycles, warm_start=self.warm_start, noise_beta=self.noise_beta, keep_elites=self.keep_elites,
            shift_elites=self.shift_elites, population_decay=self.population_decay, plan_from=self.plan_from,
            **({"ensemble": list(self._ensemble_sources), "disagreement_weight": self.disagreement_weight}
               if self.ensemble else {}),
            autocast_dtype=self.autocast_dtype, compile=self.compile, action_key=self.out_keys[0],
            context_key=self.context_key, **keys,
        )

    @property
    def generator(self) -> torch.Generator:
        """The noise generator of the (first) episode."""
        return self.generators[0]

    @property
    def last_cost(self) -> float:
        """The cost of the cheapest candidate of the last call's last CEM iteration: the latent
        distance to the goal the model expects the plan to leave (NaN before the first call)."""
        return float(self.last_costs[0])

    @property
    def plan(self) -> torch.Tensor | None:
        """The last full plan of the (first) episode, ``(horizon, frameskip, action_in)``."""
        return None if self._plans is None else self._plans[0]

    def step_weights(self) -> torch.Tensor:
        """The per-step cost weights ``(horizon,)`` used by the current call."""
        h = self.horizon
        terminal = self.cost == "terminal" or (self.cost == "staged" and self.cycle < self.terminal_cycles)
        if terminal:
            w = torch.zeros(h)
            w[-1] = 1.0
            return w  # moved to the cost's device by rollout_cost
        w = 2.0 ** torch.arange(h, dtype=torch.float32)
        return w / w.sum()

    def feature_weights(self, shape: torch.Size) -> torch.Tensor | None:
        """The cost's weight of each feature of a frame's ``z_v`` of ``shape`` (``(Dv,)``, a patch
        model's ``(P + 1, Dv)``): ``rest_weight`` outside the object block, 1 in it (or
        ``object_weights`` over the block's scale squared); ``None`` when every weight is 1.

        Examples:
            >>> from sandwich_rl import JEPAWorldModel, WorldModelConfig
            >>> wm = JEPAWorldModel(WorldModelConfig.preset("tiny", object_dims=2, object_scale=(2.0, 4.0))).eval()
            >>> LatentCEMPlanner(wm, rest_weight=0.0).feature_weights(torch.Size([6])).tolist()
            [0.0, 0.0, 0.0, 0.0, 1.0, 1.0]
            >>> LatentCEMPlanner(wm, rest_weight=0.0, object_weights=[1, 0]).feature_weights(torch.Size([6])).tolist()
            [0.0, 0.0, 0.0, 0.0, 0.25, 0.0]
        """
        if self.rest_weight == 1 and self.object_weights is None:
            return None
        w = torch.full(shape, self.rest_weight)
        block = w[-1] if len(shape) > 1 else w  # a patch model's object token is its last
        if self.object_weights is None:
            block[-self.model.config.object_dims :] = 1.0
        else:
            scale = torch.tensor(self.model.config.object_scales)
            block[-self.model.config.object_dims :] = torch.tensor(self.object_weights) / scale.pow(2)
        return w

    def rollout_cost(self, pred_v, pred_p, goal_v, goal_p) -> torch.Tensor:
        """Cost ``(N,)`` of predicted latents ``(N, H, ...)`` against goal latents."""
        d = (pred_v - goal_v.unsqueeze(1)).pow(2)
        w = self.feature_weights(d.shape[2:])
        c = (d if w is None else d * w.to(d)).flatten(2).mean(-1)  # (N, H)
        if self.proprio_weight and pred_p is not None:
            c = c + self.proprio_weight * (pred_p - goal_p.unsqueeze(1)).pow(2).mean(-1)
        return (c * self.step_weights().to(c)).sum(-1)

    def ensemble_cost(self, preds, goal_v, goal_p) -> torch.Tensor:
        """Cost ``(N,)`` of the members' predictions ``[(pred_v, pred_p), ...]`` (the model's first;
        the model's alone without an ensemble, priced by :meth:`rollout_cost`):
        the mean of their :meth:`rollout_cost` plus ``disagreement_weight`` times
        ``Σ_t w_t · mean_features(f · Var_members(ẑ_v,t))``, with the cost's step weights ``w_t``
        and feature weights ``f`` (``rest_weight``), so the disagreement is priced where the
        distance is.

        Examples:
            >>> import copy, torch
            >>> from sandwich_rl import JEPAWorldModel
            >>> wm = JEPAWorldModel("tiny").eval()
            >>> member = copy.deepcopy(wm)  # shares wm's image encoder, as a fine-tune on its frozen latents does
            >>> planner = LatentCEMPlanner(wm, ensemble=[member], disagreement_weight=2.0, cost="terminal")
            >>> goal = torch.zeros(1, 8)
            >>> a, b = torch.ones(1, 5, 8), 3 * torch.ones(1, 5, 8)  # costs 1 and 9, variance 1
            >>> planner.ensemble_cost([(a, None), (b, None)], goal, None).tolist()
            [7.0]
        """
        if len(preds) == 1:  # the model alone: its own cost, as without an ensemble
            return self.rollout_cost(*preds[0], goal_v, goal_p)
        cost = torch.stack([self.rollout_cost(v, p, goal_v, goal_p) for v, p in preds]).mean(0)
        if self.disagreement_weight:
            var = torch.stack([v for v, _ in preds]).var(0, unbiased=False)  # (N, H, ...)
            w = self.feature_weights(var.shape[2:])
            d = (var if w is None else var * w.to(var)).flatten(2).mean(-1)  # (N, H)
            cost = cost + self.disagreement_weight * (d * self.step_weights().to(d)).sum(-1)
        return cost

    def planning(self, tensordict: TensorDictBase) -> torch.Tensor:
        z_v, z_p, actions, goal_v, goal_p = self._encode(tensordict)
        plan = self.optimize(z_v.unsqueeze(0), z_p.unsqueeze(0) if z_p is not None else None, actions, goal_v, goal_p)
        return plan[0].to(tensordict.get(self.keys["pixels"]).device)  # the env's device, whatever the model's

    def plan_episodes(self, pixels, proprio, past_actions, goal_pixels, goal_proprio, rows: torch.Tensor) -> torch.Tensor:
        """Plans the episodes ``rows`` (of those :meth:`reset` started) from their observations:
        the last ``T <= K`` frames ``pixels (e, T, H, W, 3)`` (and ``proprio (e, T, proprio_in)``),
        the ``T - 1`` blocks executed from them ``(e, T - 1, frameskip, action_in)`` and the goals
        ``goal_pixels (e, H, W, 3)``, ``goal_proprio (e, proprio_in)``; returns the plans
        ``(e, horizon, frameskip, action_in)`` on the model's device (:meth:`optimize_episodes`).
        :meth:`planning` is one episode of it.
        """
        z_v, z_p, goal_v, goal_p = self._encode_episodes(pixels, proprio, goal_pixels, goal_proprio)
        return self.optimize_episodes(z_v, z_p, past_actions.to(z_v.device), goal_v, goal_p, rows)

    def sequence_cost(self, tensordict: TensorDictBase, actions: torch.Tensor) -> torch.Tensor:
        """The cost ``(M,)`` this planner gives action sequences ``(M, horizon, frameskip, action_in)``
        from the observation, context and goal in ``tensordict`` (with the current call's step
        weights), e.g. to compare its own plan with an expert's.

        Examples:
            >>> import torch
            >>> from tensordict import TensorDict
            >>> from sandwich_rl import JEPAWorldModel
            >>> planner = LatentCEMPlanner(JEPAWorldModel("tiny").eval(), num_candidates=8, top_k=2, optim_steps=1)
            >>> frame = torch.zeros(16, 16, 3, dtype=torch.uint8)
            >>> td = TensorDict(pixels=frame, proprio=torch.zeros(4), goal_pixels=frame, goal_proprio=torch.zeros(4))
            >>> planner.sequence_cost(td, torch.zeros(3, 5, 5, 2)).shape
            torch.Size([3])
        """
        encoded = self._encode(tensordict)
        preds = [self._predict(encoded, actions, m) for m in [self.model, *self.ensemble]]
        return self.ensemble_cost(preds, *encoded[3:])

    def predict_sequences(self, tensordict: TensorDictBase, actions: torch.Tensor):
        """The latents ``(M, horizon, ...)`` (visual, proprio or ``None``) the model predicts for
        action sequences ``(M, horizon, frameskip, action_in)`` from the observation and context
        in ``tensordict``: what :meth:`sequence_cost` scores."""
        return self._predict(self._encode(tensordict), actions)

    def _predict(self, encoded, actions: torch.Tensor, model=None):
        model = self.model if model is None else model  # an ensemble member rolls out the model's latents
        z_v, z_p, past, _, _ = encoded
        m, h = actions.shape[0], actions.shape[1]
        with torch.inference_mode():
            expand = lambda x: x.unsqueeze(0).expand(m, *x.shape)  # noqa: E731
            z_a = torch.cat([expand(model.encode_action_raw(past)), model.encode_action_raw(actions)], 1)
            pred_v, pred_p = model.rollout(z_v.unsqueeze(0), z_p.unsqueeze(0) if z_p is not None else None, z_a, h)
        return pred_v.float(), pred_p.float() if pred_p is not None else None

    def _encode(self, tensordict: TensorDictBase):
        """Latents of the last ``K`` frames ``(T, ...)``, the ``T - 1`` executed blocks and the goal ``(1, ...)``."""
        if tensordict.batch_dims:
            raise ValueError(f"LatentCEMPlanner plans one episode at a time, got batch size {tensordict.batch_size}")
        keys = self.keys
        has_p = self.model.config.has_proprio
        pixels = tensordict.get(keys["pixels"]).unsqueeze(0)
        proprio = tensordict.get(keys["proprio"]).unsqueeze(0) if has_p else None
        context = tensordict.get(self.context_key, None)
        actions = torch.zeros(0, *self.action_spec.shape)
        if context is not None and context.batch_size[0] > 0:
            pixels = torch.cat([context.get("pixels").to(pixels.device), pixels])
            proprio = torch.cat([context.get("proprio").to(proprio.device), proprio]) if has_p else None
            actions = context.get("action")
        k = self.model.config.history
        pixels, actions = pixels[-k:], actions[-(k - 1):] if k > 1 else actions[:0]
        proprio = proprio[-k:] if proprio is not None else None
        z_v, z_p, goal_v, goal_p = self._encode_episodes(
            pixels[None], proprio[None] if has_p else None, tensordict.get(keys["goal_pixels"]).unsqueeze(0),
            tensordict.get(keys["goal_proprio"]).unsqueeze(0) if has_p else None)
        return z_v[0], z_p[0] if z_p is not None else None, actions.to(z_v.device), goal_v, goal_p

    def _encode_episodes(self, pixels, proprio, goal_pixels, goal_proprio):
        """Checked and encoded observations of ``e`` episodes: frames ``(e, T, H, W, 3)`` (and
        proprio ``(e, T, proprio_in)``) → ``z_v (e, T, ...)``, ``z_p (e, T, Dp)``; goals
        ``(e, H, W, 3)`` → ``goal_v (e, ...)``, ``goal_p (e, Dp)``, on the model's device."""
        has_p = self.model.config.has_proprio
        checks = {"pixels": pixels, "goal_pixels": goal_pixels, **({"proprio": proprio, "goal_proprio": goal_proprio} if has_p else {})}
        for key, value in checks.items():
            check_finite(f"the planner's {self.keys[key]!r}", value)
        device = device_of(self.model)  # the env's observations go to the model's device
        e, t = pixels.shape[:2]
        with torch.inference_mode():
            z_v, z_p = self.model.encode_obs(pixels.flatten(0, 1).to(device), proprio.flatten(0, 1).to(device) if has_p else None)
            goal_v, goal_p = self.model.encode_obs(goal_pixels.to(device), goal_proprio.to(device) if has_p else None)
        return z_v.reshape(e, t, *z_v.shape[1:]), z_p.reshape(e, t, -1) if z_p is not None else None, goal_v, goal_p

    def optimize(self, z_v, z_p, past_actions, goal_v, goal_p) -> torch.Tensor:
        """CEM over action sequences from encoded context ``(1, T, ...)`` and goal ``(1, ...)``.

        ``past_actions`` are the ``T - 1`` blocks executed from the first context frames.
        Returns the plan ``(horizon, frameskip, action_in)`` and stores it for the warm start.

        Runs under :func:`torch.inference_mode`; the plan it returns is an ordinary tensor, so it
        can enter the adaptation buffer and a backward pass later.
        """
        return self.optimize_episodes(z_v, z_p, past_actions.unsqueeze(0), goal_v, goal_p, torch.zeros(1, dtype=torch.long))[0]

    def optimize_episodes(self, z_v, z_p, past_actions, goal_v, goal_p, rows: torch.Tensor) -> torch.Tensor:
        """CEM for the episodes ``rows`` of those :meth:`reset` started (each with its own noise
        generator and warm start), in one call of :meth:`cem`; returns their plans
        ``(e, horizon, frameskip, action_in)`` and keeps them as the next warm starts.

        Inputs are per episode in ``rows``: context ``z_v (e, T, ...)``, ``z_p (e, T, Dp)``, executed
        blocks ``past_actions (e, T - 1, frameskip, action_in)``, goals ``goal_v (e, ...)``.
        Episodes that ended are simply left out of ``rows``.
        """
        mean = self.initial_means(None if self._plans is None else self._plans[rows], len(rows), z_v.device)
        plans = self.cem(z_v, z_p, past_actions, goal_v, goal_p, mean, [self.generators[int(i)] for i in rows], rows)
        if self._plans is None:
            self._plans = torch.zeros(len(self.generators), *plans.shape[1:], device=plans.device)
        self._plans[rows] = plans
        self.cycle += 1
        return plans.clone()

    def initial_means(self, plans: torch.Tensor | None, count: int, device) -> torch.Tensor:
        """The CEM means ``(count, horizon, frameskip, action_in)`` in planning units that ``count``
        episodes start a call from: with a warm start, their previous ``plans`` shifted by one
        block and padded with the data's mean block (zeros); otherwise (or without plans) zeros."""
        if not self.warm_start or plans is None:
            return torch.zeros(count, self.horizon, *self.action_spec.shape, device=device)
        pad = torch.zeros(plans.shape[0], 1, *plans.shape[2:], device=plans.device)
        return torch.cat([self.to_planning_units(plans[:, 1:]), pad], 1)

    def cem(self, z_v, z_p, past_actions, goal_v, goal_p, mean: torch.Tensor,
            generators: list[torch.Generator], rows: torch.Tensor | None = None) -> torch.Tensor:
        """The CEM iterations for ``E = len(generators)`` episodes at once, with this planner's
        settings and cost; every episode's candidates share one predictor batch of ``E * N``.

        Args:
            z_v, z_p: encoded context ``(E, T, ...)`` (``z_p`` may be ``None``).
            past_actions: the ``T - 1`` executed blocks ``(E, T - 1, frameskip, action_in)``.
            goal_v, goal_p: encoded goals ``(E, ...)``.
            mean: initial means ``(E, horizon, frameskip, action_in)`` in planning units.
            generators: episode ``i`` draws its noise from ``generators[i]`` (on the CPU, then
                moved: the same noise on every device).
            rows: which of the started episodes these are (their kept elites, with
                ``shift_elites``); ``None``: no memory across calls.

        Returns:
            The plans ``(E, horizon, frameskip, action_in)``, de-normalised and clipped: the final
            mean, or with ``plan_from="best"`` the cheapest candidate scored in any iteration; the
            cost of each episode's cheapest candidate of the last iteration (of any, with
            ``"best"``) is left in :attr:`last_costs` ``(E,)``. Updates neither the warm start nor the cycle count
            (:meth:`optimize_episodes` does).
        """
        with torch.inference_mode(), self._low_precision_weights():
            return self._cem(z_v, z_p, past_actions, goal_v, goal_p, mean, generators, rows)

    def _low_precision_weights(self):
        """Swaps in the predictor's matrices (``nn.Linear`` weights) cast once for this call.

        Autocast casts frozen weights again at every matmul (it caches only leaves that require
        grad), which is a fifth of a bf16 cycle; the arm's own weights may change between
        calls, so they are cast afresh each call.
        """
        predictor = getattr(self.model, "predictor", None)
        if self.autocast_dtype is None or not isinstance(predictor, torch.nn.Module):
            return contextlib.nullcontext()
        dtype = self.autocast_dtype
        matrices = TensorDict.from_module(predictor).apply(lambda w: w.to(dtype) if w.dim() == 2 else w)
        return matrices.to_module(predictor)

    def _rollout(self):
        """The model's rollout, compiled once per model when :attr:`compile` is set."""
        if not self.compile:
            return self.model.rollout
        if self._compiled is None or self._compiled[0] is not self.model:
            self._compiled = (self.model, torch.compile(self.model.rollout, dynamic=False))
        return self._compiled[1]

    def _action_units(self):
        # a model without action statistics (any object with the rollout interface) plans in raw units
        stats = getattr(self.model, "action_statistics", None)
        return stats if stats is not None else (0.0, 1.0)

    def to_planning_units(self, actions: torch.Tensor) -> torch.Tensor:
        """Raw action blocks ``(..., frameskip, action_in)`` → the units CEM samples in
        (standardised with the model's :attr:`~sandwich_rl.JEPAWorldModel.action_statistics`)."""
        loc, scale = self._action_units()
        return (actions - loc) / scale

    def to_actions(self, units: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Samples in planning units → ``(units, actions)``: the raw blocks de-normalised and clipped
        to the action spec, and the clipped samples back in planning units (what CEM refits on).

        Examples:
            >>> import torch
            >>> from sandwich_rl import JEPAWorldModel
            >>> wm = JEPAWorldModel("tiny").eval()
            >>> wm.set_action_statistics(torch.tensor([0.0, 0.5]), torch.tensor([0.2, 0.4]))
            >>> planner = LatentCEMPlanner(wm, num_candidates=8, top_k=2, optim_steps=1)
            >>> units, actions = planner.to_actions(torch.tensor([[1.0, 2.0]]).expand(5, 2))
            >>> actions[0].tolist(), units[0].tolist()  # 0.5 + 0.4 * 2 = 1.3 is clipped to 1
            ([0.20000000298023224, 1.0], [1.0, 1.25])
        """
        loc, scale = self._action_units()
        low, high = (bound.to(units.device) for bound in (self.action_spec.space.low, self.action_spec.space.high))
        actions = torch.maximum(torch.minimum(loc + scale * units, high), low)
        return (actions - loc) / scale, actions

    def _cem(self, z_v, z_p, past_actions, goal_v, goal_p, mean, generators, rows=None) -> torch.Tensor:
        e, n, h = len(generators), self.num_candidates, self.horizon
        shape = self.action_spec.shape  # (frameskip, action_in)
        device = z_v.device
        std = torch.ones_like(mean)
        autocast = (contextlib.nullcontext() if self.autocast_dtype is None
                    else torch.autocast(device.type, self.autocast_dtype))
        members = [self.model, *self.ensemble]
        pasts = [m.encode_action_raw(past_actions) for m in members]  # (E, T-1, Da), each member's own
        if e == 1:  # one episode: its context broadcasts over the candidates
            pasts = [past.expand(n, -1, -1) for past in pasts]
        else:  # episode-major rows: episode i's N candidates are rows [i N, (i + 1) N)
            rep = lambda x: None if x is None else x.repeat_interleave(n, 0)  # noqa: E731
            z_v, z_p, goal_v, goal_p, pasts = rep(z_v), rep(z_p), rep(goal_v), rep(goal_p), [rep(p) for p in pasts]
        grouped = {"groups": e} if e > 1 else {}  # a one-episode model needs only rollout(z_v, z_p, z_a, h)
        pick = torch.arange(e, device=device)[:, None]
        rollout = self._rollout()
        kept = int(round(self.keep_elites * self.top_k))
        carried = self._carried_elites(rows, e, device) if kept and self.shift_elites else None
        best_cost = torch.full((e,), math.inf, device=device)
        best_plan = mean.clone()
        for n_i in population_sizes(n, self.top_k, self.optim_steps, self.population_decay):
            draws = [plan_noise(self.noise_beta, n_i, h, shape, functools.partial(torch.randn, generator=g))
                     for g in generators]
            noise = torch.stack(draws).to(device)
            candidates = mean[:, None] + std[:, None] * noise  # (E, N, H, fs, ad); sample 0 is the mean
            candidates[:, 0] = mean
            if carried is not None:  # elites of the last iteration (or cycle) take the last places
                m = min(carried.shape[1], n_i - 1)
                candidates[:, n_i - m:] = carried[:, :m]
            candidates, actions = self.to_actions(candidates)
            rows_of = (lambda x: x) if n_i == n else (lambda x: _first_of_groups(x, e, n, n_i))  # noqa: E731
            preds = []
            for i, (member, past) in enumerate(zip(members, pasts)):
                z_a = torch.cat([rows_of(past), member.encode_action_raw(actions.flatten(0, 1))], dim=1)  # (E N, T-1+H, Da)
                with autocast:
                    pred_v, pred_p = (rollout if i == 0 else member.rollout)(rows_of(z_v), rows_of(z_p), z_a, h, **grouped)
                preds.append((pred_v.float(), pred_p.float() if pred_p is not None else None))
            cost = self.ensemble_cost(preds, rows_of(goal_v), rows_of(goal_p))
            best = torch.topk(cost.reshape(e, n_i), self.top_k, largest=False)
            elites = candidates[pick, best.indices]
            if self.plan_from == "best":  # no data-dependent indexing: any device, the meta one too
                better = best.values[:, 0] < best_cost
                best_cost = torch.where(better, best.values[:, 0], best_cost)
                best_plan = torch.where(better.view(-1, *[1] * (best_plan.dim() - 1)), elites[:, 0], best_plan)
            mean, std = elites.mean(1), elites.std(1)
            if kept:
                carried = elites[:, :kept]
        self.last_costs = best.values[:, 0].float()  # (E,) the cheapest candidate of the last iteration
        if kept and self.shift_elites:
            self._remember_elites(rows, carried)
        if self.plan_from == "best":
            self.last_costs = best_cost.float()
            return self.to_actions(best_plan)[1]
        return self.to_actions(mean)[1]

    def _carried_elites(self, rows, e: int, device) -> torch.Tensor | None:
        """The elites the last cycle kept for ``rows``, shifted one block and padded with the mean
        block (zeros), to join this cycle's first iteration (None at an episode's first cycle)."""
        if self._elites is None or rows is None:
            return None
        elites = self._elites[rows].to(device)
        return torch.cat([elites[:, :, 1:], torch.zeros_like(elites[:, :, :1])], 2)

    def _remember_elites(self, rows, elites: torch.Tensor) -> None:
        if rows is None:
            return
        if self._elites is None:
            self._elites = torch.zeros(len(self.generators), *elites.shape[1:], device=elites.device)
        self._elites[rows] = elites


def _first_of_groups(x: torch.Tensor | None, e: int, n: int, n_i: int) -> torch.Tensor | None:
    """Rows ``(E * n, ...)`` grouped by episode → the first ``n_i`` of each group ``(E * n_i, ...)``
    (a shrunk population's context; one episode's context broadcasts and is sliced alike)."""
    if x is None:
        return None
    if x.shape[0] != e * n:  # one episode: (1, ...) contexts broadcast over the candidates
        return x
    return x.reshape(e, n, *x.shape[1:])[:, :n_i].flatten(0, 1)


def _ensemble_member(model: JEPAWorldModel, member, i: int) -> JEPAWorldModel:
    """Ensemble member ``i`` (a world model or its checkpoint directory), checked to share
    ``model``'s configuration and image encoder: the members roll out ``model``'s latents."""
    if isinstance(member, (str, Path)):
        member = JEPAWorldModel.from_checkpoint(member)
    if not isinstance(member, JEPAWorldModel):
        raise ValueError(f"ensemble member {i}: a world model or a checkpoint directory, got {type(member).__name__}")
    if member.config != model.config:
        raise ValueError(f"ensemble member {i} has another config than the model (model's, member's): "
                         f"{model.config.differences(member.config)}")
    ours, theirs = model.image_encoder.state_dict(), member.image_encoder.state_dict()
    if any(not torch.equal(ours[k], theirs[k].to(ours[k])) for k in ours):
        raise ValueError(f"ensemble member {i}: its image encoder differs from the model's; an ensemble's members "
                         "roll out the model's latents, so they share its encoder (fine-tunes with --freeze-encoder)")
    return member.eval().requires_grad_(False)
