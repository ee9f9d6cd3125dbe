"""What a cube model's latent holds of the cube and the arm, and what its predictor carries: the
linear probe and the dynamics diagnostic of :mod:`scripts.diagnostics.pose_probe` on OGBench-Cube.

    python -m scripts.diagnostics.cube_probe checkpoints/cube --data data/cube \\
        [--fit-trajectories 250] [--score-trajectories 50] [--alphas A [A ...]] [--json OUT.json]

``--data`` is the collected cube buffer the model was trained on (``recipes/collect.py --task
cube``); its ``heldout`` split holds trajectories the model never saw.

**The probe.** Ridge regression (:func:`~scripts.diagnostics.pose_probe.fit_ridge`) from the
flattened ``z_v`` (the patch tokens, 16 × 384 for the shipped model) of every frame of
``--fit-trajectories`` training trajectories to the cube's position (``state[14:17]``), the end
effector's (``proprio[0:3]``) and the gripper's opening (``proprio[4]``, OGBench's: the driver
joint's angle over 0.8 rad, 0 open, 1 shut); scored on ``--score-trajectories`` other training
trajectories (outside the probe's fit, inside the model's) and on the held-out split. Median
errors in mm (the gripper in its own units), beside those of predicting the fit's mean. Thousands
of dimensions from a few thousand frames make the ridge ill-conditioned, so its ``alpha`` is
chosen from ``--alphas`` on a held-out part of the fit (:func:`choose_alpha`: fitted on 6/7 of
the fit trajectories, scored on the rest) and the probe refitted on all of them. The same probe
from the mean of the tokens (384 dims) beside it: what survives pooling the patches. Also the
cube's, the effector's and both positions' share of ``z_v``'s variance
(:func:`~scripts.diagnostics.pose_probe.pose_share`): the cube task plans with a squared
distance in ``z_v``, so this is how much of the cost moves with each.

**The diagnostic.** On every 6-frame window of the held-out split (and, for comparison, of the
scored training trajectories), the cube's and the effector's position and the gripper's opening
read by the probe (a) from the encoder's latent of the 6th frame, (b) from the predictor's
5-block open-loop rollout from the first frame (a context of one frame, the executed blocks, the
model's own predictions fed back as the planner imagines), against (c) "it stays" (the first
frame's true value). Medians, on all windows, on those whose cube moved more than the success
radius (4 cm), and on those that lift it (above
:func:`~scripts.diagnostics.cube_outcomes.lift_height` of its start at some frame); with the
rollout's cube error after each block, which tells a predictor that drifts from one that misses
the first step.
"""
from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
import torch

from envs.cube import CUBE_QPOS, CubeEnv
from sandwich_rl import JEPAWorldModel
from sandwich_rl.data import collect_config, load_buffer, trajectory_arrays
from sandwich_rl.hardware import describe
from scripts.diagnostics.cube_outcomes import lift_height
from scripts.diagnostics.pose_probe import HORIZON, encode, fit_ridge, fit_ridges, pose_share, predict_ridge

TARGETS = ("cube x", "cube y", "cube z", "effector x", "effector y", "effector z", "gripper opening")
CUBE, EFFECTOR, GRIPPER = slice(0, 3), slice(3, 6), 6  # columns of cube_targets
ALPHAS = (0.01, 0.1, 1.0, 10.0, 100.0, 1e3, 1e4, 1e5)
KEYS = ["pixels", "state", "proprio", "action"]


def cube_targets(state: np.ndarray, proprio: np.ndarray) -> np.ndarray:
    """Cube states ``(..., 48)`` and ``CubeEnv.proprio()`` ``(..., 5)`` → the probe's targets
    ``(..., 7)``: cube x, y, z and effector x, y, z (m), gripper opening.

    Examples:
        >>> state, proprio = np.zeros(48), np.array([0.4, 0.1, 0.2, 0.0, 0.5])
        >>> state[14:17] = [0.5, 0.0, 0.02]
        >>> cube_targets(state, proprio).tolist()
        [0.5, 0.0, 0.02, 0.4, 0.1, 0.2, 0.5]
    """
    return np.concatenate([state[..., CUBE_QPOS], proprio[..., 0:3], proprio[..., 4:5]], -1).astype(np.float64)


def target_errors(pred: np.ndarray, true: np.ndarray) -> dict[str, float]:
    """Median errors of targets ``(N, 7)``: the cube's and the effector's position and the cube's
    height (mm), the gripper's opening (its units).

    Examples:
        >>> true = np.zeros((2, 7)); pred = true.copy(); pred[:, 2] = 0.003; pred[:, 3] = 0.004
        >>> target_errors(pred, true)
        {'cube_mm': 3.0, 'cube_height_mm': 3.0, 'effector_mm': 4.0, 'gripper': 0.0}
    """
    def distance(part):
        return float(np.median(np.linalg.norm(pred[:, part] - true[:, part], axis=1)))

    return {"cube_mm": 1e3 * distance(CUBE), "cube_height_mm": 1e3 * float(np.median(np.abs(pred[:, 2] - true[:, 2]))),
            "effector_mm": 1e3 * distance(EFFECTOR),
            "gripper": float(np.median(np.abs(pred[:, GRIPPER] - true[:, GRIPPER])))}


def choose_alpha(x_fit, y_fit, x_val, y_val, alphas=ALPHAS) -> tuple[float, dict[float, float]]:
    """The ridge alpha of ``alphas`` whose probe fitted on ``(x_fit, y_fit)`` predicts ``y_val``
    best from ``x_val``, by the mean over targets of the residual's variance over the target's
    (1 − R²); returns it and every alpha's score.

    Examples:
        >>> rng = np.random.default_rng(0)
        >>> x = rng.normal(size=(80, 60)); y = x[:, :1] + 0.3 * rng.normal(size=(80, 1))  # 59 useless dims
        >>> alpha, scores = choose_alpha(x[:60], y[:60], x[60:], y[60:], alphas=(1e-6, 10.0))
        >>> alpha, scores[10.0] < scores[1e-6]
        (10.0, True)
    """
    spread = y_fit.var(0).clip(1e-12)
    scores = {float(a): float(np.mean(((predict_ridge(p, x_val) - y_val) ** 2).mean(0) / spread))
              for a, p in zip(alphas, fit_ridges(x_fit, y_fit, alphas))}
    return min(scores, key=scores.get), scores


def fit_probe(z_fit, y_fit, validation: np.ndarray, alphas=ALPHAS) -> tuple[tuple, dict]:
    """The ridge probe: alpha chosen on the ``validation`` rows of the fit (:func:`choose_alpha`,
    fitted on the others), then refitted on all of them; returns ``(probe, its alpha and scores)``."""
    alpha, scores = choose_alpha(z_fit[~validation], y_fit[~validation], z_fit[validation], y_fit[validation], alphas)
    return fit_ridge(z_fit, y_fit, alpha), {"alpha": alpha, "alpha_scores": scores}


def pooled(z: np.ndarray, tokens: int) -> np.ndarray:
    """Flattened latents ``(N, P * D)`` → the mean of their ``P`` tokens ``(N, D)``."""
    return z.reshape(len(z), tokens, -1).mean(1)


@torch.no_grad()
def cube_dynamics(wm, probe, z: torch.Tensor, targets: np.ndarray, actions: torch.Tensor) -> dict:
    """The probe's reads after :data:`HORIZON` blocks on every window of trajectories: encoder,
    predictor rollout, "it stays"; medians on all windows, moved and lifted ones.

    Args:
        z: the trajectories' encoded frames ``(N, T, P, D)``.
        targets: their :func:`cube_targets` ``(N, T, 7)``.
        actions: their executed blocks ``(N, T, frameskip, action_in)`` (row ``t``'s leads to ``t + 1``).
    """
    starts = range(z.shape[1] - HORIZON)
    first = torch.cat([z[:, t : t + 1] for t in starts])  # (W, 1, P, D)
    last = torch.cat([z[:, t + HORIZON] for t in starts])  # (W, P, D)
    plans = torch.cat([actions[:, t : t + HORIZON] for t in starts])  # (W, H, frameskip, action_in)
    y = np.concatenate([targets[:, t : t + HORIZON + 1] for t in starts])  # (W, H + 1, 7)
    pred, _ = wm.rollout(first, None, wm.encode_action_raw(plans), HORIZON)  # (W, H, P, D)

    def read(latents):  # (W, ..., P, D) -> (W, ..., 7)
        flat = latents.reshape(*latents.shape[:-2], -1).double().numpy()
        return predict_ridge(probe, flat.reshape(-1, flat.shape[-1])).reshape(*flat.shape[:-1], -1)

    reads = {"encoder": read(last), "rollout": read(pred[:, -1]), "stays": y[:, 0]}
    per_block = read(pred)  # (W, H, 7)
    moved = np.linalg.norm(y[:, -1, CUBE] - y[:, 0, CUBE], axis=1) > CubeEnv.success_radius
    lifted = y[:, 1:, 2].max(1) > np.array([lift_height(h) for h in y[:, 0, 2]])
    out = {}
    for name, mask in (("all", np.ones(len(y), dtype=bool)), ("moved", moved), ("lifted", lifted)):
        errors = {k: target_errors(v[mask], y[mask, -1]) for k, v in reads.items()} if mask.any() else {}
        out[name] = {"windows": int(mask.sum()), **{part: {k: e[part] for k, e in errors.items()}
                                                    for part in ("cube_mm", "effector_mm", "gripper")}}
        if mask.any():
            out[name]["cube_mm_rollout_per_block"] = [
                1e3 * float(np.median(np.linalg.norm(per_block[mask, h, CUBE] - y[mask, h + 1, CUBE], axis=1)))
                for h in range(HORIZON)]
    return out


def probe_line(name: str, r: dict) -> str:
    """One scored split of the probe, median errors: the probe / the mean-pooled probe / the mean."""
    return f"  {name} ({r['frames']} frames): " + ", ".join(
        f"{label} {r['flat'][key]:{fmt}} / {r['mean_pooled'][key]:{fmt}} / {r['constant'][key]:{fmt}}"
        for label, key, fmt in (("cube mm", "cube_mm", ".0f"), ("cube height mm", "cube_height_mm", ".0f"),
                                ("effector mm", "effector_mm", ".0f"), ("gripper", "gripper", ".3f")))


def dynamics_line(name: str, d: dict) -> str:
    """One split of the diagnostic, median mm: encoder / predictor's rollout / stays, per subset."""
    def reads(sub, part):
        return " / ".join(f"{d[sub][part][k]:.0f}" for k in ("encoder", "rollout", "stays"))

    subsets = [sub for sub in ("all", "moved", "lifted") if d[sub]["windows"]]
    return (f"  after {HORIZON} blocks on {name} windows (median mm, encoder / predictor's rollout / stays): "
            + "; ".join(f"{s} ({d[s]['windows']}): cube {reads(s, 'cube_mm')}, effector {reads(s, 'effector_mm')}"
                        for s in subsets))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("checkpoint")
    parser.add_argument("--data", type=Path, required=True,
                        help="the cube buffer of recipes/collect.py the model was trained on, with its heldout split")
    parser.add_argument("--fit-trajectories", type=int, default=250,
                        help="training trajectories the probe is fitted on (1/7 of them first choose its alpha)")
    parser.add_argument("--score-trajectories", type=int, default=50,
                        help="other training trajectories the probe and the diagnostic are scored on")
    parser.add_argument("--alphas", type=float, nargs="+", default=list(ALPHAS), help="the ridge alphas to choose from")
    parser.add_argument("--seed", type=int, default=0, help="which training trajectories fit and which score")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    config = collect_config(args.data)
    if config.get("task") != "cube":
        parser.error(f"--data {args.data}: not a cube buffer of recipes/collect.py (its task: {config.get('task')!r})")
    if not (args.data / "heldout").is_dir():
        parser.error(f"--data {args.data}: no heldout split (collect with --heldout-fraction)")
    torch.set_num_threads(1)
    t0 = time.time()
    wm = JEPAWorldModel.from_checkpoint(args.checkpoint).eval()
    if wm.config.has_proprio or wm.config.image_size != config.get("image_size"):
        parser.error(f"{args.checkpoint}: not a cube world model for {args.data} (it must see "
                     f"{config.get('image_size')} px frames and no proprio)")
    train = trajectory_arrays(load_buffer(args.data), KEYS)
    n_fit, n_score, n_train = args.fit_trajectories, args.score_trajectories, len(train["state"])
    if n_fit < 2 or n_score < 1 or n_fit + n_score > n_train:
        parser.error(f"--fit-trajectories (at least 2) and --score-trajectories (at least 1) must share the "
                     f"{n_train} training trajectories of {args.data}")
    order = np.random.default_rng(args.seed).permutation(n_train)
    sets = {"fit": {k: v[order[:n_fit]] for k, v in train.items()},
            "training": {k: v[order[n_fit : n_fit + n_score]] for k, v in train.items()},
            "heldout": trajectory_arrays(load_buffer(args.data / "heldout"), KEYS)}
    z = {k: encode(wm, torch.from_numpy(v["pixels"]).flatten(0, 1), None) for k, v in sets.items()}  # (N * T, P * D)
    y = {k: cube_targets(v["state"], v["proprio"]).reshape(-1, len(TARGETS)) for k, v in sets.items()}

    tokens = wm.config.frame_tokens  # the cells and, on a model that has one, the object token
    validation = np.arange(len(z["fit"])) >= train["state"].shape[1] * (n_fit - math.ceil(n_fit / 7))  # the last 1/7
    lin, chosen = fit_probe(z["fit"], y["fit"], validation, args.alphas)
    lin_pooled, chosen_pooled = fit_probe(pooled(z["fit"], tokens), y["fit"], validation, args.alphas)
    result = {"fit_frames": len(z["fit"]), "alpha_fit_frames": int((~validation).sum()),
              "alpha_validation_frames": int(validation.sum()), "flat": chosen, "mean_pooled": chosen_pooled,
              "pose_share": pose_share(z["fit"], y["fit"][:, :6]),
              "cube_share": pose_share(z["fit"], y["fit"][:, CUBE]),
              "effector_share": pose_share(z["fit"], y["fit"][:, EFFECTOR])}
    for name in ("heldout", "training"):
        result[name] = {"frames": len(z[name]), "flat": target_errors(predict_ridge(lin, z[name]), y[name]),
                        "mean_pooled": target_errors(predict_ridge(lin_pooled, pooled(z[name], tokens)), y[name]),
                        "constant": target_errors(np.broadcast_to(y["fit"].mean(0), y[name].shape), y[name])}
    print(f"{args.checkpoint}: ridge probe from z_v ({z['fit'].shape[1]} dims; alpha {chosen['alpha']:g}, "
          f"{chosen_pooled['alpha']:g} mean-pooled, chosen on {result['alpha_validation_frames']} of the "
          f"{result['fit_frames']} fit frames); median errors, probe / mean-pooled tokens / the mean:")
    print(probe_line("held-out split", result["heldout"]))
    print(probe_line("training trajectories outside the fit", result["training"]))
    print(f"  share of z_v's variance: cube and effector {100 * result['pose_share']:.1f}%, cube "
          f"{100 * result['cube_share']:.1f}%, effector {100 * result['effector_share']:.1f}%")

    dynamics = {}
    for name, label in (("heldout", "held-out"), ("training", "training")):
        n, t = sets[name]["state"].shape[:2]
        dynamics[name] = cube_dynamics(wm, lin, torch.from_numpy(z[name]).float().reshape(n, t, tokens, -1),
                                       y[name].reshape(n, t, -1), torch.from_numpy(sets[name]["action"]))
        print(dynamics_line(label, dynamics[name]))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({
            "checkpoint": args.checkpoint, "data": str(args.data), "args": {k: str(v) for k, v in vars(args).items()},
            "targets": TARGETS, "probe": result, "dynamics": dynamics, "seconds": time.time() - t0,
            "cpu_seconds": time.process_time(),
            "cpu": torch.backends.cpu.get_cpu_capability(), "cpu_model": describe("cpu")}, indent=1) + "\n")


if __name__ == "__main__":
    main()
