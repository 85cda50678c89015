"""`scenarios compare`: the comparison of issue 15, every row flown the same way under one named protocol.

Rows (ROWS): every controller with its tuned gain file (`offboard/controllers/gains/tuned/*.toml`, from
`scenarios tune`) and with its untuned defaults, each labelled; then the adaptation isolation (ISOLATION): adaptive
MRISE against frozen MRISE at the same gains over a small grid of lambda1(0) with alpha_F on and off. The tuned
MRISE row is the frozen law tuned on its own ("lambda frozen", not "best fixed lambda": the tuned adaptive row's
gains frozen at its caps have been the better fixed-gain MRISE, issue 25).

Beside each adaptive row with finite caps, the same gains frozen at lambda = its caps (`frozen_at_cap`: what the
adaptation adds apart from the projection; issue 25 item 5). Rows are a registry (`register_row`): a new controller
joins the comparison with one call.

Cells: uncertainty level x disturbance setting ("off"; "step": the paper's 0.5 N sinusoid switched on at 15 s;
"ramp": the same ramped on over 2 s), `vehicles` evaluation vehicles each. Vehicle i at level u is
`sample_uncertainty(nominal, u, 1, vehicle_seed(u, i))`, seed round(1000 u) * 1000 + i: independent draws at every
level (issue 25 item 4: the levels no longer share 30 directions scaled), disjoint from the tuner's training seeds
(1001-1008 at 10 %, 3001-3040 at 30 %); the same vehicle in every row and setting of a level. Every flight is the
helix lifted 2 m, started on the ground under the protocol (`offboard.sim.protocol`, default "realistic": PX4 SITL IMU
noise and bias walk, one control period of delay, take-off), DURATION_S of trajectory time after the take-off,
position RMS over WINDOW_S (trajectory time).

Statistics (scenarios.stats) count every flight. A flight FAILED if it diverged, never lifted off or struck the
ground (`grounded`: the MAVLink app's outcome rule, `offboard.sim.simulate.SimResult.grounded`), or its position RMS
exceeds FAILURE_M (10 cm). Per cell: failures k / n with a Wilson 95 % interval; the median position RMS over all
flights (failures as +inf) with its order-statistic 95 % interval; the mean with its t-interval only where no flight
failed.
Per pair of rows (PAIRS) and (level, setting), on the same vehicles and the same sensor-noise streams (a chunk's
noise seed depends only on the chunk's index, and every row is cut into the same chunks): the exact McNemar test
on the failures and the exact Wilcoxon signed-rank test on the RMS (failures +inf), over every pair.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from offboard.controllers.metrics import FAILURE_RMS_M, flight_failed

TUNED_DIR = Path(__file__).resolve().parents[1] / "offboard" / "controllers" / "gains" / "tuned"
LEVELS = (0.0, 0.1, 0.2, 0.3)
SETTINGS = ("off", "step", "ramp")
VEHICLES = 30
EVAL_SEED0 = 1                       # vehicle i of a level: seed round(1000 level) * 1000 + EVAL_SEED0 + i
FAILURE_M = FAILURE_RMS_M            # a flight with position RMS above this (or diverged, or grounded) failed [m]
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


# The row registry, in table order: tuned rows first, then untuned ones (`register_row` adds one; a controller
# that joins the comparison registers its tuned and untuned rows and, for the tuned one, its gain file from
# `scenarios tune`; a plugin row for one run: --controller).
ROWS: list[Row] = []
EXTRA_ROWS: list[Row] = []           # on request only (--rows)


def register_row(row: Row, *, before: str | None = None, extra: bool = False) -> Row:
    """Add `row` to the registry (the default rows, or EXTRA_ROWS), at the end or before the row `before`."""
    target = EXTRA_ROWS if extra else ROWS
    if any(r.key == row.key for r in (*ROWS, *EXTRA_ROWS)):
        raise ValueError(f"compare: row {row.key!r} is registered already")
    keys = [r.key for r in target]
    target.insert(keys.index(before) if before in keys else len(target), row)
    return row


for _row in (Row("amrise_tuned", "adaptive MRISE, tuned", "amrise", _tuned("amrise"), tuned=True),
             Row("mrise_tuned", "MRISE (lambda frozen), tuned", "mrise", _tuned("mrise"), tuned=True),
             Row("px4_tuned", "PX4 cascade, tuned", "px4", _tuned("px4"), tuned=True),
             Row("se3_tuned", "SE(3), tuned", "se3", _tuned("se3"), tuned=True),
             Row("se3i_tuned", "SE(3)+I, tuned", "se3i", _tuned("se3i"), tuned=True),
             Row("indi_tuned", "INDI, tuned", "indi", _tuned("indi"), tuned=True),
             Row("amrise", "adaptive MRISE, shipped gains (hand-tuned)", "amrise"),
             Row("mrise", "MRISE, shipped gains (hand-tuned)", "mrise"),
             Row("px4", "PX4 defaults, untuned", "px4"),
             Row("se3", "SE(3), Lee et al. bandwidths (untuned)", "se3"),
             Row("indi", "INDI, hand-set gains (untuned)", "indi"),
             Row("paper", "adaptive MRISE, paper gains", "amrise", "amrise_paper")):
    register_row(_row)
register_row(Row("se3i", "SE(3)+I, shipped gains (untuned)", "se3i"), extra=True)


def vehicle_seed(level: float, i: int) -> int:
    """The seed of evaluation vehicle i (1-based) at `level`: independent draws per level (module docstring)."""
    if not 1 <= i <= 999:
        raise ValueError(f"compare: vehicle index must be in 1..999, got {i}")
    return int(round(1000 * level)) * 1000 + i


def caps_of(row: Row) -> tuple[float, float] | None:
    """(lambda1_max, lambda2_max) of an adaptive MRISE row's gains, None for other rows or infinite caps."""
    if row.controller != "amrise":
        return None
    from offboard.controllers.registry import make_controller
    from sitl_plant.vehicle.params import load_vehicle
    try:
        g = make_controller("amrise", load_vehicle("os4"), row.gains, **dict(row.overrides)).gains
    except (ValueError, OSError):
        return None
    if not (math.isfinite(g.lambda1_max) and math.isfinite(g.lambda2_max)):
        return None
    return g.lambda1_max, g.lambda2_max


def frozen_at_cap(row: Row) -> Row | None:
    """MRISE with `row`'s gains and lambda frozen at its caps (None where the caps are infinite: the paper's)."""
    caps = caps_of(row)
    if caps is None:
        return None
    over = {**dict(row.overrides), "lambda1_0": caps[0], "lambda2_0": caps[1]}
    return Row(f"{row.key}_atcap", f"{row.label}: frozen at its caps ({caps[0]:.3g}, {caps[1]:.3g})", "mrise",
               row.gains, tuple(sorted(over.items())), row.tuned)


def with_cap_rows(rows) -> tuple[Row, ...]:
    """`rows` with the frozen-at-cap row after each adaptive row that has finite caps."""
    out = []
    for r in rows:
        out.append(r)
        if not r.key.endswith("_atcap") and (f := frozen_at_cap(r)) is not None:
            out.append(f)
    return tuple(out)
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


# the paired tests: (adaptive row, frozen row); each adaptive row also against itself frozen at its caps
_ADAPTIVE = ("amrise_tuned", "amrise", *(f"iso_adapt_l{lam:g}_af{af:g}" for lam, af in ISO_GRID))
PAIRS = (("amrise_tuned", "mrise_tuned"), ("amrise", "mrise"),
         *((f"iso_adapt_l{lam:g}_af{af:g}", f"iso_frozen_l{lam:g}_af{af:g}") for lam, af in ISO_GRID),
         *((k, f"{k}_atcap") for k in _ADAPTIVE))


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
    def index(self) -> tuple[int, ...]:
        """The vehicles' indices 1..vehicles (vehicle_seed turns one into a seed at a level)."""
        return tuple(range(EVAL_SEED0, EVAL_SEED0 + self.vehicles))

    def seeds_at(self, level: float) -> tuple[int, ...]:
        return tuple(vehicle_seed(level, i) for i in self.index)

    @property
    def cases(self) -> list[tuple[float, str, int]]:
        return [(lv, s, sd) for lv in self.levels for s in self.settings for sd in self.seeds_at(lv)]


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
    g = getattr(ctrl, "gains", None)
    res = simulate(ctrl, traj, true_params=params, duration_s=grid.duration_s + off, sensors=proto.sensors,
                   start=proto.start, disturbance=[disturbance_for(s, off) for _, s, _ in chunk.cases],
                   windows=((grid.window_s[0] + off, grid.window_s[1] + off),), seed=chunk.noise_seed,
                   record_every=0, signals_every=0)
    pos = next(iter(res.metrics.values()))["pos_rms_m"]
    lam = ctrl.lambda_hat() if row.controller == "amrise" else None   # at the end of the flight
    out = []
    for i, (lv, s, sd) in enumerate(chunk.cases):
        f = {"row": row.key, "level": lv, "setting": s, "seed": sd, "diverged": bool(res.diverged[i]),
             "t_diverged_s": float(res.t_diverged[i]) - off, "grounded": bool(res.grounded[i]),
             "pos_rms_m": float(pos[i]),
             "saturated_s": float(res.metrics["run"]["saturated_s"][i]),
             "lambda1_end": math.nan, "lambda2_end": math.nan, "lambda1_at_cap": math.nan,
             "lambda2_at_cap": math.nan}
        if lam is not None:
            l1, l2 = lam["lambda_hat_1"][i], lam["lambda_hat_2"][i]
            f.update(lambda1_end=float(l1.max()), lambda2_end=float(l2.max()),
                     lambda1_at_cap=float(np.mean(l1 >= g.lambda1_max * (1 - 1e-9))),
                     lambda2_at_cap=float(np.mean(l2 >= g.lambda2_max * (1 - 1e-9))))
        out.append(f)
    return out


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
def failed(f: dict) -> bool:
    """Diverged, grounded (never lifted off or struck the ground), not finite, or position RMS above FAILURE_M
    (`offboard.controllers.metrics.flight_failed`)."""
    return flight_failed(f["diverged"], f["grounded"], f["pos_rms_m"])


def _rms_or_inf(f: dict) -> float:
    return math.inf if failed(f) else f["pos_rms_m"]


def cells(grid: Grid, flights: list[dict]) -> list[dict]:
    """Per (row, level, setting): n, failures with their Wilson interval, diverged, the median RMS (failures
    +inf) with its order-statistic interval, the mean with its t-interval where no flight failed, and for
    adaptive rows the share of lambda-hat axes at their cap at the end of the flights."""
    from scenarios.stats import mean_ci, median_ci, wilson
    by: dict = {}
    for f in flights:
        by.setdefault((f["row"], f["level"], f["setting"]), []).append(f)
    out = []
    for row in grid.rows:
        for lv in grid.levels:
            for s in grid.settings:
                cell = by.get((row.key, lv, s), [])
                k = sum(failed(f) for f in cell)
                w_lo, w_hi = wilson(k, len(cell))
                med, m_lo, m_hi = median_ci([_rms_or_inf(f) for f in cell])
                mean, low, high = mean_ci([f["pos_rms_m"] for f in cell]) if k == 0 else (math.nan,) * 3
                l2 = [f["lambda2_at_cap"] for f in cell if math.isfinite(f.get("lambda2_at_cap", math.nan))]
                l1 = [f["lambda1_at_cap"] for f in cell if math.isfinite(f.get("lambda1_at_cap", math.nan))]
                out.append({"row": row.key, "level": lv, "setting": s, "n": len(cell), "failures": k,
                            "failure_ci_low": w_lo, "failure_ci_high": w_hi,
                            "diverged": sum(bool(f["diverged"]) for f in cell),
                            "median_m": med, "median_ci_low_m": m_lo, "median_ci_high_m": m_hi,
                            "mean_m": mean, "ci_low_m": max(low, 0.0) if math.isfinite(low) else low,
                            "ci_high_m": high,
                            "lambda1_at_cap": float(np.mean(l1)) if l1 else math.nan,
                            "lambda2_at_cap": float(np.mean(l2)) if l2 else math.nan})
    return out


def paired_tests(grid: Grid, flights: list[dict]) -> list[dict]:
    """Per pair in PAIRS (both rows in the grid) and (level, setting), over every vehicle: McNemar on the failures,
    Wilcoxon signed-rank on the RMS (failures +inf), and the relative difference of the medians."""
    from scenarios.stats import mcnemar, wilcoxon
    keys = {r.key for r in grid.rows}
    by = {(f["row"], f["level"], f["setting"], f["seed"]): f for f in flights}
    out = []
    for a, b in PAIRS:
        if not {a, b} <= keys:
            continue
        for lv in grid.levels:
            for s in grid.settings:
                pairs = [(by[(a, lv, s, sd)], by[(b, lv, s, sd)]) for sd in grid.seeds_at(lv)]
                ra = [_rms_or_inf(fa) for fa, _ in pairs]
                rb = [_rms_or_inf(fb) for _, fb in pairs]
                mc = mcnemar([failed(fa) for fa, _ in pairs], [failed(fb) for _, fb in pairs])
                wx = wilcoxon(ra, rb)
                ma, mb = float(np.median(ra)), float(np.median(rb))
                rel = (ma - mb) / mb if math.isfinite(ma) and math.isfinite(mb) and mb > 0 else math.nan
                out.append({"adaptive": a, "frozen": b, "level": lv, "setting": s, "n": len(pairs),
                            "failures_a": sum(failed(fa) for fa, _ in pairs),
                            "failures_b": sum(failed(fb) for _, fb in pairs),
                            "only_a_failed": mc["only_a"], "only_b_failed": mc["only_b"],
                            "mcnemar_p": mc["p_two_sided"], "wilcoxon_n": wx["n_nonzero"],
                            "median_diff": wx["median_diff"], "p_less": wx["p_less"],
                            "p_two_sided": wx["p_two_sided"], "rel_diff": rel,
                            "identical": all(fa["pos_rms_m"] == fb["pos_rms_m"] for fa, fb in pairs)})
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
    """The rows named by key (default: ROWS and, with `isolation`, the isolation rows, each adaptive row followed
    by its frozen-at-cap row), in the order given."""
    every = {r.key: r for r in with_cap_rows((*ROWS, *EXTRA_ROWS, *isolation_rows()))}
    if not keys:
        return with_cap_rows((*ROWS, *isolation_rows()) if isolation else ROWS)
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
