"""The (adaptive) MRISE search space of `scenarios tune`, feasible by construction (issue 15).

Drawn uniformly in a box, almost no MRISE gain set passes the controller's own conditions (1 feasible trial of 48),
so the sampler draws one fraction u in [0, 1] per gain instead, and `gains_from_fractions` maps them to gains in a
fixed order (ORDER), each inside the interval its conditions allow given the gains drawn before it, intersected
with the documented box (BOX). The intervals come from the checks themselves (`offboard.controllers.gain_checks`: the stable
range of the lag-limited loops, the Routh bound, Condition 2's delta, the lambda cap), with the setting the tuner
gates with (CHECKS); `scenarios.tune.feasible_overrides` stays the final gate.

Position loop, with a = alpha1 + 1 and (lo, hi) the lag-limited stable range of a for (k1, k2). About hover the
loop gain is a + kappa1 (alpha_F g + lambda1) (`lambda_max_lag_limited`), and it must stay below hi:
  k1         the box
  k2         the box, up to the largest k2 whose stable range leaves room R for the smallest tanh term (bisected)
  alpha1     a in [max(lo, Routh bound, 1 + box low), min(hi - R, 1 + box high)],  R = kappa1_low (delta_1 g + L)
  kappa1     log, [box low, min(box high, H / (delta_1 g + L))],  H = hi - a (the headroom left)
  alpha_f    [delta_1, min(box high, (H / kappa1 - L) / g)]: Condition 2 below, the headroom above
  lambda1_0  [0, the gain set's lag-limited cap, rounded down as feasible_overrides rounds it] (drawn last)
with L = LAMBDA_ROOM, the least lambda cap left. Attitude loop, the same with k3, k4, alpha2, kappa2 (R = kappa2_low
L: about hover tau_Omega = 0, so alpha_tau is not in the loop gain), alpha_tau in [delta_2, box high] and lambda2_0.
A fraction maps linearly onto its interval (kappa: logarithmically), the gain rounded to 12 significant digits;
`fractions_from_gains` is the inverse (the tuner's start point). beta1, beta2 (amrise) have no stability
condition: they stay plain box parameters of scenarios.tune.
"""
from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

BOX = {"k1": (1.0, 10.0), "k2": (0.5, 10.0), "alpha1": (0.0, 20.0), "alpha_f": (0.0, 1.0), "kappa1": (0.5, 20.0),
       "lambda1_0": (0.0, 5.0), "k3": (2.0, 30.0), "k4": (2.0, 30.0), "alpha2": (0.0, 100.0),
       "alpha_tau": (0.0, 1.0), "kappa2": (1.0, 60.0), "lambda2_0": (0.0, 5.0)}
ORDER = ("k1", "k2", "alpha1", "kappa1", "alpha_f", "k3", "k4", "alpha2", "alpha_tau", "kappa2", "lambda1_0",
         "lambda2_0")
POSITION = frozenset({"k1", "k2", "alpha1", "kappa1", "alpha_f", "lambda1_0"})
LOG = frozenset({"kappa1", "kappa2"})
# The tuner's gate (feasible_overrides): Condition 2 at +-10 %, a 5 ms gyro filter and half a 2 ms control period.
CHECKS = {"uncertainty": 0.1, "omega_dot_tau_s": 0.005, "delay_s": 0.001}
LAMBDA_ROOM = 0.05            # the least lambda cap [m/s^3], [rad/s^3] a draw leaves (the cap must stay > 0)
_K_BISECTIONS = 12            # k2 (k4) at its largest usable value to 2e-4 of the box
_COARSE = np.logspace(-2, 4, 151)   # alpha + 1 grid of that bisection (a subset is conservative: see there)


def gains_from_fractions(fractions: dict[str, float], base, nominal) -> dict[str, float]:
    """The gains (make_controller overrides) of `fractions` (ORDER -> [0, 1]; values outside are clipped), on the
    base gain set `base` (AmriseGains: its command filter) and the vehicle `nominal` (its motor lag)."""
    out: dict[str, float] = {}
    for name in ORDER:
        lo, hi = _interval(name, out, base, nominal)
        u = min(max(float(fractions[name]), 0.0), 1.0)
        x = lo * (hi / lo) ** u if name in LOG else lo + u * (hi - lo)
        # 12 digits, so that the start point maps back to its gains exactly; kept inside the interval's ends
        out[name] = min(max(float(f"{x:.12g}"), lo), hi)
    return out


def fractions_from_gains(gains: dict[str, float], base, nominal) -> dict[str, float]:
    """The inverse of gains_from_fractions: each gain's place in its interval, clipped to [0, 1]."""
    out: dict[str, float] = {}
    for name in ORDER:
        lo, hi = _interval(name, gains, base, nominal)
        x = gains[name]
        if hi <= lo:
            u = 0.0
        elif name in LOG:
            u = math.log(x / lo) / math.log(hi / lo)
        else:
            u = (x - lo) / (hi - lo)
        out[name] = float(min(max(u, 0.0), 1.0))
    return out


def _interval(name: str, drawn: dict[str, float], base, nominal) -> tuple[float, float]:
    """The interval of gain `name` given the gains before it in ORDER (`drawn`; later entries are not read)."""
    from offboard.controllers.gain_checks import lambda_max_lag_limited, uncertainty_bounds
    g_acc = nominal.gravity_m_s2
    d1, d2 = uncertainty_bounds(CHECKS["uncertainty"])
    box_lo, box_hi = BOX[name]
    if name in ("k1", "k3"):
        return box_lo, box_hi
    if name == "alpha_tau":
        return max(box_lo, d2), box_hi
    if name in ("k2", "k4"):
        return box_lo, _largest_usable_k(name, drawn, base, nominal)
    if name in ("alpha1", "alpha2"):
        a_lo, a_hi = _alpha_span(name, drawn, base, nominal)
        return a_lo - 1.0, a_hi - 1.0
    position = name in POSITION
    if name in ("kappa1", "kappa2", "alpha_f"):
        head = _range(name, drawn, base, nominal)[1] - drawn["alpha1" if position else "alpha2"] - 1.0
        if name == "kappa1":
            return box_lo, min(box_hi, head / (d1 * g_acc + LAMBDA_ROOM))
        if name == "kappa2":
            return box_lo, min(box_hi, head / LAMBDA_ROOM)
        return d1, max(d1, min(box_hi, (head / drawn["kappa1"] - LAMBDA_ROOM) / g_acc))   # max: rounding at the top
    # lambda1_0, lambda2_0 (drawn last): up to the gain set's cap, rounded down as feasible_overrides rounds it
    g = base.with_overrides(**{k: v for k, v in drawn.items() if k in ORDER[:-2]}, lambda1_max=math.inf,
                            lambda2_max=math.inf)
    cap = lambda_max_lag_limited(g, nominal, omega_dot_tau_s=CHECKS["omega_dot_tau_s"],
                                 delay_s=CHECKS["delay_s"])[0 if position else 1]
    return box_lo, min(box_hi, math.floor(cap * 100) / 100)


def _range(name: str, drawn: dict[str, float], base, nominal, *, k: float | None = None,
           coarse: bool = False) -> tuple[float, float]:
    """The lag-limited stable range of alpha + 1 of the loop `name` belongs to (k2 or k4 replaced by `k`)."""
    position = name in POSITION
    ka = drawn["k1" if position else "k3"]
    kb = drawn["k2" if position else "k4"] if k is None else k
    filt = (base.omega_n_rad_s, base.zeta) if position else (CHECKS["omega_dot_tau_s"], CHECKS["delay_s"])
    return _cached_range(position, float(ka), float(kb), *map(float, filt), nominal.motor_time_constant_s, coarse)


@lru_cache(maxsize=4096)
def _cached_range(position: bool, ka: float, kb: float, f1: float, f2: float, tau_m: float,
                  coarse: bool) -> tuple[float, float]:
    """gain_checks.stable_range of the position (f1, f2 = command filter omega_n, zeta) or attitude loop (f1, f2 =
    gyro filter, delay); coarse: on _COARSE, not bisected. Cached: a draw asks for the same range several times."""
    from types import SimpleNamespace

    from offboard.controllers.gain_checks import attitude_loop, position_loop, stable_range
    vehicle = SimpleNamespace(motor_time_constant_s=tau_m)
    loop = (position_loop(SimpleNamespace(omega_n_rad_s=f1, zeta=f2), vehicle) if position
            else attitude_loop(vehicle, f1, f2))
    return stable_range(ka, kb, *loop, **({"bisect": False, "grid": _COARSE} if coarse else {}))


def _alpha_span(name: str, drawn: dict[str, float], base, nominal, *, k: float | None = None,
                coarse: bool = False) -> tuple[float, float]:
    """[lowest, highest] alpha + 1 a draw may take: stable, above the Routh bound and the box's low end, leaving
    the room R for the tanh term below the top of the stable range, inside the box."""
    from offboard.controllers.gain_checks import routh_min, uncertainty_bounds
    position = name in POSITION
    ka = drawn["k1" if position else "k3"]
    kb = drawn["k2" if position else "k4"] if k is None else k
    lo, hi = _range(name, drawn, base, nominal, k=k, coarse=coarse)
    if math.isnan(lo):
        return math.nan, math.nan
    box_lo, box_hi = BOX["alpha1" if position else "alpha2"]
    room = BOX["kappa1"][0] * (uncertainty_bounds(CHECKS["uncertainty"])[0] * nominal.gravity_m_s2
                               + LAMBDA_ROOM) if position else BOX["kappa2"][0] * LAMBDA_ROOM
    routh = routh_min(ka, kb) * (1.0 + 1e-9)          # strictly above it
    return max(lo, routh, 1.0 + box_lo), min(hi - room, 1.0 + box_hi)


def _largest_usable_k(name: str, drawn: dict[str, float], base, nominal) -> float:
    """The largest k2 (k4) in the box for which alpha1 (alpha2) has a non-empty span, bisected with the stable
    range on _COARSE (whose stable points lie inside the bisected range, so a k usable there is usable). The span
    shrinks as the k grows (a larger k k' / (k + k') needs more loop gain, the lag caps it); the box's low end if
    even that has none (the gate then refuses the draw)."""
    box_lo, box_hi = BOX[name]
    alpha = "alpha1" if name == "k2" else "alpha2"

    def usable(k: float) -> bool:
        lo, hi = _alpha_span(alpha, drawn, base, nominal, k=k, coarse=True)
        return lo < hi
    if usable(box_hi):
        return box_hi
    if not usable(box_lo):
        return box_lo
    good, bad = box_lo, box_hi
    for _ in range(_K_BISECTIONS):
        mid = 0.5 * (good + bad)
        good, bad = (mid, bad) if usable(mid) else (good, mid)
    return good
