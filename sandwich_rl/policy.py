"""The receding-horizon loop as one TensorDict policy: record, adapt, plan, act."""
from __future__ import annotations

import math
from collections import deque

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from sandwich_rl.adapter import TestTimeAdapter
from sandwich_rl.planner import LatentCEMPlanner

__all__ = ["AdaptivePlanningPolicy", "episode_seed"]


def context_history(tensordict: TensorDictBase, has_proprio: bool) -> list[tuple[TensorDictBase, torch.Tensor]]:
    """The ``(observation, action)`` pairs of the frames an env gives before the start.

    An env may give them at reset (``context_pixels``, ``context_action`` and, with proprio,
    ``context_proprio``; e.g. OGBench-Cube's LeWorldModel protocol), so that the first plan sees a
    full window; without them the list is empty.
    """
    if "context_pixels" not in tensordict.keys():
        return []
    pixels, actions = tensordict.get("context_pixels"), tensordict.get("context_action")
    pairs = []
    for j in range(pixels.shape[0]):
        obs = TensorDict({"pixels": pixels[j].clone()}, [])
        if has_proprio:
            obs["proprio"] = tensordict.get("context_proprio")[j].clone()
        pairs.append((obs, actions[j].clone()))
    return pairs


def episode_seed(seed: int, episode: int) -> int:
    """The seed of one episode's start, goal and planner noise: the same for every arm (the paired design).

    Examples:
        >>> episode_seed(1, 7)
        100007
    """
    return seed * 100_000 + episode


class AdaptivePlanningPolicy(TensorDictModuleBase):
    """Plan-execute-adapt policy for ``env.rollout`` and :class:`torchrl.collectors.Collector`.

    On every call it (1) at an episode start (``is_init`` True) resets the adapter, the planner's
    warm start and its own history, otherwise records the transition that the previous action
    produced and takes one adaptation step (with gradients enabled even under a collector's
    ``no_grad``); (2) plans from the last ``K`` frames with :class:`LatentCEMPlanner`; (3) writes
    the first action block, the adaptation loss, the one-step prediction error and the plan's
    cost (``plan_cost``: the planner's :attr:`~LatentCEMPlanner.last_cost`). With :attr:`imagine`
    set (a model with proprio), it also writes ``imagined_proprio`` ``(horizon, proprio_in)``: the
    proprio the model predicts along the whole plan, decoded
    (:meth:`~sandwich_rl.JEPAWorldModel.decode_proprio`); it changes nothing the episode does.

    Several episodes can share every predictor call: give it an adapter built with
    ``episodes=E`` (and the planner on that adapter's :attr:`~TestTimeAdapter.model`), start them
    with :meth:`reset` ``(seeds=[...])`` and call it on the active episodes' stacked tensordicts,
    with an ``episode_row`` entry naming each row's episode (:func:`sandwich_rl.batched.play_episodes`
    does). One episode is the same code with ``E = 1``.

    The env must carry an ``is_init`` key: add :class:`torchrl.envs.InitTracker` to it. An env
    that gives the frames before the start (``context_pixels``/``context_action``) has them put in
    the planning history at the episode start (the first adaptation step still waits for an
    executed block).

    Args:
        planner: a :class:`LatentCEMPlanner` built on the arm's model.
        adapter: a :class:`TestTimeAdapter` (``None``: plan without adaptation, the Frozen arm).
        seed: base seed; episode ``e`` (counted from 0 by this policy) seeds the planner noise
            with :func:`episode_seed` ``(seed, e)``, so two arms run in the same order share their noise.
        action_key, pixels_key, proprio_key: tensordict keys.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from sandwich_rl import (JEPAWorldModel, WorldModelConfig, make_arm, LatentCEMPlanner,
        ...                          TestTimeAdapter)
        >>> wm = JEPAWorldModel(WorldModelConfig.preset("tiny")).eval()
        >>> arm = make_arm("sandwich", wm)
        >>> policy = AdaptivePlanningPolicy(
        ...     LatentCEMPlanner(arm.model, num_candidates=8, top_k=2, optim_steps=1),
        ...     TestTimeAdapter(arm))
        >>> frame = torch.zeros(16, 16, 3, dtype=torch.uint8)
        >>> td = TensorDict({"pixels": frame, "proprio": torch.zeros(4), "goal_pixels": frame,
        ...                  "goal_proprio": torch.zeros(4), "is_init": torch.ones(1, dtype=torch.bool)}, [])
        >>> policy(td)["action"].shape
        torch.Size([5, 2])
    """

    def __init__(
        self,
        planner: LatentCEMPlanner,
        adapter: TestTimeAdapter | None = None,
        *,
        seed: int = 0,
        action_key: NestedKey = "action",
        pixels_key: NestedKey = "pixels",
        proprio_key: NestedKey = "proprio",
    ):
        super().__init__()
        self.planner = planner
        self.adapter = adapter
        self.seed = seed
        self.action_key = action_key
        self.obs_keys = [pixels_key] + ([proprio_key] if planner.model.config.has_proprio else [])
        self._names = [k if isinstance(k, str) else k[-1] for k in self.obs_keys]  # the observations' keys
        self.in_keys = list(planner.in_keys) + ["is_init"]
        self.out_keys = [action_key, "adapt_loss", "prediction_error", "plan_cost"]
        self.episode = -1
        self.imagine = False
        self.episodes = adapter.episodes if adapter is not None else 1
        self._histories = [deque(maxlen=planner.model.config.history - 1) for _ in range(self.episodes)]
        self._last: list[tuple[TensorDictBase, torch.Tensor] | None] = [None] * self.episodes
        self._fresh = False

    @property
    def _history(self) -> deque:
        return self._histories[0]

    def reset(self, seed: int | None = None, *, seeds: list[int] | None = None) -> None:
        """Starts a new episode; called by the policy itself when ``is_init`` is set.

        Call it explicitly (e.g. with the episode's own ``seed``, so that a resumed evaluation
        reproduces the noise of an uninterrupted one) right before the episode's first step:
        the ``is_init`` that follows then does not reset again. With ``seeds``, starts the
        :attr:`episodes` episodes played together (one seed each; see :meth:`forward`).
        """
        if seeds is not None and len(seeds) != self.episodes:
            raise ValueError(f"this policy plays {self.episodes} episodes together, got {len(seeds)} seeds")
        self._fresh = True
        self.episode += 1 if seeds is None else len(seeds)
        if self.adapter is not None:
            self.adapter.reset()
        if seeds is not None:
            self.planner.reset(seeds=seeds)
        else:
            self.planner.reset(seed=episode_seed(self.seed, self.episode) if seed is None else seed)
        for history in self._histories:
            history.clear()
        self._last = [None] * self.episodes

    def _observation(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.select(*self.obs_keys).clone()
        return TensorDict({name: obs.get(k) for name, k in zip(self._names, self.obs_keys)}, [])

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """One cycle for one episode (a tensordict without batch dimensions, e.g. from
        ``env.rollout``), or for several played together: a tensordict of batch size ``[e]`` with
        an ``episode_row`` entry ``(e,)`` naming which of the :attr:`episodes` each row is (those
        :meth:`reset` ``(seeds=...)`` started; rows whose episode ended are left out). Both run
        the same code: the adapter steps the rows' episodes in one batch and the planner plans
        them in one CEM call."""
        is_init = tensordict.get("is_init", None)
        batched = tensordict.batch_dims > 0
        if is_init is None and not batched:
            raise KeyError(
                "AdaptivePlanningPolicy needs an 'is_init' entry to detect episode starts; "
                "append torchrl.envs.InitTracker() to the environment's transforms"
            )
        if batched:
            if "episode_row" not in tensordict.keys():
                raise KeyError("a batched tensordict needs an 'episode_row' entry: which episode each row is")
            rows = [int(i) for i in tensordict.get("episode_row").reshape(-1)]
            parts = list(tensordict.unbind(0))
        else:
            rows, parts = [0], [tensordict]
            if bool(is_init.any()) or self._last[0] is None:
                if not self._fresh:
                    self.reset()
                self._last[0] = None
        observations = [self._observation(td) for td in parts]
        losses, errors = [math.nan] * len(rows), [math.nan] * len(rows)
        adapting = [j for j, i in enumerate(rows) if self._last[i] is not None]
        for j, i in enumerate(rows):
            if self._last[i] is None and not self._histories[i]:  # an episode's first cycle
                self._histories[i].extend(context_history(parts[j], self.planner.model.config.has_proprio))
        if self.adapter is not None and adapting:
            for j in adapting:
                prev_obs, prev_action = self._last[rows[j]]
                self.adapter.observe(prev_obs, prev_action, observations[j], episode=rows[j])
            stepped = self.adapter.step_episodes(torch.tensor([rows[j] for j in adapting]))
            for j, loss in zip(adapting, stepped):
                losses[j], errors[j] = loss, self.adapter.last_prediction_errors[rows[j]]
        plans = self._plan(rows, parts, observations).to(parts[0].get(self.obs_keys[0]).device)
        actions = torch.stack([self.planner.action_spec.project(block) for block in plans])
        imagined = (self._imagined_proprio(tensordict) if self.imagine and not batched
                    and self.planner.model.config.has_proprio else None)
        for j, i in enumerate(rows):
            self._histories[i].append((observations[j], actions[j]))
            self._last[i] = (observations[j], actions[j])
        self._fresh = False
        costs = self.planner.last_costs.float().cpu().clone()  # (e,), not a view of the planner's state
        if batched:
            tensordict.set(self.action_key, actions)
            tensordict.set("adapt_loss", torch.tensor(losses, dtype=torch.float32)[:, None])
            tensordict.set("prediction_error", torch.tensor(errors, dtype=torch.float32)[:, None])
            tensordict.set("plan_cost", costs[:, None])
            return tensordict
        tensordict.set(self.action_key, actions[0])
        tensordict.set("adapt_loss", torch.tensor([losses[0]], dtype=torch.float32))
        tensordict.set("prediction_error", torch.tensor([errors[0]], dtype=torch.float32))
        tensordict.set("plan_cost", costs[:1])
        if imagined is not None:
            tensordict.set("imagined_proprio", imagined.to(actions.device))
        return tensordict

    def _plan(self, rows: list[int], parts: list[TensorDictBase], observations: list[TensorDictBase]) -> torch.Tensor:
        """Plans ``rows`` from their last ``K`` frames (history, then the current observation)."""
        has_p, planner = self.planner.model.config.has_proprio, self.planner
        keys = planner.keys
        pix, prop = self._names[0], self._names[-1]
        frames = [[h for h, _ in self._histories[i]] + [o] for i, o in zip(rows, observations)]
        pixels = torch.stack([torch.stack([f[pix] for f in fs]) for fs in frames])
        proprio = torch.stack([torch.stack([f[prop] for f in fs]) for fs in frames]) if has_p else None
        past = torch.stack([torch.stack([a for _, a in self._histories[i]]) if self._histories[i]
                            else torch.zeros(0, *planner.action_spec.shape) for i in rows])
        goal_pixels = torch.stack([td.get(keys["goal_pixels"]) for td in parts])
        goal_proprio = torch.stack([td.get(keys["goal_proprio"]) for td in parts]) if has_p else None
        return planner.plan_episodes(pixels, proprio, past, goal_pixels, goal_proprio, torch.tensor(rows))[:, 0]

    def _imagined_proprio(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The proprio the model predicts along the plan just made, decoded (one episode)."""
        plan_td = tensordict.select(*self.planner.in_keys).clone(False)
        if self._history:
            plan_td["context"] = torch.stack([h.clone().set("action", a) for h, a in self._history])
        _, pred_p = self.planner.predict_sequences(plan_td, self.planner.plan.unsqueeze(0))
        return self.planner.model.decode_proprio(pred_p[0])
