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
    return "n/a" if not math.isfinite(x) else f"{100 * x:.3g}"


def cell_text(c: dict) -> str:
    """`mean [low, high] cm`, plus the diverged count; "all diverged" when none flew."""
    div = f" ({c['diverged']}/{c['n']} diverged)" if c["diverged"] else ""
    if not math.isfinite(c["mean_m"]):
        return f"all {c['n']} diverged"
    ci = f" [{_cm(c['ci_low_m'])}, {_cm(c['ci_high_m'])}]" if math.isfinite(c["ci_low_m"]) else ""
    return f"{_cm(c['mean_m'])}{ci}{div}"


def _labels(comp) -> dict[str, str]:
    return {r.key: r.label for r in comp.grid.rows}


def cell_table(comp, keys, setting: str) -> list[str]:
    g = comp.grid
    get = {(c["row"], c["level"], c["setting"]): c for c in comp.cells}
    lines = ["| row | " + " | ".join(f"{100 * lv:g} %" for lv in g.levels) + " |",
             "|---|" + "---|" * len(g.levels)]
    for k in keys:
        lines.append(f"| {_labels(comp)[k]} | " + " | ".join(cell_text(get[(k, lv, setting)]) for lv in g.levels)
                     + " |")
    return lines


def tests_table(comp) -> list[str]:
    lab = _labels(comp)
    lines = ["| adaptive vs frozen | uncertainty | disturbance | pairs | adaptive - frozen [cm] (95 % CI) | "
             "relative | one-sided p |", "|---|---|---|---|---|---|---|"]
    for t in comp.tests:
        ci = f"{100 * t['mean_diff']:+.3f} [{100 * t['ci_low']:+.3f}, {100 * t['ci_high']:+.3f}]" \
            if math.isfinite(t["ci_low"]) else "n/a"
        rel = f"{100 * t['rel_diff']:+.1f} %" if math.isfinite(t["rel_diff"]) else "n/a"
        p = f"{t['p_less']:.2g}" if math.isfinite(t["p_less"]) else "n/a"
        excl = f" ({t['excluded']} excluded: diverged)" if t["excluded"] else ""
        lines.append(f"| {lab[t['adaptive']]} vs {lab[t['frozen']]} | {100 * t['level']:g} % | {t['setting']} | "
                     f"{t['n']}{excl} | {ci} | {rel} | {p} |")
    return lines


def pair_summary(comp, a: str, b: str) -> str | None:
    """One sentence per pair from its tests: significant cells in each direction and the range of the effect."""
    tests = [t for t in comp.tests if t["adaptive"] == a and t["frozen"] == b and math.isfinite(t["rel_diff"])]
    if not tests:
        return None
    better = sum(t["p_less"] < 0.05 for t in tests)
    worse = sum(t["p_less"] > 0.95 for t in tests)
    rel = [100 * t["rel_diff"] for t in tests]
    lab = _labels(comp)
    return (f"{lab[a]} against {lab[b]}: significantly smaller error (one-sided p < 0.05) in {better} of "
            f"{len(tests)} cells, significantly larger in {worse}; the difference in mean position RMS ranges from "
            f"{min(rel):+.1f} % to {max(rel):+.1f} % (median {float(np.median(rel)):+.1f} %).")


def row_ratio(comp, a: str, b: str) -> str | None:
    """"a / b" mean-RMS ratio range over the cells where both flew."""
    get = {(c["row"], c["level"], c["setting"]): c for c in comp.cells}
    keys = {r.key for r in comp.grid.rows}
    if not {a, b} <= keys:
        return None
    ratios = [get[(a, lv, s)]["mean_m"] / get[(b, lv, s)]["mean_m"] for lv in comp.grid.levels
              for s in comp.grid.settings]
    ratios = [r for r in ratios if math.isfinite(r)]
    if not ratios:
        return None
    lab = _labels(comp)
    return f"{lab[a]} / {lab[b]}: mean-RMS ratio {min(ratios):.2f}-{max(ratios):.2f} over the cells where both flew."


def findings(comp) -> list[str]:
    from scenarios.compare import PAIRS
    out = [s for a, b in PAIRS if (s := pair_summary(comp, a, b))]
    for a, b in (("px4_tuned", "mrise_tuned"), ("px4_tuned", "amrise_tuned"), ("se3i_tuned", "amrise_tuned"),
                 ("se3_tuned", "amrise_tuned"), ("px4", "px4_tuned"), ("indi_tuned", "se3i_tuned")):
        if s := row_ratio(comp, a, b):
            out.append(s)
    diverged = sorted({c["row"] for c in comp.cells if c["diverged"]})
    lab = _labels(comp)
    for k in diverged:
        n = sum(c["diverged"] for c in comp.cells if c["row"] == k)
        tot = sum(c["n"] for c in comp.cells if c["row"] == k)
        out.append(f"{lab[k]}: {n} of {tot} flights diverged (counted, not averaged).")
    return [f"- {s}" for s in out]


def provenance_lines(comp) -> list[str]:
    """The tuned gain files' provenance comments (budget, final objective, wall time)."""
    out = []
    for r in comp.grid.rows:
        if r.tuned and Path(r.gains).is_file():
            meta = dict(m.groups() for m in re.finditer(r"^# (\w+): (.*)$", Path(r.gains).read_text(), re.M))
            out.append(f"| {r.label} | `{Path(r.gains).relative_to(ROOT) if Path(r.gains).is_relative_to(ROOT) else r.gains}` "
                       f"| {meta.get('budget_trials', '?')} | {meta.get('feasible_trials', 'not recorded')} | {_cm(float(meta.get('start_objective_m', 'nan')))} | "
                       f"{_cm(float(meta.get('final_objective_m', 'nan')))} | {meta.get('wall_s', '?')} |")
    if not out:
        return []
    return ["| row | gain file | trials | feasible trials (flown) | start objective [cm] | tuned objective [cm] | "
            "tuning wall [s] |", "|---|---|---|---|---|---|---|", *out]


def markdown_body(comp, heading: str = "##") -> list[str]:
    from offboard.sim.protocol import get_protocol
    from scenarios.compare import TRAJECTORY, isolation_rows
    g = comp.grid
    main = [r.key for r in g.rows if not r.key.startswith("iso_")]
    iso = [r.key for r in isolation_rows() if r.key in {x.key for x in g.rows}]
    lines = [f"Command: `{comp.command}`; wall time {comp.wall_s:.0f} s{comp.meta.get('load', '')}.", "",
             f"Protocol **{g.protocol}** ({get_protocol(g.protocol).description}); trajectory `{TRAJECTORY}` "
             f"for {g.duration_s:g} s after the take-off; {g.vehicles} evaluation vehicles per cell (seeds "
             f"{g.seeds[0]}-{g.seeds[-1]}, the same vehicles in every row); the cell is the mean position RMS over "
             f"{g.window_s[0]:g}-{g.window_s[1]:g} s of the flights that did not diverge, with its 95 % "
             "t-interval in brackets [cm]; diverged flights are counted beside it.", ""]
    for s in g.settings:
        lines += [f"{heading} Position RMS [cm], {SETTING_TEXT[s]}", "", *cell_table(comp, main, s), ""]
    if iso:
        lines += [f"{heading} Adaptation isolated (shipped gains, lambda1(0) and alpha_F varied)", ""]
        for s in g.settings:
            lines += [f"{SETTING_TEXT[s][0].upper()}{SETTING_TEXT[s][1:]}:", "", *cell_table(comp, iso, s), ""]
    if comp.tests:
        lines += [f"{heading} Paired t-tests, adaptive against frozen MRISE (same vehicles, same noise)", "",
                  "Negative differences: adaptive better. One-sided p of H0 \"adaptive is not better\".", "",
                  *tests_table(comp), ""]
    prov = provenance_lines(comp)
    if prov:
        lines += [f"{heading} Tuned gain files", "", *prov, ""]
    lines += [f"{heading} What the numbers say (generated from the tables above)", "", *findings(comp), ""]
    return lines


def readme_table(comp) -> list[str]:
    """The README's compact table: the main rows, 0.5 N step disturbance (or the first setting)."""
    g = comp.grid
    s = "step" if "step" in g.settings else g.settings[0]
    main = [r.key for r in g.rows if not r.key.startswith("iso_")]
    out = [f"Mean position RMS [cm] with 95 % t-interval, {SETTING_TEXT[s]}, protocol **{g.protocol}**, "
           f"{g.vehicles} vehicles per cell (`{comp.command}`; every cell, setting and the paired tests in "
           "[docs/paper-comparison.md](docs/paper-comparison.md)):", "", *cell_table(comp, main, s), ""]
    return out + [line[2:] for line in findings(comp)[:2]] + [""]


def figure(comp, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    g = comp.grid
    main = [r.key for r in g.rows if not r.key.startswith("iso_")]
    get = {(c["row"], c["level"], c["setting"]): c for c in comp.cells}
    fig, axes = plt.subplots(1, len(g.settings), figsize=(4.4 * len(g.settings), 3.8), squeeze=False, sharey=True)
    x = np.array([100 * lv for lv in g.levels])
    for ax, s in zip(axes[0], g.settings):
        for k, key in enumerate(main):
            cs = [get[(key, lv, s)] for lv in g.levels]
            m = np.array([100 * c["mean_m"] for c in cs])
            lo = np.array([100 * c["ci_low_m"] for c in cs])
            hi = np.array([100 * c["ci_high_m"] for c in cs])
            style = "-" if key.endswith("_tuned") else "--"
            ax.errorbar(x + 0.3 * (k - len(main) / 2), m, yerr=[np.nan_to_num(m - lo), np.nan_to_num(hi - m)],
                        fmt="o" + style, ms=3, capsize=2, label=_labels(comp)[key], color=f"C{k % 10}")
            for xi, c in zip(x, cs):
                if c["diverged"]:
                    ax.annotate(f"{c['diverged']}/{c['n']} div.", (xi, 0.02), xycoords=("data", "axes fraction"),
                                fontsize=6, color=f"C{k % 10}", rotation=90)
        ax.set_yscale("log")
        ax.set_title(SETTING_TEXT[s], fontsize=9)
        ax.set_xlabel("uncertainty [%]")
        ax.grid(alpha=0.3, which="both")
    axes[0][0].set_ylabel("position RMS [cm]")
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=3, fontsize=7, frameon=False)
    fig.suptitle(f"Mean position RMS {g.window_s[0]:g}-{g.window_s[1]:g} s with 95 % t-intervals, {g.vehicles} "
                 f"vehicles per point, protocol {g.protocol} (solid: tuned, dashed: untuned)", fontsize=9)
    fig.tight_layout(rect=(0, 0.16, 1, 1))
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
