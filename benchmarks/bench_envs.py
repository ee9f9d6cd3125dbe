"""Environment throughput: action blocks (5 low-level steps + one rendered frame) per second.

For each task, at the default image size, through ``envs.make_env``: the cost of a reset, of a
block, and the ratio a pixel shift (``GaussianBlur``, the dearest) adds, measured in one run.

    python -m benchmarks.bench_envs --blocks 200   # from the repository root
"""

import argparse
import time

import torch

import envs
from envs.shifts import GaussianBlur

TASKS = {
    "medium_maze": "medium_maze/none",
    "diverse_maze": "diverse_maze/unseen_layouts",
    "pusht": "pusht/none",
    "pushobj": "pushobj/T",
}


def time_env(env, blocks: int, resets: int) -> tuple[float, float]:
    """Seconds per reset and per block (random actions; a new episode every 100 blocks, untimed)."""
    env.set_seed(0)
    start = time.perf_counter()
    for _ in range(resets):
        td = env.reset()
    reset_s = (time.perf_counter() - start) / resets
    actions = env.full_action_spec["action"].rand(torch.Size([blocks]))
    step_s = 0.0
    for i, action in enumerate(actions):
        if i and i % 100 == 0:
            td = env.reset()
        start = time.perf_counter()
        td = env.step(td.set("action", action))["next"]
        step_s += time.perf_counter() - start
    return reset_s, step_s / blocks


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--blocks", type=int, default=200)
    parser.add_argument("--resets", type=int, default=10)
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--tasks", nargs="*", default=list(TASKS))
    args = parser.parse_args()
    torch.set_num_threads(1)

    print(f"{args.blocks} blocks, {args.image_size} px, 1 thread")
    print(f"{'task':<14}{'reset ms':>10}{'block ms':>10}{'blocks/s':>10}{'+blur2 ×':>10}")
    for task in args.tasks:
        env = envs.make_env(TASKS[task], image_size=args.image_size)
        reset_s, block_s = time_env(env, args.blocks, args.resets)
        env.append_transform(GaussianBlur())
        _, blurred_s = time_env(env, args.blocks, 1)
        print(
            f"{task:<14}{1e3 * reset_s:>10.1f}{1e3 * block_s:>10.2f}{1 / block_s:>10.0f}"
            f"{blurred_s / block_s:>10.2f}"
        )


if __name__ == "__main__":
    main()
