"""Where a cube plan takes the gripper: CEM's saved plans and the expert's blocks, replayed.

    python -m scripts.diagnostics.cube_plan_replay results/reference/search/diagnose_cube_pickups_plans.json \\
        --buffer data/cube_500/heldout

Reads a ``diagnose_planning --task cube --json`` file (each pair names its window and keeps CEM's
whole plan), replays CEM's plan and the expert's 5 recorded blocks from the window's start in the
simulator, and prints, for each, the effector's closest approach to the cube (mm), the gripper's
opening there, and the highest the cube rises (m). A plan the model prices as a pick-up that never
brings the effector to the cube is one the model is wrong about, not one the search missed.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from envs.cube import CUBE_QPOS, CubeEnv
from sandwich_rl.data import load_buffer


def replay(env: CubeEnv, start: np.ndarray, plan: np.ndarray) -> dict:
    """``plan`` ``(blocks, frameskip, 5)`` played from ``start``: the effector's closest approach to
    the cube after any block (m), the gripper's opening there, and the cube's highest centre (m)."""
    env.set_state(start)
    after = []
    for block in plan:
        for action in block:
            env.step_low_level(np.asarray(action))
        state, proprio = env.get_state(), env.proprio()
        after.append((float(np.linalg.norm(proprio[0:3] - state[CUBE_QPOS])), float(proprio[4]), float(state[CUBE_QPOS][2])))
    closest = int(np.argmin([a[0] for a in after]))
    return {"closest_m": after[closest][0], "gripper_at_closest": after[closest][1], "highest_m": max(a[2] for a in after)}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("diagnosis", type=Path, help="a diagnose_planning --task cube --json file")
    p.add_argument("--buffer", type=Path, required=True, help="the held-out buffer the diagnosis drew its windows from")
    args = p.parse_args(argv)
    pairs = json.loads(args.diagnosis.read_text())["pairs"]
    if not pairs or "plan" not in pairs[0] or "window" not in pairs[0]:
        raise SystemExit(f"{args.diagnosis}: no saved plans (diagnose_planning --task cube --json writes them)")
    rb = load_buffer(args.buffer)
    rows = rb.storage.get(torch.arange(len(rb)))
    where = {(int(e), int(s)): i for i, (e, s) in enumerate(zip(rows["episode"].tolist(), rows["step"].tolist()))}
    env = CubeEnv(image_size=16)
    out = {"cem": [], "expert": []}
    for pair in pairs:
        i = where[tuple(pair["window"])]  # the window's start row; the expert's blocks are its next five actions
        start = rows["state"][i].numpy()
        out["cem"].append(replay(env, start, np.asarray(pair["plan"])))
        out["expert"].append(replay(env, start, rows["action"][i : i + len(pair["plan"])].numpy()))
    print(f"{args.diagnosis}: {len(pairs)} windows")
    for name, runs in out.items():
        closest = [1e3 * r["closest_m"] for r in runs]
        print(f"  {name:6s} effector's closest approach to the cube: median {np.median(closest):.0f} mm "
              f"({sum(c <= 10 for c in closest)}/{len(runs)} within 1 cm); gripper opening there, median "
              f"{np.median([r['gripper_at_closest'] for r in runs]):.2f}; the cube's highest centre, median "
              f"{np.median([r['highest_m'] for r in runs]):.3f} m")
    return out


if __name__ == "__main__":
    main()
