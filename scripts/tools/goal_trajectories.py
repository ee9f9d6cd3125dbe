"""Rewrites a checkpoint's held-out goal trajectories from a collected buffer.

    python -m scripts.tools.goal_trajectories checkpoints/pushobj data/pushobj_slow/heldout

The same file ``recipes/pretrain.py`` writes at the end of training (``goal_trajectories.npz``,
with the push speed the buffer was collected at), for a checkpoint trained before that file
held the speed. The model and its hash are not touched. Refused when the buffer's trajectories
differ from the ones the checkpoint has, so it can only add what the file lacks.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from sandwich_rl.data import load_buffer
from envs.benchmark import GOAL_TRAJECTORIES, goal_push_speed, save_goal_trajectories


def rewrite(checkpoint: Path, buffer: Path) -> dict:
    """Writes ``checkpoint/goal_trajectories.npz`` from ``buffer``; returns what the new file holds."""
    path = checkpoint / GOAL_TRAJECTORIES
    old = dict(np.load(path)) if path.is_file() else None
    tmp = path.with_name("goal_trajectories.tmp.npz")
    save_goal_trajectories(load_buffer(buffer), tmp, goal_push_speed(buffer))
    new = dict(np.load(tmp))
    if old is not None and any(not np.array_equal(old[k], new[k]) for k in old if k != "push_speed"):
        tmp.unlink()
        raise SystemExit(f"{buffer} holds other trajectories than {path}: not the buffer this checkpoint was made with")
    tmp.replace(path)
    return {k: v.tolist() if v.ndim < 2 else v.shape for k, v in new.items() if k != "actions"}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("checkpoint", type=Path)
    p.add_argument("buffer", type=Path, help="the held-out buffer the checkpoint's goal pairs came from")
    args = p.parse_args(argv)
    summary = rewrite(args.checkpoint, args.buffer)
    print(f"wrote {args.checkpoint / GOAL_TRAJECTORIES}: push_speed {summary.get('push_speed')}, states {summary['states']}")


if __name__ == "__main__":
    main()
