"""`scenarios compare`: the comparison of issue 15, every row flown the same way under one named protocol.

Rows (ROWS): every controller with its tuned gain file (`offboard/controllers/gains/tuned/*.toml`, from `scenarios tune`) and
with its untuned defaults, each labelled; then the adaptation isolation (ISOLATION): adaptive MRISE against frozen
MRISE at the same gains over a small grid of lambda1(0) with alpha_F on and off (the "best fixed lambda" is the
tuned MRISE row).

Cells: uncertainty level x disturbance setting ("off"; "step": the paper's 0.5 N sinusoid switched on at 15 s;
"ramp": the same ramped on over 2 s), `vehicles` evaluation vehicles each (seeds from EVAL_SEED0, disjoint from
the tuner's TRAIN_SEEDS). A vehicle is `sample_uncertainty(nominal, level, 1, seed)`: the same vehicle in every row
and setting. Every flight is the helix lifted 2 m, started on the ground under the protocol (`offboard.sim.protocol`,
default "realistic": PX4 SITL IMU noise and bias walk, one control period of delay, take-off), DURATION_S of
trajectory time after the take-off, position RMS over WINDOW_S (trajectory time).

Statistics (scenarios.stats): per cell the mean position RMS of the flights that did not diverge with its 95 %
t-interval, and the diverged count (never averaged in); per (level, setting) a paired t-test of adaptive against
frozen MRISE on the same vehicles and the same sensor-noise streams (a chunk's noise seed depends only on the
chunk's index, and every row is cut into the same chunks), over the pairs where neither diverged.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

TUNED_DIR = Path(__file__).resolve().parents[1] / "offboard" / "controllers" / "gains" / "tuned"
LEVELS = (0.0, 0.1, 0.2, 0.3)
SETTINGS = ("off", "step", "ramp")
VEHICLES = 30
EVAL_SEED0 = 1                       # evaluation seeds EVAL_SEED0.. (< 1000; the tuner trains on 1001-1008)
TRAJECTORY = "helix:z=2"
DURATION_S = 30.0                    # trajectory time after the take-off [s]
WINDOW_S = (5.0, 30.0)               # RMS window, trajectory time [s]
DISTURBANCE_N, DISTURBANCE_T0_S, RAMP_S = 0.5, 15.0, 2.0
CHUNK_VEHICLES = 120                 # vehicles per simulate batch (a function of the grid only, never the workers)
NOISE_SEED = 15                      # SeedSequence root of the chunks' sensor-noise seeds


@dataclass(frozen=True)
class Row:
    key: str                         # short, for files and the command line
    label: str
    controller: str
    gains: str | None = None         # gain file path or shipped name; None: the controller's own
    overrides: tuple[tuple[str, float], ...] = ()
    tuned: bool = False


def _tuned(controller: str) -> str:
    return str(TUNED_DIR / f"{controller}.toml")


ROWS = (Row("amrise_tuned", "adaptive MRISE, tuned", "amrise", _tuned("amrise"), tuned=True),
        Row("mrise_tuned", "MRISE (best fixed lambda), tuned", "mrise", _tuned("mrise"), tuned=True),
        Row("px4_tuned", "PX4 cascade, tuned", "px4", _tuned("px4"), tuned=True),
        Row("se3_tuned", "SE(3), tuned", "se3", _tuned("se3"), tuned=True),
        Row("se3i_tuned", "SE(3)+I, tuned", "se3i", _tuned("se3i"), tuned=True),
        Row("indi_tuned", "INDI, tuned", "indi", _tuned("indi"), tuned=True),
        Row("amrise", "adaptive MRISE, shipped gains (hand-tuned)", "amrise"),
        Row("mrise", "MRISE, shipped gains (hand-tuned)", "mrise"),
        Row("px4", "PX4 defaults, untuned", "px4"),
        Row("se3", "SE(3), Lee et al. bandwidths (untuned)", "se3"),
        Row("indi", "INDI, hand-set gains (untuned)", "indi"),
        Row("paper", "adaptive MRISE, paper gains", "amrise", "amrise_paper"))
# Rows on request (--rows): SE(3)+I's shipped gains.
EXTRA_ROWS = (Row("se3i", "SE(3)+I, shipped gains (untuned)", "se3i"),)
# Adaptation isolation on the shipped gains, (lambda1(0), alpha_F): low / shipped lambda1(0), alpha_F off / shipped
# (the shipped pair itself is the amrise / mrise rows); the adaptive arm with beta1 = 1 (the shipped 0.1 barely
# moves lambda-hat-1: issue 15), the frozen arm the same gains with adapt = false.
ISO_GRID = ((0.1, 0.0), (0.1, 0.25), (1.0, 0.0))
ISO_BETA1 = 1.0


def isolation_rows() -> tuple[Row, ...]:
    out = []
    for lam, af in ISO_GRID:
        tag, what = f"l{lam:g}_af{af:g}", f"lambda1(0) = {lam:g}, alpha_F = {af:g}"
        out += [Row(f"iso_adapt_{tag}", f"adaptive, {what}, beta1 = {ISO_BETA1:g}", "amrise", None,
                    (("alpha_f", af), ("beta1", ISO_BETA1), ("lambda1_0", lam))),
                Row(f"iso_frozen_{tag}", f"frozen, {what}", "mrise", None, (("alpha_f", af), ("lambda1_0", lam)))]
    return tuple(out)


# the paired tests: (adaptive row, frozen row)
PAIRS = (("amrise_tuned", "mrise_tuned"), ("amrise", "mrise"),
         *((f"iso_adapt_l{lam:g}_af{af:g}", f"iso_frozen_l{lam:g}_af{af:g}") for lam, af in ISO_GRID))


@dataclass(frozen=True)
class Grid:
    rows: tuple[Row, ...]
    levels: tuple[float, ...] = LEVELS
    settings: tuple[str, ...] = SETTINGS
    vehicles: int = VEHICLES
    protocol: str = "realistic"
    duration_s: float = DURATION_S
    window_s: tuple[float, float] = WINDOW_S

    @property
    def seeds(self) -> tuple[int, ...]:
        return tuple(range(EVAL_SEED0, EVAL_SEED0 + self.vehicles))

    @property
    def cases(self) -> list[tuple[float, str, int]]:
        return [(lv, s, sd) for lv in self.levels for s in self.settings for sd in self.seeds]


@dataclass(frozen=True)
class Chunk:
    grid: Grid
    row: Row
    cases: tuple[tuple[float, str, int], ...]
    noise_seed: int


def chunks(grid: Grid) -> list[Chunk]:
    """Every row cut into the same chunks of CHUNK_VEHICLES cases; chunk k's noise seed is the same in every row
    (paired rows see the same noise on the same vehicle)."""
    cases = grid.cases
    starts = range(0, len(cases), CHUNK_VEHICLES)
    seeds = [int(ss.generate_state(1)[0]) for ss in np.random.SeedSequence(NOISE_SEED).spawn(len(starts))]
    return [Chunk(grid, row, tuple(cases[k:k + CHUNK_VEHICLES]), seed) for row in grid.rows
            for k, seed in zip(starts, seeds)]


def disturbance_for(setting: str, offset_s: float):
    from sitl_plant.disturbances import Disturbance, paper_sinusoid
    if setting == "off":
        return Disturbance()
    return paper_sinusoid(DISTURBANCE_N, DISTURBANCE_T0_S + offset_s, RAMP_S if setting == "ramp" else 0.0)


def run_chunk(chunk: Chunk) -> list[dict]:
    """One simulate() batch: a flight record per case (an engine task)."""
    from offboard.controllers.registry import make_controller
    from offboard.sim.protocol import get_protocol
    from offboard.sim.simulate import simulate
    from offboard.trajectories.spec import from_spec
    from sitl_plant.uncertainty import sample_uncertainty
    from sitl_plant.vehicle.params import load_vehicle

    grid, row = chunk.grid, chunk.row
    proto = get_protocol(grid.protocol)
    nominal = load_vehicle("os4")
    traj = from_spec(TRAJECTORY)
    off = proto.offset_s(traj)
    params = [sample_uncertainty(nominal, lv, 1, sd)[0][0] for lv, _, sd in chunk.cases]
    ctrl = make_controller(row.controller, nominal, row.gains, **dict(row.overrides))
    res = simulate(ctrl, traj, true_params=params, duration_s=grid.duration_s + off, sensors=proto.sensors,
                   start=proto.start, disturbance=[disturbance_for(s, off) for _, s, _ in chunk.cases],
                   windows=((grid.window_s[0] + off, grid.window_s[1] + off),), seed=chunk.noise_seed,
                   record_every=0, signals_every=0)
    pos = next(iter(res.metrics.values()))["pos_rms_m"]
    return [{"row": row.key, "level": lv, "setting": s, "seed": sd, "diverged": bool(res.diverged[i]),
             "t_diverged_s": float(res.t_diverged[i]) - off, "pos_rms_m": float(pos[i]),
             "saturated_s": float(res.metrics["run"]["saturated_s"][i])}
            for i, (lv, s, sd) in enumerate(chunk.cases)]


def warm_kernels() -> None:
    from scenarios.sweep import warm_kernels as warm
    warm()


def run_flights(grid: Grid, engine, progress=None) -> list[dict]:
    """Every chunk on `engine`; the flights in (row, case) order."""
    tasks = chunks(grid)
    engine.warm(warm_kernels)
    flights: list[dict] = []
    for done, (i, part) in enumerate(engine.map(run_chunk, tasks, key="compare-chunk"), start=1):
        if not isinstance(part, list):
            raise RuntimeError(f"compare: chunk {i} ({tasks[i].row.key}) failed: {part.reason}")
        flights += part
        if progress is not None:
            progress(f"[{done}/{len(tasks)}] chunks")
    order = {r.key: k for k, r in enumerate(grid.rows)}
    case = {c: k for k, c in enumerate(grid.cases)}
    return sorted(flights, key=lambda f: (order[f["row"]], case[(f["level"], f["setting"], f["seed"])]))


# --- statistics -----------------------------------------------------------------------------------------------
def _flew(f: dict) -> bool:
    return not f["diverged"] and math.isfinite(f["pos_rms_m"])


def cells(grid: Grid, flights: list[dict]) -> list[dict]:
    """Per (row, level, setting): n, diverged, mean position RMS of the rest with its 95 % t-interval."""
    from scenarios.stats import mean_ci
    out = []
    for row in grid.rows:
        for lv in grid.levels:
            for s in grid.settings:
                cell = [f for f in flights if f["row"] == row.key and f["level"] == lv and f["setting"] == s]
                ok = [f["pos_rms_m"] for f in cell if _flew(f)]
                mean, low, high = mean_ci(ok)
                out.append({"row": row.key, "level": lv, "setting": s, "n": len(cell),
                            "diverged": len(cell) - len(ok), "mean_m": mean, "ci_low_m": low, "ci_high_m": high})
    return out


def paired_tests(grid: Grid, flights: list[dict]) -> list[dict]:
    """Per pair in PAIRS (both rows in the grid) and (level, setting): the paired t-test adaptive - frozen."""
    from scenarios.stats import paired_t
    keys = {r.key for r in grid.rows}
    by = {(f["row"], f["level"], f["setting"], f["seed"]): f for f in flights}
    out = []
    for a, b in PAIRS:
        if not {a, b} <= keys:
            continue
        for lv in grid.levels:
            for s in grid.settings:
                pairs = [(by[(a, lv, s, sd)], by[(b, lv, s, sd)]) for sd in grid.seeds]
                both = [(fa["pos_rms_m"], fb["pos_rms_m"]) for fa, fb in pairs if _flew(fa) and _flew(fb)]
                test = paired_t([x for x, _ in both], [y for _, y in both])
                mean_b = float(np.mean([y for _, y in both])) if both else math.nan
                out.append({"adaptive": a, "frozen": b, "level": lv, "setting": s, "excluded": len(pairs) - len(both),
                            **test, "rel_diff": test["mean_diff"] / mean_b if mean_b else math.nan})
    return out


@dataclass
class Comparison:
    grid: Grid
    flights: list[dict]
    cells: list[dict]
    tests: list[dict]
    wall_s: float
    command: str = ""
    meta: dict = field(default_factory=dict)


def run_comparison(grid: Grid, engine, progress=None, command: str = "") -> Comparison:
    t0 = time.monotonic()
    flights = run_flights(grid, engine, progress)
    return Comparison(grid, flights, cells(grid, flights), paired_tests(grid, flights), time.monotonic() - t0,
                      command)


def select_rows(keys: tuple[str, ...] | None, isolation: bool = True) -> tuple[Row, ...]:
    """The rows named by key (default: ROWS and, with `isolation`, the isolation rows), in the order given."""
    every = {r.key: r for r in (*ROWS, *EXTRA_ROWS, *isolation_rows())}
    if not keys:
        return (*ROWS, *isolation_rows()) if isolation else ROWS
    unknown = [k for k in keys if k not in every]
    if unknown:
        raise ValueError(f"--rows: unknown {', '.join(map(repr, unknown))} (known: {', '.join(every)})")
    return tuple(every[k] for k in keys)


def plugin_rows(specs) -> tuple[Row, ...]:
    """`--controller NAME` (a plugin's MODULE:NAME or entry point, or a shipped name): one extra row each with the
    controller's own gains, labelled by its name (docs/controllers.md)."""
    from offboard.controllers.registry import controller_info
    rows = []
    for spec in specs or ():
        info = controller_info(spec)                  # ControllerError (a ValueError, one line) if it does not resolve
        rows.append(Row(f"plugin_{info.stem}", f"{info.label}, its own gains", spec))
    return tuple(rows)


def missing_gain_files(rows: tuple[Row, ...]) -> list[str]:
    return [f"{r.key}: {r.gains} (run `scenarios tune {r.controller}`)" for r in rows
            if r.tuned and not Path(r.gains).is_file()]


# --- command line (registered by scenarios.cli) -------------------------------------------------------------------
def add_parser(sub, positive_int, float_list, str_list):
    c = sub.add_parser("compare", help="the fair comparison (issue 15): every row, CIs, paired tests")
    c.add_argument("--rows", type=str_list, default=None,
                   help="row keys (default: every row and the adaptation isolation)")
    c.add_argument("--no-isolation", action="store_true", help="without the adaptation-isolation rows")
    c.add_argument("--controller", action="append", default=None, metavar="NAME|MODULE:NAME",
                   help="an extra row: this controller with its own gains (repeatable; docs/controllers.md)")
    c.add_argument("--levels", type=float_list, default=LEVELS, help="uncertainty fractions (default 0,0.1,0.2,0.3)")
    c.add_argument("--settings", type=str_list, default=SETTINGS, help="disturbance settings: off,step,ramp")
    c.add_argument("--vehicles", type=positive_int, default=VEHICLES, help="evaluation vehicles per cell")
    c.add_argument("--duration", type=float, default=DURATION_S, help="trajectory time after the take-off [s]")
    c.add_argument("--protocol", default="realistic", help="offboard.sim.protocol name: realistic (default), idealised")
    c.add_argument("--out", type=Path, default=None, help="output folder (default runs/<timestamp>/compare)")
    c.add_argument("--docs", action="store_true",
                   help="also regenerate docs/paper-comparison.md's and the README's generated sections and "
                        "docs/img/paper-comparison-realistic.png")
    return c


def grid_from_args(args) -> Grid:
    """The grid the options name (ValueError, one line, for a bad option)."""
    from offboard.sim.protocol import get_protocol
    get_protocol(args.protocol)
    bad = [s for s in args.settings if s not in SETTINGS]
    if bad or not args.settings:
        raise ValueError(f"--settings: expected some of {', '.join(SETTINGS)}, got {','.join(args.settings)!r}")
    if not args.levels or any(not 0.0 <= lv < 1.0 for lv in args.levels):
        raise ValueError(f"--levels: expected fractions in [0, 1), got {args.levels!r}")
    if not WINDOW_S[0] < args.duration <= 600.0:
        raise ValueError(f"--duration: expected ({WINDOW_S[0]:g}, 600] s, got {args.duration:g}")
    rows = select_rows(args.rows, not args.no_isolation) + plugin_rows(getattr(args, "controller", None))
    missing = missing_gain_files(rows)
    if missing:
        raise ValueError(f"tuned gain file missing: {missing[0]}")
    return Grid(rows, tuple(args.levels), tuple(args.settings), args.vehicles, args.protocol, args.duration,
                (WINDOW_S[0], min(WINDOW_S[1], args.duration)))
