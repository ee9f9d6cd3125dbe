"""Does bf16 planning choose the same first action block as fp32? On real context/goal frames.

For ``--cycles`` planning problems drawn from a held-out buffer (3 context frames, goal 5 blocks
later), plans once in fp32 and once under bf16 autocast with the same noise seed, and once more in
fp32 with another seed (the planner's own seed-to-seed spread, for scale). Prints the fraction of
cycles whose executed blocks differ by less than ``--tol`` (max abs) and the median differences.

    PYTHONPATH=. python benchmarks/bench_bf16_agreement.py --checkpoint checkpoints/medium_maze \\
        --buffer data/medium_maze/heldout --cycles 20
"""
import argparse

import torch
from tensordict import TensorDict
from torchrl.data.replay_buffers import SliceSampler

from sandwich_rl import JEPAWorldModel, LatentCEMPlanner
from sandwich_rl.data import load_buffer
from envs import get_task, list_tasks


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--buffer", required=True)
    p.add_argument("--task", default="medium_maze", choices=list_tasks())
    p.add_argument("--cycles", type=int, default=20)
    p.add_argument("--tol", type=float, default=0.05)
    args = p.parse_args()
    torch.set_num_threads(1)
    wm = JEPAWorldModel.from_checkpoint(args.checkpoint)
    rb = load_buffer(args.buffer, SliceSampler(slice_len=8, traj_key="episode"), 8 * args.cycles)
    torch.manual_seed(0)
    windows = rb.sample().reshape(args.cycles, 8)
    diffs = {"bf16 vs fp32 (same seed)": [], "fp32 vs fp32 (other seed)": []}
    for i in range(args.cycles):
        w = windows[i]
        td = TensorDict({
            "pixels": w["pixels"][2], "proprio": w["proprio"][2],
            "goal_pixels": w["pixels"][7], "goal_proprio": w["proprio"][7],
            "context": TensorDict({"pixels": w["pixels"][:2], "proprio": w["proprio"][:2],
                                   "action": w["action"][:2]}, [2]),
        }, [])
        plan = lambda seed, dtype=None: LatentCEMPlanner(  # noqa: E731
            wm, seed=seed, autocast_dtype=dtype, **get_task(args.task).planning)(td.clone())["action"]
        ref = plan(i)
        diffs["bf16 vs fp32 (same seed)"].append((plan(i, torch.bfloat16) - ref).abs().max().item())
        diffs["fp32 vs fp32 (other seed)"].append((plan(i + 10_000) - ref).abs().max().item())
    print(f"{args.checkpoint}: {args.cycles} cycles, paper CEM settings, 1 thread")
    for name, d in diffs.items():
        same = sum(x < args.tol for x in d) / len(d)
        print(f"  {name:28s} same block (< {args.tol}): {100 * same:5.1f}%   median max-abs diff {sorted(d)[len(d) // 2]:.3f}")


if __name__ == "__main__":
    main()
