"""Cost of the baseline controllers and the mixer per call.

Run: .venv/bin/python bench/bench_controllers_baselines.py   (prints medians; reference target from issue 3:
adaptive MRISE <= 30 us per update at N = 1, the baselines aim for the same)

- `Px4Cascade.update` and `Se3.update` at N = 1 (Estimate and Reference prebuilt, Command built by the call),
  median of single calls timed with perf_counter_ns, and per vehicle at N = 1000 (one call for the batch);
- `Mixer.motor_speeds` through its Python face at N = 1 and per vehicle at N = 1000, and the on-board chain the
  plant runs per step (RateLoop.update + Mixer.motor_speeds_from_normalised + realised_normalised + set_saturation).
"""
from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from offboard.controllers.base import Estimate  # noqa: E402
from offboard.controllers.px4_cascade import Px4Cascade  # noqa: E402
from offboard.controllers.se3 import Se3  # noqa: E402
from offboard.trajectories.analytic import Helix
from sitl_plant.vehicle.mixer import Mixer  # noqa: E402
from sitl_plant.vehicle.params import load_vehicle  # noqa: E402
from sitl_plant.vehicle.px4_control import RateGains, RateLoop, hover_thrust_normalised  # noqa: E402

CALLS = 20000
BATCH_N, BATCH_REPEATS = 1000, 21


def median_call_us(fn, calls: int = CALLS) -> float:
    for _ in range(200):     # warm-up (compilation happened before)
        fn()
    samples = np.empty(calls)
    for k in range(calls):
        t0 = time.perf_counter_ns()
        fn()
        samples[k] = time.perf_counter_ns() - t0
    return float(np.median(samples)) / 1e3


def per_vehicle_us(fn, n: int) -> float:
    fn()
    times = []
    for _ in range(BATCH_REPEATS):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times) / n * 1e6


def estimate(n: int, rng: np.random.Generator) -> Estimate:
    q = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)) + 0.05 * rng.standard_normal((n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return Estimate(rng.normal(0.0, 0.1, (n, 3)) + [0.0, 3.0, 0.0], rng.normal(0.0, 0.1, (n, 3)) + [3.0, 0.0, 1.0],
                    rng.normal(0.0, 0.1, (n, 3)), q, rng.normal(0.0, 0.1, (n, 3)), rng.normal(0.0, 1.0, (n, 3)))


def main() -> None:
    params = load_vehicle("os4")
    rng = np.random.default_rng(0)
    ref = Helix().sample(0.7)
    print("controller update (os4, helix reference)")
    for cls in (Px4Cascade, Se3):
        single, batch = cls(params, n=1), cls(params, n=BATCH_N)
        est1, est_n = estimate(1, rng), estimate(BATCH_N, rng)
        single.reset(1, 0.0, est1, ref)
        batch.reset(BATCH_N, 0.0, est_n, ref)
        t = iter(np.arange(1, 10 ** 7) * 0.002)
        us = median_call_us(lambda: single.update(next(t), est1, ref))
        per = per_vehicle_us(lambda: batch.update(next(t), est_n, ref), BATCH_N)
        print(f"  {cls.name:4s}: {us:6.2f} us per call at N = 1; {per:6.3f} us per vehicle at N = {BATCH_N}")

    mixer = Mixer(params)
    thrust1, torque1 = np.array([params.weight_n]), np.array([[0.05, -0.03, 0.01]])
    thrust_n = np.full(BATCH_N, params.weight_n)
    torque_n = rng.normal(0.0, 0.1, (BATCH_N, 3))
    print("mixer (os4)")
    print(f"  motor_speeds: {median_call_us(lambda: mixer.motor_speeds(thrust1, torque1)):6.2f} us per call at N = 1;"
          f" {per_vehicle_us(lambda: mixer.motor_speeds(thrust_n, torque_n), BATCH_N):6.3f} us per vehicle"
          f" at N = {BATCH_N}")

    loop, hover = RateLoop(RateGains()), hover_thrust_normalised(params)
    omega, sp, omega_dot = np.zeros((1, 3)), np.array([[0.3, -0.2, 0.1]]), np.zeros((1, 3))

    def onboard_rate_step():
        torque = loop.update(0.002, omega, sp, omega_dot)
        controls = np.concatenate([torque, [[hover]]], axis=1)
        u, _ = mixer.motor_speeds_from_normalised(controls)
        loop.set_saturation(controls, mixer.realised_normalised(u))

    print(f"  plant on-board rate step (RateLoop + normalised mixer + saturation flags): "
          f"{median_call_us(onboard_rate_step):6.2f} us per call at N = 1")


if __name__ == "__main__":
    main()
