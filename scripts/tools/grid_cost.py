"""What a recorded grid would cost in core-hours under another planning variant, from the cycles
its records played and the time per cycle ``benchmarks/bench_episode.py`` measured per task.

    python -m scripts.tools.grid_cost results/cpu --bench results/bench/bench_episode20_maze.json results/bench/bench_episode20_push.json \
        [--tasks medium_maze diverse_maze pusht pushobj]

For every task of the grid: the episodes, the cycles they played and the core-hours their records
took (the sum of ``wall_time``), then the same cycles at each variant's measured milliseconds per
cycle (the mean over the benchmark's arms for that task; a task the benchmark did not measure
takes the mean ratio to fp32 of those it did, marked ``*``). The fp32 column is the check that
the benchmark's cycles cost what the grid's did; the others are projections, not played grids
(an episode that succeeds earlier plays fewer cycles, so they are an upper bound when a variant
plans as well). Compiling, paid once per worker process and model type, is not included.
"""
from __future__ import annotations

import argparse
import json
import statistics
from collections import defaultdict
from pathlib import Path

from sandwich_rl.evaluation import RecordStore


def grid_cycles(grid: Path) -> dict:
    """Per task: episodes, cycles played and recorded core-hours of every run directory under ``grid``."""
    out = defaultdict(lambda: {"episodes": 0, "cycles": 0, "hours": 0.0})
    for records in sorted(grid.rglob("records")):
        for r in RecordStore(records.parent).load():
            row = out[r["condition"].split("/")[0]]
            row["episodes"] += 1
            row["cycles"] += r["cycles_used"]
            row["hours"] += r["wall_time"] / 3600
    return dict(out)


def cycle_costs(bench_files: list[Path]) -> dict:
    """Per task and variant: the mean over arms of the measured milliseconds per cycle."""
    per = defaultdict(list)
    for f in bench_files:
        for r in json.loads(f.read_text())["rows"]:
            per[(r["condition"].split("/")[0], r["dtype"])].append(r["ms_per_cycle"])
    return {key: statistics.mean(v) for key, v in per.items()}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("grid", type=Path)
    p.add_argument("--bench", type=Path, nargs="+", required=True, help="bench_episode.py --json files")
    p.add_argument("--tasks", nargs="+", help="only these tasks (e.g. Tables I-II without the cube)")
    args = p.parse_args(argv)
    tasks, costs = grid_cycles(args.grid), cycle_costs(args.bench)
    if args.tasks:
        unknown = sorted(set(args.tasks) - set(tasks))
        if unknown:
            raise SystemExit(f"--tasks {unknown}: not in {args.grid} (it holds {sorted(tasks)})")
        tasks = {t: row for t, row in tasks.items() if t in args.tasks}
    variants = sorted({v for _, v in costs}, key=lambda v: (v != "float32", v))
    ratios = {v: statistics.mean(costs[t, v] / costs[t, "float32"] for t, w in costs if w == v and (t, "float32") in costs)
              for v in variants}
    print("| task | episodes | cycles | recorded core-hours | " + " | ".join(f"{v} core-hours" for v in variants) + " |")
    print("|---|---|---|---|" + "---|" * len(variants))
    totals = defaultdict(float)
    for task, row in sorted(tasks.items()):
        cells = []
        for v in variants:
            measured = (task, v) in costs
            ms = costs[task, v] if measured else None
            if ms is None and (task, "float32") in costs:
                ms, measured = costs[task, "float32"] * ratios[v], False
            hours = row["cycles"] * ms / 3.6e6 if ms is not None else row["hours"] * ratios[v]
            totals[v] += hours
            cells.append(f"{hours:.2f}" + ("" if measured else "*"))
        totals["recorded"] += row["hours"]
        print(f"| {task} | {row['episodes']} | {row['cycles']} | {row['hours']:.2f} | " + " | ".join(cells) + " |")
    print(f"| all | {sum(r['episodes'] for r in tasks.values())} | {sum(r['cycles'] for r in tasks.values())} | "
          f"{totals['recorded']:.2f} | " + " | ".join(f"{totals[v]:.2f}" for v in variants) + " |")
    return dict(totals)


if __name__ == "__main__":
    main()
