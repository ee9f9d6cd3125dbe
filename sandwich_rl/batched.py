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

import math
import time

import torch
from tensordict import TensorDict
from torchrl.envs.utils import step_mdp

from sandwich_rl.adapter import TestTimeAdapter
from sandwich_rl.arms import BATCHABLE_ARMS, Arm
from sandwich_rl.evaluation import episode_record
from sandwich_rl.planner import LatentCEMPlanner
from sandwich_rl.policy import context_history
from sandwich_rl.stacked import EpisodeAdam, StackedResiduals, can_batch, stacked_model
from sandwich_rl.world_model import device_of

__all__ = ["StackedResiduals", "EpisodeAdam", "play_episodes", "can_batch", "BATCHABLE_ARMS"]


def _obs(td, keys) -> TensorDict:
    return TensorDict({k: td.get(k).clone() for k in keys}, [])


def play_episodes(envs, arm: Arm, planner: LatentCEMPlanner, seeds: list[int], *, cycles: int,
                  early_stop: bool = True, online: bool = True) -> list[dict]:
    """Plays one episode in each of ``envs`` together; returns what ``run_episode`` measures.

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
    if not can_batch(arm):
        stacked_model(arm, copies)  # raises, naming the arms that can
    adapter = TestTimeAdapter(arm, update=online, episodes=copies)  # E copies of the arm's parameters
    model, stacked = adapter.model, adapter.stacked
    device = device_of(model)
    kw = {k: getattr(planner, k) for k in ("num_candidates", "top_k", "optim_steps", "horizon", "cost",
                                             "proprio_weight", "terminal_cycles", "warm_start", "autocast_dtype")}
    batch_planner = LatentCEMPlanner(model, **kw)
    batch_planner.reset(seeds=seeds)
    cfg = model.config
    k, has_p = cfg.history, cfg.has_proprio
    obs_keys = ["pixels"] + (["proprio"] if has_p else [])
    t0 = time.perf_counter()
    tds = []
    for env, seed in zip(envs, seeds):
        env.set_seed(seed)
        tds.append(env.reset())
    out = [{"success": [], "distance": [], "adapt_loss": [], "prediction_error": [], "plan_cost": [],
            "goal_state": tds[i]["goal_state"].tolist(),
            "states": [tds[i]["state"].tolist()],
            **({"excluded_starts": int(tds[i]["excluded_starts"])} if "excluded_starts" in tds[i].keys() else {})}
           for i in range(copies)]
    history: list[list] = [[] for _ in range(copies)]  # (obs, action) of the last K - 1 steps
    for i, td in enumerate(tds):  # preceding frames given by the env, as AdaptivePlanningPolicy takes them
        history[i] = context_history(td, has_p)[-(k - 1):] if k > 1 else []
    last: list = [None] * copies
    active = list(range(copies))
    for _ in range(cycles):
        if not active:
            break
        rows = torch.tensor(active)
        if stacked is not None:
            stacked.active = rows
        obs = {i: _obs(tds[i], obs_keys) for i in active}
        # (1) adapt on the transition the previous action produced
        losses = {i: math.nan for i in active}
        errors = dict(losses)
        if last[active[0]] is not None:
            for i in active:
                adapter.observe(last[i][0], last[i][1], obs[i], episode=i)
            losses = dict(zip(active, adapter.step_episodes(rows)))
            errors = {i: adapter.last_prediction_errors[i] for i in active}
        # (2) plan from the last K frames
        with torch.inference_mode():  # the envs' observations go to the model's device
            pixels = torch.stack([torch.stack([h[0]["pixels"] for h in history[i]] + [obs[i]["pixels"]]) for i in active])
            proprio = (torch.stack([torch.stack([h[0]["proprio"] for h in history[i]] + [obs[i]["proprio"]])
                                    for i in active]).flatten(0, 1).to(device) if has_p else None)
            z_v, z_p = model.encode_obs(pixels.flatten(0, 1).to(device), proprio)
            t = pixels.shape[1]
            z_v = z_v.reshape(len(active), t, *z_v.shape[1:])
            z_p = z_p.reshape(len(active), t, -1) if z_p is not None else None
            goal_v, goal_p = model.encode_obs(torch.stack([tds[i]["goal_pixels"] for i in active]).to(device),
                                              torch.stack([tds[i]["goal_proprio"] for i in active]).to(device) if has_p else None)
        past = torch.stack([torch.stack([h[1] for h in history[i]]) if history[i] else
                            torch.zeros(0, *planner.action_spec.shape) for i in active]).to(device)
        plans = batch_planner.optimize_episodes(z_v, z_p, past, goal_v, goal_p, rows).cpu()  # the envs step on the CPU
        costs = batch_planner.last_costs.tolist()  # (e,) on the CPU for the records
        # (3) act
        still = []
        for j, i in enumerate(active):
            action = planner.action_spec.project(plans[j, 0].clone())
            history[i] = (history[i] + [(obs[i], action)])[-(k - 1):] if k > 1 else []
            last[i] = (obs[i], action)
            td = tds[i].set("action", action)
            td = envs[i].step(td)
            nxt = td["next"]
            rec = out[i]
            rec["success"].append(bool(nxt["success"].any()))
            rec["distance"].append(float(nxt["distance"].reshape(-1)[-1]))
            rec["adapt_loss"].append(losses[i])
            rec["prediction_error"].append(errors[i])
            rec["plan_cost"].append(costs[j])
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
