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
        self.in_keys = list(planner.in_keys) + ["is_init"]
        self.out_keys = [action_key, "adapt_loss", "prediction_error", "plan_cost"]
        self.episode = -1
        self.imagine = False
        self._history: deque = deque(maxlen=planner.model.config.history - 1)
        self._last: tuple[TensorDictBase, torch.Tensor] | None = None
        self._fresh = False

    def reset(self, seed: int | None = None) -> None:
        """Starts a new episode; called by the policy itself when ``is_init`` is set.

        Call it explicitly (e.g. with the episode's own ``seed``, so that a resumed evaluation
        reproduces the noise of an uninterrupted one) right before the episode's first step:
        the ``is_init`` that follows then does not reset again.
        """
        self._fresh = True
        self.episode += 1
        if self.adapter is not None:
            self.adapter.reset()
        self.planner.reset(seed=episode_seed(self.seed, self.episode) if seed is None else seed)
        self._history.clear()
        self._last = None

    def _observation(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.select(*self.obs_keys).clone()
        return TensorDict({k if isinstance(k, str) else k[-1]: obs.get(k) for k in self.obs_keys}, [])

    def _seed_history(self, tensordict: TensorDictBase) -> None:
        if not self._history:
            self._history.extend(context_history(tensordict, self.planner.model.config.has_proprio))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        is_init = tensordict.get("is_init", None)
        if is_init is None:
            raise KeyError(
                "AdaptivePlanningPolicy needs an 'is_init' entry to detect episode starts; "
                "append torchrl.envs.InitTracker() to the environment's transforms"
            )
        obs = self._observation(tensordict)
        loss = error = math.nan
        if bool(is_init.any()) or self._last is None:
            if not self._fresh:
                self.reset()
            self._seed_history(tensordict)
        elif self.adapter is not None:
            prev_obs, prev_action = self._last
            self.adapter.observe(prev_obs, prev_action, obs)
            loss = self.adapter.step()
            error = self.adapter.last_prediction_error
        plan_td = tensordict.select(*self.planner.in_keys).clone(False)
        if self._history:
            plan_td["context"] = torch.stack(
                [h.clone().set("action", a) for h, a in self._history]
            )
        with torch.no_grad():
            action = self.planner.action_spec.project(self.planner.planning(plan_td))
        self._history.append((obs, action))
        self._last = (obs, action)
        self._fresh = False
        tensordict.set(self.action_key, action)
        tensordict.set("adapt_loss", torch.tensor([loss], dtype=torch.float32))
        tensordict.set("prediction_error", torch.tensor([error], dtype=torch.float32))
        tensordict.set("plan_cost", torch.tensor([self.planner.last_cost], dtype=torch.float32))
        if self.imagine and self.planner.model.config.has_proprio:
            _, pred_p = self.planner.predict_sequences(plan_td, self.planner.plan.unsqueeze(0))
            tensordict.set("imagined_proprio", self.planner.model.decode_proprio(pred_p[0]).to(action.device))
        return tensordict
