"""Starvation (issue 28 case 7): a real-time flight starved of CPU went far (31 m at load 8-12) before the
divergence guard's landing took effect. The app now counts its own missed control slots and hands the vehicle to
PX4's Land once it has missed 100 of the last 250 (offboard.flight.core.supervisor, STARVED_*).

Real time, real processes. The starvation is made, not waited for: from 1 s into the trajectory phase the app is
SIGSTOPped for 70 ms of every 100 ms (a scheduler that gives it 30 % of a CPU), so the rule must act within about
0.15 s (100 slots), whatever the machine's own load. Like every flight of the reliability suite it runs on the
wall clock; it is not marked `timing`, so that CI's reliability run (which records its case) includes it.
"""
from __future__ import annotations

import os
import signal
import time

from reliability_harness import FAST_LAND, ON_GROUND_M, start_flight

STOPPED_S, PERIOD_S = 0.07, 0.10
CYCLES = 40                 # 4 s of starvation at most; the rule acts in the first few cycles


def test_a_starved_app_hands_the_vehicle_to_land_within_100_missed_slots(tmp_path, reliability):
    case = "stall/app-starved"
    reliability.case(case, family="process stalls", title="offboard app given 30 % of a CPU mid-hover (SIGSTOP 70 ms "
                                                          "of every 100 ms), real time",
                     expectation="within 100 missed slots the app says it is starved and hands the vehicle to "
                                 "AUTO.LAND; it lands softly and disarms; exit 6",
                     figure="stall cycles before the hand-over", unit="count")
    flight = start_flight(tmp_path, {"params": FAST_LAND}, ["--trajectory", "hover:z=1.5", "--duration", "20"],
                          lockstep=False)
    cycles = 0
    try:
        assert flight.app.out.wait(r"\] track: "), flight.app.text
        time.sleep(1.0)
        pid = flight.app.proc.pid
        while cycles < CYCLES and "starved of CPU" not in flight.app.out.text:
            os.kill(pid, signal.SIGSTOP)
            time.sleep(STOPPED_S)
            os.kill(pid, signal.SIGCONT)
            time.sleep(PERIOD_S - STOPPED_S)
            cycles += 1
        rc, down, prc, stats = flight.fly_to_end()
    finally:
        if flight.app.proc.poll() is None:
            os.kill(flight.app.proc.pid, signal.SIGCONT)
        flight.close()
    out = flight.app.out.text + flight.app.err.text
    final = stats.get("final_state", {})
    line = next((ln for ln in out.splitlines() if "starved of CPU" in ln), "")
    missed = int(line.split("starved of CPU: ")[1].split()[0]) if line else -1
    checks = {
        "handed over": "handing the vehicle to AUTO.LAND" in line and "landing (AUTO.LAND)" in out,
        "within the bound": 100 <= missed <= 100 + int(STOPPED_S / 0.004) + 1,
        "exit 6, landed softly": rc == 6 and down and prc == 0 and "ground contact" not in out,
        "down and disarmed": not final.get("armed", True) and final["p_enu_m"][2] < ON_GROUND_M,
    }
    reliability.run(case, all(checks.values()), cycles, f"exit {rc}; {missed} slots missed at the hand-over"
                    + "".join(f"; failed: {k}" for k, v in checks.items() if not v))
    assert all(checks.values()), (checks, cycles, out[-2000:])
