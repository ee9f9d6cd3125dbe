"""Both cores, measured: two workers of one thread against one worker of two threads.

    PYTHONPATH=. python benchmarks/bench_cores.py [--cycles 6] [--steps 30]

Two kinds of work, each timed three ways in this run, on an otherwise idle machine:

- **planning** (what the evaluation grid does): CEM cycles of the paper's planner (200
  candidates, 10 iterations, horizon 5) on the shipped ``medium_maze`` model; throughput in cycles
  per second for one process of 1 thread, one process of 2 threads, and two processes of 1 thread
  side by side (``recipes/evaluate.py --backend process --workers 2 --threads 1``);
- **training** (``recipes/pretrain.py``): forward/backward/Adam steps of the ``cpu-push`` model at
  64 px on batches of 64 random windows, steps per second the same three ways, and once more with
  the forward pass under bf16 autocast (``recipes/pretrain.py --autocast bfloat16``) in one
  process of one thread.

Ratios are to one process of one thread. Episodes per hour of the grid scale with planning
cycles per second.
"""
from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import time
from pathlib import Path

import torch
from tensordict import TensorDict

CKPT = Path(__file__).resolve().parents[1] / "checkpoints" / "medium_maze"


def _planning(threads: int, cycles: int, start, done) -> None:
    torch.set_num_threads(threads)
    from sandwich_rl import JEPAWorldModel, LatentCEMPlanner

    wm = JEPAWorldModel.from_checkpoint(CKPT).eval()
    s = wm.config.image_size
    g = torch.Generator().manual_seed(0)
    td = TensorDict(pixels=torch.randint(0, 256, (s, s, 3), dtype=torch.uint8, generator=g), proprio=torch.zeros(4),
                    goal_pixels=torch.randint(0, 256, (s, s, 3), dtype=torch.uint8, generator=g),
                    goal_proprio=torch.zeros(4))
    planner = LatentCEMPlanner(wm)
    planner(td.clone())  # warm-up
    start.wait()
    t0 = time.perf_counter()
    for _ in range(cycles):
        planner(td.clone())
    done.put(cycles / (time.perf_counter() - t0))


def _training(threads: int, steps: int, start, done, autocast: bool = False) -> None:
    import contextlib

    torch.set_num_threads(threads)
    from sandwich_rl import JEPAWorldModel, WorldModelConfig
    from sandwich_rl.adapter import latent_prediction_errors

    cfg = WorldModelConfig.preset("cpu-push", image_size=64)
    wm = JEPAWorldModel(cfg).train()
    opt = torch.optim.Adam(wm.parameters(), lr=1e-4)
    b, k = 64, cfg.history + 1
    g = torch.Generator().manual_seed(0)
    frames = TensorDict(pixels=torch.randint(0, 256, (b * k, 64, 64, 3), dtype=torch.uint8, generator=g),
                        proprio=torch.randn(b * k, 4, generator=g),
                        action=torch.rand(b * k, cfg.frameskip, cfg.action_in, generator=g) * 2 - 1)
    index = (torch.arange(b)[:, None] * k + torch.arange(k - 1)[None]).long()
    windows = TensorDict(index=index, mask=torch.ones_like(index, dtype=torch.bool), batch_size=[b, k - 1])

    def step():
        with torch.autocast("cpu", dtype=torch.bfloat16) if autocast else contextlib.nullcontext():
            loss = latent_prediction_errors(wm, frames, windows, detach_targets=False).float().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()

    step()  # warm-up
    start.wait()
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    done.put(steps / (time.perf_counter() - t0))


def _training_bf16(threads: int, steps: int, start, done) -> None:
    _training(threads, steps, start, done, autocast=True)


def measure(work, amount: int, processes: int, threads: int) -> float:
    """Total work units per second of ``processes`` processes of ``threads`` threads each."""
    ctx = mp.get_context("spawn")
    start, done = ctx.Barrier(processes), ctx.Queue()
    procs = [ctx.Process(target=work, args=(threads, amount, start, done)) for _ in range(processes)]
    for p in procs:
        p.start()
    rates = [done.get() for _ in procs]
    for p in procs:
        p.join()
    return sum(rates)


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--cycles", type=int, default=6, help="CEM cycles per process")
    p.add_argument("--steps", type=int, default=30, help="training steps per process")
    args = p.parse_args()
    from sandwich_rl.hardware import describe

    print(f"CPU: {describe('cpu')}; {os.cpu_count()} cores")
    for name, work, amount, unit in (("planning", _planning, args.cycles, "cycles/s"),
                                     ("training", _training, args.steps, "steps/s")):
        base = measure(work, amount, 1, 1)
        print(f"{name}: 1 process x 1 thread   {base:6.2f} {unit}  1.00x")
        for processes, threads in ((1, 2), (2, 1)):
            rate = measure(work, amount, processes, threads)
            print(f"{name}: {processes} process{'es' if processes > 1 else ''} x {threads} thread{'s' if threads > 1 else ''}"
                  f"{' ' if processes > 1 else '  '}{rate:6.2f} {unit}  {rate / base:.2f}x")
    rate = measure(_training_bf16, args.steps, 1, 1)
    print(f"training, bf16 autocast: 1 process x 1 thread  {rate:6.2f} steps/s  {rate / base:.2f}x")


if __name__ == "__main__":
    main()
