"""Export the latest checkpoint of a pretraining run (``last.pt``) as a loadable world model.

So a run can be judged by planning while it trains, or after it was stopped::

    python -m scripts.tools.export_snapshot runs/pretrain/pusht_vc0 checkpoints_candidates/vc0_2000/pusht
    python recipes/evaluate.py --conditions pusht/none --arms frozen --episodes 10 --seeds 0 \\
        --checkpoints checkpoints_candidates/vc0_2000 --out results/candidates/vc0_2000

The export is the model of ``last.pt`` (the optimiser and decoder are dropped) saved with
``JEPAWorldModel.save`` beside the held-out goal trajectories, like the end of
``recipes/pretrain.py``; its metadata say which run and step it is a snapshot of.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch
from torchrl.data.replay_buffers import SliceSampler

from sandwich_rl import JEPAWorldModel, WorldModelConfig
from sandwich_rl.data import load_buffer
from envs.benchmark import GOAL_TRAJECTORIES, goal_push_speed, save_goal_trajectories


def export(run_dir: Path, out: Path) -> JEPAWorldModel:
    """Saves the model of ``run_dir/last.pt`` to ``out``; returns it."""
    args_file, ckpt = run_dir / "args.json", run_dir / "last.pt"
    if not (args_file.is_file() and ckpt.is_file()):
        raise SystemExit(f"{run_dir} is not a pretraining run with a checkpoint (needs args.json and last.pt)")
    args = json.loads(args_file.read_text())
    config = WorldModelConfig.preset(args["preset"], **json.loads(args["config_override"]))
    model = JEPAWorldModel.for_config(config)
    state = torch.load(ckpt, weights_only=False)
    model.load_state_dict(state["model"])
    data = Path(args["data"])
    k = config.history
    heldout = load_buffer(data / "heldout", SliceSampler(slice_len=k + 1, traj_key="episode"), k + 1)
    metadata = {
        "data": str(data),
        "steps": state["step"],
        "snapshot_of": str(run_dir),
        "train_seconds": round(state["elapsed"], 1),
        "recipe": f"python -m scripts.tools.export_snapshot {run_dir} {out}",
    }
    model.eval().save(out, metadata=metadata)
    goal_data = args.get("goal_data", "None")  # args.json holds every value as a string
    goal_dir = data / "heldout" if goal_data == "None" else Path(goal_data)
    goal = heldout if goal_dir == data / "heldout" else load_buffer(goal_dir)
    save_goal_trajectories(goal, out / GOAL_TRAJECTORIES, goal_push_speed(goal_dir))
    return model


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("run_dir", type=Path)
    p.add_argument("out", type=Path, help="checkpoint directory, named after the task (e.g. .../pusht)")
    args = p.parse_args(argv)
    model = export(args.run_dir, args.out)
    print(f"saved {args.out} (hash {model.checkpoint_hash})")


if __name__ == "__main__":
    main()
