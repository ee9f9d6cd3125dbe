"""What a push model's latent holds of the block, and what its predictor carries: a linear probe
and the pose-dynamics diagnostic.

    python -m scripts.diagnostics.pose_probe checkpoints/pusht --buffer data/pusht_mix/heldout \
        [--reference data/pusht_mix] [--states 7000] [--windows 512] [--json OUT.json]

**The probe.** Ridge regression from ``z_v`` of frames rendered at ``--states`` random states
(:meth:`envs.push.PushEnv.random_state`; 6/7 to fit, 1/7 to score) to block x, y, cos θ, sin θ
and agent x, y; median errors on the held-out states in px and degrees. CEM's cost is a squared
distance in ``z_v``, so it sees what a linear read sees. Also the pose's share of ``z_v``'s
variance (:func:`pose_share`: the part of the centred latents' energy that a linear function of
the block's pose explains), which is how much the prediction loss and the planner's distance
weigh the block.

**The diagnostic.** On ``--windows`` held-out 6-frame windows of ``--buffer`` whose block moves,
the block's position read by the probe (a) from the encoder's latent of the last frame, (b) from
the predictor's 5-block open-loop rollout from the first frame with the executed actions (the
model's own predictions fed back, as the planner imagines), against (c) "the block stays"
(the first frame's true position); with ``--reference``, (d) the state reference's own 5-block
error (:func:`scripts.diagnostics.oracle_planning.fit_state_dynamics`), the accuracy a model that plans
reaches; with ``--object-reference``, (e) the same reference fitted on the model's own object
block (from the encoder, divided by its scale) and the proprio instead of the state: how well a
dynamics model can do from what the latent holds, which separates the latent from the predictor.
Medians in px. The success tolerance is 20 px. The same for the pusher (AdaJEPA's test holds it
to the same 20 px jointly with the block): the probe's reading of the encoder and of the rollout,
the rollout's predicted proprio decoded (with its velocity error), "the pusher stays", and the
reference's.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import scipy.linalg
import torch

from envs.push import PushEnv, feature_pixels, feature_units, velocity_pixels, velocity_units
from envs.registry import get_task, list_tasks
from sandwich_rl import JEPAWorldModel
from sandwich_rl.data import collect_config

HORIZON = 5
NAMES = ("block x", "block y", "cos θ", "sin θ", "agent x", "agent y")


def pose_targets(states: np.ndarray) -> np.ndarray:
    """Push states ``(N, 7)`` → the probe's targets ``(N, 6)``: block x, y, cos θ, sin θ, agent x, y."""
    return np.c_[states[:, 2:4], np.cos(states[:, 4]), np.sin(states[:, 4]), states[:, 0:2]]


def fit_ridge(x: np.ndarray, y: np.ndarray, alpha: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ridge ``y ≈ (x - mean) @ w + b`` on standardised targets; returns ``(w, b, mean)``.

    Examples:
        >>> x = np.random.default_rng(0).normal(size=(200, 3)); y = x @ np.array([[1.0], [2.0], [0.0]])
        >>> w, b, m = fit_ridge(x, y, alpha=1e-6)
        >>> np.allclose(predict_ridge((w, b, m), x), y, atol=1e-4)
        True
    """
    return fit_ridges(x, y, [alpha])[0]


def fit_ridges(x: np.ndarray, y: np.ndarray, alphas) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """:func:`fit_ridge` for each of ``alphas``, the centred Gram matrix formed once (at thousands
    of latent dimensions it costs as much as a solve; the solves are Cholesky's)."""
    mean = x.mean(0)
    xc = x - mean
    gram, xty = xc.T @ xc, xc.T @ (y - y.mean(0))
    eye = np.eye(x.shape[1])
    return [(scipy.linalg.solve(gram + alpha * eye, xty, assume_a="pos"), y.mean(0), mean) for alpha in alphas]


def predict_ridge(probe, x: np.ndarray) -> np.ndarray:
    w, b, mean = probe
    return (x - mean) @ w + b


def pose_errors(pred: np.ndarray, true: np.ndarray) -> dict[str, float]:
    """Median errors of probe outputs ``(N, 6)``: block and agent position (px), block angle (°)."""
    ang = np.arctan2(pred[:, 3], pred[:, 2]) - np.arctan2(true[:, 3], true[:, 2])
    return {"block_px": float(np.median(np.linalg.norm(pred[:, 0:2] - true[:, 0:2], axis=1))),
            "angle_deg": float(np.median(np.degrees(np.abs(np.arctan2(np.sin(ang), np.cos(ang)))))),
            "agent_px": float(np.median(np.linalg.norm(pred[:, 4:6] - true[:, 4:6], axis=1)))}


def pose_share(z: np.ndarray, pose: np.ndarray) -> float:
    """Share of the centred latents' energy that a linear function of the block's pose explains:
    ``z`` regressed on ``pose`` (block x, y, cos θ, sin θ), the energy of the fit over ``z``'s.

    It is how much of ``z_v`` moves with the block, hence how much the prediction loss and the
    planner's squared distance weigh it (1: ``z_v`` is the pose; 0: ``z_v`` ignores it).

    Examples:
        >>> rng = np.random.default_rng(0)
        >>> pose = rng.normal(size=(500, 4))
        >>> z = np.c_[pose @ rng.normal(size=(4, 6)), np.zeros((500, 6))]
        >>> round(pose_share(z, pose), 3), round(pose_share(rng.normal(size=(500, 12)), pose), 2)
        (1.0, 0.01)
    """
    zc, pc = z - z.mean(0), np.c_[pose - pose.mean(0)]
    fit = pc @ np.linalg.lstsq(pc, zc, rcond=None)[0]
    return float((fit**2).sum() / (zc**2).sum())


@torch.no_grad()
def encode(wm, pixels: torch.Tensor, proprio: torch.Tensor, chunk: int = 500) -> np.ndarray:
    out = [wm.encode_obs(pixels[i : i + chunk], proprio[i : i + chunk] if wm.config.has_proprio else None)[0]
           for i in range(0, len(pixels), chunk)]
    return torch.cat(out).reshape(len(pixels), -1).numpy().astype(np.float64)


def probe(wm, shape: str = "T", states: int = 7000, seed: int = 0):
    """Fits and scores the ridge probe on rendered random states; returns ``(probe, result dict)``."""
    env = PushEnv(shape=shape, image_size=wm.config.image_size)
    rng = np.random.default_rng(seed)
    s = np.stack([env.random_state(rng) for _ in range(states)])
    pixels = torch.from_numpy(np.stack([env.render_frame(x) for x in s]))
    z = encode(wm, pixels, torch.from_numpy(s[:, [0, 1, 5, 6]]).float())
    y = pose_targets(s)
    fit = np.arange(states) < states * 6 // 7
    model = fit_ridge(z[fit], y[fit])
    return model, {**pose_errors(predict_ridge(model, z[~fit]), y[~fit]), "pose_share": pose_share(z, y[:, :4]),
                   "fit_states": int(fit.sum()), "scored_states": int((~fit).sum())}


def object_block_inputs(wm, z_v: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
    """The features the reference reads from a model's latent ``(N, object_dims + 4)``: the object
    block of ``z_v`` divided by its scale, then the pusher's position and velocity (``proprio``) as
    :func:`~scripts.diagnostics.oracle_planning.state_features` scales them. For an object block
    grounded in the block's position first (:func:`envs.push.object_features`), features 0–1 are
    the block's x, y per 100 px about the centre."""
    p = proprio.float()
    return torch.cat([wm.object_block(z_v.float()),
                      feature_units(p[:, :2]), velocity_units(p[:, 2:])], -1)


def object_block_features(wm):
    """A function of a push buffer's rows (``pixels``, ``proprio``) → :func:`object_block_inputs`
    of their encoded frames: the features the reference fits on a model's own object block."""
    return lambda rows: object_block_inputs(wm, torch.from_numpy(encode(wm, rows["pixels"], rows["proprio"])),
                                            rows["proprio"])


@torch.no_grad()
def pose_dynamics(wm, lin, buffer, windows: int = 512, seed: int = 0, reference=None, object_reference=None,
                  shape: str | None = None) -> dict:
    """Median block-position errors after 5 blocks: encoder, predictor rollout, "stays", reference,
    and the reference fitted on the model's object block (``object_reference``, read through
    :func:`object_block_inputs`); the same for the pusher (``agent_*``: the probe's reading, the
    predicted proprio latent decoded, its velocity error in px/s). With ``shape``, the windows of
    that block only (a PushObj buffer holds several; the probe is fitted on one)."""
    from scripts.diagnostics.oracle_planning import moving_windows

    batch = moving_windows(buffer, windows, seed, shape)
    n = batch.shape[0]
    z_v, z_p = wm.encode_obs(batch["pixels"], batch["proprio"] if wm.config.has_proprio else None)
    z_a = wm.encode_action_raw(batch["action"][:, :HORIZON])
    pred_v, pred_p = wm.rollout(z_v[:, :1], z_p[:, :1] if z_p is not None else None, z_a, HORIZON)
    true = batch["state"][:, -1].double().numpy()
    err = lambda xy, at=slice(2, 4): float(np.median(np.linalg.norm(xy - true[:, at], axis=1)))  # noqa: E731
    agent = lambda xy: err(xy, slice(0, 2))  # noqa: E731
    speed = lambda v: err(v, slice(5, 7))  # noqa: E731
    read_end = predict_ridge(lin, z_v[:, -1].reshape(n, -1).double().numpy())
    read_rollout = predict_ridge(lin, pred_v[:, -1].reshape(n, -1).double().numpy())
    first = batch["state"][:, 0].double().numpy()
    out = {"windows": n, "encoder_px": err(read_end[:, 0:2]), "rollout_px": err(read_rollout[:, 0:2]),
           "stays_px": err(first[:, 2:4]),
           # the pusher: read by the probe, and (its velocity too) from the predicted proprio latent
           "agent_encoder_px": agent(read_end[:, 4:6]), "agent_rollout_px": agent(read_rollout[:, 4:6]),
           "agent_stays_px": agent(first[:, 0:2])}
    if pred_p is not None:
        decoded = wm.decode_proprio(pred_p[:, -1].reshape(n, -1)).double().numpy()
        out |= {"agent_proprio_rollout_px": agent(decoded[:, 0:2]), "agent_speed_rollout": speed(decoded[:, 2:4])}
    if reference is not None:
        from scripts.diagnostics.oracle_planning import feature_positions, state_features

        feats = state_features(batch["state"][:, 0].double()).float()
        pred = reference.rollout(feats, batch["action"][:, :HORIZON].float())[:, -1].double()
        out |= {"reference_px": err(feature_positions(pred).numpy()),
                "agent_reference_px": agent(feature_pixels(pred[:, 0:2]).numpy()),
                "agent_speed_reference": speed(velocity_pixels(pred[:, 6:8]).numpy())}
    if object_reference is not None:
        first = object_block_inputs(wm, z_v[:, 0], batch["proprio"][:, 0])  # the frames already encoded
        pred = object_reference.rollout(first, batch["action"][:, :HORIZON].float())[:, -1]
        out["object_reference_px"] = err(feature_pixels(pred[:, :2]).double().numpy())
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("checkpoint")
    parser.add_argument("--buffer", type=Path, required=True, help="a held-out push buffer of recipes/collect.py")
    parser.add_argument("--states", type=int, default=7000, help="rendered random states (6/7 fit, 1/7 scored)")
    parser.add_argument("--windows", type=int, default=512)
    parser.add_argument("--reference", type=Path, help="a buffer to train the state reference on (its 5-block error)")
    parser.add_argument("--object-reference", type=Path,
                        help="a buffer to fit the state reference on the model's own object block (its 5-block error)")
    parser.add_argument("--shape", help="the block the probe renders and the windows and references keep (default: the "
                        "buffer's collection's, else T)")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    if args.states < 7 or args.windows < 1:
        parser.error("--states must be at least 7 and --windows at least 1")
    task = collect_config(args.buffer).get("task")
    if task not in list_tasks() or get_task(task).simulator != "push":
        parser.error(f"--buffer {args.buffer}: not a push buffer of recipes/collect.py (its task: {task!r})")
    torch.set_num_threads(1)
    wm = JEPAWorldModel.from_checkpoint(args.checkpoint).eval()
    if wm.config.num_patches != 1 or wm.config.proprio_in != 4:
        parser.error(f"{args.checkpoint}: not a push world model (one visual token and the pusher's proprio)")
    shape = args.shape or collect_config(args.buffer).get("shape") or "T"
    lin, result = probe(wm, shape, args.states)
    print(f"{args.checkpoint}: ridge probe from z_v on {result['fit_states']} rendered random states, scored on "
          f"{result['scored_states']}: block {result['block_px']:.1f} px / {result['angle_deg']:.1f}°, agent "
          f"{result['agent_px']:.1f} px (medians); the pose spans {100 * result['pose_share']:.1f}% of z_v's variance")
    reference = None
    if args.reference is not None:
        from scripts.diagnostics.oracle_planning import fit_state_dynamics

        reference = fit_state_dynamics(args.reference, shape=shape)
    object_reference = None
    if args.object_reference is not None:
        if wm.config.object_dims < 2:
            parser.error(f"--object-reference: {args.checkpoint} has no object block holding the block's position")
        from scripts.diagnostics.oracle_planning import fit_state_dynamics

        object_reference = fit_state_dynamics(args.object_reference, features=object_block_features(wm), keys=("pixels",),
                                              shape=shape)
    dyn = pose_dynamics(wm, lin, args.buffer, args.windows, reference=reference, object_reference=object_reference,
                        shape=shape)
    print(f"  block position after 5 blocks on {dyn['windows']} moving held-out windows (median px): encoder "
          f"{dyn['encoder_px']:.0f}, predictor's rollout {dyn['rollout_px']:.0f}, block stays {dyn['stays_px']:.0f}"
          + (f", state reference {dyn['reference_px']:.0f}" if "reference_px" in dyn else "")
          + (f", reference on the object block {dyn['object_reference_px']:.0f}" if "object_reference_px" in dyn else ""))
    print(f"  the pusher after 5 blocks (median px): probe of the encoder {dyn['agent_encoder_px']:.0f}, of the rollout "
          f"{dyn['agent_rollout_px']:.0f}"
          + (f", the rollout's proprio {dyn['agent_proprio_rollout_px']:.0f} (velocity {dyn['agent_speed_rollout']:.0f} "
             "px/s off)" if "agent_proprio_rollout_px" in dyn else "")
          + f", pusher stays {dyn['agent_stays_px']:.0f}"
          + (f", state reference {dyn['agent_reference_px']:.0f} (velocity {dyn['agent_speed_reference']:.0f} px/s off)"
             if "agent_reference_px" in dyn else ""))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"checkpoint": args.checkpoint, "probe": result, "dynamics": dyn,
                                         "cpu": torch.backends.cpu.get_cpu_capability()}, indent=1) + "\n")


if __name__ == "__main__":
    main()
