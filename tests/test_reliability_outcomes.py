"""Honest outcomes (issue 17, item 3): a flight that hit the ground or never took off is not "flight complete".

Real processes over real UDP (the plant's `[faults]` and parameters, the app as `offboard --udp`), lockstep where
the case allows it (deterministic): a weak-motor vehicle that sinks onto the ground during the trajectory, one
whose motors make no thrust at all, a normal flight for contrast, and an app started while the plant is still in
a failsafe landing of an earlier flight (real time: the failsafe runs on the plant's own clock).
"""
from __future__ import annotations

import re

from reliability_harness import App, start_flight

from offboard.flight.core.flight_types import EXIT_GROUND, EXIT_OK, EXIT_REFUSED

HOVER = ["--trajectory", "hover:z=2", "--duration", "10"]
TOUCHDOWN = re.compile(r"touchdown: ([\d.]+) m/s descent")
CONTACT = re.compile(r"ground contact at t = ([\d.]+) s \(in the (takeoff|track)\), ([\d.]+) m/s")


def test_a_vehicle_that_sinks_onto_the_ground_is_a_ground_contact(tmp_path, reliability):
    case = "outcome/ground-contact"
    reliability.case(case, family="honest outcomes", title="all four rotors at 30 % from plant time 10 s (cannot "
                                                           "hold a hover), hover at 2 m, lockstep",
                     expectation=f"exit {EXIT_GROUND} with the contact's time and speed", figure="impact speed",
                     unit="m/s")
    config = {"faults": {"motor_effectiveness": [0.3] * 4, "motor_fault_t0_s": 10.0}}
    flight = start_flight(tmp_path, config, HOVER, lockstep=True)
    rc, _, _, _ = flight.fly_to_end()
    m = CONTACT.search(flight.app.err.text)
    speed = float(m.group(3)) if m else None
    ok = rc == EXIT_GROUND and m is not None and speed > 0.5 and "outcome: ground contact" in flight.app.out.text
    reliability.run(case, ok, speed, f"exit {rc}: {flight.app.err.text.strip()[-160:]}")
    assert ok, flight.app.text


def test_a_vehicle_that_never_takes_off_is_not_complete(tmp_path, reliability):
    case = "outcome/never-took-off"
    reliability.case(case, family="honest outcomes", title="rotors without thrust (effectiveness 0), no preflight "
                                                           "auto-disarm, hover at 2 m, lockstep",
                     expectation=f"exit {EXIT_GROUND}: never took off", figure="exit code", unit="")
    config = {"faults": {"motor_effectiveness": [0.0] * 4}, "params": {"COM_DISARM_PRFLT": -1.0}}
    flight = start_flight(tmp_path, config, HOVER, lockstep=True)
    rc, down, _, _ = flight.fly_to_end()
    err = flight.app.err.text
    ok = rc == EXIT_GROUND and "never took off: at most 0.00 m above the start" in err and down
    reliability.run(case, ok, rc, err.strip()[-160:])
    assert ok, flight.app.text


def test_a_normal_flight_is_complete_and_reports_its_touchdown(tmp_path, reliability):
    case = "outcome/normal"
    reliability.case(case, family="honest outcomes", title="hover at 2 m, default plant, lockstep",
                     expectation="exit 0, flight complete, touchdown below the limit", figure="touchdown speed",
                     unit="m/s")
    flight = start_flight(tmp_path, {}, HOVER, lockstep=True)
    rc, down, prc, _ = flight.fly_to_end()
    m = TOUCHDOWN.search(flight.app.out.text)
    speed = float(m.group(1)) if m else None
    ok = rc == EXIT_OK and down and prc == 0 and "flight complete" in flight.app.out.text and m is not None
    reliability.run(case, ok, speed, f"exit {rc}")
    assert ok, flight.app.text
    assert 0.3 < speed < 1.0, speed       # MPC_LAND_SPEED 0.7 m/s, well under offboard.flight.core.outcome's 1.5 m/s


def test_an_app_started_during_a_failsafe_landing_refuses(tmp_path, reliability):
    """Issue 17: an app started while the plant finished an earlier failsafe landing reported "flight complete"
    for a vehicle that sat on the ground. The first app is SIGKILLed in the track; the plant fails safe (offboard
    loss after COM_OF_LOSS_T, then Land from 2 m at 0.7 m/s: seconds) and a second app starts at once."""
    case = "outcome/start-during-failsafe"
    reliability.case(case, family="honest outcomes", title="app started while the plant lands by its failsafe "
                                                           "(real time)",
                     expectation=f"exit {EXIT_REFUSED}: already armed, nothing commanded", figure="exit code",
                     unit="")
    flight = start_flight(tmp_path, {}, ["--trajectory", "hover:z=2", "--duration", "30"], lockstep=False)
    try:
        assert flight.app.out.wait(r"\] track: ") is not None, flight.app.text
        flight.app.kill()
        second = App(flight.plant.app_port, "--trajectory", "hover:z=2", "--duration", "5",
                     peer=flight.plant.port).start()
        rc = second.wait()
        armed_meanwhile = flight.gcs.state.armed or flight.gcs.state.failsafe
        down = flight.gcs.wait(lambda s: s.down_and_disarmed, timeout=90.0)
    finally:
        flight.close()
    err = second.err.text
    ok = rc == EXIT_REFUSED and "the vehicle is already armed" in err and "] take-off:" not in second.out.text
    reliability.run(case, ok, rc, err.strip()[-160:])
    assert ok, second.text
    assert armed_meanwhile, "the plant was not in its failsafe landing: the case did not happen"
    assert down, flight.gcs.state
