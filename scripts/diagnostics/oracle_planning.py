"""The planning protocol's ceiling on a push task: CEM with the simulator as its model.

    python -m scripts.diagnostics.oracle_planning --pairs CELL --cost state [--episodes 20]
    python -m scripts.diagnostics.oracle_planning --pairs CELL --cost latent --checkpoint checkpoints/pusht

Replays the start/goal pairs of an evaluation cell (``CELL``: one arm's records of
``recipes/evaluate.py``, e.g. ``results/frozen/pusht/records/pusht__none/frozen/seed0.jsonl``)
with the evaluation's CEM (200 candidates, 30 elites, 10 iterations, horizon 5 blocks, warm
start, std reset each cycle, sample 0 the mean, 20 cycles, sticky success), every candidate
rolled out in a copy of the simulator instead of the world model. Two costs:

- ``state``: the success predicate's own terms, ``(block error / 20 px)² + (angle error / 20°)²
  + 0.1 (pusher error / 100 px)²`` after every block, weighted ∝ 2^t. True dynamics, true cost:
  what the protocol allows at all.
- ``latent``: the world model's cost, MSE of ``z_v`` + ``--proprio-weight`` × MSE of ``z_p``
  between the frame rendered where a candidate ends and the goal frame. True dynamics, learned
  cost: whether the latent distance ranks outcomes well enough to plan with.

With the CEM of the evaluation these separate three failures: the protocol's (``state`` fails),
the cost's (``latent`` fails), and the model's dynamics (both succeed but the evaluation fails).
Rollouts start from the block at rest (the simulator state has no block velocity), so the
copy's prediction can differ slightly from the real step. A failing ``state`` episode costs
~50 s, a ``latent`` one ~80 s.
"""
from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
import torch

from envs.push import PushEnv, push_success
from sandwich_rl.evaluation import RecordStore

HORIZON, BLOCK = 5, 5


def _angle_error(a, b):
    return abs((a - b + math.pi) % (2 * math.pi) - math.pi)


def state_costs(sim: PushEnv, start: np.ndarray, goal: np.ndarray, plans: np.ndarray) -> np.ndarray:
    """``state`` cost of each plan ``(N, H, 5, 2)`` rolled out from ``start``."""
    weights = 2.0 ** np.arange(plans.shape[1])
    weights /= weights.sum()
    costs = np.zeros(len(plans))
    for n, plan in enumerate(plans):
        sim.set_state(start)
        for h, block in enumerate(plan):
            for action in block:
                sim.step_low_level(action)
            s = sim.get_state()
            costs[n] += weights[h] * ((np.linalg.norm(s[2:4] - goal[2:4]) / 20.0) ** 2
                                      + (_angle_error(s[4], goal[4]) / (math.pi / 9)) ** 2
                                      + 0.1 * (np.linalg.norm(s[0:2] - goal[0:2]) / 100.0) ** 2)
    return costs


def encode_states(wm, env: PushEnv, states) -> tuple[torch.Tensor, torch.Tensor]:
    """``(z_v, z_p)``, flattened per state, of the frames ``env`` renders for push ``states``."""
    pixels = torch.from_numpy(np.stack([env.render_frame(s) for s in states]))
    proprio = torch.from_numpy(np.stack([s[[0, 1, 5, 6]] for s in states])).float()
    with torch.inference_mode():
        z_v, z_p = wm.encode_obs(pixels, proprio)
    return z_v.reshape(len(states), -1), z_p.reshape(len(states), -1)


class LatentCost:
    """``latent`` cost: the world model's distance between rendered end frames and the goal."""

    def __init__(self, wm, goal: np.ndarray, sim: PushEnv, proprio_weight: float = 1.0):
        self.wm, self.sim, self.proprio_weight = wm, sim, proprio_weight
        self.goal_v, self.goal_p = encode_states(wm, sim, [goal])

    def __call__(self, sim: PushEnv, start, goal, plans) -> np.ndarray:
        ends = []
        for plan in plans:
            sim.set_state(start)
            for action in plan.reshape(-1, 2):
                sim.step_low_level(action)
            ends.append(sim.get_state())
        z_v, z_p = encode_states(self.wm, self.sim, ends)
        cost = ((z_v - self.goal_v) ** 2).mean(-1) + self.proprio_weight * ((z_p - self.goal_p) ** 2).mean(-1)
        return cost.numpy()


def oracle_episode(start, goal, cost_fn, *, shape="T", candidates=200, elites=30, iterations=10,
                   cycles=20, seed=0) -> dict:
    """One receding-horizon episode of CEM over the simulator; returns success and cycles used.

    Example::

        >>> env = PushEnv(seed=0)
        >>> start = env.random_state(np.random.default_rng(0))
        >>> goal = start.copy(); goal[2] += 15.0  # the block 15 px off: within the 20 px already
        >>> oracle_episode(start, goal, state_costs, candidates=8, elites=2, iterations=1, cycles=1)["success"]
        True
    """
    env, sim = PushEnv(shape=shape), PushEnv(shape=shape)
    rng = np.random.default_rng(seed)
    env.set_state(start)
    mean = np.zeros((HORIZON, BLOCK, 2))
    for cycle in range(1, cycles + 1):
        state, std = env.get_state(), np.ones_like(mean)
        for _ in range(iterations):
            plans = np.clip(mean + std * rng.normal(size=(candidates, *mean.shape)), -1.0, 1.0)
            plans[0] = np.clip(mean, -1.0, 1.0)
            elite = plans[np.argsort(cost_fn(sim, state, goal, plans))[:elites]]
            mean, std = elite.mean(0), elite.std(0)
        for action in mean[0]:
            env.step_low_level(action)
        if push_success(env.get_state(), goal):
            break
        mean = np.concatenate([mean[1:], np.zeros((1, BLOCK, 2))])  # warm start
    final = env.get_state()
    return {"success": bool(push_success(final, goal)), "cycles": cycle,
            "block_err_px": float(np.linalg.norm(final[2:4] - goal[2:4]))}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--pairs", type=Path, required=True, help="one cell's records (records/<condition>/<arm>/seed<s>.jsonl)")
    parser.add_argument("--cost", choices=["state", "latent"], required=True)
    parser.add_argument("--checkpoint", help="the world model whose latent cost is used (--cost latent)")
    parser.add_argument("--proprio-weight", type=float, default=1.0)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--shape", default="T")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    if args.pairs.is_dir():  # a cell of the per-episode layout
        found = [json.loads(p.read_text()) for p in sorted(args.pairs.glob("ep*.json"))]
    else:
        found = RecordStore.read_cell(args.pairs) if args.pairs.is_file() else []
    records = sorted(found, key=lambda r: r["episode"])[: args.episodes]
    if not records:
        raise SystemExit(f"{args.pairs}: no episode records of recipes/evaluate.py")
    wm = None
    if args.cost == "latent":
        if args.checkpoint is None:
            raise SystemExit("--cost latent needs --checkpoint")
        from sandwich_rl import JEPAWorldModel

        wm = JEPAWorldModel.from_checkpoint(args.checkpoint).eval()
    solved, model_solved = 0, 0
    for record in records:
        start, goal = np.asarray(record["start_state"]), np.asarray(record["goal_state"])
        cost_fn = state_costs if wm is None else LatentCost(wm, goal, PushEnv(shape=args.shape), args.proprio_weight)
        t0 = time.time()
        out = oracle_episode(start, goal, cost_fn, shape=args.shape, seed=args.seed + record["episode"])
        solved += out["success"]
        model_solved += bool(record["success"])
        print(f"episode {record['episode']}: oracle {'solved' if out['success'] else 'failed'} in {out['cycles']} cycles "
              f"(block {out['block_err_px']:.1f} px off), the recorded episode "
              f"{'solved' if record['success'] else 'failed'}; {time.time() - t0:.0f} s", flush=True)
    print(f"oracle ({args.cost} cost{'' if wm is None else ' of ' + args.checkpoint}): {solved}/{len(records)} "
          f"solved; the recorded episodes: {model_solved}/{len(records)}")


if __name__ == "__main__":
    main()
