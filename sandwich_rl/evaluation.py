"""Episodes of any TorchRL env and their records: the protocol settings, the policy, one episode.

This module knows no task: :func:`run_episode` plays an :class:`~sandwich_rl.AdaptivePlanningPolicy`
in any env that reports ``success``, ``distance`` and ``state`` (paper §IV-A), and
:class:`RecordStore` keeps one JSON record per episode (see :data:`RECORD_FIELDS`), written
atomically, so an interrupted run started again loses nothing and repeats nothing. Episode ``e``
of seed ``s`` is seeded with :func:`episode_seed` (start, goal and planner noise), so every arm
sees the same start/goal pairs and the same noise (the paired design). The benchmark's cells of
(condition, arm, seed) episodes, with its checkpoints, planning costs and start/goal sources,
are ``envs.benchmark.run_cell``.
"""
from __future__ import annotations

import json
import logging
import math
import os
import subprocess
import time
from dataclasses import asdict, dataclass
from typing import Any
from pathlib import Path

import torch

from sandwich_rl.adapter import TestTimeAdapter
from sandwich_rl.planner import LatentCEMPlanner
from sandwich_rl.policy import AdaptivePlanningPolicy, episode_seed

__all__ = [
    "EvalSettings",
    "EVAL_PRESETS",
    "RecordStore",
    "build_policy",
    "episode_seed",
    "run_episode",
    "code_version",
]

log = logging.getLogger(__name__)

PLANNING_DTYPES = ("float32", "bfloat16")


@dataclass(frozen=True)
class EvalSettings:
    """Protocol settings of a grid.

    Args:
        episodes: episodes per (condition, arm, seed) cell.
        seeds: evaluation seeds.
        cycles: plan-execute cycles per episode (the budget; 20 in the paper).
        num_candidates, top_k, optim_steps, horizon: CEM settings.
        early_stop: end an episode at its first success (success is sticky, so rates are the
            same; it only saves the remaining cycles).
        reset: the adapter's reset mode, ``"episode"`` (paper) or ``"never"``.
        threads: torch threads per cell (fixed, so results do not depend on the backend).
        init_params: directory of arm parameters saved by
            :func:`~sandwich_rl.offline.save_arm_parameters` (e.g. fitted offline), loaded into
            the arm after it is built and made the state every episode starts from. Arms
            without parameters (``frozen``) ignore it; any other arm must be the saved one.
        online: False makes the arm a fixed correction: the adapter measures the prediction
            error but takes no adaptation step.
        planning: planner keyword arguments over the task's planning cost (for example
            ``{"proprio_weight": 10.0}``), for studies of the planning cost; as a tuple of
            ``(key, value)`` pairs, so the settings stay hashable.
        planning_dtype: ``"float32"`` or ``"bfloat16"``: the dtype of the planner's imagined
            rollouts (:class:`~sandwich_rl.LatentCEMPlanner` ``autocast_dtype``; costs are
            compared in fp32). Every record carries it, and a grid does not resume in another.

    Examples:
        >>> settings = EVAL_PRESETS["cpu"]
        >>> settings.episodes * len(settings.seeds), settings.cycles, settings.num_candidates
        (20, 20, 200)
        >>> from dataclasses import replace
        >>> replace(settings, cycles=10).to_dict()["cycles"]  # the cube's budget
        10
    """

    episodes: int
    seeds: tuple[int, ...]
    cycles: int = 20
    num_candidates: int = 200
    top_k: int = 30
    optim_steps: int = 10
    horizon: int = 5
    early_stop: bool = True
    reset: str = "episode"
    threads: int = 1
    init_params: str | None = None
    online: bool = True
    planning: tuple[tuple[str, Any], ...] = ()
    planning_dtype: str = "float32"

    def __post_init__(self):
        if self.planning_dtype not in PLANNING_DTYPES:
            raise ValueError(f"planning_dtype must be one of {PLANNING_DTYPES}, got {self.planning_dtype!r}")

    @property
    def autocast_dtype(self) -> torch.dtype | None:
        return None if self.planning_dtype == "float32" else getattr(torch, self.planning_dtype)

    def to_dict(self) -> dict:
        out = asdict(self)
        out["seeds"] = list(self.seeds)
        out["planning"] = dict(self.planning)
        # Left out at their defaults, so grids pinned before these options existed still resume.
        for key, default in (("init_params", None), ("online", True), ("planning", {}), ("planning_dtype", "float32")):
            if out[key] == default:
                del out[key]
        return out


EVAL_PRESETS = {
    "smoke": EvalSettings(episodes=2, seeds=(0,), cycles=3, num_candidates=16, top_k=4, optim_steps=2, horizon=3),
    "cpu": EvalSettings(episodes=10, seeds=(0, 1)),
    "paper": EvalSettings(episodes=50, seeds=(0, 1, 2, 3, 4)),
}

RECORD_FIELDS = (
    "condition", "arm", "seed", "episode", "success", "cycles_used", "final_distance",
    "adapt_loss", "prediction_error", "wall_time", "num_trainable", "skipped_steps",
    "checkpoint_hash", "code_version", "start_state", "goal_state", "states", "planning_dtype",
)


def code_version() -> str:
    """``<package version>+<git commit>`` (``+dirty`` when the work tree has changes)."""
    from sandwich_rl import __version__

    root = Path(__file__).resolve().parents[1]
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root, capture_output=True, text=True).stdout.strip()
        return f"{__version__}+{commit}{'.dirty' if dirty else ''}"
    except (OSError, subprocess.CalledProcessError):
        return __version__


class RecordStore:
    """Episode records under ``root/records/<condition>/<arm>/seed<s>/ep<e>.json``, written atomically.

    Examples:
        >>> import tempfile
        >>> store = RecordStore(tempfile.mkdtemp())
        >>> store.write({"condition": "pusht/kv2x", "arm": "sandwich", "seed": 0, "episode": 3,
        ...              "success": True, "checkpoint_hash": "abc"})
        >>> store.path("pusht/kv2x", "sandwich", 0, 3).relative_to(store.root).as_posix()
        'records/pusht__kv2x/sandwich/seed0/ep0003.json'
        >>> store.exists("pusht/kv2x", "sandwich", 0, 3), [r["success"] for r in store.load()]
        (True, [True])
        >>> store.require_checkpoint("pusht/kv2x", "def", "checkpoints/pusht")
        Traceback (most recent call last):
        ...
        ValueError: ... holds pusht/kv2x episodes of checkpoint abc, but checkpoints/pusht is now def: ...
    """

    def __init__(self, root: str | Path):
        self.root = Path(root)

    def path(self, condition: str, arm: str, seed: int, episode: int) -> Path:
        return self.root / "records" / condition.replace("/", "__") / arm / f"seed{seed}" / f"ep{episode:04d}.json"

    def exists(self, condition, arm, seed, episode) -> bool:
        return self.path(condition, arm, seed, episode).is_file()

    def write(self, record: dict) -> None:
        path = self.path(record["condition"], record["arm"], record["seed"], record["episode"])
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + f".tmp{os.getpid()}")
        tmp.write_text(json.dumps(record))
        os.replace(tmp, path)

    def load(self) -> list[dict]:
        return [json.loads(p.read_text()) for p in sorted((self.root / "records").glob("*/*/seed*/ep*.json"))]

    def checkpoint_hash(self, condition: str) -> str | None:
        """The checkpoint hash of the condition's records so far (any arm and seed), or None."""
        for path in (self.root / "records" / condition.replace("/", "__")).glob("*/seed*/ep*.json"):
            return json.loads(path.read_text())["checkpoint_hash"]
        return None

    def require_checkpoint(self, condition: str, checkpoint_hash: str, source) -> None:
        """Refuses (``ValueError``) to add episodes of ``checkpoint_hash`` (loaded from ``source``)
        to a condition whose records so far come from another checkpoint."""
        recorded = self.checkpoint_hash(condition)
        if recorded is not None and recorded != checkpoint_hash:
            raise ValueError(
                f"{self.root} holds {condition} episodes of checkpoint {recorded}, but {source} is now "
                f"{checkpoint_hash}: finishing the grid would mix two models' records; evaluate into another directory"
            )


def build_policy(arm, settings: EvalSettings, seed: int, planning: dict | None = None) -> AdaptivePlanningPolicy:
    """The evaluation's policy for one arm: its CEM planner (the settings' CEM sizes, and the
    planning cost ``planning`` over ``settings.planning``) and its adapter (the settings' reset
    mode; no steps when ``settings.online`` is False).

    Args:
        arm: the :class:`~sandwich_rl.Arm` to play.
        settings: the protocol.
        seed: the policy's base seed (:class:`~sandwich_rl.AdaptivePlanningPolicy`).
        planning: :class:`~sandwich_rl.LatentCEMPlanner` cost options of the task (e.g.
            ``{"cost": "staged", "proprio_weight": 1.0}``; the benchmark's are
            ``envs.benchmark.TASK_PLANNING``); ``settings.planning`` overrides them.

    Examples:
        >>> from sandwich_rl import JEPAWorldModel, WorldModelConfig, make_arm
        >>> arm = make_arm("sandwich", JEPAWorldModel(WorldModelConfig.preset("tiny")))
        >>> policy = build_policy(arm, EVAL_PRESETS["smoke"], seed=0, planning={"cost": "all"})
        >>> policy.planner.num_candidates, policy.planner.horizon, policy.planner.cost
        (16, 3, 'all')
    """
    planner = LatentCEMPlanner(
        arm.model,
        num_candidates=settings.num_candidates,
        top_k=settings.top_k,
        optim_steps=settings.optim_steps,
        horizon=settings.horizon,
        autocast_dtype=settings.autocast_dtype,
        **{**(planning or {}), **dict(settings.planning)},
    )
    adapter = TestTimeAdapter(arm, reset=settings.reset, update=settings.online)
    return AdaptivePlanningPolicy(planner, adapter, seed=seed)


def run_episode(env, policy: AdaptivePlanningPolicy, seed: int, settings: EvalSettings,
                video: str | Path | None = None, title: str = "") -> dict:
    """Plays one episode from ``env.set_seed(seed)``; returns the measured part of its record.

    The global torch RNG is seeded too: AdaJEPA arms adapt with dropout on. With ``video``, the
    episode is also written there as a GIF (:mod:`sandwich_rl.video`, captioned ``title``).
    """
    torch.manual_seed(seed)
    env.set_seed(seed)
    policy.reset(seed=seed)
    skipped = policy.adapter.skipped_steps
    t0 = time.perf_counter()
    rollout = env.rollout(settings.cycles, policy, break_when_any_done=settings.early_stop)
    wall = time.perf_counter() - t0
    if video is not None:
        from sandwich_rl.video import episode_frames, write_gif

        write_gif(video, episode_frames(rollout, title))
    success = rollout["next", "success"].reshape(-1)
    first = int(torch.nonzero(success)[0, 0]) + 1 if bool(success.any()) else len(success)
    nan_to_none = lambda xs: [None if math.isnan(x) else x for x in xs]  # noqa: E731
    return {
        "success": bool(success.any()),
        "cycles_used": first,
        "final_distance": float(rollout["next", "distance"][-1]),
        "adapt_loss": nan_to_none(rollout["adapt_loss"].reshape(-1).tolist()),
        "prediction_error": nan_to_none(rollout["prediction_error"].reshape(-1).tolist()),
        "wall_time": wall,
        "skipped_steps": policy.adapter.skipped_steps - skipped,
        "start_state": rollout["state"][0].tolist(),
        "goal_state": rollout["goal_state"][0].tolist(),
        "states": [rollout["state"][0].tolist()] + rollout["next", "state"].tolist(),
        **({"excluded_starts": int(rollout["excluded_starts"][0])} if "excluded_starts" in rollout.keys() else {}),
    }
