"""Actuator fault (issue 9): rotor 4 at 70 % effectiveness (thrust and drag torque) from t0, the paper's helix with
10 % uncertainty and its disturbance.

In-process (offboard.sim.simulate, `motor_effectiveness` / `motor_fault_t0_s` of the plant model) for the four
controllers, then one MAVLink flight through the plant's `[faults]` (adaptive MRISE, lockstep). The figure is the
position RMS error from the fault to the end; a controller copes when it does not diverge (the vehicle keeps
92.5 % of its maximum thrust and can hold its attitude: a one-motor loss of 30 % is within the mixer's margin at
hover, MPC_THR_HOVER 0.42).
"""
from __future__ import annotations

import math

import pytest
from reliability_harness import FAST_LAND, start_flight

from offboard.controllers.registry import make_controller
from offboard.sim.simulate import simulate
from offboard.trajectories.spec import from_spec
from sitl_plant import disturbances
from sitl_plant.uncertainty import sample_uncertainty
from sitl_plant.vehicle.params import load_vehicle

EFFECTIVENESS = (1.0, 1.0, 1.0, 0.7)
FAULT_T0_S = 5.0
DURATION_S = 20.0
SEED = 1


@pytest.mark.parametrize("controller", ["amrise", "mrise", "px4", "se3"])
def test_one_motor_at_70_percent_in_process(controller, reliability):
    nominal = load_vehicle("os4")
    true = sample_uncertainty(nominal, 0.1, 1, SEED)[0][0]
    result = simulate(make_controller(controller, nominal), from_spec("helix"), true_params=true,
                      duration_s=DURATION_S, disturbance=disturbances.paper_sinusoid(0.5, 15.0), seed=SEED,
                      windows=((FAULT_T0_S, DURATION_S),), record_every=0, signals_every=0,
                      motor_effectiveness=EFFECTIVENESS, motor_fault_t0_s=FAULT_T0_S)
    window = result.metrics[f"{FAULT_T0_S:g}-{DURATION_S:g} s"]
    rms, worst = float(window["pos_rms_m"][0]), float(window["pos_max_m"][0])
    diverged = bool(result.diverged[0])
    case = f"actuator/in-process/{controller}"
    reliability.case(case, family="actuator fault", title=f"rotor 4 at 70 % from {FAULT_T0_S:g} s, {controller}, "
                                                          f"in-process helix",
                     expectation="keeps flying (no divergence)", figure="position RMS after the fault", unit="m")
    note = (f"diverged at t = {result.t_diverged[0]:.2f} s" if diverged else
            f"max {worst:.3f} m, saturated {float(result.metrics['run']['saturated_s'][0]):.2f} s")
    reliability.run(case, not diverged, rms if math.isfinite(rms) else None, note)
    assert not diverged, note


def test_one_motor_at_70_percent_over_mavlink(tmp_path, reliability):
    case = "actuator/mavlink/amrise"
    reliability.case(case, family="actuator fault", title="rotor 4 at 70 % from plant time 10 s, amrise, lifted "
                                                          "helix over MAVLink (lockstep)",
                     expectation="keeps flying, lands and disarms", figure="position RMS (trajectory phase)",
                     unit="m")
    config = {"seed": SEED, "uncertainty": {"level": 0.1}, "params": FAST_LAND,
              "faults": {"motor_effectiveness": list(EFFECTIVENESS), "motor_fault_t0_s": 10.0}}
    flight = start_flight(tmp_path, config, ["--trajectory", "helix:z=2", "--duration", str(DURATION_S)],
                          lockstep=True)
    rc, down, prc, stats = flight.fly_to_end()
    rms, worst = flight.app.tracking()
    applied = stats.get("faults", {}).get("motor_effectiveness") == list(EFFECTIVENESS)
    ok = rc == 0 and down and prc == 0 and worst < 1.0 and applied and stats["sim_time_s"] > 10.0
    reliability.run(case, ok, rms, f"exit {rc}, max {worst:.3f} m; "
                                   f"{flight.app.err.text.strip()[:100] or 'flight complete'}")
    assert ok, (flight.app.text, stats.get("faults"))
