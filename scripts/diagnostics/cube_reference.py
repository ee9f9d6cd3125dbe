"""The state reference on OGBench-Cube: does a planner whose model carried the state grasp?

    python -m scripts.diagnostics.cube_reference --data data/cube \\
        --pairs results/cpu/cube/records/cube__none/frozen/seed0.jsonl results/cpu/cube/records/cube__none/frozen/seed1.jsonl \\
        --heldout checkpoints/cube/goal_trajectories.npz [--effector-weight 0 1] [--cycles 20] [--json OUT.json]

The cube's ``oracle_planning --cost reference``: dynamics learned on the simulator states of a
collected cube buffer (``--data``; :class:`~scripts.diagnostics.oracle_planning.StateDynamics`
on :func:`cube_features`, a few minutes), the evaluation's CEM (200 candidates, 30 elites, 10
iterations, horizon 5 blocks, warm start; :func:`~scripts.diagnostics.oracle_planning.receding_horizon`)
rolling every candidate out in that model from the true state, the chosen block executed in the
simulator, and the episode stopped at the env's success (the cube within 4 cm of the goal's).
The cost is the cube task's: ``terminal`` (``--schedule``), the predicted cube's distance to the
goal cube over the success radius, squared, plus ``--effector-weight`` × the end effector's
distance to the goal's likewise (0: the cube alone; the pixel model's cost sees the arm too).
The pairs are those of evaluation records (``recipes/evaluate.py``; the cube's cells hold 10
each, one file per seed).

Before planning it measures what the reference can learn at all:

- the data: how often the cube is in the air (held, since it does not float) and how many
  5-block windows lift it from the table (the table → air pairs' kind), from ``--data``;
- the dynamics: the cube's and the effector's position error of open-loop rollouts on every
  5-block window of the held-out trajectories (``--heldout``: those the pairs were drawn from,
  a checkpoint's ``goal_trajectories.npz``, written from the data's held-out split), median after
  1 and 5 blocks, against "the cube stays where it is", on all windows, on those where the cube
  moved and on those that lift it.

And per pair: the expert's own 5 blocks from the start (in ``--heldout``), whose end is the
goal, against the first cycle's plan, each with the cube's terminal error the model predicts and
the one the simulator gives when the plan is played open loop. A cheaper predicted cost for the
expert's plan than for CEM's is a search failure; a predicted error far from the played one, the
model's. An episode of 20 failing cycles takes ~3 s of a free core (Xeon, fp32), the fit under 10 minutes.

``--reading-noise CUBE_MM EFFECTOR_MM`` plays the reference as a pixel model reads: every
reading of the cube's and the effector's positions (the goal's once per episode, the current
state's at every cycle) gets fresh isotropic Gaussian noise whose median error is the given
millimetres (what ``cube_probe`` reports of a model's latent: rung a's object token reads the
cube to 6 mm and the effector to 12 mm), seeded by the episode. The simulator and the learned
dynamics are untouched, so the run measures how accurate a token's reading must be for this
planner to grasp.

``--json`` is rewritten after every episode; ``--resume`` keeps its finished runs and the
episodes of the run it stopped in, refits the reference and refuses to go on if the refit's
held-out errors differ from the file's (the fit is seeded: one machine and dtype give the same).
"""
from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
import torch

from envs.cube import ACTION_DIM, CUBE_QPOS, DM, GRIPPER_SCALE, NQ, NV, TABLE_CENTRE, CubeEnv
from sandwich_rl.data import load_buffer, trajectory_arrays
from sandwich_rl.evaluation import RecordStore
from scripts.diagnostics.cube_outcomes import IN_AIR, lift_height, pair_kind
from scripts.diagnostics.oracle_planning import (BLOCK, HORIZON, StateDynamics, cem_plan, fit_state_dynamics,
                                                 parsed_searches, receding_horizon, schedule_weights)
from scripts.diagnostics._sweep_file import SweepFile, run_key

CENTRE, SCALE = np.array(TABLE_CENTRE), DM  # OGBench's state observation: positions about the table's centre, in dm
SUCCESS_RADIUS = CubeEnv.success_radius  # m
# the features of cube_features, by position
EFFECTOR, CUBE = slice(12, 15), slice(19, 22)
NUM_FEATURES = 29
# --features grasp: what a cube model's object token holds (envs.cube:grasp_features): the effector's
# position, the gripper's opening, the cube's position; the other features held at 0
GRASP = (12, 13, 14, 17, 19, 20, 21)
KEPT: tuple[int, ...] | None = None  # the features the reference sees (None: all), set by --features


# the median of |x| for x ~ N(0, I_3): a 3-D Gaussian of per-axis sigma s has median error 1.5382 s
MEDIAN_NORM_3D = 1.5382


class ReadingNoise:
    """Fresh Gaussian noise on the cube's and the effector's positions of every reading of the
    features, of median error ``cube_mm`` and ``effector_mm`` (isotropic, per reading).

    Examples:
        >>> read, feats = ReadingNoise(6.0, 12.0, seed=0), torch.zeros(NUM_FEATURES)
        >>> errors = [(positions(read(feats)) - positions(feats)).norm().item() * 1e3 for _ in range(2001)]
        >>> round(sorted(errors)[1000])  # the median error, in mm
        6
        >>> bool(read(torch.zeros(NUM_FEATURES))[:12].eq(0).all())  # the other features read exactly
        True
    """

    def __init__(self, cube_mm: float, effector_mm: float, seed: int):
        if not all(math.isfinite(v) and v >= 0 for v in (cube_mm, effector_mm)):
            raise ValueError(f"--reading-noise takes two finite millimetres >= 0, got {cube_mm} and {effector_mm}")
        self.sigma = [(CUBE, cube_mm / MEDIAN_NORM_3D), (EFFECTOR, effector_mm / MEDIAN_NORM_3D)]  # mm per axis
        self.generator = torch.Generator().manual_seed(seed)

    def __call__(self, feats: torch.Tensor) -> torch.Tensor:
        out = feats.clone()
        for part, sigma in self.sigma:
            noise = torch.randn(*feats.shape[:-1], 3, generator=self.generator, dtype=feats.dtype)
            out[..., part] += noise * sigma * 1e-3 * SCALE  # mm to the features' dm
        return out


def kept(feats: torch.Tensor) -> torch.Tensor:
    """``feats`` with the features outside :data:`KEPT` set to 0 (all kept while it is ``None``).

    Examples:
        >>> kept(torch.ones(NUM_FEATURES)).sum().item()  # every feature kept by default
        29.0
    """
    if KEPT is None:
        return feats
    mask = torch.zeros(feats.shape[-1], dtype=feats.dtype)
    mask[list(KEPT)] = 1
    return feats * mask


def cube_features(state: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
    """Cube states ``(..., 48)`` and ``CubeEnv.proprio()`` ``(..., 5)`` → the reference's
    features ``(..., 29)``: OGBench's state observation of ``cube-single`` (arm joint positions
    and velocities; effector position; cos, sin of its yaw; 3 × gripper opening; cube position;
    cube quaternion), positions in dm about the table's centre, less the gripper's contact flag
    (not in the state) and plus the velocities of the gripper's driver joint and of the cube (m/s),
    which a block's outcome depends on.

    Examples:
        >>> state, proprio = torch.zeros(48), torch.tensor([0.425, 0.0, 0.1, 0.0, 1.0])
        >>> state[14:17] = torch.tensor([0.525, 0.0, 0.02])  # the cube 10 cm in front of the centre
        >>> f = cube_features(state, proprio)
        >>> f.shape, (10 * f[CUBE]).round().tolist(), (10 * f[EFFECTOR]).round().tolist()  # cm
        (torch.Size([29]), [10.0, 0.0, 2.0], [0.0, 0.0, 10.0])
    """
    state, proprio = state.double(), proprio.double()
    centre = torch.as_tensor(CENTRE, dtype=torch.float64)
    qvel = state[..., NQ : NQ + NV]
    return torch.cat([
        state[..., 0:6], qvel[..., 0:6],
        (proprio[..., 0:3] - centre) * SCALE, torch.cos(proprio[..., 3:4]), torch.sin(proprio[..., 3:4]),
        proprio[..., 4:5] * GRIPPER_SCALE, qvel[..., 6:7],
        (state[..., CUBE_QPOS] - centre) * SCALE, state[..., 17:21], qvel[..., 14:17],
    ], -1).float()


def cube_row_features(rows) -> torch.Tensor:
    """:func:`cube_features` of a collected cube buffer's rows (those :data:`KEPT`)."""
    return kept(cube_features(rows["state"], rows["proprio"]))


def env_features(env) -> torch.Tensor:
    """:func:`cube_features` of a ``CubeEnv``'s current state ``(29,)`` (those :data:`KEPT`)."""
    return kept(cube_features(torch.as_tensor(env.get_state()), torch.as_tensor(env.proprio())))


def positions(feats: torch.Tensor, part: slice = CUBE) -> torch.Tensor:
    """The cube's (or, ``part=EFFECTOR``, the effector's) position in m ``(..., 3)`` of features."""
    return feats[..., part] / SCALE + torch.as_tensor(CENTRE, dtype=feats.dtype)


class CubeReferenceCost:
    """The reference's cube cost: ``plans`` rolled out in :class:`StateDynamics` from features
    ``feats``, each predicted block's ``(cube error / 4 cm)² + effector_weight × (effector error /
    4 cm)²`` to the goal's features, weighted by the ``schedule`` (the cube task's: ``terminal``).

    Examples:
        >>> model = StateDynamics(width=4, features=NUM_FEATURES, action_dim=ACTION_DIM)
        >>> for p in model.parameters():
        ...     _ = torch.nn.init.zeros_(p)
        >>> goal = torch.zeros(NUM_FEATURES); start = goal.clone(); start[CUBE.start] = 0.8  # 8 cm off
        >>> CubeReferenceCost(model, goal)(start, np.zeros((2, 5, 5, 5))).round(3).tolist()
        [4.0, 4.0]
    """

    def __init__(self, model: StateDynamics, goal: torch.Tensor, effector_weight: float = 0.0,
                 schedule: str = "terminal"):
        if schedule not in ("staged", "all", "terminal"):
            raise ValueError(f"schedule must be staged, all or terminal, got {schedule!r}")
        self.model, self.goal, self.effector_weight, self.schedule = model, goal, effector_weight, schedule

    def predict(self, feats: torch.Tensor, plans) -> torch.Tensor:
        """Predicted features after each block ``(N, H, 29)`` of ``plans`` ``(N, H, 5, 5)``."""
        with torch.no_grad():
            return self.model.rollout(feats.expand(len(plans), -1), torch.as_tensor(plans, dtype=torch.float32))

    def __call__(self, feats: torch.Tensor, plans, cycle: int = 1) -> np.ndarray:
        pred = self.predict(feats, plans)
        cube = (positions(pred) - positions(self.goal)).norm(dim=-1)
        effector = (positions(pred, EFFECTOR) - positions(self.goal, EFFECTOR)).norm(dim=-1)
        per_block = (cube / SUCCESS_RADIUS) ** 2 + self.effector_weight * (effector / SUCCESS_RADIUS) ** 2  # (N, H)
        return (per_block * schedule_weights(self.schedule, per_block.shape[1], cycle)).sum(-1).numpy()


def reference_episode(env, start, goal, cost: CubeReferenceCost, *, cycles=20, seed=0, read=None, **cem) -> dict:
    """One receding-horizon episode in ``env`` (a ``CubeEnv``) from ``start`` to ``goal`` (states
    ``(48,)``); returns its success, the cycles used, the final cube distance (m) and whether the
    cube was lifted (higher than at the start and than resting, by 1 cm, after some block). Each
    cycle plans from ``read(features)`` (a :class:`ReadingNoise`; the features themselves if ``None``)."""
    env.set_state(start)
    floor = lift_height(float(np.asarray(start)[CUBE_QPOS][2]))
    lifted = False

    def step(block) -> bool:
        nonlocal lifted
        for action in block:
            env.step_low_level(action)
        lifted |= float(env.get_state()[CUBE_QPOS][2]) > floor
        return env.is_success(env.get_state(), goal)

    read = read or (lambda feats: feats)
    readings = {}

    def reading(cycle: int) -> torch.Tensor:  # one reading per cycle, however many times CEM prices plans in it
        if cycle not in readings:
            readings.clear()
            readings[cycle] = read(env_features(env))
        return readings[cycle]

    used = receding_horizon(lambda plans, cycle: cost(reading(cycle), plans, cycle), step, (BLOCK, ACTION_DIM),
                            rng=np.random.default_rng(seed), cycles=cycles, **cem)
    final = env.get_state()
    return {"success": env.is_success(final, goal), "cycles": used, "lifted": lifted,
            "final_distance": float(np.linalg.norm(final[CUBE_QPOS] - np.asarray(goal)[CUBE_QPOS]))}


def played_error(env, start, goal, plan) -> float:
    """The cube's distance (m) to the goal's after ``plan`` ``(H, 5, 5)`` is played open loop from ``start``."""
    env.set_state(start)
    for action in np.asarray(plan).reshape(-1, ACTION_DIM):
        env.step_low_level(action)
    return float(np.linalg.norm(env.get_state()[CUBE_QPOS] - np.asarray(goal)[CUBE_QPOS]))


def expert_plan(trajectories: dict, start) -> np.ndarray | None:
    """The expert's ``HORIZON`` blocks from ``start`` in held-out trajectories (``states (N, T, 48)``,
    ``actions (N, T, 5, 5)``, a checkpoint's ``goal_trajectories.npz``); ``None`` if it is not there."""
    states, actions = trajectories["states"], trajectories["actions"]
    gap = np.abs(states[:, : states.shape[1] - HORIZON] - np.asarray(start, dtype=states.dtype)).max(-1)  # (N, T - H)
    n, t = np.unravel_index(np.argmin(gap), gap.shape)
    return actions[n, t : t + HORIZON] if gap[n, t] < 1e-4 else None


def plan_check(env, start, goal, cost: CubeReferenceCost, plan, seed: int) -> dict:
    """The expert's ``plan`` against the first cycle's CEM plan (the episode's own: same seed):
    each one's cost, the cube's terminal error the model predicts, and the one played open loop."""
    env.set_state(start)
    feats = env_features(env)
    first = cem_plan(lambda plans, cycle: cost(feats, plans, cycle), np.zeros((HORIZON, BLOCK, ACTION_DIM)),
                     np.random.default_rng(seed))
    out = {}
    for name, p in (("expert", plan), ("cem", first)):
        pred = positions(cost.predict(feats, p[None])[0, -1])
        out[name] = {"cost": float(cost(feats, p[None])[0]),
                     "predicted_error": float((pred - positions(cost.goal)).norm()),
                     "played_error": played_error(env, start, goal, p)}
    return out


def data_summary(buffer_dir) -> dict:
    """How often a collected cube buffer holds the cube in the air, and lifts it from the table."""
    z = trajectory_arrays(load_buffer(buffer_dir), ["state"])["state"][..., CUBE_QPOS][..., 2]  # (N, T + 1)
    air = z > IN_AIR
    lifts = ~air[:, :-1] & air[:, 1:]
    windows = ~air[:, :-HORIZON] & air[:, HORIZON:]
    return {"trajectories": int(z.shape[0]), "rows": int(z.size), "rows_in_air": float(air.mean()),
            "lifts": int(lifts.sum()), "trajectories_with_a_lift": int(lifts.any(1).sum()),
            "windows_table_to_air": float(windows.mean()), "windows": int(windows.size)}


def trajectory_features(env, states: np.ndarray) -> torch.Tensor:
    """:func:`env_features` of cube states ``(..., 48)``, each set in ``env`` → ``(..., 29)``."""
    out = []
    for state in np.asarray(states, dtype=np.float64).reshape(-1, states.shape[-1]):
        env.set_state(state)
        out.append(env_features(env))
    return torch.stack(out).reshape(*states.shape[:-1], -1)


def heldout_errors(model: StateDynamics, feats: torch.Tensor, actions, horizon: int = HORIZON) -> dict:
    """Open-loop errors (m) of ``model`` on every ``horizon``-block window of held-out trajectories
    (features ``(N, T + 1, 29)``, ``actions (N, T + 1, 5, 5)``, row ``t``'s block leading to row
    ``t + 1``): medians of the cube's and the effector's position error after 1 and ``horizon``
    blocks, with "the cube stays" beside them, on all windows, on those whose cube moved 4 cm by
    their end, and on those that lift it from the table."""
    actions = torch.as_tensor(actions, dtype=torch.float32)
    starts = range(feats.shape[1] - horizon)
    x = torch.cat([feats[:, t] for t in starts])  # (W, F)
    plans = torch.cat([actions[:, t : t + horizon] for t in starts])  # (W, H, 5, 5)
    true = torch.cat([feats[:, t + 1 : t + 1 + horizon] for t in starts])  # (W, H, F)
    with torch.no_grad():
        pred = model.rollout(x, plans)
    cube = (positions(pred) - positions(true)).norm(dim=-1)  # (W, H)
    stays = (positions(x)[:, None] - positions(true)).norm(dim=-1)
    effector = (positions(pred, EFFECTOR) - positions(true, EFFECTOR)).norm(dim=-1)
    subsets = {"": torch.ones(len(x), dtype=torch.bool), "_moved": stays[:, -1] > SUCCESS_RADIUS,
               "_lifted": (positions(x)[:, 2] <= IN_AIR) & (positions(true[:, -1])[:, 2] > IN_AIR)}
    out = {f"windows{k}": int(m.sum()) for k, m in subsets.items()}
    for k in (1, horizon):
        for name, err in (("cube", cube), ("cube_stays", stays), ("effector", effector)):
            for sub, m in subsets.items():
                out[f"{name}_after_{k}{sub}"] = float(err[m, k - 1].median()) if m.any() else None
    return out


def read_pairs(paths, episodes: int) -> list[dict]:
    """The first ``episodes`` records of each cell (``recipes/evaluate.py``'s), in file then episode order."""
    pairs = []
    for path in paths:
        found = RecordStore.read_cell(path) if RecordStore.has_cell(path) else []
        pairs += sorted(found, key=lambda r: r["episode"])[:episodes]
    return pairs


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--pairs", type=Path, nargs="+", required=True,
                        help="cells of cube records (records/cube__none/<arm>/seed<s>.jsonl)")
    parser.add_argument("--data", type=Path, required=True, help="the collected cube buffer the reference learns from")
    parser.add_argument("--heldout", type=Path, required=True,
                        help="the held-out trajectories the pairs come from, outside --data's training split "
                             "(states and actions: a checkpoint's goal_trajectories.npz)")
    parser.add_argument("--effector-weight", type=float, nargs="+", default=[0.0],
                        help="weights of the effector's error (0: the cube alone); several: one run each")
    parser.add_argument("--schedule", choices=["staged", "all", "terminal"], default="terminal")
    parser.add_argument("--model-steps", type=int, default=6000, help="the state dynamics' training steps")
    parser.add_argument("--width", type=int, default=512, help="the state dynamics' hidden width")
    parser.add_argument("--cycles", type=int, default=20)
    parser.add_argument("--episodes", type=int, default=50, help="at most this many pairs per cell")
    parser.add_argument("--search", type=json.loads, nargs="+", default=[{}], metavar="JSON",
                        help="the planner's search in LatentCEMPlanner's keywords (default {}: the paper's CEM), e.g. "
                             "'{\"noise_beta\": 2, \"keep_elites\": 0.3, \"shift_elites\": true, \"plan_from\": "
                             "\"best\"}'; several: one run each (as oracle_planning --search)")
    parser.add_argument("--features", choices=["all", "grasp"], default="all",
                        help="the state the reference sees: all 29 features, or the 7 a cube model's object token "
                             "holds (the effector's position, the gripper's opening, the cube's position)")
    parser.add_argument("--reading-noise", type=float, nargs=2, metavar=("CUBE_MM", "EFFECTOR_MM"),
                        help="plan from readings of the cube's and the effector's positions with fresh Gaussian "
                             "noise of these median errors (mm), as a pixel model's latent reads them")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, help="write the measurements and the per-episode outcomes here "
                        "(rewritten after every episode)")
    parser.add_argument("--resume", action="store_true",
                        help="--json holds runs of this command: keep its finished runs and episodes, play the rest")
    args = parser.parse_args(argv)
    global KEPT
    KEPT = GRASP if args.features == "grasp" else None
    try:
        _run(parser, args)
    finally:
        KEPT = None  # the module's functions see every feature again


def _run(parser, args):
    searches = parsed_searches(parser, args.search)
    sweep = SweepFile(args.json, args, RESUMABLE, key_of=lambda run: run_key(run.get("search", {}), run["effector_weight"]))
    torch.set_num_threads(1)
    pairs = read_pairs(args.pairs, args.episodes)
    if not pairs:
        raise SystemExit(f"{[str(p) for p in args.pairs]}: no episode records of recipes/evaluate.py")
    data = data_summary(args.data)
    print(f"data {args.data}: {data['trajectories']} trajectories, the cube in the air in "
          f"{100 * data['rows_in_air']:.1f}% of rows, {data['lifts']} lifts from the table in "
          f"{data['trajectories_with_a_lift']} trajectories; {100 * data['windows_table_to_air']:.1f}% of "
          f"{HORIZON}-block windows go from the table to the air", flush=True)
    t0 = time.time()
    model = fit_state_dynamics(args.data, steps=args.model_steps, seed=args.seed, width=args.width,
                               features=cube_row_features)
    fit_seconds = time.time() - t0
    trajectories = dict(np.load(args.heldout))
    env = CubeEnv(image_size=16)
    errors = heldout_errors(model, trajectory_features(env, trajectories["states"]), trajectories["actions"])
    e = {k: "-" if v is None else f"{1e3 * v:.0f}" for k, v in errors.items()}  # mm
    print(f"state dynamics trained in {fit_seconds:.0f} s; held-out cube error (median, mm), model / cube stays, "
          f"after 1 and {HORIZON} blocks: " + "; ".join(
              f"{name} ({errors[f'windows{sub}']}) {e[f'cube_after_1{sub}']} / {e[f'cube_stays_after_1{sub}']}, "
              f"{e[f'cube_after_{HORIZON}{sub}']} / {e[f'cube_stays_after_{HORIZON}{sub}']}"
              for name, sub in (("all windows", ""), ("the cube moved 4 cm", "_moved"), ("lifted", "_lifted")))
          + f"; effector {e['effector_after_1']}, {e[f'effector_after_{HORIZON}']}", flush=True)
    if sweep.saved is not None:
        same_fit(sweep.saved, data, errors, args.json)
    sweep.fixed = {"data": data, "fit_seconds": fit_seconds, "heldout_errors": errors}
    for search in searches:
        for w in args.effector_weight:
            key = run_key(search[0], w)
            done = sweep.finished(key)
            if done is not None:
                print(f"effector weight {w}, search {json.dumps(search[0])}: finished in {args.json}, kept", flush=True)
            else:
                done = run_pairs(env, pairs, model, w, args, trajectories, search, sweep=sweep, key=key)
            sweep.run_done(key, done)


# the arguments a resumed file may differ in: what it is named, and which runs the sweep lists
RESUMABLE = {"json", "resume", "search", "effector_weight"}


def same_fit(saved: dict, data: dict, errors: dict, path) -> None:
    """Refuses to resume when the refitted reference is not the one ``path``'s runs planned with:
    another collection (its summary), or other held-out errors (to a micrometre)."""
    if not (saved.get("runs") or saved.get("unfinished")):
        return
    theirs = saved.get("heldout_errors", {})
    same = set(theirs) == set(errors) and all(
        (a is None) == (b is None) and (a is None or abs(a - b) < 1e-6) for a, b in ((errors[k], theirs[k]) for k in errors))
    if saved.get("data") != json.loads(json.dumps(data)) or not same:
        raise SystemExit(f"--resume: the refitted cube reference differs from the one {path}'s runs planned with "
                         "(another collection, machine or dtype): rerun without --resume into a new file")


def run_pairs(env, pairs, model, effector_weight, args, trajectories, search=({}, {}),
              sweep: SweepFile | None = None, key: str | None = None) -> dict:
    """Plays every pair with one cost and one ``search`` (the planner's keywords as given, and
    ``search_settings`` of them); prints each episode and the totals, returns them. With a
    ``sweep`` file each episode is written to it as it ends, and those its unfinished run ``key``
    already holds are kept, not replayed (each episode is seeded by its pair alone)."""
    given, settings = search
    outcomes = []
    played = sweep.played(key) if sweep is not None else {}
    for record in pairs:
        kept = played.get((record["seed"], record["episode"]))
        if kept is not None:
            outcomes.append(kept)
            print(f"seed {record['seed']} episode {record['episode']}: played before, kept", flush=True)
            continue
        start, goal = np.asarray(record["start_state"], float), np.asarray(record["goal_state"], float)
        seed = args.seed + 1000 * record["seed"] + record["episode"]
        read = ReadingNoise(*args.reading_noise, seed=seed) if args.reading_noise else None
        env.set_state(goal)
        goal_features = env_features(env) if read is None else read(env_features(env))
        cost = CubeReferenceCost(model, goal_features, effector_weight, args.schedule)
        t0 = time.time()
        out = reference_episode(env, start, goal, cost, cycles=args.cycles, seed=seed, read=read, **settings)
        out.update(seed=record["seed"], episode=record["episode"], seconds=time.time() - t0,
                   kind=pair_kind(start[CUBE_QPOS][2], goal[CUBE_QPOS][2]),
                   recorded_success=record.get("success"))  # None: a pairs file's pair, never played
        plan = expert_plan(trajectories, start)
        check = ""
        if plan is not None:
            out["plans"] = plan_check(env, start, goal, cost, plan, seed)
            e, c = out["plans"]["expert"], out["plans"]["cem"]
            check = (f"; cube error (mm) predicted / played: expert's plan {1e3 * e['predicted_error']:.0f} / "
                     f"{1e3 * e['played_error']:.0f}, CEM's first {1e3 * c['predicted_error']:.0f} / {1e3 * c['played_error']:.0f}")
        outcomes.append(out)
        if sweep is not None:
            sweep.episode_done(key, out)
        print(f"seed {out['seed']} episode {out['episode']} ({out['kind']}): {'solved' if out['success'] else 'failed'} "
              f"in {out['cycles']} cycles, cube {1e3 * out['final_distance']:.0f} mm off, "
              f"{'lifted' if out['lifted'] else 'never lifted'}{check}; {out['seconds']:.1f} s", flush=True)
    failing = [o["seconds"] for o in outcomes if not o["success"]]
    kinds = {}
    for o in outcomes:
        k = kinds.setdefault(o["kind"], {"episodes": 0, "success": 0, "lifted": 0})
        k["episodes"] += 1
        k["success"] += o["success"]
        k["lifted"] += o["lifted"]
    checked = [o["plans"] for o in outcomes if "plans" in o]
    totals = {"episodes": len(outcomes), "success": sum(o["success"] for o in outcomes),
              "success_within_10_cycles": sum(o["success"] and o["cycles"] <= 10 for o in outcomes),
              "lifted": sum(o["lifted"] for o in outcomes), "kinds": kinds,
              "recorded_success": sum(bool(o["recorded_success"]) for o in outcomes),
              "recorded_played": sum(o["recorded_success"] is not None for o in outcomes),
              "expert_plans_found": len(checked),
              "expert_plan_played_success": sum(c["expert"]["played_error"] <= SUCCESS_RADIUS for c in checked),
              "expert_plan_cheaper_than_cem": sum(c["expert"]["cost"] < c["cem"]["cost"] for c in checked),
              "seconds_per_failing_episode": float(np.mean(failing)) if failing else None,
              "cpu": torch.backends.cpu.get_cpu_capability()}
    n = totals["episodes"]
    print(f"state reference of {args.data}, effector weight {effector_weight}, {args.schedule}"
          + (f", search {json.dumps(given)}" if given else "") + f": {totals['success']}/{n} "
          f"solved ({totals['success_within_10_cycles']}/{n} within 10 cycles), the cube lifted in {totals['lifted']}/{n}; "
          + ", ".join(f"{k} {v['success']}/{v['episodes']}" for k, v in sorted(kinds.items()))
          + (f"; the recorded episodes: {totals['recorded_success']}/{totals['recorded_played']}"
             if totals["recorded_played"] else "; the pairs were never played"), flush=True)
    if checked:
        print(f"expert's plans: {totals['expert_plan_played_success']}/{len(checked)} succeed played open loop, "
              f"{totals['expert_plan_cheaper_than_cem']}/{len(checked)} cheaper under the model than CEM's first plan",
              flush=True)
    return {"effector_weight": effector_weight, "schedule": args.schedule, "search": given, "totals": totals,
            "episodes": outcomes}


if __name__ == "__main__":
    main()
