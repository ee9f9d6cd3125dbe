"""Episodes of any TorchRL env and their records: the protocol settings, the policy, one episode.

This module knows no task: :func:`run_episode` plays an :class:`~sandwich_rl.AdaptivePlanningPolicy`
in any env that reports ``success``, ``distance`` and ``state`` (paper §IV-A), and
:class:`RecordStore` keeps one JSON record per episode (see :data:`RECORD_FIELDS`), a line of its
cell's file appended whole, so an interrupted run started again loses nothing and repeats nothing. Episode ``e``
of seed ``s`` is seeded with :func:`episode_seed` (start, goal and planner noise), so every arm
sees the same start/goal pairs and the same noise (the paired design). The benchmark's cells of
(condition, arm, seed) episodes, with its checkpoints, planning costs and start/goal sources,
are ``envs.benchmark.run_cell``.
"""
from __future__ import annotations

import gzip
import json
import logging
import math
import os
import subprocess
import time
from dataclasses import asdict, dataclass, replace
from typing import Any
from pathlib import Path

import numpy as np
import torch

from sandwich_rl.adapter import TestTimeAdapter
from sandwich_rl.arms import UPDATE_SCHEDULES
from sandwich_rl.hardware import DTYPE_REQUESTS, choose_dtype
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

PLANNING_DTYPES = DTYPE_REQUESTS  # "auto": the device's own (sandwich_rl.hardware), made concrete by EvalSettings.resolve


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
        planning_dtype: ``"float32"``, ``"bfloat16"`` or ``"auto"``: the dtype of the planner's
            imagined rollouts (:class:`~sandwich_rl.LatentCEMPlanner` ``autocast_dtype``; costs are
            compared in fp32). ``"auto"`` (the ``cpu`` preset's) is bf16 where the CPU computes it
            natively (AMX or AVX-512 BF16) and fp32 elsewhere (:func:`~sandwich_rl.hardware.choose_dtype`),
            made concrete by :meth:`resolve` when a run starts. Every record carries the concrete
            dtype, and a grid does not resume in another.
        planning_compile: run the planner's imagined rollouts through :func:`torch.compile`
            (:class:`~sandwich_rl.LatentCEMPlanner` ``compile``; tens of seconds of compiling per
            context length in each worker process). Recorded and pinned like the dtype: a compiled
            bf16 rollout rounds differently from the eager one.
        update_schedule: how the Sandwich arms step (:data:`~sandwich_rl.arms.UPDATE_SCHEDULES`):
            ``"adajepa"``, the paper's (AdaJEPA's loop), or ``"episode"`` (one Adam per episode,
            eval mode: the schedule of every grid pinned before this option existed). The
            records of adapting arms carry the schedule they stepped with.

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
    planning_compile: bool = False
    update_schedule: str = "adajepa"

    def __post_init__(self):
        if self.planning_dtype not in PLANNING_DTYPES:
            raise ValueError(f"planning_dtype must be one of {PLANNING_DTYPES}, got {self.planning_dtype!r}")
        if self.update_schedule not in UPDATE_SCHEDULES:
            raise ValueError(f"update_schedule must be one of {UPDATE_SCHEDULES}, got {self.update_schedule!r}")

    @property
    def autocast_dtype(self) -> torch.dtype | None:
        if self.planning_dtype == "auto":
            raise ValueError('planning_dtype "auto" is made a dtype by EvalSettings.resolve() when a run starts')
        return None if self.planning_dtype == "float32" else getattr(torch, self.planning_dtype)

    def resolve(self, device: str | torch.device = "cpu") -> EvalSettings:
        """These settings with ``planning_dtype="auto"`` made the dtype ``device`` computes fastest
        (:func:`~sandwich_rl.hardware.choose_dtype`, logged with its reason); an explicit dtype is kept.

        Examples:
            >>> EVAL_PRESETS["cpu"].resolve().planning_dtype in ("float32", "bfloat16")
            True
            >>> EVAL_PRESETS["smoke"].resolve() is EVAL_PRESETS["smoke"]
            True
        """
        if self.planning_dtype != "auto":
            return self
        dtype = choose_dtype("auto", device, "planning")
        return replace(self, planning_dtype=str(dtype).removeprefix("torch."))

    def to_dict(self) -> dict:
        out = asdict(self)
        out["seeds"] = list(self.seeds)
        out["planning"] = dict(self.planning)
        # Left out at the values grids pinned before these options existed were played with, so
        # those still resume (and only with those values).
        for key, default in SETTINGS_BEFORE_OPTIONS.items():
            if out[key] == default:
                del out[key]
        return out


SETTINGS_BEFORE_OPTIONS = {  # what a grid pinned before each of these options existed was played with
    "init_params": None, "online": True, "planning": {}, "planning_dtype": "float32", "update_schedule": "episode",
    "planning_compile": False,
}


EVAL_PRESETS = {
    "smoke": EvalSettings(episodes=2, seeds=(0,), cycles=3, num_candidates=16, top_k=4, optim_steps=2, horizon=3),
    # bf16 planned as well as fp32 on 400 paired episodes (docs/results.md), but is fast only where the CPU
    # computes it natively: "auto" plans in it there and in fp32 elsewhere
    "cpu": EvalSettings(episodes=10, seeds=(0, 1), planning_dtype="auto"),
    "paper": EvalSettings(episodes=50, seeds=(0, 1, 2, 3, 4)),
}

RECORD_FIELDS = (
    "condition", "arm", "seed", "episode", "success", "cycles_used", "final_distance",
    "adapt_loss", "prediction_error", "wall_time", "num_trainable", "skipped_steps",
    "checkpoint_hash", "code_version", "start_state", "goal_state", "states", "planning_dtype",
    "plan_cost", "update_schedule", "planning_compile", "success_tests", "machine",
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


def _shortest(x):
    """Floats as the shortest decimal that reads back as the same float32 (the precision every
    measured value of a record has: env states, distances, losses are float32 tensors)."""
    if type(x) is float:
        return float(str(np.float32(x))) if math.isfinite(x) else x
    if isinstance(x, dict):
        return {k: _shortest(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_shortest(v) for v in x]
    return x


def record_line(record: dict) -> str:
    """A record as the JSON line :class:`RecordStore` writes: every float as the shortest decimal
    of its float32 value (``0.10000000149011612``, the double of float32 ``0.1``, is written
    ``0.1``), which halves the files and loses nothing measured in float32.

    Examples:
        >>> record_line({"final_distance": 0.10000000149011612, "cycles_used": 3, "success": True})
        '{"final_distance": 0.1, "cycles_used": 3, "success": true}'
    """
    return json.dumps(_shortest(record))


class RecordStore:
    """Episode records, one JSON line per episode in one file per cell:
    ``root/records/<condition>/<arm>/seed<s>.jsonl``.

    Floats are written at float32 precision (:func:`record_line`). A record is appended whole
    and fsync'd before :meth:`write` returns, so a run killed at any
    moment leaves at most a torn last line: :meth:`load` skips it and the next :meth:`write` cuts
    it off, and the interrupted episode is played again. One process writes a cell at a time (a
    run directory is locked: :class:`~sandwich_rl.locking.RunLock`). Directories written before
    this layout (one ``seed<s>/ep<e>.json`` file per episode) are read as well;
    ``python -m scripts.maintenance.pack_records DIR`` packs them. A finished cell may be archived
    as ``seed<s>.jsonl.gz`` (``pack_records --archive``, a third of the bytes): it reads as before,
    and episodes played after it go to the plain file beside it.

    Examples:
        >>> import tempfile
        >>> store = RecordStore(tempfile.mkdtemp())
        >>> _ = store.write({"condition": "pusht/kv2x", "arm": "sandwich", "seed": 0, "episode": 3,
        ...              "success": True, "checkpoint_hash": "abc"})
        >>> store.cell_file("pusht/kv2x", "sandwich", 0).relative_to(store.root).as_posix()
        'records/pusht__kv2x/sandwich/seed0.jsonl'
        >>> store.exists("pusht/kv2x", "sandwich", 0, 3), [r["success"] for r in store.load()]
        (True, [True])
        >>> store.require_checkpoint("pusht/kv2x", "def", "checkpoints/pusht")
        Traceback (most recent call last):
        ...
        ValueError: ... holds pusht/kv2x episodes of checkpoint abc, but checkpoints/pusht is now def: ...
    """

    def __init__(self, root: str | Path):
        self.root = Path(root)

    def cell_file(self, condition: str, arm: str, seed: int) -> Path:
        return self.root / "records" / condition.replace("/", "__") / arm / f"seed{seed}.jsonl"

    def legacy_path(self, condition: str, arm: str, seed: int, episode: int) -> Path:
        """Where the per-episode layout kept a record (read, never written)."""
        return self.root / "records" / condition.replace("/", "__") / arm / f"seed{seed}" / f"ep{episode:04d}.json"

    @staticmethod
    def archive_file(file: str | Path) -> Path:
        """Where a cell file's archived (gzip-compressed) records lie: ``seed<s>.jsonl.gz``."""
        return Path(f"{file}.gz")

    @staticmethod
    def has_cell(file: str | Path) -> bool:
        """Whether the cell file ``file`` (``.../seed<s>.jsonl``) or its archive holds records."""
        return Path(file).is_file() or RecordStore.archive_file(file).is_file()

    @staticmethod
    def read_cell(file: str | Path, archived: bool = True) -> list[dict]:
        """The records of one cell file, in the order written (a torn last line left out): its
        archive's first (:meth:`archive_file`, written by ``python -m scripts.maintenance.pack_records
        --archive``; not with ``archived=False``), then the file's own (episodes played after it was
        archived). A ``.gz`` path reads that archive alone."""
        file = Path(file)
        texts = []
        if file.name.endswith(".gz"):
            texts.append(gzip.decompress(file.read_bytes()).decode())
        else:
            archive = RecordStore.archive_file(file)
            if archived and archive.is_file():
                texts.append(gzip.decompress(archive.read_bytes()).decode())
            if file.is_file():
                texts.append(file.read_text())
        records = []
        for text in texts:
            for line in text.splitlines():
                try:
                    records.append(json.loads(line))
                except ValueError:
                    continue  # a line torn by a kill mid-write: that episode is played again
        return records

    def cell(self, condition: str, arm: str, seed: int) -> dict[int, dict]:
        """The cell's records by episode (archived, packed and legacy ones)."""
        out = {}
        legacy = self.cell_file(condition, arm, seed).with_suffix("")
        if legacy.is_dir():
            for p in sorted(legacy.glob("ep*.json")):
                record = json.loads(p.read_text())
                out[record["episode"]] = record
        for record in self.read_cell(self.cell_file(condition, arm, seed)):
            out[record["episode"]] = record
        return out

    def exists(self, condition, arm, seed, episode) -> bool:
        return episode in self.cell(condition, arm, seed)

    def write(self, record: dict) -> dict:
        """Appends ``record``; returns it as stored (floats at float32 precision, :func:`record_line`)."""
        record = _shortest(record)
        file = self.cell_file(record["condition"], record["arm"], record["seed"])
        file.parent.mkdir(parents=True, exist_ok=True)
        with open(file, "a+b") as f:
            size = f.seek(0, os.SEEK_END)
            if size:  # cut off a line torn by a kill, so the new one starts on a line of its own
                f.seek(0)
                data = f.read()
                keep = data.rfind(b"\n") + 1
                if keep != size:
                    f.truncate(keep)
            f.write((json.dumps(record) + "\n").encode())
            f.flush()
            os.fsync(f.fileno())
        return record

    def _cells(self) -> list[tuple[str, str, int]]:
        """``(condition dir, arm, seed)`` of every cell, packed or legacy, in the order the
        per-episode layout's sorted paths had (so reports read records in the same order)."""
        seen = {}
        for p in (self.root / "records").glob("*/*/seed*"):
            packed = p.is_file() and p.name.endswith((".jsonl", ".jsonl.gz"))
            if packed or p.is_dir():
                name = p.name[: p.name.index(".jsonl")] if packed else p.name
                seen[(p.parent.parent.name, p.parent.name, name)] = int(name[len("seed"):])
        return [(cond, arm, seed) for (cond, arm, _), seed in sorted(seen.items())]  # pathlib's order: by parts

    def load(self) -> list[dict]:
        out = []
        for cond, arm, seed in self._cells():
            by_episode = self.cell(cond, arm, seed)
            out += [by_episode[e] for e in sorted(by_episode)]
        return out

    def checkpoint_hash(self, condition: str) -> str | None:
        """The checkpoint hash of the condition's records so far (any arm and seed), or None."""
        slug = condition.replace("/", "__")
        for cond, arm, seed in self._cells():
            records = self.cell(cond, arm, seed) if cond == slug else {}
            if records:
                return next(iter(records.values()))["checkpoint_hash"]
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
            each ``envs.Task``'s ``planning``); ``settings.planning`` overrides them.

    Examples:
        >>> from sandwich_rl import JEPAWorldModel, WorldModelConfig, make_arm
        >>> arm = make_arm("sandwich", JEPAWorldModel(WorldModelConfig.preset("tiny")))
        >>> policy = build_policy(arm, EVAL_PRESETS["smoke"], seed=0, planning={"cost": "all"})
        >>> policy.planner.num_candidates, policy.planner.horizon, policy.planner.cost
        (16, 3, 'all')
    """
    settings = settings.resolve()
    search = dict(num_candidates=settings.num_candidates, top_k=settings.top_k, optim_steps=settings.optim_steps,
                  horizon=settings.horizon)  # the preset's CEM, which ``planning`` may override (a stronger search)
    planner = LatentCEMPlanner(
        arm.model,
        autocast_dtype=settings.autocast_dtype,
        compile=settings.planning_compile,
        **{**search, **(planning or {}), **dict(settings.planning)},
    )
    adapter = TestTimeAdapter(arm, reset=settings.reset, update=settings.online)
    return AdaptivePlanningPolicy(planner, adapter, seed=seed)


def run_episode(env, policy: AdaptivePlanningPolicy, seed: int, settings: EvalSettings,
                video: str | Path | None = None, title: str = "") -> dict:
    """Plays one episode from ``env.set_seed(seed)``; returns the measured part of its record.

    The global torch RNG is seeded too: AdaJEPA arms adapt with dropout on. With ``video``, the
    episode is also written there as a GIF (:mod:`sandwich_rl.video`, captioned ``title``); where
    the env maps proprio to the frame (``proprio_pixels``, the maze and pushing envs) and the model
    has proprio, each frame shows the path the model imagines along its plan. Filming changes
    nothing in the record but its wall time.
    """
    torch.manual_seed(seed)
    env.set_seed(seed)
    policy.reset(seed=seed)
    skipped = policy.adapter.skipped_steps
    to_pixels = getattr(getattr(env, "base_env", env), "proprio_pixels", None) if video is not None else None
    policy.imagine = to_pixels is not None
    t0 = time.perf_counter()
    try:
        rollout = env.rollout(settings.cycles, policy, break_when_any_done=settings.early_stop)
    finally:
        policy.imagine = False
    wall = time.perf_counter() - t0
    if video is not None:
        from sandwich_rl.video import episode_frames, write_gif

        write_gif(video, episode_frames(rollout, title, to_pixels=to_pixels))
    return episode_record(
        rollout["next", "success"].reshape(-1).tolist(),
        float(rollout["next", "distance"][-1]),
        rollout["adapt_loss"].reshape(-1).tolist(),
        rollout["prediction_error"].reshape(-1).tolist(),
        [rollout["state"][0].tolist()] + rollout["next", "state"].tolist(),
        rollout["goal_state"][0].tolist(),
        wall_time=wall,
        skipped_steps=policy.adapter.skipped_steps - skipped,
        excluded_starts=int(rollout["excluded_starts"][0]) if "excluded_starts" in rollout.keys() else None,
        plan_cost=rollout["plan_cost"].reshape(-1).tolist() if "plan_cost" in rollout.keys() else None,
    )


def episode_record(successes: list[bool], final_distance: float, adapt_loss: list[float],
                   prediction_error: list[float], states: list, goal_state: list, *, wall_time: float,
                   skipped_steps: int, excluded_starts: int | None = None,
                   plan_cost: list[float] | None = None) -> dict:
    """The measured part of an episode's record from its per-cycle measurements, whichever loop
    played it (:func:`run_episode`, or :func:`sandwich_rl.batched.play_episodes` for several).

    ``states`` holds the start state then one per cycle; NaN losses (the first cycle, a skipped
    step) are recorded as ``None``; ``plan_cost`` is each cycle's planning cost (the cheapest
    candidate's, in the latent cost's units; records written before it was kept lack it).

    Examples:
        >>> r = episode_record([False, True], 0.2, [float("nan"), 0.5], [float("nan"), 0.4],
        ...                    [[0.0], [1.0], [2.0]], [2.0], wall_time=1.5, skipped_steps=0)
        >>> r["success"], r["cycles_used"], r["adapt_loss"], r["start_state"]
        (True, 2, [None, 0.5], [0.0])
    """
    nan_to_none = lambda xs: [None if math.isnan(x) else x for x in xs]  # noqa: E731
    success = any(successes)
    return {
        "success": success,
        "cycles_used": successes.index(True) + 1 if success else len(successes),
        "final_distance": final_distance,
        "adapt_loss": nan_to_none(adapt_loss),
        "prediction_error": nan_to_none(prediction_error),
        "wall_time": wall_time,
        "skipped_steps": skipped_steps,
        "start_state": states[0],
        "goal_state": goal_state,
        "states": states,
        **({"excluded_starts": excluded_starts} if excluded_starts is not None else {}),
        **({"plan_cost": plan_cost} if plan_cost is not None else {}),
    }
