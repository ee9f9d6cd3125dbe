"""What a world model's visual latent knows: nearest-neighbour probes of the simulator state.

    python -m scripts.diagnostics.probe_latents checkpoints/pusht --buffer data/pusht_slow/heldout [--frames 2100]

Encodes the first ``--frames`` held-out frames (trajectory order), splits them 70/30 by
position (whole trajectories on each side but the one cut), and predicts state variables of
the 30% from the mean of their 5 nearest neighbours among the 70%, in ``z_v`` and, for
reference, in raw pixels. Prints R² per variable (1: determined by the representation; 0: no
better than the mean). For the push tasks: agent x, y, block x, y, cos θ, sin θ; for the mazes:
agent x, y (and, for push, how far the block moves between a start and its goal). A
nearest-neighbour probe needs no training and measures what the planner's cost
(a distance in ``z_v``) can see: a variable the neighbours do not share is one the cost ignores.
Also prints the one-step copy baseline (mean squared change of ``z_v`` between consecutive
frames), the scale against which a prediction error reads.
"""
from __future__ import annotations

import argparse

import numpy as np
import torch

from sandwich_rl import JEPAWorldModel
from sandwich_rl.data import load_buffer


def knn_r2(x: np.ndarray, y: np.ndarray, train: np.ndarray, k: int = 5) -> np.ndarray:
    """R² of each column of ``y`` on the test rows, predicted by the mean of ``k`` train neighbours."""
    xt, xs = x[train], x[~train]
    d = (xs**2).sum(1)[:, None] - 2 * xs @ xt.T + (xt**2).sum(1)[None]
    pred = y[train][np.argsort(d, 1)[:, :k]].mean(1)
    ys = y[~train]
    return 1 - ((pred - ys) ** 2).sum(0) / ((ys - ys.mean(0)) ** 2).sum(0)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("checkpoint")
    parser.add_argument("--buffer", required=True, help="a held-out buffer of recipes/collect.py")
    parser.add_argument("--frames", type=int, default=2100)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    wm = JEPAWorldModel.from_checkpoint(args.checkpoint)
    rb = load_buffer(args.buffer)
    n = min(len(rb), args.frames)
    rows = rb.storage.get(torch.arange(len(rb)))
    rows = rows[torch.argsort(rows["episode"] * 10_000 + rows["step"])][:n]
    with torch.inference_mode():
        z_v = torch.cat([wm.encode_obs(rows["pixels"][i : i + 200], rows.get("proprio", None)[i : i + 200]
                                       if wm.config.has_proprio else None)[0] for i in range(0, n, 200)])
    z_v = z_v.reshape(n, -1).numpy()
    same = (rows["episode"][1:] == rows["episode"][:-1]).numpy()
    copy = ((z_v[1:] - z_v[:-1]) ** 2).mean(-1)[same].mean()
    state = rows["state"].numpy().astype(np.float64)
    if state.shape[-1] == 7:  # push: agent xy, block xy theta, agent velocity
        names = ["agent x", "agent y", "block x", "block y", "cos θ", "sin θ"]
        y = np.c_[state[:, 0:4], np.cos(state[:, 4]), np.sin(state[:, 4])]
    else:
        names, y = ["agent x", "agent y"], state[:, 0:2]
    train = np.arange(n) < int(0.7 * n)
    pixels = rows["pixels"].float().reshape(n, -1).numpy() / 255.0
    print(f"{args.checkpoint}: {n} held-out frames of {args.buffer}; copy baseline (mean squared change of z_v "
          f"between consecutive frames) {copy:.3f}")
    if state.shape[-1] == 7:
        ahead = (rows["episode"][5:] == rows["episode"][:-5]).numpy()
        moved = np.linalg.norm(state[5:, 2:4] - state[:-5, 2:4], axis=1)[ahead]
        print("  block displacement between a start and its goal (5 rows = 25 steps later), px: "
              "10th/50th/90th percentile " + " / ".join(f"{x:.0f}" for x in np.percentile(moved, [10, 50, 90])))
    print(f"  {'5-NN R²':10s}" + "".join(f"{name:>9s}" for name in names))
    for label, x in (("z_v", z_v), ("pixels", pixels)):
        print(f"  {label:10s}" + "".join(f"{r:9.2f}" for r in knn_r2(x, y, train)))


if __name__ == "__main__":
    main()
