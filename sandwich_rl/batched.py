"""Episode-batched evaluation: E episodes share every predictor call.

The frozen predictor is the cost of a cycle, and it does not care which episode a candidate
belongs to. :func:`play_episodes` runs E episodes in lockstep with the library's own pieces, each
given an episode dimension: the planner keeps E noise generators and warm starts and plans them in
one CEM call (:meth:`~sandwich_rl.LatentCEMPlanner.optimize_episodes`), and the adapter keeps E
buffers, E copies of the arm's parameters and E Adam states and steps them in one batch
(:class:`~sandwich_rl.TestTimeAdapter` with ``episodes=E``; :mod:`sandwich_rl.stacked`). It
returns the same measurements as :func:`sandwich_rl.evaluation.run_episode` does for each one.

Which arms: ``frozen`` and the Sandwich family (the paper's method and its ablations). The
AdaJEPA and LoRA arms adapt the predictor itself, which then differs per episode; they run
sequentially. Records equal those of sequential episodes to floating-point tolerance (the
batched products round differently; ``tests/core/test_batched.py`` checks it).
"""
from __future__ import annotations

import time

import torch
from torchrl.envs.utils import step_mdp

from sandwich_rl.adapter import TestTimeAdapter
from sandwich_rl.arms import BATCHABLE_ARMS, Arm
from sandwich_rl.evaluation import episode_record
from sandwich_rl.planner import LatentCEMPlanner
from sandwich_rl.policy import AdaptivePlanningPolicy
from sandwich_rl.stacked import EpisodeAdam, StackedResiduals, can_batch, require_batchable

__all__ = ["StackedResiduals", "EpisodeAdam", "play_episodes", "can_batch", "BATCHABLE_ARMS"]


def play_episodes(envs, arm: Arm, planner: LatentCEMPlanner, seeds: list[int], *, cycles: int,
                  early_stop: bool = True, online: bool = True) -> list[dict]:
    """Plays one episode in each of ``envs`` together; returns what ``run_episode`` measures.

    The cycle is :class:`~sandwich_rl.AdaptivePlanningPolicy`'s, called on the active episodes'
    stacked tensordicts (an ``episode_row`` entry says which episode each row is); this function
    only steps the envs in lockstep and drops an episode from the batch when it ends.

    Args:
        envs: E environments of the same condition (each seeded with its episode's seed here).
        arm: a ``frozen`` or Sandwich arm (see :data:`BATCHABLE_ARMS`); its current parameters
            are every episode's start, as the per-episode reset would make them.
        planner: a :class:`LatentCEMPlanner` on ``arm.model`` giving the CEM settings and cost.
        seeds: the episodes' seeds (env reset and planner noise, as in ``run_episode``).
        cycles: the cycle budget.
        early_stop: an episode ends at its first success.
        online: False measures the adaptation loss without stepping (a fixed correction).

    Returns:
        One dict per episode with ``success``, ``cycles_used``, ``final_distance``,
        ``adapt_loss``, ``prediction_error``, ``wall_time`` (the batch's time divided by E),
        ``skipped_steps``, ``start_state``, ``goal_state``, ``states``.
    """
    copies = len(envs)
    if len(seeds) != copies:
        raise ValueError(f"{copies} envs but {len(seeds)} seeds")
    require_batchable(arm)
    adapter = TestTimeAdapter(arm, update=online, episodes=copies)  # E copies of the arm's parameters
    policy = AdaptivePlanningPolicy(LatentCEMPlanner(adapter.model, **planner.settings()), adapter)
    policy.reset(seeds=seeds)
    t0 = time.perf_counter()
    tds = []
    for env, seed in zip(envs, seeds):
        env.set_seed(seed)
        tds.append(env.reset())
    out = [{"success": [], "distance": [], "adapt_loss": [], "prediction_error": [], "plan_cost": [],
            "goal_state": td["goal_state"].tolist(), "states": [td["state"].tolist()],
            **({"excluded_starts": int(td["excluded_starts"])} if "excluded_starts" in td.keys() else {})}
           for td in tds]
    active = list(range(copies))
    for _ in range(cycles):
        if not active:
            break
        batch = torch.stack([tds[i] for i in active]).set("episode_row", torch.tensor(active))
        batch = policy(batch)
        still = []
        for j, i in enumerate(active):
            td = envs[i].step(tds[i].set("action", batch["action"][j]))
            nxt, rec = td["next"], out[i]
            rec["success"].append(bool(nxt["success"].any()))
            rec["distance"].append(float(nxt["distance"].reshape(-1)[-1]))
            rec["adapt_loss"].append(float(batch["adapt_loss"][j]))
            rec["prediction_error"].append(float(batch["prediction_error"][j]))
            rec["plan_cost"].append(float(batch["plan_cost"][j]))
            rec["states"].append(nxt["state"].tolist())
            tds[i] = step_mdp(td)
            if not (early_stop and bool(nxt["done"].any())):
                still.append(i)
        active = still
    wall = (time.perf_counter() - t0) / copies
    return [episode_record(rec["success"], rec["distance"][-1], rec["adapt_loss"], rec["prediction_error"],
                           rec["states"], rec["goal_state"], wall_time=wall, skipped_steps=adapter.episode_skips[i],
                           excluded_starts=rec.get("excluded_starts"), plan_cost=rec["plan_cost"])
            for i, rec in enumerate(out)]
