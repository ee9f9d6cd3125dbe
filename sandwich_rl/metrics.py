"""Aggregates of episode records: success per seed, mean ± std over seeds, paired differences.

Conventions (the paper's tables): a cell's success rate is the percentage of its episodes that
succeeded; a condition's figure is the mean and the sample standard deviation (ddof 1) of the
per-seed rates; a paired difference between two arms is computed per (condition, seed) pair on
the same episodes and reported as mean ± standard error (sample std / √n) over pairs.
"""
from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Iterable, Sequence

__all__ = ["seed_rates", "condition_stats", "paired_difference", "paired_differences", "paired_episodes",
           "episode_outcomes", "discordant", "seed_differences", "mean_std", "mean_se", "mcnemar_exact", "format_p"]


def mean_std(values: Sequence[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (0 for a single value)."""
    n = len(values)
    if n == 0:
        return math.nan, math.nan
    mean = sum(values) / n
    if n == 1:
        return mean, 0.0
    return mean, math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1))


def mean_se(values: Sequence[float]) -> tuple[float, float]:
    """Mean and standard error of the mean (NaN for fewer than two values: undefined).

    Examples:
        >>> mean_se([10.0, 0.0])
        (5.0, 5.0)
    """
    mean, std = mean_std(values)
    return mean, std / math.sqrt(len(values)) if len(values) > 1 else math.nan


def seed_rates(records: Iterable[dict]) -> dict[tuple[str, str, int], float]:
    """Success rate (%) of every (condition, arm, seed) cell.

    Examples:
        >>> recs = [{"condition": "c", "arm": "a", "seed": 0, "success": s} for s in (True, False)]
        >>> seed_rates(recs)
        {('c', 'a', 0): 50.0}
    """
    cells = defaultdict(list)
    for r in records:
        cells[(r["condition"], r["arm"], r["seed"])].append(bool(r["success"]))
    return {k: 100.0 * sum(v) / len(v) for k, v in cells.items()}


def condition_stats(records: Iterable[dict]) -> dict[tuple[str, str], tuple[float, float, int]]:
    """``(condition, arm) -> (mean %, std % over seeds, number of seeds)``."""
    per = defaultdict(list)
    for (cond, arm, _), rate in seed_rates(records).items():
        per[(cond, arm)].append(rate)
    return {k: (*mean_std(v), len(v)) for k, v in per.items()}


def mcnemar_exact(won: int, lost: int) -> float:
    """Two-sided exact McNemar p-value of ``won`` against ``lost`` discordant pairs (a binomial
    test at 1/2 on the pairs where exactly one side succeeded).

    Examples:
        >>> round(mcnemar_exact(8, 3), 3), mcnemar_exact(2, 2), mcnemar_exact(0, 0)
        (0.227, 1.0, 1.0)
    """
    n, k = won + lost, min(won, lost)
    return min(1.0, 2 * sum(math.comb(n, i) for i in range(k + 1)) / 2**n)


def format_p(p: float, name: str = "") -> str:
    """A p-value to two decimals, ``< 0.01`` below them (never a p that reads as zero); with a
    ``name``, as a statement (``p = 0.23``, ``p < 0.01``).

    Examples:
        >>> format_p(mcnemar_exact(8, 3)), format_p(mcnemar_exact(82, 1))
        ('0.23', '< 0.01')
        >>> format_p(mcnemar_exact(8, 3), "p"), format_p(mcnemar_exact(82, 1), "p")
        ('p = 0.23', 'p < 0.01')
    """
    relation, value = ("<", "0.01") if p < 0.005 else ("=", f"{p:.2f}")
    if not name:
        return f"< {value}" if relation == "<" else value
    return f"{name} {relation} {value}"


def paired_differences(
    records: Iterable[dict], arm: str, baseline: str, conditions: Sequence[str] | None = None
) -> list[float]:
    """``arm − baseline`` success rates (percentage points), one per (condition, seed) pair both have.

    Examples:
        >>> recs = [{"condition": "c", "arm": a, "seed": s, "success": ok}
        ...         for a, s, ok in [("x", 0, True), ("y", 0, False), ("x", 1, True), ("y", 1, True)]]
        >>> paired_differences(recs, "x", "y")
        [100.0, 0.0]
    """
    rates = seed_rates(records)
    diffs = []
    for (cond, a, seed), rate in sorted(rates.items()):
        if a != arm or (conditions is not None and cond not in conditions):
            continue
        other = rates.get((cond, baseline, seed))
        if other is not None:
            diffs.append(rate - other)
    return diffs


def paired_difference(
    records: Iterable[dict], arm: str, baseline: str, conditions: Sequence[str] | None = None
) -> tuple[float, float, int]:
    """``arm − baseline`` in percentage points over the (condition, seed) pairs both have.

    Returns ``(mean, standard error, number of pairs)``.

    Examples:
        >>> recs = [{"condition": "c", "arm": a, "seed": s, "success": ok}
        ...         for a, s, ok in [("x", 0, True), ("y", 0, False), ("x", 1, True), ("y", 1, True)]]
        >>> paired_difference(recs, "x", "y")
        (50.0, 50.0, 2)
    """
    diffs = paired_differences(records, arm, baseline, conditions)
    return (*mean_se(diffs), len(diffs))


def episode_outcomes(records: Iterable[dict], arm: str, conditions: Sequence[str] | None = None) -> dict[tuple, bool]:
    """``arm``'s success per ``(condition, seed, episode)``: what pairs it with another arm's episodes
    (same start/goal pair and planner noise)."""
    return {(r["condition"], r["seed"], r["episode"]): bool(r["success"]) for r in records
            if r["arm"] == arm and (conditions is None or r["condition"] in conditions)}


def discordant(ours: dict, theirs: dict) -> tuple[int, int, int]:
    """Of the keys both outcome maps hold: how many ``ours`` won (it succeeded, ``theirs`` did not),
    how many it lost, and how many keys there are; the counts :func:`mcnemar_exact` tests.

    Examples:
        >>> discordant({0: True, 1: True, 2: False}, {0: False, 1: True, 3: True})
        (1, 0, 2)
    """
    common = set(ours) & set(theirs)
    return (sum(ours[k] and not theirs[k] for k in common), sum(theirs[k] and not ours[k] for k in common),
            len(common))


def seed_differences(ours: dict, theirs: dict) -> list[float]:
    """Per seed, ``ours`` − ``theirs`` success rates (percentage points) on the episodes both
    played: outcome maps keyed ``(seed, episode)``, one entry per seed either shares.

    Examples:
        >>> seed_differences({(0, 0): True, (0, 1): True, (1, 0): False}, {(0, 0): False, (0, 1): True, (1, 0): True})
        [50.0, -100.0]
    """
    common = set(ours) & set(theirs)
    return [100 * sum(ours[k] - theirs[k] for k in common if k[0] == s) / sum(k[0] == s for k in common)
            for s in sorted({k[0] for k in common})]


def paired_episodes(
    records: Iterable[dict], arm: str, baseline: str, conditions: Sequence[str] | None = None
) -> tuple[int, int, int]:
    """Episodes ``arm`` won and lost against ``baseline`` on the same (condition, seed, episode),
    and how many such pairs there are (:func:`discordant` of their :func:`episode_outcomes`).

    Examples:
        >>> recs = [{"condition": "c", "arm": a, "seed": 0, "episode": e, "success": ok}
        ...         for a, e, ok in [("x", 0, True), ("y", 0, False), ("x", 1, True), ("y", 1, True), ("x", 2, False)]]
        >>> paired_episodes(recs, "x", "y")
        (1, 0, 2)
    """
    records = list(records)
    return discordant(episode_outcomes(records, arm, conditions), episode_outcomes(records, baseline, conditions))
