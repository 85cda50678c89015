"""Impaired offboard link (issue 9): loss, delay, duplication and reordering, in real time over real UDP.

The plant's `[link]` impairments act on every datagram of the offboard link in both directions (lockstep cannot
carry a lost datagram: both sides would stall, docs/scenarios.md). Each case flies a figure eight of 6 s with two
controllers: the PX4 cascade with body-rate setpoints (what a PX4 >= 1.14 takes, its rate loop on board) and
adaptive MRISE with actuator setpoints (its whole loop over the link); MRISE and SE(3) fly the 20 ms delay too,
the one that tells the controllers' delay margins apart. A run passes when the flight completes
(exit 0, landed and disarmed, position error below DIVERGED_M all along) or fails safe (the app stops with a
reason and the vehicle ends down and disarmed); it fails when it diverges silently (exit 0 with a larger error)
or the vehicle is left in the air. The figure is the position RMS over the trajectory phase.
"""
from __future__ import annotations

import math

from reliability_harness import FAST_LAND, in_pairs, start_flight

DIVERGED_M = 1.0              # a completed flight with a larger position error diverged without saying so
IMPAIRMENTS = {
    "loss-10pct": {"drop_probability": 0.10},
    "loss-30pct": {"drop_probability": 0.30},
    "delay-20ms": {"delay_s": 0.020},
    "delay-100ms": {"delay_s": 0.100},
    "duplicate-20pct": {"duplicate_probability": 0.20},
    "reorder-20pct": {"reorder_probability": 0.20, "reorder_delay_s": 0.010},
}
CONTROLLERS = {"px4-rates": ["--controller", "px4", "--mode", "rates"],
               "amrise-actuator": ["--controller", "amrise", "--mode", "actuator"],
               "mrise-actuator": ["--controller", "mrise", "--mode", "actuator"],
               "se3-actuator": ["--controller", "se3", "--mode", "actuator"]}
CASES = [(imp, ctrl) for ctrl in ("px4-rates", "amrise-actuator") for imp in IMPAIRMENTS] + [
    ("delay-20ms", "mrise-actuator"), ("delay-20ms", "se3-actuator")]
# The guard's position limit at the suite's own bound (default 3 m): a flight beyond DIVERGED_M is landed.
FLIGHT = ["--trajectory", "figure8", "--duration", "6", "--guard-position-error-max", str(DIVERGED_M)]
WORKERS = 4                   # real-time flights mostly wait: four at a time on two CPUs
RUNS = 3                      # per case, each its own seed (uncertain vehicle, loss pattern)


def fly_impaired(workdir, impairment: dict, controller_args: list[str], seed: int) -> dict:
    config = {"seed": seed, "uncertainty": {"level": 0.1}, "link": {**impairment, "directions": "both"},
              "params": FAST_LAND}
    flight = start_flight(workdir, config, [*controller_args, *FLIGHT], lockstep=False)
    rc, down, prc, stats = flight.fly_to_end()
    rms, worst = flight.app.tracking()
    err = flight.app.err.text.strip()
    silent = rc == 0 and not (worst < DIVERGED_M)
    outcome = (f"completed, max {worst:.3f} m" if rc == 0 and not silent else
               f"DIVERGED SILENTLY (max {worst:.2f} m)" if silent else f"failed safe: {err[17:][:110]}")
    one_line = rc == 0 or (err.count("\n") == 0 and err.startswith("offboard: error: "))
    imp = stats.get("links", {}).get("offboard", {})
    dropped = imp.get("impaired_in", {}).get("dropped", 0) + imp.get("impaired_out", {}).get("dropped", 0)
    return {"ok": down and one_line and not silent and prc == 0 and "Traceback" not in flight.app.text,
            "rms": rms, "note": f"{outcome}; vehicle down and disarmed: {down}; {dropped} datagrams dropped",
            "text": flight.app.text}


def test_impaired_link_completes_or_fails_safe(tmp_path, reliability):
    runs = [(c, k) for k in range(RUNS) for c in range(len(CASES))]

    def one(i: int, cpu):
        c, k = runs[i]
        imp, ctrl = CASES[c]
        return fly_impaired(tmp_path / f"{imp}-{ctrl}-{k}", IMPAIRMENTS[imp], CONTROLLERS[ctrl], seed=5 + c + 100 * k)

    results = in_pairs(one, len(runs), WORKERS)
    failed = {}
    for (c, k), r in sorted(zip(runs, results), key=lambda item: item[0]):
        imp, ctrl = CASES[c]
        case = f"link/{imp}/{ctrl}"
        reliability.case(case, family="link", title=f"{imp.replace('-', ' ')} each way, {ctrl}",
                         expectation="completes, or fails safe (lands) with a reason; never diverges silently",
                         figure="position RMS", unit="m")
        reliability.run(case, r["ok"], r["rms"] if math.isfinite(r["rms"]) else None, r["note"])
        if not r["ok"]:
            failed[f"{imp}/{ctrl}/run {k}"] = (r["note"], r["text"][-1500:])
    assert not failed, failed
