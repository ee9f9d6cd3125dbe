"""The benchmark's evaluation protocol: cells of (condition, arm, seed) episodes (paper §IV-A).

One *cell* loads the condition's checkpoint (``CHECKPOINTS/<model>``), builds the arm, the
planner (with the task's planning cost, ``envs.get_task(task).planning``) and the adapter once, and plays
its episodes with :func:`sandwich_rl.evaluation.run_episode`, from the start/goal pairs of the
held-out trajectories shipped beside a push or cube checkpoint (:func:`goal_source`, the task's). Episode
``e`` of seed ``s`` seeds the environment and the planner noise with
:func:`~sandwich_rl.evaluation.episode_seed`, so every arm sees the same pairs and noise.

This is the part of evaluation that knows the benchmark; ``sandwich_rl`` plays any env.
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch
from torchrl.envs import InitTracker

from envs.push import SHAPES
from envs.push_explorer import DEFAULT_PUSH_SPEED, ExploratoryGoalSource
from envs.registry import Condition, get_condition, get_task, list_tasks, make_env, resolve
from sandwich_rl.arms import make_arm
from sandwich_rl.batched import can_batch, play_episodes
from sandwich_rl.data import collect_config, trajectory_arrays
from sandwich_rl.evaluation import (EvalSettings, RecordStore, build_policy, code_version, episode_seed,
                                    run_episode)
from sandwich_rl.hardware import describe
from sandwich_rl.offline import load_arm_parameters
from sandwich_rl.world_model import JEPAWorldModel

__all__ = ["GOAL_TRAJECTORIES", "cube_goals", "episode_pairs", "goal_push_speed", "goal_source", "push_goals", "run_cell",
           "save_goal_trajectories", "scored", "success_tests", "video_path"]

log = logging.getLogger(__name__)

GOAL_TRAJECTORIES = "goal_trajectories.npz"  # held-out trajectories shipped beside a push or cube checkpoint


def _reached(test: str, states, goal_state) -> bool:
    """Whether the ``"module:function"`` ``test`` holds at any state after the first (sticky)."""
    after = np.asarray(states, np.float64)[1:]
    return bool(np.any(resolve(test)(after, np.asarray(goal_state, np.float64))))


def success_tests(task: str, states, goal_state) -> dict[str, bool]:
    """The task's other success tests (``Task.success_tests``) on an episode's states after each
    block (``states[1:]`` of a record), each sticky as the benchmark's own: reached once counts.

    Examples:
        >>> goal = [0, 0, 100, 100, 0, 0, 0]
        >>> success_tests("pusht", [goal, [300, 0, 100, 100, 0, 0, 0]], goal)  # block there, agent not
        {'block': True}
        >>> success_tests("medium_maze", [[0.0] * 4, [1.0] * 4], [1.0] * 4)
        {}
    """
    return {name: _reached(fn, states, goal_state) for name, fn in get_task(task).success_tests.items()}


def scored(record: dict) -> dict:
    """A record with its task's current success tests: the benchmark's as ``success``, the others
    in ``success_tests``.

    Push records written while the benchmark's test was the block-only one (they have no
    ``success_tests``) held that test as ``success``: it moves to ``success_tests["block"]``, and
    ``success`` becomes AdaJEPA's joint agent + block test scored on the recorded states, marked
    ``success_rescored``. Those episodes stopped at their first block-only success, so the
    rescored rate is a lower bound of what the episodes would have reached. Other records are
    returned as they are.

    Examples:
        >>> goal = [0, 0, 100, 100, 0, 0, 0]
        >>> old = {"condition": "pusht/none", "success": True, "goal_state": goal,
        ...        "states": [goal, [300, 0, 100, 100, 0, 0, 0]]}
        >>> r = scored(old)
        >>> r["success"], r["success_tests"], r["success_rescored"]
        (False, {'block': True}, True)
    """
    task = get_task(get_condition(record["condition"]).task)
    if not task.success or "success_tests" in record or "states" not in record:
        return record
    now = _reached(task.success, record["states"], record["goal_state"])
    return {**record, "success": now, "success_tests": {"block": bool(record["success"])}, "success_rescored": True}


def save_goal_trajectories(heldout, path: Path, push_speed=None) -> None:
    """Held-out trajectories beside the checkpoint: the push and cube tasks draw start/goal pairs
    from them (goal 5 rows = 25 low-level steps after the start; the cube's context, the rows and
    action blocks before the start), so evaluation needs no data set. ``push_speed``, the speed
    range the push trajectories were collected at, is stored with them: evaluation generates
    pairs at that speed for a shape they do not hold (:func:`push_goals`)."""
    trajs = trajectory_arrays(heldout, ["state", "action", "layout"])
    states, actions, shape = trajs["state"], trajs["action"], trajs["layout"][:, 0]
    extra = {} if push_speed is None else {"push_speed": np.asarray(push_speed, dtype=np.float64)}
    np.savez_compressed(path, states=states, actions=actions, shape=shape, goal_offset=np.int64(5), **extra)


def goal_push_speed(goal_dir) -> tuple[float, float] | None:
    """The push speed the trajectories of ``goal_dir`` were collected at (None: not a buffer of a
    task on the push simulator).

    Examples:
        >>> goal_push_speed("no/such/buffer") is None
        True
    """
    config = collect_config(goal_dir)
    task = config.get("task")
    if task not in list_tasks() or get_task(task).simulator != "push":
        return None
    return tuple(config.get("push_speed") or DEFAULT_PUSH_SPEED)


def _goal_file(checkpoint: Path):
    file = Path(checkpoint) / GOAL_TRAJECTORIES
    if not file.is_file():
        log.warning("%s not found: start/goal pairs come from the env's own exploratory generator", file)
        return None
    return np.load(file)


def push_goals(condition, checkpoint: Path) -> dict:
    """Push tasks' start/goal pairs: the held-out trajectories of the condition's shape shipped
    with the checkpoint; for a shape unseen in training, the env's own pushes at their speed."""
    data = _goal_file(checkpoint)
    if data is None:
        return {}
    shape = condition.base_kwargs.get("shape", "T")
    states = data["states"][data["shape"] == SHAPES.index(shape)]
    if len(states):
        return {"goal_source": states, "goal_offset": int(data["goal_offset"])}
    # A shape unseen in training: the env generates its own trajectories, at the push speed of the
    # held-out ones, so its pairs are as far apart as the seen shapes'.
    if "push_speed" not in data:
        log.warning("%s does not say the speed of its pushes: %s pairs come from pushes at the "
                    "generator's default speed", checkpoint, condition.name)
        return {}
    return {"goal_source": ExploratoryGoalSource(push_speed=tuple(data["push_speed"]))}


def cube_goals(condition, checkpoint: Path) -> dict:
    """Cube start/goal pairs: the held-out expert trajectories (states and actions) shipped with the checkpoint."""
    data = _goal_file(checkpoint)
    return {} if data is None else {"goal_source": (data["states"], data["actions"])}


def goal_source(condition, checkpoint: Path) -> dict:
    """The env keyword arguments giving a condition its start/goal pairs (its task's
    ``goal_source``; none: the env draws its own)."""
    source = get_task(condition.task).goal_source
    return {} if source is None else resolve(source)(condition, checkpoint)


def episode_pairs(condition: Condition | str, checkpoints: str | Path, seed: int, episodes: int,
                  image_size: int | None = None) -> list[dict]:
    """The start/goal pairs episodes ``0 … episodes - 1`` of ``seed`` are played from, without
    playing them: each episode's env seeded as :func:`run_cell` seeds it (``episode_seed``, the
    goal source beside ``checkpoints/<model>``) and reset once. Every arm of a grid starts its
    episode ``e`` from pair ``e``, so a state reference or a planner study can replay as many
    pairs as it needs before any pixel model has played them.

    Returns records ``{condition, arm: "pairs", seed, episode, start_state, goal_state}`` (and
    ``excluded_starts`` where the env redraws starts already at their goal), the fields the
    diagnostics' ``--pairs`` read. ``image_size`` defaults to the checkpoint's (it only sizes the
    frames the reset renders).

    Examples:
        >>> pairs = episode_pairs("pusht/none", "checkpoints", seed=0, episodes=2)
        >>> [p["episode"] for p in pairs], len(pairs[0]["start_state"])
        ([0, 1], 7)
    """
    if isinstance(condition, str):
        condition = get_condition(condition)
    ckpt = Path(checkpoints) / condition.model
    if image_size is None:
        image_size = JEPAWorldModel.read_config(ckpt).image_size
    env = make_env(condition, image_size=image_size, **goal_source(condition, ckpt))
    pairs = []
    try:
        for episode in range(episodes):
            env.set_seed(episode_seed(seed, episode))  # the env's seed alone draws the pair, as batched play seeds it
            td = env.reset()
            pair = {"condition": condition.name, "arm": "pairs", "seed": seed, "episode": episode,
                    "start_state": td["state"].tolist(), "goal_state": td["goal_state"].tolist()}
            if "excluded_starts" in td.keys():
                pair["excluded_starts"] = int(td["excluded_starts"])
            pairs.append(pair)
    finally:
        env.close()
    return pairs


def video_path(out: str | Path, condition: str, arm: str, seed: int, episode: int) -> Path:
    """Where ``--video`` writes an episode's GIF, beside the records."""
    return Path(out) / "videos" / condition.replace("/", "__") / arm / f"seed{seed}" / f"ep{episode:04d}.gif"


def run_cell(condition: Condition | str, arm_name: str, seed: int, settings: EvalSettings, checkpoints: str | Path,
             out: str | Path, on_episode=None, batch_episodes: int = 1, video: int = 0) -> int:
    """Plays the missing episodes of one cell; returns how many it played.

    Args:
        condition: a registered condition (``envs.get_condition``), or its name
            (``envs.list_conditions()``).
        arm_name: an arm of :data:`sandwich_rl.ARMS`.
        seed: evaluation seed.
        settings: the protocol.
        checkpoints: directory holding one checkpoint per model name (``medium_maze``, ...).
        out: the run directory (records go under ``out/records``).
        on_episode: optional callback ``(record) -> None`` after each episode (progress bars).
        batch_episodes: play this many episodes together (:func:`sandwich_rl.batched.play_episodes`:
            one predictor batch for all their candidates, per-episode residuals and Adam states).
            Only for ``frozen`` and the Sandwich arms with ``reset="episode"``; other arms play one
            at a time. The records equal sequential ones to floating-point tolerance.
        video: write the first ``video`` episodes as GIFs (:func:`video_path`; played one at a
            time, so those episodes are not batched).
    """
    if isinstance(condition, str):
        condition = get_condition(condition)
    condition_name = condition.name
    torch.set_num_threads(settings.threads)
    settings = settings.resolve()  # records carry the dtype the episodes were planned in, never "auto"
    store = RecordStore(out)
    played = store.cell(condition_name, arm_name, seed)  # the cell's file read once
    todo = [e for e in range(settings.episodes) if e not in played]
    if not todo:
        return 0
    ckpt = Path(checkpoints) / condition.model
    wm = JEPAWorldModel.from_checkpoint(ckpt)
    store.require_checkpoint(condition_name, wm.checkpoint_hash, ckpt)
    arm = make_arm(arm_name, wm, update_schedule=settings.update_schedule)
    if settings.init_params is not None and arm.adapts:
        load_arm_parameters(arm, settings.init_params)
        arm.set_initial_state()  # the per-episode reset returns to the loaded values
    policy = build_policy(arm, settings, seed, dict(get_task(condition.task).planning))
    goal = goal_source(condition, ckpt)

    def cell_env():
        env = make_env(
            condition, image_size=wm.config.image_size, terminate_on_success=settings.early_stop, **goal
        )
        env.append_transform(InitTracker())
        return env

    version, machine = code_version(), describe()

    def finish(episode: int, measured: dict) -> None:
        record = {"condition": condition_name, "arm": arm_name, "seed": seed, "episode": episode, **measured}
        tests = success_tests(condition.task, measured["states"], measured["goal_state"])
        if tests:
            record["success_tests"] = tests
        record.update(num_trainable=arm.num_trainable, checkpoint_hash=wm.checkpoint_hash, code_version=version,
                      planning_dtype=settings.planning_dtype, machine=machine,
                      **({"planning_compile": True} if settings.planning_compile else {}),
                      **({"update_schedule": arm.update_schedule} if arm.adapts else {}))
        record = store.write(record)  # as stored: loggers and progress bars see what the records hold
        if on_episode is not None:
            on_episode(record)

    filmed = [e for e in todo if e < video]
    batched = batch_episodes > 1 and can_batch(arm) and settings.reset == "episode"
    if filmed or not batched:
        env = cell_env()
        for episode in filmed if batched else todo:
            film = video_path(out, condition_name, arm_name, seed, episode) if episode < video else None
            finish(episode, run_episode(env, policy, episode_seed(seed, episode), settings, video=film,
                                        title=f"{condition_name} {arm_name} seed {seed} ep {episode}"))
        env.close()
        if not batched:
            return len(todo)
    todo = [e for e in todo if e not in filmed]
    if batched and todo:
        pool = [cell_env() for _ in range(min(batch_episodes, len(todo)))]
        for i in range(0, len(todo), batch_episodes):
            chunk = todo[i : i + batch_episodes]
            seeds = [episode_seed(seed, e) for e in chunk]
            results = play_episodes(pool[: len(chunk)], arm, policy.planner, seeds, cycles=settings.cycles,
                                    early_stop=settings.early_stop, online=settings.online)
            for episode, measured in zip(chunk, results):
                finish(episode, measured)
        for env in pool:
            env.close()
    return len(todo) + len(filmed)

