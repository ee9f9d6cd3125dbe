"""PushT / PushObj: a pymunk pushing task as a TorchRL environment.

A kinematic circular agent, driven by a PD controller toward a relative target, pushes a rigid
polygonal block on a 512 x 512 px table (AdaJEPA's pushing env, paper §IV-A). One TorchRL step is one action block of 5
low-level actions; the frame is rendered once, at the end of the block. The keys and hooks follow
``docs/environments.md``. The exploratory pusher that collects the data and draws the default
start/goal pairs is in ``envs.push_explorer``; the table, the agent's controller and the block geometry
that both use are in ``envs.push_physics`` (imports run ``envs.push`` -> ``envs.push_explorer`` ->
``envs.push_physics``, never back).
"""
from __future__ import annotations

import logging
import math
from typing import Callable, Sequence, Union

import numpy as np
import pymunk
import torch
from PIL import Image, ImageDraw
from tensordict import TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from envs._outputs import play_block, reset_output
from envs.push_explorer import ExploratoryGoalSource
from envs.push_physics import (ACTION_SCALE, AGENT_RADIUS, CANVAS, FRAMESKIP, GOAL_OFFSET, K_P, K_V, SHAPES, SIM_DT,
                               SUBSTEPS, WALL_HI, WALL_LO, WALL_RADIUS, _TARGET_HI, _TARGET_LO, BlockGeometry)

logger = logging.getLogger(__name__)

__all__ = [
    "SHAPES",
    "BlockGeometry",
    "PushEnv",
    "push_success",
]

ANCHOR_POSE = (256.0, 256.0, math.pi / 4)
SUCCESS_POS_TOL = 20.0
SUCCESS_ANGLE_TOL = math.pi / 9
STATE_DIM = 7

_WALL_COLLISION_RADIUS = 50.0

_COLORS = {
    "agent": (65, 105, 225),  # RoyalBlue
    "block": (119, 136, 153),  # LightSlateGray
    "anchor": (144, 238, 144),  # LightGreen
}
_WALL_COLOR = (211, 211, 211)  # LightGray, as gym-pusht draws its walls
_BACKGROUND = (255, 255, 255)
_SUPERSAMPLE = 4


def _pose_within(state, goal_state, positions: slice, pos_tol: float, angle_tol: float) -> np.ndarray:
    """The distance of ``state[..., positions]`` to the goal's below ``pos_tol`` and the block's
    angle, compared on the circle, within ``angle_tol``."""
    state, goal_state = np.asarray(state, np.float64), np.asarray(goal_state, np.float64)
    dist = np.linalg.norm(state[..., positions] - goal_state[..., positions], axis=-1)
    dangle = state[..., 4] - goal_state[..., 4]
    return (dist < pos_tol) & (np.abs(np.arctan2(np.sin(dangle), np.cos(dangle))) < angle_tol)


def push_success(state, goal_state, pos_tol: float = SUCCESS_POS_TOL, angle_tol: float = SUCCESS_ANGLE_TOL) -> np.ndarray:
    """The benchmark's success test (AdaJEPA's, which is DINO-WM's ``eval_state``): the distance
    between (agent x, agent y, block x, block y) and the goal's, the four numbers taken jointly, is
    below ``pos_tol`` px, and the block's angle is within ``angle_tol`` rad of the goal's.

    Angles are compared on the circle, so 0.05 and 2π − 0.05 are 0.1 apart. Broadcasts over
    leading dimensions. :func:`block_success` is the block-only test, more lenient.

    Args:
        state (np.ndarray): ``(..., 7)`` push states.
        goal_state (np.ndarray): ``(..., 7)`` goal states.
        pos_tol (float, optional): tolerance of the joint position distance in px. Defaults to 20.
        angle_tol (float, optional): angle tolerance in rad. Defaults to π/9.

    Examples:
        >>> s = np.array([0, 0, 100, 100, 0.05, 0, 0])
        >>> g = np.array([0, 0, 119, 100, 2 * np.pi - 0.05, 0, 0])
        >>> bool(push_success(s, g)), bool(push_success(s + [15, 0, 0, 0, 0, 0, 0], g))
        (True, False)
    """
    return _pose_within(state, goal_state, slice(0, 4), pos_tol, angle_tol)


def block_success(state, goal_state, pos_tol: float = SUCCESS_POS_TOL, angle_tol: float = SUCCESS_ANGLE_TOL) -> np.ndarray:
    """The block-only test: block within ``pos_tol`` px and ``angle_tol`` rad of the goal pose,
    wherever the agent is. Every episode records it beside :func:`push_success` (the benchmark's);
    push records written before that test was the benchmark's hold this one as ``success``.

    Examples:
        >>> s = np.array([0, 0, 100, 100, 0.05, 0, 0])
        >>> g = np.array([300, 0, 119, 100, 2 * np.pi - 0.05, 0, 0])
        >>> bool(block_success(s, g)), bool(push_success(s, g))
        (True, False)
    """
    return _pose_within(state, goal_state, slice(2, 4), pos_tol, angle_tol)


OBJECT_SCALE_PX = 100.0  # px per unit of the object features' position


def feature_units(px):
    """Canvas positions (px, any shape) → the object features' units: per 100 px about the centre.

    Examples:
        >>> feature_units(torch.tensor([356.0, 256.0])).tolist()
        [1.0, 0.0]
    """
    return (px - CANVAS / 2) / OBJECT_SCALE_PX


def feature_pixels(units):
    """The inverse of :func:`feature_units`: positions in the object features' units → px.

    Examples:
        >>> feature_pixels(torch.tensor([-1.0, 0.5])).tolist()
        [156.0, 306.0]
    """
    return units * OBJECT_SCALE_PX + CANVAS / 2


def velocity_units(px_per_s):
    """Velocities in px/s → the object features' units (per 100 px/s), as the state reference reads
    the pusher's velocity.

    Examples:
        >>> velocity_units(torch.tensor([50.0, -100.0])).tolist()
        [0.5, -1.0]
    """
    return px_per_s / OBJECT_SCALE_PX


def velocity_pixels(units):
    """The inverse of :func:`velocity_units`: velocities in the features' units → px/s.

    Examples:
        >>> velocity_pixels(torch.tensor([0.5])).tolist()
        [50.0]
    """
    return units * OBJECT_SCALE_PX


def object_features(state):
    """The block's pose as a world model's object block holds it: ``(..., 7)`` states →
    ``(..., 4)`` = ((x − 256) / 100, (y − 256) / 100, cos θ, sin θ), position in units of 100 px
    about the canvas centre, so each feature spans about ±1.5.

    Examples:
        >>> object_features(torch.tensor([0.0, 0.0, 356.0, 256.0, 0.0, 0.0, 0.0])).tolist()
        [1.0, 0.0, 1.0, 0.0]
    """
    state = torch.as_tensor(state)
    return torch.cat([feature_units(state[..., 2:4]), torch.cos(state[..., 4:5]), torch.sin(state[..., 4:5])], -1)


def block_and_agent_features(state):
    """The block's pose and the pusher's position as one object block: ``(..., 7)`` states →
    ``(..., 6)`` = :func:`object_features` then the agent's ((x − 256) / 100, (y − 256) / 100).

    Grounding a world model's object block in these puts the agent in the latent at the block's
    scale, so that the planner's distance weighs the pusher's position as AdaJEPA's success test
    does (jointly with the block's, in the same units).

    Examples:
        >>> block_and_agent_features(torch.tensor([156.0, 256.0, 356.0, 256.0, 0.0, 0.0, 0.0])).tolist()
        [1.0, 0.0, 1.0, 0.0, -1.0, 0.0]
    """
    state = torch.as_tensor(state)
    return torch.cat([object_features(state), feature_units(state[..., 0:2])], -1)


class PushEnv(EnvBase):
    """PushT / PushObj: push a polygonal block with a PD-driven disc, observed as top-down frames.

    Physics (pymunk, as AdaJEPA's pushing env): 512 x 512 px table with walls at 5 and 506 px, gravity 0 and space
    damping 0 (a block stops as soon as nothing pushes it, as in gym-pusht), 100 Hz simulation,
    10 Hz control. The agent is a kinematic disc of radius 15 whose velocity follows
    ``k_p (target - pos) - k_v vel`` with ``target = pos + 100 * action`` (relative actions in
    [-1, 1], clipped so the target stays inside the walls). The block (mass 1, friction 1) is one
    of :data:`SHAPES`; its geometry is tabulated in :class:`BlockGeometry`.

    One ``step`` runs an action block of 5 low-level actions (``action`` of shape ``(5, 2)``) and
    renders one frame. Frames show the LightGreen goal anchor (the block's shape at the fixed pose
    (256, 256, π/4), as in gym-pusht), the LightSlateGray block and the RoyalBlue agent on white,
    anti-aliased by drawing at 4x and box-filtering down.

    Each reset draws a start state and a goal state 25 low-level steps later on one trajectory of
    ``goal_source``; pairs whose start already satisfies the success predicate are redrawn (up to
    a bound), since they would count as solved without acting. The goal frame is rendered with the
    current render settings, drawn from the goal state (as ``set_state(goal) -> render ->
    restore`` would, without touching the simulation).

    Args:
        shape (str, optional): block shape, one of :data:`SHAPES`. Defaults to ``"T"``.
        image_size (int, optional): side of the square frames in px. Defaults to 64.
        k_p (float, optional): nominal proportional gain of the agent's controller. Defaults to 100.
        k_v (float, optional): nominal velocity gain of the agent's controller. Defaults to 20.
        terminate_on_success (bool, optional): if ``True``, ``terminated = success``; otherwise
            the env never terminates (truncation is left to ``StepCounter``). Defaults to False.
        goal_source (array or callable, optional): held-out trajectories of states, either an
            array ``(N, T, 7)`` with ``T > goal_offset`` or a callable
            ``(env, rng) -> (N, T, 7)`` called at each reset. Defaults to
            :class:`~envs.push_explorer.ExploratoryGoalSource`, which rolls the exploratory pusher
            from a random state under the nominal gains.
        seed (int, optional): seed of the generator that draws start/goal pairs.
        device (torch.device, optional): device of the output tensors. Defaults to ``"cpu"``.
        goal_offset (int, optional): rows between start and goal on a ``goal_source``
            trajectory: 25 for one row per low-level step (the default); 5 for the block-level
            trajectories of ``recipes/collect.py`` (25 low-level steps = 5 blocks of 5).

    Examples:
        >>> env = PushEnv(shape="T", image_size=64, seed=0)
        >>> td = env.reset()
        >>> td["pixels"].shape, td["pixels"].dtype
        (torch.Size([64, 64, 3]), torch.uint8)
        >>> td = env.rand_step(td)
        >>> td["next", "state"].shape
        torch.Size([7])
        >>> env.scale_dynamics("k_v", 2.0)
        >>> env.dynamics_value("k_v")
        40.0
    """

    dynamics_params = ("k_p", "k_v")

    def __init__(
        self,
        shape: str = "T",
        image_size: int = 64,
        k_p: float = K_P,
        k_v: float = K_V,
        terminate_on_success: bool = False,
        goal_source: Union[np.ndarray, Callable, None] = None,
        seed: int | None = None,
        device: torch.device | str = "cpu",
        goal_offset: int = GOAL_OFFSET,
    ):
        super().__init__(device=device, batch_size=torch.Size([]))
        self.goal_offset = int(goal_offset)
        self.block_shape = shape
        self.geometry = BlockGeometry.make(shape)
        self.image_size = int(image_size)
        self.terminate_on_success = terminate_on_success
        self._nominal = {"k_p": float(k_p), "k_v": float(k_v)}
        self._gains = dict(self._nominal)
        self._colors = dict(_COLORS)
        self._color_version = 0
        self._base_layer = None  # walls + anchor at supersampled size, cached per colour version
        self.goal_source = self._check_goal_source(goal_source)
        self._build_space()
        self._goal_state = np.zeros(STATE_DIM)
        self._goal_frame = None
        self._goal_frame_version = -1
        self._set_seed(seed)
        self._make_specs()

    # ---------------------------------------------------------------- construction
    def _check_goal_source(self, goal_source):
        if goal_source is None:
            return ExploratoryGoalSource()
        if callable(goal_source):
            return goal_source
        trajs = np.asarray(goal_source, dtype=np.float64)
        if trajs.ndim != 3 or trajs.shape[-1] != STATE_DIM or trajs.shape[1] <= self.goal_offset:
            raise ValueError(
                f"goal_source must be (N, T, {STATE_DIM}) with T > goal_offset={self.goal_offset}, "
                f"got {trajs.shape}."
            )
        return trajs

    def _build_space(self) -> None:
        space = pymunk.Space()
        space.gravity = (0.0, 0.0)
        space.damping = 0.0
        # Thick collision walls with the inner faces of gym-pusht's 2 px walls at 5 and 506 px:
        # a thin wall lets a block squeezed by the (infinitely strong) kinematic agent tunnel out.
        r = _WALL_COLLISION_RADIUS
        lo, hi = WALL_LO + WALL_RADIUS - r, WALL_HI - WALL_RADIUS + r
        a, b = lo - r, hi + r
        ends = (((lo, a), (lo, b)), ((hi, a), (hi, b)), ((a, lo), (b, lo)), ((a, hi), (b, hi)))
        walls = [pymunk.Segment(space.static_body, p, q, r) for p, q in ends]
        for wall in walls:
            wall.friction = 1.0
        agent = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
        agent_shape = pymunk.Circle(agent, AGENT_RADIUS)
        agent_shape.friction = 1.0
        block = pymunk.Body()
        areas = self.geometry.areas
        block_shapes = []
        for poly, area in zip(self.geometry.polygons, areas):
            piece = pymunk.Poly(block, [tuple(v) for v in poly])
            # pymunk derives the body's mass, moment and centre of gravity from the pieces.
            piece.mass = float(area / areas.sum())
            piece.friction = 1.0
            block_shapes.append(piece)
        space.add(*walls, agent, agent_shape, block, *block_shapes)
        self._space, self._agent = space, agent
        self._block, self._block_shapes = block, block_shapes

    def _make_specs(self) -> None:
        h = self.image_size
        frame = Bounded(0, 255, shape=(h, h, 3), dtype=torch.uint8, device=self.device)
        flag = Categorical(2, shape=(1,), dtype=torch.bool, device=self.device)
        self.observation_spec = Composite(
            pixels=frame,
            goal_pixels=frame.clone(),
            proprio=Unbounded(shape=(4,), dtype=torch.float32, device=self.device),
            goal_proprio=Unbounded(shape=(4,), dtype=torch.float32, device=self.device),
            state=Unbounded(shape=(STATE_DIM,), dtype=torch.float32, device=self.device),
            goal_state=Unbounded(shape=(STATE_DIM,), dtype=torch.float32, device=self.device),
            success=flag.clone(),
            distance=Unbounded(shape=(1,), dtype=torch.float32, device=self.device),
            device=self.device,
        )
        self.action_spec = Bounded(-1.0, 1.0, shape=(FRAMESKIP, 2), device=self.device)
        self.reward_spec = Unbounded(shape=(1,), dtype=torch.float32, device=self.device)
        self.done_spec = Composite(
            done=flag.clone(), terminated=flag.clone(), truncated=flag.clone(), device=self.device
        )

    def _set_seed(self, seed: int | None) -> None:
        self.rng = np.random.default_rng(seed)

    # ---------------------------------------------------------------- hooks (shift transforms)
    def _check_param(self, name: str) -> None:
        if name not in self.dynamics_params:
            raise ValueError(
                f"Unknown dynamics parameter {name!r}; expected {self.dynamics_params}."
            )

    def scale_dynamics(self, name: str, factor: float) -> None:
        """Sets ``name`` to ``factor`` times its nominal value (never compounds)."""
        self._check_param(name)
        self._gains[name] = self._nominal[name] * float(factor)

    def dynamics_value(self, name: str) -> float:
        self._check_param(name)
        return self._gains[name]

    @property
    def render_colors(self) -> dict:
        """Render colours, name -> (r, g, b) in 0-255: ``"agent"``, ``"block"``, ``"anchor"``."""
        return dict(self._colors)

    def set_color(self, name: str, rgb: Sequence[int]) -> None:
        """Changes a render colour; the next rendered frame (goal frame included) uses it."""
        if name not in self._colors:
            raise ValueError(f"Unknown colour {name!r}; expected one of {tuple(self._colors)}.")
        rgb = tuple(int(c) for c in rgb)
        if len(rgb) != 3 or not all(0 <= c <= 255 for c in rgb):
            raise ValueError(f"rgb must be three values in [0, 255], got {rgb}.")
        self._colors[name] = rgb
        self._color_version += 1
        self._base_layer = None

    # ---------------------------------------------------------------- raw access
    def step_low_level(self, action_2d) -> None:
        """Executes one low-level action (10 physics substeps of 0.01 s), without rendering."""
        action = np.clip(np.asarray(action_2d, dtype=np.float64).reshape(2), -1.0, 1.0)
        agent, k_p, k_v = self._agent, self._gains["k_p"], self._gains["k_v"]
        px, py = agent.position
        tx = min(max(px + action[0] * ACTION_SCALE, _TARGET_LO), _TARGET_HI)
        ty = min(max(py + action[1] * ACTION_SCALE, _TARGET_LO), _TARGET_HI)
        for _ in range(SUBSTEPS):
            px, py = agent.position
            vx, vy = agent.velocity
            vx += (k_p * (tx - px) - k_v * vx) * SIM_DT
            vy += (k_p * (ty - py) - k_v * vy) * SIM_DT
            agent.velocity = (vx, vy)
            self._space.step(SIM_DT)

    def get_state(self) -> np.ndarray:
        """(agent x, agent y, block x, block y, block angle in [0, 2π), agent vx, agent vy)."""
        ax, ay = self._agent.position
        vx, vy = self._agent.velocity
        bx, by = self._block.position
        return np.array([ax, ay, bx, by, self._block.angle % (2 * math.pi), vx, vy])

    def set_state(self, state) -> None:
        """Places agent and block at ``state`` (block at rest); inverse of :meth:`get_state`."""
        state = np.asarray(state, dtype=np.float64).reshape(STATE_DIM)
        # A fresh space drops cached contacts and pair order, so what follows depends on the
        # state alone (~0.1 ms).
        self._build_space()
        self._agent.position = (state[0], state[1])
        self._agent.velocity = (state[5], state[6])
        # pymunk turns a body about its centre of gravity: set the angle first, then the origin.
        self._block.angle = state[4]
        self._block.position = (state[2], state[3])
        self._block.velocity = (0.0, 0.0)
        self._block.angular_velocity = 0.0

    def proprio_pixels(self, proprio) -> np.ndarray:
        """Where proprio readings ``(..., 4)`` put the agent in the rendered frame: ``(..., 2)``
        image coordinates ``(column, row)``, the frame spanning ``[0, image_size]``.

        Examples:
            >>> env = PushEnv(image_size=64)
            >>> env.proprio_pixels(np.array([256.0, 128.0, 0.0, 0.0])).tolist()
            [32.0, 16.0]
        """
        return np.asarray(proprio, dtype=np.float64)[..., :2] * (self.image_size / CANVAS)

    def proprio(self) -> np.ndarray:
        """Agent (x, y, vx, vy) in px and px/s."""
        return self.get_state()[[0, 1, 5, 6]]

    def is_success(self, state, goal_state) -> bool:
        return bool(push_success(state, goal_state))

    def random_state(self, rng: np.random.Generator | None = None) -> np.ndarray:
        """A random state as in gym-pusht: agent in [50, 450)², block in [100, 400)², any angle.

        The agent is redrawn until it does not overlap the block.
        """
        rng = self.rng if rng is None else rng
        block = np.array([*rng.uniform(100, 400, 2), rng.uniform(0, 2 * math.pi)])
        polys = self.geometry.world_polygons(block)
        while True:
            agent = rng.uniform(50, 450, 2)
            if all(_disc_clear_of_box(agent, AGENT_RADIUS, p) for p in polys):
                return np.array([*agent, *block, 0.0, 0.0])

    # ---------------------------------------------------------------- rendering
    def _to_canvas(self, xy: np.ndarray) -> np.ndarray:
        # PIL samples pixel centres at integer coordinates.
        return xy * (self.image_size * _SUPERSAMPLE / CANVAS) - 0.5

    def _render_base(self) -> Image.Image:
        if self._base_layer is None:
            size = self.image_size * _SUPERSAMPLE
            img = Image.new("RGB", (size, size), _BACKGROUND)
            draw = ImageDraw.Draw(img)
            lo = self._to_canvas(np.array([WALL_LO - WALL_RADIUS, WALL_LO + WALL_RADIUS]))
            hi = self._to_canvas(np.array([WALL_HI - WALL_RADIUS, WALL_HI + WALL_RADIUS]))
            span = (lo[0], hi[1])
            for a, b in (lo, hi):
                draw.rectangle([span[0], a, span[1], b], fill=_WALL_COLOR)
                draw.rectangle([a, span[0], b, span[1]], fill=_WALL_COLOR)
            for poly in self.geometry.world_polygons(np.array(ANCHOR_POSE)):
                draw.polygon([tuple(v) for v in self._to_canvas(poly)], fill=self._colors["anchor"])
            self._base_layer = img
        return self._base_layer

    def render_frame(self, state=None) -> np.ndarray:
        """Renders the current state, or ``state`` if given, as an ``(H, W, 3)`` uint8 frame.

        Drawing a given state leaves the simulation untouched; it is what
        ``set_state(state) -> render_frame() -> restore`` would give.
        """
        if state is None:
            state = self.get_state()
        state = np.asarray(state, dtype=np.float64)
        img = self._render_base().copy()
        draw = ImageDraw.Draw(img)
        for poly in self.geometry.world_polygons(state[2:5]):
            draw.polygon([tuple(v) for v in self._to_canvas(poly)], fill=self._colors["block"])
        ax, ay = self._to_canvas(state[0:2])
        r = AGENT_RADIUS * self.image_size * _SUPERSAMPLE / CANVAS
        draw.ellipse([ax - r, ay - r, ax + r, ay + r], fill=self._colors["agent"])
        return np.asarray(img.reduce(_SUPERSAMPLE))

    def _goal_pixels(self) -> np.ndarray:
        if self._goal_frame_version != self._color_version:
            self._goal_frame = self.render_frame(self._goal_state)
            self._goal_frame_version = self._color_version
        return self._goal_frame

    # ---------------------------------------------------------------- start / goal
    def sample_start_goal(
        self, rng: np.random.Generator | None = None, max_tries: int = 100
    ) -> tuple[np.ndarray, np.ndarray]:
        """Draws a (start, goal) pair 25 low-level steps apart on a ``goal_source`` trajectory.

        Pairs already solved at the start are redrawn; after ``max_tries`` the last pair is kept.
        """
        rng = self.rng if rng is None else rng
        trajs = None
        for attempt in range(max_tries):
            if trajs is None or (callable(self.goal_source) and attempt % 10 == 0):
                trajs = self._trajectories(rng)
            n = rng.integers(trajs.shape[0])
            t = rng.integers(trajs.shape[1] - self.goal_offset)
            start, goal = trajs[n, t], trajs[n, t + self.goal_offset]
            if not push_success(start, goal):
                return start.copy(), goal.copy()
        logger.warning("No unsolved start/goal pair in %d draws; keeping a solved one.", max_tries)
        return start.copy(), goal.copy()

    def _trajectories(self, rng: np.random.Generator) -> np.ndarray:
        if not callable(self.goal_source):
            return self.goal_source
        return self._check_goal_source(np.asarray(self.goal_source(self, rng)))

    # ---------------------------------------------------------------- EnvBase
    def _observation(self) -> dict:
        state = self.get_state()
        success = self.is_success(state, self._goal_state)
        dev = self.device
        return {
            "pixels": torch.from_numpy(self.render_frame().copy()).to(dev),
            "goal_pixels": torch.from_numpy(self._goal_pixels().copy()).to(dev),
            "proprio": torch.tensor(state[[0, 1, 5, 6]], dtype=torch.float32, device=dev),
            "goal_proprio": torch.tensor(
                self._goal_state[[0, 1, 5, 6]], dtype=torch.float32, device=dev
            ),
            "state": torch.tensor(state, dtype=torch.float32, device=dev),
            "goal_state": torch.tensor(self._goal_state, dtype=torch.float32, device=dev),
            "success": torch.tensor([success], device=dev),
            "distance": torch.tensor(
                [np.linalg.norm(state[2:4] - self._goal_state[2:4])],
                dtype=torch.float32,
                device=dev,
            ),
        }

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        if tensordict is not None and "start_state" in tensordict.keys():
            start = tensordict.get("start_state").detach().cpu().double().numpy()
            goal = tensordict.get("goal_state").detach().cpu().double().numpy()
        else:
            start, goal = self.sample_start_goal()
        self._goal_state = np.asarray(goal, dtype=np.float64).reshape(STATE_DIM)
        self._goal_frame_version = -1
        self.set_state(start)
        return reset_output(self._observation(), self.device)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        return play_block(self, tensordict, self.device)


def _disc_clear_of_box(centre: np.ndarray, radius: float, box: np.ndarray) -> bool:
    """Whether a disc misses a convex polygon given by its (counter)clockwise vertices."""
    edges = np.roll(box, -1, axis=0) - box
    normals = np.stack([edges[:, 1], -edges[:, 0]], axis=1)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    signed = ((centre - box) * normals).sum(1)
    if np.all(signed <= 0) or np.all(signed >= 0):
        return False  # centre inside the polygon
    # Distance from the centre to the polygon's boundary.
    t = np.clip(((centre - box) * edges).sum(1) / (edges**2).sum(1), 0.0, 1.0)
    closest = box + t[:, None] * edges
    return bool(np.linalg.norm(closest - centre, axis=1).min() >= radius)
