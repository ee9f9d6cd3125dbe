"""What a checkpoint is, before it is run: ``python -m sandwich_rl.inspect CHECKPOINT [--json]``.

Prints the model's configuration, its parameter count per part and the trainable parameters of
every adaptation arm built on it, the checkpoint hash (the one every evaluation record carries),
the action and proprio statistics the model standardises its inputs with, the data and training
provenance ``recipes/pretrain.py`` wrote into ``config.json``, and the success rows of the model
card (``README.md`` beside the weights, written by ``scripts/tools/model_card.py``) when there is one.

Examples:
    >>> import tempfile
    >>> from sandwich_rl import JEPAWorldModel
    >>> path = tempfile.mkdtemp()
    >>> _ = JEPAWorldModel("tiny").save(path)
    >>> info = describe(path)
    >>> info["arms"]["sandwich"], info["parameters"]["total"] == sum(info["parameters"]["parts"].values())
    (99520, True)
"""
from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

from sandwich_rl.arms import ARMS, make_arm
from sandwich_rl.config import PATCH_ENCODERS
from sandwich_rl.world_model import JEPAWorldModel

__all__ = ["describe", "main"]

PARTS = ("image_encoder", "proprio_encoder", "action_encoder", "predictor")
CARD = "README.md"
_CARD_ROW = re.compile(r"^\| `(?P<condition>[^`]+)` \| (?P<arm>[\w-]+) \| (?P<success>[\d.]+) \| (?P<episodes>\d+) \|$")


def _count(module) -> int:
    return 0 if module is None else sum(p.numel() for p in module.parameters())


def _statistics(module) -> dict | None:
    """``{"mean": [...], "std": [...]}`` of a standardising input encoder, None if it has none."""
    if module is None:
        return None
    buffers = dict(module.named_buffers())
    mean = next((v for k, v in buffers.items() if k.endswith("mean")), None)
    std = next((v for k, v in buffers.items() if k.endswith("std")), None)
    if mean is None or std is None:
        return None
    return {"mean": mean.flatten().tolist(), "std": std.flatten().tolist()}


def card_rows(checkpoint: str | Path) -> list[dict]:
    """The measured success rows of the checkpoint's model card (empty without a card)."""
    file = Path(checkpoint) / CARD
    if not file.is_file():
        return []
    rows = []
    for line in file.read_text().splitlines():
        match = _CARD_ROW.match(line.strip())
        if match:
            rows.append({"condition": match["condition"], "arm": match["arm"],
                         "success": float(match["success"]), "episodes": int(match["episodes"])})
    return rows


def describe(checkpoint: str | Path) -> dict:
    """Everything :func:`main` prints, as a dict (``--json``)."""
    checkpoint = Path(checkpoint)
    wm = JEPAWorldModel.from_checkpoint(checkpoint)
    stored = json.loads((checkpoint / "config.json").read_text())
    parts = {name: _count(getattr(wm, name, None)) for name in PARTS}
    return {
        "checkpoint": str(checkpoint),
        "class": type(wm).__name__,
        "hash": wm.checkpoint_hash,
        "config": wm.config.to_dict(),
        "parameters": {"total": _count(wm), "parts": parts},
        "arms": {name: make_arm(name, wm).num_trainable for name in ARMS},
        "action_statistics": _statistics(wm.action_encoder),
        "proprio_statistics": _statistics(wm.proprio_encoder),
        "provenance": stored.get("metadata", {}),
        "success": card_rows(checkpoint),
    }


def _object_part(cfg: dict) -> str:
    """What a config's object block adds to the line on its tokens ("" without one)."""
    dims = cfg.get("object_dims", 0)
    if not dims:
        return ""
    where = "an object token" if cfg["encoder"] in PATCH_ENCODERS else "an object block"
    return f" with {where} of {dims} ({cfg.get('object_dynamics', 'transformer')} dynamics)"


def _text(info: dict) -> str:
    cfg, params = info["config"], info["parameters"]
    lines = [f"{info['checkpoint']}: {info['class']}, hash {info['hash']}",
             f"  {cfg['encoder']} encoder at {cfg['image_size']} px, {cfg['num_patches']} token(s) of "
             f"{cfg['visual_dim']} per frame{_object_part(cfg)}, predictor depth {cfg['depth']} ({cfg['heads']}x{cfg['head_dim']} heads, "
             f"MLP {cfg['mlp_dim']}), history {cfg['history']}, action blocks {cfg['frameskip']} x {cfg['action_in']}",
             f"parameters: {params['total']:,}"]
    lines += [f"  {name:16s} {count:>11,}" for name, count in params["parts"].items()]
    lines.append("trainable parameters per arm:")
    lines += [f"  {name:20s} {count:>11,}" for name, count in info["arms"].items()]
    for key in ("action_statistics", "proprio_statistics"):
        stats = info[key]
        if stats is not None:
            fmt = lambda xs: "[" + ", ".join(f"{x:.3g}" for x in xs[:6]) + (", ..." if len(xs) > 6 else "") + "]"  # noqa: E731
            lines.append(f"{key.replace('_', ' ')}: mean {fmt(stats['mean'])}, std {fmt(stats['std'])}")
    prov = info["provenance"]
    if prov:
        lines.append("provenance:")
        lines += [f"  {k}: {v}" for k, v in sorted(prov.items())]
    if info["success"]:
        lines.append("measured success (model card):")
        lines += [f"  {r['condition']:28s} {r['arm']:10s} {r['success']:5.1f}%  ({r['episodes']} episodes)"
                  for r in info["success"]]
    return "\n".join(lines)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("checkpoint", type=Path)
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    args = p.parse_args(argv)
    try:
        info = describe(args.checkpoint)
    except (FileNotFoundError, ValueError) as e:
        raise SystemExit(f"{args.checkpoint}: {e}") from None
    print(json.dumps(info, indent=2) if args.json else _text(info))


if __name__ == "__main__":
    main()
