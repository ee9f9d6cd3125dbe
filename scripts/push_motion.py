"""How each arm moved the agent and the block in push episodes, from evaluation records.

    python -m scripts.push_motion results/cpu/pusht

Success and the mean final distance can disagree (an arm that succeeds more often can still
end farther from the goal on average). This reads the executed states of every PushT / PushObj
record (``[agent x, y, block x, y, angle, agent vx, vy]``, one per cycle) and prints, per arm:
the agent's path length, how far the block was displaced from its start, how much closer to
the goal position it ended (negative: closer), and the success rate.

Examples:
    >>> rec = {"condition": "pusht/none", "arm": "frozen", "success": False,
    ...        "states": [[0, 0, 10, 10, 0, 0, 0], [3, 4, 13, 14, 0, 0, 0]],
    ...        "goal_state": [0, 0, 13, 10, 0, 0, 0]}
    >>> motion_by_arm([rec])["frozen"]
    {'episodes': 1, 'agent_path': 5.0, 'block_moved': 5.0, 'goal_distance_change': 1.0, 'success': 0.0}
"""
from __future__ import annotations

import argparse
from collections import defaultdict
from pathlib import Path

import numpy as np

from sandwich_rl.evaluation import RecordStore

PUSH_TASKS = ("pusht", "pushobj")


def motion_by_arm(records) -> dict[str, dict[str, float]]:
    """Per-arm means of agent path length, block displacement and change in block-goal distance."""
    per = defaultdict(list)
    for r in records:
        if r["condition"].split("/")[0] not in PUSH_TASKS:
            continue
        states, goal = np.asarray(r["states"], float), np.asarray(r["goal_state"], float)
        agent_path = np.linalg.norm(np.diff(states[:, :2], axis=0), axis=1).sum()
        block_moved = np.linalg.norm(states[-1, 2:4] - states[0, 2:4])
        change = np.linalg.norm(states[-1, 2:4] - goal[2:4]) - np.linalg.norm(states[0, 2:4] - goal[2:4])
        per[r["arm"]].append((agent_path, block_moved, change, float(r["success"])))
    keys = ("agent_path", "block_moved", "goal_distance_change", "success")
    return {arm: {"episodes": len(v), **{k: round(float(m), 3) for k, m in zip(keys, np.mean(v, axis=0))}}
            for arm, v in per.items()}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("runs", nargs="+", type=Path, help="evaluation run directories")
    args = p.parse_args(argv)
    records = [r for run in args.runs for r in RecordStore(run).load()]
    table = motion_by_arm(records)
    if not table:
        raise SystemExit(f"no PushT / PushObj records under {[str(r) for r in args.runs]}")
    print("| arm | episodes | agent path (px) | block displaced (px) | block-goal distance change (px) | success |")
    print("|---|---|---|---|---|---|")
    for arm, m in sorted(table.items()):
        print(f"| {arm} | {m['episodes']} | {m['agent_path']:.0f} | {m['block_moved']:.1f} | "
              f"{m['goal_distance_change']:+.1f} | {100 * m['success']:.1f}% |")


if __name__ == "__main__":
    main()
