"""Test-time adaptation benchmark: a grid of (condition, arm, seed) cells of planning episodes.

Usage::

    # the README's main job: Medium Maze damping x50, Frozen vs Sandwich, a handful of episodes
    python recipes/evaluate.py --conditions medium_maze/damping50x --arms frozen sandwich \\
        --episodes 4 --seeds 0 --out runs/quickstart

    # the cpu grid over all 28 conditions, two worker processes of one thread, the rollouts
    # compiled (worth it for a long grid: 40-110 s of compiling per worker and model type)
    python recipes/evaluate.py --conditions all --arms frozen predlast predfirst sandwich \\
        --preset cpu --backend process --workers 2 --threads 1 --compile-planner --out runs/cpu

    # Sandwich fitted offline (recipes/offline_adapt.py), as a fixed correction or adapted further
    python recipes/evaluate.py --conditions pusht/kv2x --arms sandwich --init-params runs/offline/pusht_kv2x \\
        --no-online --out runs/offline_fixed

Conditions are names or groups of ``envs.list_conditions`` (``pusht/*``, ``compound``,
``primary``, ``all``); arms are those of ``sandwich_rl.make_arm``. Every finished episode is one
JSON line of its cell's file ``OUT/records/<condition>/<arm>/seed<s>.jsonl`` (schema:
``sandwich_rl.evaluation.RECORD_FIELDS``); started
again with the same arguments the run skips what is done. ``OUT/grid.json`` pins the arguments:
a different grid into the same directory is refused, except one that grows it (more episodes,
other conditions or arms, the same protocol and checkpoints otherwise; :func:`grow_grid`). Backends: ``inprocess`` (default),
``process`` (a local pool), ``ray`` (cells are Ray tasks of ``--threads`` CPUs each, on the cluster
at ``--ray-address`` or ``$RAY_ADDRESS``, else on a local instance; ``pip install ray``; records
are written by the workers, so on a cluster ``--out`` must be a shared file system). Each cell runs with
``--threads`` torch threads whatever the backend, so the records do not depend on it. Cells are
played seed by seed (every condition and arm of seed 0, then of seed 1, ...), so a long grid that
stops holds whole seeds whose episodes pair across the arms (``recipes/report.py --seeds``).
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import logging
import os
import shlex
import shutil
import sys
import threading
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import replace
from pathlib import Path

from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import envs  # noqa: E402
from sandwich_rl import (ARM_SPECS, ARMS, UPDATE_SCHEDULES, CheckpointError, JEPAWorldModel, LatentCEMPlanner,  # noqa: E402
                         WorldModelConfig)
from sandwich_rl.cli import at_least  # noqa: E402
from envs.benchmark import run_cell  # noqa: E402
from sandwich_rl.evaluation import EVAL_PRESETS, PLANNING_DTYPES, SETTINGS_BEFORE_OPTIONS, RecordStore  # noqa: E402
from sandwich_rl.hardware import choose_dtype  # noqa: E402
from sandwich_rl.locking import command_lock  # noqa: E402
from sandwich_rl.loggers import EXPERIMENT, LOGGERS, make_logger  # noqa: E402
from sandwich_rl.offline import read_provenance  # noqa: E402

log = logging.getLogger("evaluate")
PROGRESS_POLL_S = 10.0  # how often the progress bar of a pool or Ray grid re-counts the records on disk


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--conditions", nargs="+", default=["medium_maze/damping50x"])
    p.add_argument("--arms", nargs="+", default=["frozen", "sandwich"], choices=ARMS)
    p.add_argument("--preset", default="cpu", choices=sorted(EVAL_PRESETS))
    p.add_argument("--seeds", nargs="+", type=at_least(0), help="override the preset's seeds")
    p.add_argument("--episodes", type=at_least(1), help="override the preset's episodes per seed")
    p.add_argument("--cycles", type=at_least(1), help="override the preset's cycle budget")
    p.add_argument("--reset", choices=["episode", "never"], help="adapter reset mode (default: episode)")
    p.add_argument("--no-early-stop", action="store_true", help="play every cycle even after success")
    p.add_argument("--init-params", type=Path,
                   help="arm parameters saved by recipes/offline_adapt.py, loaded before every episode")
    p.add_argument("--no-online", action="store_true",
                   help="no adaptation steps: the arm is a fixed correction (e.g. with --init-params)")
    p.add_argument("--planning", type=json.loads, default={},
                   help='JSON planner arguments over the task\'s own, e.g. \'{"proprio_weight": 10}\'')
    p.add_argument("--planning-dtype", choices=PLANNING_DTYPES,
                   help="dtype of the planner's imagined rollouts (default: the preset's: auto for cpu, float32 for "
                        "smoke and paper). auto is bfloat16 where the CPU computes it natively (AMX or AVX-512 "
                        "BF16) and float32 elsewhere, where bf16 is emulated and several times slower; a grid "
                        "resumes in the dtype its records pin. Recorded in every record")
    p.add_argument("--compile-planner", action=argparse.BooleanOptionalAction, default=None,
                   help="run the planner's imagined rollouts through torch.compile (default: the preset's, off; "
                        "40-110 s of compiling per worker and model type, then 1.1-1.3x faster bf16 cycles, "
                        "1.1x fp32 rollouts: docs/results.md); recorded and pinned like the dtype")
    p.add_argument("--update-schedule", choices=UPDATE_SCHEDULES,
                   help="how the Sandwich arms step: adajepa (default, the paper's: a fresh Adam every step, "
                        "the predictor in train mode, as AdaJEPA's arms) or episode (one Adam per episode, eval "
                        "mode; the schedule of the grids recorded before this option); recorded in every record")
    p.add_argument("--checkpoints", type=Path, default=Path("checkpoints"))
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--backend", choices=["inprocess", "process", "ray"], default="inprocess")
    p.add_argument("--workers", type=at_least(1),
                   help="worker processes of --backend process (default: the cores this process may use over "
                        "--threads; the records do not depend on it)")
    p.add_argument("--batch-episodes", type=at_least(1), default=1,
                   help="play this many episodes of a cell together (frozen and Sandwich arms): one predictor "
                        "batch for all their candidates; records equal sequential ones to float tolerance")
    p.add_argument("--ray-address", help="Ray cluster to join (default: $RAY_ADDRESS, else a local instance)")
    p.add_argument("--threads", type=at_least(1), default=1, help="torch threads per cell")
    p.add_argument("--video", type=at_least(0), default=0, metavar="N",
                   help="write the first N episodes of each cell as GIFs under OUT/videos (observed | goal, per cycle)")
    p.add_argument("--logger", default="csv", choices=LOGGERS,
                   help="TorchRL logger of every episode's success, final distance, cycles and adaptation loss "
                        "(csv: OUT/logs/scalars/<condition>/<arm>/seed<s>/, rebuilt from the records)")
    return p.parse_args(argv)


def expand_conditions(patterns) -> dict[str, envs.Condition]:
    """The conditions the patterns name, in order, each once: name -> the registry's Condition
    (looked up here once; the cells get the Condition itself)."""
    conditions = {}
    for pattern in patterns:
        for name in envs.list_conditions(pattern):
            if name not in conditions:
                conditions[name] = envs.get_condition(name)
    return conditions


def _exit_with(parent_pid: int) -> None:
    """Pool initializer: the worker ends when the grid's process does (killed or interrupted)
    instead of playing its cell on unseen. Its unfinished episode is lost; records are only ever
    whole, so a restarted grid replays it."""

    def watch():
        while os.getppid() == parent_pid:
            time.sleep(2)
        os._exit(1)

    threading.Thread(target=watch, daemon=True).start()


def _cell(args):
    condition, arm, seed, settings, checkpoints, out, batch, video = args
    logging.basicConfig(level=logging.WARNING)
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    return condition.name, arm, seed, run_cell(condition, arm, seed, settings, checkpoints, out, batch_episodes=batch,
                                               video=video)


def episode_scalars(record: dict) -> dict[str, float]:
    """What the logger gets of one episode record, under ``<condition>/<arm>/seed<s>/``, at step ``episode``.

    Examples:
        >>> r = {"condition": "pusht/kv2x", "arm": "sandwich", "seed": 0, "episode": 3, "success": True,
        ...      "final_distance": 12.5, "cycles_used": 4, "adapt_loss": [None, 0.2, 0.4]}
        >>> episode_scalars(r)["pusht/kv2x/sandwich/seed0/adapt_loss"]
        0.30000000000000004
    """
    prefix = f"{record['condition']}/{record['arm']}/seed{record['seed']}"
    losses = [x for x in record.get("adapt_loss") or [] if x is not None and x == x]
    out = {"success": float(record["success"]), "final_distance": record["final_distance"],
           "cycles_used": record["cycles_used"]}
    if losses:
        out["adapt_loss"] = sum(losses) / len(losses)
    costs = [x for x in record.get("plan_cost") or [] if x is not None and x == x]
    if costs:  # the model's own view of the episode: where it planned from first and last
        out["plan_cost_first"], out["plan_cost_last"] = costs[0], costs[-1]
    return {f"{prefix}/{k}": float(v) for k, v in out.items()}


def _follows_schedule(grid: dict) -> bool:
    """Whether any arm of ``grid`` steps by ``--update-schedule`` (a Sandwich arm)."""
    return any(ARM_SPECS[a].follows_schedule for a in grid["arms"] if a in ARM_SPECS)


def grow_grid(stored: dict, spec: dict) -> dict | None:
    """The grid a run directory holds after ``spec`` is added to ``stored``, or None if they differ.

    A grid may grow: more episodes per cell, other conditions, arms or seeds, with the same
    protocol otherwise and the same checkpoints. Records are seeded per episode, so those already written
    stay what they are; the directory's ``grid.json`` then holds the union.

    Examples:
        >>> old = {"conditions": ["pusht/none"], "arms": ["frozen"], "checkpoints": "c",
        ...        "settings": {"episodes": 20, "cycles": 20}}
        >>> new = {**old, "conditions": ["pusht/kv2x"], "settings": {"episodes": 50, "cycles": 20}}
        >>> grown = grow_grid(old, new)
        >>> grown["conditions"], grown["settings"]["episodes"]
        (['pusht/none', 'pusht/kv2x'], 50)
        >>> grow_grid({**old, "settings": {**old["settings"], "seeds": [0]}},
        ...           {**old, "settings": {**old["settings"], "seeds": [1, 2]}})["settings"]["seeds"]
        [0, 1, 2]
        >>> grow_grid(old, {**old, "settings": {"episodes": 20, "cycles": 10}}) is None
        True

        The update schedule binds only the Sandwich arms: an AdaJEPA arm joins a grid whose
        Sandwich arms stepped in AdaJEPA's loop, and the grid keeps that pin.

        >>> paper = {**old, "arms": ["sandwich"], "settings": {**old["settings"], "update_schedule": "adajepa"}}
        >>> grow_grid(paper, {**old, "arms": ["predlast"]})["settings"]["update_schedule"]
        'adajepa'
        >>> grow_grid(paper, {**old, "arms": ["sandwich"]}) is None  # one Adam per episode: another protocol
        True
    """
    if stored == spec:
        return spec
    followers = [g for g in (stored, spec) if _follows_schedule(g)]
    if len(followers) < 2:  # the schedule binds only the arms that follow it: the grid that has them pins it
        pin = (followers or [stored])[0]["settings"].get("update_schedule")
        stored, spec = ({**g, "settings": {**{k: v for k, v in g["settings"].items() if k != "update_schedule"},
                                           **({"update_schedule": pin} if pin else {})}} for g in (stored, spec))
    same = lambda d: {**d, "conditions": None, "arms": None,  # noqa: E731
                      "settings": {**d["settings"], "episodes": None, "seeds": None}}
    if same(stored) != same(spec):
        return None
    union = lambda a, b: list(a) + [x for x in b if x not in a]  # noqa: E731
    settings = {**spec["settings"], "episodes": max(stored["settings"]["episodes"], spec["settings"]["episodes"])}
    if "seeds" in spec["settings"]:
        settings["seeds"] = union(stored["settings"].get("seeds", []), spec["settings"]["seeds"])
    return {**spec, "conditions": union(stored["conditions"], spec["conditions"]),
            "arms": union(stored["arms"], spec["arms"]), "settings": settings}


def main(argv=None):
    # ---- config ----
    args = parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    logging.getLogger("torchrl").setLevel(logging.WARNING)  # one storage line per episode otherwise
    settings = EVAL_PRESETS[args.preset]
    overrides = {"seeds": tuple(args.seeds) if args.seeds else None, "episodes": args.episodes,
                 "cycles": args.cycles, "reset": args.reset, "threads": args.threads,
                 "planning_dtype": args.planning_dtype, "update_schedule": args.update_schedule,
                 "planning_compile": args.compile_planner,
                 "init_params": str(args.init_params) if args.init_params else None}
    settings = replace(settings, **{k: v for k, v in overrides.items() if v is not None},
                       early_stop=not args.no_early_stop, online=not args.no_online,
                       planning=tuple(sorted(args.planning.items())))
    settings = replace(settings, planning_dtype=planning_dtype(settings.planning_dtype, args.out / "grid.json"))
    weights = args.planning.get("object_weights")
    dims = len(weights) if isinstance(weights, list) and weights else 1  # object_weights' length is the model's to check
    try:  # refuse a typo now (a model with an object block takes every option; each checkpoint is checked below)
        LatentCEMPlanner(JEPAWorldModel(WorldModelConfig.preset("tiny", object_dims=dims)), **search(settings))
    except (TypeError, ValueError) as e:
        raise SystemExit(f"--planning {json.dumps(args.planning)}: {e}") from None
    if args.init_params is not None:
        saved = read_provenance(args.init_params)["arm"]  # fail now, not in the middle of the grid
        if any(a not in ("frozen", saved) for a in args.arms):
            raise SystemExit(f"--init-params {args.init_params} holds {saved!r} parameters: "
                             f"it cannot initialise the arms {[a for a in args.arms if a not in ('frozen', saved)]}")
    try:
        conditions = expand_conditions(args.conditions)
    except KeyError as e:
        raise SystemExit(f"--conditions: {e.args[0]}") from None
    # seed by seed: an interrupted grid holds whole seeds of every cell, which pair (report.py --seeds)
    grid = [(c, a, s) for s in settings.seeds for c in conditions for a in args.arms]
    pinned = settings.to_dict()
    if not any(ARM_SPECS[a].follows_schedule for a in args.arms):
        pinned.pop("update_schedule", None)  # no arm of this grid follows it: frozen and AdaJEPA grids resume as before
    spec = {"conditions": list(conditions), "arms": list(args.arms), "settings": pinned,
            "checkpoints": str(args.checkpoints)}
    with command_lock(args.out, "evaluation", min_free_mb=20):
        _run_grid(args, settings, conditions, grid, spec, argv)


def search(settings) -> dict:
    """The planner's options of ``settings``: the preset's CEM search with ``--planning`` over it."""
    preset = dict(num_candidates=settings.num_candidates, top_k=settings.top_k, optim_steps=settings.optim_steps,
                  horizon=settings.horizon)  # the search build_policy starts from
    return {**preset, **dict(settings.planning)}


def planning_dtype(requested: str, grid_file: Path) -> str:
    """The dtype the grid plans in: ``auto`` is the CPU's own (:func:`sandwich_rl.hardware.choose_dtype`,
    logged with its reason), or, resuming, the dtype the grid's records pin; bf16 where the CPU only
    emulates it is warned about, with what to pass instead."""
    pinned = json.loads(grid_file.read_text()).get("settings", {}).get(
        "planning_dtype", SETTINGS_BEFORE_OPTIONS["planning_dtype"]) if grid_file.exists() else None
    hint = "--planning-dtype float32 plans in float32"
    if pinned == "bfloat16":
        hint = (f"{grid_file.parent}'s records pin bfloat16, so --planning-dtype float32 starts a new grid "
                "in another --out")
    if requested == "auto" and pinned is not None:
        log.info("planning in %s: the dtype %s pins", pinned, grid_file)
        requested = pinned
    return str(choose_dtype(requested, "cpu", "planning", hint=hint)).removeprefix("torch.")


def _run_grid(args, settings, conditions, grid, spec, argv):
    args.out.mkdir(parents=True, exist_ok=True)
    grid_file = args.out / "grid.json"
    if grid_file.exists():
        stored = json.loads(grid_file.read_text())
        grown = grow_grid(stored, spec)
        if grown is None:  # conditions, arms, episodes and seeds may grow: name what may not
            old_settings = stored.get("settings", {})
            changed = [f"checkpoints {stored.get('checkpoints')!r} -> {spec['checkpoints']!r}"
                       ] if stored.get("checkpoints") != spec["checkpoints"] else []
            value = lambda d, k: d.get(k, SETTINGS_BEFORE_OPTIONS.get(k))  # noqa: E731  (left out: the old value)
            changed += [f"settings.{k} {value(old_settings, k)!r} -> {value(spec['settings'], k)!r}"
                        for k in sorted((set(old_settings) | set(spec["settings"])) - {"episodes", "seeds"})
                        if value(old_settings, k) != value(spec["settings"], k)]
            raise SystemExit(f"{args.out} holds another grid (differs in {'; '.join(changed)}); see {grid_file}. "
                             "Use another --out, or the same arguments to resume.")
        spec = grown
    grid_file.write_text(json.dumps(spec, indent=2))
    command = "python recipes/evaluate.py " + shlex.join(sys.argv[1:] if argv is None else map(str, argv))  # pastes back
    commands = (args.out / "command.txt").read_text().splitlines() if (args.out / "command.txt").exists() else []
    if command not in commands:  # a directory grown by several commands lists each, oldest first
        (args.out / "command.txt").write_text("\n".join([*commands, command]) + "\n")

    # ---- run ----
    store = RecordStore(args.out)
    hashes = {}  # refuse now, not in the middle of the grid: a missing or bad checkpoint, two models' records
    for c, condition in conditions.items():
        model = condition.model
        if model not in hashes:
            try:
                wm = JEPAWorldModel.from_checkpoint(args.checkpoints / model)
            except (CheckpointError, FileNotFoundError) as e:
                raise SystemExit(f"{c} is played on the checkpoint {args.checkpoints / model}: {e}") from None
            hashes[model] = wm.checkpoint_hash
            try:
                LatentCEMPlanner(wm, **search(settings))
            except ValueError as e:
                raise SystemExit(f"--planning {json.dumps(args.planning)} on {args.checkpoints / model}: {e}") from None
        if store.checkpoint_hash(c) is not None:
            try:
                store.require_checkpoint(c, hashes[model], args.checkpoints / model)
            except ValueError as e:
                raise SystemExit(str(e)) from None
    try:
        logger = make_logger(args.logger, args.out)
    except ValueError as e:
        raise SystemExit(f"--logger {args.logger}: {e}") from None
    logged = set()

    def log_records(records) -> None:
        """Logs the episodes not logged yet (the records are the truth; the log is a view of them)."""
        for r in records:
            key = (r["condition"], r["arm"], r["seed"], r["episode"])
            if logger is not None and key not in logged:
                logged.add(key)
                for name, value in episode_scalars(r).items():
                    logger.log_scalar(name, value, step=r["episode"])

    if args.logger == "csv":
        shutil.rmtree(args.out / EXPERIMENT / "scalars", ignore_errors=True)  # rebuilt from the records below
    log_records(store.load())
    total = len(grid) * settings.episodes
    on_disk = lambda: sum(sum(e < settings.episodes for e in store.cell(c, a, s)) for c, a, s in grid)  # noqa: E731
    done = on_disk()  # one read per cell
    bar = tqdm(total=total, initial=done, desc=f"{len(grid)} cells", unit="ep")

    def follow_workers():  # workers write the records: the bar follows the files, not finished cells
        bar.update(on_disk() - bar.n)

    log.info("%d cells x %d episodes, %d already done -> %s", len(grid), settings.episodes, done, args.out)
    jobs = [(conditions[c], a, s, settings, args.checkpoints, args.out, args.batch_episodes, args.video)
            for c, a, s in grid]
    if args.backend == "inprocess":
        for c, a, s, *_ in jobs:
            bar.set_postfix_str(f"{c.name} {a} seed{s}")
            run_cell(c, a, s, settings, args.checkpoints, args.out,
                     on_episode=lambda r: (bar.update(1), log_records([r])), batch_episodes=args.batch_episodes,
                     video=args.video)
    elif args.backend == "process":
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
        workers = args.workers or max(1, cores // settings.threads)
        with ProcessPoolExecutor(workers, initializer=_exit_with, initargs=(os.getpid(),)) as pool:
            pending = {pool.submit(_cell, job) for job in jobs}
            while pending:
                finished, pending = wait(pending, timeout=PROGRESS_POLL_S, return_when=FIRST_COMPLETED)
                for future in finished:
                    c, a, s, _ = future.result()
                    bar.set_postfix_str(f"done {c} {a} seed{s}")
                    log_records(store.cell(c, a, s).values())
                follow_workers()
    else:
        if importlib.util.find_spec("ray") is None:
            raise SystemExit("the ray backend needs Ray: pip install 'sandwich-rl[ray]'")
        import ray

        started_here = not ray.is_initialized()
        if started_here:
            ray.init(address=args.ray_address, include_dashboard=False, log_to_driver=False)
        remote = ray.remote(num_cpus=settings.threads)(_cell)
        pending = [remote.remote(job) for job in jobs]
        while pending:
            ready, pending = ray.wait(pending, timeout=PROGRESS_POLL_S)
            for ref in ready:
                c, a, s, _ = ray.get(ref)
                bar.set_postfix_str(f"done {c} {a} seed{s}")
                log_records(store.cell(c, a, s).values())
            follow_workers()
        if started_here:
            ray.shutdown()
    bar.close()

    # ---- summary ----
    records = [r for r in store.load() if r["condition"] in conditions and r["arm"] in args.arms]
    table = {}
    for r in records:
        table.setdefault((r["condition"], r["arm"]), []).append(r["success"])
    if args.logger == "csv":
        print(f"\nper-episode scalars (TorchRL CSV logger): {args.out / EXPERIMENT / 'scalars'}")
    if args.video and (args.out / "videos").is_dir():
        print(f"episode videos: {args.out / 'videos'}")
    print(f"\n{'condition':34s} {'arm':20s} success")
    for (c, a), xs in sorted(table.items()):
        print(f"{c:34s} {a:20s} {100 * sum(xs) / len(xs):5.1f}%  ({sum(xs)}/{len(xs)})")


if __name__ == "__main__":
    main()
