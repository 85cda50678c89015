"""Controller divergence (issue 9): the app's divergence guard (offboard/flight/core/guard.py) lands a vehicle the controller
has lost, logs it and reports it (exit status 6, "diverged"), instead of flying on with a vehicle on its back.

Unit checks of the guard's three limits, then the shipped case that diverges: the paper's published gains on the
paper's helix (scenarios/paper_gains_as_published.toml, which tips over about 3 s into the take-off), over MAVLink
in lockstep: once with the offboard CLI and the scenario's plant configuration, and once through the scenario
runner, whose expectation is now "diverged".
"""
from __future__ import annotations

import json
import math
import re
import subprocess
import sys

import numpy as np
import pytest
from reliability_harness import FAST_LAND, REPO, start_flight

from offboard.controllers.base import Estimate, Reference
from offboard.flight.core.guard import DivergenceGuard, GuardError, GuardLimits

EXIT_DIVERGED = 6


def _est(p=(0.0, 0.0, 1.0), tilt_deg: float = 0.0) -> Estimate:
    half = math.radians(tilt_deg) / 2
    z = np.zeros((1, 3))
    return Estimate(p_enu=np.array([p], dtype=float), v_enu=z.copy(), a_enu=z.copy(),
                    q_enu_flu=np.array([[math.cos(half), math.sin(half), 0.0, 0.0]]), omega_flu=z.copy(),
                    omega_dot_flu=z.copy())


def _ref(p=(0.0, 0.0, 1.0)) -> Reference:
    z = np.zeros(3)
    return Reference(p_enu=np.array(p, dtype=float), v_enu=z, a_enu=z, jerk_enu=z, snap_enu=z, yaw=0.0,
                     yaw_rate=0.0, yaw_acc=0.0)


def test_the_guard_trips_on_tilt_position_error_and_lambda_hat_and_latches():
    guard = DivergenceGuard(GuardLimits(tilt_max_deg=60.0, position_error_max_m=1.0, lambda_growth_max=5.0))  # 5x: easy numbers
    lam = {"lambda_hat_1": np.array([[1.0, 1.0, 1.0]]), "lambda_hat_2": np.array([[2.0, 2.0, 2.0]])}
    assert guard.check(0.0, _est(tilt_deg=59.0), _ref(), lambda: lam) is None
    assert guard.check(0.1, _est(p=(0.9, 0.0, 1.0)), _ref(), lambda: lam) is None
    reason = guard.check(0.2, _est(tilt_deg=61.0), _ref(), lambda: lam)
    assert reason == "divergence guard: tilt 61 deg > 60 deg at t = 0.20 s"
    assert guard.check(0.3, _est(), _ref(), lambda: lam) == reason           # latched
    guard.reset()
    assert guard.check(0.0, _est(p=(0, 0, 0)), _ref(), lambda: lam) is None      # at rest: the take-off point
    assert guard.check(0.1, _est(p=(1.5, 0, 0.1)), _ref(), lambda: lam) is None  # not lifted off: not checked
    assert "position error 1.50 m > 1 m" in guard.check(0.2, _est(p=(1.5, 0, 1)), _ref(), lambda: lam)
    guard.reset()
    assert guard.check(0.0, _est(), _ref(), lambda: lam) is None             # lambda-hat's start values
    grown = {"lambda_hat_1": np.array([[1.0, 1.0, 1.0]]), "lambda_hat_2": np.array([[2.0, 10.2, 2.0]])}
    for k in range(1, 11):
        reason = guard.check(0.01 * k, _est(), _ref(), lambda: grown)
    assert reason is not None and "lambda_hat_2[1] grew 5.1x" in reason


def test_the_guard_ignores_lambda_for_controllers_without_it_and_nan_trips():
    guard = DivergenceGuard()
    calls = []
    for k in range(30):
        assert guard.check(0.01 * k, _est(), _ref(), lambda: calls.append(k) or {"thrust": np.ones(1)}) is None
    assert calls == [0]                                  # asked once, then never again
    assert "position error nan (not finite)" in DivergenceGuard().check(0.0, _est(p=(math.nan, 0, 0)), _ref(), dict)


@pytest.mark.parametrize("kw", [dict(tilt_max_deg=0), dict(position_error_max_m=-1), dict(lambda_growth_max=1.0),
                                dict(tilt_max_deg=math.nan), dict(position_error_max_m=True)])
def test_bad_limits_are_one_line(kw):
    with pytest.raises(GuardError, match=r"^guard: \w+: must be"):
        GuardLimits(**kw)


# --- the published gains over MAVLink -----------------------------------------------------------------------
def _scenario_plant_config() -> dict:
    """paper_gains_as_published's plant: seed 1, 10 % uncertainty, the paper's d1 from 15 s (trajectory time)."""
    return {"seed": 1, "uncertainty": {"level": 0.1},
            "disturbance": {"d1": [{"kind": "paper_sinusoid", "amplitude_n": 0.5, "t0_s": 15.0}]},
            "params": FAST_LAND}


def test_published_gains_tip_over_and_the_guard_lands_and_reports(tmp_path, reliability):
    case = "divergence/paper-gains-offboard"
    reliability.case(case, family="divergence", title="the paper's published gains on its helix (offboard CLI, "
                                                      "lockstep)",
                     expectation="the guard trips in the take-off, logs it, the vehicle ends down and disarmed, "
                                 "exit 6", figure="guard trip (controller time)", unit="s")
    flight = start_flight(tmp_path, _scenario_plant_config(),
                          ["--gains", "amrise_paper", "--trajectory", "helix:z=2", "--duration", "30"],
                          lockstep=True)
    rc, down, prc, _ = flight.fly_to_end()
    err = flight.app.err.text
    trip = re.search(r"divergence guard: (.+?) at t = ([\d.]+) s", flight.app.out.text)
    ok = (rc == EXIT_DIVERGED and down and prc == 0 and trip is not None and err.count("\n") == 1
          and "divergence guard" in err and "Traceback" not in flight.app.text)
    reliability.run(case, ok, float(trip.group(2)) if trip else None,
                    f"exit {rc}: {err.strip().removeprefix('offboard: error: ')[:120]}")
    assert ok, flight.app.text


def test_the_shipped_scenario_now_expects_the_guard(tmp_path, reliability):
    case = "divergence/paper-gains-scenario"
    reliability.case(case, family="divergence", title="scenario paper_gains_as_published through `scenarios run`",
                     expectation="passes with its new expectation: diverged, app outcome \"diverged\", landed and "
                                 "disarmed", figure="scenario wall time", unit="s")
    res = subprocess.run([sys.executable, "-m", "scenarios.cli", "run", "paper_gains_as_published", "--no-record",
                          "--out", str(tmp_path)], cwd=REPO, capture_output=True, text=True, timeout=300)
    result = json.loads((tmp_path / "paper_gains_as_published" / "result.json").read_text())
    ok = res.returncode == 0 and result["passed"] and result["flight"]["outcome"] == "diverged"
    reliability.run(case, ok, result["wall_s"], f"outcome {result['flight']['outcome']}: "
                                                f"{result['flight']['reason'][:120]}; failed {result['failed']}")
    assert ok, (res.stdout, res.stderr, result["failed"])
