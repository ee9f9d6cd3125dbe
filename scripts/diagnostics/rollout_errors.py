"""Open-loop rollout errors of checkpoints on buffers: how wrong a model is where a planner goes.

    python -m scripts.diagnostics.rollout_errors --buffers data/pusht_slow/heldout data/pusht_planner_r2 \\
        --checkpoints checkpoints/pusht checkpoints_candidates/r4_planner_data2/pusht

For each buffer, the same windows of ``H + 1`` frames (seeded) are rolled out ``H`` blocks from
their first frame with their executed actions by every checkpoint
(:func:`sandwich_rl.pretraining.rollout_error`: the latent MSE, visual + proprio, of the model's
own predictions). On the explorer's held-out data this is close to the training loss; on a
buffer of the planner's own trajectories (``recipes/collect.py --planner``) it is the error CEM
is exposed to. Errors of different models are in their own latent spaces: compare a model
across buffers, or models that share an encoder.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import torch
from torchrl.data.replay_buffers import SliceSampler

from sandwich_rl import JEPAWorldModel
from sandwich_rl.data import load_buffer
from sandwich_rl.pretraining import rollout_error


@torch.no_grad()
def rollout_errors(checkpoints, buffers, horizons=(1, 3, 5), windows=256, seed=0) -> dict:
    """``{(buffer, checkpoint): [error at each horizon]}`` on the same windows per buffer."""
    out = {}
    longest = max(horizons)
    models = {c: JEPAWorldModel.from_checkpoint(c) for c in checkpoints}
    for buffer in buffers:
        rb = load_buffer(buffer, SliceSampler(slice_len=longest + 1, traj_key="episode"), windows * (longest + 1))
        torch.manual_seed(seed)
        batch = rb.sample().reshape(-1, longest + 1).select("pixels", "proprio", "action")
        for c, model in models.items():
            out[(str(buffer), str(c))] = [rollout_error(model, batch, h).item() for h in horizons]
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--buffers", type=Path, nargs="+", required=True)
    p.add_argument("--checkpoints", type=Path, nargs="+", required=True)
    p.add_argument("--horizons", type=int, nargs="+", default=[1, 3, 5])
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    errors = rollout_errors(args.checkpoints, args.buffers, tuple(args.horizons))
    print("| buffer | checkpoint | " + " | ".join(f"{h}-block error" for h in args.horizons) + " |")
    print("|---|---|" + "---|" * len(args.horizons))
    for (buffer, checkpoint), errs in errors.items():
        print(f"| `{buffer}` | `{checkpoint}` | " + " | ".join(f"{e:.4f}" for e in errs) + " |")


if __name__ == "__main__":
    main()
