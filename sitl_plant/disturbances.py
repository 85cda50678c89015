"""External disturbances d_1(t) [N] (world ENU force) and d_2(t) [N m] (body FLU torque) of the paper's (sys1).

A `Disturbance` is a sum of terms; each term acts on `d1` or `d2` and is zero before its switch-on time t0:
- `step`: a constant value from t0;
- `smooth_step`: the value reached through a quintic "smootherstep" over `rise_time_s` (C2, so the derivative the
  paper's Assumption 2 bounds is bounded and continuous);
- `sinusoid`: amplitude o sin(omega t + phase) per axis, in absolute time t (so `paper_sinusoid` is literally the
  paper's A [sin t, cos t, sin t] switched on at t0, with the jump at t0 that implies);
- `gusts`: seeded Ornstein-Uhlenbeck noise (filtered white noise) pre-sampled on a time grid and linearly
  interpolated; it starts from 0 at t0 (no jump) and holds its last sample after the grid ends.

The plant evaluates disturbances inside its numba kernel at every RK4 stage time, from a packed encoding: one row
of `TERM_DIM` floats per term plus a stack of gust sample arrays (see `pack_terms` and `evaluate_packed`).
`disturbance_from_dict` reads the table format of scenario files (docs/plant-model.md).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property
from typing import Sequence

import numpy as np

from sitl_plant.vehicle.jit_cache import njit
from sitl_plant.vehicle.params import ParamsError


class DisturbanceError(ParamsError):
    """A disturbance value or configuration entry is wrong; one line `source: key: problem`."""


# Packed term row: [kind, target, t0, kind-specific ...]
KIND_OFF, KIND_STEP, KIND_SMOOTH_STEP, KIND_SINUSOID, KIND_GUSTS = 0, 1, 2, 3, 4
TARGET_D1, TARGET_D2 = 0, 1
TERM_DIM = 13
# step / smooth step: value in cols 3:6, rise time in col 6; sinusoid: amplitude 3:6, omega 6, phase 7:10;
# gusts: index into the gust stack in col 3, grid step col 4, number of samples col 5.

_TARGETS = {"d1": TARGET_D1, "d2": TARGET_D2}
_UNIT = {"d1": "n", "d2": "nm"}  # key suffixes in config tables: d1 is in N, d2 in N m

DEFAULT_GUST_DURATION_S = 300.0


# --- validation helpers (shared by the constructors and the config loader) ------------------------------------
def _num(value: object, where: str, *, positive: bool = False, nonneg: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise DisturbanceError(f"{where}: expected a number, got {value!r}")
    x = float(value)
    if not math.isfinite(x):
        raise DisturbanceError(f"{where}: must be finite, got {value!r}")
    if positive and x <= 0:
        raise DisturbanceError(f"{where}: must be > 0, got {value!r}")
    if nonneg and x < 0:
        raise DisturbanceError(f"{where}: must be >= 0, got {value!r}")
    return x


def _vec3(value: object, where: str, *, nonneg: bool = False) -> tuple[float, float, float]:
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if not isinstance(value, (list, tuple)) or len(value) != 3:
        raise DisturbanceError(f"{where}: expected a list of 3 numbers, got {value!r}")
    x, y, z = (_num(v, f"{where}[{i}]", nonneg=nonneg) for i, v in enumerate(value))
    return (x, y, z)


def _target(target: str) -> int:
    if target not in _TARGETS:
        raise DisturbanceError(f"target: expected 'd1' (force [N], world ENU) or 'd2' (torque [N m], body FLU), "
                               f"got {target!r}")
    return _TARGETS[target]


# --- terms ---------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class StepTerm:
    """value [N or N m] for t >= t0_s."""
    target: str
    value: tuple[float, float, float]
    t0_s: float

    def row(self, gust_index: int) -> np.ndarray:
        r = _row(KIND_STEP, self.target, self.t0_s)
        r[3:6] = self.value
        return r


@dataclass(frozen=True)
class SmoothStepTerm:
    """value * smootherstep((t - t0_s) / rise_time_s): 0 at t0, value from t0 + rise_time_s."""
    target: str
    value: tuple[float, float, float]
    t0_s: float
    rise_time_s: float

    def row(self, gust_index: int) -> np.ndarray:
        r = _row(KIND_SMOOTH_STEP, self.target, self.t0_s)
        r[3:6] = self.value
        r[6] = self.rise_time_s
        return r


@dataclass(frozen=True)
class SinusoidTerm:
    """amplitude o sin(omega_rad_s t + phase_rad) for t >= t0_s (absolute time t); with rise_time_s > 0 under a
    smootherstep envelope from t0_s to t0_s + rise_time_s (no jump at t0: Assumption 2's bounded derivative)."""
    target: str
    amplitude: tuple[float, float, float]
    omega_rad_s: float
    phase_rad: tuple[float, float, float]
    t0_s: float
    rise_time_s: float = 0.0

    def row(self, gust_index: int) -> np.ndarray:
        r = _row(KIND_SINUSOID, self.target, self.t0_s)
        r[3:6] = self.amplitude
        r[6] = self.omega_rad_s
        r[7:10] = self.phase_rad
        r[10] = self.rise_time_s
        return r


@dataclass(frozen=True, eq=False)
class GustTerm:
    """Ornstein-Uhlenbeck gusts: stationary std `sigma` per axis, correlation time `tau_s`, from t0_s.

    Exact discretisation on the grid: x[k+1] = a x[k] + sigma sqrt(1 - a^2) xi[k], a = exp(-grid_dt_s / tau_s),
    xi ~ N(0, 1) from numpy's default_rng(seed); x[0] = 0. Samples cover [t0_s, t0_s + duration_s].
    """
    target: str
    sigma: tuple[float, float, float]
    tau_s: float
    seed: int
    t0_s: float
    duration_s: float
    grid_dt_s: float
    samples: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        n = int(math.ceil(self.duration_s / self.grid_dt_s)) + 1
        rng = np.random.default_rng(self.seed)
        xi = rng.standard_normal((n - 1, 3))
        a = math.exp(-self.grid_dt_s / self.tau_s)
        gain = np.asarray(self.sigma) * math.sqrt(1.0 - a * a)
        x = np.zeros((n, 3))
        for k in range(n - 1):
            x[k + 1] = a * x[k] + gain * xi[k]
        object.__setattr__(self, "samples", x)

    def row(self, gust_index: int) -> np.ndarray:
        r = _row(KIND_GUSTS, self.target, self.t0_s)
        r[3] = gust_index
        r[4] = self.grid_dt_s
        r[5] = self.samples.shape[0]
        return r


Term = StepTerm | SmoothStepTerm | SinusoidTerm | GustTerm


def _row(kind: int, target: str, t0_s: float) -> np.ndarray:
    r = np.zeros(TERM_DIM)
    r[0], r[1], r[2] = kind, _TARGETS[target], t0_s
    return r


@dataclass(frozen=True)
class Disturbance:
    """A sum of disturbance terms on d1 [N] (world ENU) and d2 [N m] (body FLU). `a + b` adds two."""
    terms: tuple[Term, ...] = ()

    def __add__(self, other: "Disturbance") -> "Disturbance":
        return Disturbance(self.terms + other.terms)

    @cached_property
    def _packed(self) -> tuple[np.ndarray, np.ndarray]:
        return pack_terms([self])

    def evaluate(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """(d1_enu_n, d2_flu_nm) at time t_s, from the same code the plant kernel runs."""
        terms, gusts = self._packed
        out = np.zeros(6)
        evaluate_packed(terms[0], gusts, float(t_s), out)
        return out[:3].copy(), out[3:].copy()


def pack_terms(disturbances: Sequence[Disturbance]) -> tuple[np.ndarray, np.ndarray]:
    """Packed arrays for a batch: terms (N, K, TERM_DIM) padded with KIND_OFF rows, gusts (G, M, 3).

    Gust sample arrays are shared between vehicles that use the same term object (no copy per vehicle).
    """
    k = max([len(d.terms) for d in disturbances] + [1])
    terms = np.zeros((len(disturbances), k, TERM_DIM))
    series: list[np.ndarray] = []
    index: dict[int, int] = {}
    for i, dist in enumerate(disturbances):
        for j, term in enumerate(dist.terms):
            g = -1
            if isinstance(term, GustTerm):
                if id(term) not in index:
                    index[id(term)] = len(series)
                    series.append(term.samples)
                g = index[id(term)]
            terms[i, j] = term.row(g)
    m = max([s.shape[0] for s in series] + [1])
    gusts = np.zeros((max(len(series), 1), m, 3))
    for g, s in enumerate(series):
        gusts[g, :s.shape[0]] = s
    return terms, gusts


@njit(cache=True, inline="always")
def _smootherstep(s: float) -> float:
    if s <= 0.0:
        return 0.0
    if s >= 1.0:
        return 1.0
    return s * s * s * (10.0 + s * (-15.0 + 6.0 * s))


@njit(cache=True, inline="always")  # inlined into the plant's RK4 stages
def evaluate_packed(terms: np.ndarray, gusts: np.ndarray, t: float, out: np.ndarray) -> None:
    """Sum of one vehicle's terms (K, TERM_DIM) at time t into out (6,) = [d1_enu_n, d2_flu_nm]."""
    for a in range(6):
        out[a] = 0.0
    for k in range(terms.shape[0]):
        kind = int(terms[k, 0])
        t0 = terms[k, 2]
        if kind == KIND_OFF or t < t0:
            continue
        off = 3 * int(terms[k, 1])
        if kind == KIND_STEP:
            for a in range(3):
                out[off + a] += terms[k, 3 + a]
        elif kind == KIND_SMOOTH_STEP:
            s = _smootherstep((t - t0) / terms[k, 6])
            for a in range(3):
                out[off + a] += s * terms[k, 3 + a]
        elif kind == KIND_SINUSOID:
            w = terms[k, 6]
            env = 1.0 if terms[k, 10] <= 0.0 else _smootherstep((t - t0) / terms[k, 10])
            for a in range(3):
                out[off + a] += env * terms[k, 3 + a] * math.sin(w * t + terms[k, 7 + a])
        elif kind == KIND_GUSTS:
            g = int(terms[k, 3])
            n = int(terms[k, 5])
            s = (t - t0) / terms[k, 4]
            j = int(s)
            if j >= n - 1:
                for a in range(3):
                    out[off + a] += gusts[g, n - 1, a]
            else:
                f = s - j
                for a in range(3):
                    out[off + a] += (1.0 - f) * gusts[g, j, a] + f * gusts[g, j + 1, a]


# --- constructors --------------------------------------------------------------------------------------------
def off() -> Disturbance:
    """No disturbance."""
    return Disturbance()


def step(value, t0_s: float = 0.0, *, target: str = "d1") -> Disturbance:
    """Constant `value` ([N] for d1 in world ENU, [N m] for d2 in body FLU) from t0_s [s]."""
    _target(target)
    return Disturbance((StepTerm(target, _vec3(value, "value"), _num(t0_s, "t0_s")),))


def smooth_step(value, t0_s: float, rise_time_s: float, *, target: str = "d1") -> Disturbance:
    """`value` reached smoothly (quintic smootherstep, C2) between t0_s and t0_s + rise_time_s [s]."""
    _target(target)
    return Disturbance((SmoothStepTerm(target, _vec3(value, "value"), _num(t0_s, "t0_s"),
                                       _num(rise_time_s, "rise_time_s", positive=True)),))


def sinusoid(amplitude, omega_rad_s: float, phase_rad=(0.0, 0.0, 0.0), t0_s: float = 0.0, *,
             target: str = "d1", rise_time_s: float = 0.0) -> Disturbance:
    """amplitude o sin(omega_rad_s t + phase_rad) per axis for t >= t0_s (absolute time t); rise_time_s > 0
    ramps it on through a smootherstep envelope instead of switching it on at t0_s."""
    _target(target)
    return Disturbance((SinusoidTerm(target, _vec3(amplitude, "amplitude"), _num(omega_rad_s, "omega_rad_s"),
                                     _vec3(phase_rad, "phase_rad"), _num(t0_s, "t0_s"),
                                     _num(rise_time_s, "rise_time_s", nonneg=True)),))


def paper_sinusoid(amplitude_n: float = 0.5, t0_s: float = 15.0, rise_time_s: float = 0.0) -> Disturbance:
    """The paper's d_1 = A [sin t, cos t, sin t] N, switched on at t0_s (control-law.md section 1), or ramped on
    over rise_time_s [s]."""
    a = _num(amplitude_n, "amplitude_n")
    return sinusoid((a, a, a), 1.0, (0.0, math.pi / 2.0, 0.0), t0_s, target="d1", rise_time_s=rise_time_s)


def gusts(sigma, tau_s: float, seed: int, t0_s: float = 0.0, *, target: str = "d1",
          duration_s: float = DEFAULT_GUST_DURATION_S, grid_dt_s: float | None = None) -> Disturbance:
    """Seeded Ornstein-Uhlenbeck gusts, std `sigma` per axis ([N] or [N m]), correlation time tau_s [s].

    The grid step defaults to tau_s / 10 (at least 1 ms); after t0_s + duration_s the last sample is held.
    """
    _target(target)
    tau = _num(tau_s, "tau_s", positive=True)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise DisturbanceError(f"seed: expected a non-negative integer, got {seed!r}")
    grid = max(tau / 10.0, 1e-3) if grid_dt_s is None else _num(grid_dt_s, "grid_dt_s", positive=True)
    return Disturbance((GustTerm(target, _vec3(sigma, "sigma", nonneg=True), tau, int(seed), _num(t0_s, "t0_s"),
                                 _num(duration_s, "duration_s", positive=True), grid),))


# --- config tables -------------------------------------------------------------------------------------------
def disturbance_from_dict(data: dict, source: str, key_prefix: str = "") -> Disturbance:
    """Build a `Disturbance` from a config table {"d1": [entry, ...], "d2": [entry, ...]}.

    Each entry is a table with `kind` and the keys of that kind (docs/plant-model.md); d1 keys end in `_n`,
    d2 keys in `_nm`. Errors are `DisturbanceError("source: key: problem")`, keys prefixed by `key_prefix`
    (e.g. "disturbance.").
    """
    if not isinstance(data, dict):
        raise DisturbanceError(f"{source}: {key_prefix.rstrip('.') or 'disturbance'}: expected a table")
    unknown = sorted(set(data) - set(_TARGETS))
    if unknown:
        raise DisturbanceError(f"{source}: {key_prefix}{unknown[0]}: unknown key (known: d1, d2)")
    total = Disturbance()
    for target in _TARGETS:
        entries = data.get(target, [])
        if isinstance(entries, dict):
            entries = [entries]
        if not isinstance(entries, list):
            raise DisturbanceError(f"{source}: {key_prefix}{target}: expected a table or a list of tables")
        for i, entry in enumerate(entries):
            total = total + _entry(entry, target, source, f"{key_prefix}{target}[{i}]")
    return total


_KIND_KEYS = {
    "off": (),
    "step": ("t0_s", "value"),
    "smooth_step": ("t0_s", "rise_time_s", "value"),
    "sinusoid": ("t0_s", "amplitude", "omega_rad_s", "phase_rad"),
    "paper_sinusoid": ("t0_s", "amplitude"),
    "gusts": ("t0_s", "sigma", "tau_s", "seed", "duration_s", "grid_dt_s"),
}
_UNIT_KEYS = {"value", "amplitude", "sigma"}  # these carry the unit suffix of their target
_OPTIONAL = {"t0_s", "phase_rad", "duration_s", "grid_dt_s"}


def _entry(entry: object, target: str, source: str, where: str) -> Disturbance:
    if not isinstance(entry, dict):
        raise DisturbanceError(f"{source}: {where}: expected a table")
    kind = entry.get("kind")
    if not isinstance(kind, str) or kind not in _KIND_KEYS:
        raise DisturbanceError(f"{source}: {where}.kind: expected one of {', '.join(_KIND_KEYS)}, got {kind!r}")
    if kind == "paper_sinusoid" and target != "d1":
        raise DisturbanceError(f"{source}: {where}.kind: paper_sinusoid is a force, only allowed in d1")
    names = {(f"{k}_{_UNIT[target]}" if k in _UNIT_KEYS else k): k for k in _KIND_KEYS[kind]}
    unknown = sorted(set(entry) - set(names) - {"kind"})
    if unknown:
        raise DisturbanceError(f"{source}: {where}.{unknown[0]}: unknown key for kind {kind!r} "
                               f"(known: {', '.join(names) or 'none'})")
    args = {}
    for key, arg in names.items():
        if key not in entry:
            if arg in _OPTIONAL or kind == "paper_sinusoid":
                continue
            raise DisturbanceError(f"{source}: {where}.{key}: missing")
        args[arg] = entry[key]
    try:
        return _build(kind, target, args)
    except DisturbanceError as exc:
        # exc names the argument; re-key it with the config key (unit suffix included).
        arg, _, problem = str(exc).partition(": ")
        base = arg.split("[")[0]
        key = next((k for k, a in names.items() if a == base), base) + arg[len(base):]
        raise DisturbanceError(f"{source}: {where}.{key}: {problem}") from None


def _build(kind: str, target: str, a: dict) -> Disturbance:
    t0 = a.get("t0_s", 0.0)
    if kind == "off":
        return off()
    if kind == "step":
        return step(a["value"], t0, target=target)
    if kind == "smooth_step":
        return smooth_step(a["value"], t0, a["rise_time_s"], target=target)
    if kind == "sinusoid":
        return sinusoid(a["amplitude"], a["omega_rad_s"], a.get("phase_rad", (0.0, 0.0, 0.0)), t0, target=target)
    if kind == "paper_sinusoid":
        return paper_sinusoid(a.get("amplitude", 0.5), a.get("t0_s", 15.0))
    return gusts(a["sigma"], a["tau_s"], a["seed"], t0, target=target,
                 duration_s=a.get("duration_s", DEFAULT_GUST_DURATION_S), grid_dt_s=a.get("grid_dt_s"))
