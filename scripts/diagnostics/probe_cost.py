"""What the planner's cost rewards on a push task: the latent cost of moving the pusher vs the block.

    python -m scripts.diagnostics.probe_cost checkpoints/pusht [--shape T --goals 40 --seed 0]

Draws ``--goals`` random goal states (at rest), renders each goal and a perturbed copy of it,
encodes both with the world model, and prints the median of the two terms of the planner's
cost (MSE of ``z_v`` and of ``z_p`` against the goal's) per perturbation: the pusher moved by
30 or 80 px, the block moved by 20 or 60 px (success needs it within 20 px), the block turned
by 20° or 45° (success needs π/9 = 20°), and an unrelated random state. A cost that charges
more for the pusher 30 px away than for the block 60 px off its goal makes CEM park the pusher
on the goal frame's pusher instead of pushing (the shipped first PushT model did; see README).
``z_p`` holds the pusher alone, so it is 0 for every block perturbation.
"""
from __future__ import annotations

import argparse
import math

import numpy as np
import torch

from envs.push import PushEnv
from sandwich_rl import JEPAWorldModel
from scripts.diagnostics.oracle_planning import encode_states

PERTURBATIONS = {
    "pusher moved 30 px": ("agent", 30.0),
    "pusher moved 80 px": ("agent", 80.0),
    "block moved 20 px": ("block", 20.0),
    "block moved 60 px": ("block", 60.0),
    "block turned 20°": ("turn", math.radians(20)),
    "block turned 45°": ("turn", math.radians(45)),
    "random state": ("random", 0.0),
}


def _perturb(env: PushEnv, goal: np.ndarray, kind: str, size: float, rng: np.random.Generator) -> np.ndarray:
    state = goal.copy()
    direction = rng.normal(size=2)
    direction /= np.linalg.norm(direction)
    if kind == "agent":
        state[0:2] += size * direction
    elif kind == "block":
        state[2:4] += size * direction
    elif kind == "turn":
        state[4] = (state[4] + size * rng.choice([-1.0, 1.0])) % (2 * math.pi)
    else:
        state = env.random_state(rng)
    state[5:7] = 0.0
    return state


def cost_sensitivity(wm: JEPAWorldModel, shape: str = "T", goals: int = 40, seed: int = 0) -> dict:
    """Median (visual, proprio) cost of each perturbation of :data:`PERTURBATIONS`.

    Example::

        >>> from sandwich_rl import JEPAWorldModel, WorldModelConfig
        >>> wm = JEPAWorldModel(WorldModelConfig.preset("tiny", image_size=16)).eval()
        >>> costs = cost_sensitivity(wm, goals=2)
        >>> costs["block moved 20 px"][1]  # z_p is the pusher's alone
        0.0
    """
    # a maze model has the same input sizes: which task a model is for is the caller's to know
    if not wm.config.has_proprio or wm.config.action_in != 2 or wm.config.proprio_in != 4:
        raise ValueError("probe_cost is for the push tasks' world models (2-d actions, 4-d pusher proprio)")
    env = PushEnv(shape=shape, image_size=wm.config.image_size)
    rng = np.random.default_rng(seed)

    goal_states = [env.random_state(rng) for _ in range(goals)]
    goal_v, goal_p = encode_states(wm, env, goal_states)
    out = {}
    for name, (kind, size) in PERTURBATIONS.items():
        z_v, z_p = encode_states(wm, env, [_perturb(env, g, kind, size, rng) for g in goal_states])
        out[name] = (float(((z_v - goal_v) ** 2).mean(-1).median()), float(((z_p - goal_p) ** 2).mean(-1).median()))
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("checkpoint")
    parser.add_argument("--shape", default="T", help="block shape to render (PushObj: T, L, Z, +, ...)")
    parser.add_argument("--goals", type=int, default=40)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    wm = JEPAWorldModel.from_checkpoint(args.checkpoint).eval()
    try:
        costs = cost_sensitivity(wm, args.shape, args.goals, args.seed)
    except ValueError as err:
        raise SystemExit(f"{args.checkpoint}: {err}") from None
    print(f"{args.checkpoint}: median cost against {args.goals} random goals (shape {args.shape})")
    print(f"  {'perturbation':22s} {'visual':>8s} {'proprio':>8s}")
    for name, (visual, proprio) in costs.items():
        print(f"  {name:22s} {visual:8.4f} {proprio:8.4f}")


if __name__ == "__main__":
    main()
