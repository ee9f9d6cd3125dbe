"""The planning protocol's ceiling on a push task: CEM with the simulator, or a model of its states.

    python -m scripts.diagnostics.oracle_planning --pairs CELL --cost state [--episodes 20]
    python -m scripts.diagnostics.oracle_planning --pairs CELL --cost latent --checkpoint checkpoints/pusht
    python -m scripts.diagnostics.oracle_planning --pairs CELL --cost simulator [--agent-weight 1] [--episodes 50]
    python -m scripts.diagnostics.oracle_planning --pairs CELL --cost reference --data data/pusht_mix \
        [--agent-weight 1] [--schedule staged] [--velocity-weight 0] [--goal-velocity goal] [--angle-weight 1]
        [--episodes 50] [--json OUT.json]

Replays the start/goal pairs of an evaluation cell (``CELL``: one arm's records of
``recipes/evaluate.py``, e.g. ``results/frozen/pusht/records/pusht__none/frozen/seed0.jsonl``)
with the evaluation's CEM (200 candidates, 30 elites, 10 iterations, horizon 5 blocks, warm
start, std reset each cycle, sample 0 the mean, 20 cycles, sticky success), every candidate
rolled out in a copy of the simulator instead of the world model. The costs:

- ``state``: the success predicate's own terms, ``(block error / 20 px)² + (angle error / 20°)²
  + 0.1 (pusher error / 100 px)²`` after every block, weighted ∝ 2^t. True dynamics, true cost:
  what the protocol allows at all.
- ``latent``: the world model's cost, MSE of ``z_v`` + ``--proprio-weight`` × MSE of ``z_p``
  between the frame rendered where a candidate ends and the goal frame. True dynamics, learned
  cost: whether the latent distance ranks outcomes well enough to plan with.

- ``reference``: *the state reference*. Dynamics learned on the simulator states of a collected
  buffer (``--data``; :class:`StateDynamics`, a 3-layer MLP, a few minutes), the candidates
  rolled out in that model instead of the simulator, the cost on the predicted states: the
  block's pose error (``(px / 20)² + --angle-weight × (angle / 20°)²``) plus ``--agent-weight`` ×
  the agent's ``(px / 20)²`` (and ``--velocity-weight`` × its velocity's), with the evaluation's ``--schedule`` (``staged``: the last block only for the
  first 5 cycles, then every block ∝ 2^t, as the push tasks plan; ``all``; ``terminal``). It
  bounds what a world model whose latent carried the state could reach with this data and this
  planner; the chosen block is executed in the simulator and the next cycle starts from its
  true state. The cube's state reference is ``scripts.diagnostics.cube_reference``, on the same
  dynamics model and CEM loop.
- ``simulator``: the reference's cost (its weights and schedule, the same flags) on the states
  the simulator itself reaches: every candidate rolled out in a copy of the simulator. Perfect
  dynamics with the reference's pricing: what the protocol's search allows on a pair at all
  (a failing episode on one thread: ~40 s on an AMD EPYC with AVX-512 BF16, ~90 s on an AVX2 one).

Every episode is scored with both tests: the benchmark's (AdaJEPA's joint agent + block test,
:func:`envs.push.push_success`; the episode stops there) and the block-only one
(:func:`envs.push.block_success`, sticky as well).

A sweep (several ``--search`` values or cost weights) rewrites ``--json`` after every run; with
``--resume`` it reads that file back and plays only the runs it lacks, refusing a file made with
other settings (naming them) and, for the state reference, one whose refitted model is not the
model the finished runs planned with (its held-out error and transition count are compared; the
seeded fit is deterministic on one machine and dtype).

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
from typing import NamedTuple

import numpy as np
import torch

from envs.push import (SHAPES, SUCCESS_ANGLE_TOL, SUCCESS_POS_TOL, PushEnv, block_success, feature_pixels,
                       feature_units, object_features, push_success, velocity_units)
from sandwich_rl.data import load_buffer, read_rows
from sandwich_rl.evaluation import RecordStore
from scripts.diagnostics._sweep_file import SweepFile, run_key

HORIZON, BLOCK = 5, 5
TERMINAL_CYCLES = 5  # the staged cost's cycles on the last block alone (LatentCEMPlanner)


def _angle_error(a, b):
    return abs((a - b + math.pi) % (2 * math.pi) - math.pi)


def simulated_states(sim: PushEnv, start: np.ndarray, plans: np.ndarray) -> np.ndarray:
    """The states ``(N, H, 7)`` the simulator ``sim`` reaches after each block of every plan
    ``(N, H, 5, 2)``, each rolled out from ``start``."""
    states = np.empty((len(plans), plans.shape[1], len(start)))
    for n, plan in enumerate(plans):
        sim.set_state(start)
        for h, block in enumerate(plan):
            for action in block:
                sim.step_low_level(action)
            states[n, h] = sim.get_state()
    return states


def state_costs(sim: PushEnv, start: np.ndarray, goal: np.ndarray, plans: np.ndarray, cycle: int = 1) -> np.ndarray:
    """``state`` cost of each plan ``(N, H, 5, 2)`` rolled out from ``start`` (any cycle alike)."""
    weights = 2.0 ** np.arange(plans.shape[1])
    weights /= weights.sum()
    costs = np.zeros(len(plans))
    for n, states in enumerate(simulated_states(sim, start, plans)):
        for h, s in enumerate(states):
            costs[n] += weights[h] * ((np.linalg.norm(s[2:4] - goal[2:4]) / 20.0) ** 2
                                      + (_angle_error(s[4], goal[4]) / (math.pi / 9)) ** 2
                                      + 0.1 * (np.linalg.norm(s[0:2] - goal[0:2]) / 100.0) ** 2)
    return costs


def state_features(states: torch.Tensor) -> torch.Tensor:
    """Push states ``(..., 7)`` → the reference's features ``(..., 8)``: agent x, y (per 100 px
    about the centre), the block as a world model's object block holds it
    (:func:`envs.push.object_features`: x, y likewise, cos θ, sin θ), agent vx, vy (per 100 px/s)."""
    return torch.cat([feature_units(states[..., 0:2]), object_features(states), velocity_units(states[..., 5:7])], -1)


def feature_positions(feats: torch.Tensor) -> torch.Tensor:
    """Block positions in px ``(..., 2)`` of the reference's features ``(..., 8)``."""
    return feature_pixels(feats[..., 2:4])


class StateDynamics(torch.nn.Module):
    """The state reference's dynamics: ``features`` of a state and one action block ``(5,
    action_dim)`` → the change of the features over that block (an MLP, 3 hidden layers of
    ``width``). The push tasks': 8 features (:func:`state_features`), 2-d actions.

    Examples:
        >>> model = StateDynamics(width=16)
        >>> model(torch.zeros(4, 8), torch.zeros(4, 5, 2)).shape
        torch.Size([4, 8])
    """

    def __init__(self, width: int = 512, features: int = 8, action_dim: int = 2):
        super().__init__()
        self.net = torch.nn.Sequential(torch.nn.Linear(features + action_dim * BLOCK, width), torch.nn.GELU(),
                                       torch.nn.Linear(width, width), torch.nn.GELU(),
                                       torch.nn.Linear(width, width), torch.nn.GELU(), torch.nn.Linear(width, features))

    def forward(self, feats: torch.Tensor, block: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([feats, block.flatten(-2)], -1))

    def rollout(self, feats: torch.Tensor, plans: torch.Tensor) -> torch.Tensor:
        """``feats (N, F)``, ``plans (N, H, 5, A)`` → predicted features after each block ``(N, H, F)``."""
        out = []
        for h in range(plans.shape[1]):
            feats = feats + self(feats, plans[:, h])
            out.append(feats)
        return torch.stack(out, 1)


def push_row_features(rows) -> torch.Tensor:
    """The reference's features ``(N, 8)`` of a push buffer's rows (:func:`state_features` of ``state``)."""
    return state_features(rows["state"].double()).float()


def block_transitions(buffer_dir, features=push_row_features, keys=(), shape: str | None = None
                      ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Every (state, action block, next state) of a collected buffer, as ``features`` (a function
    of the buffer's rows, ``state`` and ``proprio`` and any other ``keys``, to ``(N, F)``; the push
    tasks' by default); with ``shape``, only those of that block (a PushObj buffer holds several:
    the state has no shape, so a reference fitted on all of them would average their dynamics).

    ``buffer_dir`` may be a list of buffers (collections grown side by side, e.g. one per core):
    their transitions are pooled. Only the keys named are read from disk, in chunks, so a buffer
    of 10⁶ frames costs its states' memory, not its frames'.
    """
    dirs = [buffer_dir] if isinstance(buffer_dir, (str, Path)) else list(buffer_dir)
    if not dirs:
        raise ValueError("block_transitions needs at least one buffer")
    parts = [_buffer_transitions(d, features, keys, shape) for d in dirs]
    if shape is not None and not sum(len(x) for x, _, _ in parts):
        raise ValueError(f"{', '.join(map(str, dirs))}: no block transitions of the shape {shape!r}")
    return tuple(torch.cat(tensors) for tensors in zip(*parts))


def _buffer_transitions(buffer_dir, features, keys, shape):
    rb = load_buffer(buffer_dir)
    wanted = ["state", "proprio", "action", "action_valid", "episode", *keys, *(["layout"] if shape is not None else [])]
    missing = sorted(set(wanted) - set(rb.storage[0].keys()))
    if missing:
        raise ValueError(f"{buffer_dir}: its rows hold no {missing} (they hold {sorted(rb.storage[0].keys())}): the "
                         "state reference learns from a buffer of recipes/collect.py, which records the simulator state")
    rows = read_rows(rb, wanted)
    ok = rows["action_valid"][:-1] & (rows["episode"][:-1] == rows["episode"][1:])
    if shape is not None:
        ok &= rows["layout"][:-1] == SHAPES.index(shape)
    feats = features(rows)
    return feats[:-1][ok], rows["action"][:-1][ok].float(), feats[1:][ok]


def fit_state_dynamics(buffer_dir, steps: int = 6000, batch: int = 512, seed: int = 0,
                       width: int = 512, features=push_row_features, keys=(), shape: str | None = None) -> StateDynamics:
    """Trains :class:`StateDynamics` on a collected buffer's block transitions (of one ``shape``
    if given; AdamW 1e-3, cosine)."""
    torch.manual_seed(seed)
    x, a, y = block_transitions(buffer_dir, features, keys, shape)
    model = StateDynamics(width, x.shape[-1], a.shape[-1])
    model.transitions = len(x)  # what it was fitted on, for its report
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    for _ in range(steps):
        i = torch.randint(len(x), (batch,))
        loss = (model(x[i], a[i]) - (y[i] - x[i])).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    return model.eval()


def moving_windows(buffer, windows: int = 512, seed: int = 0, shape: str | None = None, length: int = HORIZON + 1):
    """Up to ``windows`` windows ``(n, length)`` of a buffer's trajectories in which the block moves
    (over 1 px from the first frame to the last; with ``shape``, of that block only), drawn with
    ``seed``: the held-out windows on which the 5-block errors of the pushing docs are measured."""
    from torchrl.data.replay_buffers import SliceSampler

    rb = load_buffer(buffer, SliceSampler(slice_len=length, traj_key="episode"), 2 * windows * length)
    torch.manual_seed(seed)
    batch = rb.sample().reshape(-1, length)
    keep = (batch["state"][:, -1, 2:4] - batch["state"][:, 0, 2:4]).norm(dim=-1) > 1.0
    if shape is not None:
        keep &= batch["layout"][:, 0] == SHAPES.index(shape)
    batch = batch[keep][:windows]
    if batch.shape[0] == 0:
        raise ValueError(f"{buffer}: no held-out window in which the {shape or ''} block moves".replace("  ", " "))
    return batch


def heldout_errors(dynamics: StateDynamics, buffer, windows: int = 512, seed: int = 0, shape: str | None = None) -> dict:
    """The state reference's open-loop error after 5 blocks on :func:`moving_windows` of a held-out
    buffer: medians of the block's position error and the pusher's (px)."""
    batch = moving_windows(buffer, windows, seed, shape)
    with torch.no_grad():
        pred = dynamics.rollout(state_features(batch["state"][:, 0].double()).float(),
                                batch["action"][:, :HORIZON].float())[:, -1].double()
    true = state_features(batch["state"][:, -1].double())
    block = (feature_positions(pred) - feature_positions(true)).norm(dim=-1)
    agent = (feature_pixels(pred[:, 0:2]) - feature_pixels(true[:, 0:2])).norm(dim=-1)
    return {"windows": int(batch.shape[0]), "block_px": float(np.median(block.numpy())),
            "agent_px": float(np.median(agent.numpy()))}


def block_pose_errors(pred: torch.Tensor, true: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Block position (px) and angle (degrees) errors between feature tensors ``(..., 8)``."""
    px = (feature_positions(pred) - feature_positions(true)).norm(dim=-1)
    ang = torch.atan2(pred[..., 5], pred[..., 4]) - torch.atan2(true[..., 5], true[..., 4])
    return px, torch.rad2deg(torch.atan2(torch.sin(ang), torch.cos(ang)).abs())


def pose_price(block_px=0.0, angle_deg=0.0, agent_px=0.0, velocity=0.0, *, angle_weight: float = 1.0,
               agent_weight: float = 1.0, velocity_weight: float = 1.0):
    """The state reference's price of one predicted block's errors (floats or tensors): the block's
    position and angle and the agent's position over the success test's tolerances (20 px, 20°),
    the velocity error in the features' own units (100 px/s), each squared and weighted.

    Examples:
        >>> pose_price(block_px=20.0), pose_price(agent_px=30.0), pose_price(angle_deg=20.0, angle_weight=2.7)
        (1.0, 2.25, 2.7)
    """
    tol_deg = math.degrees(SUCCESS_ANGLE_TOL)
    return ((block_px / SUCCESS_POS_TOL) ** 2 + angle_weight * (angle_deg / tol_deg) ** 2
            + agent_weight * (agent_px / SUCCESS_POS_TOL) ** 2 + velocity_weight * velocity ** 2)


class ReferenceCost:
    """``reference`` cost: the candidates rolled out in :class:`StateDynamics` from the true state,
    each predicted state's pose error to the goal (and the agent's, weighted), over the blocks
    the ``schedule`` weighs.

    With ``velocity_weight`` > 0 the agent's velocity is priced too, ``(‖Δv‖ / 100 px/s)²``, against
    the goal state's velocity (``goal_velocity="goal"``: what a world model's proprio term sees, the
    proprio being x, y, vx, vy) or against rest (``"rest"``). ``angle_weight`` scales the block
    angle's term, so that the reference can be priced as a world model's cost prices the pose
    (``python -m scripts.diagnostics.probe_cost CHECKPOINT`` measures that pricing).
    """

    def __init__(self, model: StateDynamics, agent_weight: float = 1.0, schedule: str = "staged",
                 velocity_weight: float = 0.0, goal_velocity: str = "goal", angle_weight: float = 1.0):
        if schedule not in ("staged", "all", "terminal"):
            raise ValueError(f"schedule must be staged, all or terminal, got {schedule!r}")
        if goal_velocity not in ("goal", "rest"):
            raise ValueError(f"goal_velocity must be goal or rest, got {goal_velocity!r}")
        self.model, self.agent_weight, self.schedule = model, agent_weight, schedule
        self.velocity_weight, self.goal_velocity, self.angle_weight = velocity_weight, goal_velocity, angle_weight

    def predict(self, sim, start, plans) -> torch.Tensor:
        """The features ``(N, H, 8)`` after each block of every plan ``(N, H, 5, 2)`` from ``start``."""
        feats = state_features(torch.as_tensor(np.asarray(start), dtype=torch.float64)).float()
        return self.model.rollout(feats.expand(len(plans), -1), torch.as_tensor(plans, dtype=torch.float32))

    def __call__(self, sim, start, goal, plans, cycle: int = 1) -> np.ndarray:
        with torch.no_grad():
            pred = self.predict(sim, start, plans)
            g = state_features(torch.as_tensor(np.asarray(goal), dtype=torch.float64)).float()
            px, deg = block_pose_errors(pred, g.expand_as(pred))
            agent = (pred[..., 0:2] - g[0:2]).norm(dim=-1) * 100
            velocity = 0.0
            if self.velocity_weight:
                target = g[6:8] if self.goal_velocity == "goal" else torch.zeros(2)
                velocity = (pred[..., 6:8] - target).norm(dim=-1)
            per_block = pose_price(px, deg, agent, velocity, angle_weight=self.angle_weight,
                                   agent_weight=self.agent_weight, velocity_weight=self.velocity_weight)
        return (per_block * schedule_weights(self.schedule, per_block.shape[1], cycle)).sum(-1).numpy()


class SimulatorCost(ReferenceCost):
    """``simulator`` cost: the state reference's price (:class:`ReferenceCost`'s weights and
    schedule) on the states the simulator itself reaches, every candidate rolled out in a copy
    of it: what the protocol's CEM reaches with perfect dynamics and the reference's cost.

    Example::

        >>> env = PushEnv(seed=0)
        >>> start = env.random_state(np.random.default_rng(0))
        >>> SimulatorCost()(env, start, start, np.zeros((2, 3, BLOCK, 2))).round(6).tolist()  # no push: no error
        [0.0, 0.0]
    """

    def __init__(self, agent_weight: float = 1.0, schedule: str = "staged", velocity_weight: float = 0.0,
                 goal_velocity: str = "goal", angle_weight: float = 1.0):
        super().__init__(None, agent_weight, schedule, velocity_weight, goal_velocity, angle_weight)

    def predict(self, sim, start, plans) -> torch.Tensor:
        return state_features(torch.as_tensor(simulated_states(sim, start, plans), dtype=torch.float64)).float()


def schedule_weights(schedule: str, horizon: int, cycle: int) -> torch.Tensor:
    """The weights ``(horizon,)`` a cost ``schedule`` gives each predicted block in ``cycle``
    (``terminal``: the last; ``all``: ∝ 2^t; ``staged``: terminal for the first 5 cycles, then all).

    Examples:
        >>> schedule_weights("staged", 3, cycle=6).tolist()
        [0.1428571492433548, 0.2857142984867096, 0.5714285969734192]
    """
    if schedule == "terminal" or (schedule == "staged" and cycle <= TERMINAL_CYCLES):
        return torch.zeros(horizon).index_fill_(0, torch.tensor([horizon - 1]), 1.0)
    weights = 2.0 ** torch.arange(horizon, dtype=torch.float32)
    return weights / weights.sum()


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

    def __call__(self, sim: PushEnv, start, goal, plans, cycle: int = 1) -> np.ndarray:
        ends = simulated_states(sim, start, plans)[:, -1]
        z_v, z_p = encode_states(self.wm, self.sim, ends)
        cost = ((z_v - self.goal_v) ** 2).mean(-1) + self.proprio_weight * ((z_p - self.goal_p) ** 2).mean(-1)
        return cost.numpy()


SEARCH_KEYS = ("num_candidates", "top_k", "optim_steps", "noise_beta", "keep_elites", "shift_elites",
               "population_decay", "plan_from")  # LatentCEMPlanner's names for the search's settings


def search_settings(search: dict | None) -> dict:
    """A search given with :class:`~sandwich_rl.LatentCEMPlanner`'s keywords (``num_candidates``,
    ``top_k``, ``optim_steps`` and the iCEM pieces, e.g. :data:`sandwich_rl.planner.ICEM`) → the
    keywords of :func:`cem_plan`; the paper's CEM (200 / 30 / 10, white noise) where not given.
    Refuses an unknown setting, or a value the planner refuses, naming it.

    Examples:
        >>> search_settings({"num_candidates": 300, "optim_steps": 30})["iterations"]
        30
    """
    search = dict(search or {})
    unknown = sorted(set(search) - set(SEARCH_KEYS))
    if unknown:
        raise ValueError(f"unknown search setting(s) {unknown}: the search takes {list(SEARCH_KEYS)}")
    from sandwich_rl import JEPAWorldModel, LatentCEMPlanner

    LatentCEMPlanner(JEPAWorldModel("tiny"), **search)  # the planner's own checks, word for word
    out = {"candidates": search.pop("num_candidates", 200), "elites": search.pop("top_k", 30),
           "iterations": search.pop("optim_steps", 10)}
    return {**out, **search}


def parsed_searches(parser: argparse.ArgumentParser, given: list) -> list[tuple[dict, dict]]:
    """``--search`` values (parsed JSON) → ``(search as given, search_settings of it)`` pairs;
    a value that is not an object, or a setting the planner refuses, is a parser error naming it."""
    searches = []
    for search in given:
        try:
            if not isinstance(search, dict):
                raise ValueError("give a JSON object of the planner's keywords")
            searches.append((search, search_settings(search)))
        except (TypeError, ValueError) as e:
            parser.error(f"--search {json.dumps(search)}: {e}")
    return searches


def cem_plan(cost, mean: np.ndarray, rng: np.random.Generator, *, candidates=200, elites=30, iterations=10,
             cycle: int = 1, noise_beta: float = 0.0, keep_elites: float = 0.0, shift_elites: bool = False,
             population_decay: float = 1.0, plan_from: str = "mean", memory: dict | None = None) -> np.ndarray:
    """One cycle of the evaluation's CEM around ``mean`` ``(H, 5, A)``: ``iterations`` refits of a
    Gaussian whose std starts at 1, the samples clipped to [-1, 1], sample 0 the mean; ``cost(plans
    (N, H, 5, A), cycle) -> (N,)``. Returns the final mean (``plan_from="best"``: the cheapest plan
    scored).

    The iCEM pieces are :class:`~sandwich_rl.LatentCEMPlanner`'s, with its names: colored noise
    (``noise_beta``, :func:`~sandwich_rl.planner.plan_noise`; 0 draws ``rng.normal`` as before),
    ``keep_elites`` (a fraction of the elites in the next iteration's last places), ``shift_elites``
    (the kept elites carried, shifted one block, into the next cycle through ``memory``, a dict
    the episode keeps), ``population_decay`` (:func:`~sandwich_rl.planner.population_sizes`).
    """
    from sandwich_rl.planner import plan_noise, population_sizes

    std = np.ones_like(mean)
    randn = lambda *size: torch.from_numpy(rng.normal(size=size))  # noqa: E731
    kept = int(round(keep_elites * elites))
    carried = None
    if shift_elites and memory is not None and memory.get("elites") is not None:
        previous = memory["elites"]
        carried = np.concatenate([previous[:, 1:], np.zeros_like(previous[:, :1])], 1)
    best_cost, best_plan = math.inf, mean
    for n in population_sizes(candidates, elites, iterations, population_decay):
        noise = plan_noise(noise_beta, n, mean.shape[0], mean.shape[1:], randn).double().numpy()
        plans = np.clip(mean + std * noise, -1.0, 1.0)
        plans[0] = np.clip(mean, -1.0, 1.0)
        if carried is not None:
            m = min(len(carried), n - 1)
            plans[n - m:] = carried[:m]
        costs = cost(plans, cycle)
        order = np.argsort(costs)[:elites]
        elite = plans[order]
        if costs[order[0]] < best_cost:
            best_cost, best_plan = float(costs[order[0]]), elite[0]
        mean, std = elite.mean(0), elite.std(0)
        if kept:
            carried = elite[:kept]
    if shift_elites and memory is not None:
        memory["elites"] = carried
    return best_plan if plan_from == "best" else mean


def receding_horizon(cost, step, block_shape, *, rng: np.random.Generator, cycles=20, **cem) -> int:
    """The evaluation's receding-horizon loop: every cycle :func:`cem_plan` (keywords ``cem``) from
    the previous plan shifted by one block and padded with zeros (warm start; zeros at first),
    and ``step(block) -> done`` executes its first block. Returns the cycles used."""
    mean = np.zeros((HORIZON, *block_shape))
    memory: dict = {}
    for cycle in range(1, cycles + 1):
        mean = cem_plan(cost, mean, rng, cycle=cycle, memory=memory, **cem)
        if step(mean[0]):
            break
        mean = np.concatenate([mean[1:], np.zeros((1, *block_shape))])
    return cycle


def oracle_episode(start, goal, cost_fn, *, shape="T", candidates=200, elites=30, iterations=10,
                   cycles=20, seed=0, **search) -> dict:
    """One receding-horizon episode of CEM (``search``: :func:`cem_plan`'s iCEM keywords); returns
    both tests' success and the cycles used.

    Example::

        >>> env = PushEnv(seed=0)
        >>> start = env.random_state(np.random.default_rng(0))
        >>> goal = start.copy(); goal[2] += 15.0  # the block 15 px off: within the 20 px already
        >>> oracle_episode(start, goal, state_costs, candidates=8, elites=2, iterations=1, cycles=1)["block_success"]
        True
    """
    env, sim = PushEnv(shape=shape), PushEnv(shape=shape)
    env.set_state(start)
    block_ok = False

    def step(block) -> bool:
        nonlocal block_ok
        for action in block:
            env.step_low_level(action)
        block_ok |= bool(block_success(env.get_state(), goal))
        return bool(push_success(env.get_state(), goal))

    cycle = receding_horizon(lambda plans, cycle: cost_fn(sim, env.get_state(), goal, plans, cycle), step, (BLOCK, 2),
                             candidates=candidates, elites=elites, iterations=iterations, cycles=cycles,
                             rng=np.random.default_rng(seed), **search)
    final = env.get_state()
    return {"success": bool(push_success(final, goal)), "block_success": block_ok or bool(block_success(final, goal)),
            "cycles": cycle, "block_err_px": float(np.linalg.norm(final[2:4] - goal[2:4])),
            "agent_err_px": float(np.linalg.norm(final[0:2] - goal[0:2]))}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--pairs", type=Path, nargs="+", required=True,
                        help="cells' records (records/<condition>/<arm>/seed<s>.jsonl); several: the first --episodes "
                             "pairs of each, one cell after another")
    parser.add_argument("--cost", choices=["state", "latent", "reference", "simulator"], required=True,
                        help="state: the simulator, the success terms' cost; latent: the simulator, a world model's "
                             "cost; reference: a learned state model, the reference's cost; simulator: the "
                             "simulator, the reference's cost (its --agent-weight, --schedule, ... apply)")
    parser.add_argument("--checkpoint", help="the world model whose latent cost is used (--cost latent)")
    parser.add_argument("--data", type=Path, nargs="+", help="the collected buffer(s) the state reference learns "
                        "from (--cost reference); several are pooled")
    parser.add_argument("--model-steps", type=int, default=6000, help="the state reference's training steps")
    parser.add_argument("--agent-weight", type=float, nargs="+", default=[1.0],
                        help="--cost reference: weights of the agent's position error (the push tasks' proprio "
                             "weight is 1); several: one run over the pairs each, the model trained once")
    parser.add_argument("--schedule", choices=["staged", "all", "terminal"], nargs="+", default=["staged"],
                        help="--cost reference: which predicted blocks the cost weighs (the push tasks': staged)")
    parser.add_argument("--velocity-weight", type=float, nargs="+", default=[0.0],
                        help="--cost reference: weights of the agent's velocity error, (|dv| / 100 px/s)^2 "
                             "(0: position only); several: one run each")
    parser.add_argument("--goal-velocity", choices=["goal", "rest"], nargs="+", default=["goal"],
                        help="--cost reference: the velocity the agent is priced against, the goal state's (as a "
                             "world model's proprio term sees it) or zero")
    parser.add_argument("--angle-weight", type=float, nargs="+", default=[1.0],
                        help="--cost reference: weights of the block angle's error, (deg / 20)^2; several: one run each")
    parser.add_argument("--proprio-weight", type=float, default=1.0)
    parser.add_argument("--episodes", type=int, default=20, help="pairs per cell of --pairs")
    parser.add_argument("--shape", default="T", help="the block the pairs push (PushObj: the condition's); the state "
                        "reference learns from that block's transitions only")
    parser.add_argument("--search", type=json.loads, nargs="+", default=[{}], metavar="JSON",
                        help="the planner's search, in LatentCEMPlanner's keywords (default {}: the paper's CEM, "
                             "200 / 30 / 10); e.g. '{\"num_candidates\": 300, \"optim_steps\": 30}' or iCEM's "
                             "'{\"noise_beta\": 2, \"keep_elites\": 0.3, \"shift_elites\": true, \"plan_from\": "
                             "\"best\"}'; several: one run each, the model trained once")
    parser.add_argument("--model-batch", type=int, default=512, help="the state reference's batch of transitions")
    parser.add_argument("--heldout", type=Path, nargs="+", metavar="BUFFER",
                        help="--cost reference: also measure its 5-block error on moving windows of these held-out "
                             "buffers (e.g. data/pusht_mix/heldout)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, help="write the per-episode outcomes and the totals here")
    parser.add_argument("--resume", action="store_true",
                        help="--json holds the finished runs of this command: play only the runs it lacks")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error(f"--episodes must be at least 1, got {args.episodes}")
    searches = parsed_searches(parser, args.search)
    sweep = SweepFile(args.json, args, RESUMABLE, key_of=saved_run_key)
    torch.set_num_threads(1)
    records = []
    for cell in args.pairs:  # each cell's first --episodes pairs, in episode order, one cell after another
        if cell.is_dir():  # a cell of the per-episode layout
            found = [json.loads(p.read_text()) for p in sorted(cell.glob("ep*.json"))]
        else:
            found = RecordStore.read_cell(cell) if RecordStore.has_cell(cell) else []
        if not found:
            raise SystemExit(f"{cell}: no episode records of recipes/evaluate.py")
        records += sorted(found, key=lambda r: r["episode"])[: args.episodes]
    if not records:
        raise SystemExit("--pairs: no episode records of recipes/evaluate.py")
    wm, dynamics, heldout_report, fit_seconds = None, None, [], None
    if args.cost == "latent":
        if args.checkpoint is None:
            raise SystemExit("--cost latent needs --checkpoint")
        from sandwich_rl import JEPAWorldModel

        wm = JEPAWorldModel.from_checkpoint(args.checkpoint).eval()
    if args.cost == "reference":
        if args.data is None:
            raise SystemExit("--cost reference needs --data (a buffer of recipes/collect.py)")
        t0 = time.time()
        try:
            dynamics = fit_state_dynamics(args.data, steps=args.model_steps, batch=args.model_batch, seed=args.seed,
                                          shape=args.shape)
        except (FileNotFoundError, ValueError) as e:
            raise SystemExit(f"--data: {e}") from None
        fit_seconds = time.time() - t0
        print(f"state reference trained on {data_label(args.data)} in {fit_seconds:.0f} s", flush=True)
        for heldout in args.heldout or []:
            errors = heldout_errors(dynamics, heldout, shape=args.shape if args.shape != "T" else None)
            heldout_report.append({"buffer": str(heldout), **errors})
            print(f"its 5-block error on {errors['windows']} moving windows of {heldout}: the block "
                  f"{errors['block_px']:.1f} px, the pusher {errors['agent_px']:.1f} px (medians)", flush=True)
    elif args.heldout:
        parser.error("--heldout measures the state reference: it needs --cost reference")
    variants = [None]
    if dynamics is not None or args.cost == "simulator":  # a zero velocity weight makes its target moot: one run
        variants = list(dict.fromkeys(
            CostVariant(w, s, v, gv if v else "goal", a) for s in args.schedule for w in args.agent_weight
            for v in args.velocity_weight for gv in args.goal_velocity for a in args.angle_weight))
    reference = {"reference": {"transitions": int(dynamics.transitions), "fit_steps": args.model_steps,
                               "fit_seconds": round(fit_seconds, 1), "heldout": heldout_report}} if dynamics is not None else {}
    if sweep.saved is not None and dynamics is not None:
        same_reference(sweep.saved, reference["reference"], args.json)
    sweep.fixed = reference
    for search in searches:
        for variant in variants:  # the file is rewritten after every episode: a sweep that stops keeps them
            key = sweep_key(search[0], variant)
            done = sweep.finished(key)
            if done is not None:
                print(f"{done['cost']}: finished in {args.json}, kept", flush=True)
            else:
                done = run_pairs(records, args, wm, dynamics, variant, search, sweep=sweep, key=key)
            sweep.run_done(key, done)


def sweep_key(search: dict, variant: CostVariant | None) -> str:
    """What names one run of a sweep: its search as given and its cost weights (``None``: the
    costs without weights), whatever the order of their keys."""
    return run_key(search, variant._asdict() if variant is not None else None)


def saved_run_key(run: dict) -> str:
    """:func:`sweep_key` of a run as its file holds it."""
    weights = {k: run[k] for k in CostVariant._fields if k in run}
    return sweep_key(run.get("search", {}), CostVariant(**weights) if weights else None)


# the arguments a resumed file may differ in: what it is named, and which runs the sweep lists
RESUMABLE = {"json", "resume", "search", "agent_weight", "schedule", "velocity_weight", "goal_velocity", "angle_weight"}


def same_reference(finished: dict, fitted: dict, path) -> None:
    """Refuses to resume when the refitted state reference is not the one ``path``'s runs planned
    with: another transition count, or another held-out error (to 1e-6 px)."""
    saved = finished.get("reference")
    if saved is None or not (finished.get("runs") or finished.get("unfinished")):
        return
    ours = [(h["buffer"], h["block_px"], h["agent_px"]) for h in fitted["heldout"]]
    theirs = [(h["buffer"], h["block_px"], h["agent_px"]) for h in saved.get("heldout", [])]
    same_errors = len(ours) == len(theirs) and all(
        a[0] == b[0] and abs(a[1] - b[1]) < 1e-6 and abs(a[2] - b[2]) < 1e-6 for a, b in zip(ours, theirs))
    if saved.get("transitions") != fitted["transitions"] or not same_errors:
        raise SystemExit(f"--resume: the refitted state reference differs from the one {path}'s runs planned with "
                         f"({fitted['transitions']:,} transitions and held-out errors {ours} here; "
                         f"{saved.get('transitions'):,} and {theirs} there): another machine, dtype or collection; "
                         "rerun without --resume into a new file")
    if not ours:
        print("--resume: without --heldout the refitted reference is checked by its transition count only", flush=True)


def data_label(dirs) -> str:
    """How the buffers a reference learned from are named in its output (one, or several joined by ``+``).

    Examples:
        >>> data_label([Path("data/pusht_mix"), Path("data/pusht_x4")])
        'data/pusht_mix+data/pusht_x4'
    """
    return "+".join(str(d) for d in dirs)


def recorded_successes(records) -> str:
    """What the replayed records themselves scored: AdaJEPA's test and the block-only one where
    they hold both (``success_tests``); records made before AdaJEPA's test scored the block alone.

    Examples:
        >>> print(recorded_successes([{"success": True, "success_tests": {"block": True}},
        ...                           {"success": False, "success_tests": {"block": True}}]))
        1/2 (AdaJEPA's test), 2/2 block-only
        >>> print(recorded_successes([{"success": True}, {"success": False}]))
        1/2 (block-only: records made before AdaJEPA's test)
        >>> print(recorded_successes([{"start_state": [0.0], "goal_state": [1.0]}]))
        none, the pairs were never played (scripts.tools.pairs)
    """
    n = len(records)
    if not any("success" in r for r in records):
        return "none, the pairs were never played (scripts.tools.pairs)"
    records = [r for r in records if "success" in r]
    n = len(records)
    if all("success_tests" in r for r in records):
        block = sum(bool(r["success_tests"]["block"]) for r in records)
        return f"{sum(bool(r['success']) for r in records)}/{n} (AdaJEPA's test), {block}/{n} block-only"
    return f"{sum(bool(r['success']) for r in records)}/{n} (block-only: records made before AdaJEPA's test)"


class CostVariant(NamedTuple):
    """The weights of one :class:`ReferenceCost` (its arguments after the model)."""

    agent_weight: float = 1.0
    schedule: str = "staged"
    velocity_weight: float = 0.0
    goal_velocity: str = "goal"
    angle_weight: float = 1.0

    def label(self) -> str:
        """How a run with these weights is named in the output, e.g. ``agent weight 1.0, staged``."""
        return (f"agent weight {self.agent_weight}, {self.schedule}"
                + (f", velocity weight {self.velocity_weight} to the {self.goal_velocity}'s" if self.velocity_weight else "")
                + (f", angle weight {self.angle_weight}" if self.angle_weight != 1.0 else ""))


def run_pairs(records, args, wm, dynamics, variant: CostVariant | None = None, search=({}, {}),
              sweep: SweepFile | None = None, key: str | None = None) -> dict:
    """Plays every pair with one cost (``variant``: the reference's weights, with ``dynamics``) and
    one ``search`` (the planner's keywords as given, and :func:`search_settings` of them); prints
    each episode and the totals, returns them. With a ``sweep`` file, each episode is written to
    it as it ends, and the episodes its unfinished run ``key`` already holds are kept, not replayed."""
    variant = variant or CostVariant()
    given, settings = search
    reference = (ReferenceCost(dynamics, *variant) if dynamics is not None else
                 SimulatorCost(*variant) if args.cost == "simulator" else None)
    outcomes = []
    played = sweep.played(key) if sweep is not None else {}
    for record in records:
        kept = played.get((record.get("seed"), record["episode"]))
        if kept is not None:
            outcomes.append(kept)
            print(f"episode {record['episode']}: played before, kept", flush=True)
            continue
        start, goal = np.asarray(record["start_state"]), np.asarray(record["goal_state"])
        cost_fn = (reference if reference is not None else
                   state_costs if wm is None else LatentCost(wm, goal, PushEnv(shape=args.shape), args.proprio_weight))
        t0 = time.time()
        out = oracle_episode(start, goal, cost_fn, shape=args.shape, seed=args.seed + record["episode"], **settings)
        out.update(episode=record["episode"], seed=record.get("seed"), seconds=time.time() - t0)
        outcomes.append(out)
        if sweep is not None:
            sweep.episode_done(key, out)
        print(f"episode {record['episode']}: {'solved' if out['success'] else 'failed'} in {out['cycles']} cycles "
              f"(block-only test {'met' if out['block_success'] else 'not met'}; block {out['block_err_px']:.1f} px, "
              f"agent {out['agent_err_px']:.1f} px off); {out['seconds']:.0f} s", flush=True)
    n = len(outcomes)
    failing = [o["seconds"] for o in outcomes if not o["success"]]
    totals = {"episodes": n, "success": sum(o["success"] for o in outcomes),
              "block_success": sum(o["block_success"] for o in outcomes),
              "seconds_per_failing_episode": float(np.mean(failing)) if failing else None,
              "cpu": torch.backends.cpu.get_cpu_capability()}
    label = {"state": "simulator, state cost", "latent": f"simulator, latent cost of {args.checkpoint}",
             "reference": f"state reference of {data_label(args.data or [])}, {variant.label()}",
             "simulator": f"simulator, the reference's cost ({variant.label()})"}[args.cost]
    label += f", search {json.dumps(given)}" if given else ""
    recorded = recorded_successes(records)
    print(f"{label}: {totals['success']}/{n} solved (AdaJEPA's test), {totals['block_success']}/{n} block-only; "
          f"the recorded episodes: {recorded}", flush=True)
    weights = variant._asdict() if reference is not None else {}
    return {"cost": label, **weights, "search": given, "totals": totals, "episodes": outcomes}


if __name__ == "__main__":
    main()
