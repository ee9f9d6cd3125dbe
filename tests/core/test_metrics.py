import math

import pytest

from sandwich_rl.metrics import condition_stats, mean_std, paired_difference, seed_rates


def records():
    # condition c1: frozen succeeds 1/2 and 2/2 on seeds 0, 1; sandwich 2/2 and 2/2.
    # condition c2: frozen 0/2, 1/2; sandwich 1/2, 0/2.
    table = {
        ("c1", "frozen"): [[1, 0], [1, 1]],
        ("c1", "sandwich"): [[1, 1], [1, 1]],
        ("c2", "frozen"): [[0, 0], [1, 0]],
        ("c2", "sandwich"): [[1, 0], [0, 0]],
    }
    return [
        {"condition": c, "arm": a, "seed": s, "episode": e, "success": bool(ok)}
        for (c, a), seeds in table.items() for s, eps in enumerate(seeds) for e, ok in enumerate(eps)
    ]


def test_seed_rates_and_condition_stats_match_hand_computation():
    rates = seed_rates(records())
    assert rates[("c1", "frozen", 0)] == 50.0 and rates[("c1", "frozen", 1)] == 100.0
    stats = condition_stats(records())
    mean, std, n = stats[("c1", "frozen")]
    assert (mean, n) == (75.0, 2)
    assert std == pytest.approx(math.sqrt(((50 - 75) ** 2 + (100 - 75) ** 2) / 1))
    assert stats[("c1", "sandwich")] == (100.0, 0.0, 2)


def test_paired_differences_match_hand_computation():
    # pairs: c1/s0 +50, c1/s1 0, c2/s0 +50, c2/s1 -50 -> mean 12.5, sample std sqrt(2291.67), se / 2
    mean, se, n = paired_difference(records(), "sandwich", "frozen")
    diffs = [50, 0, 50, -50]
    m = sum(diffs) / 4
    sd = math.sqrt(sum((d - m) ** 2 for d in diffs) / 3)
    assert n == 4 and mean == pytest.approx(m) and se == pytest.approx(sd / 2)
    assert paired_difference(records(), "sandwich", "frozen", ["c1"]) == pytest.approx((25.0, 25.0, 2))


def test_mean_std_edge_cases():
    assert mean_std([3.0]) == (3.0, 0.0)
    assert all(math.isnan(x) for x in mean_std([]))


def test_exact_mcnemar_is_the_two_sided_binomial_tail_on_discordant_pairs():
    from sandwich_rl.metrics import mcnemar_exact

    assert mcnemar_exact(8, 3) == mcnemar_exact(3, 8) == 2 * (1 + 11 + 55 + 165) / 2**11
    assert mcnemar_exact(5, 1) == 2 * (1 + 6) / 2**6
    assert mcnemar_exact(9, 0) == 2 / 2**9
    assert mcnemar_exact(2, 2) == 1.0 and mcnemar_exact(0, 0) == 1.0  # capped at 1


def test_one_pair_has_no_standard_error():
    import math

    from sandwich_rl.metrics import paired_difference

    recs = [{"condition": "c", "arm": a, "seed": 0, "success": ok} for a, ok in [("x", True), ("y", False)]]
    mean, se, n = paired_difference(recs, "x", "y")
    assert (mean, n) == (100.0, 1) and math.isnan(se)
