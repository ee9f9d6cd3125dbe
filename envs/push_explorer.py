"""The exploratory pusher of the push tasks: their data-collection policy and default start/goal source.

:class:`ExploratoryPusher` plans pushes of the block (and some wandering) from the state alone;
:func:`push_explorer` is the push tasks' collection explorer (``recipes/collect.py``), and
:class:`ExploratoryGoalSource` is :class:`~envs.push.PushEnv`'s default ``goal_source``: a
trajectory of the pusher from a random state.

It plans on the table, controller and geometry of ``envs.push_physics`` and never imports
``envs.push`` (which imports this module for its default ``goal_source``): an env is anything with
the env's ``get_state``, ``geometry`` and ``dynamics_value``.
"""
from __future__ import annotations

import math

import numpy as np

from envs.push_physics import (ACTION_SCALE, AGENT_RADIUS, CANVAS, FRAMESKIP, GOAL_OFFSET, K_P, K_V, WALL_HI,
                               WALL_LO, _TARGET_HI, _TARGET_LO, BlockGeometry, _pd_low_level_step)

__all__ = ["DEFAULT_PUSH_SPEED", "ExploratoryGoalSource", "ExploratoryPusher", "push_explorer"]

DEFAULT_PUSH_SPEED = (15.0, 40.0)  # px per low-level step: the exploratory pusher's range


def _ray_to_box(origin: np.ndarray, direction: np.ndarray, lo: float, hi: float) -> float:
    """Distance along a unit ``direction`` from ``origin`` to the boundary of ``[lo, hi]²``.

    Zero when ``origin`` lies outside the square and the ray leads further out.
    """
    with np.errstate(divide="ignore"):
        exits = np.where(direction > 0, (hi - origin) / direction, (lo - origin) / direction)
    exits = np.where(np.abs(direction) < 1e-12, np.inf, exits)
    return float(max(0.0, exits.min()))


class ExploratoryPusher:
    """Exploratory pushing policy for data collection: purposeful pushes mixed with wandering.

    With probability ``p_push`` a new plan is a push: draw a push direction (near the previous
    push's half of the time, else away from the agent's side of the block or uniform, and inward
    near a wall), drive the agent round the block to a point behind its centroid (offset sideways
    at random, to make it turn), then push through it for 80-240 px at 15-40 px per low-level
    step, cut short so the centroid stays 110 px from the walls when it can. Otherwise the plan
    is 3-8 low-level steps of smooth random motion. Plans run across action blocks. The agent is
    kinematic, so its motion under the PD controller is predicted exactly: each action is the one
    that brings the agent closest to the plan's next waypoint, and a jump in the agent's position
    (a new trajectory) starts a new plan by itself. Over 50 random starts of 20 blocks the block
    moves (> 1 px or > 0.02 rad) in about 75% of the blocks for the T, 77-81% for the others.
    Call :meth:`reset` at the start of a trajectory to make the plan depend on the seed alone.

    Args:
        shape (str, optional): block shape used when :meth:`actions` gets a bare state.
            Defaults to ``"T"``.
        p_push (float, optional): probability that a new plan is a push. Defaults to 0.8.
        k_p (float, optional): controller gain assumed for a bare state. Defaults to 100.
        k_v (float, optional): controller gain assumed for a bare state. Defaults to 20.
        seed (int, optional): seed of the pusher's own generator (used when ``rng`` is None).
        push_speed (tuple of float, optional): range of the push speed, in px per low-level step,
            drawn uniformly per push. Defaults to ``(15.0, 40.0)``; slower pushes move the block
            less between a start and the goal 25 steps later.
        action_noise (float, optional): standard deviation of Gaussian noise added to every
            low-level action (then clipped to [-1, 1]); the plan follows the agent, so a noisy
            push is corrected on the next step rather than abandoned. Defaults to 0. Noise puts
            in the data the jittery, fast action blocks that CEM's candidates are made of.

    Examples:
        >>> from envs.push import PushEnv
        >>> env = PushEnv(shape="T", seed=0)
        >>> env.set_state(env.random_state())
        >>> pusher = ExploratoryPusher(seed=0)
        >>> block = pusher.actions(env)
        >>> block.shape
        (5, 2)
        >>> for a in block:
        ...     env.step_low_level(a)
    """

    _CLEARANCE = AGENT_RADIUS + 8.0  # gap kept between the block and the agent's centre
    _MAX_STRIDE = 60.0  # px per low-level step while approaching
    _MAX_APPROACH = 15  # low-level steps before an approach is abandoned
    _KEEP_IN = (110.0, CANVAS - 110.0)  # pushes end with the centroid inside this square

    def __init__(
        self,
        shape: str = "T",
        p_push: float = 0.8,
        k_p: float = K_P,
        k_v: float = K_V,
        seed: int | None = None,
        push_speed: tuple[float, float] = DEFAULT_PUSH_SPEED,
        action_noise: float = 0.0,
    ):
        lo, hi = push_speed
        if not 0.0 < lo <= hi:
            raise ValueError(f"push_speed must be a range 0 < lo <= hi, got {push_speed}")
        if not action_noise >= 0.0:
            raise ValueError(f"action_noise must be >= 0, got {action_noise}")
        self.push_speed = (float(lo), float(hi))
        self.action_noise = float(action_noise)
        self.geometry = BlockGeometry.make(shape)
        self.p_push = p_push
        self.k_p, self.k_v = k_p, k_v
        self._rng = np.random.default_rng(seed)
        self.reset()

    def reset(self) -> None:
        self._plan = None
        self._last_theta = None
        self._expected_pos = None

    def actions(self, env_or_state, rng: np.random.Generator | None = None) -> np.ndarray:
        """Next action block, ``(5, 2)`` in [-1, 1], for a :class:`~envs.push.PushEnv` or a ``(7,)`` state."""
        rng = self._rng if rng is None else rng
        if hasattr(env_or_state, "get_state"):  # an env; a state is array-like
            env = env_or_state
            state, geom = env.get_state(), env.geometry
            k_p, k_v = env.dynamics_value("k_p"), env.dynamics_value("k_v")
        else:
            state, geom = np.asarray(env_or_state, dtype=np.float64), self.geometry
            k_p, k_v = self.k_p, self.k_v
        pos, vel = state[0:2].copy(), state[5:7].copy()
        if self._expected_pos is None or np.abs(pos - self._expected_pos).max() > 1.0:
            self._plan = None
        centroid = geom.world_centroid(state[2:5])
        rel = geom.world_vertices(state[2:5]) - centroid  # (V, 2) block corners about the centroid
        # Away from the walls, the position after a step is free + gain * 100 * action.
        gain = _pd_low_level_step(np.zeros(2), np.zeros(2), np.ones(2), k_p, k_v)[0][0]
        gain /= ACTION_SCALE
        block = np.zeros((FRAMESKIP, 2))
        for k in range(FRAMESKIP):
            if self._plan is None:
                self._plan = self._new_plan(pos, centroid, rel, rng)
            waypoint = self._waypoint(pos, centroid, rel)
            if waypoint is None:
                plan = self._plan
                plan["a"] = np.clip(0.6 * plan["a"] + 0.5 * rng.normal(size=2), -1.0, 1.0)
                block[k] = plan["a"]
            else:
                free = _pd_low_level_step(pos, vel, np.zeros(2), k_p, k_v)[0]
                block[k] = np.clip((waypoint - free) / (ACTION_SCALE * gain), -1.0, 1.0)
            if self.action_noise > 0.0:
                block[k] = np.clip(block[k] + self.action_noise * rng.normal(size=2), -1.0, 1.0)
            self._advance_plan()
            pos, vel = _pd_low_level_step(pos, vel, block[k], k_p, k_v)
        self._expected_pos = pos
        return block

    def _new_plan(self, pos, centroid, rel, rng: np.random.Generator) -> dict:
        if rng.random() < self.p_push:
            margin = np.minimum(centroid - WALL_LO, WALL_HI - centroid).min()
            fallback = None
            for _ in range(20):
                if margin < 150:
                    inward = math.atan2(*(CANVAS / 2 - centroid)[::-1])
                    theta = inward + rng.uniform(-math.pi / 2, math.pi / 2)
                elif self._last_theta is not None and rng.random() < 0.5:
                    theta = self._last_theta + rng.normal(0.0, 0.4)
                elif rng.random() < 0.6:
                    # Away from the agent's side of the block: a short approach, a longer push.
                    ahead = math.atan2(*(centroid - pos)[::-1])
                    theta = ahead + rng.uniform(-math.pi / 2, math.pi / 2)
                else:
                    theta = rng.uniform(-math.pi, math.pi)
                u = np.array([math.cos(theta), math.sin(theta)])
                perp = np.array([-u[1], u[0]])
                side = np.abs(rel @ perp).max()
                plan = {
                    "kind": "approach",
                    "u": u,
                    "perp": perp,
                    "lateral": rng.uniform(-0.4, 0.4) * side,
                    "speed": rng.uniform(*self.push_speed),
                    "length": rng.uniform(80.0, 240.0),
                    "steps": 0,
                }
                # Keep the route inside the walls and, when there is room, the block's centroid
                # away from them; a block against a wall is still pushed along or off it.
                route = np.stack(self._route(plan, pos, centroid, rel))
                if np.all((route > _TARGET_LO) & (route < _TARGET_HI)):
                    room = _ray_to_box(centroid, u, self._KEEP_IN[0], self._KEEP_IN[1])
                    if room > 30.0:
                        plan["length"] = min(plan["length"], room)
                        self._last_theta = theta
                        return plan
                    fallback = fallback or plan
            if fallback is not None:
                fallback["length"] = 60.0
                self._last_theta = math.atan2(fallback["u"][1], fallback["u"][0])
                return fallback
        self._last_theta = None
        return {"kind": "random", "steps": 0, "length": int(rng.integers(3, 9)), "a": np.zeros(2)}

    def _route(self, plan: dict, pos, centroid, rel) -> list[np.ndarray]:
        """Points the agent visits on its way round the block to the push's start point."""
        u, perp = plan["u"], plan["perp"]
        along, across = (pos - centroid) @ u, (pos - centroid) @ perp
        back, side = (rel @ -u).max(), np.abs(rel @ perp).max()
        behind = self._behind_point(plan, centroid, rel)
        if along <= -back:
            return [behind]
        out = (1.0 if across >= 0 else -1.0) * (side + self._CLEARANCE)
        corner = centroid - (back + self._CLEARANCE) * u + out * perp
        if abs(across) < side + self._CLEARANCE:
            # In the block's lane, in front of its back: step out sideways first.
            return [centroid + along * u + (out + np.sign(out) * 10.0) * perp, corner, behind]
        return [corner, behind]

    def _behind_point(self, plan: dict, centroid, rel) -> np.ndarray:
        back = (rel @ -plan["u"]).max()
        return centroid + plan["lateral"] * plan["perp"] - (back + AGENT_RADIUS + 3.0) * plan["u"]

    def _waypoint(self, pos, centroid, rel):
        """Where the agent should be after this low-level step; None for random motion."""
        plan = self._plan
        if plan["kind"] == "random":
            return None
        if plan["kind"] == "approach":
            behind = self._behind_point(plan, centroid, rel)
            if np.linalg.norm(behind - pos) < 12.0:
                plan.update(kind="push", waypoint=pos.copy(), travelled=0.0)
            else:
                step = self._route(plan, pos, centroid, rel)[0] - pos
                norm = np.linalg.norm(step)
                return pos + step * min(1.0, self._MAX_STRIDE / max(norm, 1e-9))
        plan["waypoint"] = plan["waypoint"] + plan["speed"] * plan["u"]
        plan["travelled"] += plan["speed"]
        return plan["waypoint"]

    def _advance_plan(self) -> None:
        plan = self._plan
        plan["steps"] += 1
        finished = (
            (plan["kind"] == "random" and plan["steps"] >= plan["length"])
            or (plan["kind"] == "approach" and plan["steps"] >= self._MAX_APPROACH)
            or (plan["kind"] == "push" and plan["travelled"] >= plan["length"])
        )
        if finished:
            self._plan = None


class ExploratoryGoalSource:
    """Default ``goal_source``: one trajectory of :class:`ExploratoryPusher` from a random state.

    Rolls the pusher for ``n_steps`` low-level steps under the env's *nominal* gains, so that a
    dynamics shift never changes which start/goal pairs are drawn, and returns the visited states
    (initial state included).

    Args:
        n_steps (int, optional): low-level steps per trajectory (at least 25). Defaults to 60.
        p_push (float, optional): the pusher's probability of a push plan. Defaults to 0.8.
        push_speed (tuple of float, optional): the pusher's push speed range (px per low-level
            step). Defaults to :class:`ExploratoryPusher`'s ``(15.0, 40.0)``; evaluation passes
            the speed of the checkpoint's held-out trajectories, so a shape without trajectories
            gets pairs as far apart as a shape with them.

    Examples:
        >>> from envs.push import PushEnv
        >>> env = PushEnv(seed=0)
        >>> ExploratoryGoalSource(n_steps=30)(env, np.random.default_rng(0)).shape
        (1, 31, 7)
    """

    def __init__(self, n_steps: int = 60, p_push: float = 0.8, push_speed: tuple[float, float] = DEFAULT_PUSH_SPEED):
        if n_steps < GOAL_OFFSET:
            raise ValueError(f"n_steps must be at least {GOAL_OFFSET}, got {n_steps}.")
        self.n_steps = n_steps
        self.p_push = p_push
        self.push_speed = (float(push_speed[0]), float(push_speed[1]))

    def __call__(self, env, rng: np.random.Generator) -> np.ndarray:
        gains = dict(env._gains)
        env._gains = dict(env._nominal)
        pusher = ExploratoryPusher(shape=env.block_shape, p_push=self.p_push, push_speed=self.push_speed)
        env.set_state(env.random_state(rng))
        states = [env.get_state()]
        while len(states) <= self.n_steps:
            for action in pusher.actions(env, rng):
                env.step_low_level(action)
                states.append(env.get_state())
        env._gains = gains
        return np.stack(states[: self.n_steps + 1])[None]


def push_explorer(envs, rng, num_blocks, push_speed=DEFAULT_PUSH_SPEED, action_noise=None):
    """A shape drawn uniformly from the task's shapes, a gym-pusht random start, and the
    :class:`ExploratoryPusher` (purposeful pushes 80% of the time, at ``push_speed``
    px per low-level step; with ``action_noise=(lo, hi)``, Gaussian action noise of a standard
    deviation drawn uniformly from that range per trajectory). The collection explorer of the
    push tasks (``recipes/collect.py``); ``next_block(env)`` looks at the state (closed loop)."""
    env = envs[int(rng.integers(len(envs)))]
    sigma = 0.0 if action_noise is None else float(rng.uniform(*action_noise))
    pusher = ExploratoryPusher(env.block_shape, push_speed=push_speed, action_noise=sigma)
    return env, env.random_state(rng), lambda env: pusher.actions(env, rng)
