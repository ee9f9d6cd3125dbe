"""Fit a world model's MLP dynamics (the object block's, and the proprio's) on every transition
of one or more collections, as the state reference fits its own.

Usage::

    python recipes/fit_dynamics.py --checkpoint checkpoints_candidates/f_x5/pusht \\
        --data data/pusht_mix data/pusht_x4 --proprio --steps 24000 \\
        --run-dir runs/fit/pusht_x5 --out checkpoints_candidates/l_fit_x5/pusht

A model whose object block is rolled out by its own MLP (``object_dynamics: "mlp"``, and with
``--proprio`` ``"mlp+proprio"``: ``z_p`` by a second MLP that reads the block and ``z_a``) plans
the block with an MLP that never reads the transformer's output, from latents of encoders that
are frozen by then. A patch model's object token (the cube's: ``object_dims`` 7 after the 16
cells) is fitted the same way, its MLP reading the token's block and ``z_a``. Those MLPs can therefore be fitted on the collection's block transitions
alone, one step at a time, batch 512, AdamW 1e-3 with a cosine schedule: the state reference's
regime (``scripts/diagnostics/oracle_planning.py``), which sees some 10 times more transitions in
minutes than the transformer's training does in hours. Every other weight (the encoders, the
transformer) is the checkpoint's, unchanged; the transformer still predicts the rest of ``z_v``.

``--object-target MODULE:FUNCTION`` fits the object MLP on the simulator's state instead of the
encoder's readings: the block of each row and the next is ``function(state)`` times the block's
scale, the features pretraining grounds the block in (``recipes/pretrain.py --object-target``;
the cube's ``envs.cube:grasp_features``), as the state reference fits its dynamics. The MLP then
learns how the grounded quantities move, not how the encoder's reading of them drifts; at
planning time it rolls out from the encoder's reading of the current frame, the only place the
image is read. No frame is encoded, so a fit on many collections takes minutes::

    python recipes/fit_dynamics.py --checkpoint checkpoints_candidates/cube_tok_control/cube \
        --data data/cube_500 --object-target envs.cube:grasp_features --steps 6000 \
        --run-dir runs/fit/cube_tok_state --out checkpoints_candidates/cube_tok_state/cube

Otherwise every frame is encoded once with the checkpoint's frozen encoders (the object block, ``z_p`` and
``z_a`` of each row, ~100 bytes) and cached in the run directory, so a resumed run does not
encode again (a run killed while it encodes a collection encodes that one again). The run directory holds ``args.json``, ``latents/`` (one file per collection and
checkpoint hash; ``--cache`` puts them elsewhere, to share between runs), ``log.jsonl`` and ``last.pt`` (written atomically every
``--ckpt-every`` steps); started again with the same arguments it resumes there, with other
arguments it is refused. The fitted model is saved to ``--out`` with the source checkpoint's
hash and this command in its metadata, the source's goal trajectories beside it. Check it with
``python -m scripts.diagnostics.pose_probe OUT --buffer DATA/heldout`` (the block's and the
pusher's error after 5 blocks, against the state reference's).
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import shlex
import shutil
import sys
import time
from pathlib import Path

import torch
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from envs.registry import resolve  # noqa: E402
from sandwich_rl import CheckpointError, JEPAWorldModel, WorldModelConfig  # noqa: E402
from sandwich_rl.cli import at_least  # noqa: E402
from sandwich_rl.data import collection_differences, load_buffer, read_rows  # noqa: E402
from sandwich_rl.hardware import describe  # noqa: E402
from sandwich_rl.locking import command_lock  # noqa: E402
from sandwich_rl.pretraining import mlp_dynamics_loss  # noqa: E402

log = logging.getLogger("fit_dynamics")
KEYS = ("obj", "z_p", "z_a", "next_obj", "next_z_p")  # a transition of frozen latents


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", type=Path, required=True, help="a checkpoint with an object block (object_dims > 0)")
    p.add_argument("--data", type=Path, nargs="+", required=True, metavar="BUFFER",
                   help="collections of recipes/collect.py (one task and frame size), pooled")
    p.add_argument("--proprio", action="store_true",
                   help="also roll z_p out by its own MLP (object_dynamics 'mlp+proprio'), fitted from scratch")
    p.add_argument("--object-target", default=None, metavar="MODULE:FUNCTION",
                   help="fit the object MLP on these state features (times the block's scale) of each row and the "
                        "next, not on the encoder's readings (the cube's: envs.cube:grasp_features)")
    p.add_argument("--fresh", action="store_true", help="fit the object MLP from its initialisation, not the checkpoint's")
    p.add_argument("--steps", type=at_least(1), default=24000)
    p.add_argument("--batch-size", type=at_least(1), default=512, help="transitions per step")
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--weight-decay", type=float, default=1e-4)
    p.add_argument("--heldout", type=Path, default=None, metavar="BUFFER",
                   help="transitions of this buffer give the validation loss (default: the first --data's heldout split)")
    p.add_argument("--val-every", type=at_least(1), default=1000)
    p.add_argument("--ckpt-every", type=at_least(1), default=1000)
    p.add_argument("--chunk", type=at_least(1), default=1024, help="frames encoded at once")
    p.add_argument("--cache", type=Path, default=None, metavar="DIR",
                   help="where each collection's encoded transitions are kept (default: RUN_DIR/latents); runs "
                        "that fit one checkpoint on overlapping collections can share it")
    p.add_argument("--seed", type=at_least(0), default=0)
    p.add_argument("--threads", type=at_least(1), default=1)
    p.add_argument("--run-dir", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True)
    return p.parse_args(argv)


def fitted_config(config: WorldModelConfig, proprio: bool) -> WorldModelConfig:
    """The config of the model this recipe fits from one of ``config``: its object block rolled out
    by an MLP, and with ``proprio`` ``z_p`` too. Refuses a config without an object block, or
    ``proprio`` without proprio.

    Examples:
        >>> cfg = WorldModelConfig.preset("tiny", object_dims=2)
        >>> fitted_config(cfg, proprio=True).object_dynamics
        'mlp+proprio'
    """
    if not config.object_dims:
        raise SystemExit("--checkpoint: this model has no object block (object_dims = 0): there is no MLP dynamics to fit")
    if proprio and not config.has_proprio:
        raise SystemExit("--proprio: this model has no proprio (proprio_in = 0)")
    wanted = "mlp+proprio" if proprio or config.object_dynamics == "mlp+proprio" else "mlp"
    return WorldModelConfig.from_dict({**config.to_dict(), "object_dynamics": wanted})


@torch.no_grad()
def encode_transitions(model: JEPAWorldModel, buffer_dir: Path, chunk: int = 1024, desc: str = "encode",
                       target=None) -> dict:
    """Every block transition of a collected buffer as frozen latents (``KEYS``): the object block
    and ``z_p`` of each frame and the next, and the encoded action block between them (rows
    whose action is valid and whose next row is of the same trajectory). With ``target`` (a
    function of the simulator's state) the object block is ``target(state)`` times the block's
    scale instead of the encoder's reading, and no frame is encoded."""
    rb = load_buffer(buffer_dir)
    n = len(rb)
    rows = read_rows(rb, ["proprio", "action", "action_valid", "episode"] + (["state"] if target else []))
    d = model.config.object_dims
    if target is not None:
        scale = torch.as_tensor(model.config.object_scale, dtype=torch.float32)
        obj = torch.as_tensor(target(rows["state"])).float() * scale
        if obj.shape != (n, d):
            raise SystemExit(f"--object-target gives {tuple(obj.shape[1:])} features per state, the model's object "
                             f"block has {d}")
    else:
        obj = []
        for i in tqdm(range(0, n, chunk), desc=desc, unit="chunk", leave=False):
            pixels = read_rows(rb, ["pixels"], torch.arange(i, min(i + chunk, n)))["pixels"]
            z_v = model.image_encoder(pixels)
            obj.append((z_v[..., -1, :] if model.config.object_token else z_v)[..., -d:])  # a patch model's: its last token's
        obj = torch.cat(obj)
    z_p = (model.proprio_encoder(rows["proprio"].float()) if model.config.has_proprio
           else obj.new_zeros(n, 0))  # a model without proprio: the object MLP reads z_a alone
    z_a = model.encode_action_raw(rows["action"].float())
    ok = rows["action_valid"][:-1].reshape(-1) & (rows["episode"][:-1] == rows["episode"][1:]).reshape(-1)
    return {"obj": obj[:-1][ok], "z_p": z_p[:-1][ok], "z_a": z_a[:-1][ok], "next_obj": obj[1:][ok],
            "next_z_p": z_p[1:][ok]}


def cached_transitions(model: JEPAWorldModel, buffer_dir: Path, cache: Path, chunk: int,
                       target: str | None = None) -> dict:
    """:func:`encode_transitions`, read from ``cache`` when it holds this buffer's for this model
    (and the same ``target``, ``"module:function"``)."""
    if cache.is_file():
        stored = torch.load(cache, weights_only=False)
        if (stored.get("checkpoint_hash") == model.checkpoint_hash and stored.get("buffer") == str(buffer_dir)
                and stored.get("object_target") == target):
            return stored["transitions"]
    transitions = encode_transitions(model, buffer_dir, chunk, desc=f"encode {buffer_dir}",
                                     target=resolve(target) if target else None)
    tmp = cache.with_suffix(".tmp")
    torch.save({"checkpoint_hash": model.checkpoint_hash, "buffer": str(buffer_dir), "object_target": target,
                "transitions": transitions}, tmp)
    tmp.replace(cache)
    return transitions


def check_collections(dirs: list[Path]) -> None:
    """Refuses collections of another task, condition or frame size than the first, naming the difference."""
    for d in dirs[1:]:
        differ = collection_differences(dirs[0], d)
        if differ:
            raise SystemExit(f"--data {d}: another collection than {dirs[0]} ({', '.join(differ)}): "
                             "pool collections of one task and frame size")


def main(argv=None):
    args = parse_args(argv)
    with command_lock(args.run_dir, "recipes/fit_dynamics.py"):
        _fit(args, argv)


def _fit(args, argv):
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    torch.set_num_threads(args.threads)
    missing = [d for d in args.data if not d.is_dir()]
    if missing:
        raise SystemExit(f"--data {missing[0]}: no such collection (run recipes/collect.py first)")
    check_collections(args.data)
    try:
        source = JEPAWorldModel.from_checkpoint(args.checkpoint)
    except CheckpointError as err:
        raise SystemExit(f"--checkpoint: {err}") from None
    config = fitted_config(source.config, args.proprio)
    run_dir = args.run_dir
    run_dir.mkdir(parents=True, exist_ok=True)
    if args.object_target:
        try:
            resolve(args.object_target)
        except (ImportError, AttributeError, ValueError) as e:
            raise SystemExit(f"--object-target {args.object_target!r}: {e}") from None
    # (a run without --object-target records the arguments it did before the option existed, so it resumes)
    record = {k: str(v) for k, v in vars(args).items() if k != "threads" and not (k == "object_target" and v is None)}
    args_file = run_dir / "args.json"
    if args_file.exists() and json.loads(args_file.read_text()) != record:
        stored = json.loads(args_file.read_text())
        changed = ", ".join(f"--{k.replace('_', '-')} {stored.get(k)} (now {v})" for k, v in record.items()
                            if stored.get(k) != v)
        raise SystemExit(f"{run_dir} holds a run with other arguments ({args_file}: {changed}); "
                         "use another --run-dir or the same arguments")
    args_file.write_text(json.dumps(record, indent=2))

    model = JEPAWorldModel.for_config(config)
    missing, unexpected = model.load_state_dict(source.state_dict(), strict=False)
    added = {"mlp": ["object_dynamics"], "mlp+proprio": ["object_dynamics", "proprio_dynamics"]}
    fresh = sorted(set(added[config.object_dynamics]) - set(added.get(source.config.object_dynamics, []))
                   | ({"object_dynamics"} if args.fresh else set()))
    if unexpected or any("dynamics" not in k for k in missing):
        raise SystemExit(f"--checkpoint {args.checkpoint}: its weights do not fit {config.object_dynamics!r} dynamics "
                         f"(missing {missing[:3]}, unexpected {unexpected[:3]})")
    if args.fresh:
        torch.manual_seed(args.seed)
        for layer in model.predictor.object_dynamics.net:
            if hasattr(layer, "reset_parameters"):
                layer.reset_parameters()
    model.checkpoint_hash = source.checkpoint_hash
    model.eval().requires_grad_(False)
    fitted = [model.predictor.object_dynamics] + ([model.predictor.proprio_dynamics]
                                                  if config.object_dynamics == "mlp+proprio" else [])
    params = [p for m in fitted for p in m.parameters()]
    for p in params:
        p.requires_grad_(True)
    log.info("fitting %d parameters of %s (from their initialisation: %s)", sum(p.numel() for p in params),
             config.object_dynamics, fresh or "none")

    cache = args.cache if args.cache is not None else run_dir / "latents"
    cache.mkdir(parents=True, exist_ok=True)
    tag = f"_state_{args.object_target.replace(':', '.')}" if args.object_target else ""
    name = lambda d: f"{model.checkpoint_hash}_{str(d).strip('/').replace('/', '_')}{tag}.pt"  # noqa: E731
    parts = [cached_transitions(model, d, cache / name(d), args.chunk, args.object_target) for d in args.data]
    train = {k: torch.cat([p[k] for p in parts]) for k in KEYS}
    heldout = args.heldout if args.heldout is not None else args.data[0] / "heldout"
    val = (cached_transitions(model, heldout, cache / name(heldout), args.chunk, args.object_target)
           if heldout.is_dir() else None)
    n = len(train["obj"])
    log.info("%d transitions from %d collection(s)%s", n, len(parts), f", {len(val['obj'])} held out" if val else "")

    optimizer = torch.optim.AdamW(params, lr=args.lr, weight_decay=args.weight_decay)
    schedule = lambda step: 0.5 * (1 + math.cos(math.pi * step / args.steps))  # noqa: E731  cosine to 0
    start, elapsed = 0, 0.0
    ckpt = run_dir / "last.pt"
    generator = torch.Generator().manual_seed(args.seed)
    if ckpt.exists():
        saved = torch.load(ckpt, weights_only=False)
        for module, weights in zip(fitted, saved["fitted"]):
            module.load_state_dict(weights)
        optimizer.load_state_dict(saved["optimizer"])
        generator.set_state(saved["rng"])
        start, elapsed = saved["step"], saved["elapsed"]
        log.info("resumed from %s at step %d", ckpt, start)
        lines = (run_dir / "log.jsonl").read_text().splitlines() if (run_dir / "log.jsonl").exists() else []
        (run_dir / "log.jsonl").write_text("".join(line + "\n" for line in lines if json.loads(line)["step"] <= start))

    def val_loss():
        if val is None:
            return None
        with torch.no_grad():
            return mlp_dynamics_loss(model.predictor, *(val[k] for k in KEYS))[1]

    t0 = time.time() - elapsed
    logf = open(run_dir / "log.jsonl", "a")
    bar = tqdm(range(start, args.steps), initial=start, total=args.steps, desc="fit dynamics")
    for step in bar:
        for group in optimizer.param_groups:
            group["lr"] = args.lr * schedule(step)
        i = torch.randint(n, (args.batch_size,), generator=generator)
        loss, losses = mlp_dynamics_loss(model.predictor, *(train[k][i] for k in KEYS))
        if not torch.isfinite(loss):
            raise FloatingPointError(f"non-finite dynamics loss at step {step}: {losses}")
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        line = {"step": step + 1, **losses, "time": time.time() - t0}
        if (step + 1) % args.val_every == 0 or step + 1 == args.steps:
            scores = val_loss()
            if scores is not None:
                line.update({f"val_{k}": v for k, v in scores.items()})
                bar.set_postfix(**{k: f"{v:.2e}" for k, v in scores.items()})
        if (step + 1) % 50 == 0 or step + 1 == args.steps or "val_object" in line:
            logf.write(json.dumps(line) + "\n")
            logf.flush()
        if (step + 1) % args.ckpt_every == 0 or step + 1 == args.steps:
            tmp = ckpt.with_suffix(".tmp")
            torch.save({"fitted": [m.state_dict() for m in fitted], "optimizer": optimizer.state_dict(),
                        "rng": generator.get_state(), "step": step + 1, "elapsed": time.time() - t0}, tmp)
            tmp.replace(ckpt)
    logf.close()

    final = [json.loads(line) for line in (run_dir / "log.jsonl").read_text().splitlines()][-1]
    metadata = {
        **json.loads((args.checkpoint / "config.json").read_text()).get("metadata", {}),
        "dynamics_fit": {
            "source": str(args.checkpoint), "source_hash": source.checkpoint_hash,
            "data": [str(d) for d in args.data], "transitions": n, "object_target": args.object_target,
            "steps": args.steps, "batch": args.batch_size,
            "seconds": round(final["time"], 1), "machine": describe(), "fresh": fresh,
            **{k: v for k, v in final.items() if k.startswith("val_")},
            "recipe": shlex.join(["recipes/fit_dynamics.py", *map(str, sys.argv[1:] if argv is None else argv)]),
        },
    }
    model.save(args.out, metadata=metadata)
    goals = args.checkpoint / "goal_trajectories.npz"
    if goals.is_file():
        shutil.copyfile(goals, args.out / goals.name)
    log.info("saved %s (hash %s), fitted from %s (hash %s)", args.out, model.checkpoint_hash, args.checkpoint,
             source.checkpoint_hash)


if __name__ == "__main__":
    main()
