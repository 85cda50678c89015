"""Human-readable outputs: the summary.md of a flight, the run index, and the sweep's CSV, Markdown and PNG."""
from __future__ import annotations

import io
import math
from pathlib import Path

from scenarios.files import write_atomic, write_json


# --- one flight ----------------------------------------------------------------------------------------------
def _fmt(value) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "n/a"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, (list, tuple)):
        return ", ".join(map(str, value))
    return str(value)


def flight_markdown(result: dict) -> str:
    """The summary.md of one scenario run: verdict, criteria, the flight in a few lines."""
    verdict = "PASS" if result["passed"] else "FAIL"
    flight = result.get("flight") or {}
    lines = [f"# {result['scenario']}: {verdict}", "", result.get("description", ""), "",
             "| criterion | measured | bound | pass |", "|---|---|---|---|"]
    for c in result["criteria"]:
        note = f" ({c['note']})" if c.get("note") else ""
        verdict = "yes" if c["passed"] else "**NO**"
        lines.append(f"| {c['name']} | {_fmt(c['measured'])}{note} | {c['bound']} | {verdict} |")
    lines += ["", f"- app outcome: {flight.get('outcome', 'n/a')}: {flight.get('reason', '')}",
              f"- vehicle: {_fmt(result.get('vehicle', {}).get('final'))}",
              f"- wall time: {result['wall_s']:.1f} s; seed {result['seed']}; clock {result['clock']}",
              f"- versions: {', '.join(f'{k} {v}' for k, v in result['versions'].items())}", ""]
    return "\n".join(lines)


def write_flight_result(run_dir: Path, result: dict) -> None:
    write_json(run_dir / "result.json", result)
    write_atomic(run_dir / "summary.md", flight_markdown(result))


def run_index_markdown(results: list[dict], pending: list[str]) -> str:
    """runs/<timestamp>/summary.md: one line per finished scenario, then the ones that did not finish."""
    lines = ["# Scenario run", "", "| scenario | verdict | failed criteria | wall s |", "|---|---|---|---|"]
    for r in results:
        failed = "; ".join(c["name"] for c in r["criteria"] if not c["passed"]) or "-"
        lines.append(f"| {r['scenario']} | {'PASS' if r['passed'] else 'FAIL'} | {failed} | {r['wall_s']:.1f} |")
    for name in pending:
        lines.append(f"| {name} | not finished | - | - |")
    return "\n".join(lines) + "\n"




# --- the sweep -----------------------------------------------------------------------------------------------------
def _window_label(w: tuple[float, float]) -> str:
    return f"{w[0]:g}-{w[1]:g}s"


def _vehicle_csv(grid, rows: list[dict]) -> str:
    from scenarios.sweep import QUANTITIES
    head = ["controller", "uncertainty_pct", "disturbance", "seed", "diverged", "t_diverged_s", "never_lifted",
            "t_ground_contact_s", "saturated_s"]
    head += [f"{q}_rms_{unit.replace('/', '_per_')}_{_window_label(w)}" for w in grid.windows_s
             for q, _, unit in QUANTITIES]
    lines = [",".join(head)]
    for r in rows:
        cells = [r["controller"], f"{100 * r['level']:g}", r["disturbance"], str(r["seed"]), str(int(r["diverged"])),
                 _num(r["t_diverged_s"]), str(int(r["never_lifted"])), _num(r["t_ground_s"]), _num(r["saturated_s"])]
        cells += [_num(r[(w, q)]) for w in grid.windows_s for q, _, _ in QUANTITIES]
        lines.append(",".join(cells))
    return "\n".join(lines) + "\n"


def write_vehicle_rows(grid, rows: list[dict], out: Path) -> None:
    """sweep_vehicles.csv of the rows so far (written after every chunk: an interrupted sweep keeps them)."""
    write_atomic(out / "sweep_vehicles.csv", _vehicle_csv(grid, rows))


def _num(x) -> str:
    return "" if x is None or not math.isfinite(x) else f"{x:.6g}"


def _cells_csv(cells: list[dict]) -> str:
    from scenarios.sweep import QUANTITIES
    head = ["controller", "uncertainty_pct", "disturbance", "window_s", "vehicles", "diverged", "t_diverged_median_s",
            "failed"]
    head += [f"{q}_{stat}_{unit.replace('/', '_per_')}" for q, _, unit in QUANTITIES
             for stat in ("mean", "std", "min", "max")]
    lines = [",".join(head)]
    for c in cells:
        row = [c["controller"], f"{100 * c['level']:g}", c["disturbance"], _window_label(c["window_s"]),
               str(c["n"]), str(c["diverged"]), _num(c["t_diverged_median_s"]), str(c["failed"])]
        row += [_num(c[f"{q}_{stat}"]) for q, _, _ in QUANTITIES for stat in ("mean", "std", "min", "max")]
        lines.append(",".join(row))
    return "\n".join(lines) + "\n"


def _cell_text(c: dict, q: str) -> str:
    if not math.isfinite(c[f"{q}_mean"]):
        return "diverged"
    mean, std = c[f"{q}_mean"], c[f"{q}_std"]
    std = std if std > 1e-9 * abs(mean) else 0.0       # identical seeds (0 % uncertainty): rounding, not spread
    return f"{mean:.4g} ± {std:.2g} ({c[f'{q}_min']:.3g}–{c[f'{q}_max']:.3g})"


def _diverged_text(c: dict) -> str:
    if not c["diverged"]:
        return f"0 of {c['n']}"
    return f"{c['diverged']} of {c['n']} (median t = {c['t_diverged_median_s']:.1f} s)"


def _failed_text(c: dict) -> str:
    return f"{c['failed']} of {c['n']}"


def sweep_markdown(grid, cells: list[dict], wall_s: float, command: str, meta: dict) -> str:
    from scenarios.sweep import CONTROLLER_LABELS, FAILURE_RMS_M, QUANTITIES, amplitude_of, seeds_text
    w = grid.bar_window
    s = grid.scenario
    lines = [f"# Sweep {s.name}", "", f"Command: `{command}`", "",
             f"{len(grid.controllers)} controllers x {len(grid.levels)} uncertainty levels x "
             f"{len(grid.disturbance)} disturbance settings x {seeds_text(grid)} = "
             f"{len(grid.controllers) * len(grid.cases)} flights of {s.duration_s:g} s ({meta['how']}), "
             f"trajectory `{s.trajectory}`, vehicle `{Path(s.vehicle).stem}`, start {s.sweep.start}; disturbance "
             f"on: {amplitude_of(grid)}. Wall time {wall_s:.1f} s. Versions: "
             + ", ".join(f"{k} {v}" for k, v in meta["versions"].items()) + ".", "",
             f"## Mean RMS error over {w[0]:g}-{w[1]:g} s (mean ± std across seeds, min–max)", "",
             "P position [m], V velocity [m/s], omega attitude [deg] (angle to the controller's attitude setpoint), "
             "Omega body rates [rad/s] (against its rate setpoint). A vehicle that diverged before the end of the "
             "window is counted (with the median time of divergence, trajectory time), not averaged. Failed: "
             f"diverged, never lifted off, struck the ground, or position RMS above {100 * FAILURE_RMS_M:g} cm in the "
             "window (the comparison's rule); the means keep every vehicle that did not diverge, so read a mean "
             "with its failure count.", ""]
    for d in grid.disturbance:
        lines += [f"### Disturbance {d}", "", "| controller | uncertainty | P [m] | V [m/s] | omega [deg] | "
                  "Omega [rad/s] | diverged | failed |", "|---|---|---|---|---|---|---|---|"]
        for c in cells:
            if c["disturbance"] == d and c["window_s"] == w:
                lines.append(f"| {CONTROLLER_LABELS.get(c['controller'], c['controller'])} | {100 * c['level']:g} % | "
                             + " | ".join(_cell_text(c, q) for q, _, _ in QUANTITIES)
                             + f" | {_diverged_text(c)} | {_failed_text(c)} |")
        lines.append("")
    lines += _ratio_table(grid, cells) + _position_by_window(grid, cells)
    return "\n".join(lines)


def _ratio_table(grid, cells: list[dict]) -> list[str]:
    """The paper's claim in one table: adaptive MRISE's mean error over MRISE's, per quantity."""
    if not {"amrise", "mrise"} <= set(grid.controllers):
        return []
    from scenarios.sweep import QUANTITIES
    w = grid.bar_window
    get = {(c["controller"], c["level"], c["disturbance"]): c for c in cells if c["window_s"] == w}
    lines = [f"## Adaptive MRISE / MRISE, ratio of mean RMS errors over {w[0]:g}-{w[1]:g} s (< 1: adaptive better)",
             "", "| disturbance | uncertainty | P | V | omega | Omega |", "|---|---|---|---|---|---|"]
    for d in grid.disturbance:
        for lv in grid.levels:
            a, m = get[("amrise", lv, d)], get[("mrise", lv, d)]
            ratios = [a[f"{q}_mean"] / m[f"{q}_mean"] if m[f"{q}_mean"] else math.nan for q, _, _ in QUANTITIES]
            lines.append(f"| {d} | {100 * lv:g} % | " + " | ".join(f"{r:.3f}" for r in ratios) + " |")
    return lines + [""]


def _position_by_window(grid, cells: list[dict]) -> list[str]:
    from scenarios.sweep import CONTROLLER_LABELS
    if len(grid.windows_s) < 2:
        return []
    head = " | ".join(f"P {a:g}-{b:g} s [m]" for a, b in grid.windows_s)
    lines = ["## Position RMS per window (mean across seeds)", "",
             f"| controller | uncertainty | disturbance | {head} |", "|---|---|---|" + "---|" * len(grid.windows_s)]
    for c in grid.controllers:
        for lv in grid.levels:
            for d in grid.disturbance:
                vals = [next(x["P_mean"] for x in cells if x["controller"] == c and x["level"] == lv
                             and x["disturbance"] == d and x["window_s"] == w) for w in grid.windows_s]
                lines.append(f"| {CONTROLLER_LABELS.get(c, c)} | {100 * lv:g} % | {d} | "
                             + " | ".join("diverged" if not math.isfinite(v) else f"{v:.4g}" for v in vals) + " |")
    return lines + [""]


def sweep_png(grid, cells: list[dict], path: Path) -> None:
    """The bar graph in the style of the paper's Fig. 6: one panel per quantity, grouped bars per uncertainty
    level, one colour per controller, std across seeds as error bars; a row per disturbance setting."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from scenarios.sweep import CONTROLLER_LABELS, QUANTITIES, amplitude_of
    w = grid.bar_window
    nd, nq, nc = len(grid.disturbance), len(QUANTITIES), len(grid.controllers)
    fig, axes = plt.subplots(nd, nq, figsize=(3.6 * nq, 3.0 * nd), squeeze=False)
    width = 0.8 / nc
    x = list(range(len(grid.levels)))
    colours = plt.get_cmap("tab10").colors
    for i, d in enumerate(grid.disturbance):
        for j, (q, _, unit) in enumerate(QUANTITIES):
            ax = axes[i][j]
            shown = False                    # a finite bar in this panel (else every vehicle diverged)
            for k, c in enumerate(grid.controllers):
                rec = [next(r for r in cells if r["controller"] == c and r["level"] == lv and r["disturbance"] == d
                            and r["window_s"] == w) for lv in grid.levels]
                xs = [xi + (k - (nc - 1) / 2) * width for xi in x]
                means = [r[f"{q}_mean"] if math.isfinite(r[f"{q}_mean"]) else math.nan for r in rec]
                stds = [r[f"{q}_std"] if math.isfinite(r[f"{q}_std"]) else 0.0 for r in rec]
                # log axis: the lower error bar stops at the smallest seed's value, not at mean - std < 0
                low = [max(0.0, m - r[f"{q}_min"]) if math.isfinite(m) else 0.0 for m, r in zip(means, rec)]
                shown = shown or any(m > 0 for m in means if math.isfinite(m))
                ax.bar(xs, means, width, yerr=[low, stds], capsize=2, color=colours[k % 10],
                       label=CONTROLLER_LABELS.get(c, c))
                for xi, r in zip(xs, rec):
                    if r["diverged"]:
                        ax.annotate(f"{r['diverged']}/{r['n']}\ndiv.", (xi, 0.02), xycoords=("data", "axes fraction"),
                                    ha="center", va="bottom", fontsize=6, color="red")
            ax.set_xticks(x, [f"{100 * lv:g} %" for lv in grid.levels])
            symbol = {"P": "P", "V": "V", "omega": r"$\omega$", "Omega": r"$\Omega$"}[q]
            ax.set_title(f"{symbol} [{unit}], disturbance {d}", fontsize=9)
            if shown:                        # the cascade's errors are 30x the others': linear hides them
                ax.set_yscale("log")
            else:
                ax.set_yticks([])
                ax.text(0.5, 0.5, "every vehicle diverged", transform=ax.transAxes, ha="center", fontsize=8)
            ax.tick_params(labelsize=8)
            ax.grid(axis="y", alpha=0.3, which="both")
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=nc, fontsize=8, frameon=False)
    fig.suptitle(f"Mean RMS error over {w[0]:g}-{w[1]:g} s vs uncertainty level, log scale (bars: mean, whiskers: "
                 f"min to mean + std, {len(grid.seeds)} seeds; "
                 f"disturbance on: {amplitude_of(grid)})", fontsize=9)
    fig.tight_layout(rect=(0, 0.05, 1, 1))     # room for the legend below the panels
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=130)
    plt.close(fig)
    write_atomic(path, buf.getvalue())


def write_sweep_outputs(grid, rows: list[dict], cells: list[dict], out: Path, *, wall_s: float, command: str,
                        png: Path | None = None, how: str = "in-process") -> list[str]:
    """sweep.csv, sweep_vehicles.csv, sweep.md, sweep.json and sweep.png (when matplotlib is there) in `out`; the
    lines saying what was written."""
    from scenarios.files import versions
    meta = {"versions": versions(), "how": how}
    write_vehicle_rows(grid, rows, out)
    write_atomic(out / "sweep.csv", _cells_csv(cells))
    write_atomic(out / "sweep.md", sweep_markdown(grid, cells, wall_s, command, meta))
    write_json(out / "sweep.json", {"command": command, "wall_s": wall_s, **meta, "scenario": grid.scenario.to_dict(),
                                    "grid": {"controllers": grid.controllers, "levels": grid.levels,
                                             "disturbance": grid.disturbance, "seeds": grid.seeds,
                                             "windows_s": grid.windows_s},
                                    "cells": [{**c, "window_s": list(c["window_s"])} for c in cells]})
    lines = [f"wrote {out / 'sweep.csv'}, {out / 'sweep_vehicles.csv'}, {out / 'sweep.md'}, {out / 'sweep.json'}"]
    try:
        import matplotlib  # noqa: F401  (the optional extra `plots`)
    except ImportError:
        return lines + ["PNG skipped: matplotlib is not installed (pip install 'mrise-offboard[plots]')"]
    for path in [out / "sweep.png"] + ([png] if png is not None else []):
        path.parent.mkdir(parents=True, exist_ok=True)
        sweep_png(grid, cells, path)
        lines.append(f"wrote {path}")
    return lines
