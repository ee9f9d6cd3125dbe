"""Pretrain a JEPA world model on an offline buffer written by recipes/collect.py.

Usage::

    python recipes/pretrain.py --data data/medium_maze --preset cpu-maze --steps 5000 \\
        --run-dir runs/pretrain/medium_maze --out checkpoints/medium_maze

Teacher-forced next-step latent prediction over windows of K + 1 = 4 frames (frameskip 5 is
in the data: one frame per action block), MSE on the visual + proprio dims, plus VCReg on
``z_v`` and ``z_p``. VCReg rather than SIGReg: it is two hinge/covariance terms with the
weights (10, 1) of the first run that planned the Medium Maze on a CPU, and it needs no
projections or extra hyper-parameters. Targets are not detached (end-to-end, as that run).

``--reconstruction-weight W`` (default 0: off) adds ``W`` times the pixel MSE of a training-only
decoder from ``z_v`` (``sandwich_rl.pretraining.PixelDecoder``; not in the checkpoint). The
prediction loss alone favours what moves with the action (the PushT pusher) over what moves
only under contact (the block, whose pose is the task); pixels keep the block in ``z_v``.
``--visual-variance-weight`` / ``--visual-covariance-weight`` set the VCReg weights of ``z_v``
apart from ``z_p``'s (for example covariance 0 on ``z_v``, so that reconstruction decides how
``z_v`` spends its dimensions while ``z_p`` stays decorrelated). ``--vcreg-groups layout``
measures the VCReg spread within each maze layout (Diverse Maze: across 20 layouts, features
that only tell the layouts apart satisfy the variance term and the encoder drops the agent). How
much of each a latent holds: ``python -m scripts.diagnostics.probe_latents CHECKPOINT --buffer HELDOUT``.
Patch-token presets (``cpu-cube``, ``tiny-cube``) train a :class:`~sandwich_rl.PatchWorldModel`;
a ``dinov2`` encoder stays frozen.

The run directory holds ``args.json``, ``log.jsonl`` (one line per logged step), ``last.pt``
(model, optimiser, RNG and step; written atomically every ``--ckpt-every`` steps),
``curves.png`` (drawn from the CSV log when there is one) and the TorchRL logger's scalars (``--logger``, CSV by default under
``logs/scalars/``: ``train/*``, ``val/pred``, ``lr``, ``time/step_s``). Started again with the same arguments, the run resumes from ``last.pt``;
different arguments into the same directory are refused. ``--init-from RUN/last.pt`` starts a new
run from another run's weights with a fresh optimiser and schedule (to train a finished run
longer; the checkpoint's metadata records it). The held-out trajectories saved beside the
checkpoint (the push and cube tasks' start/goal pairs) come from ``--data``'s ``heldout`` split,
or from ``--goal-data`` (a fixed goal set for models trained on different data); ``--goal-trajectories
FILE`` copies another checkpoint's file instead (a candidate planned on the shipped model's pairs). At the end the model is saved with
``JEPAWorldModel.save`` to ``--out`` with its training facts in the config's metadata.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import logging
import shlex
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers import SliceSampler
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from sandwich_rl import CheckpointError, JEPAWorldModel, WorldModelConfig  # noqa: E402
from sandwich_rl.cli import at_least  # noqa: E402
from sandwich_rl.data import (  # noqa: E402
    action_statistics, collect_config, collection_differences, load_buffer, proprio_statistics, read_rows,
)
from envs.benchmark import GOAL_TRAJECTORIES, goal_push_speed, save_goal_trajectories  # noqa: E402
from envs.registry import get_task, list_tasks, resolve  # noqa: E402
from sandwich_rl.hardware import choose_dtype, describe  # noqa: E402
from sandwich_rl.locking import command_lock  # noqa: E402
from sandwich_rl.loggers import LOGGERS, make_logger, read_csv, truncate_csv  # noqa: E402
from sandwich_rl.pretraining import PixelDecoder, pretraining_loss  # noqa: E402
from sandwich_rl.world_model import device_of  # noqa: E402

log = logging.getLogger("pretrain")


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", type=Path, required=True, help="buffer dir of recipes/collect.py")
    p.add_argument("--preset", default="cpu-maze")
    p.add_argument("--config-override", default="{}", help="JSON dict of WorldModelConfig fields")
    p.add_argument("--steps", type=at_least(1), default=5000)
    p.add_argument("--batch-size", type=at_least(1), default=64, help="windows of K + 1 frames per step")
    p.add_argument("--lr", type=float, default=5e-4)
    p.add_argument("--weight-decay", type=float, default=1e-4)
    p.add_argument("--warmup", type=at_least(0), default=200)
    p.add_argument("--variance-weight", type=float, default=10.0)
    p.add_argument("--covariance-weight", type=float, default=1.0)
    p.add_argument("--visual-variance-weight", type=float, default=None,
                   help="VCReg variance weight of z_v alone (default: --variance-weight)")
    p.add_argument("--visual-covariance-weight", type=float, default=None,
                   help="VCReg covariance weight of z_v alone (default: --covariance-weight)")
    p.add_argument("--vcreg-groups", default=None, metavar="KEY",
                   help="measure VCReg spread within the scenes named by this buffer key (e.g. layout)")
    p.add_argument("--reconstruction-weight", type=float, default=0.0,
                   help="weight of an auxiliary pixel reconstruction term (a training-only decoder)")
    p.add_argument("--init-from", type=Path, default=None, metavar="LAST_PT_OR_CHECKPOINT",
                   help="start from the weights (and decoder) of another run's last.pt, or from a saved "
                        "checkpoint directory (weights only), with a fresh optimiser and schedule")
    p.add_argument("--freeze-encoder", action="store_true",
                   help="keep the image encoder as initialised (--init-from) and train the rest on its "
                        "latents, each frame encoded once")
    p.add_argument("--extra-data", type=Path, nargs="+", default=None, metavar="BUFFER",
                   help="more collections of --data's task and frames, trained on as one collection with it "
                        "(windows drawn in proportion to their rows; e.g. collections grown side by side, one per "
                        "core); needs --freeze-encoder: their frames are encoded once and held as latents, the "
                        "frames themselves stay on disk")
    p.add_argument("--mix-data", type=Path, nargs="+", default=None, metavar="BUFFER",
                   help="more buffers of the same task (e.g. the planner's own trajectories, "
                        "recipes/collect.py --planner) that give --mix-fraction of every batch's windows")
    p.add_argument("--mix-fraction", type=float, default=0.5)
    p.add_argument("--action-stats", choices=["identity", "fit"], default="identity",
                   help="fit: standardise actions with the training data's mean and std, stored in the "
                        "checkpoint; the planner samples in those units (identity: raw units)")
    p.add_argument("--rollout-steps", type=at_least(0), default=0,
                   help="add the latent error of open-loop rollouts this many blocks deep (the planner's "
                        "horizon is 5); windows then hold max(K, H) + 1 frames")
    p.add_argument("--rollout-proprio-weight", type=float, default=1.0,
                   help="weight of each z_p feature's squared error in the rollout loss (1: the plain mean over "
                        "z_v's and z_p's features, where cpu-push's z_p is 10 of 394); e.g. 38.4 weighs the "
                        "proprio as much as the image")
    p.add_argument("--object-weight", type=float, default=0.0,
                   help="ground the model's object block (config object_dims > 0) in the task's object state: this "
                        "weight times the MSE of the block / object_scale against the task's object_features of each "
                        "frame's simulator state (the push tasks: the block's pose). A state-grounded encoder, a "
                        "departure from self-supervised pretraining (docs/pushing.md); planning reads no state")
    p.add_argument("--object-target", default=None, metavar="MODULE:FUNCTION",
                   help="with --object-weight: the state features the object block is grounded in, instead of the "
                        "task's object_features (e.g. envs.push:block_and_agent_features: the block's pose and the "
                        "pusher's position, object_dims 6)")
    p.add_argument("--rest-scale", type=float, default=1.0,
                   help="with --freeze-encoder on a model with an object block: multiply the rest of z_v (its "
                        "LayerNorm's affine) by this before training, so that the object block carries the "
                        "prediction loss and the planner's distance (0.05: the block holds ~99%% of z_v's energy)")
    p.add_argument("--straightening-weight", type=float, default=0.0,
                   help="weight of the temporal-straightening term on z_v (1 - cos of consecutive "
                        "latent differences; 0.1 in its paper)")
    p.add_argument("--goal-data", type=Path, default=None, metavar="HELDOUT_BUFFER",
                   help="held-out buffer whose trajectories evaluation draws start/goal pairs from "
                        "(default: --data/heldout); e.g. a fixed goal set shared by models trained on other data")
    p.add_argument("--goal-trajectories", type=Path, default=None, metavar="NPZ",
                   help="copy this goal_trajectories.npz (another checkpoint's, e.g. checkpoints/pusht's) beside "
                        "the checkpoint instead of writing one from --data or --goal-data, so that a candidate "
                        "plays the same start/goal pairs as that model")
    p.add_argument("--val-windows", type=at_least(1), default=512)
    p.add_argument("--val-every", type=at_least(1), default=250)
    p.add_argument("--logger", default="csv", choices=LOGGERS,
                   help="TorchRL logger of losses, held-out error, learning rate and step time (csv: RUN_DIR/logs/scalars)")
    p.add_argument("--autocast", choices=["auto", "none", "bfloat16"], default="auto",
                   help="run the training forward passes and the loss under autocast in this dtype (the "
                        "weights, AdamW and the held-out error stay fp32). auto (default): bfloat16 where the CPU "
                        "computes it natively (AMX or AVX-512 BF16: 1.6x faster per step there, the same held-out "
                        "curve, docs/results.md), none elsewhere (emulated bf16 is several times slower); a run "
                        "resumes in its own. Recorded in args.json and the checkpoint's card. The shipped "
                        "checkpoints were trained with 'none' (their commands say so)")
    p.add_argument("--ckpt-every", type=at_least(1), default=250)
    p.add_argument("--seed", type=at_least(0), default=0)
    p.add_argument("--threads", type=at_least(1), default=2)
    p.add_argument("--run-dir", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True, help="where the final checkpoint goes")
    return p.parse_args(argv)


def sample_windows(buffer, length, extra=(), mix=None):
    """Windows ``(B, length)`` of ``buffer`` (and of each ``mix`` buffer, concatenated)."""
    batches = [buffer.sample()] + [rb.sample() for rb in (mix or [])]
    keys = ["z_v" if "z_v" in batches[0].keys() else "pixels", "proprio", "action", *extra]
    return torch.cat([b.reshape(-1, length).select(*keys, strict=False) for b in batches])  # (B, length)


@torch.no_grad()
def encoded_buffer(buffer, model, windows: int, length: int, extra=(), chunk: int = 1024) -> ReplayBuffer:
    """An in-memory copy of a trajectory buffer (or of several, pooled) with each frame's pixels
    replaced by the frozen image encoder's ``z_v`` (encoded once, in chunks read from disk),
    sampled in windows of ``length`` frames. Pooled buffers' trajectory ids are offset so that
    no two trajectories share one."""
    buffers = buffer if isinstance(buffer, (list, tuple)) else [buffer]
    parts, offset = [], 0
    bar = tqdm(total=sum(len(rb) for rb in buffers), desc="encode frames", unit="frame", unit_scale=True)
    for rb in buffers:
        n = len(rb)
        rows = read_rows(rb, ["proprio", "action", "episode", *extra])
        latents = []
        for i in range(0, n, chunk):
            latents.append(model.image_encoder(read_rows(rb, ["pixels"], torch.arange(i, min(i + chunk, n)))["pixels"]))
            bar.update(len(latents[-1]))
        rows["z_v"] = torch.cat(latents)
        rows["episode"] = rows["episode"] + offset
        offset = int(rows["episode"].max()) + 1
        parts.append(rows)
    bar.close()
    rows = torch.cat(parts) if len(parts) > 1 else parts[0]
    out = ReplayBuffer(storage=LazyTensorStorage(len(rows)), sampler=SliceSampler(slice_len=length, traj_key="episode"),
                       batch_size=windows * length)
    out.extend(rows)
    return out


@torch.no_grad()
def validation_error(model, windows, chunk=128, rollout_steps=0, object_weight=0.0):
    """Held-out teacher-forced prediction MSE, and the parts the run asks for: the open-loop rollout
    MSE (``rollout_steps``) and the object block's error (``object_weight``), else None."""
    model.eval()
    parts = [pretraining_loss(model, windows[i : i + chunk], rollout_steps=rollout_steps, object_weight=object_weight)[1]
             for i in range(0, windows.shape[0], chunk)]
    model.train()
    mean = lambda key: sum(p[key] for p in parts) / len(parts) if key in parts[0] else None  # noqa: E731
    return mean("pred"), mean("rollout"), mean("object")


def object_targets(data_dir: Path, target: str | None, object_dims: int, state: torch.Tensor):
    """The state features the object block is grounded in: ``target`` (``"module:function"``) or
    the task's ``object_features`` for the buffer at ``data_dir`` (its collection's task); refuses
    features whose width on ``state`` (a simulator state of the buffer) is not ``object_dims``."""
    task = collect_config(data_dir).get("task")
    features = target or (get_task(task).object_features if task in list_tasks() else "")
    if not features:
        raise SystemExit(f"--object-weight: {data_dir} holds {task!r} data, a task with no object_features")
    try:
        fn = resolve(features)
    except (ImportError, AttributeError, ValueError) as e:
        raise SystemExit(f"--object-target {features!r}: {e}") from None
    width = fn(torch.as_tensor(state)).shape[-1]
    if width != object_dims:
        raise SystemExit(f"{features} gives {width} features per state, the config's object_dims is "
                         f"{object_dims}: set object_dims to {width}")
    return fn


FRESH_PARTS = (".object_dynamics.", ".proprio_dynamics.",  # parts a run may add to the model it starts from
               ".object_token.", ".object_pos_embedding")
# config fields in which a run may differ from the checkpoint directory it starts from (they add fresh parts
# only), and those it may set where that checkpoint has no object block at all
FRESH_FIELDS = ("object_dynamics", "object_dynamics_width")
ADDED_BLOCK_FIELDS = ("object_dims", "object_scale")


def load_initial_weights(path: Path, model: nn.Module, decoder: nn.Module | None) -> int:
    """Loads a run's ``last.pt`` or a checkpoint directory into ``model`` (and ``decoder``); returns
    the steps it had trained. A run may add an object-dynamics MLP (``object_dynamics: "mlp"``)
    or, on a patch-token model, an object token to the model it starts from: those parts alone
    may be absent from the file, and start fresh.

    Refuses a file that is not a run checkpoint, or one whose model or decoder does not match this
    run's configuration, before any step is taken.
    """
    if path.is_dir():
        if decoder is not None:
            raise SystemExit(f"--init-from {path}: a checkpoint holds no reconstruction decoder; "
                             "use --reconstruction-weight 0 or a run's last.pt")
        try:  # refuses a checkpoint of another configuration, naming the fields that differ
            stored = JEPAWorldModel.from_checkpoint(path)
            mine, theirs = model.config.to_dict(), stored.config.to_dict()
            free = FRESH_FIELDS + (ADDED_BLOCK_FIELDS if not theirs["object_dims"] else ())
            if any(mine[k] != theirs[k] for k in mine if k not in free):
                JEPAWorldModel.from_checkpoint(path, config=model.config)
        except CheckpointError as err:
            raise SystemExit(f"--init-from {path}: {err}") from None
        weights, steps = stored.state_dict(), int(json.loads((path / "config.json").read_text())["metadata"].get("steps", 0))
        source = f"checkpoint {path} (hash {stored.checkpoint_hash})"
    elif not path.is_file():
        raise SystemExit(f"--init-from {path}: no such file (give a run directory's last.pt or a checkpoint directory)")
    else:
        state = torch.load(path, weights_only=False, map_location="cpu")
        if not isinstance(state, dict) or "model" not in state:
            raise SystemExit(f"--init-from {path}: not a checkpoint of recipes/pretrain.py (no 'model' entry)")
        weights, steps, source = state["model"], int(state.get("step", 0)), str(path)
    try:
        missing, unexpected = model.load_state_dict(weights, strict=False)
        fresh = [k for k in missing if any(part in f".{k}" for part in FRESH_PARTS)]
        if unexpected or len(fresh) != len(missing):
            raise RuntimeError(f"missing keys {sorted(set(missing) - set(fresh))}, unexpected keys {sorted(unexpected)}")
        if fresh:  # a part the loaded run did not have starts from its initialisation
            log.info("%s holds no weights for %d tensors of %s, which start fresh", path, len(fresh), FRESH_PARTS)
        if decoder is not None:
            if "decoder" not in state:
                raise SystemExit(f"--init-from {path}: that run had no reconstruction decoder; "
                                 "use --reconstruction-weight 0 or another run")
            decoder.load_state_dict(state["decoder"])
    except RuntimeError as err:
        raise SystemExit(f"--init-from {path}: its weights do not fit this configuration "
                         f"(--preset/--config-override must match the run it came from): {err}") from None
    log.info("initialised from %s (%d steps)", source, steps)
    return steps


def lr_at(step, args):
    # Linear warmup, then cosine decay to 10% of the peak.
    if step < args.warmup:
        return args.lr * (step + 1) / args.warmup
    frac = (step - args.warmup) / max(1, args.steps - args.warmup)
    return args.lr * (0.1 + 0.9 * 0.5 * (1 + torch.cos(torch.tensor(frac * torch.pi)).item()))


def save_curves(run_dir: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    train, val = read_csv(run_dir, "train/pred"), read_csv(run_dir, "val/pred")  # the CSV log, if kept
    if not train:  # another logger, or none: the run's own log
        rows = [json.loads(line) for line in (run_dir / "log.jsonl").read_text().splitlines()]
        train = [(r["step"], r["pred"]) for r in rows if "pred" in r]
        val = [(r["step"], r["val_pred"]) for r in rows if "val_pred" in r]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(*zip(*train), label="train prediction MSE", alpha=0.7)
    if val:
        ax.plot(*zip(*val), "o-", label="held-out prediction MSE")
    ax.set(xlabel="step", ylabel="latent MSE (visual+proprio)", yscale="log", title=run_dir.name)
    ax.legend()
    fig.tight_layout()
    fig.savefig(run_dir / "curves.png", dpi=120)
    plt.close(fig)


def main(argv=None):
    args = parse_args(argv)
    with command_lock(args.run_dir, "pretraining run", min_free_mb=200):
        _pretrain(args, argv)


def _pretrain(args, argv):
    # ---- config ----
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    torch.set_num_threads(args.threads)
    if args.goal_trajectories is not None:
        if args.goal_data is not None:
            raise SystemExit("give --goal-data or --goal-trajectories, not both")
        try:
            with np.load(args.goal_trajectories) as f:
                missing = {"states", "goal_offset"} - set(f.files)
        except (OSError, ValueError) as err:
            raise SystemExit(f"--goal-trajectories {args.goal_trajectories}: not a readable .npz ({err})") from None
        if missing:
            raise SystemExit(f"--goal-trajectories {args.goal_trajectories}: no {sorted(missing)}: not a "
                             f"{GOAL_TRAJECTORIES} of recipes/pretrain.py")
    run_dir = args.run_dir
    run_dir.mkdir(parents=True, exist_ok=True)
    args_file = run_dir / "args.json"
    stored = json.loads(args_file.read_text()) if args_file.exists() else None
    requested = {"none": "float32"}.get(args.autocast, args.autocast)
    hint = "--autocast none trains in float32"
    if stored is not None and stored.get("autocast") == "bfloat16":
        hint = f"{run_dir} trained in bfloat16 so far, so --autocast none starts a new run in another --run-dir"
    if requested == "auto" and stored is not None:  # a run resumes in the dtype it trained in
        requested = "bfloat16" if stored.get("autocast") == "bfloat16" else "float32"
    try:
        dtype = choose_dtype(requested, torch.get_default_device(), "training", hint=hint)
    except ValueError as e:
        raise SystemExit(f"--autocast: {e}") from None
    args.autocast = "bfloat16" if dtype == torch.bfloat16 else "none"  # recorded as chosen, never "auto"
    arg_record = {k: str(v) for k, v in vars(args).items() if k not in ("threads", "logger")}
    defaults = {k: str(v) for k, v in vars(parse_args(["--data", "-", "--run-dir", "-", "--out", "-"])).items()}
    # a run recorded before an option existed ran with what that option does when it is off
    # (--autocast defaulted to none until bf16 was shown to train alike)
    defaults.update(autocast="none")
    previous = {**{k: defaults[k] for k in arg_record}, **stored} if stored is not None else None
    if previous is not None and previous != arg_record:
        changed = ", ".join(f"--{k.replace('_', '-')} {previous.get(k)} (now {v})" for k, v in arg_record.items()
                            if previous.get(k) != v)
        raise SystemExit(
            f"{run_dir} holds a run with other arguments ({args_file}: {changed}); use another --run-dir or the same arguments"
        )
    args_file.write_text(json.dumps(arg_record, indent=2))
    config = WorldModelConfig.preset(args.preset, **json.loads(args.config_override))
    k = config.history

    # ---- build ----
    torch.manual_seed(args.seed)
    if not 0.0 < args.mix_fraction < 1.0:
        raise SystemExit(f"--mix-fraction must be in (0, 1), got {args.mix_fraction}")
    length = max(k, args.rollout_steps) + 1  # frames per window
    n_mix = max(1, round(args.batch_size * args.mix_fraction / len(args.mix_data))) if args.mix_data else 0
    def buffer(path, *rest):
        try:
            return load_buffer(path, *rest)
        except FileNotFoundError as e:  # not a collection (a typo, or collect.py not run yet)
            raise SystemExit(str(e)) from None

    mix_rbs = [buffer(d, SliceSampler(slice_len=length, traj_key="episode"), n_mix * length)
               for d in args.mix_data or []]
    train_rb = buffer(args.data, SliceSampler(slice_len=length, traj_key="episode"),
                      (args.batch_size - n_mix * len(mix_rbs)) * length)
    extra_rbs = [buffer(d) for d in args.extra_data or []]
    if extra_rbs and not args.freeze_encoder:
        raise SystemExit("--extra-data pools collections as the latents of a frozen encoder: give --freeze-encoder "
                         "(an encoder trains on --data's frames alone)")
    for d, rb in zip(args.extra_data or [], extra_rbs):
        differ = collection_differences(args.data, d)
        if not differ and rb.storage[0]["pixels"].shape != train_rb.storage[0]["pixels"].shape:
            differ = [f"frames {tuple(rb.storage[0]['pixels'].shape)}, not {tuple(train_rb.storage[0]['pixels'].shape)}"]
        if differ:
            raise SystemExit(f"--extra-data {d}: another collection than --data {args.data} ({', '.join(differ)}): "
                             "pool collections of one task and frame size")
    val_rb = buffer(args.data / "heldout", SliceSampler(slice_len=length, traj_key="episode"), args.val_windows * length)
    goal_rb = val_rb
    if args.goal_data is not None:
        goal_rb = buffer(args.goal_data)
        if goal_rb.storage[0]["state"].shape != val_rb.storage[0]["state"].shape:
            raise SystemExit(f"--goal-data {args.goal_data}: its states are {tuple(goal_rb.storage[0]['state'].shape)}, "
                             f"{args.data}'s {tuple(val_rb.storage[0]['state'].shape)}: another task's buffer?")
    if args.vcreg_groups is not None and args.vcreg_groups not in train_rb.storage[0].keys():
        raise SystemExit(f"--vcreg-groups {args.vcreg_groups!r}: {args.data} has no such key "
                         f"(it has {sorted(train_rb.storage[0].keys())})")
    if args.object_weight and (args.freeze_encoder or not config.object_dims):
        raise SystemExit("--object-weight grounds an encoder's object block: it needs config object_dims > 0 and a "
                         "trained encoder (not --freeze-encoder)")
    if args.object_target and not args.object_weight:
        raise SystemExit("--object-target names what --object-weight grounds the object block in: give --object-weight")
    to_object = (object_targets(args.data, args.object_target, config.object_dims, train_rb.storage[0]["state"])
                 if args.object_weight else None)
    extra_keys = ([args.vcreg_groups] if args.vcreg_groups else []) + (["state"] if to_object else [])
    if args.freeze_encoder and (args.init_from is None or args.reconstruction_weight or args.straightening_weight):
        raise SystemExit("--freeze-encoder trains on the latents of an encoder loaded with --init-from; "
                         "reconstruction and straightening terms would not change it")
    for d, rb in zip(args.mix_data or [], mix_rbs):
        if rb.storage[0]["pixels"].shape != train_rb.storage[0]["pixels"].shape:
            raise SystemExit(f"--mix-data {d}: frames {tuple(rb.storage[0]['pixels'].shape)}, "
                             f"{args.data}'s {tuple(train_rb.storage[0]['pixels'].shape)}")
    model = JEPAWorldModel.for_config(config)
    if config.encoder == "dinov2":
        model.image_encoder.requires_grad_(False)  # a pretrained ViT stays frozen (DINO-WM)
    if config.has_proprio:
        mean, std = proprio_statistics(train_rb)
        model.proprio_encoder.mean.copy_(mean)
        model.proprio_encoder.std.copy_(std)
    decoder = PixelDecoder(config.visual_dim, config.image_size) if args.reconstruction_weight > 0 else None
    init_steps = load_initial_weights(args.init_from, model, decoder) if args.init_from is not None else 0
    if args.action_stats == "fit":
        a_mean, a_std = action_statistics(train_rb)
        if args.init_from is not None:
            model.set_action_statistics(a_mean, a_std)  # refolded: the loaded encoder keeps its function
        else:
            model.action_encoder.mean.copy_(a_mean.repeat(config.frameskip))
            model.action_encoder.std.copy_(a_std.repeat(config.frameskip))
        log.info("action statistics: mean %s, std %s", a_mean.tolist(), a_std.tolist())
    if args.rest_scale != 1.0:
        if not (args.freeze_encoder and config.object_dims):
            raise SystemExit("--rest-scale rescales a frozen encoder's z_v around its object block: it needs "
                             "--freeze-encoder and config object_dims > 0")
        with torch.no_grad():  # the rest's LayerNorm: its output scales with its affine
            norm = model.image_encoder.norm if config.object_token else model.image_encoder.head.rest[-1]  # the cells
            norm.weight.mul_(args.rest_scale)
            norm.bias.mul_(args.rest_scale)
    if args.freeze_encoder:
        model.image_encoder.requires_grad_(False)
        extra = [args.vcreg_groups] if args.vcreg_groups else []
        log.info("encoding every frame once with the frozen image encoder")
        train_rb = encoded_buffer([train_rb, *extra_rbs], model, train_rb.batch_size // length, length, extra)
        val_rb = encoded_buffer(val_rb, model, args.val_windows, length)
        mix_rbs = [encoded_buffer(rb, model, rb.batch_size // length, length, extra) for rb in mix_rbs]
    trained = nn.ModuleList([model] + ([decoder] if decoder is not None else []))
    optimizer = torch.optim.AdamW([p for p in trained.parameters() if p.requires_grad], lr=args.lr,
                                  weight_decay=args.weight_decay)
    g = torch.random.get_rng_state()
    torch.manual_seed(args.seed + 1)
    val_windows = sample_windows(val_rb, length, extra=extra_keys)  # a fixed validation set
    if to_object is not None:
        val_windows["object"] = to_object(val_windows["state"])
    torch.random.set_rng_state(g)
    start, elapsed = 0, 0.0
    ckpt = run_dir / "last.pt"
    if ckpt.exists():
        state = torch.load(ckpt, weights_only=False)
        model.load_state_dict(state["model"])
        if decoder is not None:
            decoder.load_state_dict(state["decoder"])
        optimizer.load_state_dict(state["optimizer"])
        torch.random.set_rng_state(state["rng"])
        start, elapsed = state["step"], state["elapsed"]
        log.info("resumed from %s at step %d", ckpt, start)
        # Steps logged after the checkpoint are played again: drop their log lines.
        lines = (run_dir / "log.jsonl").read_text().splitlines() if (run_dir / "log.jsonl").exists() else []
        kept = [line for line in lines if json.loads(line)["step"] <= start]
        (run_dir / "log.jsonl").write_text("".join(line + "\n" for line in kept))
        truncate_csv(run_dir, start)

    # ---- loop ----
    try:
        logger = make_logger(args.logger, run_dir)
    except ValueError as e:
        raise SystemExit(f"--logger {args.logger}: {e}") from None
    model.train()
    autocast = ((lambda: torch.autocast(device_of(model).type, dtype=torch.bfloat16)) if args.autocast == "bfloat16"
                else contextlib.nullcontext)
    t0 = time.time() - elapsed
    last_logged = (start, time.time())
    logf = open(run_dir / "log.jsonl", "a")
    bar = tqdm(range(start, args.steps), initial=start, total=args.steps, desc=f"pretrain {args.data.name}")
    for step in bar:
        for group in optimizer.param_groups:
            group["lr"] = lr_at(step, args)
        windows = sample_windows(train_rb, length, extra=extra_keys, mix=mix_rbs)
        if to_object is not None:
            windows["object"] = to_object(windows["state"])  # (B, length, object_dims)
        with autocast():
            loss, parts = pretraining_loss(
                model, windows, variance_weight=args.variance_weight, covariance_weight=args.covariance_weight,
                visual_variance_weight=args.visual_variance_weight,
                visual_covariance_weight=args.visual_covariance_weight, group_key=args.vcreg_groups,
                decoder=decoder, reconstruction_weight=args.reconstruction_weight,
                straightening_weight=args.straightening_weight, rollout_steps=args.rollout_steps,
                rollout_proprio_weight=args.rollout_proprio_weight, object_weight=args.object_weight,
            )
        if not torch.isfinite(loss):
            raise FloatingPointError(f"non-finite pretraining loss at step {step}: {parts}")
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(trained.parameters(), 1.0)
        optimizer.step()
        record = {"step": step + 1, "loss": float(loss.detach()), **parts, "time": time.time() - t0}
        if (step + 1) % args.val_every == 0 or step + 1 == args.steps:
            record["val_pred"], rollout, obj = validation_error(model, val_windows, rollout_steps=args.rollout_steps,
                                                                object_weight=args.object_weight)
            record.update({k: v for k, v in (("val_rollout", rollout), ("val_object", obj)) if v is not None})
            bar.set_postfix(pred=f"{parts['pred']:.4f}", val=f"{record['val_pred']:.4f}")
        if (step + 1) % 10 == 0 or "val_pred" in record:
            logf.write(json.dumps(record) + "\n")
            logf.flush()
            if logger is not None:
                now = time.time()
                val_keys = ("val_pred", "val_rollout", "val_object")
                scalars = {f"train/{k}": v for k, v in record.items() if k not in ("step", "time", *val_keys)}
                scalars.update({f"val/{k[4:]}": record[k] for k in val_keys if k in record})
                scalars["lr"] = optimizer.param_groups[0]["lr"]
                scalars["time/step_s"] = (now - last_logged[1]) / max(step + 1 - last_logged[0], 1)
                for name, value in scalars.items():
                    logger.log_scalar(name, value, step=step + 1)
                last_logged = (step + 1, now)
        if (step + 1) % args.ckpt_every == 0 or step + 1 == args.steps:
            tmp = ckpt.with_suffix(".tmp")
            torch.save(
                {"model": model.state_dict(), "optimizer": optimizer.state_dict(), "rng": torch.random.get_rng_state(),
                 "step": step + 1, "elapsed": time.time() - t0,
                 **({"decoder": decoder.state_dict()} if decoder is not None else {})},
                tmp,
            )
            tmp.replace(ckpt)
    logf.close()

    # ---- save ----
    rows = [json.loads(line) for line in (run_dir / "log.jsonl").read_text().splitlines()]
    last_val = [r for r in rows if "val_pred" in r][-1]
    last_train = [r["pred"] for r in rows if "pred" in r][-20:]
    metadata = {
        "data": str(args.data),
        **({"extra_data": [str(d) for d in args.extra_data]} if args.extra_data else {}),
        "train_rows": len(train_rb),
        "heldout_rows": len(val_rb),
        "steps": args.steps,
        **({"init_from": str(args.init_from), "init_steps": init_steps} if args.init_from is not None else {}),
        **({"goal_trajectories": str(args.goal_trajectories)} if args.goal_trajectories is not None else {}),
        **({"mix_data": [str(d) for d in args.mix_data], "mix_fraction": args.mix_fraction} if args.mix_data else {}),
        **({"frozen_encoder": True} if args.freeze_encoder else {}),
        **({"rest_scale": args.rest_scale} if args.rest_scale != 1.0 else {}),
        "batch_windows": args.batch_size,
        **({"autocast": args.autocast} if args.autocast != "none" else {}),
        "train_seconds": round(last_val["time"], 1),
        "machine": describe(),
        "final_train_pred_mse": sum(last_train) / len(last_train),
        "final_val_pred_mse": last_val["val_pred"],
        "recipe": shlex.join(["recipes/pretrain.py", *map(str, sys.argv[1:] if argv is None else argv)]),
    }
    model.eval().save(args.out, metadata=metadata)
    if args.goal_trajectories is not None:
        shutil.copyfile(args.goal_trajectories, args.out / GOAL_TRAJECTORIES)
    else:
        goal_dir = args.goal_data if args.goal_data is not None else args.data
        save_goal_trajectories(goal_rb, args.out / GOAL_TRAJECTORIES, goal_push_speed(goal_dir))
    save_curves(run_dir)
    log.info("saved %s (hash %s): %s", args.out, model.checkpoint_hash, metadata)
    if args.logger == "csv":
        log.info("scalars (TorchRL CSV logger): %s", run_dir / "logs" / "scalars")


if __name__ == "__main__":
    main()
