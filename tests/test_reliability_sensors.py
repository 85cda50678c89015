"""Sensor faults (issue 9): the plant corrupts ODOMETRY or HIGHRES_IMU on the offboard link (`[[faults.sensor]]`,
sitl_plant/faults.py); the app must refuse the bad samples, hold the last command while its telemetry is stale, land
when it stays bad, and log what it saw.

Unit checks of the estimator's refusals first (no process), then real-time hover flights through the plant with
the fault from plant time FAULT_T0_S (inside the trajectory phase: about 1 s of start-up, 1 s of pre-stream and
3 s of take-off come first). Expected, per fault duration: shorter than the app's hold threshold (100 ms) -> the
flight completes; up to its loss threshold (500 ms) -> it holds, recovers and completes; longer -> it stops
("telemetry lost") and the vehicle lands in PX4's Land mode. In every case: the refusals are counted and logged,
the vehicle ends down and disarmed, and never flew on a bad sample (the position error stays below 1 m).
"""
from __future__ import annotations

import math
import re

import pytest
from reliability_harness import FAST_LAND, in_pairs, start_flight

from mavlink_bridge import messages as mm
from offboard.flight.core.estimator import ACCEL_RANGE_M_S2, Estimator

NAN, INF = math.nan, math.inf
FAULT_T0_S = 8.0               # plant time [s]: the hover's trajectory phase starts at about 5-6 s
FLIGHT = ["--trajectory", "hover:z=1.5", "--duration", "8"]
# Two real-time plant+app pairs at once, not four: four pairs on 2 cores need both cores whole, and with anything
# else running (the rest of the suite's leftovers, a busy CI machine) the plants fell behind real time and 16 of 33
# take-offs tilted past the guard before any fault (session 5). Alone, four pairs passed 33 of 33 (session 6).
WORKERS = 2
RUNS = 2                       # per case: real-time flights, so each run meets the fault at another moment


# --- the estimator alone ------------------------------------------------------------------------------------
def _odometry(t_us: int, p=(0.0, 0.0, -1.0), v=(0.1, 0.0, 0.0), q=(1.0, 0.0, 0.0, 0.0)):
    return mm.odometry(time_usec=t_us, position_ned=p, q_ned_frd=q, velocity_ned=v, rates_frd=(0.01, 0.0, 0.0))


def _imu(t_us: int, acc=(0.1, 0.0, -9.8), gyro=(0.01, 0.0, 0.0)):
    return mm.highres_imu(time_usec=t_us, acc_frd=acc, gyro_frd=gyro)


@pytest.mark.parametrize("bad", [dict(p=(NAN, 0, 0)), dict(v=(0, INF, 0)), dict(q=(NAN, 0, 0, 0)),
                                 dict(q=(0, 0, 0, 0))])
def test_non_finite_odometry_is_refused_counted_and_named(bad):
    est = Estimator(9.81)
    assert est.on_odometry(_odometry(1000), 0.0)
    assert not est.on_odometry(_odometry(2000, **bad), 0.0)
    assert est.stats.non_finite == 1 and est.stats.faults == 1 and "ODOMETRY" in est.last_refusal
    assert est.on_odometry(_odometry(3000, p=(1.0, 0.0, -1.0)), 0.0)         # the next good one goes through


def test_a_frozen_odometry_is_refused_while_moving_but_not_at_rest():
    est = Estimator(9.81)
    assert est.on_odometry(_odometry(1000), 0.0)
    assert not est.on_odometry(_odometry(2000), 0.0) and est.stats.frozen == 1    # moving, same state again
    rest = dict(v=(0.0, 0.0, 0.0))
    assert est.on_odometry(_odometry(3000, **rest), 0.0) and est.on_odometry(_odometry(4000, **rest), 0.0)
    assert est.stats.frozen == 1


@pytest.mark.parametrize("acc, gyro, counter", [((ACCEL_RANGE_M_S2 * 1.01, 0, 0), (0, 0, 0), "out_of_range"),
                                                 ((0, 0, -9.8), (0, 40.0, 0), "out_of_range"),
                                                 ((NAN, 0, 0), (0, 0, 0), "non_finite")])
def test_imu_beyond_full_scale_or_non_finite_is_refused(acc, gyro, counter):
    est = Estimator(9.81)
    assert est.on_highres_imu(_imu(1000), 0.0)
    assert not est.on_highres_imu(_imu(2000, acc=acc, gyro=gyro), 0.0)
    assert getattr(est.stats, counter) == 1 and "HIGHRES_IMU" in est.last_refusal
    assert est.on_highres_imu(_imu(3000, acc=(ACCEL_RANGE_M_S2 * 0.9, 0, 0)), 0.0)    # a big but real reading


def test_a_frozen_imu_is_refused_while_rotating():
    est = Estimator(9.81)
    assert est.on_highres_imu(_imu(1000), 0.0)
    assert not est.on_highres_imu(_imu(2000), 0.0) and est.stats.frozen == 1
    still = dict(gyro=(0.0, 0.0, 0.0), acc=(0.0, 0.0, -9.81))
    assert est.on_highres_imu(_imu(3000, **still), 0.0) and est.on_highres_imu(_imu(4000, **still), 0.0)


# --- the plant's fault injection ----------------------------------------------------------------------------
def test_the_injector_corrupts_only_its_message_inside_its_window():
    from sitl_plant.faults import FaultInjector, faults_from_dict
    faults = faults_from_dict({"sensor": [{"message": "odometry", "kind": "frozen", "t0_s": 1.0, "duration_s": 0.5},
                                          {"message": "highres_imu", "kind": "spike", "t0_s": 1.0, "duration_s": 0.1,
                                           "spike_m_s2": 50.0}]}, "p.toml")
    inj = FaultInjector(faults.sensor)
    xs = []
    for t in (0.9, 1.0, 1.2, 1.5):
        odo, imu = _odometry(round(t * 1e6), p=(t, 0.0, 0.0)), _imu(round(t * 1e6))
        inj.apply(t, odo)
        inj.apply(t, imu)
        xs.append((odo.x, imu.xacc))
    assert [x for x, _ in xs] == [0.9, 1.0, 1.0, 1.5]            # frozen at the first sample of the window
    assert [round(a, 3) for _, a in xs] == [0.1, 50.1, 0.1, 0.1]
    assert inj.injected == [2, 1]


@pytest.mark.parametrize("table, problem", [
    ({"sensor": [{"message": "gps", "kind": "nan", "t0_s": 1, "duration_s": 1}]}, "faults.sensor[0].message"),
    ({"sensor": [{"message": "odometry", "kind": "nan", "t0_s": 1}]}, "faults.sensor[0].duration_s: missing"),
    ({"sensor": [{"message": "odometry", "kind": "spike", "t0_s": 1, "duration_s": 1, "spike_m_s2": 1}]},
     "a spike is an accelerometer fault"),
    ({"motor_effectiveness": [1, 1, 0.7]}, "faults.motor_effectiveness: expected a list of 4"),
    ({"motor_effectiveness": [1, 1, 1, 1.5]}, "faults.motor_effectiveness[3]: must be in [0, 1]"),
    ({"motor_fault_t0_s": -1}, "faults.motor_fault_t0_s"), ({"sensors": []}, "faults.sensors: unknown key")])
def test_bad_fault_tables_are_one_line(table, problem):
    from sitl_plant.faults import FaultError, faults_from_dict
    with pytest.raises(FaultError, match=re.escape(problem)):
        faults_from_dict(table, "plant.toml")


# --- over MAVLink ---------------------------------------------------------------------------------------------
CASES = {   # name: (fault table, expected app outcome: "done" | "lost")
    "odometry-nan-50ms": ({"message": "odometry", "kind": "nan", "duration_s": 0.05}, "done"),
    "odometry-nan-300ms": ({"message": "odometry", "kind": "nan", "duration_s": 0.3}, "done"),
    "odometry-nan-2s": ({"message": "odometry", "kind": "nan", "duration_s": 2.0}, "lost"),
    "odometry-inf-300ms": ({"message": "odometry", "kind": "inf", "duration_s": 0.3}, "done"),
    "odometry-frozen-300ms": ({"message": "odometry", "kind": "frozen", "duration_s": 0.3}, "done"),
    "odometry-frozen-2s": ({"message": "odometry", "kind": "frozen", "duration_s": 2.0}, "lost"),
    "imu-nan-300ms": ({"message": "highres_imu", "kind": "nan", "duration_s": 0.3}, "done"),
    "imu-inf-2s": ({"message": "highres_imu", "kind": "inf", "duration_s": 2.0}, "lost"),
    "imu-frozen-300ms": ({"message": "highres_imu", "kind": "frozen", "duration_s": 0.3}, "done"),
    "accel-spike-1000-20ms": ({"message": "highres_imu", "kind": "spike", "duration_s": 0.02, "spike_m_s2": 1000.0},
                              "done"),
    "accel-spike-50-20ms": ({"message": "highres_imu", "kind": "spike", "duration_s": 0.02, "spike_m_s2": 50.0},
                            "done"),
}


def _fly(workdir, fault: dict) -> dict:
    config = {"params": FAST_LAND, "faults": {"sensor": [{**fault, "t0_s": FAULT_T0_S}]}}
    # Each flight keeps its recording (both sides, merged) in its folder: the post-mortem of a failed run.
    flight = start_flight(workdir, config, [*FLIGHT, "--log", str(workdir / "flight.rrd")], lockstep=False)
    rc, down, prc, stats = flight.fly_to_end()
    return {"rc": rc, "down": down, "prc": prc, "stats": stats, "out": flight.app.out.text,
            "err": flight.app.err.text, "tracking": flight.app.tracking()}


def test_sensor_faults_are_refused_held_or_landed_and_logged(tmp_path, reliability):
    runs = [(name, k) for k in range(RUNS) for name in CASES]
    results = in_pairs(lambda i, cpu: _fly(tmp_path / f"{runs[i][0]}-{runs[i][1]}", CASES[runs[i][0]][0]),
                       len(runs), WORKERS)
    failed = {}
    for (name, k), r in sorted(zip(runs, results), key=lambda item: list(CASES).index(item[0][0])):
        fault, expected = CASES[name]
        injected = sum(f["injected"] for f in r["stats"].get("faults", {}).get("sensor", []))
        refused_kind = fault["kind"] != "spike" or fault["spike_m_s2"] > ACCEL_RANGE_M_S2
        logged = "refused" in r["out"] if refused_kind else True
        outcome = "done" if r["rc"] == 0 else "lost" if r["rc"] == 5 else f"exit {r['rc']}"
        rms, worst = r["tracking"]
        ok = (outcome == expected and r["down"] and r["prc"] == 0 and injected > 0 and logged
              and not worst >= 1.0 and "Traceback" not in r["out"] + r["err"])
        reason = r["err"].strip().removeprefix("offboard: error: ")[:100]
        misses = re.search(r"(\d+) deadline misses", r["out"])
        note = (f"{outcome} (expected {expected}), {injected} samples corrupted, max error "
                + (f"{worst:.3f} m" if math.isfinite(worst) else "- (trajectory not reached)")
                + f", logged {logged}, {misses[1] if misses else '?'} deadline misses"
                + (f": {reason}" if reason else ""))
        case = f"sensors/{name}"
        reliability.case(case, family="sensor faults", title=f"{fault['message']} {fault['kind']} for "
                                                             f"{fault['duration_s'] * 1e3:g} ms (hover, real time)",
                         expectation={"done": "refused and logged, held; the flight completes",
                                      "lost": "refused and logged; the app lands (telemetry lost), vehicle down"}[
                                          expected], figure="position RMS", unit="m")
        reliability.run(case, ok, rms if math.isfinite(rms) else None, note)
        if not ok:
            failed[f"{name}/run {k}"] = (note, r["out"][-1200:])
    assert not failed, failed
