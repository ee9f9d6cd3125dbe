"""Where an episode's wall time goes: planning, adaptation, simulation and rendering, encoding,
and bookkeeping, for each task, arm and planning dtype, measured in one run.

    PYTHONPATH=. python benchmarks/bench_episode.py [--episodes 3] [--conditions medium_maze/damping50x pusht/none]
        [--arms frozen sandwich] [--dtypes float32 bfloat16 bfloat16+compile] [--json OUT.json]

Each (condition, arm, dtype) plays the same paired episodes (seed 0, episodes 0..N-1, the ``cpu``
protocol, the shipped checkpoints, one torch thread) through ``envs.benchmark.run_cell``, with
timers around:

- **planning**: the CEM iterations (:meth:`sandwich_rl.LatentCEMPlanner.cem`: sampling, the
  predictor's imagined rollouts, the cost, top-k);
- **encoding**: the planner's encoding of the observation, its context and the goal;
- **adaptation**: :meth:`TestTimeAdapter.observe` and :meth:`TestTimeAdapter.step_episodes` (the buffer,
  the loss on re-encoded frames, backward and Adam; nothing for Frozen);
- **simulation + rendering**: the base environment's ``_reset``/``_step`` (physics and the frame);
- **bookkeeping**: the rest (shift transforms, tensordict traffic, records).

A ``+compile`` variant plans through :func:`torch.compile` (``evaluate.py --compile-planner``): it
first plays one untimed episode into a scratch directory, which compiles the rollout for every
context length (what each worker process pays once per model type and dtype; its wall time is
printed as "compiling"), then the timed episodes.

Shares are of the episode's wall time; "× fp32" is the wall time per episode, and per cycle,
relative to the same arm's fp32 episodes in this run (per cycle is the cleaner ratio: an episode that
reaches its goal early plays fewer cycles). Run it on an otherwise idle machine; the load average
before and after is printed with the table. With ``--json`` each finished row is written at once and
a rerun with the same arguments and file resumes after the rows already there. The first line names
the CPU, its capability and whether it computes bf16 natively (where it does not, the bf16 rows are
several times slower than fp32, not faster).
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import tempfile
import time
from collections import defaultdict
from dataclasses import replace
from pathlib import Path

import torch

from sandwich_rl.hardware import describe

ROOT = Path(__file__).resolve().parents[1]
PARTS = ("planning", "encoding", "adaptation", "simulation + rendering")


@contextlib.contextmanager
def timers(totals: dict, conditions, calls: dict | None = None):
    """Wraps the methods that make up a cycle so that their wall time adds up in ``totals`` (and
    their call counts in ``calls``, keyed ``Class.method``, when given)."""
    from envs.registry import get_condition, get_task, resolve
    from sandwich_rl import LatentCEMPlanner, TestTimeAdapter

    env_classes = {resolve(get_task(get_condition(c).task).env) for c in conditions}

    # the innermost method of each path, so that nothing counts twice (step() is step_episodes()
    # for one episode, _encode() goes through _encode_episodes())
    targets = [(LatentCEMPlanner, "cem", "planning"), (LatentCEMPlanner, "_encode_episodes", "encoding"),
               (TestTimeAdapter, "observe", "adaptation"), (TestTimeAdapter, "step_episodes", "adaptation")]
    targets += [(cls, name, "simulation + rendering") for cls in env_classes for name in ("_reset", "_step")]
    saved = []
    for cls, name, part in targets:
        original = cls.__dict__.get(name)
        if original is None:  # renamed or moved: a part would silently read zero
            raise AttributeError(f"bench_episode times {cls.__name__}.{name}, which no longer exists")

        def timed(*args, _original=original, _part=part, _key=f"{cls.__name__}.{name}", **kwargs):
            if calls is not None:
                calls[_key] = calls.get(_key, 0) + 1
            t0 = time.perf_counter()
            try:
                return _original(*args, **kwargs)
            finally:
                totals[_part] += time.perf_counter() - t0

        saved.append((cls, name, original))
        setattr(cls, name, timed)
    try:
        yield totals
    finally:
        for cls, name, original in saved:
            setattr(cls, name, original)


VARIANTS = ("float32", "bfloat16", "float32+compile", "bfloat16+compile")


def measure(condition: str, arm: str, variant: str, episodes: int) -> dict:
    from envs.benchmark import run_cell
    from sandwich_rl.evaluation import EVAL_PRESETS, RecordStore

    dtype, compiled = variant.split("+")[0], variant.endswith("+compile")
    settings = replace(EVAL_PRESETS["cpu"], episodes=episodes, seeds=(0,), threads=1, planning_dtype=dtype,
                       planning_compile=compiled)
    compiling = None
    if compiled:  # the first episode compiles; a grid's worker pays it once per model type and dtype
        with tempfile.TemporaryDirectory() as out:
            t0 = time.perf_counter()
            run_cell(condition, arm, 0, replace(settings, episodes=1), ROOT / "checkpoints", out)
            compiling = time.perf_counter() - t0
    totals: dict = defaultdict(float)
    with tempfile.TemporaryDirectory() as out, timers(totals, [condition]):
        t0 = time.perf_counter()
        run_cell(condition, arm, 0, settings, ROOT / "checkpoints", out)
        wall = time.perf_counter() - t0
        records = RecordStore(out).load()
    cycles = sum(len(r["states"]) - 1 for r in records)
    parts = {p: totals[p] for p in PARTS}
    parts["bookkeeping"] = wall - sum(parts.values())  # includes loading the checkpoint once per cell
    return {"condition": condition, "arm": arm, "dtype": variant, "episodes": len(records), "cycles": cycles,
            "compiling_s": compiling,
            "success": sum(r["success"] for r in records), "s_per_episode": wall / len(records),
            "ms_per_cycle": 1e3 * wall / cycles, "shares": {p: v / wall for p, v in parts.items()}}


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--conditions", nargs="+", default=["medium_maze/damping50x", "pusht/none"])
    parser.add_argument("--arms", nargs="+", default=["frozen", "sandwich"])
    parser.add_argument("--dtypes", nargs="+", default=["float32", "bfloat16"], choices=VARIANTS,
                        help="planning dtypes, each eager or with +compile")
    parser.add_argument("--json", type=Path, help="also write the rows here")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    done = []
    if args.json and args.json.exists():
        done = [r for r in json.loads(args.json.read_text())["rows"] if r["episodes"] == args.episodes]
    load_before = os.getloadavg()
    rows = []
    for key in [(c, a, d) for c in args.conditions for a in args.arms for d in args.dtypes]:
        row = next((r for r in done if (r["condition"], r["arm"], r["dtype"]) == key), None)
        rows.append(row or measure(*key, args.episodes))
        if args.json:
            args.json.write_text(json.dumps({"cpu": describe("cpu"), "torch": torch.__version__, "rows": rows}, indent=1))
    load_after = os.getloadavg()
    print(f"{describe('cpu')}; torch {torch.__version__}; 1 thread; {args.episodes} paired episodes per row (seed 0); "
          f"1-min load average {load_before[0]:.2f} before, {load_after[0]:.2f} after")
    head = ["condition", "arm", "dtype", "s/episode", "ms/cycle", "× fp32 (episode)", "× fp32 (cycle)",
            "success"] + list(rows[0]["shares"])
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for r in rows:
        base = next((b for b in rows if (b["condition"], b["arm"], b["dtype"]) == (r["condition"], r["arm"], "float32")), None)
        ratios = [f"{r[k] / base[k]:.2f}" if base else "–" for k in ("s_per_episode", "ms_per_cycle")]
        cells = [r["condition"], r["arm"], r["dtype"], f"{r['s_per_episode']:.1f}", f"{r['ms_per_cycle']:.0f}", *ratios,
                 f"{r['success']}/{r['episodes']}"] + [f"{100 * v:.0f}%" for v in r["shares"].values()]
        print("| " + " | ".join(cells) + " |")
    for r in rows:
        if r.get("compiling_s") is not None:
            print(f"{r['condition']} {r['arm']} {r['dtype']}: the untimed first episode, compiling included, "
                  f"took {r['compiling_s']:.0f} s")
    return rows


if __name__ == "__main__":
    main()
