"""`scenarios sweep`: the paper's comparison (its Fig. 6 bar graph) through the in-process closed loop.

Grid: controllers x uncertainty levels x disturbance {off, on} x seeds. A case (level, disturbance, seed) is one
vehicle whose true parameters are `sample_uncertainty(nominal, level, 1, seed)`: the same vehicle for every
controller and both disturbance settings (paired comparison), and, since the draw is scaled by the level, the
same direction of error at every level. All cases of one controller run as batches of `offboard.sim.simulate`
(one numba kernel stepping N vehicles: ~0.06 s per 30 s flight at N = 80 against ~0.5 s at N = 1), cut into
chunks of about a second of work that the engine (scenarios.engine: in-process, a local or an external Dask
cluster) spreads over its workers. `--mavlink` runs each case as a flight scenario through scenarios.runner instead.

Metrics per vehicle and window are simulate's RMS errors: position P [m], velocity V [m/s], attitude omega
(angle between the attitude and the controller's own attitude setpoint [deg]) and body rates Omega (against
the controller's rate setpoint [rad/s]). A diverged vehicle (simulate's rule) is counted, not averaged. Beside it
each cell counts the failed flights, by the comparison's rule (scenarios.compare): diverged, never lifted off,
struck the ground, or a position RMS in the window above `FAILURE_RMS_M` (10 cm); those that did not diverge stay
in the means, as the paper's bars have them, so a mean is read with its failure count.
"""
from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from offboard.controllers.metrics import FAILURE_RMS_M, flight_failed
from offboard.controllers.registry import LABELS
from scenarios.schema import Scenario, Uncertainty

# the paper's four bar-graph quantities: label, simulate metric prefix, unit
QUANTITIES = (("P", "pos", "m"), ("V", "vel", "m/s"), ("omega", "att", "deg"), ("Omega", "rate", "rad/s"))
CONTROLLER_LABELS = LABELS      # the registry's labels of the shipped controllers; a plugin is shown by its name


@dataclass(frozen=True)
class Grid:
    """What a sweep runs; `windows_s` are in trajectory time, the last one is the bar graph's."""

    controllers: tuple[str, ...]
    levels: tuple[float, ...]
    disturbance: tuple[str, ...]          # "off" | "on" (the scenario's [disturbance])
    seeds: tuple[int, ...]
    windows_s: tuple[tuple[float, float], ...]
    scenario: Scenario

    @property
    def cases(self) -> list[tuple[float, str, int]]:
        return [(lv, d, sd) for lv in self.levels for d in self.disturbance for sd in self.seeds]

    @property
    def bar_window(self) -> tuple[float, float]:
        return self.windows_s[-1]


def grid_from_scenario(s: Scenario, *, controllers=None, levels=None, disturbance=None, seeds: int | None = None,
                       duration_s: float | None = None) -> Grid:
    """The sweep of a kind = "sweep" scenario, with command-line overrides. The bar window spans all windows."""
    sw = s.sweep
    if duration_s is not None:
        s = dataclasses.replace(s, duration_s=duration_s)
    windows = [w for w in sw.windows_s if w[1] <= s.duration_s + 1e-9] or [(0.0, s.duration_s)]
    span = (min(w[0] for w in windows), max(w[1] for w in windows))
    if span not in windows:
        windows.append(span)
    n = sw.seeds if seeds is None else seeds
    return Grid(controllers=tuple(controllers or sw.controllers), levels=tuple(levels or sw.levels),
                disturbance=tuple(disturbance or sw.disturbance), seeds=tuple(range(s.seed, s.seed + n)),
                windows_s=tuple(windows), scenario=s)


# --- in-process -------------------------------------------------------------------------------------------------
def _offset_s(s: Scenario) -> float:
    """Trajectory time 0 in simulate's time: after the take-off when the vehicles start on the ground."""
    if s.sweep.start != "ground":
        return 0.0
    from offboard.trajectories.segments import WithTakeoff
    from offboard.trajectories.spec import from_spec
    return WithTakeoff(from_spec(s.trajectory)).takeoff_duration_s


# Vehicle-seconds of flight per task: ~1-2 s of work for the batch kernel (~1.5 ms per vehicle-second of the
# adaptive MRISE at N = 30, loaded machine; docs/scaling.md). A function of the grid only, never of the number of
# workers, so that every engine (--jobs 1, a local or an external cluster) runs the same batches.
TASK_VEHICLE_S = 900.0


@dataclass(frozen=True)
class Chunk:
    """One engine task: `cases` of one controller through one simulate() batch."""

    grid: Grid
    controller: str
    cases: tuple[tuple[float, str, int], ...]
    sensor_seed: int              # spawned from the scenario's seed per chunk (SeedSequence), see chunks()


def chunks(grid: Grid) -> list[Chunk]:
    """The sweep's tasks: each controller's cases in grid order, cut every TASK_VEHICLE_S vehicle-seconds.
    A vehicle's true parameters come from its case seed (the same vehicle for every controller and disturbance
    setting, and in the MAVLink sweep); the simulated sensors' noise stream of a chunk from
    SeedSequence(scenario seed).spawn(...), one child per chunk index, so no result depends on the workers."""
    per = max(1, int(TASK_VEHICLE_S // max(grid.scenario.duration_s, 1.0)))
    cases = grid.cases
    starts = range(0, len(cases), per)
    seeds = [int(ss.generate_state(1)[0]) for ss in np.random.SeedSequence(grid.scenario.seed).spawn(len(starts))]
    return [Chunk(grid, c, tuple(cases[k:k + per]), seed) for c in grid.controllers
            for k, seed in zip(starts, seeds)]


def warm_kernels() -> None:
    """Load every controller's and the plant's numba kernels once (engine.warm: once per worker)."""
    from offboard.controllers.registry import make_controller
    from offboard.sim.simulate import KERNEL_MODULES, simulate
    from offboard.trajectories.spec import from_spec
    from sitl_plant.vehicle import jit
    from sitl_plant.vehicle.params import load_vehicle
    nominal = load_vehicle("os4")
    controllers = [make_controller(name, nominal) for name in CONTROLLER_LABELS]
    modules = (*{jit.module_of(c): None for c in controllers}, *KERNEL_MODULES)
    with jit.compiling("the sweep's", modules):       # a cold numba cache says so on stderr (docs/performance.md)
        for controller in controllers:
            simulate(controller, from_spec("hover:z=1"), true_params=nominal, duration_s=0.01, record_every=0,
                     signals_every=0)


def run_chunk(chunk: Chunk) -> list[dict]:
    """One simulate() batch: a row per case with its metrics per window (an engine task)."""
    from offboard.controllers.registry import make_controller
    from offboard.sim.simulate import simulate
    from offboard.trajectories.spec import from_spec
    from sitl_plant.disturbances import Disturbance
    from sitl_plant.uncertainty import sample_uncertainty

    grid, controller, cases = chunk.grid, chunk.controller, chunk.cases
    s = grid.scenario
    nominal = s.nominal_params()
    dist_on = s.disturbance_model()
    params = [sample_uncertainty(nominal, level, 1, seed)[0][0] for level, _, seed in cases]
    dists = [dist_on if d == "on" else Disturbance() for _, d, _ in cases]
    ctrl = make_controller(controller, nominal, s.sweep.gains.get(controller))
    offset = _offset_s(s)
    windows = [(a + offset, b + offset) for a, b in grid.windows_s]
    res = simulate(ctrl, from_spec(s.trajectory), true_params=params, duration_s=s.duration_s + offset,
                   disturbance=dists, start=s.sweep.start, windows=windows, seed=chunk.sensor_seed, record_every=0,
                   signals_every=0)
    labels = list(res.metrics)[:-1]           # window labels in order, then "run"
    rows = []
    for i, (level, d, seed) in enumerate(cases):
        row = {"controller": controller, "level": level, "disturbance": d, "seed": seed,
               "diverged": bool(res.diverged[i]), "t_diverged_s": float(res.t_diverged[i]) - offset,
               "never_lifted": bool(res.never_lifted[i]), "t_ground_s": float(res.t_ground_contact[i]) - offset}
        for w, label in zip(grid.windows_s, labels):
            for q, prefix, unit in QUANTITIES:
                row[(w, q)] = float(res.metrics[label][f"{prefix}_rms_{unit}"][i])
        row["saturated_s"] = float(res.metrics["run"]["saturated_s"][i])
        rows.append(row)
    return rows


def in_grid_order(grid: Grid, rows: list[dict]) -> list[dict]:
    rank = {(c, case): i for i, (c, case) in enumerate((c, case) for c in grid.controllers for case in grid.cases)}
    return sorted(rows, key=lambda r: rank[(r["controller"], (r["level"], r["disturbance"], r["seed"]))])


def run_in_process(grid: Grid, engine, on_rows: Callable[[list[dict], int, int], None] | None = None) -> list[dict]:
    """Every case of every controller, chunks spread by `engine` (scenarios.engine.Engine); rows in grid order.
    `on_rows(rows so far, chunks done, chunks)` after each chunk (tables written as results arrive)."""
    tasks = chunks(grid)
    engine.warm(warm_kernels)
    rows: list[dict] = []
    for done, (i, part) in enumerate(engine.map(run_chunk, tasks, key="sweep-chunk"), start=1):
        if not isinstance(part, list):        # engine.Failed: a worker died under it twice
            raise RuntimeError(f"sweep: chunk {i} ({tasks[i].controller}, {len(tasks[i].cases)} vehicles) "
                               f"failed: {part.reason}")
        rows = in_grid_order(grid, rows + part)
        if on_rows is not None:
            on_rows(rows, done, len(tasks))
    return rows


# --- over MAVLink -----------------------------------------------------------------------------------------------
MAVLINK_TRAJECTORY = "helix:z=2"    # a flight starts on the ground: the paper's helix lifted 2 m


def mavlink_scenarios(grid: Grid) -> list[Scenario]:
    """One flight scenario per (controller, case): the sweep's vehicle, disturbance and windows, no criteria but
    that the flight ends (any app outcome), the paper's helix lifted to fly from the ground."""
    from scenarios.schema import APP_OUTCOMES, Criteria, ErrorCriterion
    s = grid.scenario
    traj = MAVLINK_TRAJECTORY if s.trajectory.strip() == "helix" else s.trajectory
    errors = tuple(ErrorCriterion(signal=sig, stat="rms", window_s=w, max=1e9)   # a window to measure, no bound
                   for w in grid.windows_s for sig in ("position", "velocity", "attitude", "rates"))
    out = []
    for c in grid.controllers:
        for level, d, seed in grid.cases:
            name = f"{c}_{round(level * 100):02d}pct_{d}_s{seed}"
            out.append(dataclasses.replace(
                s, name=name, kind="flight", seed=seed, trajectory=traj, controller=c, gains=s.sweep.gains.get(c),
                uncertainty=Uncertainty(level=level, seed=seed), disturbance=s.disturbance if d == "on" else {},
                criteria=Criteria(errors=errors, app_exit=APP_OUTCOMES), sweep=None))
    return out


def rows_from_flights(grid: Grid, results: list[dict]) -> list[dict]:
    """Sweep rows from the runner's results (their error criteria carry the measured RMS values)."""
    rows = []
    by_name = {r["scenario"]: r for r in results}
    for s in mavlink_scenarios(grid):
        r = by_name[s.name]
        flight = r.get("flight") or {}
        level, seed = s.uncertainty.level, s.seed
        row = {"controller": s.controller, "level": level, "disturbance": "on" if s.disturbance else "off",
               "seed": seed, "diverged": bool(flight.get("diverged")),
               "t_diverged_s": flight.get("diverged_at_s") if flight.get("diverged") else math.nan,
               "never_lifted": False, "t_ground_s": math.nan}      # over MAVLink the app's outcome judges the ground
        windows = {tuple(w["window_s"]): w["metrics"] for w in flight.get("windows", [])}
        for w in grid.windows_s:
            for q, prefix, unit in QUANTITIES:
                value = windows.get(tuple(w), {}).get(f"{prefix}_rms_{unit}")
                row[(w, q)] = math.nan if value is None else float(value)
        row["saturated_s"] = math.nan
        rows.append(row)
    return rows


# --- aggregation -------------------------------------------------------------------------------------------------
def aggregate(grid: Grid, rows: list[dict]) -> list[dict]:
    """One record per (controller, level, disturbance, window): vehicles, how many diverged before the window's
    end (and their median divergence time), how many failed (`failed`), and per quantity the mean, std, min and
    max of the RMS error across the seeds still flying at the window's end (NaN if none)."""
    out = []
    for c in grid.controllers:
        for level in grid.levels:
            for d in grid.disturbance:
                cell = [r for r in rows if r["controller"] == c and r["level"] == level and r["disturbance"] == d]
                for w in grid.windows_s:
                    ok = [r for r in cell if not (r["diverged"] and r["t_diverged_s"] <= w[1])]
                    t_div = [r["t_diverged_s"] for r in cell if r not in ok]
                    rec = {"controller": c, "level": level, "disturbance": d, "window_s": w, "n": len(cell),
                           "diverged": len(cell) - len(ok), "failed": sum(failed(r, w) for r in cell),
                           "t_diverged_median_s": float(np.median(t_div)) if t_div else math.nan}
                    for q, _, _ in QUANTITIES:
                        v = np.array([r[(w, q)] for r in ok], dtype=float)
                        v = v[np.isfinite(v)]
                        stats = (v.mean(), v.std(), v.min(), v.max()) if v.size else (math.nan,) * 4
                        rec.update(dict(zip((f"{q}_mean", f"{q}_std", f"{q}_min", f"{q}_max"), stats)))
                    out.append(rec)
    return out


def failed(row: dict, w: tuple[float, float]) -> bool:
    """The flight of `row` failed by the end of window `w` (trajectory time): the comparison's rule
    (`offboard.controllers.metrics.flight_failed`: diverged, never lifted off or struck the ground, or
    position RMS above FAILURE_RMS_M or not a number) on what had happened by then."""
    return flight_failed(row["diverged"] and row["t_diverged_s"] <= w[1],
                         row["never_lifted"] or row["t_ground_s"] <= w[1], row[(w, "P")])


def run_sweep(grid: Grid, engine, *, mavlink_runner=None, on_rows=None) -> tuple[list[dict], list[dict], float]:
    """(per-vehicle rows, aggregated cells, wall seconds). `mavlink_runner(scenarios) -> results` flies them."""
    t0 = time.monotonic()
    if mavlink_runner is None:
        rows = run_in_process(grid, engine, on_rows)
    else:
        rows = rows_from_flights(grid, mavlink_runner(mavlink_scenarios(grid)))
    return rows, aggregate(grid, rows), time.monotonic() - t0


def amplitude_of(grid: Grid) -> str:
    """The disturbance of the "on" setting in words, for titles."""
    table = grid.scenario.disturbance
    terms = [e for entries in table.values() for e in (entries if isinstance(entries, list) else [entries])]
    if len(terms) == 1 and terms[0].get("kind") == "paper_sinusoid":
        e = terms[0]
        return f"d1 = {e.get('amplitude_n', 0.5):g} [sin t, cos t, sin t] N from {e.get('t0_s', 15.0):g} s"
    return f"{len(terms)} disturbance term(s), see the scenario file"


def seeds_text(grid: Grid) -> str:
    return f"{len(grid.seeds)} seeds ({grid.seeds[0]}..{grid.seeds[-1]})"

