"""What one planning cycle costs with each search, on a pixel world model, one thread.

    OMP_NUM_THREADS=1 python benchmarks/bench_search.py [--checkpoint checkpoints/pusht] [--task pusht]
        [--dtype auto] [--repeats 3]

Plans one cycle (the encoding of the context and goal, then every CEM iteration) with
:class:`~sandwich_rl.LatentCEMPlanner` under each search of ``SEARCHES``: the paper's CEM
(200 candidates, 30 elites, 10 iterations), more iterations, more candidates, and the iCEM pieces
(colored noise, elites kept within and across cycles, the best candidate executed, a shrinking
population), with the cost ``--task`` plans with (the pushing tasks' staged cost, the cube's
terminal one) and the rollouts in ``--dtype`` (``auto``: bf16 where the CPU computes it
natively). Prints each one's median seconds per cycle over ``--repeats`` and its ratio to the
paper's CEM, all measured in this run, with the CPU and the dtype the planner ran in; the
predictor's candidate-steps per cycle are printed beside, since they are what the time follows.
"""
from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import torch
from tensordict import TensorDict

from sandwich_rl import JEPAWorldModel, LatentCEMPlanner
from envs.registry import get_task
from sandwich_rl.hardware import DTYPE_REQUESTS, choose_dtype, describe
from sandwich_rl.planner import ICEM, population_sizes

ROOT = Path(__file__).resolve().parents[1]
SEARCHES = {
    "the paper's CEM (200 x 30 x 10)": {},
    "CEM 200 x 30 x 30": {"optim_steps": 30},
    "CEM 300 x 30 x 30": {"num_candidates": 300, "optim_steps": 30},
    "iCEM pieces at the paper's budget (beta 2, 30% kept, best)": {**ICEM, "population_decay": 1.0},
    "iCEM, population 400 shrinking by 1.25": {**ICEM, "num_candidates": 400},
    "iCEM pieces at 25 iterations": {**ICEM, "population_decay": 1.0, "optim_steps": 25},
    "iCEM, 25 iterations, population 200 shrinking by 1.25": {**ICEM, "optim_steps": 25},
    "iCEM, 25 iterations, population 300 shrinking by 1.25": {**ICEM, "num_candidates": 300, "optim_steps": 25},
}


def cycle_seconds(planner: LatentCEMPlanner, td: TensorDict, repeats: int) -> float:
    """Median seconds of one warm-started planning cycle (after one untimed cycle)."""
    planner.reset(seed=0)
    planner(td.clone())
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        planner(td.clone())
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", type=Path, default=ROOT / "checkpoints" / "pusht")
    parser.add_argument("--task", default="pusht", help="the task whose planning cost the planner uses")
    parser.add_argument("--dtype", choices=DTYPE_REQUESTS, default="float32",
                        help="dtype of the imagined rollouts (auto: bf16 where the CPU computes it natively)")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    dtype = choose_dtype(args.dtype)
    planning = dict(get_task(args.task).planning)
    torch.set_num_threads(1)
    wm = JEPAWorldModel.from_checkpoint(args.checkpoint).eval()
    cfg = wm.config
    g = torch.Generator().manual_seed(0)
    frames = torch.randint(0, 256, (3, cfg.image_size, cfg.image_size, 3), dtype=torch.uint8, generator=g)
    td = TensorDict(pixels=frames[-1], proprio=torch.randn(cfg.proprio_in, generator=g), goal_pixels=frames[0],
                    goal_proprio=torch.randn(cfg.proprio_in, generator=g),
                    context=TensorDict(pixels=frames[:-1], proprio=torch.randn(2, cfg.proprio_in, generator=g),
                                       action=torch.rand(2, cfg.frameskip, cfg.action_in, generator=g) * 2 - 1,
                                       batch_size=[2]))
    print(describe())
    print(f"{args.checkpoint} ({wm.checkpoint_hash}), {args.task}'s cost {planning}, "
          f"{str(dtype).removeprefix('torch.')}, one thread, one episode, horizon 5, median of {args.repeats}")
    base = None
    for name, search in SEARCHES.items():
        planner = LatentCEMPlanner(wm, **planning, **search,
                                   autocast_dtype=None if dtype == torch.float32 else dtype)
        seconds = cycle_seconds(planner, td, args.repeats)
        base = base or seconds
        steps = sum(population_sizes(planner.num_candidates, planner.top_k, planner.optim_steps,
                                     planner.population_decay)) * planner.horizon
        print(f"{name:<62} {seconds:6.2f} s a cycle  {seconds / base:5.2f}x  ({steps:,} candidate-blocks)")


if __name__ == "__main__":
    main()
