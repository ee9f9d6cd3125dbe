"""One adaptation step per arm: time, memory allocated during the step, and its share of a cycle.

    OMP_NUM_THREADS=1 python benchmarks/bench_adapt.py

A cycle is one adaptation step plus one CEM plan (200 x 10 x horizon 5, fp32) with the arm's
model, on a 5-transition buffer of random frames; cpu-maze with random weights.
"""
from __future__ import annotations

import time

import torch
from tensordict import TensorDict

from sandwich_rl import ARMS, JEPAWorldModel, LatentCEMPlanner, TestTimeAdapter, make_arm


def obs(cfg, g):
    s = cfg.image_size
    return TensorDict(pixels=torch.randint(0, 256, (s, s, 3), dtype=torch.uint8, generator=g),
                      proprio=torch.randn(cfg.proprio_in, generator=g), batch_size=[])


def step_memory(adapter):
    """Bytes allocated by the CPU allocator during one step (sum over allocations, profiler)."""
    with torch.profiler.profile(profile_memory=True) as prof:
        adapter.step()
    return sum(e.cpu_memory_usage for e in prof.events() if e.cpu_memory_usage > 0 and e.cpu_parent is None)


def main():
    torch.set_num_threads(1)
    wm = JEPAWorldModel("cpu-maze").eval()
    cfg = wm.config
    print(f"threads: {torch.get_num_threads()}; cpu-maze, buffer of 5 transitions, plan 200 x 10 x 5 fp32")
    print(f"  {'arm':20s} {'trainable':>10s} {'adapt ms':>9s} {'alloc MB':>9s} {'plan ms':>8s} {'adapt/cycle':>11s}")
    g = torch.Generator().manual_seed(0)
    z_v, z_p = torch.randn(1, 3, cfg.visual_dim), torch.randn(1, 3, cfg.proprio_dim)
    past, goal = torch.rand(2, 5, 2) * 2 - 1, torch.randn(1, cfg.visual_dim)
    for name in ARMS:
        arm = make_arm(name, wm)
        adapter = TestTimeAdapter(arm)
        frames = [obs(cfg, g) for _ in range(6)]
        for a, b in zip(frames[:-1], frames[1:]):
            adapter.observe(a, torch.rand(5, 2, generator=g) * 2 - 1, b)
        adapter.step()  # warm-up (and the Adam state of Sandwich arms)
        t0 = time.perf_counter()
        for _ in range(3):
            adapter.step()
        adapt = (time.perf_counter() - t0) / 3
        mem = step_memory(adapter)
        planner = LatentCEMPlanner(arm.model)
        planner.optimize(z_v, z_p, past, goal, None)
        t0 = time.perf_counter()
        planner.optimize(z_v, z_p, past, goal, None)
        plan = time.perf_counter() - t0
        print(f"  {name:20s} {arm.num_trainable:10d} {adapt * 1e3:9.1f} {mem / 2**20:9.1f} {plan * 1e3:8.1f} "
              f"{adapt / (adapt + plan):11.1%}")


if __name__ == "__main__":
    main()
