"""Process kills (issue 9): the offboard app, then the plant, SIGKILLed at 20 seeded moments each.

- App killed: the plant's offboard-loss failsafe (COM_OF_LOSS_T 1 s, then Land) must bring the vehicle down and
  disarm it in every run, as the ground station on the plant's GCS link sees it.
- Plant killed: the app must stop within 2 s of the kill with one clear `offboard: error: ...` line and a non-zero
  exit status, and its recording (`--log`) must verify (`rerun rrd verify`).

Kill moments: an anchor of the flight (the connection, the switch to OFFBOARD, the start of the trajectory, the
Land command), chosen in turn, plus a seeded delay after its line; so every phase is hit, at varying points.
Lockstep hover flights (a few seconds of wall time each), two at a time, each pair of processes on its own CPU.
"""
from __future__ import annotations

import random
import re
import time

from reliability_harness import FAST_LAND, HANG_S, in_pairs, phase_at, start_flight

RUNS = 20
APP_SEED, PLANT_SEED = 901, 902
FLIGHT = ["--trajectory", "hover:z=1", "--duration", "4"]
# (event line of the app, largest delay after it [s of wall time]): a lockstep flight runs about 10x real time,
# so 4 s of hover is about 0.4 s of wall time and the landing from 1 m at 3 m/s about 0.05 s.
ANCHORS = ((r"vehicle \d+/\d+ on", 0.35), (r"mode OFFBOARD", 0.25), (r"\] track: ", 0.35),
           (r"landing \(AUTO\.LAND\)", 0.04))
APP_EXIT_S = 2.0              # issue 9: the app stops within 2 s of losing the plant
COM_DISARM_LAND_S = 0.5       # the plant disarms this long after landing (PX4 default 2 s): shorter runs


def moments(seed: int) -> list[tuple[str, float]]:
    rng = random.Random(seed)
    return [(ANCHORS[i % len(ANCHORS)][0], rng.uniform(0.0, ANCHORS[i % len(ANCHORS)][1])) for i in range(RUNS)]


def _kill_at(flight, anchor: str, delay: float) -> float | None:
    """Wait for the anchor line, then `delay` more (the fault's moment, not a synchronisation); None if the app
    ended first."""
    seen = flight.app.out.wait(anchor)
    if seen is None:
        return None
    time.sleep(max(0.0, seen[0] + delay - time.monotonic()))
    return time.monotonic()


def test_app_killed_at_20_moments_the_plant_fails_safe_and_lands(tmp_path, reliability):
    case = "kill/app"
    reliability.case(case, family="process kills", title="offboard app SIGKILLed at a seeded moment",
                     expectation="the plant fails safe: down and disarmed (seen on its GCS link)",
                     figure="kill to disarmed on the ground", unit="s")
    config = {"params": {**FAST_LAND, "COM_DISARM_LAND": COM_DISARM_LAND_S}}
    plan = moments(APP_SEED)

    def one(i: int, cpu):
        anchor, delay = plan[i]
        flight = start_flight(tmp_path / f"run{i}", config, FLIGHT, lockstep=True, cpu=cpu)
        try:
            t_kill = _kill_at(flight, anchor, delay)
            flight.app.kill()
            phase = phase_at(flight.app, t_kill) if t_kill else "ended before the kill"
            armed = flight.gcs.state.armed
            down = flight.gcs.wait(lambda s: s.down_and_disarmed, timeout=HANG_S)
            recovery = time.monotonic() - t_kill if t_kill else None
            if down and not flight.gcs.state.ever_armed:
                # killed before the arming: an ARM already on its way must not arm it after all
                down = not flight.gcs.wait(lambda s: s.armed, timeout=1.5) or flight.gcs.wait(
                    lambda s: s.down_and_disarmed, timeout=HANG_S)
            rc, stats = flight.close()
        except BaseException:
            flight.close()
            raise
        final = stats.get("final_state", {})
        ok = bool(t_kill and down and rc == 0 and not final.get("armed") and final.get("p_enu_m", [0, 0, 9])[2] < 0.3)
        note = f"{phase}, armed {armed}, failsafe {flight.gcs.state.failsafe}"
        reliability.run(case, ok, recovery if armed else 0.0, note)
        return ok, note, flight.gcs.state.texts[-3:]

    results = in_pairs(one, RUNS, workers=3)
    failed = [(i, r[1], r[2]) for i, r in enumerate(results) if not r[0]]
    assert not failed, failed
    phases = {r[1].split(",")[0] for r in results}
    assert {"pre-stream", "take-off", "trajectory", "landing"} <= phases, phases


ONE_LINE = re.compile(r"offboard: error: [^\n]+ \(exit (\d+)\)\n")


def test_plant_killed_at_20_moments_the_app_stops_within_2_s_and_its_recording_verifies(tmp_path, reliability):
    from offboard.logs.rrd import verify
    case = "kill/plant"
    reliability.case(case, family="process kills", title="sitl-plant SIGKILLed at a seeded moment",
                     expectation=f"the app exits non-zero within {APP_EXIT_S:g} s with one clear line; its "
                                 f"recording verifies",
                     figure="kill to app exit", unit="s")
    plan = moments(PLANT_SEED)

    def one(i: int, cpu):
        anchor, delay = plan[i]
        log = tmp_path / f"run{i}" / "flight.rrd"
        flight = start_flight(tmp_path / f"run{i}", {"params": FAST_LAND}, [*FLIGHT, "--log", str(log)],
                              lockstep=True, cpu=cpu)
        try:
            t_kill = _kill_at(flight, anchor, delay)
            flight.plant.kill()
            rc = flight.app.wait()
            flight.close()
        except BaseException:
            flight.close()
            raise
        elapsed = flight.app.t_exit - t_kill if t_kill else None
        err = flight.app.err.text
        line = ONE_LINE.fullmatch(err)
        problem = verify(log) if log.exists() else "no recording"
        ok = bool(t_kill and rc != 0 and line and int(line.group(1)) == rc and elapsed <= APP_EXIT_S
                  and problem is None and "Traceback" not in flight.app.text)
        phase = phase_at(flight.app, t_kill) if t_kill else "ended before the kill"
        note = f"{phase}, exit {rc}: {err.strip()[len('offboard: error: '):][:90]}"
        if problem:
            note += f"; recording: {problem}"
        reliability.run(case, ok, elapsed, note)
        return ok, note

    results = in_pairs(one, RUNS, workers=3)
    failed = [(i, r[1]) for i, r in enumerate(results) if not r[0]]
    assert not failed, failed
