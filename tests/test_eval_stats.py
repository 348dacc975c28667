"""Statistics against the paper's own numbers (section 3.3) and against independent scipy routines."""
import math

import numpy as np
import pytest
from scipy import stats as sps

from pushavoid_trl.evaluation.stats import compare_to_baselines, mean_t_ci, two_proportion_ztest, wilson


def test_holm_adjusted_p_values_match_the_paper():
    """Pooled lab counts AE-TD3 65/80 vs RRT 43/80, DQN 50/80, TD3 52/80 -> 0.00061, 0.01670, 0.02043."""
    counts = {"ae_td3": (65, 80), "rrt_connect": (43, 80), "dqn": (50, 80), "td3": (52, 80)}
    res = {c.baseline: c for c in compare_to_baselines(counts, "ae_td3", alpha=0.05)}
    assert round(res["rrt_connect"].p_holm, 5) == 0.00061
    assert round(res["dqn"].p_holm, 5) == 0.01670
    assert round(res["td3"].p_holm, 5) == 0.02043
    assert all(c.reject for c in res.values())
    # Holm: smallest raw p times m = 3, next times 2, largest unchanged
    assert res["rrt_connect"].p_holm == pytest.approx(3 * res["rrt_connect"].p_raw)
    assert res["td3"].p_holm == pytest.approx(res["td3"].p_raw)


def test_ztest_equals_chi_square_without_continuity_correction():
    for k2 in (43, 50, 52, 64):
        _, p = two_proportion_ztest(65, 80, k2, 80)
        table = np.array([[65, 15], [k2, 80 - k2]])
        assert p == pytest.approx(sps.chi2_contingency(table, correction=False)[1], rel=1e-9)


@pytest.mark.parametrize(
    "k,lo,hi",
    # Section 3.3's per-scenario harvest ranges over n = 20: RRT 40-70% (21.9-85.5), DQN 50-75% (29.9-88.8),
    # TD3 55-75% (34.2-88.8), AE-TD3 75-90% (53.1-97.2): the low end's lower bound, the high end's upper.
    [(8, 21.9, None), (14, None, 85.5), (10, 29.9, None), (15, 53.1, 88.8), (11, 34.2, None), (18, None, 97.2)],
)
def test_wilson_matches_the_paper_text(k, lo, hi):
    p = wilson(k, 20)
    if lo is not None:
        assert round(100 * p.lo, 1) == lo
    if hi is not None:
        assert round(100 * p.hi, 1) == hi


def test_wilson_uses_z_196_exactly():
    k, n, z = 13, 37, 1.96
    ph = k / n
    centre = (ph + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(ph * (1 - ph) / n + z * z / (4 * n * n))
    p = wilson(k, n)
    assert (p.lo, p.hi) == pytest.approx((centre - half, centre + half), abs=1e-12)


def test_mean_t_ci_matches_scipy():
    x = np.random.default_rng(0).normal(11.0, 2.0, size=17)
    m = mean_t_ci(x)
    lo, hi = sps.t.interval(0.95, df=16, loc=x.mean(), scale=sps.sem(x))
    assert (m.mean, m.lo, m.hi, m.n) == pytest.approx((x.mean(), lo, hi, 17))


def test_edge_cases():
    assert math.isnan(wilson(0, 0).rate) and wilson(0, 0).fmt() == "n/a (0/0)"
    assert wilson(0, 5).lo == pytest.approx(0.0, abs=1e-12) and wilson(5, 5).hi == pytest.approx(1.0)
    assert two_proportion_ztest(0, 10, 0, 10) == (0.0, 1.0)
    assert two_proportion_ztest(10, 10, 20, 20) == (0.0, 1.0)
    one = mean_t_ci([3.0])
    assert one.mean == 3.0 and math.isnan(one.lo)
    assert math.isnan(mean_t_ci([]).mean)
    with pytest.raises(ValueError, match="k <= n"):
        wilson(3, 2)
    with pytest.raises(KeyError, match="reference"):
        compare_to_baselines({"td3": (1, 2)}, "ae_td3")
