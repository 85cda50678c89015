"""PX4 cascade and SE(3) fly the paper's helix on the nominal os4 plant (true == nominal).

Protocol: helix [3 sin t, 3 cos t, t], psi = sin t (eq. (des_tra)); RK4 physics at 1 ms, control at 500 Hz with
exact V_dot and Omega_dot from `Plant.derivatives()`; the vehicle starts at P_d(0) with V_d(0), level, heading
psi_d(0), yaw rate psi_d_dot(0), motors at the hover speed (so the 17 deg tilt the helix needs is a transient);
ground off (the paper's helix starts at z = 0). Position RMS over 5-30 s.

Measured (docs/baselines.md): SE(3) 0.04 cm, PX4 49 cm. The PX4 number is PX4's structure, not a defect:
its velocity D term acts on the measured acceleration (-0.2 a, against the 3 m/s^2 centripetal feed-forward)
and it feeds no body rates forward, so its 6.5 rad/s attitude P loop lags the turning thrust vector. The
linearised horizontal loop alone, e = K_d s^2 P_d / ((1 + K_d) s^2 + K_v s + K_v K_p + K_i + K_i K_p / s) at
s = j, gives 0.60 / |0.91 + 1.42 j| = 36 cm; the attitude lag adds the rest.
"""
import numpy as np

from offboard.controllers.base import Estimate
from offboard.controllers.px4_cascade import Px4Cascade
from offboard.controllers.se3 import Se3
from offboard.trajectories.analytic import Helix
from sitl_plant.model import Plant, hover_state
from sitl_plant.vehicle.params import load_vehicle

OS4 = load_vehicle("os4")
DT_CONTROL, PHYSICS_STEPS = 0.002, 2      # 500 Hz control, 1 ms physics


def estimate(plant: Plant) -> Estimate:
    x, xd = plant.x, plant.derivatives()
    return Estimate(x[:, 0:3].copy(), x[:, 3:6].copy(), xd[:, 3:6].copy(), x[:, 6:10].copy(),
                    x[:, 10:13].copy(), xd[:, 10:13].copy())


def fly_helix(controller, duration_s: float = 30.0):
    """(position errors (K, 3) [m], times (K,) [s], saturated (K,) bool per control step)."""
    helix = Helix()
    ref = helix.sample(0.0)
    x0 = hover_state(OS4, position_enu=tuple(ref.p_enu), yaw=ref.yaw, velocity_enu=tuple(ref.v_enu))
    x0[0, 12] = ref.yaw_rate
    plant = Plant(OS4, dt=DT_CONTROL / PHYSICS_STEPS, x0=x0, ground=False)
    controller.reset(1, 0.0, estimate(plant), ref)
    steps = round(duration_s / DT_CONTROL)
    errors, saturated = np.empty((steps, 3)), np.zeros(steps, dtype=bool)
    for k in range(steps):
        t = k * DT_CONTROL
        cmd = controller.update(t, estimate(plant), helix.sample(t))
        saturated[k] = cmd.saturated[0]
        plant.step(cmd.motor_speed_cmd_rad_s, PHYSICS_STEPS)
        errors[k] = plant.x[0, 0:3] - helix.sample(plant.t).p_enu
    return errors, (np.arange(steps) + 1) * DT_CONTROL, saturated


def rms(errors, times, t0=5.0, t1=30.0) -> float:
    window = (times >= t0) & (times <= t1)
    return float(np.sqrt(np.mean(np.sum(errors[window] ** 2, axis=1))))


def test_se3_tracks_the_helix_to_millimetres():
    errors, times, _ = fly_helix(Se3(OS4))
    # Measured 0.4 mm: with true == nominal only motor lag and the undifferentiated jerk-error term remain.
    # 1 cm (a quarter of the ~3.5 cm MRISE reference) still catches a lost feed-forward term: Omega_d from the
    # reference alone gave an 11 cm limit cycle (se3.py docstring).
    assert rms(errors, times) < 0.01
    assert np.abs(errors[times >= 5.0]).max() < 0.02


def test_px4_cascade_tracks_the_helix_with_its_known_lag():
    errors, times, saturated = fly_helix(Px4Cascade(OS4))
    value = rms(errors, times)
    # Measured 49 cm; the linear analysis of the module docstring predicts >= 36 cm from the D term alone.
    assert 0.30 < value < 0.60
    # Only the level start saturates: the rate loop's first roll command for the 17 deg the helix needs (0.29)
    # does not fit on top of os4's hover output 0.75 for about 10 ms; never again after that.
    assert not saturated[times > 0.05].any()
    # Bounded and periodic, not drifting: the last 5 s are no worse than 5-10 s.
    assert rms(errors, times, 25.0, 30.0) < 1.1 * rms(errors, times, 5.0, 10.0)
