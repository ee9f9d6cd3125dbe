"""Where a cube plan takes the gripper: CEM's saved plans and the expert's blocks, replayed.

    python -m scripts.diagnostics.cube_plan_replay results/reference/search/diagnose_cube_pickups_plans.json.gz \\
        --buffer data/cube_500/heldout

Reads a ``diagnose_planning --task cube --json`` file (each pair names its window and keeps CEM's
whole plan), replays CEM's plan and the expert's 5 recorded blocks from the window's start in the
simulator, and prints, for each, the effector's closest approach to the cube (mm), the gripper's
opening there, and the highest the cube rises (m) (``diagnose_planning``'s :func:`cube_approach`).
A diagnosis run now records these itself; this reads the files written before it did.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from envs.cube import CubeEnv
from sandwich_rl.data import load_buffer
from scripts.diagnostics.diagnose_planning import cube_approach, print_approach, read_diagnosis


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("diagnosis", type=Path, help="a diagnose_planning --task cube --json file (plain or .gz)")
    p.add_argument("--buffer", type=Path, required=True, help="the held-out buffer the diagnosis drew its windows from")
    args = p.parse_args(argv)
    pairs = read_diagnosis(args.diagnosis)["pairs"]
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
        out["cem"].append(cube_approach(env, start, np.asarray(pair["plan"])))
        out["expert"].append(cube_approach(env, start, rows["action"][i : i + len(pair["plan"])].numpy()))
    print(f"{args.diagnosis}: {len(pairs)} windows")
    for name, runs in out.items():
        print_approach(name, runs)
    return out


if __name__ == "__main__":
    main()
