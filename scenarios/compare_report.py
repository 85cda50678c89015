"""What `scenarios compare` writes: CSVs, compare.md, compare.json, the figure, and (with --docs) the generated
sections of docs/paper-comparison.md and the README's "Measured results" (between their BEGIN / END markers, so
no number in them is copied by hand)."""
from __future__ import annotations

import io
import math
import re
from pathlib import Path

import numpy as np

from scenarios.files import write_atomic, write_json

ROOT = Path(__file__).resolve().parents[1]
BEGIN, END = "<!-- BEGIN scenarios compare -->", "<!-- END scenarios compare -->"
FIGURE = "paper-comparison-realistic.png"   # docs/img/paper-comparison.png stays the idealised sweep's bar graph
SETTING_TEXT = {"off": "no disturbance", "step": "0.5 N, step onset at 15 s", "ramp": "0.5 N, ramped on over 2 s"}


def _cm(x: float) -> str:
    if x == math.inf:
        return "inf"
    return "n/a" if not math.isfinite(x) else f"{100 * x:.3g}"


def _pct(x: float) -> str:
    return f"{100 * x:.0f} %"


def cell_text(c: dict) -> str:
    """`median [low, high] cm`, then the failures `k/n failed [Wilson interval]` (a failure: diverged, grounded or
    RMS above FAILURE_M, counted as +inf in the median); "all n failed" when every flight did. Every bound printed is
    a measured RMS or a proportion in [0, 1]: none is negative."""
    n, k = c["n"], c["failures"]
    if n and k == n:
        return f"all {n} failed"
    ci = (f" [{_cm(c['median_ci_low_m'])}, {_cm(c['median_ci_high_m'])}]"
          if math.isfinite(c["median_ci_low_m"]) else "")
    fail = f"; {k}/{n} failed [{_pct(c['failure_ci_low'])}, {_pct(c['failure_ci_high'])}]" if k else ""
    return f"{_cm(c['median_m'])}{ci}{fail}"


def _labels(comp) -> dict[str, str]:
    return {r.key: r.label for r in comp.grid.rows}


def identical_rows(comp) -> dict[str, str]:
    """{row: the earlier row it equals flight for flight} (e.g. a tuned file equal to the shipped gains)."""
    rms: dict[str, list] = {}
    for f in comp.flights:
        rms.setdefault(f["row"], []).append((f["level"], f["setting"], f["seed"], f["pos_rms_m"], f["diverged"]))
    out, seen = {}, []
    for r in comp.grid.rows:
        same = next((k for k in seen if rms.get(k) == rms.get(r.key)), None)
        if same is not None:
            out[r.key] = same
        else:
            seen.append(r.key)
    return out


def cell_table(comp, keys, setting: str) -> list[str]:
    g = comp.grid
    get = {(c["row"], c["level"], c["setting"]): c for c in comp.cells}
    same = identical_rows(comp)
    lab = _labels(comp)
    lines = ["| row | " + " | ".join(f"{100 * lv:g} %" for lv in g.levels) + " |",
             "|---|" + "---|" * len(g.levels)]
    for k in keys:
        if k in same:
            lines.append(f"| {lab[k]} | identical to \"{lab[same[k]]}\" in every flight |" + " |" * (len(g.levels) - 1))
            continue
        lines.append(f"| {lab[k]} | " + " | ".join(cell_text(get[(k, lv, setting)]) for lv in g.levels) + " |")
    return lines


def mean_table(comp, keys, setting: str) -> list[str]:
    """Mean [t-interval] only where no flight of the cell failed ("-" elsewhere)."""
    g = comp.grid
    get = {(c["row"], c["level"], c["setting"]): c for c in comp.cells}

    def text(c):
        if c["failures"] or not math.isfinite(c["mean_m"]):
            return "-"
        ci = f" [{_cm(c['ci_low_m'])}, {_cm(c['ci_high_m'])}]" if math.isfinite(c["ci_low_m"]) else ""
        return f"{_cm(c['mean_m'])}{ci}"
    lab = _labels(comp)
    same = identical_rows(comp)
    return ["| row | " + " | ".join(f"{100 * lv:g} %" for lv in g.levels) + " |",
            "|---|" + "---|" * len(g.levels),
            *(f"| {lab[k]} | " + " | ".join(text(get[(k, lv, setting)]) for lv in g.levels) + " |"
              for k in keys if k not in same)]


def _p(x: float) -> str:
    return f"{x:.2g}" if math.isfinite(x) else "n/a"


def tests_table(comp) -> list[str]:
    lab = _labels(comp)
    lines = ["| A vs B | uncertainty | disturbance | pairs | failures A / B (only A, only B) | McNemar p | "
             "median A - B [cm] | relative (medians) | Wilcoxon one-sided p (A smaller) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for t in comp.tests:
        if t["identical"]:
            lines.append(f"| {lab[t['adaptive']]} vs {lab[t['frozen']]} | {100 * t['level']:g} % | {t['setting']} | "
                         f"{t['n']} | identical flights | - | 0 | - | - |")
            continue
        rel = f"{100 * t['rel_diff']:+.1f} %" if math.isfinite(t["rel_diff"]) else "n/a"
        md = t["median_diff"]
        md_text = f"{100 * md:+.3f}" if math.isfinite(md) else ("+inf" if md == math.inf else
                                                                  "-inf" if md == -math.inf else "n/a")
        lines.append(f"| {lab[t['adaptive']]} vs {lab[t['frozen']]} | {100 * t['level']:g} % | {t['setting']} | "
                     f"{t['n']} | {t['failures_a']} / {t['failures_b']} ({t['only_a_failed']}, "
                     f"{t['only_b_failed']}) | {_p(t['mcnemar_p'])} | {md_text} | {rel} | {_p(t['p_less'])} |")
    return lines


def pair_summary(comp, a: str, b: str) -> str | None:
    """One sentence per pair: failures, significant Wilcoxon cells each way, the range of the median effect."""
    tests = [t for t in comp.tests if t["adaptive"] == a and t["frozen"] == b]
    if not tests:
        return None
    lab = _labels(comp)
    if all(t["identical"] for t in tests):
        return f"{lab[a]} and {lab[b]} flew identical flights in every cell."
    better = sum(t["p_less"] < 0.05 for t in tests)
    worse = sum(t["p_less"] > 0.95 for t in tests)
    fa, fb = sum(t["failures_a"] for t in tests), sum(t["failures_b"] for t in tests)
    mc = sum(t["mcnemar_p"] < 0.05 for t in tests)
    rel = [100 * t["rel_diff"] for t in tests if math.isfinite(t["rel_diff"])]
    span = (f"; the median RMS differs by {min(rel):+.1f} % to {max(rel):+.1f} % "
            f"(median {float(np.median(rel)):+.1f} %) "
            "over the cells where both medians are finite") if rel else ""
    return (f"{lab[a]} against {lab[b]}: failures {fa} against {fb} of {sum(t['n'] for t in tests)} flights each "
            f"(McNemar p < 0.05 in {mc} of {len(tests)} cells); Wilcoxon signed-rank: A significantly smaller "
            f"(one-sided p < 0.05) in {better} cells, significantly larger in {worse}{span}.")


def row_ratio(comp, a: str, b: str) -> str | None:
    """"a / b" median-RMS ratio range over the cells where both medians are finite."""
    get = {(c["row"], c["level"], c["setting"]): c for c in comp.cells}
    keys = {r.key for r in comp.grid.rows}
    if not {a, b} <= keys:
        return None
    ratios = [get[(a, lv, s)]["median_m"] / get[(b, lv, s)]["median_m"] for lv in comp.grid.levels
              for s in comp.grid.settings]
    ratios = [r for r in ratios if math.isfinite(r)]
    if not ratios:
        return None
    lab = _labels(comp)
    return (f"{lab[a]} / {lab[b]}: median-RMS ratio {min(ratios):.2f}-{max(ratios):.2f} over the cells where both "
            "are finite.")


def condition2_lines(comp) -> list[str]:
    """Where each MRISE row's alpha_F, alpha_tau violate Condition 2 (gaincon3) at the levels flown (item 8)."""
    from offboard.controllers.registry import make_controller
    from offboard.controllers.gain_checks import uncertainty_bounds
    from sitl_plant.vehicle.params import load_vehicle
    out = []
    for r in comp.grid.rows:
        if r.controller not in ("amrise", "mrise") or r.key.endswith("_atcap"):
            continue
        try:
            g = make_controller(r.controller, load_vehicle("os4"), r.gains, **dict(r.overrides)).gains
        except (ValueError, OSError):
            continue
        bad = []
        for lv in comp.grid.levels:
            d1, d2 = uncertainty_bounds(lv)
            if g.alpha_f < d1 or g.alpha_tau < d2:
                bad.append(f"{100 * lv:g} % (needs alpha_F >= {d1:.3g}, alpha_tau >= {d2:.3g})")
        if bad:
            out.append(f"{r.label}: alpha_F = {g.alpha_f:.3g}, alpha_tau = {g.alpha_tau:.3g} violate Condition 2 at "
                       + ", ".join(bad) + ": the paper's guarantee does not cover those columns.")
    return out


def adaptation_lines(comp) -> list[str]:
    """lambda-hat at the end of the flights of each adaptive row: the share of axes at the cap."""
    out = []
    lab = _labels(comp)
    for r in comp.grid.rows:
        cs = [c for c in comp.cells if c["row"] == r.key and math.isfinite(c.get("lambda2_at_cap", math.nan))]
        if not cs or r.controller != "amrise":
            continue
        l1 = float(np.mean([c["lambda1_at_cap"] for c in cs]))
        l2 = float(np.mean([c["lambda2_at_cap"] for c in cs]))
        out.append(f"{lab[r.key]}: at the end of its flights lambda-hat-1 is at its cap on {_pct(l1)} of the axes, "
                   f"lambda-hat-2 on {_pct(l2)}.")
    return out


def findings(comp) -> list[str]:
    from scenarios.compare import FAILURE_M, PAIRS
    keys = {r.key for r in comp.grid.rows}
    out = [s for a, b in PAIRS if {a, b} <= keys and (s := pair_summary(comp, a, b))]
    for a, b in (("px4_tuned", "mrise_tuned"), ("px4_tuned", "amrise_tuned"), ("se3i_tuned", "amrise_tuned"),
                 ("se3_tuned", "amrise_tuned"), ("px4", "px4_tuned"), ("indi_tuned", "se3i_tuned")):
        if s := row_ratio(comp, a, b):
            out.append(s)
    lab = _labels(comp)
    for r in comp.grid.rows:
        n = sum(c["failures"] for c in comp.cells if c["row"] == r.key)
        if n:
            tot = sum(c["n"] for c in comp.cells if c["row"] == r.key)
            d = sum(c["diverged"] for c in comp.cells if c["row"] == r.key)
            g = sum(f["grounded"] and not f["diverged"] for f in comp.flights if f["row"] == r.key)
            ground = f"{g} never lifted off or struck the ground, " if g else ""
            out.append(f"{lab[r.key]}: {n} of {tot} flights failed ({d} diverged, {ground}{n - d - g} above "
                       f"{100 * FAILURE_M:g} cm RMS).")
    out += adaptation_lines(comp) + condition2_lines(comp)
    return [f"- {s}" for s in out]


def provenance_lines(comp) -> list[str]:
    """The tuned gain files' provenance comments (budget, objectives, gate, wall time)."""
    out = []
    for r in comp.grid.rows:
        if r.tuned and not r.key.endswith("_atcap") and Path(r.gains).is_file():
            meta = dict(m.groups() for m in re.finditer(r"^# (\w+): (.*)$", Path(r.gains).read_text(), re.M))
            path = Path(r.gains).relative_to(ROOT) if Path(r.gains).is_relative_to(ROOT) else r.gains
            out.append(f"| {r.label} | `{path}` | {meta.get('budget_trials', '?')} | "
                       f"{meta.get('points_refused_by_the_gate', 'not recorded')} | "
                       f"{_cm(float(meta.get('start_objective_m', 'nan')))} | "
                       f"{_cm(float(meta.get('final_objective_m', 'nan')))} | "
                       f"{_cm(float(meta.get('start_objective_10pct_m', 'nan')))} | "
                       f"{_cm(float(meta.get('final_objective_10pct_m', 'nan')))} | "
                       f"{meta.get('checked_lag_range_ms', '-')} | {meta.get('wall_s', '?')} |")
    if not out:
        return []
    return ["| row | gain file | trials flown | points refused by the gate | start objective [cm] | tuned objective "
            "[cm] | start, +-10 % part [cm] | tuned, +-10 % part [cm] | lag range checked [ms] | tuning wall [s] |",
            "|---|---|---|---|---|---|---|---|---|---|", *out]


def _vehicles_text(g) -> str:
    seeds = [f"{100 * lv:g} %: {g.seeds_at(lv)[0]}-{g.seeds_at(lv)[-1]}" for lv in g.levels]
    return "; ".join(seeds)


def markdown_body(comp, heading: str = "##") -> list[str]:
    from offboard.sim.protocol import get_protocol
    from scenarios.compare import FAILURE_M, TRAJECTORY, isolation_rows
    g = comp.grid
    iso_keys = {r.key for r in isolation_rows()}
    main = [r.key for r in g.rows if not r.key.startswith("iso_")]
    iso = [r.key for r in g.rows if r.key.startswith("iso_")]
    lines = [f"Command: `{comp.command}`; wall time {comp.wall_s:.0f} s{comp.meta.get('load', '')}.", "",
             f"Protocol **{g.protocol}** ({get_protocol(g.protocol).description}); trajectory `{TRAJECTORY}` "
             f"for {g.duration_s:g} s after the take-off; {g.vehicles} evaluation vehicles per cell, independent "
             f"draws at each level (seeds {_vehicles_text(g)}; the same vehicles in every row and disturbance "
             f"setting of a level). A flight **failed** if it diverged, never lifted off or struck the ground, "
             f"or its position RMS over "
             f"{g.window_s[0]:g}-{g.window_s[1]:g} s exceeds {100 * FAILURE_M:g} cm. Each cell: the median position "
             "RMS over all its flights (failures counted as +inf) with its order-statistic 95 % interval [cm], "
             "then the failures k/n with their Wilson 95 % interval. Means only where no flight failed (below).",
             ""]
    del iso_keys
    for s in g.settings:
        lines += [f"{heading} Position RMS [cm], {SETTING_TEXT[s]}", "", *cell_table(comp, main, s), ""]
    lines += [f"{heading} Mean position RMS [cm] with 95 % t-interval, where no flight failed", ""]
    for s in g.settings:
        lines += [f"{SETTING_TEXT[s][0].upper()}{SETTING_TEXT[s][1:]}:", "", *mean_table(comp, main, s), ""]
    if iso:
        lines += [f"{heading} Adaptation isolated (shipped gains, lambda1(0) and alpha_F varied)", ""]
        for s in g.settings:
            lines += [f"{SETTING_TEXT[s][0].upper()}{SETTING_TEXT[s][1:]}:", "", *cell_table(comp, iso, s), ""]
    if comp.tests:
        lines += [f"{heading} Paired tests (same vehicles, same noise, every flight)", "",
                  "McNemar (exact, two-sided) on the failures; Wilcoxon signed-rank (exact, failures +inf) on the RMS, "
                  "one-sided p of \"A is smaller\". Negative differences: A better.", "",
                  *tests_table(comp), ""]
    prov = provenance_lines(comp)
    if prov:
        lines += [f"{heading} Tuned gain files", "", *prov, ""]
    lines += [f"{heading} What the numbers say (generated from the tables above)", "", *findings(comp), ""]
    return lines


def readme_table(comp) -> list[str]:
    """The README's compact table: the main rows, 0.5 N step disturbance (or the first setting)."""
    from scenarios.compare import FAILURE_M
    g = comp.grid
    s = "step" if "step" in g.settings else g.settings[0]
    main = [r.key for r in g.rows if not r.key.startswith("iso_")]
    out = [f"Median position RMS [cm] with its 95 % order-statistic interval, and the failed flights (diverged, "
           f"grounded or above {100 * FAILURE_M:g} cm RMS) with their Wilson 95 % interval; {SETTING_TEXT[s]}, protocol "
           f"**{g.protocol}**, {g.vehicles} independent vehicles per cell (`{comp.command}`; every cell, setting, "
           "the means and the paired tests in [docs/paper-comparison.md](docs/paper-comparison.md)):", "",
           *cell_table(comp, main, s), ""]
    return out + [line[2:] for line in findings(comp)[:2]] + [""]


def figure(comp, path: Path) -> None:
    """Medians with their order-statistic intervals on a log axis (bounds are measured RMS values, never <= 0),
    a cell with failures marked (an open marker at the top with k/n; a cell whose median is a failure drawn only
    as that mark); rows identical to an earlier one drawn once (their label names both)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker
    from scenarios.compare import FAILURE_M
    g = comp.grid
    same = identical_rows(comp)
    lab = _labels(comp)
    main = [r.key for r in g.rows if not r.key.startswith("iso_") and r.key not in same]
    merged = {k: " = ".join([lab[k], *(lab[x] for x, y in same.items() if y == k)]) for k in main}
    get = {(c["row"], c["level"], c["setting"]): c for c in comp.cells}
    width = max(11.0, 4.6 * len(g.settings))
    fig, axes = plt.subplots(1, len(g.settings), figsize=(width, 4.2 + 0.16 * len(main)), squeeze=False,
                             sharey=True)
    x = np.array([100 * lv for lv in g.levels])
    for ax, s in zip(axes[0], g.settings):
        for k, key in enumerate(main):
            cs = [get[(key, lv, s)] for lv in g.levels]
            xs = x + 0.35 * (k - len(main) / 2)
            med = np.array([100 * c["median_m"] for c in cs])
            lo = np.array([100 * c["median_ci_low_m"] for c in cs])
            hi = np.array([100 * c["median_ci_high_m"] for c in cs])
            finite = np.isfinite(med)
            lo = np.where(np.isfinite(lo), lo, med)
            hi_f = np.where(np.isfinite(hi), hi, np.nan)
            # one colour per row: the 10 default colours up to 10 rows; beyond, tab20's ten dark hues first, then
            # their light twins (so that no two of the first ten rows share a hue); circles and solid lines mark
            # the tuned rows, squares and dashes the untuned ones
            colour = f"C{k}" if len(main) <= 10 else plt.get_cmap("tab20")((2 * k) % 20 + (k // 10) % 2)
            tuned = key.endswith("_tuned") or "_tuned_" in key
            ax.plot(xs[finite], med[finite], ("o-" if tuned else "s--"), ms=3, color=colour, label=merged[key])
            for xi, m, l, h in zip(xs[finite], med[finite], lo[finite], hi_f[finite]):
                if np.isfinite(h):
                    ax.plot([xi, xi], [l, h], color=colour, lw=0.8)
                else:
                    ax.annotate("", (xi, 1.0), xycoords=("data", "axes fraction"), xytext=(xi, m),
                                textcoords="data", arrowprops=dict(arrowstyle="->", color=colour, lw=0.8))
            for xi, c in zip(xs, cs):
                if c["failures"]:
                    ax.plot([xi], [0.97], marker="x", color=colour, transform=ax.get_xaxis_transform(), ms=5)
                    ax.annotate(f"{c['failures']}/{c['n']}", (xi, 0.93), xycoords=("data", "axes fraction"),
                                fontsize=6, color=colour, rotation=90, ha="center", va="top")
        ax.set_yscale("log")
        ax.axhline(100 * FAILURE_M, color="0.4", ls=":", lw=0.8)        # the failure threshold
        ax.yaxis.set_major_formatter(matplotlib.ticker.FormatStrFormatter("%g"))
        ax.yaxis.set_minor_formatter(matplotlib.ticker.FormatStrFormatter("%g"))
        ax.set_title(SETTING_TEXT[s], fontsize=9)
        ax.set_xlabel("uncertainty [%]")
        ax.grid(alpha=0.3, which="both")
    finite = [100 * c["median_m"] for c in comp.cells if c["row"] in main and math.isfinite(c["median_m"])]
    if finite:                                   # room above the data for the failure marks, the 10 cm line in view
        axes[0][0].set_ylim(0.8 * min(finite), 2.5 * max(max(finite), 100 * FAILURE_M))
    axes[0][0].set_ylabel("median position RMS [cm]")
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=2, fontsize=7, frameon=False)
    fig.suptitle(f"Median position RMS {g.window_s[0]:g}-{g.window_s[1]:g} s with 95 % order-statistic intervals "
                 f"(an arrow: the upper bound is a failure), {g.vehicles} vehicles per point, protocol {g.protocol}\n"
                 "x and k/n at the top: failed flights (diverged, grounded or > 10 cm RMS, the dotted line); solid: tuned, "
                 "dashed: untuned",
                 fontsize=8)
    legend_share = min(0.45, 0.03 * (len(main) + 1) / 2 + 0.06)
    fig.tight_layout(rect=(0, legend_share, 1, 0.93))
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120)
    plt.close(fig)
    write_atomic(path, buf.getvalue())


def _csv(records: list[dict], keys: list[str]) -> str:
    def fmt(v):
        if isinstance(v, bool):
            return str(int(v))
        if isinstance(v, float):
            return "" if not math.isfinite(v) else f"{v:.6g}"
        return str(v)
    return "\n".join([",".join(keys), *(",".join(fmt(r[k]) for k in keys) for r in records)]) + "\n"


def write_outputs(comp, out: Path, png: Path | None = None) -> list[str]:
    from scenarios.files import versions
    comp.meta.setdefault("versions", versions())
    out.mkdir(parents=True, exist_ok=True)
    write_atomic(out / "compare_flights.csv", _csv(comp.flights, list(comp.flights[0]) if comp.flights else []))
    write_atomic(out / "compare.csv", _csv(comp.cells, list(comp.cells[0]) if comp.cells else []))
    write_atomic(out / "compare_tests.csv", _csv(comp.tests, list(comp.tests[0]) if comp.tests else []))
    write_atomic(out / "compare.md", "\n".join(["# scenarios compare", "", *markdown_body(comp)]))
    write_json(out / "compare.json", {"command": comp.command, "wall_s": comp.wall_s, **comp.meta,
                                      "protocol": comp.grid.protocol, "levels": comp.grid.levels,
                                      "settings": comp.grid.settings, "vehicles": comp.grid.vehicles,
                                      "rows": [r.__dict__ for r in comp.grid.rows], "cells": comp.cells,
                                      "tests": comp.tests})
    written = [f"wrote {out}/compare.md, compare.csv, compare_tests.csv, compare_flights.csv, compare.json"]
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return written + ["figure skipped: matplotlib is not installed (pip install 'mrise-offboard[plots]')"]
    for path in [out / "compare.png"] + ([png] if png else []):
        figure(comp, path)
        written.append(f"wrote {path}")
    return written


def replace_between_markers(path: Path, lines: list[str]) -> None:
    """Replace what is between BEGIN and END in `path` (ValueError, one line, if the markers are missing)."""
    text = path.read_text()
    if text.count(BEGIN) != 1 or text.count(END) != 1:
        raise ValueError(f"{path}: expected one {BEGIN} and one {END} marker")
    head, rest = text.split(BEGIN)
    _, tail = rest.split(END)
    write_atomic(path, head + BEGIN + "\n" + "\n".join(lines) + "\n" + END + tail)


def write_docs(comp, root: Path = ROOT) -> list[str]:
    """The generated sections of docs/paper-comparison.md and README.md, and docs/img/FIGURE."""
    replace_between_markers(root / "docs" / "paper-comparison.md", markdown_body(comp, "###"))
    replace_between_markers(root / "README.md", readme_table(comp))
    figure(comp, root / "docs" / "img" / FIGURE)
    return [f"wrote the generated sections of {root / 'docs' / 'paper-comparison.md'} and {root / 'README.md'}, "
            f"and {root / 'docs' / 'img' / FIGURE}"]
