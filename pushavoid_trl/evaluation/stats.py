"""The paper's statistics (section 3.3): Wilson CIs, t-based CI of the mean time, pooled two-proportion
z-tests of the reference method against each baseline with Holm-Bonferroni adjustment.

All formulas come from statsmodels/scipy; nothing is re-derived here.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.stats import norm
from statsmodels.stats.multitest import multipletests
from statsmodels.stats.proportion import proportion_confint, proportions_chisquare, proportions_ztest
from statsmodels.stats.weightstats import DescrStatsW

Z_PAPER = 1.96


def _alpha_for_z(z: float) -> float:
    """statsmodels takes alpha; the paper fixes z = 1.96 (alpha = 0.049996), not norm.ppf(0.975)."""
    return float(2.0 * norm.sf(z))


@dataclass(frozen=True)
class Proportion:
    """k/n with its rate and a two-sided Wilson interval (all NaN when n = 0)."""

    k: int
    n: int
    rate: float
    lo: float
    hi: float

    def fmt(self, digits: int = 1) -> str:
        if self.n == 0:
            return f"n/a (0/0)"
        return (
            f"{100 * self.rate:.{digits}f} ({self.k}/{self.n}) "
            f"[{100 * self.lo:.{digits}f}, {100 * self.hi:.{digits}f}]"
        )


@dataclass(frozen=True)
class MeanCI:
    """A mean with its two-sided t-based interval (NaN bounds when n < 2, NaN mean when n = 0)."""

    n: int
    mean: float
    lo: float
    hi: float

    def fmt(self, digits: int = 2) -> str:
        if self.n == 0:
            return "n/a (n=0)"
        return f"{self.mean:.{digits}f} [{self.lo:.{digits}f}, {self.hi:.{digits}f}] (n={self.n})"


def wilson(k: int, n: int, z: float = Z_PAPER) -> Proportion:
    """Wilson score interval for k successes out of n (statsmodels ``proportion_confint``)."""
    if n < 0 or k < 0 or k > n:
        raise ValueError(f"need 0 <= k <= n, got k={k}, n={n}")
    if n == 0:
        return Proportion(k, n, math.nan, math.nan, math.nan)
    lo, hi = proportion_confint(k, n, alpha=_alpha_for_z(z), method="wilson")
    return Proportion(int(k), int(n), k / n, float(lo), float(hi))


def mean_t_ci(x: Sequence[float], confidence: float = 0.95) -> MeanCI:
    """Mean and the two-sided t interval of the mean (statsmodels ``DescrStatsW.tconfint_mean``)."""
    arr = np.asarray(x, dtype=float)
    if arr.ndim != 1:
        raise ValueError(f"mean_t_ci wants a 1-D sample, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("mean_t_ci: sample has non-finite values")
    n = arr.size
    if n == 0:
        return MeanCI(0, math.nan, math.nan, math.nan)
    if n == 1:
        return MeanCI(1, float(arr[0]), math.nan, math.nan)
    lo, hi = DescrStatsW(arr).tconfint_mean(alpha=1.0 - confidence)
    if not np.isfinite(lo):  # zero variance: statsmodels returns NaN, the interval is the point
        lo = hi = float(arr.mean())
    return MeanCI(n, float(arr.mean()), float(lo), float(hi))


def _check_counts(ks: Sequence[int], ns: Sequence[int]) -> None:
    for k, n in zip(ks, ns):
        if n <= 0 or not 0 <= k <= n:
            raise ValueError(f"need 0 <= k <= n and n > 0, got k={k}, n={n}")


def two_proportion_ztest(k1: int, n1: int, k2: int, n2: int) -> tuple[float, float]:
    """Two-sided pooled two-proportion z-test (= chi-square without continuity correction): (z, p)."""
    _check_counts((k1, k2), (n1, n2))
    pooled = (k1 + k2) / (n1 + n2)
    if pooled in (0.0, 1.0):  # both groups all-fail or all-succeed: no evidence of a difference
        return 0.0, 1.0
    z, p = proportions_ztest([k1, k2], [n1, n2], alternative="two-sided")
    return float(z), float(p)


def homogeneity_chisquare(ks: Sequence[int], ns: Sequence[int]) -> tuple[float, int, float]:
    """Whether k_i/n_i differ more than chance across groups (replicate runs of one arm): Pearson's chi-square
    test of equal proportions, no continuity correction (``proportions_chisquare``): (chi2, dof, p). A large p
    says the replicates are consistent with one rate, and their spread with sampling noise alone."""
    if len(ks) != len(ns) or len(ks) < 2:
        raise ValueError(f"need two groups or more, with as many k as n; got k={list(ks)}, n={list(ns)}")
    _check_counts(ks, ns)
    if sum(ks) in (0, sum(ns)):  # every group all-fail or all-succeed: no evidence of a difference
        return 0.0, len(ks) - 1, 1.0
    chi2, p, _ = proportions_chisquare(np.asarray(ks), np.asarray(ns))
    return float(chi2), len(ks) - 1, float(p)


@dataclass(frozen=True)
class Comparison:
    reference: str
    baseline: str
    k_ref: int
    n_ref: int
    k_base: int
    n_base: int
    z: float
    p_raw: float
    p_holm: float
    reject: bool


def compare_to_baselines(
    counts: Mapping[str, tuple[int, int]], reference: str, alpha: float = 0.05
) -> list[Comparison]:
    """Reference method vs every other method in ``counts`` (method -> (k, n)), Holm-adjusted.

    ``multipletests(..., method="holm")`` is named explicitly: statsmodels' default is Holm-Sidak.
    """
    if reference not in counts:
        raise KeyError(f"reference method {reference!r} not among {list(counts)}")
    baselines = [m for m in counts if m != reference]
    if not baselines:
        return []
    k_ref, n_ref = counts[reference]
    tests = [two_proportion_ztest(k_ref, n_ref, *counts[b]) for b in baselines]
    p_raw = [p for _, p in tests]
    reject, p_holm, _, _ = multipletests(p_raw, alpha=alpha, method="holm")
    return [
        Comparison(reference, b, k_ref, n_ref, *counts[b], z, p, float(ph), bool(rj))
        for b, (z, p), ph, rj in zip(baselines, tests, p_holm, reject)
    ]
