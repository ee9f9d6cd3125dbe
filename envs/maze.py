"""D4RL-style point-mass maze (Medium Maze and PLDM-style Diverse Maze) as a TorchRL env.

The maze is a grid of unit cells; cell ``(row, col)`` is centred at world ``(x, y) = (row, col)``
(the D4RL convention), so ``qpos`` reads directly in cell units. The top-down camera is
orthographic and oriented so that the rendered frame looks like the printed layout: image rows
follow ``x`` (layout rows) and image columns follow ``y`` (layout columns).

The env contract (keys, hooks, seeding) is ``docs/environments.md``; the physics is
:class:`PointMazeEnv`'s, and start/goal pairs are drawn as in AdaJEPA (paper §IV-A: cells at least
3 apart in Medium Maze, a shortest path of 3-5 cells in Diverse Maze).
"""
from __future__ import annotations

import os

# Headless machines have no display: MuJoCo must pick EGL before it is first imported.
os.environ.setdefault("MUJOCO_GL", "egl")

from collections import deque
from typing import Sequence

import mujoco
import numpy as np
import torch
from mujoco.rendering.classic import gl_context as _gl_context
from tensordict import TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from envs._outputs import play_block, reset_output

if os.environ["MUJOCO_GL"] == "egl":
    from mujoco.egl import GLContext as _EGLContext

    # `import torchrl.envs` imports mujoco (torchrl's own MuJoCo envs), which fixes the GL backend
    # from MUJOCO_GL as it was then, usually unset, i.e. GLFW, which needs a display. Renderers
    # look the context class up at construction, so pointing it at EGL makes import order moot.
    if _gl_context.GLContext is not _EGLContext:
        _gl_context.GLContext = _EGLContext

__all__ = [
    "MEDIUM_LAYOUT",
    "DIVERSE_TRAIN_LAYOUTS",
    "DIVERSE_TEST_LAYOUTS",
    "generate_diverse_layout",
    "free_cells",
    "bfs_distances",
    "is_connected",
    "random_exploration_actions",
    "maze_explorer",
    "PointMazeEnv",
]

WALL, FREE = "#", "O"

# D4RL maze2d-medium, rows top to bottom.
MEDIUM_LAYOUT = (
    "########",
    "#OO##OO#",
    "#OO#OOO#",
    "##OOO###",
    "#OO#OOO#",
    "#O#OO#O#",
    "#OOO#OO#",
    "########",
)
assert sum(row.count(FREE) for row in MEDIUM_LAYOUT) == 26, "D4RL medium maze has 26 free cells"

Cell = tuple[int, int]
_NEIGHBOURS_4 = ((-1, 0), (1, 0), (0, -1), (0, 1))


def free_cells(layout: Sequence[str]) -> list[Cell]:
    """Free cells of a layout, in row-major order."""
    return [(r, c) for r, row in enumerate(layout) for c, ch in enumerate(row) if ch == FREE]


def bfs_distances(layout: Sequence[str], start: Cell) -> dict[Cell, int]:
    """Shortest-path distance (4-connected, in cells) from ``start`` to every reachable free cell."""
    dist = {start: 0}
    queue = deque([start])
    while queue:
        r, c = queue.popleft()
        for dr, dc in _NEIGHBOURS_4:
            nxt = (r + dr, c + dc)
            if nxt not in dist and layout[nxt[0]][nxt[1]] == FREE:
                dist[nxt] = dist[(r, c)] + 1
                queue.append(nxt)
    return dist


def is_connected(layout: Sequence[str]) -> bool:
    """Whether every free cell can be reached from every other one."""
    cells = free_cells(layout)
    return bool(cells) and len(bfs_distances(layout, cells[0])) == len(cells)


def generate_diverse_layout(
    seed: int,
    size: int = 8,
    open_prob: float = 0.5,
    open_fraction: tuple[float, float] = (0.53, 0.88),
    max_path_len: int = 12,
) -> tuple[str, ...]:
    """A random connected maze with a fixed outer wall, following PLDM's Diverse Maze recipe.

    The interior ``(size-2)²`` cells are opened with probability ``open_prob``; two passes then wall
    up every open cell with more than 6 open 8-neighbours, which breaks large rooms into corridors.
    Draws are rejected until the interior open fraction lies in ``open_fraction``, all free cells
    are connected and the longest shortest path is at most ``max_path_len`` cells (PLDM keeps it
    under 13, so goals at BFS distance 3-5 exist from most cells).

    Args:
        seed (int): seed of the numpy generator; the same seed always gives the same layout.
        size (int, optional): side of the layout including the outer wall. Defaults to 8.
        open_prob (float, optional): probability that an interior cell starts open. Defaults to 0.5.
        open_fraction (tuple of float, optional): accepted range of the interior open fraction.
        max_path_len (int, optional): longest accepted BFS distance between two free cells.

    Returns:
        the layout as a tuple of ``size`` strings of ``"#"`` (wall) and ``"O"`` (free).

    Examples:
        >>> layout = generate_diverse_layout(0)
        >>> len(layout), is_connected(layout)
        (8, True)
    """
    rng = np.random.default_rng(seed)
    inner = size - 2
    while True:
        grid = rng.random((inner, inner)) < open_prob
        for _ in range(2):
            padded = np.pad(grid, 1)
            open_neighbours = sum(
                padded[1 + dr : 1 + dr + inner, 1 + dc : 1 + dc + inner]
                for dr in (-1, 0, 1)
                for dc in (-1, 0, 1)
                if (dr, dc) != (0, 0)
            )
            grid = grid & (open_neighbours <= 6)
        if not open_fraction[0] <= grid.mean() <= open_fraction[1]:
            continue
        full = np.pad(grid, 1)
        layout = tuple("".join(FREE if v else WALL for v in row) for row in full)
        if not is_connected(layout):
            continue
        cells = free_cells(layout)
        diameter = max(max(bfs_distances(layout, cell).values()) for cell in cells)
        if diameter <= max_path_len:
            return layout


def _diverse_split(seeds: range, count: int, exclude: Sequence[tuple[str, ...]]) -> tuple:
    layouts: list[tuple[str, ...]] = []
    for seed in seeds:
        layout = generate_diverse_layout(seed)
        if layout not in layouts and layout not in exclude:
            layouts.append(layout)
        if len(layouts) == count:
            return tuple(layouts)
    raise RuntimeError(f"only {len(layouts)} distinct layouts in {seeds}")


# Fixed split: training layouts from seeds 0.., held-out test layouts from seeds 10_000.., never
# equal to a training layout (checked here, so a generator change cannot leak a test layout).
DIVERSE_TRAIN_LAYOUTS = _diverse_split(range(0, 1000), 20, exclude=())
DIVERSE_TEST_LAYOUTS = _diverse_split(range(10_000, 11_000), 5, exclude=DIVERSE_TRAIN_LAYOUTS)


def random_exploration_actions(
    rng: np.random.Generator, num_blocks: int, momentum: float = 0.5, noise: float = 0.1
) -> np.ndarray:
    """Smooth random action blocks for offline data collection (PLDM-style exploration).

    Every block draws a direction uniformly in the unit disk (as PLDM's ``sample_vector``) and
    blends it with the previous block's action, so trajectories turn gradually instead of
    jittering in place; each of the 5 low-level actions adds small Gaussian noise.

    Args:
        rng (np.random.Generator): source of randomness.
        num_blocks (int): number of action blocks.
        momentum (float, optional): weight of the previous block's action. Defaults to 0.5.
        noise (float, optional): std of the per-low-level-step noise. Defaults to 0.1.

    Returns:
        float32 array of shape ``(num_blocks, 5, 2)`` in ``[-1, 1]``.

    Examples:
        >>> actions = random_exploration_actions(np.random.default_rng(0), 20)
        >>> actions.shape, bool(np.abs(actions).max() <= 1)
        ((20, 5, 2), True)
    """
    actions = np.empty((num_blocks, PointMazeEnv.frameskip, 2), dtype=np.float32)
    previous = np.zeros(2)
    for k in range(num_blocks):
        angle = rng.uniform(0, 2 * np.pi)
        # sqrt of a uniform radius makes the draw uniform over the disk's area
        radius = np.sqrt(rng.uniform())
        direction = radius * np.array([np.cos(angle), np.sin(angle)])
        previous = momentum * previous + (1 - momentum) * direction
        block = previous + noise * rng.standard_normal((PointMazeEnv.frameskip, 2))
        actions[k] = np.clip(block, -1.0, 1.0)
    return actions


def _maze_xml(layout: Sequence[str], image_size: int, agent_render_radius: float) -> str:
    n_rows, n_cols = len(layout), len(layout[0])
    cx, cy = (n_rows - 1) / 2, (n_cols - 1) / 2
    walls = "\n".join(
        f'    <geom name="wall_{r}_{c}" type="box" pos="{r} {c} 0" size="0.5 0.5 0.2" '
        'contype="1" conaffinity="1"/>'
        for r, row in enumerate(layout)
        for c, ch in enumerate(row)
        if ch == WALL
    )
    # Floor: visual only (contype/conaffinity 0): z is not a degree of freedom, so a floor contact
    # would only cost collision checks. Orthographic camera: fovy is the visible extent in metres.
    # The agent collides as the 0.1 sphere (group 3, not drawn) but is drawn as a massless flat disk
    # above the walls: a 0.1 sphere is 1.6 px wide in a 64 px frame, too faint for a pixel encoder.
    return f"""
<mujoco model="point_maze">
  <compiler angle="radian" inertiafromgeom="true"/>
  <option timestep="0.01" integrator="Euler"/>
  <visual>
    <global offwidth="{image_size}" offheight="{image_size}"/>
    <quality shadowsize="0"/>
    <headlight ambient="0.5 0.5 0.5" diffuse="0.5 0.5 0.5" specular="0 0 0"/>
  </visual>
  <default>
    <joint damping="1" limited="false"/>
    <geom density="1000" condim="1" friction="0.5 0.1 0.1" margin="0.002"/>
  </default>
  <worldbody>
    <geom name="floor" type="plane" pos="{cx} {cy} -0.1" size="{n_rows / 2} {n_cols / 2} 0.1"
          contype="0" conaffinity="0"/>
{walls}
    <camera name="top" mode="fixed" pos="{cx} {cy} 5" xyaxes="0 1 0 -1 0 0"
            projection="orthographic" fovy="{max(n_rows, n_cols)}"/>
    <body name="agent" pos="0 0 0">
      <joint name="x" type="slide" axis="1 0 0"/>
      <joint name="y" type="slide" axis="0 1 0"/>
      <geom name="agent" type="sphere" size="0.1" contype="2" conaffinity="1" group="3"/>
      <geom name="agent_marker" type="cylinder" size="{agent_render_radius} 0.01" pos="0 0 0.25"
            contype="0" conaffinity="0" mass="0"/>
    </body>
  </worldbody>
  <actuator>
    <motor joint="x" gear="100" ctrllimited="true" ctrlrange="-1 1"/>
    <motor joint="y" gear="100" ctrllimited="true" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
"""


class _CompiledMaze:
    """One compiled layout: its model, data and renderer (recompiling costs ~10 ms and a GL context)."""

    def __init__(self, layout: Sequence[str], image_size: int, agent_render_radius: float):
        self.model = mujoco.MjModel.from_xml_string(_maze_xml(layout, image_size, agent_render_radius))
        self.data = mujoco.MjData(self.model)
        self.renderer = mujoco.Renderer(self.model, image_size, image_size)
        # Flat, shadow-free frames: cheaper with software EGL and no soft edges around the agent.
        for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION,
                     mujoco.mjtRndFlag.mjRND_SKYBOX):
            self.renderer.scene.flags[flag] = False
        self.agent_body = self.model.body("agent").id
        self.agent_geom = self.model.geom("agent").id
        self.marker_geom = self.model.geom("agent_marker").id
        self.floor_geom = self.model.geom("floor").id
        self.wall_geoms = np.array(
            [g for g in range(self.model.ngeom) if self.model.geom(g).name.startswith("wall_")]
        )
        cells = free_cells(layout)
        self.free_cells = cells
        self.bfs = {cell: bfs_distances(layout, cell) for cell in cells}
        mujoco.mj_forward(self.model, self.data)


class PointMazeEnv(EnvBase):
    """D4RL-style point-mass maze whose step is one action block of 5 low-level actions.

    Physics (AdaJEPA's maze, paper §IV-A): timestep 0.01, Euler, 5 MuJoCo frames per low-level step, joint damping 1,
    geom density 1000, motor gear 100, controls in ``[-1, 1]``, velocity clipped to ±5 after
    every low-level step. One frame is rendered at the end of each block.

    Episodes: ``"medium"`` draws start and goal cells at Euclidean distance ≥ 3 with jitter ±0.25
    and a start velocity uniform in ±5.226; ``"diverse_train"``/``"diverse_test"`` draw a layout
    from :data:`DIVERSE_TRAIN_LAYOUTS`/:data:`DIVERSE_TEST_LAYOUTS`, then a goal cell at BFS
    distance 3-5 from the start cell, jitter ±0.1 and zero velocity. Passing ``"start_state"`` and
    ``"goal_state"`` (and, for Diverse, an optional ``"layout_index"``) in the reset tensordict
    resets to those states instead.

    Args:
        layout (str, optional): ``"medium"``, ``"diverse_train"`` or ``"diverse_test"``.
            Defaults to ``"medium"``.
        image_size (int, optional): side of the square frames. Defaults to 64.
        terminate_on_success (bool, optional): whether ``terminated`` follows ``success``.
            Defaults to ``False`` (truncation is left to :class:`~torchrl.envs.StepCounter`).
        seed (int, optional): seed of the start/goal generator. Defaults to ``None`` (fresh entropy).
        agent_render_radius (float, optional): radius of the drawn agent disk; the physics sphere
            is always 0.1. Defaults to 0.2 (3 px at 64 px).

    Examples:
        >>> env = PointMazeEnv("medium", image_size=64, seed=0)
        >>> td = env.reset()
        >>> td["pixels"].shape, td["goal_pixels"].dtype
        (torch.Size([64, 64, 3]), torch.uint8)
        >>> td = env.rand_step(td)
        >>> td["next", "proprio"].shape
        torch.Size([4])
    """

    frameskip = 5
    frames_per_step = 5
    velocity_limit = 5.0
    success_radius = 0.5
    dynamics_params = ("damping", "density")
    _layout_sets = {
        "medium": (MEDIUM_LAYOUT,),
        "diverse_train": DIVERSE_TRAIN_LAYOUTS,
        "diverse_test": DIVERSE_TEST_LAYOUTS,
    }

    def __init__(
        self,
        layout: str = "medium",
        image_size: int = 64,
        terminate_on_success: bool = False,
        seed: int | None = None,
        agent_render_radius: float = 0.2,
    ):
        if layout not in self._layout_sets:
            raise ValueError(f"layout must be one of {sorted(self._layout_sets)}, got {layout!r}")
        super().__init__(batch_size=torch.Size([]))
        self.layout_name = layout
        self.layouts = self._layout_sets[layout]
        self.image_size = image_size
        self.agent_render_radius = agent_render_radius
        self.terminate_on_success = terminate_on_success
        if layout == "medium":
            self.start_jitter, self.start_speed, self.min_goal_distance = 0.25, 5.226, 3.0
        else:
            self.start_jitter, self.start_speed, self.goal_bfs_range = 0.1, 0.0, (3, 5)
        self.render_colors = {
            "floor": (235, 235, 235),
            "wall": (40, 60, 140),
            "agent": (240, 170, 0),
        }
        first = _CompiledMaze(self.layouts[0], image_size, agent_render_radius)
        self._compiled: dict[int, _CompiledMaze] = {0: first}
        # Nominal values are read once from a fresh compile, so scaling never compounds.
        self._nominal = {
            "damping": first.model.dof_damping.copy(),
            "mass": float(first.model.body_mass[first.agent_body]),
            "inertia": first.model.body_inertia[first.agent_body].copy(),
        }
        self._dynamics_factor = {name: 1.0 for name in self.dynamics_params}
        self._activate(0)
        self._goal_state = np.zeros(4)
        self._goal_pixels = torch.zeros(image_size, image_size, 3, dtype=torch.uint8)
        self._make_specs()
        self._set_seed(seed)

    def _make_specs(self) -> None:
        pixels = Bounded(0, 255, (self.image_size, self.image_size, 3), dtype=torch.uint8)
        vec = Unbounded((4,), dtype=torch.float32)
        self.observation_spec = Composite(
            pixels=pixels,
            proprio=vec,
            goal_pixels=pixels.clone(),
            goal_proprio=vec.clone(),
            state=vec.clone(),
            goal_state=vec.clone(),
            success=Categorical(2, (1,), dtype=torch.bool),
            distance=Unbounded((1,), dtype=torch.float32),
        )
        self.action_spec = Bounded(-1.0, 1.0, (self.frameskip, 2), dtype=torch.float32)
        self.reward_spec = Unbounded((1,), dtype=torch.float32)
        flag = Categorical(2, (1,), dtype=torch.bool)
        self.done_spec = Composite(done=flag, terminated=flag.clone(), truncated=flag.clone())

    # ---- layouts -------------------------------------------------------------------------------
    def _activate(self, index: int) -> None:
        if index not in self._compiled:
            self._compiled[index] = _CompiledMaze(
                self.layouts[index], self.image_size, self.agent_render_radius
            )
        self.layout_index = index
        self._maze = self._compiled[index]
        self._apply_settings()

    def set_layout(self, index: int) -> None:
        """Makes layout ``index`` of :attr:`layouts` the current one (state is reset to zeros)."""
        self._activate(index)
        mujoco.mj_resetData(self._maze.model, self._maze.data)

    def _apply_settings(self) -> None:
        self._apply_dynamics()
        self._apply_colors()

    def _apply_dynamics(self) -> None:
        # Every compiled layout shares the current shift, whichever layout the episode draws.
        model, maze = self._maze.model, self._maze
        model.dof_damping[:] = self._nominal["damping"] * self._dynamics_factor["damping"]
        # For a body made of one sphere, mass and inertia are linear in density: scaling them
        # by k is exactly what recompiling the MJCF with density x k gives.
        k = self._dynamics_factor["density"]
        model.body_mass[maze.agent_body] = self._nominal["mass"] * k
        model.body_inertia[maze.agent_body] = self._nominal["inertia"] * k
        # MuJoCo derives the joint-space inertia constants (dof_M0, body_subtreemass, ...) at
        # compile time; without mj_setConst a new mass would not change the motion. It uses
        # `data` as scratch, so it runs only here, before a reset sets the state.
        mujoco.mj_setConst(model, maze.data)

    def _apply_colors(self) -> None:
        model, maze = self._maze.model, self._maze
        rgba = {name: np.append(np.asarray(rgb) / 255.0, 1.0) for name, rgb in self.render_colors.items()}
        model.geom_rgba[maze.floor_geom] = rgba["floor"]
        model.geom_rgba[maze.wall_geoms] = rgba["wall"]
        model.geom_rgba[maze.marker_geom] = rgba["agent"]

    # ---- hooks for the shift transforms -------------------------------------------------------
    def scale_dynamics(self, name: str, factor: float) -> None:
        """Sets ``name`` (``"damping"`` or ``"density"``) to ``factor`` times its nominal value."""
        if name not in self.dynamics_params:
            raise ValueError(f"unknown dynamics parameter {name!r}; expected one of {self.dynamics_params}")
        self._dynamics_factor[name] = float(factor)
        self._apply_dynamics()

    def dynamics_value(self, name: str) -> np.ndarray | float:
        """Current joint damping (per dof) or agent density (kg/m³, from its mass)."""
        model = self._maze.model
        if name == "damping":
            return model.dof_damping.copy()
        if name == "density":
            radius = model.geom_size[self._maze.agent_geom, 0]
            return float(model.body_mass[self._maze.agent_body] / (4 / 3 * np.pi * radius**3))
        raise ValueError(f"unknown dynamics parameter {name!r}; expected one of {self.dynamics_params}")

    def set_color(self, name: str, rgb: Sequence[int]) -> None:
        """Recolours ``"agent"``, ``"wall"`` or ``"floor"`` from the next rendered frame on."""
        if name not in self.render_colors:
            raise ValueError(f"unknown colour {name!r}; expected one of {tuple(self.render_colors)}")
        self.render_colors[name] = tuple(int(v) for v in rgb)
        self._apply_colors()

    # ---- raw access ---------------------------------------------------------------------------
    def step_low_level(self, action_2d) -> None:
        """Executes one low-level 2-d action (5 MuJoCo frames, then velocity clipping); no render."""
        model, data = self._maze.model, self._maze.data
        data.ctrl[:] = np.clip(np.asarray(action_2d, dtype=np.float64), -1.0, 1.0)
        mujoco.mj_step(model, data, nstep=self.frames_per_step)
        np.clip(data.qvel, -self.velocity_limit, self.velocity_limit, out=data.qvel)

    def get_state(self) -> np.ndarray:
        """The simulator state ``(qpos x, qpos y, qvel x, qvel y)`` as float64."""
        return np.concatenate([self._maze.data.qpos, self._maze.data.qvel])

    def set_state(self, state) -> None:
        """Sets ``(qpos, qvel)`` on the current layout."""
        state = np.asarray(state, dtype=np.float64)
        model, data = self._maze.model, self._maze.data
        # A full reset also clears the solver warm start, so what follows depends on `state` only
        # (a resumed data collection must reproduce an uninterrupted one bit for bit).
        mujoco.mj_resetData(model, data)
        data.qpos[:] = state[:2]
        data.qvel[:] = state[2:4]
        mujoco.mj_forward(model, data)

    def render_frame(self) -> np.ndarray:
        """Renders the current state from the top camera: ``(H, W, 3)`` uint8."""
        self._maze.renderer.update_scene(self._maze.data, camera="top")
        return self._maze.renderer.render()

    def proprio_pixels(self, proprio) -> np.ndarray:
        """Where proprio readings ``(..., 4)`` put the agent in the rendered frame: ``(..., 2)``
        image coordinates ``(column, row)``, the frame spanning ``[0, image_size]`` (pixel ``(i, j)``
        has its centre at ``(j + 0.5, i + 0.5)``), through the top camera's orthographic projection.

        Examples:
            >>> env = PointMazeEnv("medium", image_size=64)
            >>> env.proprio_pixels(np.array([3.5, 3.5, 0.0, 0.0])).round(1).tolist()  # the maze's centre
            [32.0, 32.0]
        """
        maze = self._maze
        camera = maze.model.camera("top").id
        position = np.zeros(np.shape(proprio)[:-1] + (3,))
        position[..., :2] = np.asarray(proprio, dtype=np.float64)[..., :2]
        rotation = maze.data.cam_xmat[camera].reshape(3, 3)  # columns: the camera's axes in the world
        local = (position - maze.data.cam_xpos[camera]) @ rotation  # camera frame; it looks along -z
        extent = float(maze.model.cam_fovy[camera])  # orthographic: the visible height in metres
        column = (local[..., 0] / extent + 0.5) * self.image_size
        row = (0.5 - local[..., 1] / extent) * self.image_size
        return np.stack([column, row], -1)

    def proprio(self) -> np.ndarray:
        """``(qpos x, qpos y, qvel x, qvel y)``: for the point mass proprio is the full state."""
        return self.get_state()

    def is_success(self, state, goal_state) -> bool:
        """Whether the agent lies within 0.5 of the goal position."""
        return bool(np.linalg.norm(np.asarray(goal_state)[:2] - np.asarray(state)[:2]) < self.success_radius)

    # ---- start/goal sampling ------------------------------------------------------------------
    def _jittered(self, cell: Cell, rng: np.random.Generator, speed: float) -> np.ndarray:
        pos = np.asarray(cell, dtype=np.float64) + rng.uniform(-self.start_jitter, self.start_jitter, 2)
        vel = rng.uniform(-speed, speed, 2) if speed > 0 else np.zeros(2)
        return np.concatenate([pos, vel])

    def sample_random_start(self, rng: np.random.Generator) -> np.ndarray:
        """A start state for data collection: uniform over free cells, with the episode jitter/speed.

        On Diverse envs a layout is first drawn uniformly from :attr:`layouts` and made current.
        """
        if len(self.layouts) > 1:
            self.set_layout(int(rng.integers(len(self.layouts))))
        cells = self._maze.free_cells
        return self._jittered(cells[rng.integers(len(cells))], rng, self.start_speed)

    def sample_start_goal(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Draws a layout (Diverse) and an evaluation start/goal pair from it."""
        if len(self.layouts) > 1:
            self.set_layout(int(rng.integers(len(self.layouts))))
        maze = self._maze
        cells = maze.free_cells
        if self.layout_name == "medium":
            pairs = [(a, b) for a in cells for b in cells
                     if np.hypot(a[0] - b[0], a[1] - b[1]) >= self.min_goal_distance]
        else:
            low, high = self.goal_bfs_range
            pairs = [(a, b) for a in cells for b, d in maze.bfs[a].items() if low <= d <= high]
        # Uniform start cell first, then a uniform valid goal for it (as the spec words it).
        starts = sorted({a for a, _ in pairs})
        start = starts[rng.integers(len(starts))]
        goals = [b for a, b in pairs if a == start]
        goal = goals[rng.integers(len(goals))]
        return self._jittered(start, rng, self.start_speed), self._jittered(goal, rng, 0.0)

    # ---- EnvBase ------------------------------------------------------------------------------
    def _set_seed(self, seed: int | None) -> None:
        self.rng = np.random.default_rng(seed)

    def _observation(self) -> dict[str, torch.Tensor]:
        state = self.get_state()
        distance = float(np.linalg.norm(self._goal_state[:2] - state[:2]))
        state_t = torch.as_tensor(state, dtype=torch.float32)
        success = distance < self.success_radius
        return {
            "pixels": torch.from_numpy(self.render_frame()),
            "proprio": state_t,
            "state": state_t.clone(),
            "goal_pixels": self._goal_pixels,
            "goal_proprio": torch.as_tensor(self._goal_state, dtype=torch.float32),
            "goal_state": torch.as_tensor(self._goal_state, dtype=torch.float32),
            "success": torch.tensor([success]),
            "distance": torch.tensor([distance], dtype=torch.float32),
        }

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        given = tensordict is not None and "start_state" in tensordict.keys()
        if given:
            if "goal_state" not in tensordict.keys():
                raise ValueError("a reset with 'start_state' also needs 'goal_state'")
            if "layout_index" in tensordict.keys():
                self.set_layout(int(tensordict["layout_index"]))
            start = tensordict["start_state"].detach().cpu().double().numpy()
            goal = tensordict["goal_state"].detach().cpu().double().numpy()
        else:
            start, goal = self.sample_start_goal(self.rng)
        self._goal_state = goal.copy()
        # The goal frame is the real render of the goal state, so every render setting applies.
        self.set_state(goal)
        self._goal_pixels = torch.from_numpy(self.render_frame())
        self.set_state(start)
        return reset_output(self._observation())

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        return play_block(self, tensordict)


def maze_explorer(envs, rng, num_blocks):
    """PLDM-style maze exploration: a random start on a random layout, smooth random blocks.

    The collection explorer of the maze tasks (``recipes/collect.py``): ``explorer(envs, rng,
    num_blocks) -> (env, start_state, next_block)``, ``next_block(env)`` called once per block."""
    env = envs[0]
    blocks = iter(random_exploration_actions(rng, num_blocks))
    return env, env.sample_random_start(rng), lambda env: next(blocks)
