"""`scenarios tune CONTROLLER`: one tuner, one procedure, one objective for every controller (issues 15, 25).

Objective (lower is better, metres): over a training set of uncertain vehicles (TRAIN_VEHICLES), each flown on the
helix and on a figure-eight (both from `offboard.trajectories`, the helix lifted 2 m so that it can start from the
ground) under a named protocol (`offboard.sim.protocol`, default "realistic") with the paper's 0.5 N sinusoid from 10 s
of trajectory time, the mean over every flight of its position RMS over 5-15 s, a diverged flight counted as
DIVERGED_M, plus SATURATION_M_PER_S per second the mixer saturated. The training set spans what the comparison
reports (issue 25 item 3): the 8 vehicles at +-10 % of issue 15 (TRAIN_SEEDS) and, among the 40 draws
TRAIN_SEEDS_30 at +-30 %, the 4 with the shortest and the longest motor lag of those with thrust to spare (the lag
extremes). The part of the objective over the +-10 % vehicles alone is issue 15's objective ("objective_10pct"),
reported beside it. Not trained on: the 30 % vehicles that hover at 93 % of their top motor speed (thrust / weight
1.15); with 2 of them in the training set every MRISE trial but a few lost one (1 m each), and the tuner traded
the rest for them (tuned MRISE 6.0 cm on the +-10 % vehicles instead of 1.8; docs/paper-comparison.md).

Procedure (PROCEDURE; the same for every controller, written into the gain file's provenance):
1. the budget is counted in flown trials and grows with the search dimension d: budget_for(d) = BUDGET_BASE +
   BUDGET_PER_DIM d unless given;
2. the start (the controller's shipped gains) is flown first (trial 0, whatever the gate says: the reference);
   then its 2 d coordinate neighbours (each coordinate moved by NEIGHBOUR_STEP of its range, log scale where the
   range is), then optuna's TPE sampler (seeded, multivariate) up to TPE_SHARE of the budget. Points given with
   `also_try` (gain files; `scenarios tune --also-try FILE`, e.g. the previous tuned file, as
   `bench/bench_compare.py --install` does) are flown right after the start: a regeneration then never ends
   worse than a point it was shown, under the current law and objective;
3. a second stage, an opportunistic compass (pattern) search from the best point so far: its coordinate
   neighbours at +-step (starting at COMPASS_STEP of its range) flown a batch at a time, moving as soon as a batch
   improves on the best and repeating a move that improved at twice the step while it keeps improving (`_poll`),
   halving the step when a whole poll does not improve (the polls that wait for all 2 d neighbours before moving
   ran out of budget at their first step on the 14-dimensional space: issue 25);
4. every point passes the controller's gate before it is flown (MRISE variants: Condition 2 at +-10 % and the full
   loop over the motor-lag range of +-30 % at the protocol's delay, scenarios.mrise_space; SE(3)+I its Routh
   bounds; PX4 its parameter ranges). A point that fails is told INFEASIBLE_M and not flown: it costs no budget
   (at most MAX_ASKS_PER_TRIAL asks per flown trial). The best trial is the best that passed the gate.

Each controller searches only its documented ranges (SPACES, with their sources). Training seeds are disjoint from
the comparison's evaluation seeds (scenarios.compare: level k's seeds k * 100000 + 1..999).

The seam for parallel execution: `evaluate_many(fn, tasks)` maps the plain, picklable function `evaluate(task)`
over a list of `Task`s and returns the results in order. It runs them serially here; a Dask engine plugs in by
passing its own map (`tune(..., evaluate_many=engine_map)` with `engine_map(fn, tasks) -> list`), and because the
sampler only sees the results in order, the tuned gains do not depend on how the batch was executed.
"""
from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from offboard.controllers.metrics import FAILURE_RMS_M
from offboard.controllers.registry import TuningParam
from scenarios import mrise_space
from scenarios.files import write_atomic
from scenarios.mrise_space import unit_of, value_of

TRAIN_SEEDS = tuple(range(1001, 1009))    # 8 training vehicles at +-10 %, disjoint from evaluation seeds
TRAIN_LEVEL = 0.10                        # +-10 % uniform on every parameter (the paper's level)
TRAIN_LEVEL_WIDE = 0.30                   # the largest level the comparison reports
TRAIN_SEEDS_30 = tuple(range(3001, 3041))  # the draws the lag extremes at +-30 % are picked from
TRAIN_EXTREMES = 2                        # that many with the shortest and as many with the longest lag
TRAIN_HOVER_SPEED_MAX = 0.8               # of the top motor speed, for those (thrust / weight >= 1.56)
TRAJECTORIES = ("helix:z=2", "figure8")
DURATION_S = 15.0                         # trajectory time per flight [s]
WINDOW_S = (5.0, 15.0)                    # RMS window, trajectory time [s]
DISTURBANCE_N, DISTURBANCE_T0_S = 0.5, 10.0
DIVERGED_M = 1.0                          # a diverged flight's RMS in the objective [m]
SATURATION_M_PER_S = 0.01                 # objective per second saturated [m/s]
INFEASIBLE_M = 2.0                        # objective told for gains that fail the controller's gate (not flown)
BUDGET_BASE, BUDGET_PER_DIM = 20, 16      # flown trials: BUDGET_BASE + BUDGET_PER_DIM x dimension
NEIGHBOUR_STEP = 0.15                     # the start's coordinate neighbours, a fraction of each coordinate's range
TPE_SHARE = 0.45                          # of the budget flown by the seeded TPE stage; the rest: compass search
COMPASS_STEP, COMPASS_MIN_STEP = 0.1, 0.01
MAX_ASKS_PER_TRIAL = 40                   # points that fail the gate, at most, per flown trial
PROCEDURE = (f"start, its 2d coordinate neighbours (+-{NEIGHBOUR_STEP:g} of each range), TPE(multivariate) to "
             f"{TPE_SHARE:g} of the budget, then an opportunistic compass search from the best (a batch of neighbours "
             f"at a time, moving on the first improving batch, an improving move repeated at twice the step; step "
             f"{COMPASS_STEP:g} of each range, halved when a poll does not improve, down to {COMPASS_MIN_STEP:g}); "
             f"budget {BUDGET_BASE} + {BUDGET_PER_DIM} d flown trials; points failing the gate not flown; any --also-try "
             f"points flown after the start")


class TuneError(ValueError):
    """A tuner argument is wrong (one line)."""


# One dimension of a space: a make_controller override name, its range, log-uniform or not. The registry's public
# type, which a plugin's factory declares its space with (docs/controllers.md); its `fraction` flag is not used
# here (the MRISE fractions are named in scenarios.mrise_space.FRACTIONS).
Param = TuningParam


class _Spaces(dict):
    """The shipped spaces by controller; any other controller whose factory declares a `tuning_space` (INDI, a
    plugin: offboard.controllers.registry) is found here too, so the tuner searches it by the same procedure."""

    def __missing__(self, controller: str) -> tuple[Param, ...]:
        space = _declared(controller)
        if space is None:
            raise KeyError(controller)
        return space.params

    def __contains__(self, controller: object) -> bool:
        return dict.__contains__(self, controller) or _declared(controller) is not None


def untunable(controller: str) -> TuneError:
    """Why `controller` cannot be tuned: it does not resolve (the registry's line), or it declares no space."""
    from offboard.controllers.registry import ControllerError, controller_info
    try:
        controller_info(controller)
    except ControllerError as exc:
        return TuneError(str(exc))
    return TuneError(f"controller {controller!r}: no tuning space (known: {', '.join(SPACES)}, indi; a plugin's "
                     "factory declares one as tuning_space: docs/controllers.md)")


def _declared(controller: object):
    from offboard.controllers.registry import ControllerError, controller_info
    try:
        return controller_info(controller).tuning if isinstance(controller, str) else None
    except ControllerError:
        return None


# PX4 parameter metadata ranges (PX4-Autopilot src/modules/mc_pos_control/
# multicopter_position_control_gain_params.yaml, mc_att_control/mc_att_control_params.yaml,
# mc_rate_control/mc_rate_control_params.yaml: min / max). MC_ROLLRATE_I has no max there: [0, 1] is ours. Roll and
# pitch share one value (a symmetric vehicle); yaw and the limits keep PX4's defaults.
_PX4 = (Param("position__mpc_xy_p", 0.0, 2.0), Param("position__mpc_z_p", 0.1, 1.5),
        Param("position__mpc_xy_vel_p_acc", 1.2, 5.0), Param("position__mpc_xy_vel_i_acc", 0.0, 60.0),
        Param("position__mpc_xy_vel_d_acc", 0.1, 2.0), Param("position__mpc_z_vel_p_acc", 2.0, 15.0),
        Param("position__mpc_z_vel_i_acc", 0.2, 3.0), Param("attitude__mc_roll_p", 0.0, 12.0),
        Param("rate__mc_rollrate_p", 0.01, 0.5), Param("rate__mc_rollrate_i", 0.0, 1.0),
        Param("rate__mc_rollrate_d", 0.0, 0.01))
_PX4_TIED = {"attitude__mc_roll_p": "attitude__mc_pitch_p", "rate__mc_rollrate_p": "rate__mc_pitchrate_p",
             "rate__mc_rollrate_i": "rate__mc_pitchrate_i", "rate__mc_rollrate_d": "rate__mc_pitchrate_d"}
# MRISE: a box of the gains (a decade either way of the shipped ones where it is a rate), alpha_F and alpha_tau
# from Condition 2's delta at +-10 %, lambda(0) as fractions of the full-loop caps: scenarios.mrise_space.
_MRISE = (*(Param(name, mrise_space.box_low(name), hi, name in mrise_space.LOG)
            for name, (_, hi) in mrise_space.BOX.items()),
          *(Param(name, 0.0, 1.0) for name in mrise_space.FRACTIONS))
_ADAPT = (Param("beta1", 0.01, 10.0, True), Param("beta2", 0.01, 10.0, True))
# SE(3): per-unit gains a factor 4 either side of Lee et al.'s bandwidths (se3.toml); se3i adds the integrators,
# feasible only inside their Routh bounds (Se3IGains).
_SE3 = (Param("kx_per_kg", 4.0, 64.0, True), Param("kv_per_kg", 1.4, 22.4, True),
        Param("kr_per_inertia", 27.0, 430.0, True), Param("komega_per_inertia", 7.8, 124.0, True))
_SE3I = (Param("ki_per_kg", 0.5, 64.0, True), Param("kI_per_inertia", 1.0, 1000.0, True))
SPACES: dict[str, tuple[Param, ...]] = _Spaces({"amrise": _MRISE + _ADAPT, "mrise": _MRISE, "px4": _PX4,
                                                "se3": _SE3, "se3i": _SE3 + _SE3I})
MRISE_FAMILY = ("amrise", "mrise")


def budget_for(dimension: int) -> int:
    return BUDGET_BASE + BUDGET_PER_DIM * dimension


@lru_cache(maxsize=4)
def lag_extremes(vehicle: str = "os4", level: float = TRAIN_LEVEL_WIDE, seeds: tuple[int, ...] = TRAIN_SEEDS_30,
                 k: int = TRAIN_EXTREMES) -> tuple[int, ...]:
    """The seeds of the k shortest- and k longest-lag vehicles among `seeds` at `level` (sample_uncertainty), of
    those that hover below TRAIN_HOVER_SPEED_MAX of their top motor speed (a vehicle at 93 % of it, thrust / weight
    1.16, has no authority left to track with: it would train for saturation, not for lag)."""
    from sitl_plant.uncertainty import sample_uncertainty
    from sitl_plant.vehicle.params import load_vehicle
    nominal = load_vehicle(vehicle)
    drawn = [(sd, sample_uncertainty(nominal, level, 1, sd)[0][0]) for sd in seeds]
    usable = [(sd, p.motor_time_constant_s) for sd, p in drawn
              if p.hover_motor_speed_rad_s <= TRAIN_HOVER_SPEED_MAX * p.motor_speed_max_rad_s]
    usable.sort(key=lambda x: x[1])
    return tuple(sd for sd, _ in (*usable[:k], *usable[-k:]))


def train_vehicles(seeds: tuple[int, ...] = TRAIN_SEEDS, wide: bool = True) -> tuple[tuple[float, int], ...]:
    """(level, seed) of every training vehicle: `seeds` at TRAIN_LEVEL, and with `wide` the lag extremes at
    TRAIN_LEVEL_WIDE."""
    out = tuple((TRAIN_LEVEL, sd) for sd in seeds)
    return out + (tuple((TRAIN_LEVEL_WIDE, sd) for sd in lag_extremes()) if wide else ())


@dataclass(frozen=True)
class Task:
    """One trial's flights: picklable, so any executor can run `evaluate(task)`."""

    controller: str
    overrides: tuple[tuple[str, float], ...]   # make_controller overrides
    vehicles: tuple[tuple[float, int], ...] = ()   # (level, seed) per training vehicle; () = train_vehicles()
    protocol: str = "realistic"
    vehicle: str = "os4"
    gains: str | None = None                   # base gain file (path or shipped name); None: the controller's own
    trajectories: tuple[str, ...] = TRAJECTORIES
    duration_s: float = DURATION_S             # trajectory time per flight [s]
    window_s: tuple[float, float] = WINDOW_S
    gate: bool = True                          # False: fly even if the gate fails (the start, trial 0)


def evaluate(task: Task) -> dict:
    """Fly `task` (every vehicle on every trajectory, one simulate batch per trajectory) and score it:
    {"objective", "objective_10pct" (the +-10 % vehicles alone), "feasible" (the gate passed), "flown",
    "pos_rms_m" (per flight), "diverged" (count), "saturated_s" (mean)}."""
    from offboard.controllers.gains import GainsError
    from offboard.controllers.registry import make_controller
    from offboard.sim.protocol import get_protocol
    from offboard.sim.simulate import simulate
    from offboard.trajectories.spec import from_spec
    from sitl_plant.uncertainty import sample_uncertainty
    from sitl_plant.vehicle.params import load_vehicle

    nominal = load_vehicle(task.vehicle)
    try:
        overrides = feasible_overrides(task.controller, dict(task.overrides), nominal, task.gains, task.protocol)
    except GainsError:
        overrides = None
    feasible = overrides is not None
    if not feasible and task.gate:
        return {"objective": INFEASIBLE_M, "objective_10pct": INFEASIBLE_M, "feasible": False, "flown": False,
                "pos_rms_m": [], "diverged": 0, "saturated_s": 0.0}
    if overrides is None:
        overrides = dict(task.overrides)
    proto = get_protocol(task.protocol)
    vehicles = task.vehicles or train_vehicles()
    params = [sample_uncertainty(nominal, lv, 1, sd)[0][0] for lv, sd in vehicles]
    rms, diverged, saturated, narrow = [], 0, [], []
    for spec in task.trajectories:
        traj = from_spec(spec)
        off = proto.offset_s(traj)
        ctrl = make_controller(task.controller, nominal, task.gains, **overrides)
        res = simulate(ctrl, traj, true_params=params, duration_s=task.duration_s + off, sensors=proto.sensors,
                       start=proto.start, windows=((task.window_s[0] + off, task.window_s[1] + off),),
                       disturbance=proto.paper_disturbance(DISTURBANCE_N, DISTURBANCE_T0_S, off),
                       seed=min(sd for _, sd in vehicles), record_every=0, signals_every=0)
        window = next(iter(res.metrics.values()))["pos_rms_m"]
        rms += [DIVERGED_M if d or not math.isfinite(r) else float(r) for r, d in zip(window, res.diverged)]
        diverged += int(res.diverged.sum())
        saturated += list(res.metrics["run"]["saturated_s"])
        narrow += [lv <= TRAIN_LEVEL for lv, _ in vehicles]
    sat = np.asarray(saturated, dtype=float)
    rms_a, narrow_a = np.asarray(rms), np.asarray(narrow)
    objective = float(rms_a.mean()) + SATURATION_M_PER_S * float(sat.mean())
    obj10 = (float(rms_a[narrow_a].mean()) + SATURATION_M_PER_S * float(sat[narrow_a].mean())
             if narrow_a.any() else math.nan)
    return {"objective": objective, "objective_10pct": obj10, "feasible": feasible, "flown": True,
            "pos_rms_m": rms, "diverged": diverged, "saturated_s": float(sat.mean())}


def feasible_overrides(controller: str, overrides: dict, nominal, gains=None, protocol: str = "realistic",
                       why: list | None = None) -> dict | None:
    """The overrides completed as the controller needs them, or None if they fail its gate (module docstring):
    MRISE variants scenarios.mrise_space.gate (Condition 2 at +-10 %, the full loop over the +-30 % lag range at
    the protocol's delay; the projection caps are the full-loop caps, computed unless the overrides carry them);
    se3i its Routh bounds (raised by make_controller); PX4 only its parameter ranges (the search space). `why`,
    if given, gets the reason of a refusal."""
    from offboard.controllers.registry import make_controller
    from offboard.controllers.gains import GainsError
    from offboard.controllers.registry import ControllerError
    out = dict(overrides)
    for src, dst in _PX4_TIED.items():
        if src in out:
            out[dst] = out[src]
    if controller in MRISE_FAMILY:
        from offboard.controllers.gains import load_gains
        from offboard.sim.protocol import get_protocol
        sensors = get_protocol(protocol).sensors
        base = load_gains(controller if gains is None else gains)
        given = "lambda1_max" in out and "lambda2_max" in out
        g = base.with_overrides(**out) if given else base.with_overrides(**out, lambda1_max=math.inf,
                                                                         lambda2_max=math.inf)
        ok, reason, (c1, c2) = mrise_space.gate(g, nominal, sensors, with_caps=not given)
        if not ok:
            if why is not None:
                why.append(reason)
            return None
        out.update(lambda1_max=c1, lambda2_max=c2)
    try:
        make_controller(controller, nominal, gains, **out)     # the gain file's own rules (se3i: Routh)
    except (GainsError, ControllerError) as exc:               # a plugin's gain error comes as a ControllerError
        if why is not None:
            why.append(str(exc))
        return None
    return out


def _above(scored: dict) -> int:
    """Flights of an evaluate() result whose scored position RMS is above FAILURE_RMS_M: a diverged one is scored
    DIVERGED_M, so it counts; evaluate() keeps no ground outcome, so a grounded one counts only through its RMS."""
    return sum(r > FAILURE_RMS_M for r in scored["pos_rms_m"])


def evaluate_many(fn: Callable[[Task], dict], tasks: Sequence[Task]) -> list[dict]:
    """The execution seam: fn over tasks, results in task order (serial here; see the module docstring)."""
    return [fn(t) for t in tasks]


def on_engine(engine) -> Callable[[Callable[[Task], dict], Sequence[Task]], list[dict]]:
    """The seam on a scenarios.engine.Engine: a batch's trials as tasks, results put back in task order (the
    sampler sees them in order, so the gains do not depend on the workers). A trial lost to worker deaths
    stops the study (TuneError): a missing value would change what the sampler asks next."""
    from scenarios.engine import Failed

    def run(fn, tasks):
        out: list = [None] * len(tasks)
        for i, res in engine.map(fn, tasks, key="tune"):
            if isinstance(res, Failed):
                raise TuneError(f"trial {i} of the batch was not evaluated: {res.reason}")
            out[i] = res
        return out
    return run


@dataclass
class TuneResult:
    controller: str
    best_overrides: dict
    best: dict                     # evaluate() of the best trial
    start: dict                    # evaluate() of the starting gains (trial 0)
    provenance: dict = field(default_factory=dict)
    history: list[float] = field(default_factory=list)   # objective per flown trial, in order


def start_point(controller: str, gains: str | None = None, start: dict | None = None,
                protocol: str = "realistic") -> dict:
    """The starting gains as search-space values: the gain file's (default: the controller's shipped one) with
    `start` (gain values, make_controller names) on top."""
    from offboard.controllers.registry import make_controller
    from sitl_plant.vehicle.params import load_vehicle
    nominal = load_vehicle("os4")
    g = make_controller(controller, nominal, gains, **(start or {})).gains
    space = SPACES[controller]
    if controller in MRISE_FAMILY:
        from offboard.sim.protocol import get_protocol
        out = mrise_space.point_from_gains(g, nominal, get_protocol(protocol).sensors)
        out.update({p.name: float(getattr(g, p.name)) for p in space if p.name not in out})
    else:
        out = {}
        for p in space:
            if controller == "px4":
                section, _, name = p.name.partition("__")
                value = getattr(getattr(g, section), name)
            else:
                value = getattr(g, p.name)
            out[p.name] = float(value)
    return {p.name: min(max(out[p.name], p.low), p.high) for p in space}


def space_overrides(controller: str, values: dict, gains: str | None = None,
                    protocol: str = "realistic") -> dict | None:
    """The make_controller overrides of a point of SPACES[controller] (MRISE: mrise_space.gains_from_point, the
    lambda(0) fractions over the full-loop caps; None when no lambda is feasible); others: the values as they are."""
    if controller not in MRISE_FAMILY:
        return dict(values)
    from offboard.controllers.gains import load_gains
    from offboard.sim.protocol import get_protocol
    from sitl_plant.vehicle.params import load_vehicle
    base = load_gains(controller if gains is None else gains)
    return mrise_space.gains_from_point(values, base, load_vehicle("os4"), get_protocol(protocol).sensors)


def start_overrides(controller: str, gains: str | None = None, start: dict | None = None) -> dict:
    """The start's own gains as overrides (flown as trial 0 as they are, not through the space's caps)."""
    from offboard.controllers.registry import make_controller
    from sitl_plant.vehicle.params import load_vehicle
    g = make_controller(controller, load_vehicle("os4"), gains, **(start or {})).gains
    if controller in MRISE_FAMILY:
        names = [*mrise_space.BOX, "lambda1_0", "lambda2_0", "lambda1_max", "lambda2_max", "lambda1_min",
                 "lambda2_min", *(p.name for p in SPACES[controller] if p.name.startswith("beta"))]
        return {n: (max(getattr(g, n)) if isinstance(getattr(g, n), tuple) else float(getattr(g, n)))
                for n in names}
    return dict(start_point(controller, gains, start))


def neighbours(space: Sequence[Param], point: dict, step: float) -> list[dict]:
    """The 2 d points one coordinate +-step (of its range) away from `point`, those that differ from it."""
    out = []
    for p in space:
        for sign in (1.0, -1.0):
            x = value_of(p, unit_of(p, point[p.name]) + sign * step)
            if x != point[p.name]:
                out.append({**point, p.name: x})
    return out


class _Study:
    """The optuna study and the flown trials, one point at a time through the gate."""

    def __init__(self, controller, space, sampler, batch, gains, protocol, vehicles, flights, evaluate_many, log):
        import optuna
        self.optuna = optuna
        self.study = optuna.create_study(direction="minimize", sampler=sampler)
        self.controller, self.space, self.batch, self.gains, self.protocol = controller, space, batch, gains, protocol
        self.vehicles, self.flights, self.evaluate_many, self.log = vehicles, flights or {}, evaluate_many, log
        self.results: list[dict] = []        # flown, in order
        self.points: list[dict] = []         # their points
        self.refused = 0
        self.asked = 0
        self.t0 = time.perf_counter()

    def task(self, overrides: dict, gate: bool = True) -> Task:
        return Task(self.controller, tuple(sorted(overrides.items())), self.vehicles, self.protocol,
                    gains=self.gains, gate=gate, **self.flights)

    def gated(self, values: dict) -> dict | None:
        from sitl_plant.vehicle.params import load_vehicle
        ov = space_overrides(self.controller, values, self.gains, self.protocol)
        if ov is None:
            return None
        return feasible_overrides(self.controller, ov, load_vehicle("os4"), self.gains, self.protocol)

    def fly(self, trials: list, points: list[dict], tasks: list[Task]) -> None:
        for trial, point, res in zip(trials, points, self.evaluate_many(evaluate, tasks)):
            # a flown point that failed the gate (the start) is told the infeasible score: never the best
            self.study.tell(trial, res["objective"] if res["feasible"] else INFEASIBLE_M)
            self.results.append(res)
            self.points.append(point)
        if self.log:
            self.log(f"{self.controller}: {len(self.results)} trials flown ({self.refused} points refused by the "
                     f"gate), best {self.best_value() * 100:.3f} cm ({time.perf_counter() - self.t0:.0f} s)")

    def run(self, n: int, fixed: list[dict] | None = None, ask_limit: int | None = None) -> None:
        """Fly n more trials: the `fixed` points first (each once, if it passes the gate), then the sampler's."""
        fixed = list(fixed or [])
        goal = len(self.results) + n
        limit = ask_limit if ask_limit is not None else MAX_ASKS_PER_TRIAL * n
        asked = 0
        while len(self.results) < goal and (fixed or asked < limit):
            trials, points, tasks = [], [], []
            while len(trials) < min(self.batch, goal - len(self.results)) and (fixed or asked < limit):
                if fixed:
                    self.study.enqueue_trial(fixed.pop(0))
                trial = self.study.ask()
                asked += 1
                values = {p.name: trial.suggest_float(p.name, p.low, p.high, log=p.log) for p in self.space}
                ov = self.gated(values)
                if ov is None:
                    self.study.tell(trial, INFEASIBLE_M)
                    self.refused += 1
                    continue
                trials.append(trial)
                points.append(values)
                tasks.append(self.task(ov))
            if trials:
                self.fly(trials, points, tasks)
        self.asked += asked

    def best_index(self) -> int | None:
        ok = [i for i, r in enumerate(self.results) if r["feasible"]]
        return min(ok, key=lambda i: self.results[i]["objective"]) if ok else None

    def best_value(self) -> float:
        i = self.best_index()
        return self.results[i]["objective"] if i is not None else math.nan


def _fly(st: "_Study", points: list[dict], budget: int, than: float) -> tuple[int, int | None]:
    """Fly `points` (those the gate passes, within the budget): (trials flown, the index of the best of them if
    it beats `than`, else None)."""
    before = len(st.results)
    st.run(min(len(points), budget - before), fixed=points, ask_limit=0)
    best = st.best_index()
    better = best if best is not None and best >= before and st.results[best]["objective"] < than else None
    return len(st.results) - before, better


def _poll(st: "_Study", space: Sequence[Param], step: float, budget: int) -> tuple[int, int]:
    """One poll of the local stage around the best point: its 2 d coordinate neighbours at `step`, flown a batch at
    a time; after a batch that improves on the best, the centre moves there and, while the same move keeps
    improving, it is repeated at twice the step (an expanding pattern move), then the poll starts again from the
    new centre. Returns (moves made, trials flown)."""
    moves, flown = 0, 0
    centre_i = st.best_index()
    tried: set[tuple] = set()
    while len(st.results) < budget:
        centre, value = st.points[centre_i], st.results[centre_i]["objective"]
        cand = [c for c in neighbours(space, centre, step) if _key(c) not in tried]
        if not cand:
            return moves, flown
        improved = None
        while cand and len(st.results) < budget and improved is None:
            chunk, cand = cand[:st.batch], cand[st.batch:]
            tried.update(_key(c) for c in chunk)
            n, improved = _fly(st, chunk, budget, value)
            flown += n
        if improved is None:
            return moves, flown
        moves += 1
        # the pattern move: the same displacement again, doubled while it improves
        direction = {p.name: unit_of(p, st.points[improved][p.name]) - unit_of(p, centre[p.name]) for p in space}
        centre_i, scale = improved, 2.0
        while len(st.results) < budget:
            base = st.points[centre_i]
            ahead = {p.name: value_of(p, unit_of(p, base[p.name]) + scale * direction[p.name]) for p in space}
            if _key(ahead) in tried or ahead == base:
                break
            tried.add(_key(ahead))
            n, better = _fly(st, [ahead], budget, st.results[centre_i]["objective"])
            flown += n
            if better is None:
                break
            centre_i, moves, scale = better, moves + 1, scale * 2.0
        tried.clear()
    return moves, flown


def _key(point: dict) -> tuple:
    return tuple(sorted(point.items()))


def tune(controller: str, *, budget: int | None = None, batch: int = 8, seed: int = 0, protocol: str = "realistic",
         gains: str | None = None, start: dict | None = None, seeds: tuple[int, ...] = TRAIN_SEEDS,
         wide: bool = True, flights: dict | None = None, evaluate_many: Callable = evaluate_many,
         log: Callable[[str], None] | None = None, also_try: tuple[str, ...] = ()) -> TuneResult:
    """Tune `controller` with `budget` flown trials (default budget_for(dimension); module docstring); `start`
    overrides the starting point, `seeds` / `wide` the training vehicles, `flights` the Task fields trajectories /
    duration_s / window_s (small budgets in tests); `also_try` gain files whose searched values are flown right
    after the start (each once, if it passes the gate; the fields outside the space stay `gains`')."""
    import optuna
    if controller not in SPACES:
        raise untunable(controller)
    space = SPACES[controller]
    budget = budget_for(len(space)) if budget is None else budget
    if not (isinstance(budget, int) and budget >= 1 and isinstance(batch, int) and batch >= 1):
        raise TuneError(f"budget and batch: must be integers >= 1, got {budget!r}, {batch!r}")
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    seeding = 1 + 2 * len(space)
    sampler = optuna.samplers.TPESampler(seed=seed, multivariate=True, n_startup_trials=min(seeding, budget))
    st = _Study(controller, space, sampler, batch, gains, protocol, train_vehicles(seeds, wide), flights,
                evaluate_many, log)
    # 1. the start, flown whatever the gate says (the reference), trial 0
    start_pt = start_point(controller, gains, start, protocol)
    st.study.enqueue_trial(start_pt)
    first = st.study.ask()
    values = {p.name: first.suggest_float(p.name, p.low, p.high, log=p.log) for p in space}
    ov = st.gated(values)
    start_feasible = ov is not None
    st.fly([first], [values], [st.task(ov if ov is not None else start_overrides(controller, gains, start),
                                       gate=False)])
    centre, repaired = start_pt, ""
    if not start_feasible and controller in MRISE_FAMILY:
        # 1b. a start outside the gate is moved into it first (no flight; mrise_space.repair), and flown
        from offboard.controllers.gains import load_gains
        from offboard.sim.protocol import get_protocol
        from sitl_plant.vehicle.params import load_vehicle
        centre, m, evals = mrise_space.repair(start_pt, space, load_gains(controller if gains is None else gains),
                                              load_vehicle("os4"), get_protocol(protocol).sensors,
                                              first=mrise_space.ATTITUDE)
        changed = {k: round(v, 4) for k, v in centre.items() if v != start_pt[k]}
        repaired = f"margin {m:+.2f} 1/s after {evals} linearisations, moved {changed}"
        if log:
            log(f"{controller}: the start fails the gate; repaired ({repaired})")
        st.run(1, fixed=[centre], ask_limit=0)
    # 1c. the points we were shown (also_try), flown as fixed trials
    tried = []
    for path in also_try:
        if len(st.results) >= budget:
            outcome = "not flown, the budget was spent"
        elif not _fly(st, [start_point(controller, path, None, protocol)], budget, math.inf)[0]:
            outcome = "refused by the gate"
        else:
            res = st.results[-1]
            outcome = f"{res['objective'] * 100:.3f} cm ({res['objective_10pct'] * 100:.3f} on +-10 %)"
        tried.append(f"{path}: {outcome}")
        if log:
            log(f"{controller}: also tried {tried[-1]}")
    # 2. the centre's coordinate neighbours, then TPE
    n_tpe = max(0, int(round(TPE_SHARE * budget)) - len(st.results))
    st.run(min(n_tpe, budget - len(st.results)), fixed=neighbours(space, centre, NEIGHBOUR_STEP))
    # 3. the local stage: an opportunistic compass search from the best (module docstring, step 3)
    step, moves = COMPASS_STEP, 0
    while len(st.results) < budget and step >= COMPASS_MIN_STEP:
        i = st.best_index()
        if i is None:
            st.run(budget - len(st.results))
            break
        moved, flown = _poll(st, space, step, budget)
        moves += moved
        if not moved:
            step /= 2.0
        if not flown:                     # every neighbour refused by the gate
            step /= 2.0
    best_i = st.best_index()
    if best_i is None:
        raise TuneError(f"{controller}: no trial passed the gate in {st.asked + 1} points")
    best_pt, best = st.points[best_i], st.results[best_i]
    best_ov = st.gated(best_pt)
    res0 = st.results[0]
    vehicles = train_vehicles(seeds, wide)
    flights_per_trial = len(vehicles) * len((flights or {}).get("trajectories", TRAJECTORIES))
    window = (flights or {}).get("window_s", WINDOW_S)
    dur = (flights or {}).get("duration_s", DURATION_S)
    wide_seeds = [sd for lv, sd in vehicles if lv > TRAIN_LEVEL]
    prov = {"library": f"optuna {optuna.__version__}",
            "sampler": f"TPESampler(multivariate=True, n_startup_trials={min(seeding, budget)}) then compass search",
            "procedure": PROCEDURE, "seed": seed, "budget_trials": budget, "batch": batch,
            "flights_per_trial": flights_per_trial, "protocol": protocol,
            "objective": (f"mean position RMS {window[0]:g}-{window[1]:g} s of {dur:g} s flights over "
                          f"{', '.join((flights or {}).get('trajectories', TRAJECTORIES))} x {len(vehicles)} vehicles "
                          f"({len(seeds)} at +-{TRAIN_LEVEL * 100:g} %"
                          + (f", {len(wide_seeds)} lag extremes at +-{TRAIN_LEVEL_WIDE * 100:g} %"
                             if wide_seeds else "")
                          + f"), {DISTURBANCE_N:g} N paper sinusoid from {DISTURBANCE_T0_S:g} s; diverged = "
                          f"{DIVERGED_M:g} m; + {SATURATION_M_PER_S:g} m per s saturated"),
            "training_seeds": f"{min(seeds)}-{max(seeds)} at {TRAIN_LEVEL:g}"
                              + (f"; {','.join(map(str, wide_seeds))} at {TRAIN_LEVEL_WIDE:g}" if wide_seeds else ""),
            "trials_flown": len(st.results), "points_refused_by_the_gate": st.refused,
            "trials_with_a_diverged_flight": sum(r["diverged"] > 0 for r in st.results),
            "compass_moves": moves, "compass_final_step": step,
            "start_passes_gate": start_feasible, **({"start_repaired": repaired} if repaired else {}),
            **({"also_tried": "; ".join(tried)} if tried else {}),
            "start_objective_m": res0["objective"], "start_objective_10pct_m": res0["objective_10pct"],
            "final_objective_m": best["objective"], "final_objective_10pct_m": best["objective_10pct"],
            "wall_s": round(time.perf_counter() - st.t0, 1)}
    if controller in MRISE_FAMILY:
        from offboard.sim.protocol import get_protocol
        from sitl_plant.vehicle.params import load_vehicle
        nominal = load_vehicle("os4")
        from offboard.controllers.registry import make_controller
        chk = mrise_space.check(make_controller(controller, nominal, gains, **best_ov).gains, nominal,
                                get_protocol(protocol).sensors)
        prov["search_space"] = ("a box of the gains, lambda(0) a fraction of the full-loop caps "
                                "(scenarios/mrise_space.py)")
        prov["stability_check"] = chk.message()
        prov["checked_lag_range_ms"] = f"{chk.lags_s[0] * 1e3:.2f}-{chk.lags_s[-1] * 1e3:.2f}"
        prov["checked_delay_steps"] = chk.delay_steps
    return TuneResult(controller, best_ov, best, res0, prov, [r["objective"] for r in st.results])


def gain_file_text(result: TuneResult, gains: str | None = None) -> str:
    """The tuned gain file: provenance as comments, then every table of the controller's gain file (complete, so
    it does not depend on the defaults of a later version)."""
    from offboard.controllers.registry import make_controller
    from sitl_plant.vehicle.params import load_vehicle
    ctrl = make_controller(result.controller, load_vehicle("os4"), gains, **result.best_overrides)
    lines = [f"# {result.controller} gains tuned by `scenarios tune {result.controller}` (scenarios/tune.py).",
             *(f"# {k}: {v}" for k, v in result.provenance.items()), ""]
    return "\n".join(lines + _tables(result.controller, ctrl.gains)) + "\n"


def _tables(controller: str, g) -> list[str]:
    if controller in ("amrise", "mrise"):
        top = [f"{f.name} = {_toml(getattr(g, f.name))}" for f in dataclasses.fields(g) if not f.metadata["section"]]
        sections: dict[str, list[str]] = {}
        for f in dataclasses.fields(g):
            if f.metadata["section"]:
                sections.setdefault(f.metadata["section"], []).append(f"{f.name} = {_toml(getattr(g, f.name))}")
        return top + [line for s, body in sections.items() for line in ("", f"[{s}]", *body)]
    if controller == "px4":
        return [line for s in ("position", "attitude", "rate")
                for line in ("", f"[{s}]", *(f"{k} = {_toml(v)}" for k, v in dataclasses.asdict(getattr(g, s)).items()))]
    declared = _declared(controller)          # a declared space names its gain file's table (se3, se3i: "se3")
    table = declared.table if declared is not None else "se3"
    return [f"[{table}]", *(f"{k} = {_toml(v)}" for k, v in dataclasses.asdict(g).items())]


def _toml(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, (tuple, list)):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    return "inf" if v == math.inf else repr(float(v))


def write_tuned(result: TuneResult, path: Path, gains: str | None = None) -> Path:
    """Write the tuned gain file and read it back through the controller's own loader (so it is valid)."""
    from offboard.controllers.registry import make_controller
    from sitl_plant.vehicle.params import load_vehicle
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, gain_file_text(result, gains), "--out")   # a regular file only (issue 28)
    make_controller(result.controller, load_vehicle("os4"), path)
    return path


# --- command line (registered by scenarios.cli) -------------------------------------------------------------------
def add_parser(sub, positive_int) -> None:
    t = sub.add_parser("tune", help="tune a controller's gains: one optimiser, budget and objective for all")
    t.add_argument("controller", help=f"one of {', '.join(SPACES)}, or a controller whose factory declares a "
                                      "tuning_space: indi, a plugin's MODULE:NAME (docs/controllers.md)")
    t.add_argument("--budget", type=positive_int, default=None,
                   help=f"flown trials (default {BUDGET_BASE} + {BUDGET_PER_DIM} x the search dimension)")
    t.add_argument("--batch", type=positive_int, default=8, help="trials asked and evaluated together")
    t.add_argument("--seed", type=int, default=0, help="sampler seed (same seed, same gains)")
    t.add_argument("--protocol", default="realistic", help="offboard.sim.protocol name (default realistic)")
    t.add_argument("--gains", default=None, help="start from this gain file (default: the shipped one)")
    t.add_argument("--out", type=Path, default=None,
                   help="tuned gain file (default offboard/controllers/gains/tuned/CONTROLLER.toml)")
    t.add_argument("--also-try", action="append", default=[], metavar="FILE",
                   help="a gain file whose searched values are flown right after the start (repeatable; e.g. the "
                        "previous tuned file, so that a regeneration never ends worse than it)")
    return t


def check_args(args) -> None:
    """The command line's checks that need no flight (controller, protocol, --also-try files, optuna): TuneError or
    ProtocolError, one line. scenarios.cli calls it before a cluster is started and warmed; cmd_tune again."""
    from offboard.sim.protocol import get_protocol
    if args.controller not in SPACES:
        raise untunable(args.controller)
    get_protocol(args.protocol)
    for path in args.also_try:
        if not Path(path).is_file():
            raise TuneError(f"--also-try: {path}: no such file")
    try:
        import optuna  # noqa: F401
    except ImportError:
        raise TuneError("optuna is not installed: pip install 'mrise-offboard[tune]'") from None


def cmd_tune(args, evaluate_many: Callable = evaluate_many) -> int:
    import sys

    from offboard.controllers.gains import GainsError
    from offboard.sim.protocol import ProtocolError
    stem = "".join(c if c.isalnum() or c in "._-" else "-" for c in args.controller)   # MODULE:NAME as a file name
    tuned = Path(__file__).resolve().parents[1] / "offboard" / "controllers" / "gains" / "tuned"
    out = args.out or tuned / f"{stem}.toml"
    try:
        check_args(args)
        result = tune(args.controller, budget=args.budget, batch=args.batch, seed=args.seed, protocol=args.protocol,
                      gains=args.gains, evaluate_many=evaluate_many, log=lambda line: print(line, flush=True),
                      also_try=tuple(args.also_try))
        result.provenance.update(command="scenarios " + " ".join(sys.argv[1:]),
                                 date=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()))
        write_tuned(result, out, args.gains)
    except (TuneError, GainsError, ProtocolError) as exc:
        sys.stderr.write(f"scenarios: error: {exc}\n")
        return 2
    pv = result.provenance
    print(f"{args.controller}: start {result.start['objective'] * 100:.3f} cm"
          f"{'' if pv['start_passes_gate'] else ' (fails the gate)'} -> tuned {result.best['objective'] * 100:.3f} cm "
          f"({result.best['diverged']} diverged, {_above(result.best)} of {len(result.best['pos_rms_m'])} training "
          f"flights above {100 * FAILURE_RMS_M:g} cm); on the +-10 % vehicles alone (issue 15's objective) "
          f"{result.start['objective_10pct'] * 100:.3f} -> {result.best['objective_10pct'] * 100:.3f} cm; "
          f"{pv['trials_flown']} trials flown, {pv['points_refused_by_the_gate']} refused by the gate; wrote {out}")
    if "stability_check" in pv:
        print(f"{args.controller}: {pv['stability_check']}")
    return 0
