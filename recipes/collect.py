"""Offline data collection with a random exploration policy, into an on-disk TorchRL ReplayBuffer.

Usage::

    python recipes/collect.py --task medium_maze --episodes 1600 --blocks-per-episode 20 \\
        --seed 0 --heldout-fraction 0.0625 --out data/medium_maze

On-disk format (``--out DIR``):

- ``DIR/``: the training buffer, saved with ``ReplayBuffer.dumps``; its ``LazyMemmapStorage``
  lives in ``DIR/storage/`` (one memory-mapped file per key, so checkpoints copy nothing).
- ``DIR/heldout/``: the held-out trajectories, same format (absent when none are held out).
- ``DIR/collect_progress.json``: the run's configuration and how many trajectories are complete.

Each trajectory of ``T`` action blocks is stored as ``T + 1`` consecutive rows. Row ``t`` holds
observation ``t`` and the action block taken from it:

==================  ===========  ========  ==================================================
key                 shape        dtype     meaning
==================  ===========  ========  ==================================================
``pixels``          (H, W, 3)    uint8     frame of observation ``t``
``proprio``         (4,)         float32   ``env.proprio()`` at ``t``
``state``           (S,)         float32   ``env.get_state()`` at ``t``
``action``          (5, 2)       float32   action block executed from ``t`` (zeros on the last row)
``action_valid``    ()           bool      False on the last row of a trajectory
``episode``         ()           int64     trajectory id (unique across both buffers)
``step``            ()           int64     ``t``
``layout``          ()           int64     maze: layout index in the env's list; push: index in ``SHAPES``
==================  ===========  ========  ==================================================

Before any trajectory is played the disk the remaining rows need is estimated (:func:`row_bytes`;
a 64 px push row is 12.4 kB, so 50,000 trajectories of 20 blocks are ~13 GB) and a file system
without it is refused; a directory that holds a collection of another configuration is refused
naming the settings that differ, and one of the same configuration resumes.

A collection of 10⁶ blocks is grown side by side, one command per core, each its own ``--seed``
and ``--out`` (e.g. ``--episodes 12000 --seed 1`` and ``--episodes 36000 --seed 2`` beside a
``--seed 0`` collection); ``recipes/pretrain.py --extra-data`` and the state reference
(``scripts.diagnostics.oracle_planning --data A B C``) read them together, row by row from disk.

So ``SliceSampler(slice_len=K + 1, traj_key="episode")`` gives windows of ``K + 1`` frames that
never cross trajectories. Trajectory ``i`` draws everything from ``numpy.random.default_rng((seed,
i))``, and the held-out ids from ``default_rng(seed)``; an interrupted run restarted with the same
arguments skips the completed trajectories and ends with exactly the buffer an uninterrupted run
writes. Read a buffer back with :func:`sandwich_rl.data.load_buffer`.

Under a shift (``--condition NAME``, a registered condition such as ``medium_maze/damping50x``;
the task is the condition's): collection drives the simulator through its raw API
(``set_state``, ``step_low_level``, ``render_frame``), which no TorchRL transform sees, so the
condition's own transform objects from ``envs.make_env(NAME)`` are used in the two ways they
support. Simulator settings (``DynamicsShift``, ``Recolor``) call the env's hooks before a reset
and stay in effect for the env's lifetime: one ``reset()`` applies them. Appearance filters
(blur, noise, brightness) are applied to each trajectory's rendered frames with
``Transform.forward``, as a replay-buffer transform would be, after ``ShiftedEnv.set_seed(
episode_seed(seed, i))`` so that the noise of trajectory ``i`` is reproducible. The env keeps the
condition's variant (a maze layout set, a push shape)::

    python recipes/collect.py --condition medium_maze/damping50x --episodes 200 \\
        --out data/shifted/medium_maze__damping50x

Data from the planner itself (``--planner CHECKPOINT``, the push tasks): instead of the
exploratory pusher, each trajectory is the Frozen CEM planner of that checkpoint (the evaluation's
settings and planning cost) playing ``--blocks-per-episode`` blocks, without stopping at success,
toward a goal 25 low-level steps after a start on a trajectory of ``--planner-goals`` (the buffer
the model was trained on). It records where the model's plans take the simulator, which is where
the learned dynamics must be right (model-based RL's data loop; arXiv 2512.09929); the rows are in
the format above, to train on with ``recipes/pretrain.py --mix-data``. One trajectory of 10 blocks
costs about 10 s of one core::

    python recipes/collect.py --task pusht --planner checkpoints/pusht --planner-goals data/pusht_mix \
        --episodes 120 --blocks-per-episode 10 --out data/pusht_planner_r1

Failed grasps (``--feint P``, the cube): OGBench's oracle closes the gripper only on the cube, so
in its data closing and lifting always raise the cube, and a model can learn that they do wherever
the gripper is. With probability ``P`` a pick starts with a feint (``envs.cube.NoisyCubeExpert``):
the gripper goes down 4 to 15 cm beside the cube, closes on nothing and lifts, and then the oracle
picks the cube as usual. 600 trajectories of 20 blocks take about 14 minutes of one core (AMD EPYC
with AVX2; rendering is most of it)::

    python recipes/collect.py --task cube --episodes 600 --blocks-per-episode 20 --seed 1 \
        --heldout-fraction 0.05 --feint 0.5 --out data/cube_feint

CEM's own proposals (``--wander P``, the cube): before each block, with probability ``P``, the next
five blocks (a plan's length) are colored noise of exponent 2 over their low-level steps, unit
variance, clipped to the action range, as the cube's search draws its first samples; then the
oracle goes on from wherever they left the arm and the cube. A planner's model is asked where
such actions go, and the oracle's data never show it.
"""
from __future__ import annotations

import argparse
import contextlib
import functools
import json
import logging
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyMemmapStorage, ReplayBuffer
from torchrl.data.replay_buffers import RandomSampler
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import envs as conditions  # noqa: E402
from envs.push import SHAPES, STATE_DIM, PushEnv  # noqa: E402
from envs.registry import get_task, list_tasks, resolve  # noqa: E402
from sandwich_rl.cli import at_least  # noqa: E402
from sandwich_rl.data import PROGRESS_FILE  # noqa: E402
from sandwich_rl.locking import command_lock, replace_file  # noqa: E402
from sandwich_rl.policy import episode_seed  # noqa: E402

log = logging.getLogger("collect")


def planner_player(checkpoint: Path, goals: Path, task: str, image_size: int):
    """``play(rng, num_blocks, episode) -> rows``: the Frozen planner of ``checkpoint`` playing one
    trajectory (see the module docstring), in the rows of :func:`collect_trajectory`."""
    from torchrl.envs import InitTracker

    from sandwich_rl import JEPAWorldModel, make_arm
    from sandwich_rl.data import load_buffer, trajectory_arrays
    from sandwich_rl.evaluation import EVAL_PRESETS, build_policy

    wm = JEPAWorldModel.from_checkpoint(checkpoint)
    if wm.config.image_size != image_size:
        raise SystemExit(f"--planner {checkpoint} sees {wm.config.image_size} px frames, not --image-size {image_size}")
    trajs = trajectory_arrays(load_buffer(goals), ["state", "layout"])
    states, shapes = trajs["state"], trajs["layout"][:, 0]
    if states.shape[-1] != STATE_DIM:
        raise SystemExit(f"--planner-goals {goals}: states of size {states.shape[-1]} are not push states")
    spec = get_task(task)
    envs_ = []
    for variant in spec.train_variants or (None,):  # the training shapes' unshifted conditions
        shape = {**spec.env_kwargs, **(spec.variants[variant] if variant else {})}["shape"]
        of_shape = states[shapes == SHAPES.index(shape)]
        if not len(of_shape):
            raise SystemExit(f"--planner-goals {goals} holds no trajectory of the {shape} block")
        env = conditions.make_env(f"{task}/{variant or 'none'}", image_size=image_size, terminate_on_success=False,
                                  goal_source=of_shape, goal_offset=5)
        envs_.append((env.append_transform(InitTracker()), SHAPES.index(shape)))
    policy = build_policy(make_arm("frozen", wm), EVAL_PRESETS["cpu"], seed=0, planning=dict(spec.planning))

    def play(rng, num_blocks: int, episode: int) -> TensorDictBase:
        env, variant = envs_[int(rng.integers(len(envs_)))]
        seed = int(rng.integers(2**31 - 1))
        torch.manual_seed(seed)
        env.set_seed(seed)
        policy.reset(seed=seed)
        ro = env.rollout(num_blocks, policy, break_when_any_done=False)  # (T,)
        last = lambda key: torch.cat([ro[key], ro["next", key][-1:]])  # noqa: E731  (T + 1, ...)
        n = num_blocks + 1
        return TensorDict(
            pixels=last("pixels"), proprio=last("proprio"), state=last("state"),
            action=torch.cat([ro["action"], torch.zeros_like(ro["action"][:1])]),
            action_valid=torch.arange(n) < num_blocks,
            episode=torch.full((n,), episode, dtype=torch.int64),
            step=torch.arange(n, dtype=torch.int64),
            layout=torch.full((n,), variant, dtype=torch.int64),
            planner_success=torch.full((n,), bool(ro["next", "success"].any())),
            batch_size=[n],
        )

    return play


DISK_MARGIN = 1.05  # the storage's metadata and the file system's own blocks, over the rows' bytes


def row_bytes(env, image_size: int, planner: bool = False) -> int:
    """Bytes one stored row of ``env``'s trajectories takes on disk (the keys of the module
    docstring, as the memory-mapped storage holds them; ``planner``: and ``planner_success``).

    Examples:
        >>> from envs.push import PushEnv
        >>> row_bytes(PushEnv(), 64)  # 64 x 64 x 3 frame, 4 + 7 + 10 floats, a bool, three int64
        12397
    """
    floats = np.asarray(env.proprio()).size + np.asarray(env.get_state()).size + 5 * 2
    return image_size * image_size * 3 + 4 * floats + 1 + 3 * 8 + int(planner)


def check_disk(out: Path, need: int, trajectories: int) -> None:
    """Refuses, before any trajectory is played, a collection whose ``need`` bytes (times
    :data:`DISK_MARGIN`) do not fit on the file system of ``out``; logs the estimate otherwise."""
    need_mb, free_mb = need * DISK_MARGIN / 2**20, shutil.disk_usage(out).free / 2**20
    if need_mb > free_mb:
        raise SystemExit(f"{out}: {trajectories} more trajectories need about {need_mb:,.0f} MiB on disk and its "
                         f"file system has {free_mb:,.0f} MiB free: free some space, collect fewer --episodes, "
                         "or collect into another --out (several collections train together)")
    log.info("%d trajectories to collect: about %s MiB on disk (%s MiB free)", trajectories,
             f"{need_mb:,.0f}", f"{free_mb:,.0f}")


def config_difference(stored: dict, given: dict) -> str:
    """The settings in which a stored collection's configuration and the given one differ.

    Examples:
        >>> config_difference({"seed": 0, "episodes": 10}, {"seed": 1, "episodes": 10, "push_speed": [3, 40]})
        'seed 0 (now 1), push_speed not given (now [3, 40])'
    """
    shown = lambda d, k: repr(d[k]) if isinstance(d.get(k), str) else str(d[k]) if k in d else "not given"  # noqa: E731
    return ", ".join(f"{k} {shown(stored, k)} (now {shown(given, k)})"
                     for k in dict.fromkeys([*stored, *given]) if stored.get(k, None) != given.get(k, None)
                     or (k in stored) != (k in given))


def _make_buffer(path: Path, capacity: int) -> ReplayBuffer:
    # scratch_dir == <dumps path>/storage makes `dumps` refresh metadata in place instead of copying
    storage = LazyMemmapStorage(capacity, scratch_dir=path / "storage", existsok=True)
    return ReplayBuffer(storage=storage, sampler=RandomSampler())


def condition_envs(name: str, image_size: int):
    """The base env of condition ``name`` with its simulator shifts in effect, and its frame filter.

    Returns ``([env], frame_filter)`` with ``frame_filter(pixels (N, H, W, 3), seed) -> pixels``
    (see the module docstring).
    """
    env = conditions.make_env(name, image_size=image_size)
    env.reset()  # runs the DynamicsShift / Recolor hooks
    env.transform.set_missing_tolerance(True)  # filtering observed frames only: no goal_pixels here

    def frame_filter(pixels: torch.Tensor, seed: int) -> torch.Tensor:
        env.set_seed(seed)
        return env.transform(TensorDict(pixels=pixels, batch_size=pixels.shape[:1]))["pixels"]

    return [env.base_env], frame_filter


def collect_trajectory(envs, explorer, rng, num_blocks: int, episode: int, frame_filter=None) -> TensorDictBase:
    """Runs one exploratory trajectory with the raw env API and returns its ``T + 1`` rows.

    ``frame_filter(pixels, episode)`` (e.g. from :func:`condition_envs`) is applied to its frames.
    """
    env, start, next_block = explorer(envs, rng, num_blocks)
    env.set_state(start)
    frames, proprios, states, actions = [env.render_frame()], [env.proprio()], [env.get_state()], []
    for _ in range(num_blocks):
        block = np.asarray(next_block(env), dtype=np.float64)
        for action in block:
            env.step_low_level(action)
        actions.append(block)
        frames.append(env.render_frame())
        proprios.append(env.proprio())
        states.append(env.get_state())
    rows = num_blocks + 1
    padded = np.stack(actions + [np.zeros_like(actions[0])])  # (T + 1, 5, 2)
    variant = SHAPES.index(env.block_shape) if isinstance(env, PushEnv) else env.layout_index
    pixels = torch.from_numpy(np.stack(frames))  # (T + 1, H, W, 3)
    return TensorDict(
        pixels=pixels if frame_filter is None else frame_filter(pixels, episode),
        proprio=torch.as_tensor(np.stack(proprios), dtype=torch.float32),
        state=torch.as_tensor(np.stack(states), dtype=torch.float32),
        action=torch.as_tensor(padded, dtype=torch.float32),
        action_valid=torch.arange(rows) < num_blocks,
        episode=torch.full((rows,), episode, dtype=torch.int64),
        step=torch.arange(rows, dtype=torch.int64),
        layout=torch.full((rows,), variant, dtype=torch.int64),
        batch_size=[rows],
    )


def main(argv=None):
    """The command line (module docstring); the output directory is locked while it runs."""
    with contextlib.ExitStack() as stack:
        _collect(argv, stack)


def _collect(argv, stack: contextlib.ExitStack) -> None:
    # ---- config ----
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--task", choices=list_tasks(), help="default: medium_maze, or the condition's")
    parser.add_argument("--condition", help="collect under this registered condition's shifts")
    parser.add_argument("--episodes", type=at_least(1), default=1600)
    parser.add_argument("--blocks-per-episode", type=at_least(1), default=20)
    parser.add_argument("--seed", type=at_least(0), default=0)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--heldout-fraction", type=float, default=0.0)
    parser.add_argument("--image-size", type=at_least(1), default=64)
    parser.add_argument("--checkpoint-every", type=at_least(1), default=50, help="trajectories")
    parser.add_argument("--push-speed", type=float, nargs=2, metavar=("LO", "HI"),
                        help="push tasks: the pusher's speed range in px per low-level step (default 15 40)")
    parser.add_argument("--action-noise", type=float, nargs=2, metavar=("LO", "HI"),
                        help="push tasks: per-trajectory std range of Gaussian noise on the pusher's actions")
    parser.add_argument("--feint", type=float, metavar="P",
                        help="cube: probability that the expert feints before a pick (closes on nothing beside the "
                             "cube and lifts; envs.cube.NoisyCubeExpert)")
    parser.add_argument("--wander", type=float, metavar="P",
                        help="cube: probability, before each block, of a plan's length of CEM-like random blocks "
                             "(colored noise) instead of the expert's")
    parser.add_argument("--planner", type=Path, metavar="CHECKPOINT",
                        help="push tasks: trajectories of this checkpoint's Frozen CEM planner, not the explorer")
    parser.add_argument("--planner-goals", type=Path, metavar="BUFFER",
                        help="with --planner: the buffer whose trajectories give the start/goal pairs")
    parser.add_argument("--threads", type=at_least(1), default=1, help="torch threads (the planner's)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    if args.condition is not None:
        try:
            task = conditions.get_condition(args.condition).task
        except KeyError as e:
            parser.error(e.args[0])
        if args.task not in (None, task):
            parser.error(f"--condition {args.condition} is a {task} condition, not {args.task}")
        args.task = task
    args.task = args.task or "medium_maze"
    # what must match for a restart to continue the same run (no condition: as before it existed)
    torch.set_num_threads(args.threads)
    config = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()
              if k not in ("out", "checkpoint_every", "threads")
              and not (k in ("condition", "push_speed", "action_noise", "feint", "wander", "planner", "planner_goals") and v is None)}

    # ---- build ----
    n_heldout = int(round(args.episodes * args.heldout_fraction))
    heldout_ids = set(np.random.default_rng(args.seed).permutation(args.episodes)[:n_heldout].tolist())
    rows_per_traj = args.blocks_per_episode + 1
    paths = {"train": args.out, "heldout": args.out / "heldout"}
    sizes = {"train": args.episodes - n_heldout, "heldout": n_heldout}
    stack.enter_context(command_lock(args.out, "collection", min_free_mb=200))
    buffers = {split: _make_buffer(paths[split], sizes[split] * rows_per_traj)
               for split in paths if sizes[split] > 0}
    frame_filter = None
    task = get_task(args.task)
    if args.condition is None:
        envs = task.training_envs(args.image_size)
    else:
        envs, condition_filter = condition_envs(args.condition, args.image_size)
        frame_filter = lambda pixels, i: condition_filter(pixels, episode_seed(args.seed, i))  # noqa: E731
    explorer = resolve(task.explorer)
    play = None
    if args.planner is not None:
        if task.simulator != "push" or args.condition is not None:
            parser.error("--planner collects the push tasks' unshifted trajectories (--task pusht or pushobj)")
        if args.planner_goals is None:
            parser.error("--planner needs --planner-goals BUFFER (the trajectories its start/goal pairs come from)")
        play = planner_player(args.planner, args.planner_goals, args.task, args.image_size)
    if args.push_speed is not None or args.action_noise is not None:
        if task.simulator != "push":
            parser.error(f"--push-speed and --action-noise apply to the push tasks, not {args.task}")
        if args.action_noise is not None and not 0.0 <= args.action_noise[0] <= args.action_noise[1]:
            parser.error(f"--action-noise must be a range 0 <= LO <= HI, got {args.action_noise}")
        given = {"push_speed": args.push_speed, "action_noise": args.action_noise}
        explorer = functools.partial(explorer, **{k: tuple(v) for k, v in given.items() if v is not None})

    cube_given = {k: v for k, v in (("feint", args.feint), ("wander", args.wander)) if v is not None}
    for name, value in cube_given.items():
        if task.simulator != "cube":
            parser.error(f"--{name} applies to the cube task, not {args.task}")
        if not 0.0 <= value <= 1.0:
            parser.error(f"--{name} is a probability in [0, 1], got {value}")
    if cube_given:
        explorer = functools.partial(explorer, **cube_given)

    progress_path = args.out / PROGRESS_FILE
    completed = 0
    if progress_path.exists():
        progress = json.loads(progress_path.read_text())
        if progress["config"] != config:
            raise SystemExit(f"{args.out} holds a collection of another configuration ({config_difference(progress['config'], config)}): "
                             "give the same arguments to resume it, or another --out")
        completed = progress["completed"]
        for split, rb in buffers.items():
            done_here = sum((i in heldout_ids) == (split == "heldout") for i in range(completed))
            if done_here:
                rb.loads(paths[split])
            if len(rb) != done_here * rows_per_traj:
                raise RuntimeError(f"{paths[split]} has {len(rb)} rows, expected "
                                   f"{done_here * rows_per_traj}: the last checkpoint is torn, "
                                   f"delete {args.out} and start again")
        log.info("resuming %s after %d/%d trajectories", args.out, completed, args.episodes)

    def checkpoint(n_done: int) -> None:
        for split, rb in buffers.items():
            if len(rb):
                rb.dumps(paths[split])
        # progress is written last and atomically: it only ever names fully dumped trajectories
        replace_file(progress_path, json.dumps({"config": config, "completed": n_done}))

    need = (args.episodes - completed) * rows_per_traj * row_bytes(envs[0], args.image_size, play is not None)
    check_disk(args.out, need, args.episodes - completed)

    # ---- loop ----
    start_time, blocks, solved = time.perf_counter(), 0, 0
    for i in tqdm(range(completed, args.episodes), initial=completed, total=args.episodes,
                  desc=f"collect {args.condition or args.task}"):
        rng = np.random.default_rng((args.seed, i))
        if play is not None:
            rows = play(rng, args.blocks_per_episode, episode=i)
            solved += bool(rows["planner_success"][0])
        else:
            rows = collect_trajectory(envs, explorer, rng, args.blocks_per_episode, episode=i, frame_filter=frame_filter)
        buffers["heldout" if i in heldout_ids else "train"].extend(rows)
        blocks += args.blocks_per_episode
        if (i + 1) % args.checkpoint_every == 0 or i + 1 == args.episodes:
            checkpoint(i + 1)

    # ---- log ----
    elapsed = time.perf_counter() - start_time
    log.info("%d new blocks in %.1f s: %.1f blocks/s (rendering included)",
             blocks, elapsed, blocks / max(elapsed, 1e-9))
    if play is not None:
        log.info("the planner reached its goal in %d of %d new trajectories", solved, args.episodes - completed)
    log.info("train rows %d, held-out rows %d -> %s",
             len(buffers["train"]) if "train" in buffers else 0,
             len(buffers["heldout"]) if "heldout" in buffers else 0, args.out)


if __name__ == "__main__":
    main()
