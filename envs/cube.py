"""OGBench ``cube-single`` (UR5e + Robotiq gripper, one cube) as a TorchRL env, and its expert.

The simulator is OGBench's own ``CubeEnv`` (package ``ogbench``, imported when an env is built):
its MJCF scene, its 5-d relative end-effector action (x, y, z, yaw, gripper; normalised to
[-1, 1], inverse kinematics to the arm's position servos), control step 0.05 s, and its
64 px ``front_pixels`` camera. What this module adds is the env contract of
``docs/environments.md`` without proprio: one ``step`` is an action block of 5 low-level
actions, ``pixels``/``goal_pixels`` are rendered after the block, ``success`` is the cube within
0.04 m of the goal cube position (OGBench's and LeWorldModel's criterion), and three shift hooks
(paper §IV-B): the arm's position gain, the global light and the camera orientation.

``state`` is the full simulator state ``[qpos (21); qvel (20); ctrl (7)]``: the servos hold their
``ctrl`` targets, so a state without them would not stand still. The cube position is
``state[CUBE_POS]``.

Episodes without given states: OGBench's data-collection reset (random arm pose, cube pose and
target), then the noisy expert (:class:`NoisyCubeExpert`) for a random number of blocks gives the
start, and ``goal_blocks`` more blocks the goal (25 steps later, the LeWorldModel protocol);
pairs whose cube moved less than the success radius are redrawn (they would be won at step 0).

The conditions of the paper's Table IV are registered by :func:`register_cube`, not at import:
``import envs`` stays free of simulators and the Table I/II registry stays as it is.
"""
from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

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

    # as in envs.maze: torchrl may have imported mujoco before MUJOCO_GL was set
    if _gl_context.GLContext is not _EGLContext:
        _gl_context.GLContext = _EGLContext

__all__ = ["CubeEnv", "NoisyCubeExpert", "cube_explorer", "effector_positions", "grasp_features", "register_cube", "CUBE_CONDITIONS"]

ACTION_DIM = 5
NQ, NV, NU = 21, 20, 7
CUBE_QPOS = slice(14, 17)  # the cube's position in qpos, hence in the state [qpos; qvel; ctrl]
CUBE_JOINT = "object_joint_0"
GRIPPER_QPOS = 6  # the gripper's right driver joint, whose position OGBench reads as its opening
TABLE_CENTRE, DM = (0.425, 0.0, 0.0), 10.0  # OGBench's state observation: positions about the table's centre, in dm
GRIPPER_SCALE = 3.0  # ... and the gripper's opening (0-1) times 3
_KINEMATICS: list = []  # (model, data, pinch site) of a scene built once, for effector_positions


def effector_positions(states: np.ndarray) -> np.ndarray:
    """The end effector's (OGBench's pinch site's) position in m ``(..., 3)`` of cube states
    ``(..., 48)``: forward kinematics of their joint positions in a scene of its own (built on
    the first call; each state then costs one kinematics pass, no simulation step)."""
    if not _KINEMATICS:
        from ogbench.manipspace.envs.cube_env import CubeEnv as OGBenchCubeEnv

        og = OGBenchCubeEnv(env_type="single", ob_type="states", mode="data_collection", visualize_info=False)
        og.reset(seed=0)
        _KINEMATICS.extend([og.model, mujoco.MjData(og.model), og._pinch_site_id])
    model, data, site = _KINEMATICS
    flat = np.asarray(states, dtype=np.float64).reshape(-1, np.shape(states)[-1])
    out = np.empty((len(flat), 3))
    for i, state in enumerate(flat):
        data.qpos[:] = state[:NQ]
        mujoco.mj_kinematics(model, data)
        out[i] = data.site_xpos[site]
    return out.reshape(*np.shape(states)[:-1], 3)


def grasp_features(state):
    """Cube states ``(..., 48)`` → what a grasp is made of ``(..., 7)``: the end effector's
    position, the gripper's opening times 3 (0 open, 3 closed) and the cube's position, positions
    in dm about the table's centre, as OGBench's state observation gives them (and as
    ``scripts/diagnostics/cube_probe.py`` reads them from a latent). The target a cube model's
    object token is grounded in (``recipes/pretrain.py --object-target envs.cube:grasp_features``,
    ``object_dims`` 7).

    Examples:
        >>> state = torch.zeros(48)
        >>> state[14:17] = torch.tensor([0.525, 0.0, 0.02])  # the cube 10 cm in front of the centre
        >>> [round(x, 2) for x in grasp_features(state)[3:].tolist()]
        [0.0, 1.0, 0.0, 0.2]
    """
    state = torch.as_tensor(state)
    centre = torch.tensor(TABLE_CENTRE, dtype=torch.float64)
    effector = (torch.from_numpy(effector_positions(state.double().numpy())) - centre) * DM
    opening = (state[..., GRIPPER_QPOS : GRIPPER_QPOS + 1].double() / 0.8).clamp(0, 1) * GRIPPER_SCALE
    cube = (state[..., CUBE_QPOS].double() - centre) * DM
    return torch.cat([effector, opening, cube], -1).float()


def _quat_about(axis: np.ndarray, degrees: float) -> np.ndarray:
    quat = np.zeros(4)
    mujoco.mju_axisAngle2Quat(quat, np.asarray(axis, dtype=np.float64), np.deg2rad(degrees))
    return quat


class NoisyCubeExpert:
    """OGBench's scripted pick-and-place oracle (``CubeMarkovOracle``) plus Gaussian action noise.

    The oracle picks the cube, carries it to OGBench's current target and releases it; when it
    is done a new target is drawn, so a long trajectory keeps moving the cube (OGBench's "play"
    data). Its own randomness (the final arm pose) is redrawn here from ``rng``, so a trajectory
    depends on ``rng`` only.

    Args:
        env (CubeEnv): the env it acts in.
        rng (np.random.Generator): source of the noise and of the oracle's choices.
        noise (float): std of the Gaussian added to each normalised action. Defaults to 0.1.
        feint (float): probability that a pick starts with a feint: the gripper goes down beside
            the cube (4 to 15 cm from it, on the table), closes on nothing and lifts, then the
            oracle picks the cube as usual. The oracle alone closes only on the cube, so a model
            trained on its data alone can learn that closing and lifting raise the cube wherever
            the gripper is; feints show that they do not. Defaults to 0 (no feints, and the
            random draws of the oracle alone).
        wander (float): probability, before each block, that the next ``WANDER_BLOCKS`` blocks are
            CEM's first samples instead of the oracle's: colored noise of exponent
            ``WANDER_BETA`` over their low-level steps, unit variance, clipped to the action
            range (:func:`sandwich_rl.planner.plan_noise`). The oracle's data hold only its own
            purposeful actions; a planner proposes these, and its model must know where they go.
            Defaults to 0.

    Examples:
        >>> env = CubeEnv(image_size=16, seed=0)
        >>> env.set_state(env.sample_random_start(np.random.default_rng(0)))
        >>> expert = NoisyCubeExpert(env, np.random.default_rng(1), feint=1.0)
        >>> expert.feinting, expert.actions().shape
        (True, (5, 5))
    """

    FEINT_RADIUS = (0.04, 0.15)  # m from the cube, in the table's plane
    FEINT_STEPS = {"above": 30, "down": 20, "close": 8, "lift": 12}  # each phase's most low-level steps

    WANDER_BLOCKS, WANDER_BETA = 5, 2.0  # a plan's horizon, and the cube's search's noise

    def __init__(self, env: CubeEnv, rng: np.random.Generator, noise: float = 0.1, feint: float = 0.0,
                 wander: float = 0.0):
        from ogbench.manipspace.oracles.markov.cube_markov import CubeMarkovOracle

        for name, value in (("feint", feint), ("wander", wander)):
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} is a probability in [0, 1], got {value}")
        self.env, self.rng, self.noise, self.feint, self.wander = env, rng, noise, feint, wander
        self.oracle = CubeMarkovOracle(env=env.ogbench_env, min_norm=0.4)
        self._feint: dict | None = None
        self._wander: list[np.ndarray] = []  # the random blocks still to play
        self._restart()

    @property
    def feinting(self) -> bool:
        """Whether the next action belongs to a feint."""
        return self._feint is not None

    def _restart(self) -> None:
        og = self.env.ogbench_env
        self.oracle.reset(None, None)
        # The oracle draws these from numpy's global generator; draw them from ours instead.
        self.oracle._final_pos = self.rng.uniform(*og._arm_sampling_bounds)
        self.oracle._final_yaw = self.rng.uniform(-np.pi, np.pi)
        if self.feint and self.rng.random() < self.feint:
            lo, hi = self.FEINT_RADIUS
            radius, angle = self.rng.uniform(lo, hi), self.rng.uniform(-np.pi, np.pi)
            self._feint = {"offset": radius * np.array([np.cos(angle), np.sin(angle)]), "phase": "above", "steps": 0}

    def _feint_action(self, info: dict) -> np.ndarray | None:
        """The feint's next action, or None once it is over (each phase ends aligned or after its steps)."""
        feint, effector = self._feint, info["proprio/effector_pos"]
        cube = info[f"privileged/block_{info['privileged/target_block']}_pos"]
        decoy = np.array([*(cube[:2] + feint["offset"]), cube[2]])
        target = {"above": decoy + (0, 0, 0.18), "down": decoy, "close": decoy, "lift": decoy + (0, 0, 0.2)}
        reached = {"above": np.linalg.norm(target["above"][:2] - effector[:2]) <= 0.04,
                   "down": np.linalg.norm(decoy - effector) <= 0.02, "close": False,
                   "lift": effector[2] >= decoy[2] + 0.16}
        phase = feint["phase"]
        if reached[phase] or feint["steps"] >= self.FEINT_STEPS[phase]:
            phases = list(self.FEINT_STEPS)
            if phase == phases[-1]:
                self._feint = None
                return None
            phase = phases[phases.index(phase) + 1]
            feint["phase"], feint["steps"] = phase, 0
        feint["steps"] += 1
        action = np.zeros(ACTION_DIM)
        action[:3] = self.oracle.shape_diff(target[phase] - effector) * 5  # the oracle's position gain
        action[4] = 1.0 if phase in ("close", "lift") else -1.0
        return np.clip(action, -1.0, 1.0)

    def act(self) -> np.ndarray:
        """The next low-level action ``(5,)`` for the env's current state."""
        og = self.env.ogbench_env
        if self.oracle.done:
            og.set_new_target(return_info=False)
            self._restart()
        info = og.compute_ob_info()
        action = self._feint_action(info) if self._feint is not None else None
        if action is None:
            action = self.oracle.select_action(None, info)
        return np.clip(action + self.noise * self.rng.standard_normal(ACTION_DIM), -1.0, 1.0)

    def actions(self, env: CubeEnv | None = None) -> np.ndarray:
        """The next action block ``(5, 5)``, planned closed-loop and then undone.

        The oracle reacts at every low-level step, but a block is chosen before it is executed:
        the block is simulated here, recorded, and the simulator state restored bit for bit, so
        executing the returned block reproduces exactly what the oracle did.
        """
        env = env or self.env
        if self.wander and not self._wander and self.rng.random() < self.wander:
            from sandwich_rl.planner import plan_noise

            randn = lambda *size: torch.from_numpy(self.rng.standard_normal(size))  # noqa: E731
            noise = plan_noise(self.WANDER_BETA, 1, self.WANDER_BLOCKS, (env.frameskip, ACTION_DIM), randn)[0]
            self._wander = list(np.clip(noise.numpy(), -1.0, 1.0).astype(np.float32))
        if self._wander:
            return self._wander.pop(0)
        saved = env.save_sim()
        block = np.empty((env.frameskip, ACTION_DIM))
        for i in range(env.frameskip):
            block[i] = self.act()
            env.step_low_level(block[i])
        env.restore_sim(saved)
        return block.astype(np.float32)


def cube_explorer(envs, rng, num_blocks, feint: float = 0.0, wander: float = 0.0):
    """Collection explorer for ``recipes/collect.py``: a random OGBench start and the noisy expert.

    ``feint`` and ``wander`` are :class:`NoisyCubeExpert`'s probabilities of a feint before a
    pick and of CEM-like random blocks before a block (``collect.py --feint``, ``--wander``).
    """
    env = envs[0]
    start = env.sample_random_start(rng)
    expert = NoisyCubeExpert(env, rng, feint=feint, wander=wander)
    return env, start, expert.actions


class CubeEnv(EnvBase):
    """OGBench ``cube-single`` whose step is one block of 5 low-level 5-d actions.

    Keys after reset and under ``"next"`` after a step: ``pixels`` and ``goal_pixels``
    ``(H, W, 3)`` uint8 from the fixed front camera, ``state``/``goal_state`` ``(48,)``, ``success``,
    ``distance`` (cube to goal cube position, m), ``reward``, ``done``/``terminated``/``truncated``.
    No ``proprio``: the DINO-WM model sees images only. The action is ``(5, 5)`` in [-1, 1].

    Shift hooks: ``dynamics_params = ("arm_gain",)`` with :meth:`scale_dynamics` (the six arm
    servos' ``actuator_gainprm[:, 0]`` and ``actuator_biasprm[:, 1]`` times a factor, from their
    nominal values), :meth:`set_light` (diffuse of the global light, nominal 0.7) and
    :meth:`rotate_camera` (yaw about the world z axis and pitch about the camera's x axis, from
    the nominal orientation). None of them compounds.

    Args:
        image_size (int): side of the square frames. Defaults to 64 (the CPU default; the paper
            renders 224).
        terminate_on_success (bool): whether ``terminated`` follows ``success``. Defaults to False.
        seed (int, optional): seed of the start/goal generator.
        goal_blocks (int): expert blocks between start and goal. Defaults to 5 (25 steps).
        max_warmup_blocks (int): the start is the state after 0..this many expert blocks from a
            random OGBench reset. Defaults to 16.
        expert_noise (float): action noise of the expert that draws start/goal pairs.
        context_blocks (int): expert blocks before the start given as context (LeWorldModel's
            protocol plans from the two preceding frames and action blocks). Defaults to 2.
        goal_source (tuple, optional): held-out dataset trajectories ``(states (N, T, 48),
            actions (N, T, 5, 5))`` (row ``t``'s action block leads to row ``t + 1``). Given,
            a start is a random row ``t >= context_blocks`` of a random trajectory, the goal the
            row ``goal_blocks`` later, the context the rows before the start (LeWorldModel's
            protocol); otherwise the noisy expert draws them from a random OGBench reset.
        env_id (str): the OGBench task, ``"cube-single"``.
        render_quality (str): ``"fast"`` (default): no shadow map and no multisampling, ~5x
            faster on this project's GPU-less machines (EGL falls back to a software
            rasteriser: ~60 against ~300 ms per 64 px frame); ``"full"``: OGBench's own settings
            (4096 px shadow map, 4x multisampling). A model must be evaluated at the quality
            its data were collected at.

    Context: ``context_pixels`` ``(C, H, W, 3)`` and ``context_action`` ``(C, 5, 5)`` are the
    ``C = context_blocks`` frames before the start and the blocks the expert executed from them
    (the last one leads to the start); they stay the same for the whole episode, in every step's
    output. :class:`~sandwich_rl.AdaptivePlanningPolicy` seeds its planning history with them.
    A reset with a given ``start_state`` takes ``context_state`` ``(C, 48)`` and
    ``context_action`` too, or, without them, repeats the start frame with zero actions.

    Examples:
        >>> env = CubeEnv(image_size=32, seed=0)
        >>> td = env.reset()
        >>> td["pixels"].shape, td["state"].shape
        (torch.Size([32, 32, 3]), torch.Size([48]))
        >>> env.rand_step(td)["next", "success"].shape
        torch.Size([1])
    """

    frameskip = 5
    success_radius = 0.04
    dynamics_params = ("arm_gain",)
    layout_index = 0  # one scene (the collector records it as the variant)
    camera = "front_pixels"

    def __init__(
        self,
        image_size: int = 64,
        terminate_on_success: bool = False,
        seed: int | None = None,
        goal_blocks: int = 5,
        max_warmup_blocks: int = 16,
        expert_noise: float = 0.1,
        context_blocks: int = 2,
        goal_source: tuple[np.ndarray, np.ndarray] | None = None,
        env_id: str = "cube-single",
        render_quality: str = "fast",
    ):
        if env_id != "cube-single":
            raise ValueError(f"only OGBench 'cube-single' is supported, got {env_id!r}")
        if render_quality not in RENDER_QUALITY:
            raise ValueError(f"render_quality must be one of {sorted(RENDER_QUALITY)}, got {render_quality!r}")
        self.render_quality = render_quality
        if not 0 <= context_blocks <= max_warmup_blocks:
            raise ValueError(f"need 0 <= context_blocks <= max_warmup_blocks, got {context_blocks}, {max_warmup_blocks}")
        self.context_blocks = context_blocks
        if goal_source is not None:
            states, actions = (np.asarray(x, dtype=np.float64) for x in goal_source)
            if states.ndim != 3 or actions.shape[:2] != states.shape[:2] or states.shape[1] <= context_blocks + goal_blocks:
                raise ValueError(f"goal_source must be states (N, T, 48) and actions (N, T, 5, 5) with "
                                 f"T > context_blocks + goal_blocks = {context_blocks + goal_blocks}, got "
                                 f"{states.shape} and {actions.shape}")
            goal_source = (states, actions)
        self.goal_source = goal_source
        self.excluded_starts = 0  # drawn pairs already solved at the start, redrawn (counted per reset)
        from ogbench.manipspace.envs.cube_env import CubeEnv as OGBenchCubeEnv

        super().__init__(batch_size=torch.Size([]))
        self.image_size = image_size
        self.terminate_on_success = terminate_on_success
        self.goal_blocks, self.max_warmup_blocks, self.expert_noise = goal_blocks, max_warmup_blocks, expert_noise
        # visualize_info=False hides the target cube: the goal is given by the goal image only.
        self.ogbench_env = OGBenchCubeEnv(
            env_type="single", ob_type="pixels", width=image_size, height=image_size,
            mode="data_collection", visualize_info=False, terminate_at_goal=False,
        )
        self.ogbench_env.reset(seed=0)  # compiles the scene once; later episodes reuse it
        og, model = self.ogbench_env, self.ogbench_env.model
        if RENDER_QUALITY[render_quality]:
            for field, value in RENDER_QUALITY[render_quality].items():
                setattr(model.vis.quality, field, value)
            # the reset above made OGBench's renderer, which reads these fields when it is made
            og._renderer.close()
            og._initialize_renderer()
        if (model.nq, model.nv, model.nu) != (NQ, NV, NU):
            raise RuntimeError(f"unexpected OGBench cube scene: nq, nv, nu = {model.nq, model.nv, model.nu}")
        self.model, self.data = model, og.data
        self._arm = np.asarray(og._arm_actuator_ids)
        self._light = model.light("global").id
        self._cam = model.camera(self.camera).id
        if model.joint(CUBE_JOINT).qposadr[0] != CUBE_QPOS.start:
            raise RuntimeError(f"unexpected OGBench cube scene: the cube joint is at qpos {model.joint(CUBE_JOINT).qposadr[0]}")
        self.cube_pos = CUBE_QPOS
        self._nominal = {
            "gain": model.actuator_gainprm[self._arm, 0].copy(),
            "bias": model.actuator_biasprm[self._arm, 1].copy(),
            "light_diffuse": model.light_diffuse[self._light].copy(),
            "cam_quat": model.cam_quat[self._cam].copy(),
        }
        self._goal_state = self.get_state()
        self._goal_pixels = torch.zeros(image_size, image_size, 3, dtype=torch.uint8)
        self._context_pixels = torch.zeros(context_blocks, image_size, image_size, 3, dtype=torch.uint8)
        self._context_action = torch.zeros(context_blocks, self.frameskip, ACTION_DIM)
        self._make_specs()
        self._set_seed(seed)

    def _make_specs(self) -> None:
        pixels = Bounded(0, 255, (self.image_size, self.image_size, 3), dtype=torch.uint8)
        state = Unbounded((NQ + NV + NU,), dtype=torch.float32)
        self.observation_spec = Composite(
            pixels=pixels, goal_pixels=pixels.clone(), state=state, goal_state=state.clone(),
            success=Categorical(2, (1,), dtype=torch.bool), distance=Unbounded((1,), dtype=torch.float32),
            context_pixels=Bounded(0, 255, (self.context_blocks, self.image_size, self.image_size, 3), dtype=torch.uint8),
            context_action=Bounded(-1.0, 1.0, (self.context_blocks, self.frameskip, ACTION_DIM), dtype=torch.float32),
            excluded_starts=Unbounded((1,), dtype=torch.int64),
        )
        self.action_spec = Bounded(-1.0, 1.0, (self.frameskip, ACTION_DIM), dtype=torch.float32)
        self.reward_spec = Unbounded((1,), dtype=torch.float32)
        flag = Categorical(2, (1,), dtype=torch.bool)
        self.done_spec = Composite(done=flag, terminated=flag.clone(), truncated=flag.clone())

    # ---- hooks for the shift transforms -------------------------------------------------------
    def scale_dynamics(self, name: str, factor: float) -> None:
        """Sets the arm servos' position gain (``"arm_gain"``) to ``factor`` x nominal."""
        if name not in self.dynamics_params:
            raise ValueError(f"unknown dynamics parameter {name!r}; expected one of {self.dynamics_params}")
        # A position servo is gain * ctrl + bias1 * qpos: scaling both keeps it a servo to ctrl.
        self.model.actuator_gainprm[self._arm, 0] = self._nominal["gain"] * factor
        self.model.actuator_biasprm[self._arm, 1] = self._nominal["bias"] * factor

    def dynamics_value(self, name: str) -> np.ndarray:
        """The arm servos' current position gains ``actuator_gainprm[arm, 0]`` ``(6,)``."""
        if name not in self.dynamics_params:
            raise ValueError(f"unknown dynamics parameter {name!r}; expected one of {self.dynamics_params}")
        return self.model.actuator_gainprm[self._arm, 0].copy()

    def set_light(self, diffuse: float) -> None:
        """Sets the global light's diffuse intensity (all channels; nominal 0.7)."""
        self.model.light_diffuse[self._light] = diffuse

    def rotate_camera(self, yaw_deg: float = 0.0, pitch_deg: float = 0.0) -> None:
        """Orients the front camera ``yaw_deg`` about world z and ``pitch_deg`` about its own x axis,
        from its nominal orientation (``(0, 0)`` restores it)."""
        quat = np.zeros(4)
        mujoco.mju_mulQuat(quat, _quat_about([0, 0, 1], yaw_deg), self._nominal["cam_quat"])
        mujoco.mju_mulQuat(quat, quat, _quat_about([1, 0, 0], pitch_deg))
        self.model.cam_quat[self._cam] = quat
        mujoco.mj_camlight(self.model, self.data)

    # ---- raw access ---------------------------------------------------------------------------
    def step_low_level(self, action) -> None:
        """One 5-d action (OGBench's ``step`` without its render): IK targets, 0.05 s of physics."""
        og = self.ogbench_env
        og.set_control(np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0))
        og.pre_step()
        mujoco.mj_step(self.model, self.data, nstep=og._n_steps)
        mujoco.mj_rnePostConstraint(self.model, self.data)  # contact forces, read by the expert
        og.post_step()

    def get_state(self) -> np.ndarray:
        """``[qpos; qvel; ctrl]`` (48,) as float64."""
        return np.concatenate([self.data.qpos, self.data.qvel, self.data.ctrl])

    def set_state(self, state) -> None:
        """Sets ``[qpos; qvel; ctrl]``; OGBench's target (a mocap body, invisible here) is kept."""
        state = np.asarray(state, dtype=np.float64)
        mocap = self.data.mocap_pos.copy(), self.data.mocap_quat.copy()
        # A full reset clears the solver warm start, so what follows depends on `state` only.
        mujoco.mj_resetData(self.model, self.data)
        self.data.mocap_pos[:], self.data.mocap_quat[:] = mocap
        self.data.qpos[:] = state[:NQ]
        self.data.qvel[:] = state[NQ : NQ + NV]
        self.data.ctrl[:] = state[NQ + NV :]
        mujoco.mj_forward(self.model, self.data)

    def save_sim(self) -> np.ndarray:
        """The complete integration state (warm start included), for :meth:`restore_sim`."""
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        out = np.empty(mujoco.mj_stateSize(self.model, spec))
        mujoco.mj_getState(self.model, self.data, out, spec)
        return out

    def restore_sim(self, saved: np.ndarray) -> None:
        mujoco.mj_setState(self.model, self.data, saved, mujoco.mjtState.mjSTATE_INTEGRATION)
        mujoco.mj_forward(self.model, self.data)

    def render_frame(self) -> np.ndarray:
        """Renders the current state from the front camera: ``(H, W, 3)`` uint8."""
        return self.ogbench_env.render(camera=self.camera).copy()

    def proprio(self) -> np.ndarray:
        """Arm proprio ``(effector x, y, z, yaw, gripper opening)``: recorded, unused by the model."""
        info = self.ogbench_env.compute_ob_info()
        return np.concatenate(
            [info["proprio/effector_pos"], info["proprio/effector_yaw"], info["proprio/gripper_opening"]]
        )

    def is_success(self, state, goal_state) -> bool:
        """Whether the cube lies within 0.04 m of the goal state's cube position."""
        return bool(self._cube_distance(state, goal_state) <= self.success_radius)

    def _cube_distance(self, state, goal_state) -> float:
        return float(np.linalg.norm(np.asarray(state)[self.cube_pos] - np.asarray(goal_state)[self.cube_pos]))

    # ---- start/goal sampling ------------------------------------------------------------------
    def sample_random_start(self, rng: np.random.Generator) -> np.ndarray:
        """OGBench's data-collection reset drawn from ``rng``: random arm pose, cube pose, target."""
        self.ogbench_env.reset(seed=int(rng.integers(2**31)))
        return self.get_state()

    def sample_start_goal(self, rng: np.random.Generator, max_tries: int = 20):
        """A start on an expert trajectory, the state ``goal_blocks`` blocks later, and the context.

        Returns ``(start, goal, context_states (C, 48), context_actions (C, 5, 5))``: the
        ``C = context_blocks`` states before the start and the blocks executed from them. Pairs
        whose start is already within the success radius are redrawn and counted in
        :attr:`excluded_starts`.
        """
        c = self.context_blocks
        self.excluded_starts = 0
        if self.goal_source is not None:
            states, actions = self.goal_source
            for _ in range(max_tries * 50):
                n = int(rng.integers(states.shape[0]))
                t = c + int(rng.integers(states.shape[1] - c - self.goal_blocks))
                start, goal = states[n, t], states[n, t + self.goal_blocks]
                if self._cube_distance(start, goal) > self.success_radius:
                    return start, goal, states[n, t - c : t], actions[n, t - c : t]
                self.excluded_starts += 1
            raise RuntimeError(f"no held-out pair in {max_tries * 50} draws moved the cube by {self.success_radius} m")
        for _ in range(max_tries):
            self.set_state(self.sample_random_start(rng))
            expert = NoisyCubeExpert(self, rng, self.expert_noise)
            warmup = c + int(rng.integers(self.max_warmup_blocks - c + 1))
            states, blocks = [], []
            for block in range(warmup + self.goal_blocks):
                if block == warmup:
                    start = self.get_state()
                states.append(self.get_state())
                blocks.append([])
                for _ in range(self.frameskip):
                    blocks[-1].append(expert.act())
                    self.step_low_level(blocks[-1][-1])
            goal = self.get_state()
            if self._cube_distance(start, goal) > self.success_radius:
                context = (np.stack(states[warmup - c : warmup]).reshape(c, -1),
                           np.asarray(blocks[warmup - c : warmup], dtype=np.float64).reshape(c, self.frameskip, ACTION_DIM))
                return start, goal, *context
            self.excluded_starts += 1
        raise RuntimeError(f"no start/goal pair in {max_tries} tries moved the cube by {self.success_radius} m")

    # ---- EnvBase ------------------------------------------------------------------------------
    def _set_seed(self, seed: int | None) -> None:
        self.rng = np.random.default_rng(seed)

    def _observation(self) -> dict[str, torch.Tensor]:
        state = self.get_state()
        distance = self._cube_distance(state, self._goal_state)
        goal = torch.as_tensor(self._goal_state, dtype=torch.float32)
        return {
            "pixels": torch.from_numpy(self.render_frame()),
            "state": torch.as_tensor(state, dtype=torch.float32),
            "goal_pixels": self._goal_pixels,
            "goal_state": goal,
            "success": torch.tensor([distance <= self.success_radius]),
            "distance": torch.tensor([distance], dtype=torch.float32),
            "context_pixels": self._context_pixels,
            "context_action": self._context_action,
            "excluded_starts": torch.tensor([self.excluded_starts]),
        }

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        if tensordict is not None and "start_state" in tensordict.keys():
            if "goal_state" not in tensordict.keys():
                raise ValueError("a reset with 'start_state' also needs 'goal_state'")
            start = tensordict["start_state"].detach().cpu().double().numpy()
            goal = tensordict["goal_state"].detach().cpu().double().numpy()
            c = self.context_blocks
            if "context_state" in tensordict.keys():
                ctx_states = tensordict["context_state"].detach().cpu().double().numpy().reshape(c, -1)
                ctx_actions = tensordict["context_action"].detach().cpu().double().numpy().reshape(c, self.frameskip, -1)
            else:
                ctx_states, ctx_actions = np.repeat(start[None], c, 0), np.zeros((c, self.frameskip, ACTION_DIM))
            self.excluded_starts = 0
        else:
            start, goal, ctx_states, ctx_actions = self.sample_start_goal(self.rng)
        self._goal_state = np.asarray(goal, dtype=np.float64).copy()
        self.set_state(goal)
        self._goal_pixels = torch.from_numpy(self.render_frame())
        frames = []
        for state in ctx_states:
            self.set_state(state)
            frames.append(torch.from_numpy(self.render_frame()))
        shape = (0, self.image_size, self.image_size, 3)
        self._context_pixels = torch.stack(frames) if frames else torch.zeros(shape, dtype=torch.uint8)
        self._context_action = torch.as_tensor(ctx_actions, dtype=torch.float32).reshape(-1, self.frameskip, ACTION_DIM)
        self.set_state(start)
        return reset_output(self._observation())

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        return play_block(self, tensordict)


# Table IV of the paper (its shifts: paper §IV-B): name -> (kind, shift transform, its arguments)
# model.vis.quality fields per render quality ({}: the scene's own values)
RENDER_QUALITY = {"fast": {"shadowsize": 0, "offsamples": 0}, "full": {}}

CUBE_CONDITIONS = {
    "cube/none": ("none", None, ()),
    "cube/light0.3": ("appearance", "LightShift", (0.3,)),
    "cube/camera10": ("appearance", "CameraShift", (10.0, 10.0)),
    "cube/armgain0.5": ("dynamics", "DynamicsShift", ("arm_gain", 0.5)),
}


def register_cube() -> list[str]:
    """Registers the ``cube`` task and its Table IV conditions (idempotent); returns their names.

    Examples:
        >>> import envs
        >>> register_cube()  # doctest: +SKIP
        ['cube/none', 'cube/light0.3', 'cube/camera10', 'cube/armgain0.5']
    """
    from envs.registry import Condition, ShiftSpec, list_conditions, register_condition  # the task is registered there
    registered = set(list_conditions("all"))  # (get_condition would register a name of known tokens itself)
    for name, (kind, transform, args) in CUBE_CONDITIONS.items():
        spec_kind = "dynamics" if kind == "dynamics" else "appearance"
        shifts = () if transform is None else (ShiftSpec(transform, args, spec_kind),)
        if name not in registered:
            register_condition(Condition(name, "cube", "cube", "IV", "cube", kind, {}, shifts))
    return list(CUBE_CONDITIONS)
