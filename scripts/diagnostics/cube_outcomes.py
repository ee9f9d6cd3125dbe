"""What happened to the cube in each kind of cube episode, from evaluation records.

    python -m scripts.diagnostics.cube_outcomes results/cpu/cube

A start (a held-out dataset state) has the cube either resting on the table or held in the air
by the gripper, and so does its goal 25 steps later. This splits every cube record by those two
facts and prints, per arm and kind: the episodes, the success rate, how often the cube ended on
the table, how often it was lifted during the episode (at a cycle boundary, the only states a
record keeps), how often a cube held at the start was on the table after the first cycle
(dropped at once, where its goal may lie elsewhere), and the mean horizontal distance the cube
travelled.

``--seen DATA`` counts apart the episodes whose start state lies on a trajectory of a collection's
training split (a model fine-tuned on ``DATA`` has seen where those episodes start and, often,
how they go on), so a success rate can be read on the held-out starts alone:

    python -m scripts.diagnostics.cube_outcomes results/cpu/cube --seen data/cube_500

``--reference FILE`` pairs the Frozen ``cube/none`` episodes with the state reference's on the same
start/goal pairs (a ``scripts.diagnostics.cube_reference --json`` file, whose pairs are the
benchmark's: the same seeds and episodes), by kind, with the paired wins and losses:

    python -m scripts.diagnostics.cube_outcomes results/cpu/cube \
        --reference results/reference/search/cube_500_features_grasp.json

Examples:
    >>> rec = {"condition": "cube/none", "arm": "frozen", "success": False,
    ...        "states": [[0.0] * 14 + [0.5, 0.0, 0.02], [0.0] * 14 + [0.5, 0.0, 0.02]],
    ...        "goal_state": [0.0] * 14 + [0.5, 0.1, 0.19]}
    >>> outcomes([rec])[("frozen", "table -> air")]
    {'episodes': 1, 'success': 0.0, 'ends_on_table': 1.0, 'lifted': 0.0, 'dropped_at_once': 0.0, 'travel': 0.0}
"""
from __future__ import annotations

import argparse
from collections import defaultdict
from pathlib import Path

import numpy as np

from sandwich_rl.evaluation import RecordStore

RESTING_Z = 0.02  # the cube's centre when it lies on the table (half its 4 cm edge)
IN_AIR = RESTING_Z + 0.01


def lift_height(start_z: float) -> float:
    """The height (m) a cube that starts at ``start_z`` must pass to count as lifted: 1 cm above
    its start and above resting on the table."""
    return max(start_z, RESTING_Z) + 0.01


def cube_place(z: float) -> str:
    """``"air"`` or ``"table"``: where a cube whose centre is at height ``z`` (m) is."""
    return "air" if z > IN_AIR else "table"


def pair_kind(start_z: float, goal_z: float) -> str:
    """``"table -> air"`` and the like: where a pair's start and goal hold the cube (its centre's heights, m).

    Examples:
        >>> pair_kind(RESTING_Z, RESTING_Z + 0.1)
        'table -> air'
    """
    return f"{cube_place(start_z)} -> {cube_place(goal_z)}"


def outcomes(records) -> dict[tuple[str, str], dict[str, float]]:
    """``(arm, "start -> goal") -> means`` over the cube records (``start``/``goal``: table or air)."""
    from envs.cube import CUBE_QPOS

    per = defaultdict(list)
    for r in records:
        if not r["condition"].startswith("cube/"):
            continue
        cube = np.asarray(r["states"], float)[:, CUBE_QPOS]
        goal = np.asarray(r["goal_state"], float)[CUBE_QPOS]
        per[(r["arm"], pair_kind(cube[0, 2], goal[2]))].append((float(r["success"]), float(cube[-1, 2] <= IN_AIR),
                                      float((cube[1:, 2] > lift_height(cube[0, 2])).any()),
                                      float(cube[0, 2] > IN_AIR and len(cube) > 1 and cube[1, 2] <= IN_AIR),
                                      float(np.linalg.norm(cube[-1, :2] - cube[0, :2]))))
    keys = ("success", "ends_on_table", "lifted", "dropped_at_once", "travel")
    return {k: {"episodes": len(v), **{n: round(float(m), 3) for n, m in zip(keys, np.mean(v, axis=0))}}
            for k, v in sorted(per.items())}


def training_states(data: Path) -> np.ndarray:
    """Every state ``(rows, state_dim)`` of the collection at ``data`` (its training split: the
    held-out trajectories live in ``data/heldout``)."""
    from sandwich_rl.data import load_buffer, trajectory_arrays

    states = trajectory_arrays(load_buffer(data), ["state"])["state"]
    return states.reshape(-1, states.shape[-1])


def seen_starts(records, states: np.ndarray, atol: float = 1e-3) -> list[bool]:
    """For each record, whether its ``start_state`` is one of ``states`` (to ``atol`` in every entry).

    Records store float32 states rounded through JSON; two different dataset states differ by
    centimetres, so the tolerance only absorbs the rounding.

    Examples:
        >>> seen_starts([{"start_state": [0.1, 0.2]}, {"start_state": [0.1, 0.5]}], np.array([[0.1, 0.2]]))
        [True, False]
    """
    states = np.asarray(states, np.float32)
    return [bool((np.abs(states - np.asarray(r["start_state"], np.float32)).max(axis=1) <= atol).any())
            for r in records]


def against_reference(records, reference: dict, run: int = 0) -> dict[str, dict[str, int]]:
    """Frozen ``cube/none`` records paired with run ``run`` of a ``cube_reference --json`` file
    (``reference``, parsed) on the same ``(seed, episode)``: per kind of pair and ``"all"``, the
    pairs, each side's successes, and the pairs only the model (``won``) or only the reference
    (``lost``) solved. Records without a reference episode are left out.

    Examples:
        >>> ref = {"runs": [{"episodes": [{"seed": 0, "episode": 0, "success": True, "kind": "air -> table"},
        ...                               {"seed": 0, "episode": 1, "success": False, "kind": "table -> air"}]}]}
        >>> recs = [{"condition": "cube/none", "arm": "frozen", "seed": 0, "episode": e, "success": ok}
        ...         for e, ok in ((0, False), (1, True))]
        >>> against_reference(recs, ref)["all"]
        {'pairs': 2, 'model': 1, 'reference': 1, 'won': 1, 'lost': 1}
    """
    theirs = {(e["seed"], e["episode"]): e for e in reference["runs"][run]["episodes"]}
    table = defaultdict(lambda: {"pairs": 0, "model": 0, "reference": 0, "won": 0, "lost": 0})
    for r in records:
        ref = theirs.get((r["seed"], r["episode"]))
        if r["condition"] != "cube/none" or r["arm"] != "frozen" or ref is None:
            continue
        for key in (ref["kind"], "all"):
            row = table[key]
            row["pairs"] += 1
            row["model"] += bool(r["success"])
            row["reference"] += bool(ref["success"])
            row["won"] += bool(r["success"]) and not ref["success"]
            row["lost"] += bool(ref["success"]) and not r["success"]
    return dict(sorted(table.items(), key=lambda kv: (kv[0] == "all", kv[0])))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("runs", nargs="+", type=Path, help="evaluation run directories")
    p.add_argument("--seen", nargs="+", type=Path, default=[], metavar="DATA",
                   help="collections a model was trained on: the episodes that start on one of their "
                        "training trajectories are counted apart")
    p.add_argument("--reference", type=Path, metavar="FILE",
                   help="a cube_reference --json file: Frozen cube/none episodes paired with its on the same pairs")
    p.add_argument("--reference-run", type=int, default=0, help="which of the file's runs (its index)")
    args = p.parse_args(argv)
    records = [r for run in args.runs for r in RecordStore(run).load() if r["condition"].startswith("cube/")]
    table = outcomes(records)
    if not table:
        raise SystemExit(f"no cube records under {[str(r) for r in args.runs]}")
    print("| arm | cube at start -> goal | episodes | success | cube ends on the table | lifted higher "
          "| a held cube dropped in the first cycle | xy travel (m) |")
    print("|---|---|---|---|---|---|---|---|")
    for (arm, kind), m in table.items():
        dropped = f"{100 * m['dropped_at_once']:.0f}%" if kind.startswith("air") else "–"
        print(f"| {arm} | {kind} | {m['episodes']} | {100 * m['success']:.0f}% | {100 * m['ends_on_table']:.0f}% | "
              f"{100 * m['lifted']:.0f}% | {dropped} | {m['travel']:.3f} |")
    if args.seen:
        seen = seen_starts(records, np.concatenate([training_states(d) for d in args.seen]))
        print(f"\nStarts on a training trajectory of {', '.join(map(str, args.seen))}, counted apart:\n")
        print("| arm | start | episodes | success |")
        print("|---|---|---|---|")
        for arm in sorted({r["arm"] for r in records}):
            for label, flag in (("held out", False), ("on a training trajectory", True)):
                hits = [r["success"] for r, s in zip(records, seen) if r["arm"] == arm and s == flag]
                if hits:
                    print(f"| {arm} | {label} | {len(hits)} | {sum(hits)}/{len(hits)} |")
    if args.reference:
        import json

        from sandwich_rl.metrics import format_p, mcnemar_exact

        paired = against_reference(records, json.loads(args.reference.read_text()), args.reference_run)
        if not paired:
            raise SystemExit(f"no Frozen cube/none episode of {[str(r) for r in args.runs]} is on a pair of {args.reference}")
        print(f"\nFrozen cube/none against the state reference ({args.reference}, run {args.reference_run}) on the same pairs:\n")
        print("| cube at start -> goal | pairs | model | reference | paired (model / reference only) |")
        print("|---|---|---|---|---|")
        for kind, m in paired.items():
            print(f"| {kind} | {m['pairs']} | {m['model']}/{m['pairs']} | {m['reference']}/{m['pairs']} | "
                  f"+{m['won']} / −{m['lost']} ({format_p(mcnemar_exact(m['won'], m['lost']), 'p')}) |")


if __name__ == "__main__":
    main()
