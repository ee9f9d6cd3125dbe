"""Episode batching: E episodes played together vs the same E played one after the other.

    OMP_NUM_THREADS=1 python benchmarks/bench_batched.py [--episodes 4] [--cycles 3] [--arm sandwich]
        [--condition pusht/none] [--batches 2 4] [--dtype float32|bfloat16]

Plays the same E Medium Maze (damping x50) episodes of the shipped checkpoint (random weights if
it is absent) with the paper's CEM settings, first sequentially (``run_cell``), then as one batch
(``run_cell(batch_episodes=E)``; ``--batches`` tries batches of other sizes B, E/B after one another),
early stop off so all play every cycle, and prints the time per episode-cycle of each and its
ratio to the sequential one, from this run, with the CPU it ran on. On a CPU the predictor is already near its
matrix-product rate at 200 candidates, so the gain is modest; on a GPU a batch of E * 200 rows is
what keeps it busy, and on a CPU whose caches the batch outgrows (PushT's 5.7M-parameter model at
E = 25) the batch can be slower than one after the other: measure before choosing
``evaluate.py --batch-episodes``.
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch

from sandwich_rl import JEPAWorldModel
from sandwich_rl.hardware import describe
from envs.benchmark import run_cell
from sandwich_rl.evaluation import EvalSettings

CKPT = Path(__file__).resolve().parents[1] / "checkpoints"


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--cycles", type=int, default=3)
    parser.add_argument("--arm", default="sandwich")
    parser.add_argument("--condition", default="medium_maze/damping50x")
    parser.add_argument("--batches", type=int, nargs="*", default=[],
                        help="further batch sizes to time (each must divide --episodes)")
    parser.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"], help="planning dtype")
    args = parser.parse_args()
    bad = [b for b in args.batches if b < 1 or args.episodes % b]
    if bad:
        parser.error(f"--batches {bad} do not divide --episodes {args.episodes}")
    torch.set_num_threads(1)
    settings = EvalSettings(episodes=args.episodes, seeds=(0,), cycles=args.cycles, early_stop=False,
                            planning_dtype=args.dtype)
    with tempfile.TemporaryDirectory() as tmp:
        ckpts = CKPT
        if not (CKPT / "medium_maze").is_dir():
            ckpts = Path(tmp) / "ckpt"
            JEPAWorldModel("cpu-maze").save(ckpts / "medium_maze")
        times = {}
        sizes = [1] + sorted(set(args.batches) - {1, args.episodes}) + [args.episodes]
        for batch in sizes:
            label = "sequential" if batch == 1 else f"batches of {batch}"
            t0 = time.perf_counter()
            run_cell(args.condition, args.arm, 0, settings, ckpts, Path(tmp) / label.replace(" ", "_"), batch_episodes=batch)
            times[label] = (time.perf_counter() - t0) / (args.episodes * args.cycles)
    print(f"{describe()}; {args.condition}, arm {args.arm}, {args.episodes} episodes x {args.cycles} cycles, "
          f"200 candidates x 10 iterations x horizon 5, {args.dtype}, one thread (model loading and env set-up "
          f"included)")
    base = times["sequential"]
    for label, t in times.items():
        print(f"  {label:16s} {t * 1e3:8.1f} ms per episode-cycle   x{base / t:4.2f}")


if __name__ == "__main__":
    main()
