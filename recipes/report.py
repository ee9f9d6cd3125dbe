"""Tables and figures of an evaluation run, next to the paper's numbers.

Usage::

    python recipes/report.py --runs results/cpu --out results/cpu/report

Reads the episode records of one or more run directories of ``recipes/evaluate.py`` and writes
``report.md`` (Markdown tables), ``tables.tex`` (LaTeX), ``success.png`` (success per condition
with error bars over seeds, per arm), ``prediction_error.png`` (one-step prediction error vs
cycle, per arm) and ``trajectories.png`` (start, goal and executed path of every arm from the
same start). Table I/II: mean ± std over seeds, group averages, Δ = Sandwich − Frozen, best in
bold; Table III: paired differences, mean ± standard error over (condition, seed) pairs, and the
same pairs by episode (won / lost, exact McNemar p), pooled over all primary conditions, per task, over a
task's unseen variants (PushObj's I, small T and square) and, with ``--per-condition``, per primary condition;
the mean final distance to the goal per cell.
The paper's figures (``docs/paper_tables.csv``) are shown beside ours; the paper's compound shifts
at another blur scale (``blur0.57`` on 64 px frames is the paper's σ = 2 px on 224 px frames) are
Table II rows beside the paper's blurred row. While a grid runs, cells not finished are marked
with their (done/planned) episodes.
"""
from __future__ import annotations

import argparse
import csv
import json
import os
import re
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import envs  # noqa: E402
from envs.benchmark import scored  # noqa: E402
from sandwich_rl.arms import ARM_SPECS  # noqa: E402
from sandwich_rl.evaluation import RecordStore  # noqa: E402
from sandwich_rl.metrics import (condition_stats, discordant, episode_outcomes, format_p, mcnemar_exact,  # noqa: E402
                                 mean_se, mean_std, paired_difference, paired_differences, seed_differences, seed_rates)

ROOT = Path(__file__).resolve().parents[1]
ARM_ORDER = [name for name, spec in ARM_SPECS.items() if not spec.ablation]  # the main tables' columns
ABLATIONS = ["sandwich"] + [name for name, spec in ARM_SPECS.items() if spec.ablation]
SHORT = {name: spec.label for name, spec in ARM_SPECS.items()}
GROUPS = [t for t in envs.list_tasks() if envs.get_task(t).table_group]  # Table I's row groups
BASELINES = ["frozen", "predlast", "predfirst"]


# The arms of the paper's tables, in the order of the report's "paper F / pl / pf / Ours" column.
PAPER_ARMS = ("frozen", "predlast", "predfirst", "sandwich")


def paper_numbers():
    path = ROOT / "docs" / "paper_tables.csv"
    return {r["condition"]: r for r in csv.DictReader(open(path))} if path.exists() else {}


def paper_name(condition: str) -> str:
    """The name of the paper's row for ``condition``: the same shifts with the blur at the paper's
    σ = 2 px. The paper blurs 224 px frames, so its σ = 2 is σ ≈ 0.57 on 64 px frames
    (``blur0.57``); a condition at any blur scale is read beside the paper's blurred row.

    >>> paper_name("medium_maze/blur0.57+damping50x")
    'medium_maze/blur2+damping50x'
    """
    return re.sub(r"blur[0-9.]+", "blur2", condition)


def paper_row(paper, condition):
    """The paper's figures for ``condition`` (its own row, else :func:`paper_name`'s), or ``None``."""
    return paper.get(condition) or paper.get(paper_name(condition))


def fmt(stat, bold=False, partial=None):
    """``mean ± std`` (bold for the best arm), ``(k/N)`` after it while a cell has k of its N episodes."""
    if stat is None:
        return "–"
    mean, std, seeds = stat
    text = f"{mean:.1f} ± {std:.1f}" if seeds > 1 else f"{mean:.1f}"
    text = f"**{text}**" if bold else text
    return f"{text} ({partial[0]}/{partial[1]})" if partial else text


def fmt_pairs(ours: dict, theirs: dict) -> str:
    """``+won / −lost of pairs (p)`` over the episodes both outcome maps hold (exact McNemar p), or –."""
    won, lost, pairs = discordant(ours, theirs)
    return f"+{won} / −{lost} of {pairs} ({format_p(mcnemar_exact(won, lost))})" if pairs else "–"


def core_time(seconds: float) -> str:
    """Core time in the unit that keeps it readable: core-hours from one hour up, core-minutes below.

    Examples:
        >>> core_time(55_800), core_time(104)
        ('15.5 core-hours', '1.7 core-minutes')
    """
    return f"{seconds / 3600:.1f} core-hours" if seconds >= 3600 else f"{seconds / 60:.1f} core-minutes"


def cost_by_machine(records) -> str:
    """Where the core time went, by the CPU kind and planning dtype each record names (records written
    before they named their machine are counted as "machine not recorded"); empty when no record
    names one. A record's wall time is one thread's (batched episodes: the batch's time over its
    episodes), so these sums are core time for one-thread cells.

    Examples:
        >>> cost_by_machine([{"wall_time": 90.0, "machine": "AMD EPYC", "planning_dtype": "bfloat16"},
        ...                  {"wall_time": 30.0}])
        ' By CPU: 1.5 core-minutes on AMD EPYC (bfloat16 planning), 0.5 core-minutes machine not recorded (float32 planning).'
        >>> cost_by_machine([{"wall_time": 1.0}])
        ''
    """
    if not any("machine" in r for r in records):
        return ""
    spent = defaultdict(float)
    for r in records:
        spent[(r.get("machine"), r.get("planning_dtype", "float32"))] += r["wall_time"]
    parts = [f"{core_time(t)} {'on ' + m if m else 'machine not recorded'} ({d} planning)"
             for (m, d), t in sorted(spent.items(), key=lambda kv: -kv[1])]
    return " By CPU: " + ", ".join(parts) + "."


def planned_episodes(runs, seeds=None):
    """``(condition, arm) -> episodes`` that the runs' ``grid.json`` files plan (empty without them),
    over ``seeds`` only when given."""
    planned = defaultdict(int)
    for run in runs:
        grid = Path(run) / "grid.json"
        if grid.is_file():
            spec = json.loads(grid.read_text())
            planned_seeds = [s for s in spec["settings"]["seeds"] if seeds is None or s in seeds]
            per_cell = spec["settings"]["episodes"] * len(planned_seeds)
            for cond in spec["conditions"]:
                for arm in spec["arms"]:
                    planned[(cond, arm)] += per_cell
    return dict(planned)


def partial_cells(records, planned):
    """``(condition, arm) -> (episodes done, planned)`` for the cells that are not finished yet."""
    done = defaultdict(int)
    for r in records:
        done[(r["condition"], r["arm"])] += 1
    return {k: (done[k], n) for k, n in planned.items() if 0 < done[k] < n}


def best_mean(cells: dict):
    """The mean to set in bold among ``arm -> (mean, std, seeds)`` cells: the highest, or ``None``
    where fewer than two means differ (nothing is best)."""
    means = {c[0] for c in cells.values() if c}
    return max(means) if len(means) > 1 else None


def success_rows(stats, conditions, arms, paper, partial=None):
    """Markdown rows ``condition | arm ... | Δ | paper`` with the best arm in bold (every arm that
    ties for it; none where all the arms tie or one arm is shown, as nothing is best)."""
    partial = partial or {}
    lines = []
    for cond in conditions:
        cells = {a: stats.get((cond, a)) for a in arms}
        best = best_mean(cells)
        row = [cond] + [fmt(cells[a], bold=cells[a] is not None and cells[a][0] == best, partial=partial.get((cond, a)))
                        for a in arms]
        if cells.get("sandwich") and cells.get("frozen"):
            row.append(f"{cells['sandwich'][0] - cells['frozen'][0]:+.1f}")
        else:
            row.append("–")
        p = paper_row(paper, cond)
        row.append(" / ".join(p[a] for a in PAPER_ARMS) if p else "–")
        lines.append("| " + " | ".join(row) + " |")
    return lines


def group_average(stats, conditions, arm):
    values = [stats[(c, arm)][0] for c in conditions if (c, arm) in stats]
    return sum(values) / len(values) if values and len(values) == len(conditions) else None


def rescaled_note(conditions, paper) -> list[str]:
    """A line under a table naming its rows shown beside the paper's row at the paper's blur."""
    rescaled = [c for c in conditions if c not in paper and paper_name(c) in paper]
    if not rescaled:
        return []
    return [f"{', '.join(rescaled)}: shown beside the paper's σ = 2 px row (the paper blurs 224 px frames; "
            "its σ = 2 px is σ ≈ 0.57 px on 64 px frames).", ""]


def paper_means(paper, conditions) -> dict:
    """``arm -> `` the paper's success averaged over ``conditions`` (empty when the paper has no
    number for one of them). It averages the paper's rounded rows, so it can differ by 0.1 from the
    paper's own average row (PushT Frozen: 47.6 here, 47.5 there)."""
    if not conditions:
        return {}
    try:
        return {a: sum(float(paper_row(paper, c)[a]) for c in conditions) / len(conditions) for a in PAPER_ARMS}
    except (KeyError, TypeError, ValueError):
        return {}


def paper_average(paper, conditions):
    """The paper's F / pl / pf / Ours averaged over ``conditions``, as the paper column shows it."""
    return " / ".join(f"{v:.1f}" for v in paper_means(paper, conditions).values())


def average_row(stats, conditions, arms, paper, label, mark):
    """``label | arm averages | Δ | paper average``, every number wrapped in ``mark`` (``*`` or ``**``)."""
    avgs = {a: group_average(stats, conditions, a) for a in arms}
    cells = [f"{mark}{v:.1f}{mark}" if v is not None else "–" for v in avgs.values()]
    delta = (f"{mark}{avgs['sandwich'] - avgs['frozen']:+.1f}{mark}"
             if avgs.get("sandwich") is not None and avgs.get("frozen") is not None else "–")
    return "| " + " | ".join([label, *cells, delta]) + f" | {paper_average(paper, conditions)} |"


def block_only_table(records, conditions, arms):
    """The push conditions' success under the block-only test beside the benchmark's (AdaJEPA's
    joint agent + block test, the tables above), and a note where records were re-scored."""
    tested = [r for r in records if "block" in r.get("success_tests", {})]
    conds = [c for c in conditions if any(r["condition"] == c for r in tested)]
    if not conds:
        return []
    block = condition_stats([{**r, "success": r["success_tests"]["block"]} for r in tested])
    lines = ["### Push conditions under the block-only test", "",
             "The tables above score push episodes with AdaJEPA's test (agent and block jointly within 20 px, "
             "block angle within 20°), the paper's; the block-only test ignores the agent.", ""]
    rescored = sum(r.get("success_rescored", False) for r in tested)
    if rescored:
        lines += [f"{rescored} of these {len(tested)} episodes were recorded while the block-only test was the "
                  f"benchmark's and stopped at its first success: their AdaJEPA-test success is re-scored from the "
                  f"recorded states, a lower bound of what they would have reached.", ""]
    header = ["Condition"] + [SHORT.get(a, a) for a in arms]
    lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join([c] + [fmt(block.get((c, a))) for a in arms]) + " |" for c in conds]
    return lines


def table(stats, conditions_by_group, arms, paper, title, partial=None):
    conditions_by_group = {g: c for g, c in conditions_by_group.items() if c}
    header = ["Condition"] + [SHORT.get(a, a) for a in arms] + ["Δ", "paper F / pl / pf / Ours"]
    lines = [f"### {title}", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    everything = []
    for group, conds in conditions_by_group.items():
        everything += conds
        if len(conditions_by_group) > 1:
            lines.append(f"| **{group}** |" + " |" * (len(header) - 1))
        lines += success_rows(stats, conds, arms, paper, partial)
        if len(conds) > 1:
            lines.append(average_row(stats, conds, arms, paper, "*average*", "*"))
    if len(conditions_by_group) > 1 and everything:
        lines.append(average_row(stats, everything, arms, paper, f"**All {len(everything)} conditions**", "**"))
    return lines


def paired_table(records, subsets, arms):
    baselines = [b for b in BASELINES if b in arms]
    header = ["Subset"] + [f"Ours − {SHORT[b]}" for b in baselines] + ["pairs"]
    lines = ["### Table III: paired differences (percentage points, mean ± s.e. over (condition, seed) pairs)", "",
             "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for name, conds in subsets.items():
        if not conds:
            continue
        cells, n = [], 0
        for b in baselines:
            mean, se, n = paired_difference(records, "sandwich", b, conds)
            cells.append((f"{mean:+.1f} ± {se:.1f}" if n > 1 else f"{mean:+.1f}") if n else "–")
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {n} |")
    return lines


def paired_episodes_table(records, subsets, arms):
    """Table III's pairs counted by episode: of the start/goal pairs Ours and a baseline both
    played, the ones Ours won and lost, with the exact McNemar p of that split."""
    baselines = [b for b in BASELINES if b in arms]
    header = ["Subset"] + [f"Ours vs {SHORT[b]}" for b in baselines]
    lines = ["### Paired episodes: won / lost by Ours of the pairs both played (exact McNemar p)", "",
             "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for name, conds in subsets.items():
        if not conds:
            continue
        ours = episode_outcomes(records, "sandwich", conds)
        cells = [fmt_pairs(ours, episode_outcomes(records, b, conds)) for b in baselines]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return lines


# The paper's Table V (mean ± std over five seeds of 50 episodes), by compound shift.
PAPER_TABLE_V = {
    "medium_maze/blur2+damping50x": {"sandwich": "65.6 ± 6.2", "sandwich-no-action": "63.6 ± 3.8",
                                    "sandwich-no-out": "56.4 ± 2.2", "sandwich-no-in": "64.4 ± 1.7"},
    "pusht/blur2+kv2x": {"sandwich": "87.6 ± 3.0", "sandwich-no-action": "77.6 ± 3.0",
                        "sandwich-no-out": "72.0 ± 5.1", "sandwich-no-in": "71.2 ± 1.8"},
}


def paper_table_v(condition: str) -> dict:
    """The paper's Table V column for ``condition`` (any blur scale of its compound shift), or {}."""
    return PAPER_TABLE_V.get(paper_name(condition), {})


def ablation_tables(records):
    """Table V, one table per condition the ablation arms played: each configuration's success
    (mean ± s.e. over seeds), its difference from Full paired per seed (mean ± s.e.), the episodes
    it won and lost against Full on the same pairs with the exact McNemar p, and the paper's
    figure. Frozen and the AdaJEPA arms played on the same condition are shown for reference."""
    lines = []
    conds = sorted({r["condition"] for r in records if r["arm"] in ABLATIONS[1:]})
    for cond in conds:
        mine = [r for r in records if r["condition"] == cond]
        present = {r["arm"] for r in mine}
        if "sandwich" not in present:
            lines += [f"### Table V: residual-pathway ablation, {cond}", "",
                      "The full Sandwich has no records on this condition: nothing to compare the ablations with.", ""]
            continue
        rates = seed_rates(mine)
        seeds = sorted({r["seed"] for r in mine if r["arm"] == "sandwich"})
        episodes = sum(r["arm"] == "sandwich" for r in mine)
        paper = paper_table_v(cond)
        lines += [f"### Table V: residual-pathway ablation, {cond}", "",
                  f"Full: {episodes} episodes over seeds {seeds}. Success (%) mean ± s.e. over seeds; Δ against Full "
                  "paired per seed (mean ± s.e.); episodes won / lost against Full on the same start/goal pairs, "
                  "exact McNemar p" + ("; the paper's mean ± std over five seeds of 50." if paper else "."), "",
                  "| Configuration | success | Δ vs Full | won / lost vs Full (p) |" + (" paper |" if paper else ""),
                  "|---|---|---|---|" + ("---|" if paper else "")]
        for arm in ABLATIONS + [a for a in ARM_ORDER if a != "sandwich"]:
            if arm not in present:
                continue
            mean, se = mean_se([v for (_, a, _), v in rates.items() if a == arm])
            cell = f"{mean:.1f} ± {se:.1f}" if se == se else f"{mean:.1f}"
            if arm == "sandwich":
                delta, versus = "–", "–"
            else:
                # per seed, on the episodes both played (a cell still running pairs on what it has)
                out, full = ({k[1:]: v for k, v in episode_outcomes(mine, a).items()} for a in (arm, "sandwich"))
                per_seed = seed_differences(out, full)
                d_mean, d_se = mean_se(per_seed)
                delta = (f"{d_mean:+.1f} ± {d_se:.1f}" if len(per_seed) > 1 else f"{d_mean:+.1f}") if per_seed else "–"
                versus = fmt_pairs(out, full)
            label = "Full (Ours)" if arm == "sandwich" else SHORT[arm]
            lines.append(f"| {label} | {cell} | {delta} | {versus} |" + (f" {paper.get(arm, '–')} |" if paper else ""))
        lines.append("")
    return lines


PAPER_BY_SHIFT_TYPE = {"dynamics": "+0.5 ± 1.3", "appearance, shape and unshifted": "−4.1 ± 0.9"}  # Ours − pf (paper §IV)


def shift_type_table(records, primary, arms):
    """Table III read by shift type, as the paper reads it: Ours − each baseline over the primary
    conditions of each type of ``envs.registry.SHIFT_TYPES``, with wins/ties/losses over pairs."""
    from envs.registry import SHIFT_TYPES

    baselines = [b for b in BASELINES if b in arms]
    header = ["Shift type"] + [f"Ours − {SHORT[b]}" for b in baselines] + ["pairs", "paper Ours − pf"]
    lines = ["### Table III by shift type (percentage points, mean ± s.e. over (condition, seed) pairs; "
             "wins / ties / losses of Ours)", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for name, kinds in SHIFT_TYPES.items():
        conds = [c for c in primary if envs.get_condition(c).kind in kinds]
        if not conds:
            continue
        cells, n = [], 0
        for b in baselines:
            mean, se, n = paired_difference(records, "sandwich", b, conds)
            diffs = paired_differences(records, "sandwich", b, conds)
            record = f"{sum(d > 0 for d in diffs)} / {sum(d == 0 for d in diffs)} / {sum(d < 0 for d in diffs)}"
            cells.append(((f"{mean:+.1f} ± {se:.1f}" if n > 1 else f"{mean:+.1f}") + f" ({record})") if n else "–")
        lines.append(f"| {name} ({len(conds)}) | " + " | ".join(cells) + f" | {n} | {PAPER_BY_SHIFT_TYPE.get(name, '–')} |")
    return lines


def distance_table(records, conditions, arms):
    """Mean final distance to the goal per condition and arm: where success is rare, the measure
    that still tells the arms apart (task units: maze cells, pixels, metres for the cube)."""
    per = defaultdict(list)
    for r in records:
        per[(r["condition"], r["arm"])].append(r["final_distance"])
    lines = ["### Final distance to goal (mean over episodes; lower is better)", "",
             "| Condition | " + " | ".join(SHORT.get(a, a) for a in arms) + " |", "|" + "---|" * (len(arms) + 1)]
    for cond in conditions:
        cells = [f"{np.mean(per[(cond, a)]):.3g}" if per.get((cond, a)) else "–" for a in arms]
        lines.append(f"| {cond} | " + " | ".join(cells) + " |")
    return lines


def latex_table(stats, conditions, arms, caption):
    cols = "l" + "c" * len(arms) + "r"
    out = [r"\begin{table}[t]", r"\centering\small", rf"\caption{{{caption}}}", rf"\begin{{tabular}}{{{cols}}}",
           r"\toprule", "Condition & " + " & ".join(SHORT.get(a, a) for a in arms) + r" & $\Delta$ \\", r"\midrule"]
    for cond in conditions:
        cells = {a: stats.get((cond, a)) for a in arms}
        best = best_mean(cells)
        row = []
        for a in arms:
            c = cells[a]
            if c is None:
                row.append("--")
                continue
            text = rf"{c[0]:.1f}\,{{\scriptsize$\pm${c[1]:.1f}}}" if c[2] > 1 else f"{c[0]:.1f}"
            row.append(rf"\textbf{{{c[0]:.1f}}}\,{{\scriptsize$\pm${c[1]:.1f}}}" if c[0] == best else text)
        delta = f"{cells['sandwich'][0] - cells['frozen'][0]:+.1f}" if cells.get("sandwich") and cells.get("frozen") else "--"
        out.append(cond.replace("_", r"\_") + " & " + " & ".join(row) + f" & {delta} " + r"\\")
    out += [r"\bottomrule", r"\end{tabular}", r"\end{table}", ""]
    return "\n".join(out)


def plot_success(stats, conditions, arms, path):
    import matplotlib.pyplot as plt

    width = 0.8 / len(arms)
    fig, ax = plt.subplots(figsize=(max(6, 0.6 * len(conditions) * len(arms) / 2), 4))
    x = np.arange(len(conditions))
    for i, arm in enumerate(arms):
        means = [stats.get((c, arm), (np.nan, 0, 0))[0] for c in conditions]
        stds = [stats.get((c, arm), (np.nan, 0, 0))[1] for c in conditions]
        ax.bar(x + (i - (len(arms) - 1) / 2) * width, means, width, yerr=stds, capsize=2, label=SHORT.get(arm, arm))
    ax.set_xticks(x, conditions, rotation=60, ha="right", fontsize=7)
    ax.set(ylabel="success (%)", ylim=(0, 100), title="Success per condition (mean ± std over seeds)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def plot_benchmark(stats, primary, compound, paper, path):
    """One picture of the benchmark: success per condition and arm, ours (solid) beside the
    paper's (hatched), the primary conditions grouped by shift type (``envs.registry.SHIFT_TYPES``)
    and then the compound ones."""
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    from envs.registry import SHIFT_TYPES

    groups = [(name, [c for c in primary if envs.get_condition(c).kind in kinds]) for name, kinds in SHIFT_TYPES.items()]
    groups = [(name, conds) for name, conds in groups + [("compound", compound)] if conds]
    arms = [a for a in PAPER_ARMS if any((c, a) in stats for _, conds in groups for c in conds)]
    conditions = [c for _, conds in groups for c in conds]
    if not conditions or not arms:
        return
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    width = 0.8 / (2 * len(arms))
    fig, ax = plt.subplots(figsize=(min(16, max(8, 0.6 * len(conditions))), 5))
    x = np.arange(len(conditions))
    for i, arm in enumerate(arms):
        ours = [stats.get((c, arm), (np.nan, 0, 0))[0] for c in conditions]
        theirs = [float(row[arm]) if row.get(arm) else np.nan for row in (paper_row(paper, c) or {} for c in conditions)]
        offset = (2 * i - (2 * len(arms) - 1) / 2) * width
        ax.bar(x + offset, ours, width, color=colors[i % len(colors)])
        ax.bar(x + offset + width, theirs, width, color=colors[i % len(colors)], alpha=0.35, hatch="//")
    edge = -0.5
    for name, conds in groups:
        ax.axvline(edge, color="gray", lw=0.8)
        ax.text(edge + len(conds) / 2, 103, f"{name} ({len(conds)})", ha="center", fontsize=8)
        edge += len(conds)
    ax.set_xticks(x, conditions, rotation=60, ha="right", fontsize=7)
    ax.set(ylabel="success (%)", ylim=(0, 110), xlim=(-0.5, len(conditions) - 0.5))
    handles = [Patch(color=colors[i % len(colors)], label=SHORT.get(a, a)) for i, a in enumerate(arms)]
    handles += [Patch(facecolor="white", edgecolor="black", label="ours (solid)"),
                Patch(facecolor="white", edgecolor="black", hatch="//", label="paper (hatched)")]
    # above the axes: below them it would cross the rotated condition names
    ax.legend(handles=handles, fontsize=7, ncol=len(handles), loc="lower center", bbox_to_anchor=(0.5, 1.01))
    fig.tight_layout()
    fig.savefig(path, dpi=130, bbox_inches="tight")
    plt.close(fig)


def plot_prediction_error(records, arms, path):
    import matplotlib.pyplot as plt

    tasks = sorted({envs.get_condition(r["condition"]).task for r in records})
    fig, axes = plt.subplots(1, len(tasks), figsize=(4 * len(tasks), 3.2), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        for arm in arms:
            curves = defaultdict(list)
            for r in records:
                if r["arm"] == arm and envs.get_condition(r["condition"]).task == task:
                    for t, e in enumerate(r["prediction_error"]):
                        if e is not None:
                            curves[t + 1].append(e)
            if curves:
                ts = sorted(curves)
                ax.plot(ts, [np.mean(curves[t]) for t in ts], label=SHORT.get(arm, arm))
        ax.set(title=task, xlabel="cycle", ylabel="one-step prediction error", yscale="log")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def plot_trajectories(records, conditions, arms, path):
    import matplotlib.pyplot as plt

    conditions = conditions[:4]
    fig, axes = plt.subplots(1, len(conditions), figsize=(4 * len(conditions), 4), squeeze=False)
    for ax, cond in zip(axes[0], conditions):
        task = envs.get_condition(cond).task
        if task == "cube":
            from envs.cube import CUBE_QPOS

            xy = slice(CUBE_QPOS.start, CUBE_QPOS.start + 2)
        else:
            xy = slice(0, 2) if "maze" in task else slice(2, 4)  # maze: agent; push: block
        episode = {r["arm"]: r for r in records if r["condition"] == cond and r["seed"] == min(
            x["seed"] for x in records if x["condition"] == cond) and r["episode"] == 0}
        for arm in arms:
            if arm in episode:
                s = np.asarray(episode[arm]["states"])[:, xy]
                ok = "✓" if episode[arm]["success"] else "✗"
                ax.plot(s[:, 0], s[:, 1], ".-", label=f"{SHORT.get(arm, arm)} {ok}", alpha=0.8)
        if episode:
            first = next(iter(episode.values()))
            start, goal = np.asarray(first["start_state"])[xy], np.asarray(first["goal_state"])[xy]
            ax.plot(*start, "ks", ms=8, label="start")
            ax.plot(*goal, "g*", ms=14, label="goal")
        if task == "medium_maze":  # the walls: a unit box at (x, y) = (row, column) of every "#" cell
            from matplotlib.patches import Rectangle

            from envs.maze import MEDIUM_LAYOUT, WALL

            for r, row in enumerate(MEDIUM_LAYOUT):
                for c, ch in enumerate(row):
                    if ch == WALL:
                        ax.add_patch(Rectangle((r - 0.5, c - 0.5), 1, 1, color="0.8", zorder=0))
            ax.set(xlim=(-0.5, len(MEDIUM_LAYOUT) - 0.5), ylim=(-0.5, len(MEDIUM_LAYOUT[0]) - 0.5))
        thing = "agent" if "maze" in task else "cube" if task == "cube" else "block"
        ax.set_title(f"{cond}\n({thing} position)", fontsize=9)
        ax.set_aspect("equal")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def main(argv=None):
    # ---- config ----
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--runs", nargs="+", type=Path, required=True)
    p.add_argument("--out", type=Path)
    p.add_argument("--arms", nargs="+", choices=list(ARM_SPECS), default=None,
                   help="report these arms only (default: every arm the runs hold), e.g. the finished ones of a growing grid")
    p.add_argument("--seeds", nargs="+", type=int, default=None,
                   help="report these seeds only (default: every seed the runs hold), e.g. the finished ones of a growing grid")
    p.add_argument("--per-condition", action="store_true",
                   help="also give every primary condition its own row of the paired tables (Table III and the "
                        "paired episodes), after the pools")
    args = p.parse_args(argv)
    out = args.out or args.runs[0] / "report"
    out.mkdir(parents=True, exist_ok=True)
    import matplotlib

    matplotlib.use("Agg")

    # ---- aggregate ----
    # push records hold AdaJEPA's test as success; those written before it are re-scored from their states
    held = [r for run in args.runs for r in RecordStore(run).load()]
    if not held:
        raise SystemExit(f"no episode records under {[str(r) for r in args.runs]}")
    records = [scored(r) for r in held
               if (args.arms is None or r["arm"] in args.arms) and (args.seeds is None or r["seed"] in args.seeds)]
    if not records:
        raise SystemExit(f"no episode records of arms {args.arms or 'any'} and seeds {args.seeds or 'any'} under "
                         f"{[str(r) for r in args.runs]}: they hold arms {sorted({r['arm'] for r in held})}, "
                         f"seeds {sorted({r['seed'] for r in held})}")
    present = {r["condition"] for r in records}
    arms_present = {r["arm"] for r in records}
    arms = [a for a in ARM_ORDER if a in arms_present]
    stats = condition_stats(records)
    paper = paper_numbers()
    primary = [c for c in envs.list_conditions("primary") if c in present]
    table_ii = envs.list_conditions("compound")
    compound = [c for c in table_ii if c in present]
    # the paper's compound shifts at another blur scale (e.g. "blur0.57" on 64 px frames) read as Table II rows
    compound += sorted(c for c in present - set(compound)
                       if envs.get_condition(c).kind == "compound" and paper_name(c) in table_ii)
    rest = present - set(primary) - set(compound)
    cube = sorted((c for c in rest if envs.get_condition(c).task == "cube"), key=lambda c: (c != "cube/none", c))
    others = sorted(rest - set(cube))
    by_group = {g: [c for c in primary if envs.get_condition(c).task == g] for g in GROUPS}

    # ---- tables ----
    seeds = sorted({r["seed"] for r in records})
    planned = {k: n for k, n in planned_episodes(args.runs, args.seeds).items() if args.arms is None or k[1] in args.arms}
    partial = partial_cells(records, planned)
    lines = [f"# Evaluation report: {', '.join(str(r) for r in args.runs)}", "",
             f"{len(records)} episodes; seeds {seeds}; arms {arms}. Success rate (%), mean ± std over seeds.", ""]
    if planned and len(records) < sum(planned.values()):
        lines += [f"**Interim:** {len(records)} of the {sum(planned.values())} episodes the grids plan. A cell "
                  f"still running shows its episodes so far as (done/planned); a cell not started shows –.", ""]
    if primary:
        lines += table(stats, by_group, arms, paper, "Table I: primary conditions", partial) + [""]
    if compound:
        lines += table(stats, {"compound": compound}, arms, paper, "Table II: compound conditions", partial) + [""]
        lines += rescaled_note(compound, paper)
    if cube:
        lines += table(stats, {"cube": cube}, arms, paper, "Table IV: OGBench-Cube", partial) + [""]
        cube_records = [r for r in records if r["condition"] in cube]
        redrawn = sum(r.get("excluded_starts", 0) for r in cube_records)
        lines += [f"Cube starts already within the success radius of their goal, redrawn before the episode "
                  f"(LeWorldModel protocol): {redrawn} over {len(cube_records)} episodes.", ""]
    if others:
        lines += table(stats, {"other": others}, arms, paper, "Other conditions", partial) + [""]
        lines += rescaled_note(others, paper)
    if "sandwich" in arms:
        # each compound shift is a claim of its own (Table II), so it has its own row after their pool
        each = {c: [c] for c in compound} if len(compound) > 1 else {}
        # a group's variants its training data never covered (PushObj's I, small T and square) pooled apart
        unseen = {f"{g}, unseen variants ({len(u)})": u for g, c in by_group.items()
                  if 0 < len(u := [x for x in c if envs.get_condition(x).kind == "task"]) < len(c)}
        rows = {f"{c} (row)": [c] for c in primary} if args.per_condition else {}
        subsets = {f"All {len(primary)} primary": primary, **{g: c for g, c in by_group.items()}, **unseen, **rows,
                   f"Compound ({len(compound)})": compound, **each, f"Cube ({len(cube)})": cube, "Other": others}
        lines += paired_table(records, subsets, arms) + [""]
        lines += paired_episodes_table(records, subsets, arms) + [""]
        if primary:
            lines += shift_type_table(records, primary, arms) + [""]
    lines += block_only_table(records, primary + compound + others, arms) + [""]
    lines += ablation_tables(records)
    headline = []
    for name, conds in (("primary", primary), ("compound", compound), ("cube", cube)):
        avg = {a: group_average(stats, conds, a) for a in arms} if conds else {}
        theirs = paper_means(paper, conds)
        on_rows = f" over {len(conds)} condition{'s' * (len(conds) > 1)}"
        if avg.get("sandwich") is not None and avg.get("frozen"):
            line = f"- {name}: Sandwich ÷ Frozen = {avg['sandwich'] / avg['frozen']:.2f}{on_rows}"
            headline.append(line + (f" (the paper on the same rows: {theirs['sandwich'] / theirs['frozen']:.2f})"
                                    if theirs else ""))
        best = max((avg[b] for b in ("predlast", "predfirst") if avg.get(b) is not None), default=None)
        if avg.get("sandwich") is not None and best:
            line = f"- {name}: Sandwich ÷ best AdaJEPA arm = {avg['sandwich'] / best:.2f}{on_rows}"
            headline.append(line + (f" (the paper: {theirs['sandwich'] / max(theirs['predlast'], theirs['predfirst']):.2f})"
                                    if theirs else ""))
    params = {r["arm"]: r["num_trainable"] for r in records}
    if "sandwich" in params and params.get("predfirst"):
        headline.append(f"- adapted parameters: Sandwich {params['sandwich']:,} vs predfirst {params['predfirst']:,}"
                        f" ({100 * params['sandwich'] / params['predfirst']:.1f}%)")
    if headline:
        lines += ["### Headline ratios", ""] + headline + [""]
    lines += distance_table(records, primary + compound + cube + others, arms) + [""]
    videos = sorted(v for run in args.runs for v in (Path(run) / "videos").rglob("*.gif"))
    if videos:
        lines += ["### Episode videos (`recipes/evaluate.py --video`)", ""]
        lines += [f"- [{v.relative_to(Path(v).parents[4]).as_posix()}]({os.path.relpath(v, out)})" for v in videos] + [""]
    cycles = [r["cycles_used"] for r in records]
    wall = [r["wall_time"] for r in records]
    lines += [f"Cycles used per episode: mean {mean_std(cycles)[0]:.1f}; "
              f"adaptation steps skipped (non-finite): {sum(r['skipped_steps'] for r in records)}; "
              f"wall time per episode: mean {mean_std(wall)[0]:.1f} s, {core_time(sum(wall))} in all."
              + cost_by_machine(records), ""]
    lines += (["![ours beside the paper, by shift type](benchmark.png)", ""] if primary or compound else [])
    lines += ["![success](success.png)", "", "![prediction error](prediction_error.png)", "",
              "![trajectories](trajectories.png)", ""]
    text = "\n".join(lines)
    (out / "report.md").write_text(text)
    tex = ""
    if primary:
        tex += latex_table(stats, primary, arms, "Success rate (\\%), mean $\\pm$ std over seeds.")
    if compound:
        tex += latex_table(stats, compound, arms, "Compound shifts: success rate (\\%).")
    if cube:
        tex += latex_table(stats, cube, arms, "OGBench-Cube: success rate (\\%), mean $\\pm$ std over seeds.")
    (out / "tables.tex").write_text(tex)

    # ---- figures ----
    ordered = primary + compound + cube + others
    plot_success(stats, ordered, arms, out / "success.png")
    if primary or compound:
        plot_benchmark(stats, primary, compound, paper, out / "benchmark.png")
    plot_prediction_error(records, arms, out / "prediction_error.png")
    plot_trajectories(records, compound + primary + cube + others, arms, out / "trajectories.png")
    print(text)
    print(f"\nwritten to {out}")


if __name__ == "__main__":
    main()
