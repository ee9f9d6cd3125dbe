"""What the planner's cost rewards on a push task: the latent cost of moving the pusher vs the block.

    python -m scripts.diagnostics.probe_cost checkpoints/pusht [--shape T --goals 40 --seed 0]

Draws ``--goals`` random goal states (at rest), renders each goal and a perturbed copy of it,
encodes both with the world model, and prints the median of the two terms of the planner's
cost (MSE of ``z_v`` and of ``z_p`` against the goal's) per perturbation: the pusher moved by
20, 30 or 80 px (AdaJEPA's test needs it within 20 px), the pusher given a velocity of 100 px/s
(the proprio is x, y, vx, vy; the frame does not change), the block moved by 20 or 60 px
(success needs it within 20 px), the block turned by 20° or 45° (success needs π/9 = 20°), and
an unrelated random state. A cost that charges more for the pusher 30 px away than for the block
60 px off its goal makes CEM park the pusher on the goal frame's pusher instead of pushing (the
shipped first PushT model did; see README). ``z_p`` holds the pusher alone, so it is 0 for every
block perturbation.

The last two columns put the model's pricing beside the state reference's
(``scripts.diagnostics.oracle_planning --cost reference`` with agent, angle and velocity weights
1): each perturbation's total cost (visual + ``--proprio-weight`` × proprio) divided by that of
the block moved 20 px, and the reference's ratio for the same perturbation, in which the block
20 px off, turned 20°, the pusher 20 px off and 100 px/s too fast all cost the same. Where the
model's ratio is larger, its cost holds CEM to that term harder than the reference's does.
"""
from __future__ import annotations

import argparse
import math

import numpy as np
import torch

from envs.push import SUCCESS_POS_TOL, PushEnv, velocity_units
from sandwich_rl import JEPAWorldModel
from scripts.diagnostics.oracle_planning import encode_states, pose_price

PERTURBATIONS = {
    "pusher moved 20 px": ("agent", 20.0),
    "pusher moved 30 px": ("agent", 30.0),
    "pusher moved 80 px": ("agent", 80.0),
    "block moved 20 px": ("block", 20.0),
    "block moved 60 px": ("block", 60.0),
    "block turned 20°": ("turn", math.radians(20)),
    "block turned 45°": ("turn", math.radians(45)),
    "pusher at 100 px/s": ("velocity", 100.0),
    "random state": ("random", 0.0),
}
BLOCK_20PX = "block moved 20 px"


def reference_price(kind: str, size: float) -> float | None:
    """The state reference's cost of one perturbation (:func:`~scripts.diagnostics.oracle_planning.
    pose_price` with every weight 1, one block), in units of the block 20 px off; ``None`` for a
    random state.

    Examples:
        >>> reference_price("agent", 30.0), reference_price("turn", math.radians(20))
        (2.25, 1.0)
    """
    if kind == "random":
        return None
    error = {"agent": {"agent_px": size}, "block": {"block_px": size}, "turn": {"angle_deg": math.degrees(size)},
             "velocity": {"velocity": velocity_units(size)}}[kind]
    return pose_price(**error) / pose_price(block_px=SUCCESS_POS_TOL)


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
    elif kind == "random":
        state = env.random_state(rng)
    state[5:7] = size * direction if kind == "velocity" else 0.0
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
    parser.add_argument("--proprio-weight", type=float, default=1.0, help="the planner's α (the push tasks': 1)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    wm = JEPAWorldModel.from_checkpoint(args.checkpoint).eval()
    try:
        costs = cost_sensitivity(wm, args.shape, args.goals, args.seed)
    except ValueError as err:
        raise SystemExit(f"{args.checkpoint}: {err}") from None
    print(f"{args.checkpoint}: median cost against {args.goals} random goals (shape {args.shape})")
    total = {name: visual + args.proprio_weight * proprio for name, (visual, proprio) in costs.items()}
    print(f"  {'perturbation':22s} {'visual':>8s} {'proprio':>8s} {'total':>8s} {'÷ block 20 px':>14s} {'reference':>10s}")
    for name, (visual, proprio) in costs.items():
        ref = reference_price(*PERTURBATIONS[name])
        print(f"  {name:22s} {visual:8.4f} {proprio:8.4f} {total[name]:8.4f} {total[name] / total[BLOCK_20PX]:14.2f} "
              f"{'—' if ref is None else f'{ref:.2f}':>10s}")


if __name__ == "__main__":
    main()
