"""Checks of an (adaptive) MRISE gain set against the paper's Condition 2 and linearised loop stability.

`check_gains()` returns a list of `Finding`s, each with the numbers behind it; callers print the failed ones as
warnings (the CLI does). Nothing is hidden: the paper's own gains fail the attitude condition.

1. Condition 2, eq. (gaincon3): alpha_F >= delta_1, alpha_tau >= delta_2. The paper's delta bounds ||d/dt Delta||,
   which is zero for a constant parameter error; the term it drops (typo 6, Delta F_V_dot) makes the size of Delta
   the quantity that matters, so delta here is the worst case of |Delta| over the box +-u on every nominal
   parameter: thrust channel Delta_V = (m_nom / m)(K_T / K_T,nom) - 1 -> 2u / (1 - u); attitude channel
   Delta_Omega = (I_nom / I)(l K_T / (l K_T)_nom) - 1 -> (1 + u)^2 / (1 - u) - 1 (roll, pitch; yaw is smaller):
   l and K_T at +u in the numerator, I at -u in the denominator.
2. Linear part of each loop with the tanh terms off (control-law.md section 4). Per axis, with G(s) the path from
   the commanded F_V (tau_Omega) to the realised acceleration and H(s) the filter on the measured acceleration:
       s^3 + (alpha + 1) G(s) (H(s) s^2 + c1 s + c0) = 0,  c1 = k_a + k_b, c0 = k_a k_b.
   G = H = 1 gives s^3 + (a+1) s^2 + (a+1) c1 s + (a+1) c0 (Routh: a + 1 > c0 / c1). With lag: attitude G = motor
   lag 1/(tau_m s + 1) (and optionally a delay, Pade(1)), H = the dirty derivative 1/(tau s + 1) of the gyro;
   position G = command filter w^2/(s^2 + 2 zeta w s + w^2) times the motor lag (the attitude loop's own lag comes
   on top, so this is optimistic). Roots are computed numerically; the finding gives the largest real part and the
   range of alpha that is stable.
3. Informational: the attitude loop with the tanh slope linearised at lambda_hat_2(0), alpha + 1 + kappa2 lambda;
   it holds only while |eta_2| stays inside the boundary layer 1 / kappa2.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.polynomial import polynomial as P

from offboard.controllers.gains import AmriseGains
from sitl_plant.vehicle.params import VehicleParams

# Grid of alpha + 1 on which the stable range is searched (log-spaced; the range is reported to 2 digits).
_ALPHA_GRID = np.logspace(-2, 4, 601)


@dataclass(frozen=True)
class Finding:
    name: str       # e.g. "attitude_lag"
    ok: bool        # False: the condition is violated
    message: str    # one line with the numbers
    info: bool = False   # informational: never a violation

    @property
    def violated(self) -> bool:
        return not self.ok and not self.info


def check_gains(gains: AmriseGains, nominal: VehicleParams, *, uncertainty: float = 0.1,
                omega_dot_tau_s: float = 0.0, delay_s: float = 0.0) -> list[Finding]:
    """All findings for `gains` on a vehicle like `nominal` (its motor time constant) with parameter uncertainty
    +-`uncertainty` (fraction), a dirty-derivative filter `omega_dot_tau_s` [s] on the gyro and an extra delay
    `delay_s` [s] in the attitude loop (e.g. half a control period for the zero-order hold)."""
    tau_m = nominal.motor_time_constant_s
    return [*_condition2(gains, uncertainty),
            _routh("position_linear", "position", gains.alpha1, gains.k1, gains.k2),
            _lagged("position_lag", "alpha1", gains.alpha1, gains.k1, gains.k2, *position_loop(gains, nominal),
                    f"command filter {gains.omega_n_rad_s:g} rad/s and motor lag {tau_m * 1e3:g} ms"),
            _routh("attitude_linear", "attitude", gains.alpha2, gains.k3, gains.k4),
            _lagged("attitude_lag", "alpha2", gains.alpha2, gains.k3, gains.k4,
                    *attitude_loop(nominal, omega_dot_tau_s, delay_s),
                    f"motor lag {tau_m * 1e3:g} ms, gyro derivative filter {omega_dot_tau_s * 1e3:g} ms, "
                    f"delay {delay_s * 1e3:g} ms"),
            _tanh_slope(gains, tau_m, omega_dot_tau_s, delay_s)]


def position_loop(gains: AmriseGains, nominal: VehicleParams):
    """(plant, measurement) of check 2's position loop: the command filter times the motor lag, no filter on the
    measured acceleration."""
    plant = _series(_second_order(gains.omega_n_rad_s, gains.zeta), _lag(nominal.motor_time_constant_s))
    return plant, (P.polyone, P.polyone)


def attitude_loop(nominal: VehicleParams, omega_dot_tau_s: float, delay_s: float):
    """(plant, measurement) of check 2's attitude loop: motor lag and Pade delay, the gyro's dirty derivative."""
    return _series(_lag(nominal.motor_time_constant_s), _pade(delay_s)), _lag(omega_dot_tau_s)


def routh_min(ka: float, kb: float) -> float:
    """The lag-free (Routh) bound of check 2: alpha + 1 must exceed k k' / (k + k')."""
    return ka * kb / (ka + kb)


def violations(findings: list[Finding]) -> list[Finding]:
    return [f for f in findings if f.violated]


def uncertainty_bounds(u: float) -> tuple[float, float]:
    """(delta_1, delta_2): worst |Delta_V| and |Delta_Omega| for +-u on the nominal parameters (module docstring)."""
    return 2.0 * u / (1.0 - u), (1.0 + u) ** 2 / (1.0 - u) - 1.0


def _condition2(g: AmriseGains, u: float) -> list[Finding]:
    d1, d2 = uncertainty_bounds(u)
    out = []
    for name, alpha, delta, symbol in (("condition2_position", g.alpha_f, d1, "alpha_F >= delta_1"),
                                       ("condition2_attitude", g.alpha_tau, d2, "alpha_tau >= delta_2")):
        out.append(Finding(name, alpha >= delta and delta < 1.0,
                           f"Condition 2 (gaincon3) {symbol}: {alpha:g} vs {delta:.3g} at +-{u:g} uncertainty"))
    return out


def _routh(name: str, loop: str, alpha: float, ka: float, kb: float) -> Finding:
    need = routh_min(ka, kb)
    a = "alpha1" if loop == "position" else "alpha2"
    return Finding(name, alpha + 1.0 > need,
                   f"{loop} loop, linear part without lag (Routh): {a} + 1 = {alpha + 1:g} must exceed "
                   f"k k' / (k + k') = {need:.3g}")


def _lagged(name, symbol, alpha, ka, kb, plant, meas, what) -> Finding:
    worst = _max_real(alpha + 1.0, ka, kb, plant, meas)
    stable = _stable_grid(ka, kb, plant, meas)
    span = (f"stable for {symbol} in [{stable[0] - 1:.3g}, {stable[-1] - 1:.3g}]" if len(stable)
            else f"no {symbol} in [0, {_ALPHA_GRID[-1]:g}] is stable")
    loop = "position" if name.startswith("position") else "attitude"
    return Finding(name, worst < 0.0, f"{loop} loop, linearised with {what}: {symbol} = {alpha:g} gives largest "
                                      f"root real part {worst:.3g} 1/s; {span}")


def lambda_max_lag_limited(g: AmriseGains, nominal: VehicleParams, *, omega_dot_tau_s: float = 0.005,
                           delay_s: float = 0.001) -> tuple[float, float]:
    """(lambda1_max, lambda2_max): the largest lambda-hat whose tanh term keeps each lag-limited loop (check 2)
    stable at small signal. About hover eq. (FV) linearises to dF_V/dt = -(alpha1 + 1 + alpha_F g kappa1 +
    kappa1 lambda_1) eta1 (||F_V|| = g) and eq. (tauomega) to -(alpha2 + 1 + kappa2 lambda_2) eta2 (tau_Omega = 0),
    so lambda_max = (edge - alpha - 1 - alpha_F g kappa) / kappa with `edge` the top of the stable range of
    alpha + 1. Above it the loop is unstable inside the boundary layer |eta| < 1 / kappa: it settles into a limit
    cycle whose amplitude grows with lambda, and since beta eta tanh(kappa eta) >= 0 that cycle feeds lambda-hat,
    the run-away docs/control-law-choices.md section 7 describes. Negative: no lambda is small-signal stable."""
    pos = stable_range(g.k1, g.k2, *position_loop(g, nominal))[1]
    att = stable_range(g.k3, g.k4, *attitude_loop(nominal, omega_dot_tau_s, delay_s))[1]
    lam1 = (pos - g.alpha1 - 1.0 - g.alpha_f * nominal.gravity_m_s2 * g.kappa1) / g.kappa1
    return lam1, (att - g.alpha2 - 1.0) / g.kappa2


def stable_range(ka: float, kb: float, plant, meas, *, bisect: bool = True,
                 grid: np.ndarray = _ALPHA_GRID) -> tuple[float, float]:
    """(lowest, highest) stable loop gain alpha + 1 of check 2's loop: the stable points of `grid` (default
    _ALPHA_GRID), each end bisected to 1e-6 towards its unstable neighbour on _ALPHA_GRID unless `bisect` is False;
    (nan, nan) if none is stable."""
    poly = _char_poly(ka, kb, plant, meas)
    stable = grid[_roots_max_real(*poly, grid) < 0.0]
    if not len(stable):
        return math.nan, math.nan
    if not bisect:
        return float(stable[0]), float(stable[-1])
    step = _ALPHA_GRID[1] / _ALPHA_GRID[0]
    return _edge(stable[0], stable[0] / step, poly), _edge(stable[-1], stable[-1] * step, poly)


def _edge(inside: float, outside: float, poly) -> float:
    """The stable end of [inside, outside] (inside stable), bisected until they are 1e-6 apart (relative)."""
    def stable(gain: float) -> bool:
        return _roots_max_real(*poly, np.array([gain]))[0] < 0.0
    if stable(outside):
        return outside             # stable to the end of the grid
    while abs(outside - inside) > 1e-6 * inside:
        mid = 0.5 * (inside + outside)
        inside, outside = (mid, outside) if stable(mid) else (inside, mid)
    return inside


def _tanh_slope(g: AmriseGains, tau_m: float, tau_f: float, delay: float) -> Finding:
    eff = g.alpha2 + g.kappa2 * min(g.lambda2_0)
    worst = _max_real(eff + 1.0, g.k3, g.k4, _series(_lag(tau_m), _pade(delay)), _lag(tau_f))
    return Finding("attitude_tanh", worst < 0.0,
                   f"attitude loop with the tanh slope at lambda_hat_2(0): effective alpha2 = {eff:g}, largest root "
                   f"real part {worst:.3g} 1/s (valid only while |eta2| < 1/kappa2 = {1 / g.kappa2:.3g})", info=True)


# --- transfer functions as (numerator, denominator) coefficient arrays, ascending powers of s -------------------
def _lag(tau: float):
    return (np.array([1.0]), np.array([1.0, tau]))


def _pade(delay: float):
    return (np.array([1.0, -delay / 2.0]), np.array([1.0, delay / 2.0]))


def _second_order(wn: float, zeta: float):
    return (np.array([wn * wn]), np.array([wn * wn, 2.0 * zeta * wn, 1.0]))


def _series(a, b):
    return (P.polymul(a[0], b[0]), P.polymul(a[1], b[1]))


def _max_real(gain: float, ka: float, kb: float, plant, meas) -> float:
    """Largest real part of the roots of s^3 Dg Dh + gain Ng (Nh s^2 + Dh (c1 s + c0))."""
    return float(_roots_max_real(*_char_poly(ka, kb, plant, meas), np.array([float(gain)]))[0])


def _stable_grid(ka: float, kb: float, plant, meas) -> np.ndarray:
    """The points of _ALPHA_GRID (alpha + 1) at which the loop is stable."""
    return _ALPHA_GRID[_roots_max_real(*_char_poly(ka, kb, plant, meas), _ALPHA_GRID) < 0.0]


def _char_poly(ka: float, kb: float, plant, meas) -> tuple[np.ndarray, np.ndarray]:
    """(A, B), the characteristic polynomial being A + gain B (ascending powers of s, padded to one length)."""
    (ng, dg), (nh, dh) = plant, meas
    s3 = np.array([0.0, 0.0, 0.0, 1.0])
    s2 = np.array([0.0, 0.0, 1.0])
    c = np.array([ka * kb, ka + kb])
    a = P.polymul(s3, P.polymul(dg, dh))
    b = P.polymul(ng, P.polyadd(P.polymul(nh, s2), P.polymul(dh, c)))
    n = max(len(a), len(b))
    return np.pad(a, (0, n - len(a))), np.pad(b, (0, n - len(b)))


def _roots_max_real(a: np.ndarray, b: np.ndarray, gains: np.ndarray) -> np.ndarray:
    """The largest real root part of A + gain B for each gain: the eigenvalues of each polynomial's companion
    matrix (P.polyroots' own matrix, trailing zeros trimmed as it trims them), stacked into one eigvals call, so
    the same numbers as one polyroots per gain, many times faster over a grid."""
    polys = a[None, :] + gains[:, None] * b[None, :]
    n = polys.shape[1]
    nonzero = polys != 0.0
    lengths = np.where(nonzero.any(axis=1), n - np.argmax(nonzero[:, ::-1], axis=1), 0)
    out = np.full(len(gains), -math.inf)
    for length in np.unique(lengths):
        rows = np.flatnonzero(lengths == length)
        if length == 2:
            out[rows] = -polys[rows, 0] / polys[rows, 1]
        elif length > 2:
            cc = polys[rows, :length]
            mat = np.zeros((len(rows), length - 1, length - 1))
            mat[:, np.arange(1, length - 1), np.arange(length - 2)] = 1.0
            mat[:, :, -1] -= cc[:, :-1] / cc[:, -1:]
            out[rows] = np.linalg.eigvals(mat).real.max(axis=1)
    return out
