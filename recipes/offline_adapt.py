"""Offline adaptation: fit an arm (Sandwich by default) on a replay buffer recorded under a shift.

Usage::

    # a buffer recorded under the shift, then the fit
    python recipes/collect.py --condition medium_maze/damping50x --episodes 200 \\
        --out data/shifted/medium_maze__damping50x
    python recipes/offline_adapt.py --checkpoint checkpoints/medium_maze \\
        --buffer data/shifted/medium_maze__damping50x --arm sandwich --epochs 20 \\
        --max-transitions 2000 --out runs/offline/medium_maze__damping50x

    # plan with it: a fixed correction, or the starting point of online adaptation
    python recipes/evaluate.py --conditions medium_maze/damping50x --arms sandwich \\
        --init-params runs/offline/medium_maze__damping50x --no-online --out runs/offline_eval

The loss is online adaptation's (latent prediction error, stop-gradient targets) over every
window of K + 1 frames inside a trajectory; trajectories are split into fit and validation sets
by ``--seed``, and training stops early on the validation error, keeping the best epoch
(``sandwich_rl.offline.fit_arm``). ``--max-transitions`` keeps whole fitting trajectories up to
that many transitions (the validation set stays the same), to study how much data is needed.

``--out`` receives ``arm.safetensors`` (the arm's trainable parameters only), ``arm.json``
(provenance: arm, checkpoint hash, buffer, transitions, epochs, validation errors, code
version) and ``learning_curve.png``.
"""
from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from sandwich_rl import ARMS, JEPAWorldModel, make_arm  # noqa: E402
from sandwich_rl.cli import at_least  # noqa: E402
from sandwich_rl.data import load_buffer  # noqa: E402
from sandwich_rl.offline import fit_arm, save_arm_parameters  # noqa: E402

log = logging.getLogger("offline_adapt")


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", type=Path, required=True, help="world-model checkpoint directory")
    p.add_argument("--buffer", type=Path, required=True, help="buffer directory of recipes/collect.py")
    p.add_argument("--arm", default="sandwich", choices=[a for a in ARMS if a != "frozen"])
    p.add_argument("--epochs", type=at_least(1), default=20)
    p.add_argument("--batch-size", type=at_least(1), default=64, help="windows of K + 1 frames per step")
    p.add_argument("--max-transitions", type=at_least(1), help="fit on at most this many transitions (whole trajectories)")
    p.add_argument("--val-fraction", type=float, default=0.2, help="fraction of trajectories held out")
    p.add_argument("--patience", type=at_least(0), default=3, help="epochs without improvement before stopping")
    p.add_argument("--seed", type=at_least(0), default=0)
    p.add_argument("--threads", type=at_least(1), default=1)
    p.add_argument("--out", type=Path, required=True)
    return p.parse_args(argv)


def save_learning_curve(result, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.5))
    epochs = range(len(result.val_errors))
    ax.plot(epochs, result.val_errors, "o-", label="validation")
    ax.plot(epochs[1:], result.train_losses, "s--", alpha=0.7, label="fit (mean over epoch)")
    ax.axhline(result.frozen_val_error, color="grey", lw=0.8, ls=":", label="frozen (validation)")
    ax.axvline(result.best_epoch, color="C2", lw=0.8, label=f"kept: epoch {result.best_epoch}")
    ax.set(xlabel="epoch", ylabel="latent prediction MSE", title=title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None):
    # ---- config ----
    args = parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    torch.set_num_threads(args.threads)

    # ---- build ----
    wm = JEPAWorldModel.from_checkpoint(args.checkpoint)
    arm = make_arm(args.arm, wm, init_seed=args.seed)
    buffer = load_buffer(args.buffer)

    # ---- fit ----
    result = fit_arm(arm, buffer, epochs=args.epochs, batch_size=args.batch_size, val_fraction=args.val_fraction,
                     patience=args.patience, seed=args.seed, max_transitions=args.max_transitions)

    # ---- save ----
    provenance = {
        "buffer": str(args.buffer),
        "checkpoint": str(args.checkpoint),
        **result.summary(),
        "recipe": "recipes/offline_adapt.py " + " ".join(sys.argv[1:] if argv is None else map(str, argv)),
    }
    save_arm_parameters(arm, args.out, provenance)
    save_learning_curve(result, args.out / "learning_curve.png", f"{args.arm} on {args.buffer.name}")
    log.info("%s: validation error %.5f -> %.5f (epoch %d of %d, %d transitions) -> %s", args.arm,
             result.frozen_val_error, result.final_val_error, result.best_epoch, result.epochs_run,
             result.split.fit_transitions, args.out)


if __name__ == "__main__":
    main()
