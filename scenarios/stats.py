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


# --- statistics that count every flight (issue 25) ------------------------------------------------------------
def wilson(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a proportion k / n (inside [0, 1] by construction); (nan, nan) for n = 0."""
    if n <= 0:
        return math.nan, math.nan
    z = normal_quantile(0.5 + confidence / 2)
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def normal_quantile(p: float) -> float:
    """Standard normal quantile by bisection on erf (exact to ~1e-12; only a handful of calls)."""
    if not 0.0 < p < 1.0:
        raise ValueError(f"normal_quantile: p must be in (0, 1), got {p!r}")
    lo, hi = -40.0, 40.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if normal_cdf(mid) < p else (lo, mid)
    return 0.5 * (lo + hi)


def normal_cdf(x: float) -> float:
    return 0.5 * math.erfc(-x / math.sqrt(2.0))


def _binom_cdf(k: int, n: int, p: float = 0.5) -> float:
    """P(X <= k), X ~ Binomial(n, p)."""
    if k < 0:
        return 0.0
    return float(sum(math.comb(n, i) * p ** i * (1 - p) ** (n - i) for i in range(0, min(k, n) + 1)))


def median_ci(values, confidence: float = 0.95) -> tuple[float, float, float]:
    """(median, low, high) with the distribution-free order-statistic interval of the median: the j-th and
    k-th smallest values, j the largest with P(Binomial(n, 1/2) < j) <= (1 - c) / 2, k = n + 1 - j, so the
    coverage is at least c. Values may be +inf (failed flights): the median or the upper bound is then +inf.
    Below 6 values no 95 % interval exists: (median, nan, nan). Every bound is one of the values, so none
    is negative when the values are not."""
    v = np.sort(np.asarray(values, dtype=float))
    n = int(v.size)
    if n == 0:
        return math.nan, math.nan, math.nan
    med = float(np.median(v)) if np.isfinite(v[(n - 1) // 2]) and np.isfinite(v[n // 2]) else math.inf
    alpha = (1.0 - confidence) / 2
    j = 0
    while _binom_cdf(j, n) <= alpha:      # P(X <= j) = P(X < j + 1)
        j += 1
    # j is the largest j with P(X < j) <= alpha (j >= 1 needed)
    if j < 1:
        return med, math.nan, math.nan
    return med, float(v[j - 1]), float(v[n - j])


def mcnemar(a_failed, b_failed) -> dict:
    """Exact McNemar test on paired failures: b01 = pairs where only a failed, b10 = only b failed. The
    two-sided p is 2 min(P(X <= b01), P(X >= b01)) for X ~ Binomial(b01 + b10, 1/2), capped at 1; p_a_fewer
    the one-sided p of "a fails less often" (H0: not)."""
    a = np.asarray(a_failed, dtype=bool)
    b = np.asarray(b_failed, dtype=bool)
    only_a, only_b = int(np.sum(a & ~b)), int(np.sum(~a & b))
    m = only_a + only_b
    if m == 0:
        return {"only_a": 0, "only_b": 0, "p_two_sided": 1.0, "p_a_fewer": 1.0}
    lower = _binom_cdf(only_a, m)
    upper = 1.0 - _binom_cdf(only_a - 1, m)
    return {"only_a": only_a, "only_b": only_b, "p_two_sided": min(1.0, 2.0 * min(lower, upper)),
            "p_a_fewer": lower}


def _ranks(x: np.ndarray) -> np.ndarray:
    """Mid-ranks (1-based) of x; +inf ranks last, ties share the mean rank."""
    order = np.argsort(x, kind="mergesort")
    ranks = np.empty(x.size)
    sx = x[order]
    i = 0
    while i < x.size:
        j = i
        while j + 1 < x.size and sx[j + 1] == sx[i]:
            j += 1
        ranks[order[i:j + 1]] = 0.5 * (i + j) + 1.0
        i = j + 1
    return ranks


def wilcoxon(a, b) -> dict:
    """Wilcoxon signed-rank test of a against b (paired), exact: the null distribution of W+ (the sum of the
    ranks of the positive differences a - b) given the observed mid-ranks, by dynamic programming over the
    2^n equally likely sign patterns (ranks doubled to integers). Zero differences are dropped (Wilcoxon's
    convention); a failed flight is +inf (so it ranks largest; two failures are a zero difference).
    p_less: one-sided p of "a is smaller" (small W+), p_two_sided: twice the smaller tail, capped at 1;
    median_diff: the median of the differences (inf allowed)."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    with np.errstate(invalid="ignore"):
        d = a - b
    d = np.where(np.isinf(a) & np.isinf(b), 0.0, d)
    out = {"n": int(d.size), "n_nonzero": 0, "w_plus": math.nan, "p_less": math.nan, "p_two_sided": math.nan,
           "median_diff": float(np.median(d)) if d.size else math.nan}
    nz = d[d != 0.0]
    if nz.size == 0:
        return {**out, "p_less": 1.0, "p_two_sided": 1.0, "w_plus": 0.0}
    r2 = np.rint(2 * _ranks(np.abs(nz))).astype(int)     # doubled mid-ranks: integers
    w2 = int(r2[nz > 0].sum())
    total = int(r2.sum())
    dist = np.zeros(total + 1)
    dist[0] = 1.0
    for r in r2:                                   # each rank in or out of W+ with probability 1/2
        shifted = np.zeros_like(dist)
        shifted[r:] = dist[:total + 1 - r]
        dist = 0.5 * (dist + shifted)
    cdf = np.cumsum(dist)
    p_less = float(min(1.0, cdf[w2]))
    p_greater = float(min(1.0, 1.0 - (cdf[w2 - 1] if w2 > 0 else 0.0)))
    return {**out, "n_nonzero": int(nz.size), "w_plus": w2 / 2.0, "p_less": p_less,
            "p_two_sided": min(1.0, 2.0 * min(p_less, p_greater))}
