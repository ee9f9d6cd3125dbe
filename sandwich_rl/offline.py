"""Offline adaptation: fit an arm's parameters on recorded trajectories, save and reload them.

The loss is the one online adaptation minimises (paper Eq. 5): the latent prediction error of
every window position, through the arm's corrected model, with stop-gradient targets
(:func:`~sandwich_rl.adapter.latent_prediction_errors`). Only the data differ: instead of the
last five transitions of the current episode, all windows of ``K + 1`` frames that stay inside
one trajectory of a replay buffer.

The buffer is read in the format of ``recipes/collect.py`` (one row per observation, in any row
order):

===============  ===========  ========  ===============================================
key              shape        dtype     meaning
===============  ===========  ========  ===============================================
``pixels``       (H, W, 3)    uint8     frame of observation ``t``
``proprio``      (4,)         float32   proprio at ``t`` (only for models that use it)
``action``       (5, 2)       float32   action block executed from ``t`` (any value on
                                        a trajectory's last row)
``episode``      ()           int64     trajectory id
``step``         ()           int64     ``t``
===============  ===========  ========  ===============================================

A trajectory of ``L`` rows holds ``L - 1`` transitions. Fit and validation sets are split by
trajectory, so no validation frame was ever a fitting frame.

Saved parameters (:func:`save_arm_parameters`) are two files in a directory: ``arm.safetensors``
(only the arm's trainable parameters, named as in :meth:`~sandwich_rl.Arm.state_dict`) and
``arm.json`` (provenance: arm, world-model checkpoint hash, code version, and what the caller
adds: buffer, transitions, epochs, validation error).
"""
from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import torch
from safetensors.torch import save_file
from tensordict import TensorDictBase
from torchrl.data import ReplayBuffer
from tqdm import tqdm

from sandwich_rl.adapter import finite_backward, latent_prediction_errors
from sandwich_rl.arms import Arm
from sandwich_rl.world_model import read_safetensors
from sandwich_rl.data import read_rows as _read, window_frames

__all__ = [
    "FitResult",
    "TrajectorySplit",
    "fit_arm",
    "load_arm_parameters",
    "read_provenance",
    "save_arm_parameters",
    "score_arm",
    "split_trajectories",
]

log = logging.getLogger(__name__)

PARAMS_FILE = "arm.safetensors"
PROVENANCE_FILE = "arm.json"


@dataclass(frozen=True)
class TrajectorySplit:
    """Which trajectories (episode ids) fit and which validate, and their sizes in transitions."""

    fit_episodes: tuple[int, ...]
    val_episodes: tuple[int, ...]
    fit_transitions: int
    val_transitions: int


@dataclass
class FitResult:
    """What :func:`fit_arm` did.

    Attributes:
        val_errors: validation prediction error after each epoch; ``val_errors[0]`` is the
            error before any step: the frozen model's (every arm starts as the identity, Sandwich up
            to its 1e-4 init).
        train_losses: mean mini-batch loss of each epoch, from epoch 1.
        best_epoch: the epoch whose parameters the arm holds at the end.
        split: the trajectories used.
        num_fit_windows, num_val_windows: windows of ``K + 1`` frames in each set.
        skipped_steps: steps skipped for a non-finite loss or gradient.
        frozen_target_variance, final_target_variance: spread of the validation targets (see
            :func:`score_arm`) before the first step and with the final parameters. Arms that
            change the encoder change their own targets: a shrinking latent lowers the MSE
            without better predictions. The relative errors (error / target variance) expose a
            uniform shrink; :func:`score_arm` also measures a collapse onto few directions.
    """

    val_errors: list[float]
    train_losses: list[float]
    best_epoch: int
    split: TrajectorySplit
    num_fit_windows: int
    num_val_windows: int
    skipped_steps: int = 0
    settings: dict = field(default_factory=dict)
    frozen_target_variance: float = math.nan
    final_target_variance: float = math.nan

    @property
    def frozen_val_error(self) -> float:
        return self.val_errors[0]

    @property
    def final_val_error(self) -> float:
        """The validation error of the parameters the arm holds (the best epoch's)."""
        return self.val_errors[self.best_epoch]

    @property
    def epochs_run(self) -> int:
        return len(self.val_errors) - 1

    def summary(self) -> dict:
        """A JSON-ready account of the fit (the provenance the recipes save with the parameters)."""
        return {
            "transitions": self.split.fit_transitions,
            "val_transitions": self.split.val_transitions,
            "epochs": self.epochs_run,
            "best_epoch": self.best_epoch,
            "frozen_val_error": self.frozen_val_error,
            "final_val_error": self.final_val_error,
            "frozen_target_variance": self.frozen_target_variance,
            "final_target_variance": self.final_target_variance,
            "frozen_relative_error": self.frozen_val_error / self.frozen_target_variance,
            "final_relative_error": self.final_val_error / self.final_target_variance,
            "val_errors": list(self.val_errors),
            "train_losses": list(self.train_losses),
            "num_fit_windows": self.num_fit_windows,
            "num_val_windows": self.num_val_windows,
            "skipped_steps": self.skipped_steps,
            "fit_episodes": list(self.split.fit_episodes),
            "val_episodes": list(self.split.val_episodes),
            "settings": dict(self.settings),
        }


def _check_keys(buffer: ReplayBuffer, needed: list[str], reader: str) -> None:
    if len(buffer) == 0:
        raise ValueError("the buffer is empty")
    have = set(buffer.storage.get(torch.zeros(1, dtype=torch.long)).keys())
    missing = [k for k in needed if k not in have]
    if missing:
        raise KeyError(f"the buffer lacks {missing}: {reader} reads {needed} (see sandwich_rl.offline)")


def split_trajectories(
    episodes: torch.Tensor, *, val_fraction: float, seed: int, max_transitions: int | None = None
) -> TrajectorySplit:
    """Splits trajectories into fit and validation sets, deterministically from ``seed``.

    The validation set depends on ``seed`` and ``val_fraction`` only, so fits on different
    amounts of data (``max_transitions``) are scored on the same held-out trajectories.

    Args:
        episodes: the episode id of every row ``(N,)``.
        val_fraction: fraction of trajectories held out (at least one).
        seed: seed of the permutation of trajectories.
        max_transitions: keep fitting trajectories, in permuted order, while their transitions
            stay within this budget (at least one trajectory). ``None``: all of them.

    Examples:
        >>> split = split_trajectories(torch.arange(10).repeat_interleave(4), val_fraction=0.2, seed=0)
        >>> len(split.fit_episodes), len(split.val_episodes), split.fit_transitions
        (8, 2, 24)
    """
    ids, rows = torch.unique(episodes, return_counts=True)
    if len(ids) < 2:
        raise ValueError(f"need at least 2 trajectories to split into fit and validation sets, got {len(ids)}")
    if not 0 < val_fraction < 1:
        raise ValueError(f"val_fraction must be in (0, 1), got {val_fraction}")
    order = torch.randperm(len(ids), generator=torch.Generator().manual_seed(seed))
    n_val = min(len(ids) - 1, max(1, round(val_fraction * len(ids))))
    val, fit = order[:n_val], order[n_val:]
    transitions = rows - 1
    if max_transitions is not None:
        within = torch.cumsum(transitions[fit], 0) <= max_transitions
        within[0] = True
        fit = fit[within]
    return TrajectorySplit(
        fit_episodes=tuple(sorted(ids[fit].tolist())),
        val_episodes=tuple(sorted(ids[val].tolist())),
        fit_transitions=int(transitions[fit].sum()),
        val_transitions=int(transitions[val].sum()),
    )


def _windows_of(buffer: ReplayBuffer, rows: torch.Tensor, meta: TensorDictBase, keys: list[str], history: int):
    """Frames of the given rows sorted by (episode, step), and the first row of every window of
    ``history + 1`` consecutive steps of one trajectory."""
    meta = meta[rows]
    order = torch.argsort(meta["episode"] * (1 << 32) + meta["step"])
    frames = _read(buffer, keys, rows[order])  # (N,)
    episode, step = meta["episode"][order], meta["step"][order]
    n = len(order) - history
    if n <= 0:
        return frames, torch.zeros(0, dtype=torch.long)
    same = (episode[history:] == episode[:n]) & (step[history:] - step[:n] == history)
    return frames, torch.nonzero(same).squeeze(-1)


def _gather(frames: TensorDictBase, starts: torch.Tensor, history: int) -> TensorDictBase:
    return frames[starts[:, None] + torch.arange(history + 1)]  # (B, K + 1)


def _errors(model, frames: TensorDictBase, starts: torch.Tensor, history: int) -> torch.Tensor:
    flat, windows = window_frames(_gather(frames, starts, history), history)
    return latent_prediction_errors(model, flat, windows)  # (B, K)


@torch.no_grad()
def _validation_error(arm: Arm, frames, starts, history: int, batch_size: int) -> float:
    total, count = 0.0, 0
    for i in range(0, len(starts), batch_size):
        errors = _errors(arm.model, frames, starts[i : i + batch_size], history)
        total += float(errors.double().sum())
        count += errors.numel()
    return total / count


@torch.no_grad()
def _target_features(arm: Arm, frames: TensorDictBase, batch_size: int) -> torch.Tensor:
    """The target features of ``frames`` through the arm's encoders, ``(F, D)`` in float64:
    visual (every token's, for patch models) and proprio."""
    feats = []
    for i in range(0, frames.shape[0], batch_size):
        chunk = frames[i : i + batch_size]
        z_v, z_p = arm.model.encode_obs(chunk["pixels"], chunk.get("proprio", None))
        feats.append(torch.cat([z_v.flatten(1)] + ([z_p] if z_p is not None else []), -1).double())
    return torch.cat(feats)


def _mean_variance(features: torch.Tensor) -> float:
    """Mean over the ``D`` features of ``(F, D)`` of their variance across the ``F`` frames."""
    return float(features.var(0, unbiased=False).mean())


def _effective_dims(features: torch.Tensor) -> float:
    """Participation ratio ``(sum l)^2 / sum l^2`` of the covariance eigenvalues ``l`` of
    ``(F, D)`` features: D for an isotropic spread, 1 when all variance lies on one direction.
    Computed from the smaller of the ``F x F`` Gram and ``D x D`` covariance matrices."""
    x = features - features.mean(0)
    gram = x @ x.T if x.shape[0] <= x.shape[1] else x.T @ x
    eig = torch.linalg.eigvalsh(gram).clamp(min=0)
    return float(eig.sum() ** 2 / (eig.pow(2).sum() + 1e-300))


@torch.no_grad()
def score_arm(
    arm: Arm, buffer: ReplayBuffer, episodes, *, history: int | None = None, batch_size: int = 64
) -> dict:
    """Held-out prediction error of an arm on some trajectories of a buffer, and how to read it.

    Returns ``error`` (the mean latent prediction error over all windows of ``K + 1`` frames in
    the trajectories ``episodes``, as :func:`fit_arm` validates), ``target_variance`` (the mean
    variance across those frames of each target feature, through the arm's own encoders),
    ``relative_error`` (their ratio: 1 is no better than predicting the mean frame) and
    ``effective_dims`` (the participation ratio of the targets' covariance: how many directions
    their variance is spread over).

    Arms that adapt the encoder (``lora``, and the encoder heads of ``predlast`` /
    ``predfirst``) change their own targets, and the raw error cannot tell a better predictor
    from a latent that shrank. The relative error does not change when the latent is scaled, but
    it can still fall when the variance collapses onto a few easily predicted directions; a drop
    in ``effective_dims`` against the frozen model's shows that. Errors of arms whose targets
    kept the frozen model's spread compare directly.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, ReplayBuffer
        >>> from sandwich_rl import JEPAWorldModel, make_arm
        >>> rb = ReplayBuffer(storage=LazyTensorStorage(12))
        >>> _ = rb.extend(TensorDict(
        ...     pixels=torch.randint(0, 256, (12, 16, 16, 3), dtype=torch.uint8),
        ...     proprio=torch.randn(12, 4), action=torch.rand(12, 5, 2),
        ...     episode=torch.arange(2).repeat_interleave(6), step=torch.arange(6).repeat(2),
        ...     batch_size=[12]))
        >>> score = score_arm(make_arm("frozen", JEPAWorldModel("tiny").eval()), rb, [0, 1])
        >>> sorted(score), abs(score["relative_error"] - score["error"] / score["target_variance"]) < 1e-12
        (['effective_dims', 'error', 'relative_error', 'target_variance'], True)
    """
    model = arm.model
    history = model.config.history if history is None else history
    keys = ["pixels", "action"] + (["proprio"] if model.config.has_proprio else [])
    _check_keys(buffer, keys + ["episode", "step"], "score_arm")
    meta = _read(buffer, ["episode", "step"])
    rows = torch.nonzero(torch.isin(meta["episode"], torch.as_tensor(list(episodes)))).squeeze(-1)
    frames, starts = _windows_of(buffer, rows, meta, keys, history)
    if len(starts) == 0:
        raise ValueError(f"no window of {history + 1} consecutive frames in episodes {list(episodes)}")
    modes = {m: m.training for m in model.modules()}
    model.eval()
    try:
        error = _validation_error(arm, frames, starts, history, batch_size)
        features = _target_features(arm, frames, batch_size)
    finally:
        for m, mode in modes.items():
            m.train(mode)
    variance = _mean_variance(features)
    return {"error": error, "target_variance": variance, "relative_error": error / variance,
            "effective_dims": _effective_dims(features)}


def fit_arm(
    arm: Arm,
    buffer: ReplayBuffer,
    *,
    history: int | None = None,
    epochs: int = 20,
    batch_size: int = 64,
    val_fraction: float = 0.2,
    patience: int = 3,
    seed: int = 0,
    max_transitions: int | None = None,
    progress: bool = True,
) -> FitResult:
    """Fits an arm's parameters on the trajectories of a replay buffer (offline adaptation).

    Minimises the online adaptation loss (mean latent prediction error, stop-gradient targets)
    over all windows of ``K + 1`` frames inside a trajectory, with one Adam over the arm's
    parameter groups and learning rates, in shuffled mini-batches, for up to ``epochs`` epochs.
    After every epoch the validation error is measured (model in eval mode); training stops
    after ``patience`` epochs without improvement and the arm ends with the parameters of the
    best epoch, which may be epoch 0 (its initial parameters) if fitting never helped. The
    modules in ``arm.train_modules`` are in train mode during steps, as online. The global RNG
    is left untouched: shuffling and dropout draw from ``seed``, so the same buffer content and
    seed give the same parameters whatever ran before.

    Args:
        arm: the arm to fit (:func:`~sandwich_rl.make_arm`); its parameters are changed in place.
        buffer: a :class:`~torchrl.data.ReplayBuffer` with the keys of the module docstring,
            e.g. from :func:`~sandwich_rl.data.load_buffer`.
        history: context ``K`` of the windows. Defaults to the model's.
        epochs: maximum number of passes over the fitting windows.
        batch_size: windows per step.
        val_fraction: fraction of trajectories held out for validation.
        patience: epochs without a lower validation error before stopping.
        seed: seed of the split, the shuffling and dropout.
        max_transitions: fit on at most this many transitions (whole trajectories; see
            :func:`split_trajectories`). The validation set does not depend on it.
        progress: show a progress bar.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, ReplayBuffer
        >>> from sandwich_rl import JEPAWorldModel, make_arm
        >>> n_traj, rows = 6, 6
        >>> rb = ReplayBuffer(storage=LazyTensorStorage(n_traj * rows))
        >>> _ = rb.extend(TensorDict(
        ...     pixels=torch.randint(0, 256, (n_traj * rows, 16, 16, 3), dtype=torch.uint8),
        ...     proprio=torch.randn(n_traj * rows, 4), action=torch.rand(n_traj * rows, 5, 2),
        ...     episode=torch.arange(n_traj).repeat_interleave(rows), step=torch.arange(rows).repeat(n_traj),
        ...     batch_size=[n_traj * rows]))
        >>> arm = make_arm("sandwich", JEPAWorldModel("tiny").eval())
        >>> result = fit_arm(arm, rb, epochs=3, batch_size=8, progress=False)
        >>> len(result.val_errors), result.final_val_error <= result.frozen_val_error
        (4, True)
    """
    if not arm.adapts:
        raise ValueError(f"arm {arm.name!r} has no parameters to fit")
    model = arm.model
    history = model.config.history if history is None else history
    if not 1 <= history <= model.config.history:
        raise ValueError(f"history must be in 1..{model.config.history} (the predictor's context), got {history}")
    keys = ["pixels", "action"] + (["proprio"] if model.config.has_proprio else [])
    _check_keys(buffer, keys + ["episode", "step"], "fit_arm")
    meta = _read(buffer, ["episode", "step"])
    split = split_trajectories(meta["episode"], val_fraction=val_fraction, seed=seed, max_transitions=max_transitions)
    sets = {}
    for name, ids in (("fit", split.fit_episodes), ("val", split.val_episodes)):
        rows = torch.nonzero(torch.isin(meta["episode"], torch.tensor(ids))).squeeze(-1)
        sets[name] = _windows_of(buffer, rows, meta, keys, history)
    (fit_frames, fit_starts), (val_frames, val_starts) = sets["fit"], sets["val"]
    if len(fit_starts) == 0 or len(val_starts) == 0:
        raise ValueError(f"no window of {history + 1} consecutive frames in the fit or validation trajectories")

    modes = {m: m.training for m in model.modules()}
    model.eval()
    generator = torch.Generator().manual_seed(seed)
    optimizer = torch.optim.Adam([{"params": g["params"], "lr": g["lr"]} for g in arm.param_groups])
    val_errors = [_validation_error(arm, val_frames, val_starts, history, batch_size)]
    frozen_variance = _mean_variance(_target_features(arm, val_frames, batch_size))
    train_losses = []
    best, best_epoch, best_state, waited, skipped = val_errors[0], 0, arm.state_dict(), 0, 0
    log.info("fit %s on %d windows (%d transitions), validate on %d; frozen val error %.5f",
             arm.name, len(fit_starts), split.fit_transitions, len(val_starts), best)
    bar = tqdm(range(1, epochs + 1), desc=f"fit {arm.name}", disable=not progress, unit="epoch")
    try:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)  # dropout of AdaJEPA arms
            for epoch in bar:
                order = fit_starts[torch.randperm(len(fit_starts), generator=generator)]
                losses = []
                for m in arm.train_modules:
                    m.train()
                for i in range(0, len(order), batch_size):
                    loss = _errors(model, fit_frames, order[i : i + batch_size], history).mean()
                    optimizer.zero_grad(set_to_none=True)
                    if not finite_backward(loss, arm.parameters()):
                        skipped += 1
                        continue
                    optimizer.step()
                    losses.append(float(loss.detach()))
                for m in arm.train_modules:
                    m.eval()
                val_errors.append(_validation_error(arm, val_frames, val_starts, history, batch_size))
                train_losses.append(sum(losses) / len(losses) if losses else math.nan)
                bar.set_postfix(train=f"{train_losses[-1]:.4g}", val=f"{val_errors[-1]:.4g}")
                log.info("epoch %d: train %.5f, val %.5f", epoch, train_losses[-1], val_errors[-1])
                if val_errors[-1] < best:
                    best, best_epoch, best_state, waited = val_errors[-1], epoch, arm.state_dict(), 0
                else:
                    waited += 1
                    if waited >= patience:
                        break
        arm.load_state_dict(best_state)
        model.eval()
        final_variance = _mean_variance(_target_features(arm, val_frames, batch_size))
    finally:
        bar.close()
        optimizer.zero_grad(set_to_none=True)
        for m, mode in modes.items():
            m.train(mode)
    if skipped:
        log.warning("%d offline steps skipped for a non-finite loss or gradient", skipped)
    settings = dict(history=history, epochs=epochs, batch_size=batch_size, val_fraction=val_fraction,
                    patience=patience, seed=seed, max_transitions=max_transitions)
    return FitResult(val_errors, train_losses, best_epoch, split, len(fit_starts), len(val_starts), skipped, settings,
                     frozen_variance, final_variance)


def save_arm_parameters(arm: Arm, path: str | Path, provenance: dict | None = None) -> Path:
    """Writes ``path/arm.safetensors`` (the arm's trainable parameters only) and ``path/arm.json``.

    ``arm.json`` holds ``arm`` (its name), ``checkpoint_hash`` (of the world model the arm was
    built on), ``code_version``, ``num_parameters`` and everything in ``provenance`` (e.g. the
    buffer path, number of transitions, epochs, final validation error).

    Args:
        arm: the arm; its model must come from a checkpoint (it needs a ``checkpoint_hash``).
        path: a directory (created if needed).
        provenance: extra JSON-serialisable facts.

    Examples:
        >>> import tempfile
        >>> from sandwich_rl import JEPAWorldModel, make_arm
        >>> tmp = Path(tempfile.mkdtemp())
        >>> wm = JEPAWorldModel("tiny"); _ = wm.save(tmp / "ckpt")
        >>> _ = save_arm_parameters(make_arm("sandwich", wm), tmp / "fit", {"buffer": "data/x"})
        >>> read_provenance(tmp / "fit")["arm"]
        'sandwich'
        >>> load_arm_parameters(make_arm("sandwich", wm), tmp / "fit")["buffer"]
        'data/x'
    """
    from sandwich_rl.evaluation import code_version

    if not arm.adapts:
        raise ValueError(f"arm {arm.name!r} has no parameters to save")
    if arm.model.checkpoint_hash is None:
        raise ValueError("the arm's world model has no checkpoint_hash: load it with JEPAWorldModel.from_checkpoint "
                         "(or save it) first, so the saved parameters name the model they belong to")
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    state = {name: value.contiguous() for name, value in arm.state_dict().items()}
    record = {
        **(provenance or {}),
        "arm": arm.name,
        "checkpoint_hash": arm.model.checkpoint_hash,
        "code_version": code_version(),
        "num_parameters": arm.num_trainable,
    }
    save_file(state, str(path / PARAMS_FILE))
    (path / PROVENANCE_FILE).write_text(json.dumps(record, indent=2, sort_keys=True))
    return path


def read_provenance(path: str | Path, require_params: bool = True) -> dict:
    """The ``arm.json`` of parameters saved by :func:`save_arm_parameters` (with
    ``require_params=False`` also when their ``arm.safetensors`` is gone: a fit's record)."""
    path = Path(path)
    file = path / PROVENANCE_FILE
    if not file.is_file() or (require_params and not (path / PARAMS_FILE).is_file()):
        raise FileNotFoundError(f"{path} holds no saved arm parameters (expected {PARAMS_FILE} and {PROVENANCE_FILE})")
    return json.loads(file.read_text())


def load_arm_parameters(arm: Arm, path: str | Path) -> dict:
    """Loads parameters saved by :func:`save_arm_parameters` into ``arm``; returns their provenance.

    Refuses (``ValueError``) parameters saved for another arm or for a world model with another
    checkpoint hash. To make them the values the adapter's per-episode reset returns to, call
    ``arm.set_initial_state()`` afterwards.
    """
    provenance = read_provenance(path)
    if provenance["arm"] != arm.name:
        raise ValueError(f"{path} holds parameters of arm {provenance['arm']!r}, not of arm {arm.name!r}")
    if provenance["checkpoint_hash"] != arm.model.checkpoint_hash:
        raise ValueError(
            f"{path} holds parameters of an arm on world model {provenance['checkpoint_hash']}, but this arm's world model "
            f"has checkpoint hash {arm.model.checkpoint_hash}: fit the arm again on this checkpoint"
        )
    arm.load_state_dict(read_safetensors(Path(path) / PARAMS_FILE))
    return provenance
