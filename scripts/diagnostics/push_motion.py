"""How each arm moved the agent and the block in push episodes, from evaluation records.

    python -m scripts.diagnostics.push_motion results/history/cpu_pusht
    python -m scripts.diagnostics.push_motion results/history/cpu_pushobj --starts

Success and the mean final distance can disagree (an arm that succeeds more often can still
end farther from the goal on average). This reads the executed states of every PushT / PushObj
record (``[agent x, y, block x, y, angle, agent vx, vy]``, one per cycle) and prints, per arm:
the agent's path length, how far the block was displaced from its start, how much closer to
the goal position it ended (negative: closer), and the success rate. ``--starts`` prints instead,
per condition, how far each episode's block starts from its goal (position and angle): the
pairs are the same for every arm, so this is what makes one condition harder than another.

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

import envs
from sandwich_rl.evaluation import RecordStore

PUSH_TASKS = tuple(t for t in envs.list_tasks() if envs.get_task(t).simulator == "push")  # states [agent xy, block xy, angle]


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


def start_distances(records) -> dict[str, dict[str, float]]:
    """Per condition: mean block-goal distance (px) and angle difference (degrees) at the start.

    Each (condition, seed, episode) counts once: every arm plays the same pairs.

    Examples:
        >>> rec = {"condition": "pushobj/I", "seed": 0, "episode": 0,
        ...        "start_state": [0, 0, 10, 10, 0.5, 0, 0], "goal_state": [0, 0, 13, 14, 0, 0, 0]}
        >>> start_distances([rec, {**rec, "arm": "sandwich"}])["pushobj/I"]
        {'episodes': 1, 'block_goal_px': 5.0, 'angle_deg': 28.6}
    """
    pairs = {}
    for r in records:
        if r["condition"].split("/")[0] in PUSH_TASKS:
            pairs[(r["condition"], r["seed"], r["episode"])] = (np.asarray(r["start_state"], float),
                                                                np.asarray(r["goal_state"], float))
    per = defaultdict(list)
    for (condition, _, _), (start, goal) in pairs.items():
        angle = abs((start[4] - goal[4] + np.pi) % (2 * np.pi) - np.pi)
        per[condition].append((np.linalg.norm(start[2:4] - goal[2:4]), np.degrees(angle)))
    return {c: {"episodes": len(v), "block_goal_px": round(float(np.mean(v, axis=0)[0]), 1),
                "angle_deg": round(float(np.mean(v, axis=0)[1]), 1)} for c, v in sorted(per.items())}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("runs", nargs="+", type=Path, help="evaluation run directories")
    p.add_argument("--starts", action="store_true", help="per condition, how far the blocks start from their goals")
    args = p.parse_args(argv)
    records = [r for run in args.runs for r in RecordStore(run).load()]
    if args.starts:
        starts = start_distances(records)
        if not starts:
            raise SystemExit(f"no PushT / PushObj records under {[str(r) for r in args.runs]}")
        print("| condition | episodes | block-goal distance at start (px) | angle to goal (deg) |")
        print("|---|---|---|---|")
        for condition, m in starts.items():
            print(f"| {condition} | {m['episodes']} | {m['block_goal_px']:.1f} | {m['angle_deg']:.1f} |")
        return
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
