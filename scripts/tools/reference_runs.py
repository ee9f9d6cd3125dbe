"""The state reference's runs side by side: success against its data, and against its search.

    python -m scripts.tools.reference_runs results/reference/scaling/pusht_x1.json results/reference/scaling/pusht_x4.json \\
        [--against 0] [--plot docs/pusht_reference_scaling.png]

Reads the ``--json`` files of ``scripts.diagnostics.oracle_planning --cost reference`` (one
reference fitted per file, one run per search and cost in it), or of
``scripts.diagnostics.cube_reference`` (the cube's: success, the pick-ups, the table → air pairs,
counted apart), and prints one row per run: the
data it was fitted on (transitions, fit steps, its 5-block error on held-out windows), the
search, both success tests, the paired wins and losses against a baseline run (``--against``:
the index of a run in the order printed, by default the first; exact McNemar p) and the seconds
per failing episode. Every run must have played the same pairs (the same seeds and episodes), as
``--pairs`` given alike makes them. With ``--plot``, success against transitions (log x) for
each search the files share, both tests.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from sandwich_rl.metrics import format_p, mcnemar_exact


def load_runs(paths: list[Path]) -> list[dict]:
    """Every run of the files, each with its file's reference facts (``transitions`` etc.)."""
    runs = []
    for path in paths:
        if not path.is_file():
            raise SystemExit(f"{path}: no such file (an oracle_planning --json output)")
        data = json.loads(path.read_text())
        ref = data.get("reference")
        if ref is None and "heldout_errors" in data:  # a cube_reference file
            errors = data["heldout_errors"]
            args = data["args"]
            noise = args.get("reading_noise", "None")  # older files: none
            seen = {"data": args["data"], "features": args.get("features") or "all",  # older files: all
                    "fit": f"{args.get('model_steps', '–')}; "
                           + ("–" if noise == "None" else " / ".join(f"{float(v):g}" for v in json.loads(noise)))}
            runs += [{"file": str(path), "task": "cube", "cube_mm": 1e3 * errors[f"cube_after_{CUBE_HORIZON}"], **seen, **run}
                     for run in data["runs"]]
            continue
        if ref is None:
            raise SystemExit(f"{path}: not a state reference's runs (no 'reference' entry: --cost reference, "
                             "written by the current oracle_planning)")
        heldout = ref["heldout"][0] if ref.get("heldout") else {}
        for run in data["runs"]:
            runs.append({"file": str(path), "transitions": ref["transitions"], "fit_steps": ref["fit_steps"],
                         "block_px": heldout.get("block_px"), "agent_px": heldout.get("agent_px"), **run})
    return runs


CUBE_HORIZON = 5  # cube_reference's held-out error after this many blocks
PICK_UP = "table -> air"  # the cube pairs whose goal needs the cube picked up


def outcomes(run: dict, test: str, kind: str | None = None) -> dict[tuple, bool]:
    """``(seed, episode) -> success`` of one run under ``test`` (``success`` or ``block_success``),
    on the pairs of one ``kind`` only (a cube pair's, e.g. ``"table -> air"``) if given."""
    return {(e.get("seed"), e["episode"]): bool(e[test]) for e in run["episodes"] if kind is None or e["kind"] == kind}


def paired(run: dict, base: dict, test: str, kind: str | None = None) -> str:
    """``+won / −lost (p)`` of ``run`` against ``base`` on the pairs both played."""
    a, b = outcomes(run, test, kind), outcomes(base, test, kind)
    if set(a) != set(b):
        raise SystemExit(f"{run['file']} and {base['file']} played other pairs: give oracle_planning the same --pairs")
    won = sum(a[k] and not b[k] for k in a)
    lost = sum(b[k] and not a[k] for k in a)
    return f"+{won} / −{lost} ({format_p(mcnemar_exact(won, lost), 'p')})"


def search_label(search: dict) -> str:
    """A search's settings in words (the paper's CEM where none is given).

    Examples:
        >>> search_label({}), search_label({"num_candidates": 300, "optim_steps": 30})
        ("the paper's CEM", 'num_candidates 300, optim_steps 30')
    """
    return ", ".join(f"{k} {v}" for k, v in search.items()) or "the paper's CEM"


def cube_table(runs: list[dict], against: int = 0) -> str:
    """The cube reference's runs as a markdown table, paired against run ``against``: success, and
    the pick-ups (the pairs whose goal holds the cube in the air, its start on the table) apart."""
    base = runs[against]
    lines = [f"| # | data, state features | 5-block cube error (mm) | effector weight | search | success "
             f"| pick-ups ({PICK_UP}) | lifted | paired against #{against} (success; pick-ups) | s per failing episode "
             f"| fit steps; reading noise (mm: cube / effector) |", "|---" * 11 + "|"]
    for i, run in enumerate(runs):
        t = run["totals"]
        picks = t["kinds"].get(PICK_UP, {"success": 0, "episodes": 0})
        pair = "–" if i == against else f"{paired(run, base, 'success')}; {paired(run, base, 'success', PICK_UP)}"
        secs = t.get("seconds_per_failing_episode")
        lines.append(f"| {i} | {run['data']}, {run['features']} | {run['cube_mm']:.0f} | {run['effector_weight']:g} "
                     f"| {search_label(run.get('search', {}))} "
                     f"| {t['success']}/{t['episodes']} | {picks['success']}/{picks['episodes']} "
                     f"| {t['lifted']}/{t['episodes']} | {pair} | {'–' if secs is None else f'{secs:.1f}'} "
                     f"| {run['fit']} |")
    return "\n".join(lines)


def table(runs: list[dict], against: int = 0) -> str:
    """The runs as a markdown table, paired against run ``against``."""
    cube = [r.get("task") == "cube" for r in runs]
    if any(cube):
        if not all(cube):
            raise SystemExit("the files mix the cube reference's runs with a push reference's: give one task's")
        return cube_table(runs, against)
    base = runs[against]
    lines = ["| # | transitions | fit steps | 5-block error: block / pusher (px) | search | AdaJEPA's test | block-only "
             f"| paired against #{against} (AdaJEPA's; block-only) | s per failing episode |",
             "|---" * 9 + "|"]
    for i, run in enumerate(runs):
        t = run["totals"]
        n = t["episodes"]
        err = (f"{run['block_px']:.0f} / {run['agent_px']:.0f}" if run["block_px"] is not None else "–")
        pair = "–" if i == against else f"{paired(run, base, 'success')}; {paired(run, base, 'block_success')}"
        secs = t.get("seconds_per_failing_episode")
        lines.append(f"| {i} | {run['transitions']:,} | {run['fit_steps']:,} | {err} | {search_label(run.get('search', {}))} "
                     f"| {t['success']}/{n} | {t['block_success']}/{n} | {pair} | "
                     f"{'–' if secs is None else f'{secs:.1f}'} |")
    return "\n".join(lines)


def plot(runs: list[dict], out: Path) -> None:
    """Success against transitions (log x), one line per search and test."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4))
    searches = list(dict.fromkeys(json.dumps(r.get("search", {}), sort_keys=True) for r in runs))
    for k, key in enumerate(searches):
        mine = sorted((r for r in runs if json.dumps(r.get("search", {}), sort_keys=True) == key),
                      key=lambda r: r["transitions"])
        if len(mine) < 2:
            continue
        x = [r["transitions"] for r in mine]
        label = search_label(json.loads(key))
        for test, style in (("success", "-o"), ("block_success", "--s")):
            y = [100 * r["totals"][test] / r["totals"]["episodes"] for r in mine]
            ax.plot(x, y, style, color=f"C{k}",
                    label=f"{label}: {'AdaJEPA' if test == 'success' else 'block-only'}")
    ax.set(xscale="log", xlabel="transitions the reference is fitted on (action blocks)", ylabel="success (%)",
           ylim=(0, 100), title="PushT state reference: success against its data")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=130)
    plt.close(fig)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("files", type=Path, nargs="+")
    parser.add_argument("--against", type=int, default=0, help="the run the others are paired against (its index)")
    parser.add_argument("--plot", type=Path, help="write success against transitions here (PNG)")
    args = parser.parse_args(argv)
    runs = load_runs(args.files)
    if not 0 <= args.against < len(runs):
        raise SystemExit(f"--against {args.against}: the files hold runs 0 to {len(runs) - 1}")
    print(table(runs, args.against))
    if args.plot is not None:
        plot(runs, args.plot)
        print(f"wrote {args.plot}")


if __name__ == "__main__":
    main()
