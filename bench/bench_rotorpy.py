"""Side-by-side speed against RotorPy 3.0 on the paper's helix (issue 3 speed item).

    python3 -m venv .venv-bench && .venv-bench/bin/pip install -e '.[bench]'
    .venv-bench/bin/python bench/bench_rotorpy.py [--repeat 3]

RotorPy is installed only in the `bench` extra, never as a runtime dependency. Both fly the same trajectory, the
paper's helix [3 sin t, 3 cos t, t], for 30 s, starting on it; each with an SE(3) controller on its own vehicle
(RotorPy: its Hummingbird and `SE3Control`, RK45 `solve_ivp` per step, aerodynamics on as by default; ours: the
os4 plant, RK4 at 1 kHz, control at 500 Hz). RotorPy runs at its default 100 Hz and at 500 Hz. The figure is the
median wall time over --repeat runs and the real-time factor 30 s / wall; the position RMS over 5-30 s is printed
to show both really tracked.
"""
from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

DURATION_S = 30.0


class _RotorpyHelix:
    """The paper's helix in RotorPy's flat-output dict (its trajectory interface: update(t) -> dict)."""

    def update(self, t: float) -> dict:
        s, c = np.sin(t), np.cos(t)
        return {"x": np.array([3 * s, 3 * c, t]), "x_dot": np.array([3 * c, -3 * s, 1.0]),
                "x_ddot": np.array([-3 * s, -3 * c, 0.0]), "x_dddot": np.array([-3 * c, 3 * s, 0.0]),
                "x_ddddot": np.array([3 * s, 3 * c, 0.0]), "yaw": 0.0, "yaw_dot": 0.0, "yaw_ddot": 0.0}


def _rotorpy_run(rate_hz: int) -> tuple[float, float]:
    from rotorpy.controllers.quadrotor_control import SE3Control
    from rotorpy.environments import Environment
    from rotorpy.vehicles.hummingbird_params import quad_params
    from rotorpy.vehicles.multirotor import Multirotor

    hover = float(np.sqrt(quad_params["mass"] * 9.81 / (4 * quad_params["k_eta"])))
    x0 = {"x": np.array([0.0, 3.0, 0.0]), "v": np.array([3.0, 0.0, 1.0]), "q": np.array([0, 0, 0, 1.0]),
          "w": np.zeros(3), "wind": np.zeros(3), "rotor_speeds": np.full(4, hover)}
    env = Environment(vehicle=Multirotor(quad_params, initial_state=x0), controller=SE3Control(quad_params),
                      trajectory=_RotorpyHelix(), sim_rate=rate_hz, safety_margin=0.25)
    t0 = time.perf_counter()
    out = env.run(t_final=DURATION_S, use_mocap=False, terminate=False, plot=False)
    wall = time.perf_counter() - t0
    t, x, xd = out["time"], out["state"]["x"], out["flat"]["x"]
    keep = t >= 5.0
    return wall, float(np.sqrt(np.mean(np.sum((x[keep] - xd[keep]) ** 2, axis=1))))


def _ours_run(controller: str) -> tuple[float, float]:
    from offboard.controllers.registry import make_controller
    from offboard.sim.simulate import simulate
    from offboard.trajectories.analytic import Helix
    from sitl_plant.vehicle.params import load_vehicle

    nominal = load_vehicle("os4")
    t0 = time.perf_counter()
    result = simulate(make_controller(controller, nominal), Helix(yaw_amplitude_rad=0.0), true_params=nominal,
                      duration_s=DURATION_S, windows=((5.0, DURATION_S),))
    wall = time.perf_counter() - t0
    return wall, float(result.metrics["5-30 s"]["pos_rms_m"][0])


def _report(label: str, runs: list[tuple[float, float]]) -> float:
    wall = statistics.median(w for w, _ in runs)
    rms = runs[-1][1]
    print(f"  {label:38s} {wall:7.3f} s wall = {DURATION_S / wall:7.1f}x real time   pos RMS 5-30 s {rms * 100:6.2f} cm")
    return DURATION_S / wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    _ours_run("se3")          # warm-up: numba kernels from the cache (or compiled once)
    print(f"30 s of the paper's helix, median of {args.repeat} runs")
    ours = {name: _report(f"mrise-offboard {name}, 1 kHz / 500 Hz",
                          [_ours_run(name) for _ in range(args.repeat)]) for name in ("se3", "amrise")}
    peer = {rate: _report(f"RotorPy 3.0 SE3Control, {rate} Hz", [_rotorpy_run(rate) for _ in range(args.repeat)])
            for rate in (100, 500)}
    print(f"ratio to RotorPy at 100 Hz (target >= 50x): amrise {ours['amrise'] / peer[100]:.1f}x, "
          f"se3 {ours['se3'] / peer[100]:.1f}x")


if __name__ == "__main__":
    main()
