"""The start/goal pairs a grid's episodes are played from, written without playing them.

    python -m scripts.tools.pairs --conditions cube/none --seeds 0 1 2 3 4 --episodes 10 --out results/pairs
    python -m scripts.diagnostics.cube_reference --pairs results/pairs/records/cube__none/pairs/seed*.jsonl ...

Episode ``e`` of seed ``s`` of every arm starts from the same pair: the condition's env seeded
with ``episode_seed(s, e)`` and the goal source beside ``--checkpoints/<model>``
(:func:`envs.benchmark.episode_pairs`). This writes those pairs as one cell file per seed,
``OUT/records/<condition>/pairs/seed<s>.jsonl`` (arm ``pairs``; the fields ``start_state``,
``goal_state`` and, where the env redraws starts already at their goal, ``excluded_starts``),
which the state references' ``--pairs`` read like a played cell's records: a planner study can
replay 50 or 250 pairs of a condition before any pixel model has played them, and a grid played
later from the same checkpoint starts from the same pairs. Cells already written are kept.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from tqdm import tqdm

import envs
from envs.benchmark import episode_pairs
from sandwich_rl.evaluation import RecordStore


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--conditions", nargs="+", required=True, help="conditions (envs.list_conditions())")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0])
    parser.add_argument("--episodes", type=int, default=50, help="pairs per seed")
    parser.add_argument("--checkpoints", type=Path, default=Path("checkpoints"),
                        help="the directory of checkpoints whose goal sources draw the pairs")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error(f"--episodes must be at least 1, got {args.episodes}")
    try:
        conditions = [envs.get_condition(c) for c in args.conditions]
    except (KeyError, ValueError) as e:
        parser.error(f"--conditions: {e}")
    store = RecordStore(args.out)
    cells = [(c, s) for c in conditions for s in args.seeds]
    for condition, seed in tqdm(cells, desc="pairs", unit="cell"):
        have = store.cell(condition.name, "pairs", seed)
        if all(e in have for e in range(args.episodes)):
            continue
        for pair in episode_pairs(condition, args.checkpoints, seed, args.episodes):
            if pair["episode"] not in have:
                store.write(pair)
        print(f"{store.cell_file(condition.name, 'pairs', seed)}: {args.episodes} pairs", flush=True)


if __name__ == "__main__":
    main()
