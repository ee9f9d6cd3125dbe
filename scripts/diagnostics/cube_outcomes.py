"""What happened to the cube in each kind of cube episode, from evaluation records.

    python -m scripts.diagnostics.cube_outcomes results/cpu/cube

A start (a held-out dataset state) has the cube either resting on the table or held in the air
by the gripper, and so does its goal 25 steps later. This splits every cube record by those two
facts and prints, per arm and kind: the episodes, the success rate, how often the cube ended on
the table, how often it was lifted during the episode (at a cycle boundary, the only states a
record keeps), and the mean horizontal distance the cube travelled.

Examples:
    >>> rec = {"condition": "cube/none", "arm": "frozen", "success": False,
    ...        "states": [[0.0] * 14 + [0.5, 0.0, 0.02], [0.0] * 14 + [0.5, 0.0, 0.02]],
    ...        "goal_state": [0.0] * 14 + [0.5, 0.1, 0.19]}
    >>> outcomes([rec])[("frozen", "table -> air")]
    {'episodes': 1, 'success': 0.0, 'ends_on_table': 1.0, 'lifted': 0.0, 'travel': 0.0}
"""
from __future__ import annotations

import argparse
from collections import defaultdict
from pathlib import Path

import numpy as np

from sandwich_rl.evaluation import RecordStore

RESTING_Z = 0.02  # the cube's centre when it lies on the table (half its 4 cm edge)
IN_AIR = RESTING_Z + 0.01


def lift_height(start_z: float) -> float:
    """The height (m) a cube that starts at ``start_z`` must pass to count as lifted: 1 cm above
    its start and above resting on the table."""
    return max(start_z, RESTING_Z) + 0.01


def cube_place(z: float) -> str:
    """``"air"`` or ``"table"``: where a cube whose centre is at height ``z`` (m) is."""
    return "air" if z > IN_AIR else "table"


def pair_kind(start_z: float, goal_z: float) -> str:
    """``"table -> air"`` and the like: where a pair's start and goal hold the cube (its centre's heights, m).

    Examples:
        >>> pair_kind(RESTING_Z, RESTING_Z + 0.1)
        'table -> air'
    """
    return f"{cube_place(start_z)} -> {cube_place(goal_z)}"


def outcomes(records) -> dict[tuple[str, str], dict[str, float]]:
    """``(arm, "start -> goal") -> means`` over the cube records (``start``/``goal``: table or air)."""
    from envs.cube import CUBE_QPOS

    per = defaultdict(list)
    for r in records:
        if not r["condition"].startswith("cube/"):
            continue
        cube = np.asarray(r["states"], float)[:, CUBE_QPOS]
        goal = np.asarray(r["goal_state"], float)[CUBE_QPOS]
        per[(r["arm"], pair_kind(cube[0, 2], goal[2]))].append((float(r["success"]), float(cube[-1, 2] <= IN_AIR),
                                      float((cube[1:, 2] > lift_height(cube[0, 2])).any()),
                                      float(np.linalg.norm(cube[-1, :2] - cube[0, :2]))))
    keys = ("success", "ends_on_table", "lifted", "travel")
    return {k: {"episodes": len(v), **{n: round(float(m), 3) for n, m in zip(keys, np.mean(v, axis=0))}}
            for k, v in sorted(per.items())}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("runs", nargs="+", type=Path, help="evaluation run directories")
    args = p.parse_args(argv)
    table = outcomes(r for run in args.runs for r in RecordStore(run).load())
    if not table:
        raise SystemExit(f"no cube records under {[str(r) for r in args.runs]}")
    print("| arm | cube at start -> goal | episodes | success | cube ends on the table | lifted higher | xy travel (m) |")
    print("|---|---|---|---|---|---|---|")
    for (arm, kind), m in table.items():
        print(f"| {arm} | {kind} | {m['episodes']} | {100 * m['success']:.0f}% | {100 * m['ends_on_table']:.0f}% | "
              f"{100 * m['lifted']:.0f}% | {m['travel']:.3f} |")


if __name__ == "__main__":
    main()
