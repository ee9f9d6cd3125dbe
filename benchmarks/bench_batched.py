"""Episode batching: E episodes played together vs the same E played one after the other.

    OMP_NUM_THREADS=1 python benchmarks/bench_batched.py [--episodes 4] [--cycles 3] [--arm sandwich]

Plays the same E Medium Maze (damping x50) episodes of the shipped checkpoint (random weights if
it is absent) with the paper's CEM settings, first sequentially (``run_cell``), then as one batch
(``run_cell(batch_episodes=E)``), early stop off so both play every cycle, and prints the time per
cycle of each and their ratio, from this run. On a CPU the predictor is already near its
matrix-product rate at 200 candidates, so the gain is modest; on a GPU a batch of E * 200 rows is
what keeps it busy.
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch

from sandwich_rl import JEPAWorldModel
from envs.benchmark import run_cell
from sandwich_rl.evaluation import EvalSettings

CKPT = Path(__file__).resolve().parents[1] / "checkpoints"


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--cycles", type=int, default=3)
    parser.add_argument("--arm", default="sandwich")
    parser.add_argument("--condition", default="medium_maze/damping50x")
    args = parser.parse_args()
    torch.set_num_threads(1)
    settings = EvalSettings(episodes=args.episodes, seeds=(0,), cycles=args.cycles, early_stop=False)
    with tempfile.TemporaryDirectory() as tmp:
        ckpts = CKPT
        if not (CKPT / "medium_maze").is_dir():
            ckpts = Path(tmp) / "ckpt"
            JEPAWorldModel("cpu-maze").save(ckpts / "medium_maze")
        times = {}
        for label, batch in (("sequential", 1), (f"batch of {args.episodes}", args.episodes)):
            t0 = time.perf_counter()
            run_cell(args.condition, args.arm, 0, settings, ckpts, Path(tmp) / label.replace(" ", "_"), batch_episodes=batch)
            times[label] = (time.perf_counter() - t0) / (args.episodes * args.cycles)
    print(f"{args.condition}, arm {args.arm}, {args.episodes} episodes x {args.cycles} cycles, 200 candidates x 10 "
          f"iterations x horizon 5, one thread (model loading and env set-up included)")
    base = times["sequential"]
    for label, t in times.items():
        print(f"  {label:14s} {t * 1e3:8.1f} ms per episode-cycle   x{base / t:4.2f}")


if __name__ == "__main__":
    main()
