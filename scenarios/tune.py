"""`scenarios tune CONTROLLER`: one tuner, one budget, one objective for every controller (issue 15).

Objective (lower is better, metres): over a training set of uncertain vehicles, each flown on the helix and on a
figure-eight (both from `offboard.trajectories`, the helix lifted 2 m so that it can start from the ground) under a
named protocol (`offboard.sim.protocol`, default "realistic") with the paper's 0.5 N sinusoid from 10 s of trajectory
time, the mean over every flight of its position RMS over 5-15 s, a diverged flight counted as DIVERGED_M, plus
SATURATION_M_PER_S per second the mixer saturated. A gain set that fails the controller's own stability
conditions is not flown and scores INFEASIBLE_M (the trial still uses its share of the budget).

Search: optuna's TPE sampler (seeded, multivariate), `budget` trials asked in batches of `batch` and told back,
each trial one batch of flights (the training vehicles x the two trajectories, every vehicle of a trajectory in
one `offboard.sim.simulate` batch). The first trial is the controller's shipped (or given) starting gains, so the
result is never worse than the start on the training set. Each controller searches only its documented ranges
(SPACES, with their sources); the MRISE variants draw each constrained gain as a fraction of the interval their
own stability conditions leave it (scenarios.mrise_space), since a box of their gains is almost all infeasible,
and `space_overrides` maps a point of the space to gains. Training seeds (TRAIN_SEEDS) are disjoint from the comparison's evaluation seeds
(1-999 by convention: the sweeps use seeds from 1).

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
from pathlib import Path

import numpy as np

from offboard.controllers.registry import TuningParam
from scenarios import mrise_space
from scenarios.files import write_atomic

TRAIN_SEEDS = tuple(range(1001, 1009))    # 8 training vehicles, disjoint from evaluation seeds (< 1000)
TRAIN_LEVEL = 0.10                        # +-10 % uniform on every parameter (the paper's level)
TRAJECTORIES = ("helix:z=2", "figure8")
DURATION_S = 15.0                         # trajectory time per flight [s]
WINDOW_S = (5.0, 15.0)                    # RMS window, trajectory time [s]
DISTURBANCE_N, DISTURBANCE_T0_S = 0.5, 10.0
DIVERGED_M = 1.0                          # a diverged flight's RMS in the objective [m]
SATURATION_M_PER_S = 0.01                 # objective per second saturated [m/s]
INFEASIBLE_M = 2.0                        # objective of gains that fail the controller's stability conditions


class TuneError(ValueError):
    """A tuner argument is wrong (one line)."""


# One dimension of a space: a make_controller override name, its range, log-uniform or not, and `fraction`: the
# value is a fraction of the gain's stable interval (scenarios.mrise_space). The registry's public type, which a
# plugin's factory declares its space with (docs/controllers.md).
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
# MRISE: every constrained gain as a fraction of the interval its own stability conditions (offboard.controllers.gain_checks)
# leave it given the gains before it, inside a box of positive gains around the shipped ones (a decade either way
# where it is a rate): scenarios.mrise_space, feasible by construction; feasible_overrides still gates every trial.
_MRISE = tuple(Param(name, 0.0, 1.0, fraction=True) for name in mrise_space.ORDER)
_ADAPT = (Param("beta1", 0.01, 10.0, True), Param("beta2", 0.01, 10.0, True))
# SE(3): per-unit gains a factor 4 either side of Lee et al.'s bandwidths (se3.toml); se3i adds the integrators,
# feasible only inside their Routh bounds (Se3IGains).
_SE3 = (Param("kx_per_kg", 4.0, 64.0, True), Param("kv_per_kg", 1.4, 22.4, True),
        Param("kr_per_inertia", 27.0, 430.0, True), Param("komega_per_inertia", 7.8, 124.0, True))
_SE3I = (Param("ki_per_kg", 0.5, 64.0, True), Param("kI_per_inertia", 1.0, 1000.0, True))
SPACES: dict[str, tuple[Param, ...]] = _Spaces({"amrise": _MRISE + _ADAPT, "mrise": _MRISE, "px4": _PX4, "se3": _SE3,
                                                "se3i": _SE3 + _SE3I})


@dataclass(frozen=True)
class Task:
    """One trial's flights: picklable, so any executor can run `evaluate(task)`."""

    controller: str
    overrides: tuple[tuple[str, float], ...]   # make_controller overrides
    seeds: tuple[int, ...] = TRAIN_SEEDS
    level: float = TRAIN_LEVEL
    protocol: str = "realistic"
    vehicle: str = "os4"
    gains: str | None = None                   # base gain file (path or shipped name); None: the controller's own
    trajectories: tuple[str, ...] = TRAJECTORIES
    duration_s: float = DURATION_S             # trajectory time per flight [s]
    window_s: tuple[float, float] = WINDOW_S


def evaluate(task: Task) -> dict:
    """Fly `task` (every seed on every trajectory, one simulate batch per trajectory) and score it: {"objective",
    "feasible", "pos_rms_m" (per flight), "diverged" (count), "saturated_s" (mean)}."""
    from offboard.controllers.gains import GainsError
    from offboard.controllers.registry import make_controller
    from offboard.sim.protocol import get_protocol
    from offboard.sim.simulate import simulate
    from offboard.trajectories.spec import from_spec
    from sitl_plant.uncertainty import sample_uncertainty
    from sitl_plant.vehicle.params import load_vehicle

    nominal = load_vehicle(task.vehicle)
    try:
        overrides = feasible_overrides(task.controller, dict(task.overrides), nominal, task.gains)
    except GainsError:
        overrides = None
    if overrides is None:
        return {"objective": INFEASIBLE_M, "feasible": False, "pos_rms_m": [], "diverged": 0, "saturated_s": 0.0}
    proto = get_protocol(task.protocol)
    params = [sample_uncertainty(nominal, task.level, 1, seed)[0][0] for seed in task.seeds]
    rms, diverged, saturated = [], 0, []
    for spec in task.trajectories:
        traj = from_spec(spec)
        off = proto.offset_s(traj)
        ctrl = make_controller(task.controller, nominal, task.gains, **overrides)
        res = simulate(ctrl, traj, true_params=params, duration_s=task.duration_s + off, sensors=proto.sensors,
                       start=proto.start, windows=((task.window_s[0] + off, task.window_s[1] + off),),
                       disturbance=proto.paper_disturbance(DISTURBANCE_N, DISTURBANCE_T0_S, off),
                       seed=min(task.seeds), record_every=0, signals_every=0)
        window = next(iter(res.metrics.values()))["pos_rms_m"]
        rms += [DIVERGED_M if d or not math.isfinite(r) else float(r) for r, d in zip(window, res.diverged)]
        diverged += int(res.diverged.sum())
        saturated += list(res.metrics["run"]["saturated_s"])
    sat = float(np.mean(saturated))
    return {"objective": float(np.mean(rms)) + SATURATION_M_PER_S * sat, "feasible": True, "pos_rms_m": rms,
            "diverged": diverged, "saturated_s": sat}


def feasible_overrides(controller: str, overrides: dict, nominal, gains=None) -> dict | None:
    """The overrides completed as the controller needs them, or None if they fail its own stability conditions:
    MRISE variants the gain checks (Condition 2 at +-10 %, the lag-limited loops with a 5 ms gyro filter and half
    a 2 ms period) and lambda_0 within the lag-limited lambda bound, which becomes the gain set's projection cap;
    se3i its Routh bounds (raised by make_controller); PX4 only its parameter ranges (the search space)."""
    out = dict(overrides)
    for src, dst in _PX4_TIED.items():
        if src in out:
            out[dst] = out[src]
    if controller in ("amrise", "mrise"):
        from offboard.controllers.gain_checks import check_gains, lambda_max_lag_limited, violations
        from offboard.controllers.gains import load_gains
        base = load_gains(controller if gains is None else gains)
        g = base.with_overrides(**out, lambda1_max=math.inf, lambda2_max=math.inf)
        if violations(check_gains(g, nominal, **mrise_space.CHECKS)):
            return None
        cap1, cap2 = lambda_max_lag_limited(g, nominal, omega_dot_tau_s=mrise_space.CHECKS["omega_dot_tau_s"],
                                            delay_s=mrise_space.CHECKS["delay_s"])
        if not (max(g.lambda1_0) <= cap1 and max(g.lambda2_0) <= cap2):
            return None
        out.update(lambda1_max=math.floor(cap1 * 100) / 100, lambda2_max=math.floor(cap2 * 100) / 100)
        if max(g.lambda1_0) > out["lambda1_max"] or max(g.lambda2_0) > out["lambda2_max"]:
            return None
    from offboard.controllers.gains import GainsError
    from offboard.controllers.registry import ControllerError, make_controller
    try:
        make_controller(controller, nominal, gains, **out)     # the gain file's own rules (se3i: Routh)
    except (GainsError, ControllerError):                      # a plugin's gain error comes as a ControllerError
        return None
    return out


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
    history: list[float] = field(default_factory=list)   # objective per trial, in order


def start_point(controller: str, gains: str | None = None, start: dict | None = None) -> dict:
    """The starting gains as search-space values: the gain file's (default: the controller's shipped one) with
    `start` (gain values, make_controller names) on top."""
    from offboard.controllers.registry import make_controller
    from sitl_plant.vehicle.params import load_vehicle
    nominal = load_vehicle("os4")
    g = make_controller(controller, nominal, gains, **(start or {})).gains
    out = {}
    for p in SPACES[controller]:
        if controller == "px4":
            section, _, name = p.name.partition("__")
            value = getattr(getattr(g, section), name)
        else:
            value = getattr(g, p.name)
            value = max(value) if isinstance(value, tuple) else value
        out[p.name] = float(value)
    if any(p.fraction for p in SPACES[controller]):
        out.update(mrise_space.fractions_from_gains(out, g, nominal))
    return {p.name: min(max(out[p.name], p.low), p.high) for p in SPACES[controller]}


def space_overrides(controller: str, values: dict, gains: str | None = None) -> dict:
    """The make_controller overrides of a point of SPACES[controller]: fractions mapped to gains
    (mrise_space.gains_from_fractions, on the base gain file), the other values as they are."""
    space = SPACES[controller]
    if not any(p.fraction for p in space):
        return dict(values)
    from offboard.controllers.gains import load_gains
    from sitl_plant.vehicle.params import load_vehicle
    fractions = {p.name: values[p.name] for p in space if p.fraction}
    plain = {p.name: values[p.name] for p in space if not p.fraction}
    base = load_gains(controller if gains is None else gains)
    return {**mrise_space.gains_from_fractions(fractions, base, load_vehicle("os4")), **plain}


def tune(controller: str, *, budget: int = 48, batch: int = 8, seed: int = 0, protocol: str = "realistic",
         gains: str | None = None, start: dict | None = None, seeds: tuple[int, ...] = TRAIN_SEEDS,
         flights: dict | None = None, evaluate_many: Callable = evaluate_many,
         log: Callable[[str], None] | None = None) -> TuneResult:
    """Tune `controller` with `budget` trials (module docstring); `start` overrides the starting point, `flights`
    the Task fields trajectories / duration_s / window_s (small budgets in tests)."""
    import optuna
    if controller not in SPACES:
        raise untunable(controller)
    if not (isinstance(budget, int) and budget >= 1 and isinstance(batch, int) and batch >= 1):
        raise TuneError(f"budget and batch: must be integers >= 1, got {budget!r}, {batch!r}")
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    sampler = optuna.samplers.TPESampler(seed=seed, multivariate=True, n_startup_trials=min(10, budget))
    study = optuna.create_study(direction="minimize", sampler=sampler)
    study.enqueue_trial(start_point(controller, gains, start))
    space = SPACES[controller]
    results: list[dict] = []
    t0 = time.perf_counter()
    while len(results) < budget:
        trials = [study.ask() for _ in range(min(batch, budget - len(results)))]
        values = [{p.name: t.suggest_float(p.name, p.low, p.high, log=p.log) for p in space} for t in trials]
        tasks = [Task(controller, tuple(sorted(space_overrides(controller, v, gains).items())), seeds, TRAIN_LEVEL,
                      protocol, gains=gains, **(flights or {})) for v in values]
        for trial, res in zip(trials, evaluate_many(evaluate, tasks)):
            study.tell(trial, res["objective"])
            results.append(res)
        if log:
            log(f"{controller}: {len(results)}/{budget} trials, best {study.best_value * 100:.3f} cm "
                f"({time.perf_counter() - t0:.0f} s)")
    best = study.best_trial
    prov = {"library": f"optuna {optuna.__version__}", "sampler": "TPESampler(multivariate=True, "
            f"n_startup_trials={min(10, budget)})", "seed": seed, "budget_trials": budget, "batch": batch,
            "flights_per_trial": len(seeds) * len(tasks[0].trajectories), "protocol": protocol,
            "objective": (f"mean position RMS {tasks[0].window_s[0]:g}-{tasks[0].window_s[1]:g} s of "
                          f"{tasks[0].duration_s:g} s flights over {', '.join(tasks[0].trajectories)} x "
                          f"{len(seeds)} vehicles +-{TRAIN_LEVEL * 100:g} %, {DISTURBANCE_N:g} N paper sinusoid "
                          f"from {DISTURBANCE_T0_S:g} s; diverged = {DIVERGED_M:g} m; + {SATURATION_M_PER_S:g} m "
                          f"per s saturated; infeasible = {INFEASIBLE_M:g} m"),
            "training_seeds": f"{min(seeds)}-{max(seeds)}",
            "feasible_trials": sum(r["feasible"] for r in results),
            "trials_with_a_diverged_flight": sum(r["diverged"] > 0 for r in results),
            "start_objective_m": results[0]["objective"],
            "final_objective_m": best.value, "wall_s": round(time.perf_counter() - t0, 1)}
    if any(p.fraction for p in space):
        prov["search_space"] = ("each constrained gain a fraction of its stable interval given the gains before it "
                                "(scenarios/mrise_space.py)")
    return TuneResult(controller, space_overrides(controller, best.params, gains), results[best.number], results[0],
                      prov, [r["objective"] for r in results])


def gain_file_text(result: TuneResult, gains: str | None = None) -> str:
    """The tuned gain file: provenance as comments, then every table of the controller's gain file (complete, so
    it does not depend on the defaults of a later version)."""
    from offboard.controllers.registry import make_controller
    from sitl_plant.vehicle.params import load_vehicle
    ctrl = make_controller(result.controller, load_vehicle("os4"), gains,
                           **feasible_overrides(result.controller, result.best_overrides, load_vehicle("os4"), gains))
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
    t.add_argument("--budget", type=positive_int, default=24, help="trials (each one batch of flights)")
    t.add_argument("--batch", type=positive_int, default=8, help="trials asked and evaluated together")
    t.add_argument("--seed", type=int, default=0, help="sampler seed (same seed, same gains)")
    t.add_argument("--protocol", default="realistic", help="offboard.sim.protocol name (default realistic)")
    t.add_argument("--gains", default=None, help="start from this gain file (default: the shipped one)")
    t.add_argument("--out", type=Path, default=None,
                   help="tuned gain file (default offboard/controllers/gains/tuned/CONTROLLER.toml)")
    return t


def cmd_tune(args, evaluate_many: Callable = evaluate_many) -> int:
    import sys

    from offboard.controllers.gains import GainsError
    from offboard.sim.protocol import ProtocolError, get_protocol
    stem = "".join(c if c.isalnum() or c in "._-" else "-" for c in args.controller)   # MODULE:NAME as a file name
    out = args.out or Path(__file__).resolve().parents[1] / "offboard" / "controllers" / "gains" / "tuned" / f"{stem}.toml"
    try:
        if args.controller not in SPACES:
            raise untunable(args.controller)
        get_protocol(args.protocol)
        try:
            import optuna  # noqa: F401
        except ImportError:
            raise TuneError("optuna is not installed: pip install 'mrise-offboard[tune]'") from None
        result = tune(args.controller, budget=args.budget, batch=args.batch, seed=args.seed, protocol=args.protocol,
                      gains=args.gains, evaluate_many=evaluate_many, log=lambda line: print(line, flush=True))
        result.provenance.update(command="scenarios " + " ".join(sys.argv[1:]),
                                 date=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()))
        write_tuned(result, out, args.gains)
    except (TuneError, GainsError, ProtocolError) as exc:
        sys.stderr.write(f"scenarios: error: {exc}\n")
        return 2
    print(f"{args.controller}: start {result.start['objective'] * 100:.3f} cm -> tuned "
          f"{result.best['objective'] * 100:.3f} cm ({result.best['diverged']} diverged); wrote {out}")
    return 0
