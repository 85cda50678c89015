"""The comparison's statistics in numpy and the standard library (scipy is not a dependency of anything we ship):
Student-t quantiles and CDF, the t-interval of a mean, and the paired t-test.

The t CDF is 1/2 + the integral of the density from 0 to |x| (composite Simpson, 4000 panels: a finite range, so
the heavy tails of small df cost nothing); the quantile inverts it by bisection. Both agree with the tables to
better than 1e-6 for df >= 1 over the quantiles used here (tests/test_scenarios_compare.py)."""
from __future__ import annotations

import math

import numpy as np

_PANELS = 4000


def t_cdf(x: float, df: float) -> float:
    """P(T <= x) for Student's t with df degrees of freedom."""
    if not math.isfinite(x):
        return 1.0 if x > 0 else 0.0
    a = abs(x)
    s = np.linspace(0.0, a, _PANELS + 1)
    log_c = math.lgamma((df + 1) / 2) - math.lgamma(df / 2) - 0.5 * math.log(df * math.pi)
    f = np.exp(log_c - (df + 1) / 2 * np.log1p(s * s / df))
    w = np.ones(_PANELS + 1)
    w[1:-1:2], w[2:-1:2] = 4.0, 2.0
    half = float(np.dot(w, f)) * a / (3 * _PANELS)
    return 0.5 + half if x >= 0 else 0.5 - half


def t_quantile(p: float, df: float) -> float:
    """The x with t_cdf(x, df) = p, 0 < p < 1."""
    if not 0.0 < p < 1.0:
        raise ValueError(f"t_quantile: p must be in (0, 1), got {p!r}")
    if p < 0.5:
        return -t_quantile(1.0 - p, df)
    lo, hi = 0.0, 1.0
    while t_cdf(hi, df) < p:
        hi *= 2.0
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if t_cdf(mid, df) < p else (lo, mid)
    return 0.5 * (lo + hi)


def mean_ci(values, confidence: float = 0.95) -> tuple[float, float, float]:
    """(mean, low, high): the t-interval mean +- t_{(1+c)/2, n-1} s / sqrt(n); NaN bounds below 2 values."""
    v = np.asarray(values, dtype=float)
    if v.size == 0:
        return math.nan, math.nan, math.nan
    mean = float(v.mean())
    if v.size < 2:
        return mean, math.nan, math.nan
    half = t_quantile(0.5 + confidence / 2, v.size - 1) * float(v.std(ddof=1)) / math.sqrt(v.size)
    return mean, mean - half, mean + half


def paired_t(a, b, confidence: float = 0.95) -> dict:
    """Paired t-test of a against b (same vehicles, same noise): the mean difference a - b with its t-interval,
    the t statistic, and the one-sided p-value of "a is smaller" (H0: mean difference >= 0) and the two-sided one.
    Identical pairs (zero spread) give p = 1 for "smaller" unless every difference is negative."""
    d = np.asarray(a, dtype=float) - np.asarray(b, dtype=float)
    n = int(d.size)
    mean, low, high = mean_ci(d, confidence)
    out = {"n": n, "mean_diff": mean, "ci_low": low, "ci_high": high, "t": math.nan, "p_less": math.nan,
           "p_two_sided": math.nan}
    if n < 2:
        return out
    sd = float(d.std(ddof=1))
    if sd == 0.0:
        less = 0.0 if mean < 0 else 1.0
        return {**out, "t": -math.inf if mean < 0 else (math.inf if mean > 0 else 0.0), "p_less": less,
                "p_two_sided": 1.0 if mean == 0 else 0.0}
    t = mean / (sd / math.sqrt(n))
    cdf = t_cdf(t, n - 1)
    return {**out, "t": t, "p_less": cdf, "p_two_sided": 2.0 * min(cdf, 1.0 - cdf)}
