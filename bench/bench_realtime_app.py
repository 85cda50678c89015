"""Real-time mode at 250 Hz: control-period jitter and setpoint-to-plant latency of the offboard app.

Run: .venv/bin/python bench/bench_realtime_app.py [--repeats 3] [--duration 20] [--cpu off|same|split]
Each repeat flies the lifted hover (`hover:z=1.5`, adaptive MRISE, actuator mode) against a real-time
`sitl-plant` subprocess and prints, medians over the repeats:
- wake-up lateness of the fixed-rate loop (wake-up time minus its slot on the monotonic schedule) p50 / p99 /
  max, and the period jitter |t_k - t_(k-1) - 4 ms| p99 (target: p99 under 2 ms), deadline misses;
- setpoint-to-plant latency: from the app's `sendto` of a setpoint to the plant's `datagram_received` for it
  (CLOCK_MONOTONIC is system-wide, so the two processes' stamps compare), matched by MAVLink sequence number,
  p50 / p99 / max (target: p99 under 1 ms). The plant is instrumented by a wrapper that patches its transport
  class in its own process only; nothing of the plant is changed on disk.
--cpu: off = no pinning (default), same = both on the app's CPU, split = app and plant on different CPUs.
"""
from __future__ import annotations

import argparse
import asyncio
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from mavlink_bridge import transport  # noqa: E402
from offboard.cli import demo  # noqa: E402
from offboard.cli.fly import flight_setup  # noqa: E402
from offboard.cli.main import build_parser  # noqa: E402

SETPOINT_IDS = {82, 139}     # SET_ATTITUDE_TARGET, SET_ACTUATOR_CONTROL_TARGET
PERIOD_S = 0.004

# Runs the plant with a receive-side stamp of every setpoint datagram on its offboard port, dumped at exit.
PLANT_WRAPPER = """
import atexit, json, sys, time
from mavlink_bridge import transport
port, out = int(sys.argv[1]), sys.argv[2]
stamps = []
original = transport.UdpEndpoint.datagram_received
def stamped(self, data, addr):
    if self.spec.port == port and len(data) > 9 and data[0] == 0xFD and (data[7] | data[8] << 8) in (82, 139):
        stamps.append((time.monotonic_ns(), data[4]))
    original(self, data, addr)
transport.UdpEndpoint.datagram_received = stamped
atexit.register(lambda: json.dump(stamps, open(out, "w")))
from sitl_plant.cli import main
sys.argv = ["sitl-plant"] + sys.argv[3:]
sys.exit(main())
"""


def instrument_app() -> list[tuple[int, int]]:
    """Stamp every setpoint datagram the app sends (monotonic ns, MAVLink sequence number)."""
    sent: list[tuple[int, int]] = []
    original = transport.UdpEndpoint.send

    def send(self, data: bytes) -> bool:
        if len(data) > 9 and data[0] == 0xFD and (data[7] | data[8] << 8) in SETPOINT_IDS:
            sent.append((time.monotonic_ns(), data[4]))
        return original(self, data)
    transport.UdpEndpoint.send = send
    return sent


def match(sent: list[tuple[int, int]], received: list[tuple[int, int]]) -> np.ndarray:
    """Latencies [s] of the setpoints both sides saw, pairing them in order by sequence number."""
    out, j = [], 0
    for t_rx, seq in received:
        while j < len(sent) and sent[j][1] != seq:
            j += 1
        if j == len(sent):
            break
        out.append((t_rx - sent[j][0]) * 1e-9)
        j += 1
    return np.array(out)


def run_once(duration: float, cpu: str, tmp: Path) -> dict[str, float]:
    sent = instrument_app()
    sent.clear()
    args = build_parser().parse_args(["demo", "--realtime", "--trajectory", "hover:z=1.5", "--duration",
                                      str(duration)])
    app_port, plant_port, gcs_port = transport.free_udp_ports(3)
    setup = flight_setup(args, f"udpin:127.0.0.1:{app_port}", lockstep=False)
    stamps = tmp / f"plant-{plant_port}.json"
    plant_args = demo.plant_command(app_port, plant_port, gcs_port, False, [])[3:]
    cmd = [sys.executable, "-c", PLANT_WRAPPER, str(plant_port), str(stamps), *plant_args]
    my_cpu = demo.current_cpu()
    if cpu == "split":
        other = sorted(os.sched_getaffinity(0) - {my_cpu})
        os.sched_setaffinity(0, {my_cpu})
        cmd += ["--cpu", str(other[0] if other else my_cpu)]
    outcome, _ = asyncio.run(demo.run_demo(setup, cmd, my_cpu if cpu == "same" else None, lambda text: None))
    os.sched_setaffinity(0, set(range(os.cpu_count())))
    if outcome.code != 0:
        raise SystemExit(f"flight failed: {outcome.reason}")
    late = np.array(outcome.loop.lateness_s)
    wake = np.cumsum(np.full(len(late), PERIOD_S)) + late      # wake-up times relative to slot 0
    period_jitter = np.abs(np.diff(wake) - PERIOD_S)
    lat = match(sent, [tuple(x) for x in json.loads(stamps.read_text())])
    return {"late_p50": np.percentile(late, 50), "late_p99": np.percentile(late, 99), "late_max": late.max(),
            "jitter_p99": np.percentile(period_jitter, 99), "misses": outcome.loop.deadline_misses,
            "steps": outcome.loop.steps, "lat_p50": np.percentile(lat, 50), "lat_p99": np.percentile(lat, 99),
            "lat_max": lat.max(), "matched": len(lat)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--cpu", choices=["off", "same", "split"], default="off")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        runs = [run_once(args.duration, args.cpu, Path(tmp)) for _ in range(args.repeats)]
    med = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
    ms = 1e3
    print(f"real-time 250 Hz, hover:z=1.5 for {args.duration:g} s, cpu {args.cpu}: medians of {args.repeats} runs")
    print(f"  wake-up lateness p50 {med['late_p50'] * ms:.3f} ms, p99 {med['late_p99'] * ms:.3f} ms, max "
          f"{med['late_max'] * ms:.2f} ms; period jitter p99 {med['jitter_p99'] * ms:.3f} ms (target < 2 ms); "
          f"{med['misses']:.0f} deadline misses in {med['steps']:.0f} steps")
    print(f"  setpoint -> plant latency p50 {med['lat_p50'] * ms:.3f} ms, p99 {med['lat_p99'] * ms:.3f} ms, max "
          f"{med['lat_max'] * ms:.2f} ms (target p99 < 1 ms; {med['matched']:.0f} setpoints matched)")


if __name__ == "__main__":
    main()
