"""Process stalls (issue 9): the offboard app SIGSTOPped for a moment mid-flight, as a loaded machine deschedules it.

Real time, real processes: a hover at 1.5 m; 1 s into the trajectory phase the app is stopped for STALL_S and
continued. Meanwhile the plant holds the last actuator setpoint (shorter than its offboard-loss timeout) and
queues the telemetry. The controller must count the gap as one control period (offboard.flight.app.CONTROL_DT_MAX_S),
not integrate it as one step: a 124 ms stall once commanded 13.5 N m of roll torque and tipped the vehicle 30 deg.
Passes when the flight completes, the summary counts the gap, and the position error stays below MAX_ERROR_M.
"""
from __future__ import annotations

import os
import re
import signal
import time

from reliability_harness import FAST_LAND, in_pairs, start_flight

RUNS = 5
STALL_S = (0.06, 0.12, 0.2)          # run i stalls STALL_S[i % 3]
MAX_ERROR_M = 0.1
FLIGHT = ["--trajectory", "hover:z=1.5", "--duration", "5"]
GAPS = re.compile(r"(\d+) gaps > 20 ms integrated as one step")
HELD = re.compile(r"(\d+) held on stale telemetry")


def test_a_stalled_app_resumes_without_integrating_the_stall(tmp_path, reliability):
    case = "stall/app-sigstop"
    reliability.case(case, family="process stalls", title="offboard app SIGSTOPped 60-200 ms mid-hover, continued",
                     expectation="completes; the gap is counted and integrated as one step; error below "
                                 f"{MAX_ERROR_M:g} m", figure="position max", unit="m")

    def one(i: int, cpu):
        stall = STALL_S[i % len(STALL_S)]
        flight = start_flight(tmp_path / f"run{i}", {"params": FAST_LAND}, FLIGHT, lockstep=False)
        try:
            seen = flight.app.out.wait(r"\] track: ")
            if seen is not None:
                time.sleep(max(0.0, seen[0] + 1.0 - time.monotonic()))
                os.kill(flight.app.proc.pid, signal.SIGSTOP)
                time.sleep(stall)
                os.kill(flight.app.proc.pid, signal.SIGCONT)
            rc, down, prc, _ = flight.fly_to_end()
        except BaseException:
            flight.close()
            raise
        rms, worst = flight.app.tracking()
        gaps, held = GAPS.search(flight.app.out.text), HELD.search(flight.app.out.text)
        held = int(held.group(1)) if held else 0
        # A stall beyond TELEMETRY_STALE_S may be seen by the supervisor first: then the steps are held (and the
        # hold is not integrated either) instead of one long gap
        bounded = gaps is not None or held > 0
        ok = (seen is not None and rc == 0 and down and prc == 0 and bounded and worst < MAX_ERROR_M
              and "Traceback" not in flight.app.text)
        note = (f"stall {stall * 1e3:.0f} ms, exit {rc}, {gaps.group(1) if gaps else 'no'} long gap(s), {held} steps "
                f"held, RMS {rms:.4f} m" + ("" if rc == 0 else f": {flight.app.err.text.strip()[-120:]}"))
        reliability.run(case, ok, worst, note)
        return ok, note

    results = in_pairs(one, RUNS, workers=2)
    failed = [r[1] for r in results if not r[0]]
    assert not failed, failed
