"""Is a planning failure the search's or the model's? CEM's plan against the expert's actions.

    python -m scripts.diagnostics.diagnose_planning checkpoints/pusht --buffer data/pusht_slow/heldout --task pusht

For ``--pairs`` held-out windows of 8 rows (2 context rows, the start, and the goal 5 blocks
later, as the push protocol draws them), plans once with the task's CEM planner (horizon 5:
the plan ends where the goal is), then compares under the planner's own cost:

- the expert's recorded 5 blocks, which reach the goal in the simulator by construction;
- CEM's plan, which is also executed open-loop in the simulator from the start state;
- 64 uniformly random sequences (scale).

If CEM's plan costs less than the expert's but misses the goal in the simulator, the cost or
the model is wrong (the latent distance does not rank outcomes, or the predictions are
exploited); if the expert's costs less, the search did not find it. For the push tasks every
plan is also executed in the simulator and the model's last predicted latent compared with the
encoding of the frame actually reached: an error much larger on CEM's (or random) plans than on
the expert's means CEM goes where the model is wrong (actions unlike the training data's).
Prints both fractions, median costs and the simulated outcome of CEM's plans (push tasks:
block position and angle and agent position errors, success; the cube: the cube's distance to the
goal's, success, whether the plan ends with the cube in the air, the effector's closest approach to
the cube and the cube's highest point, for CEM's plan and the expert's).

On the cube, ``--kind "table -> air"`` keeps the windows of one kind (where the start's and the
goal's cube are: table or air), e.g. the pick-ups, which a model must price right to grasp:

    python -m scripts.diagnostics.diagnose_planning checkpoints/cube --buffer data/cube_500/heldout --task cube \
        --kind "table -> air" --pairs 16

``--bang-gripper`` (the cube) snaps every sampled gripper command to -1 or +1 (its sign) before the
model sees it, as OGBench's oracle commands it: the search then proposes no half-closed gripper the
data never show.

``--json`` writes every pair (costs, errors, outcomes and, on the cube, CEM's whole plan); a name
ending in ``.gz`` writes it gzip-compressed (the plans make a cube file ~50 KB, ~10 KB packed),
and :func:`read_diagnosis` reads either.
"""
from __future__ import annotations

import argparse
import gzip
import json
import math
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data.replay_buffers import SliceSampler

from sandwich_rl import JEPAWorldModel, LatentCEMPlanner
from sandwich_rl.data import load_buffer
from envs import get_task, list_tasks


def window_td(w: TensorDict, has_proprio: bool) -> TensorDict:
    """Planner input from an 8-row window: rows 0-1 context, row 2 start, row 7 goal."""
    td = TensorDict(pixels=w["pixels"][2], goal_pixels=w["pixels"][7],
                    context=TensorDict(pixels=w["pixels"][:2], action=w["action"][:2], batch_size=[2]))
    if has_proprio:
        td["proprio"], td["goal_proprio"] = w["proprio"][2], w["proprio"][7]
        td["context", "proprio"] = w["proprio"][:2]
    return td


def simulate(env, start, plan, after_block=None) -> np.ndarray:
    """Executes ``plan`` (blocks of low-level actions) open-loop from ``start``; the final state.
    ``after_block(env)``, given, is called after each block."""
    env.set_state(start)
    for block in plan:
        for action in block:
            env.step_low_level(np.asarray(action))
        if after_block is not None:
            after_block(env)
    return env.get_state()


def final_latent_errors(planner, td, env, start, plans, watch=None) -> tuple[list[tuple[float, float]], list[np.ndarray]]:
    """Per plan, the (visual, proprio) MSE between the model's last predicted latent and the
    encoding of the frame the simulator reaches (how wrong the model is where the plan goes),
    and the final simulated states. ``watch(i)``, given, is plan ``i``'s ``after_block`` callback
    for :func:`simulate` (or ``None``), so what else a plan's play records costs no second play."""
    pred_v, pred_p = planner.predict_sequences(td, plans)
    model, errors, finals = planner.model, [], []
    for i, plan in enumerate(plans.numpy()):
        finals.append(simulate(env, start, plan, watch(i) if watch is not None else None))
        pixels = torch.from_numpy(np.ascontiguousarray(env.render_frame()).copy())[None]  # (1, H, W, 3)
        proprio = torch.as_tensor(env.proprio(), dtype=torch.float32)[None]
        with torch.inference_mode():
            z_v, z_p = model.encode_obs(pixels, proprio if model.config.has_proprio else None)
        err_p = float((pred_p[i, -1] - z_p[0]).pow(2).mean()) if z_p is not None else float("nan")
        errors.append((float((pred_v[i, -1] - z_v[0]).pow(2).mean()), err_p))
    return errors, finals


def push_outcome(final, goal) -> dict:
    from envs.push import push_success

    angle = abs((final[4] - goal[4] + math.pi) % (2 * math.pi) - math.pi)
    return {"block_err_px": float(np.linalg.norm(final[2:4] - goal[2:4])), "angle_err": float(angle),
            "agent_err_px": float(np.linalg.norm(final[0:2] - goal[0:2])),
            "success": bool(push_success(final, goal))}


def cube_outcome(env, final, goal) -> dict:
    """The cube's distance (m) to the goal's after a plan, the env's success, and whether the cube
    ends in the air (its centre 1 cm above resting on the table, as the windows' kinds are told)."""
    from envs.cube import CUBE_QPOS
    from scripts.diagnostics.cube_outcomes import cube_place

    return {"cube_err_m": float(np.linalg.norm(final[CUBE_QPOS] - goal[CUBE_QPOS])),
            "success": env.is_success(final, goal),
            "in_air": cube_place(float(final[CUBE_QPOS][2])) == "air"}


class CubeApproach:
    """An ``after_block`` callback for :func:`simulate` that reads, after every block, the effector's
    distance to the cube, the gripper's opening and the cube's height; :meth:`summary` gives
    :func:`cube_approach`'s record."""

    def __init__(self) -> None:
        self.after: list[tuple[float, float, float]] = []

    def __call__(self, env) -> None:
        from envs.cube import CUBE_QPOS

        state, proprio = env.get_state(), env.proprio()
        self.after.append((float(np.linalg.norm(proprio[0:3] - state[CUBE_QPOS])), float(proprio[4]),
                           float(state[CUBE_QPOS][2])))

    def summary(self) -> dict:
        closest = int(np.argmin([a[0] for a in self.after]))
        return {"closest_m": self.after[closest][0], "gripper_at_closest": self.after[closest][1],
                "highest_m": max(a[2] for a in self.after)}


def cube_approach(env, start: np.ndarray, plan: np.ndarray) -> dict:
    """``plan`` ``(blocks, frameskip, 5)`` played from ``start``: the effector's closest approach to
    the cube after any block (``closest_m``), the gripper's opening there, and the cube's highest
    centre (m). A plan priced as a pick-up that never brings the effector to the cube is one the
    model is wrong about, not one the search missed."""
    watch = CubeApproach()
    simulate(env, start, plan, watch)
    return watch.summary()


def print_approach(name: str, runs: list[dict]) -> None:
    """One line of :func:`cube_approach`'s medians over ``runs``."""
    closest = [1e3 * r["closest_m"] for r in runs]
    print(f"  {name:6s} effector's closest approach to the cube: median {np.median(closest):.0f} mm "
          f"({sum(c <= 10 for c in closest)}/{len(runs)} within 1 cm); gripper opening there, median "
          f"{np.median([r['gripper_at_closest'] for r in runs]):.2f}; the cube's highest centre, median "
          f"{np.median([r['highest_m'] for r in runs]):.3f} m")


class BangGripperPlanner(LatentCEMPlanner):
    """The planner with the cube's gripper command (the last action dimension) snapped to its sign."""

    def to_actions(self, units: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        units, actions = super().to_actions(units)
        actions = actions.clone()
        actions[..., -1] = torch.where(actions[..., -1] >= 0, 1.0, -1.0)
        loc, scale = self._action_units()
        return (actions - loc) / scale, actions


def write_diagnosis(path: Path, diagnosis: dict) -> None:
    """``diagnosis`` as JSON at ``path``; gzip-compressed (reproducibly: no timestamp) when the
    name ends in ``.gz``."""
    text = json.dumps(diagnosis, indent=1)
    if path.suffix == ".gz":
        path.write_bytes(gzip.compress(text.encode(), compresslevel=9, mtime=0))
    else:
        path.write_text(text)


def read_diagnosis(path: Path) -> dict:
    """A ``--json`` file, plain or ``.gz``.

        >>> import tempfile; from pathlib import Path
        >>> f = Path(tempfile.mkdtemp()) / "d.json.gz"; write_diagnosis(f, {"pairs": [{"cem": 1.0}]})
        >>> read_diagnosis(f)["pairs"]
        [{'cem': 1.0}]
    """
    data = path.read_bytes()
    return json.loads(gzip.decompress(data) if path.suffix == ".gz" else data)


def window_kind(w: TensorDict) -> str:
    """``"table -> air"`` and the like: where a cube window's start (row 2) and goal (row 7) hold the cube."""
    from envs.cube import CUBE_QPOS
    from scripts.diagnostics.cube_outcomes import pair_kind

    return pair_kind(*(float(w["state"][r][CUBE_QPOS][2]) for r in (2, 7)))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("checkpoint")
    p.add_argument("--buffer", required=True, help="held-out buffer of recipes/collect.py")
    p.add_argument("--task", default="pusht", choices=list_tasks())
    p.add_argument("--pairs", type=int, default=20)
    p.add_argument("--planning", type=json.loads, default={}, help="JSON planner arguments over the task's")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=Path, help="write every pair's costs, model errors and outcomes here")
    p.add_argument("--kind", choices=["table -> table", "table -> air", "air -> table", "air -> air"],
                   help="the cube: only windows of this kind (where the start's and the goal's cube are)")
    p.add_argument("--bang-gripper", action="store_true",
                   help="the cube: snap each sampled gripper command to -1 or +1, as the oracle's data hold it")
    args = p.parse_args(argv)
    if args.kind and args.task != "cube":
        p.error("--kind reads where the cube is: it needs --task cube")
    if args.bang_gripper and args.task != "cube":
        p.error("--bang-gripper snaps the cube's gripper command: it needs --task cube")
    torch.set_num_threads(1)
    wm = JEPAWorldModel.from_checkpoint(args.checkpoint)
    drawn = args.pairs * (8 if args.kind else 1)  # a kind is a share of the windows: draw more, keep those
    rb = load_buffer(args.buffer, SliceSampler(slice_len=8, traj_key="episode"), 8 * drawn)
    torch.manual_seed(args.seed)
    windows = rb.sample().reshape(drawn, 8)
    if args.kind:  # distinct windows of the kind (the sampler draws with replacement)
        kept = {}
        for w in windows:
            if window_kind(w) == args.kind:
                kept.setdefault((int(w["episode"][2]), int(w["step"][2])), w)
        if not kept:
            raise SystemExit(f"{args.buffer}: no {args.kind!r} window among {drawn} drawn")
        windows = torch.stack(list(kept.values())[: args.pairs])
        args.pairs = len(windows)
    push = args.task in ("pusht", "pushobj")
    cube_env = None
    if args.task == "cube":
        from envs.cube import CubeEnv

        cube_env = CubeEnv(image_size=wm.config.image_size)
    envs_by_shape = {}
    rows = []
    gen = torch.Generator().manual_seed(args.seed)
    for i in range(args.pairs):
        w = windows[i]
        td = window_td(w, wm.config.has_proprio)
        planner_class = BangGripperPlanner if args.bang_gripper else LatentCEMPlanner
        planner = planner_class(wm, seed=args.seed + i, **{**get_task(args.task).planning, **args.planning})
        planner(td.clone())
        full_plan = planner.plan  # (horizon, frameskip, action_in): the whole plan, not only its first block
        planner.cycle = 0  # score with the weights of the call that planned
        expert = w["action"][2:7]
        random = torch.rand(64, *expert.shape, generator=gen) * 2 - 1
        costs = planner.sequence_cost(td, torch.cat([full_plan[None], expert[None], random]))
        row = {"cem": float(costs[0]), "expert": float(costs[1]), "random": float(costs[2:].median())}
        if "step" in w.keys():  # which window: its trajectory and its start's step
            row["window"] = [int(w["episode"][2]), int(w["step"][2])]
        env = cube_env
        if push:
            from envs.push import SHAPES, PushEnv

            shape = SHAPES[int(w["layout"][2])]  # the collector records the block shape as the variant
            env = envs_by_shape.setdefault(shape, PushEnv(shape, image_size=wm.config.image_size))
        if env is not None:  # every plan executed open loop in the simulator
            start, goal = w["state"][2].numpy(), w["state"][7].numpy()
            approach = [CubeApproach(), CubeApproach()]  # CEM's plan and the expert's (the cube's reading)
            errors, finals = final_latent_errors(planner, td, env, start,
                                                 torch.cat([full_plan[None], expert[None], random[:8]]),
                                                 watch=None if push else (lambda i: approach[i] if i < 2 else None))
            row["err_cem"], row["err_expert"], *rnd = errors
            row["err_random"] = tuple(np.median(rnd, axis=0))
            if push:
                row.update(push_outcome(finals[0], goal))  # CEM's plan, executed
            else:
                row.update(cube_outcome(env, finals[0], goal), kind=window_kind(w), **approach[0].summary())
                row["expert_outcome"] = {**cube_outcome(env, finals[1], goal), **approach[1].summary()}
                row["plan"] = [[[round(float(a), 4) for a in step] for step in block] for block in full_plan]  # replayable
        rows.append(row)
    cem_lower = np.mean([r["cem"] < r["expert"] for r in rows])
    med = lambda k: float(np.median([r[k] for r in rows]))  # noqa: E731
    print(f"{args.checkpoint} on {args.pairs} held-out pairs of {args.buffer} ({args.task}, "
          f"planning {json.dumps({**get_task(args.task).planning, **args.planning})})")
    print(f"  median cost: CEM plan {med('cem'):.4f}   expert {med('expert'):.4f}   random {med('random'):.4f}")
    print(f"  CEM's plan costs less than the expert's in {100 * cem_lower:.0f}% of pairs")
    if push:
        print(f"  CEM's plan executed open-loop: success {100 * np.mean([r['success'] for r in rows]):.0f}%, "
              f"median block error {med('block_err_px'):.0f} px, angle {med('angle_err'):.2f} rad, "
              f"agent {med('agent_err_px'):.0f} px from its goal position")
    elif cube_env is not None:
        for name, outs in (("CEM's plan", rows), ("the expert's", [r["expert_outcome"] for r in rows])):
            print(f"  {name} executed open-loop: success {100 * np.mean([o['success'] for o in outs]):.0f}%, "
                  f"the cube in the air at its end in {100 * np.mean([o['in_air'] for o in outs]):.0f}%, median cube "
                  f"error {1e3 * float(np.median([o['cube_err_m'] for o in outs])):.0f} mm")
        print_approach("CEM", rows)
        print_approach("expert", [r["expert_outcome"] for r in rows])
    if push or cube_env is not None:
        err = lambda k, j: float(np.median([r[k][j] for r in rows]))  # noqa: E731
        print("  model error at the plan's end (MSE of the last predicted latent against the encoded frame the "
              "simulator reaches), visual / proprio:")
        for k in ("expert", "cem", "random"):
            print(f"    {k:7s} {err('err_' + k, 0):.4f} / {err('err_' + k, 1):.4f}")
        ok = [r for r in rows if r["cem"] < r["expert"]]
        if ok:
            print(f"  of the pairs where CEM beat the expert's cost, {100 * np.mean([r['success'] for r in ok]):.0f}% "
                  f"succeed in the simulator (the rest: the cost ranks a miss above the expert)")
    if args.json:
        write_diagnosis(args.json, {"args": {k: str(v) for k, v in vars(args).items()}, "pairs": rows})


if __name__ == "__main__":
    main()
