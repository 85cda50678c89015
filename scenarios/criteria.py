"""Pass criteria of a flight scenario against what was measured: one row per criterion, measured vs bound.

Inputs are the flight record (`scenarios.flight`, the app's side: tracking metrics on its estimate, in trajectory
time) and the ground station's `VehicleWatch` (the vehicle's side: failsafe, landed, disarmed).
"""
from __future__ import annotations

import math

from scenarios.ground_station import VehicleWatch
from scenarios.schema import Criteria, ErrorCriterion


def _row(name: str, measured, bound: str, passed: bool, note: str = "") -> dict:
    return {"name": name, "measured": measured, "bound": bound, "passed": bool(passed), "note": note}


def _window_metrics(flight: dict, window: tuple[float, float]) -> dict:
    for w in flight.get("windows", []):
        if tuple(w["window_s"]) == tuple(window):
            return w["metrics"]
    return {}


def error_row(c: ErrorCriterion, flight: dict) -> dict:
    value = _window_metrics(flight, c.window_s).get(c.metric, math.nan)
    unit = c.metric.rsplit("_", 1)[1]
    reached = value is not None and math.isfinite(value)
    checks, bounds = [], []
    if c.max is not None:
        checks.append(reached and value <= c.max)
        bounds.append(f"<= {c.max:g} {unit}")
    if c.min is not None:
        checks.append(reached and value >= c.min)
        bounds.append(f">= {c.min:g} {unit}")
    note = "" if reached else "window not reached (the flight ended or diverged before its end)"
    return _row(c.label, value if reached else None, " and ".join(bounds), all(checks), note)


def evaluate(criteria: Criteria, flight: dict | None, watch: VehicleWatch, problem: str = "") -> list[dict]:
    """Every criterion of the scenario, in file order; a run that could not fly fails with `problem`."""
    rows = []
    if problem:
        rows.append(_row("run", problem, "completes", False))
    flight = flight or {}
    outcome = flight.get("outcome")
    rows.append(_row("app outcome", outcome, "one of " + ", ".join(criteria.app_exit),
                     outcome in criteria.app_exit, flight.get("reason", "")))
    rows += [error_row(c, flight) for c in criteria.errors]
    if criteria.max_saturation_s is not None:
        sat = _window_metrics(flight, _whole_window(flight)).get("saturated_s")
        ok = sat is not None and math.isfinite(sat) and sat <= criteria.max_saturation_s
        rows.append(_row("mixer saturated [s]", sat, f"<= {criteria.max_saturation_s:g} s", ok))
    if criteria.diverged is not None:
        diverged = bool(flight.get("diverged"))
        at = flight.get("diverged_at_s")
        note = f"at t = {at:.2f} s" if diverged and at is not None else ""
        rows.append(_row("diverged", diverged, str(criteria.diverged).lower(), diverged == criteria.diverged, note))
    if criteria.failsafe is not None:
        rows.append(_row("failsafe triggered", watch.failsafe, str(criteria.failsafe).lower(),
                         watch.failsafe == criteria.failsafe))
    if criteria.land_and_disarm is not None:
        done = watch.landed_and_disarmed
        note = (f"armed {watch.armed}, landed state {watch.landed_state}, altitude {watch.altitude_m:.2f} m"
                if not done else "")
        rows.append(_row("landed and disarmed", done, str(criteria.land_and_disarm).lower(),
                         done == criteria.land_and_disarm, note))
    return rows


def _whole_window(flight: dict) -> tuple[float, float]:
    """The window over the whole trajectory phase: the one starting at 0 and ending last."""
    spans = [tuple(w["window_s"]) for w in flight.get("windows", []) if w["window_s"][0] == 0.0]
    return max(spans, key=lambda w: w[1]) if spans else (0.0, 0.0)
