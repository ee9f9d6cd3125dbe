"""Copies a checkpoint with its action statistics fitted to a buffer: the same model, planned in
the data's normalised action units.

    python -m scripts.tools.action_units checkpoints/pushobj data/pusht_mix --out checkpoints_candidates/r1/pusht

The action encoder is refolded (:meth:`sandwich_rl.JEPAWorldModel.set_action_statistics`), so it
encodes every block as before; only the planner's sampling changes: CEM's std 1 becomes the data's
action std (DINO-WM's and AdaJEPA's planning units) instead of the action range. The other files
of the checkpoint directory (its goal trajectories, card, curves) are copied as they are; the
metadata records where the model and the statistics came from.
"""
from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

from sandwich_rl import JEPAWorldModel
from sandwich_rl.data import action_statistics, load_buffer
from sandwich_rl.world_model import CONFIG_FILE, WEIGHTS_FILE


def fit(checkpoint: Path, buffer: Path, out: Path) -> JEPAWorldModel:
    """Writes ``out``: ``checkpoint`` with action statistics fitted on ``buffer``; returns the model."""
    model = JEPAWorldModel.from_checkpoint(checkpoint)
    mean, std = action_statistics(load_buffer(buffer))
    model.set_action_statistics(mean, std)
    metadata = json.loads((checkpoint / CONFIG_FILE).read_text())["metadata"]
    metadata["action_statistics"] = {"from": str(buffer), "of_checkpoint": str(checkpoint),
                                     "checkpoint_hash": JEPAWorldModel.from_checkpoint(checkpoint).checkpoint_hash,
                                     "mean": mean.tolist(), "std": std.tolist()}
    out.mkdir(parents=True, exist_ok=True)
    for f in checkpoint.iterdir():
        if f.is_file() and f.name not in (WEIGHTS_FILE, CONFIG_FILE):
            shutil.copy2(f, out / f.name)
    model.save(out, metadata=metadata)
    return model


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("checkpoint", type=Path)
    p.add_argument("buffer", type=Path, help="a buffer of recipes/collect.py (the model's training data)")
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    if args.out.resolve() == args.checkpoint.resolve():
        raise SystemExit("--out must be another directory: the checkpoint's hash is in its records")
    model = fit(args.checkpoint, args.buffer, args.out)
    mean, std = model.action_statistics
    print(f"wrote {args.out} (hash {model.checkpoint_hash}): action mean {mean[0].tolist()}, std {std[0].tolist()}")


if __name__ == "__main__":
    main()
