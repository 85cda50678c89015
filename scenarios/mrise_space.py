"""The (adaptive) MRISE search space of `scenarios tune` and its gate: the full closed loop over the motor-lag
range of the vehicles flown (issue 25; `offboard.analysis.loop_stability`).

The space is a box of the gains themselves (BOX; rates and tanh slopes on a log scale, LOG), with alpha_F and
alpha_tau starting at Condition 2's delta at CONDITION2_LEVEL, and lambda1(0), lambda2(0) drawn last as fractions
of the gain set's projection caps (`lambda_caps`: the largest lambda-hat keeping the small-signal loop stable at
every lag). A point of the box is flown only if the gate passes (`gate`): Condition 2 at CONDITION2_LEVEL, and the
full loop linearised about hover stable at LAG_POINTS motor lags over the range of CHECK_LEVEL (10.8-37.1 ms on
os4) at the protocol's sensor delay, in both regimes of the tanh terms (linear part; small signal at lambda(0)),
with caps above zero. The old per-loop intervals (the lag-limited loops of offboard.controllers.gain_checks, each
loop alone) refused k1 >= 8, which the full loop calls stable, and ignored the delay and the lag range; they are
gone.

The gate is cheap (a linearisation is one batch of one control period at the 5 lags: about 10 ms for the check,
0.17 s with the caps' two bisections; 0.9 s before the linearisation's conversions and the controller's reset were
batched, when it held the tuner's workers idle half the time), so the tuner asks again instead of flying a point
that fails it (scenarios.tune).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from offboard.controllers.gains import AmriseGains

BOX = {"k1": (1.0, 12.0), "k2": (0.5, 10.0), "alpha1": (0.0, 20.0), "alpha_f": (0.0, 1.0), "kappa1": (0.2, 20.0),
       "k3": (1.0, 30.0), "k4": (1.0, 30.0), "alpha2": (0.0, 100.0), "alpha_tau": (0.0, 1.0), "kappa2": (1.0, 60.0)}
LOG = frozenset({"k1", "k2", "kappa1", "k3", "k4", "kappa2"})
FRACTIONS = ("lambda1_frac", "lambda2_frac")   # lambda(0) / cap, in [0, 1]
ORDER = (*BOX, *FRACTIONS)
# the attitude loop's gains of the box (k3, k4, alpha2, alpha_tau, kappa2): the gain file's [attitude] table
ATTITUDE = frozenset(f.name for f in dataclasses.fields(AmriseGains) if f.metadata["section"] == "attitude") & set(BOX)
CONDITION2_LEVEL = 0.1    # Condition 2 (gaincon3) is required at +-10 %; where it fails at 20-30 % is reported
CHECK_LEVEL = 0.3         # the lag range checked: the largest uncertainty the comparison flies


def unit_of(p, x: float) -> float:
    """x as a coordinate in [0, 1] of the range of p (a tuning dimension: low, high, log)."""
    if p.high <= p.low:
        return 0.0
    u = math.log(x / p.low) / math.log(p.high / p.low) if p.log else (x - p.low) / (p.high - p.low)
    return min(max(u, 0.0), 1.0)


def value_of(p, u: float) -> float:
    """The value at coordinate u of the range of p (12 significant digits, inside the range)."""
    u = min(max(u, 0.0), 1.0)
    x = p.low * (p.high / p.low) ** u if p.log else p.low + u * (p.high - p.low)
    return min(max(float(f"{x:.12g}"), p.low), p.high)


def box_low(name: str) -> float:
    """The box's low end, Condition 2's delta for alpha_F and alpha_tau."""
    from offboard.controllers.gain_checks import uncertainty_bounds
    d1, d2 = uncertainty_bounds(CONDITION2_LEVEL)
    lo = BOX[name][0]
    return {"alpha_f": max(lo, d1), "alpha_tau": max(lo, d2)}.get(name, lo)


def floor_cap(cap: float) -> float:
    """A cap as written into the gain file: rounded down to 3 significant digits (so the file's cap is stable)."""
    if not math.isfinite(cap) or cap <= 0:
        return cap
    scale = 10.0 ** (math.floor(math.log10(cap)) - 2)
    return float(f"{math.floor(cap / scale) * scale:.3g}")    # 0.351, not 0.35100000000000003 in the file


def caps(gains, nominal, sensors) -> tuple[float, float]:
    from offboard.analysis.loop_stability import lambda_caps
    c1, c2 = lambda_caps(gains, nominal, level=CHECK_LEVEL, sensors=sensors)
    return floor_cap(c1), floor_cap(c2)


def check(gains, nominal, sensors):
    from offboard.analysis.loop_stability import check_loop
    return check_loop(gains, nominal, level=CHECK_LEVEL, sensors=sensors)


def gate(gains, nominal, sensors, *, with_caps: bool = True):
    """(ok, reason, (cap1, cap2)): Condition 2 at CONDITION2_LEVEL, the full-loop check, caps > 0 and lambda(0)
    under them. `gains` has its lambda(0); with_caps False trusts the gain set's own lambda_max (a file written
    by the tuner) and checks the small-signal loop at the caps instead of bisecting them again."""
    from offboard.controllers.gain_checks import check_gains, violations
    bad = [f for f in violations(check_gains(gains, nominal, uncertainty=CONDITION2_LEVEL))
           if f.name.startswith("condition2")]
    if bad:
        return False, bad[0].message, (math.nan, math.nan)
    res = check(gains, nominal, sensors)
    if not res.ok:
        return False, res.message(), (math.nan, math.nan)
    if with_caps:
        c1, c2 = caps(gains, nominal, sensors)
    else:
        c1, c2 = gains.lambda1_max, gains.lambda2_max
    if not (c1 > 0 and c2 > 0):
        return False, f"no lambda-hat keeps the small-signal loop stable (caps {c1:.3g}, {c2:.3g})", (c1, c2)
    if max(gains.lambda1_0) > c1 or max(gains.lambda2_0) > c2:
        return False, f"lambda(0) above its cap ({c1:.3g}, {c2:.3g})", (c1, c2)
    if not with_caps:      # the given caps must keep the small-signal loop stable
        at_caps = gains.with_overrides(lambda1_max=math.inf, lambda2_max=math.inf).with_overrides(
            lambda1_0=c1, lambda2_0=c2)
        res_caps = check(at_caps, nominal, sensors)
        if not res_caps.ok:
            return False, "at the caps: " + res_caps.message(), (c1, c2)
    return True, res.message(), (c1, c2)


def gains_from_point(values: dict, base, nominal, sensors) -> dict | None:
    """The make_controller overrides of a point (BOX gains and FRACTIONS), lambda_max set to the caps; None if the
    caps are not positive (no lambda(0) is feasible)."""
    plain = {k: float(values[k]) for k in BOX if k in values}
    extra = {k: v for k, v in values.items() if k not in BOX and k not in FRACTIONS}
    g = base.with_overrides(**plain, lambda1_max=math.inf, lambda2_max=math.inf, lambda1_0=0.0, lambda2_0=0.0,
                            lambda1_min=0.0, lambda2_min=0.0)
    c1, c2 = caps(g, nominal, sensors)
    if not (c1 > 0 and c2 > 0):
        return None
    lam1 = float(f"{min(max(values['lambda1_frac'], 0.0), 1.0) * c1:.6g}")
    lam2 = float(f"{min(max(values['lambda2_frac'], 0.0), 1.0) * c2:.6g}")
    return {**plain, **extra, "lambda1_0": min(lam1, c1), "lambda2_0": min(lam2, c2), "lambda1_max": c1,
            "lambda2_max": c2, "lambda1_min": 0.0, "lambda2_min": 0.0}


def point_from_gains(g, nominal, sensors) -> dict:
    """The point of a gain set (AmriseGains): its BOX gains clipped to the box, its lambda(0) over the caps."""
    out = {k: min(max(float(getattr(g, k)), box_low(k)), BOX[k][1]) for k in BOX}
    base = g.with_overrides(**out, lambda1_max=math.inf, lambda2_max=math.inf, lambda1_0=0.0, lambda2_0=0.0,
                            lambda1_min=0.0, lambda2_min=0.0)
    c1, c2 = caps(base, nominal, sensors)
    out["lambda1_frac"] = min(1.0, max(g.lambda1_0) / c1) if c1 > 0 else 0.0
    out["lambda2_frac"] = min(1.0, max(g.lambda2_0) / c2) if c2 > 0 else 0.0
    return out


REPAIR_MARGIN = 0.5       # [1/s]: a repaired start's largest pole real part is at most -REPAIR_MARGIN


def margin(values: dict, base, nominal, sensors) -> float:
    """The gate's margin of a point without its lambda(0): the largest pole real part [1/s] over the lags of both
    regimes (linear part; small signal at lambda-hat = 0, the alpha_F term alone); > 0 fails the gate."""
    from offboard.analysis.loop_stability import LINEAR, lag_grid_s, worst_real
    plain = {k: float(values[k]) for k in BOX if k in values}
    g = base.with_overrides(**plain, lambda1_max=math.inf, lambda2_max=math.inf, lambda1_0=0.0, lambda2_0=0.0,
                            lambda1_min=0.0, lambda2_min=0.0)
    lags = lag_grid_s(nominal, CHECK_LEVEL)
    return float(max(np.max(worst_real(g, nominal, lags, sensors)),
                     np.max(worst_real(g.with_overrides(**LINEAR), nominal, lags, sensors))))


def repair(point: dict, space, base, nominal, sensors, *, step: float = 0.1, min_step: float = 0.0125,
           max_evals: int = 2000, first: frozenset = frozenset()) -> tuple[dict, float, int]:
    """A start that fails the gate moved into it: a compass search on `margin` over the BOX coordinates of
    `space` (scenarios.tune.Param, unit coordinates), no flight, until the margin is below -REPAIR_MARGIN; with
    `first`, over those coordinates alone first (the attitude gains: what the lag range destabilises), and over all
    of them only if that is not enough, so that a start's position gains are not given up for the attitude loop's
    sake. Returns (point, margin, evaluations)."""
    if first:
        part, m, evals = repair(point, [p for p in space if p.name in first], base, nominal, sensors, step=step,
                                min_step=min_step, max_evals=max_evals)
        if m <= -REPAIR_MARGIN:
            return part, m, evals
        point = part
    else:
        evals = 0
    params = [p for p in space if p.name in BOX]
    best, m = dict(point), margin(point, base, nominal, sensors)
    evals += 1
    while m > -REPAIR_MARGIN and step >= min_step and evals < max_evals:
        moved = False
        for p in params:
            for sign in (1.0, -1.0):
                x = value_of(p, unit_of(p, best[p.name]) + sign * step)
                if x == best[p.name]:
                    continue
                cand = {**best, p.name: x}
                mc = margin(cand, base, nominal, sensors)
                evals += 1
                if mc < m:
                    best, m, moved = cand, mc, True
        if not moved:
            step /= 2.0
    return best, m, evals
