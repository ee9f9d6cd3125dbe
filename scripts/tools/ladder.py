"""The table of a ladder of candidate models scored on the same episodes, from their records.

    python -m scripts.tools.ladder results/candidates/pusht_ladder

A ladder directory holds ``ladder.json``, the condition the rungs are scored on and the rungs in
order::

    {"condition": "pusht/none",
     "rungs": [{"rung": "r0_pushobj_init", "lever": "the shipped pushobj weights", "data": "..."}, ...]}

(a rung's ``"vs"`` names the rung its paired wins and losses are counted against, or a list of
them, by default the one above it, ``"-"`` for none; its ``"condition"`` scores it on another condition of the
same pairs, e.g. a shift; its ``"arm"`` picks one arm of a run directory that holds several; its
``"seeds"`` keeps the records of those seeds only) and
one evaluation run directory per rung (``<dir>/<rung>/records/...``, written by
``recipes/evaluate.py``; or the rung's ``"run"``, a run directory elsewhere in the repository)
beside a copy of that rung's checkpoint ``config.json`` as ``<dir>/<rung>/model_config.json``
(its training facts; the weights are not kept). A push ladder's rung may instead be a run of
the state reference (``{"rung": ..., "reference": "results/reference/X.json", "cost": K}``: the
``K``-th cost of a ``scripts.diagnostics.oracle_planning --json`` file, on the same pairs), so
the pixel models pair against what a model of the simulator state plans with the same cost
and planner. Every rung is
scored on the same episodes (same conditions, seeds, start/goal pairs and planner noise), so the
rungs compare pair by pair: the table gives each rung's success, its paired wins and losses
against another rung on the episodes both played (same seed and episode: the same start/goal
pair and planner noise) with the exact McNemar p-value, ``--first N`` the same on the first ``N``
episodes (over several seeds also each seed's success rate and the per-seed paired difference,
mean ± s.e.), where the task has one, the block-only test beside the benchmark's (a push rung
recorded before AdaJEPA's test was the benchmark's shows "≥": re-scored from its states,
:func:`envs.benchmark.scored`), the mean final distance to the goal (the task's units: px of the block for the push
tasks, cells for the mazes) and the seconds one failing episode took. For the push tasks a second
table says where the episodes end: the pusher's and the block's median distance from their goal
positions at each episode's last state, and each rung's paired difference from the rung it is
paired against (mean ± s.e. over the shared episodes, and on how many it ended closer / further);
a third, the endgame: of the episodes that met the block-only test, in how many the pusher came
within 20 px of its goal position (AdaJEPA's tolerance) while the block was in place, its median
closest approach then, and its median distance at the episode's end; and the goal states' own
pusher speed, which the proprio term of a push task's cost prices (the proprio is x, y, vx, vy).
"""
from __future__ import annotations

import argparse
import json
import math
import statistics
from pathlib import Path

import numpy as np

from envs.benchmark import scored
from envs.push import block_success
from envs.registry import get_condition, get_task
from sandwich_rl.evaluation import RecordStore
from sandwich_rl.metrics import discordant, format_p, mcnemar_exact, mean_se, seed_differences

ROOT = Path(__file__).resolve().parents[2]


def rung_dir(directory: Path, rung: dict) -> Path:
    return ROOT / rung["run"] if "run" in rung else directory / rung["rung"]


def reference_files(rung: dict) -> list[Path]:
    """The ``oracle_planning --json`` file(s) of a reference rung (``"reference"``: a path or a list)."""
    named = rung["reference"]
    return [ROOT / f for f in ([named] if isinstance(named, str) else named)]


def reference_run(path: Path, index: int) -> tuple[dict, dict]:
    """An ``oracle_planning --json`` file's contents and its ``index``-th cost's run."""
    if not path.is_file():
        raise SystemExit(f"{path}: no state-reference JSON (python -m scripts.diagnostics.oracle_planning ... --json {path})")
    found = json.loads(path.read_text())
    runs = found["runs"]
    if not 0 <= index < len(runs):
        raise SystemExit(f"{path}: \"cost\": {index} out of range, the file holds {len(runs)} costs")
    return found, runs[index]


def reference_row(rung: dict, first: int | None = None) -> dict:
    """The facts of a state-reference rung: one cost's episodes of an ``oracle_planning`` JSON (or of
    several, pooled: ``"reference"`` a list).
    The episodes' seeds are the evaluation seed of the pairs they replayed (read from the pairs'
    records when the JSON predates storing them)."""
    episodes = []
    for path in reference_files(rung):  # several files: one run's pairs split between processes, pooled
        found, run = reference_run(path, rung.get("cost", 0))
        mine = [e for e in run["episodes"] if first is None or e["episode"] < first]
        if any(e.get("seed") is None for e in mine):
            pairs = ROOT / found["args"]["pairs"]
            seeds = {r["episode"]: r["seed"] for r in RecordStore.read_cell(pairs)} if RecordStore.has_cell(pairs) else {}
            if not all(e["episode"] in seeds for e in mine):
                raise SystemExit(f"{path}: its episodes name no seed and {pairs} does not give them")
            mine = [{**e, "seed": seeds[e["episode"]]} for e in mine]
        episodes += mine
    failing = [e["seconds"] for e in episodes if not e["success"]]
    key = lambda e: (e["seed"], e["episode"])  # noqa: E731
    return {
        "rung": rung["rung"], "lever": rung.get("lever", run["cost"]), "data": rung.get("data", found["args"].get("data", "")),
        "steps": rung.get("steps", found["args"].get("model_steps")), "minutes": rung.get("minutes"),
        "outcomes": {key(e): bool(e["success"]) for e in episodes},
        "ends": {key(e): (e["agent_err_px"], e["block_err_px"]) for e in episodes},
        "endgame": None,  # the reference keeps no per-block states
        "goal_speeds": None,
        "block": {key(e): bool(e["block_success"]) for e in episodes},
        "rescored": False,
        "final_distance": sum(e["block_err_px"] for e in episodes) / len(episodes),
        "failing_seconds": sum(failing) / len(failing) if failing else float("nan"),
        "val_mse": None, "hash": "state reference", "vs": rung.get("vs"),
    }


def endgame(record: dict) -> float | None:
    """A push episode's pusher's closest approach (px) to its goal position at a state where the
    block met the block-only test; ``None`` where the block never did."""
    goal = record["goal_state"]
    near = [math.dist(s[0:2], goal[0:2]) for s in record["states"] if block_success(np.asarray(s), np.asarray(goal))]
    return min(near) if near else None


def rung_row(directory: Path, rung: dict, condition: str, first: int | None = None) -> dict:
    """The measured facts of one rung (its records of ``condition``, or of the rung's own, of the
    first ``first`` episodes if given, and its training metadata)."""
    if "reference" in rung:
        return reference_row(rung, first)
    run = rung_dir(directory, rung)
    condition = rung.get("condition", condition)
    arm = rung.get("arm")
    records = [scored(r) for r in RecordStore(run).load()
               if r["condition"] == condition and (first is None or r["episode"] < first)
               and (arm is None or r["arm"] == arm) and ("seeds" not in rung or r["seed"] in rung["seeds"])]
    if not records:
        raise SystemExit(f"{run}: no episode records (run recipes/evaluate.py --out {run} first)")
    arms = {r["arm"] for r in records}
    if len(arms) != 1:
        raise SystemExit(f"{run}: {condition} records of the arms {sorted(arms)}: name the rung's \"arm\"")
    hashes = {r["checkpoint_hash"] for r in records}
    if len(hashes) != 1:
        raise SystemExit(f"{run}: records of {len(hashes)} checkpoints {sorted(hashes)}: one model per rung")
    push = (get_task(get_condition(condition).task).simulator == "push"
            and all(r.get("states") and "goal_state" in r for r in records))
    meta_files = [d / "model_config.json" for d in (directory / rung["rung"], run) if (d / "model_config.json").is_file()]
    meta = json.loads(meta_files[0].read_text())["metadata"] if meta_files else {}
    # an episode that played its whole budget (a re-scored one stopped at its block-only success)
    failing = [r["wall_time"] for r in records
               if not (r["success_tests"]["block"] if r.get("success_rescored") else r["success"])]
    return {
        "rung": rung["rung"], "lever": rung.get("lever", ""), "data": rung.get("data", meta.get("data", "")),
        # a rung may state its own training (e.g. none, for a re-planned model)
        "steps": rung.get("steps", meta.get("steps")),
        "minutes": rung.get("minutes", meta["train_seconds"] / 60 if "train_seconds" in meta else None),
        "outcomes": {(r["seed"], r["episode"]): bool(r["success"]) for r in records},
        # the push tasks: how far the pusher and the block end from their goal positions (px)
        "ends": ({(r["seed"], r["episode"]): end_errors(r) for r in records} if push else None),
        "endgame": {(r["seed"], r["episode"]): endgame(r) for r in records} if push else None,
        "goal_speeds": [math.hypot(*r["goal_state"][5:7]) for r in records] if push else None,
        # a task's other test (the push tasks' block-only one); re-scored records bound the benchmark's from below
        "block": ({(r["seed"], r["episode"]): bool(r["success_tests"]["block"]) for r in records}
                  if all("block" in r.get("success_tests", {}) for r in records) else None),
        "rescored": any(r.get("success_rescored") for r in records),
        "final_distance": sum(r["final_distance"] for r in records) / len(records),
        "failing_seconds": sum(failing) / len(failing) if failing else float("nan"),
        "val_mse": meta.get("final_val_pred_mse"),
        "hash": hashes.pop(),
        "vs": rung.get("vs"),
    }


def end_errors(record: dict) -> tuple[float, float]:
    """A push episode's last state: the pusher's and the block's distance (px) from the goal's."""
    last, goal = record["states"][-1], record["goal_state"]
    return math.dist(last[0:2], goal[0:2]), math.dist(last[2:4], goal[2:4])


def paired_bases(rows: list[dict]) -> list[list[dict]]:
    """The rungs each row is paired against: its ``"vs"`` (a name or a list of names), by default
    the row above, none for ``"-"``."""
    by_name = {row["rung"]: row for row in rows}
    bases = []
    for previous, row in zip([None] + rows[:-1], rows):
        vs = row["vs"]
        names = [] if vs == "-" else [vs] if isinstance(vs, str) else list(vs or [])
        bases.append([by_name[n] for n in names if n in by_name] if vs else [previous] if previous else [])
    return bases


def ends_markdown(rows: list[dict]) -> str:
    """Where each push rung's episodes end, paired against the rungs :func:`markdown` pairs it with."""
    lines = ["| rung | pusher's end (median px) | block's end (median px) | pusher, paired (px; closer / further) "
             "| block, paired (px; closer / further) |", "|---|---|---|---|---|"]
    for row, bases in zip(rows, paired_bases(rows)):
        ends = row["ends"]
        cells = [f"{statistics.median(e[i] for e in ends.values()):.0f}" for i in (0, 1)]
        for i in (0, 1):
            paired = []
            for base in bases:
                diffs = [ends[k][i] - base["ends"][k][i] for k in sorted(set(ends) & set(base["ends"]))]
                mean, se = mean_se(diffs)
                paired.append(f"`{base['rung']}`: {mean:+.1f} ± {se:.1f}; {sum(d < 0 for d in diffs)} / {sum(d > 0 for d in diffs)}")
            cells.append(" · ".join(paired) or "–")
        lines.append(f"| `{row['rung']}` | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def endgame_markdown(rows: list[dict]) -> str:
    """Where the push rungs' block-only successes lose AdaJEPA's test: the pusher's approach."""
    lines = ["| rung | met the block-only test | of them, the pusher within 20 px with the block in place "
             "| its closest approach then (median px) | its distance at the end (median px) |",
             "|---|---|---|---|---|"]
    for row in rows:
        if row["endgame"] is None:
            continue
        met = [k for k, ok in row["block"].items() if ok] if row["block"] else []
        near = [row["endgame"][k] for k in met if row["endgame"][k] is not None]
        close = sum(d < 20 for d in near)
        approach = f"{statistics.median(near):.0f}" if near else "–"
        end = f"{statistics.median(row['ends'][k][0] for k in met):.0f}" if met else "–"
        lines.append(f"| `{row['rung']}` | {len(met)} | {close} | {approach} | {end} |")
    return "\n".join(lines)


def success_count(out: dict) -> str:
    return f"{sum(out.values())}/{len(out)} ({100 * sum(out.values()) / len(out):.0f}%)"


def paired_count(out: dict, base: dict) -> str:
    won, lost, n = discordant(out, base)
    return f"+{won} / −{lost} of {n} ({format_p(mcnemar_exact(won, lost), 'p')})"


def markdown(rows: list[dict]) -> str:
    block = any(row["block"] is not None for row in rows)
    lines = ["| rung | lever | data | steps | training (min) | held-out pred. MSE | success "
             "| paired against (won/lost) | " + ("block-only test (paired) | " if block else "")
             + "final distance | s per failing episode | checkpoint |",
             "|---|---|---|---|---|---|---|---|---|---|---|" + ("---|" if block else "")]
    for row, bases in zip(rows, paired_bases(rows)):
        out = row["outcomes"]
        wins = ("≥ " if row["rescored"] else "") + success_count(out)
        seeds = sorted({seed for seed, _ in out})
        if len(seeds) > 1:
            per_seed = (100 * sum(v for (s, _), v in out.items() if s == seed) / sum(s == seed for s, _ in out)
                        for seed in seeds)
            wins += "; per seed " + ", ".join(f"{r:.0f}" for r in per_seed)
        paired = []
        for base in bases:
            paired.append(f"`{base['rung']}`: {paired_count(out, base['outcomes'])}")
            per_seed = seed_differences(out, base["outcomes"])
            if len(per_seed) > 1:  # the paper's reading: per-seed success rates, their paired difference
                diff, se = mean_se(per_seed)
                paired[-1] += f"; per seed {diff:+.1f} ± {se:.1f} pp ({len(per_seed)} seeds)"
        paired = " · ".join(paired) or "–"
        steps = row["steps"] if isinstance(row["steps"], str) else "–" if row["steps"] is None else f"{row['steps']:,}"
        minutes = row["minutes"] if isinstance(row["minutes"], str) else "–" if row["minutes"] is None else f"{row['minutes']:.0f}"
        val = "–" if row["val_mse"] is None else f"{row['val_mse']:.3f}"
        block_cell, b = "", row["block"]
        if block:
            block_cell = "–" if b is None else success_count(b)
            for base in bases if b is not None else []:
                if base["block"] is not None:
                    name = f"`{base['rung']}`: " if len(bases) > 1 else ""
                    block_cell += f"; {name}{paired_count(b, base['block'])}"
            block_cell += " | "
        lines.append(f"| `{row['rung']}` | {row['lever']} | {row['data']} | {steps} | {minutes} | {val} | {wins} | {paired} "
                     f"| {block_cell}{row['final_distance']:.1f} | {row['failing_seconds']:.1f} | `{row['hash']}` |")
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("directory", type=Path, help="a ladder directory with ladder.json")
    p.add_argument("--first", type=int, help="only the first N episodes of every rung")
    args = p.parse_args(argv)
    spec = args.directory / "ladder.json"
    if not spec.is_file():
        raise SystemExit(f"{args.directory}: no ladder.json (the rungs, in order)")
    ladder = json.loads(spec.read_text())
    rungs = [r for r in ladder["rungs"]
             if (all(f.is_file() for f in reference_files(r)) if "reference" in r else (rung_dir(args.directory, r) / "records").is_dir())]
    rows = [rung_row(args.directory, r, ladder["condition"], args.first) for r in rungs]
    print(markdown(rows))
    if all(row["ends"] is not None for row in rows):
        print("\nWhere the episodes end:\n\n" + ends_markdown(rows))
    if any(row["endgame"] is not None for row in rows):
        print("\nThe endgame of the block-only successes:\n\n" + endgame_markdown(rows))
        speeds = next(row["goal_speeds"] for row in rows if row["goal_speeds"] is not None)
        print(f"\nThe goal states' pusher speed, which a proprio term prices: median {statistics.median(speeds):.0f} px/s, "
              f"90th percentile {np.percentile(speeds, 90):.0f} px/s ({len(speeds)} pairs)")


if __name__ == "__main__":
    main()
