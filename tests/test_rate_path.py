"""The body-rate path: the modelled lag of the vehicle's rate loop, and adaptive MRISE leading it.

The vehicle side is the plant's own on-board controller (`sitl_plant.onboard.OnboardController`, PX4's rate loop
and mixer) stepping the plant's model in-process; the controller side is what the app sends in rates mode
(`Command.rates_sp_flu` and `SetpointEncoder.normalised_thrust`). No MAVLink here: tests/test_offboard_flight.py
and bench/bench_rates.py fly the same path over UDP in lockstep.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from offboard.controllers.rate_path import rate_lag_coefficients, rate_lag_s
from offboard.controllers.registry import make_controller
from offboard.flight.core.setpoints import SetpointEncoder, SetpointMode
from offboard.sim.sensors import SensorConfig, Sensors
from offboard.sim.simulate import initial_state
from offboard.trajectories.spec import from_spec
from sitl_plant.model import Plant, hover_state
from sitl_plant.onboard import RATES, SP_RATES, SP_THRUST, OnboardController, empty_setpoint
from sitl_plant.vehicle.params import load_vehicle
from sitl_plant.vehicle.px4_control import AttitudeGains, PositionGains, RateGains, hover_thrust_normalised
from sitl_plant.vehicle.rotations import quat_conjugate, quat_multiply

NOMINAL = load_vehicle("os4")
PERIOD_S = 0.004                  # the plant's control tick and the lockstep period
HOVER = hover_thrust_normalised(NOMINAL)
NO_LEAD = RateGains(mc_rollrate_p=0.0, mc_pitchrate_p=0.0, mc_yawrate_p=0.0)   # models no lag: no lead


def _vehicle(params=NOMINAL, rate=RateGains()) -> OnboardController:
    return OnboardController(params, PositionGains(), AttitudeGains(), rate, hover_thrust_normalised(params))


def test_the_model_is_px4s_rate_loop_on_the_nominal_vehicle():
    """T = I / (2 t torque_scale K P) + D / P: os4 at hover with PX4's defaults, roll and pitch 46 ms (Kp / I = 39
    1/s, D adding 78 % apparent inertia: sitl_plant.vehicle.px4_control's docstring), yaw 160 ms; twice the P,
    half the lag of the inertia part; a lower collective, less torque per unit, more lag."""
    lag = rate_lag_s(rate_lag_coefficients(NOMINAL), HOVER)
    assert lag == pytest.approx([0.0456, 0.0456, 0.160], abs=1e-3)
    fast = dataclasses.replace(RateGains(), mc_rollrate_p=0.3)
    assert rate_lag_s(rate_lag_coefficients(NOMINAL, fast), HOVER)[0] == pytest.approx(
        (lag[0] - 0.003 / 0.15) / 2 + 0.003 / 0.3, rel=1e-9)
    assert np.all(rate_lag_s(rate_lag_coefficients(NOMINAL), 0.5 * HOVER) > lag)
    np.testing.assert_array_equal(rate_lag_coefficients(NOMINAL, NO_LEAD), 0.0)


def _roll_ramp_lag(lead: bool) -> float:
    """The vehicle's roll rate behind a 2 rad/s^2 ramp of its reference after 0.3 s [rad/s]; with `lead` the setpoint
    is reference + T reference_dot."""
    plant = Plant(NOMINAL, dt=1e-3, x0=hover_state(NOMINAL, position_enu=(0.0, 0.0, 2.0)), ground=False)
    vehicle = _vehicle()
    lag = rate_lag_s(rate_lag_coefficients(NOMINAL), HOVER)[0]
    sp = empty_setpoint()
    sp[SP_THRUST] = HOVER
    for k in range(75):
        ref = 2.0 * k * PERIOD_S
        sp[SP_RATES] = (ref + (lag * 2.0 if lead else 0.0), 0.0, 0.0)
        plant.step(vehicle.update(RATES, sp, plant.x[0], False, PERIOD_S), 4)
    return 2.0 * 75 * PERIOD_S - plant.x[0, 10]


def test_the_lead_takes_out_the_rate_loops_lag_on_a_ramp():
    """Without the lead the roll rate trails a ramp by about its slope x T (measured 0.068 rad/s against 0.091:
    PX4's I term trims some of it); with it the rate runs 0.028 rad/s ahead (the I term, which the model leaves
    out, pushes ahead more than the motors' 20 ms, also left out, hold back)."""
    without, with_lead = _roll_ramp_lag(False), _roll_ramp_lag(True)
    assert without == pytest.approx(2.0 * 0.0456, rel=0.35)
    assert abs(with_lead) < 0.6 * without


def _rates_mode_rms(traj: str, duration_s: float, rate_model: RateGains, params=NOMINAL,
                    on_board: RateGains = RateGains()) -> dict[str, float]:
    """Adaptive MRISE on the rate path (its lead modelled with `rate_model`) against the plant's rate loop with
    the true `params` and the `on_board` gains, kicked by 0.5 rad/s of roll rate at the start,
    with the plant's IMU noise levels (0.02 m/s^2, 0.002 rad/s): RMS of the attitude error to q_sp [deg] and of
    the position error [m] after 1 s (the lockstep app's loop, from the true state through the sensor model)."""
    controller = make_controller("amrise", NOMINAL)
    controller.set_torque_applied(False, rate_model)
    encoder = SetpointEncoder(SetpointMode.RATES, NOMINAL)
    trajectory = from_spec(traj)
    x0 = initial_state([params], trajectory.sample(0.0), "on_trajectory")
    x0[0, 10] += 0.5
    plant = Plant(params, dt=1e-3, x0=x0, ground=False)
    sensors = Sensors(SensorConfig(accel_noise_std_m_s2=0.02, gyro_noise_std_rad_s=0.002), 1, seed=3)
    est, vehicle, sp = sensors.reset(plant), _vehicle(params, on_board), empty_setpoint()
    att, pos = [], []
    for k in range(round(duration_s / PERIOD_S)):
        t = k * PERIOD_S
        if k:
            est = sensors.measure(plant, PERIOD_S)
        ref = trajectory.sample(t)
        cmd = controller.update(t, est, ref)
        if t >= 1.0:
            qe = quat_multiply(quat_conjugate(cmd.q_sp_enu_flu[0]), plant.x[0, 6:10])
            att.append(2.0 * math.degrees(math.acos(min(1.0, abs(qe[0])))))
            pos.append(np.linalg.norm(plant.x[0, 0:3] - ref.p_enu))
        sp[SP_RATES] = cmd.rates_sp_flu[0]
        sp[SP_THRUST] = encoder.normalised_thrust(float(cmd.thrust_n[0]))
        plant.step(vehicle.update(RATES, sp, plant.x[0], False, PERIOD_S), 4)
    return {"att_deg": float(np.sqrt(np.mean(np.square(att)))), "pos_m": float(np.sqrt(np.mean(np.square(pos))))}


def test_a_rates_mode_hover_settles_where_without_the_lead_it_oscillates():
    """Measured (December 2026): 0.021 deg, 0.18 mm with the lead; without it a 2.1 Hz oscillation of the
    position loop around the lagging attitude, 2.5 deg and 5.3 mm (3.1 deg over MAVLink in lockstep)."""
    led = _rates_mode_rms("hover:z=2", 4.0, RateGains())
    lagged = _rates_mode_rms("hover:z=2", 4.0, NO_LEAD)
    assert led["att_deg"] < 0.1 and led["pos_m"] < 0.002
    assert lagged["att_deg"] > 1.0


def test_the_lead_holds_on_an_uncertain_vehicle_whose_rate_gains_are_not_the_modelled_ones():
    """10 % heavier, 10 % more inertia, 10 % less thrust per rotor speed, and MC_ROLLRATE_P / MC_PITCHRATE_P
    0.1 on board against the modelled 0.15: measured 0.24 deg and 2.8 mm, mostly the start's kick (0.023 deg with
    the modelled gains on board)."""
    true = NOMINAL.scaled(mass=0.1, inertia=0.1, thrust_coeff=-0.1)
    slow = dataclasses.replace(RateGains(), mc_rollrate_p=0.1, mc_pitchrate_p=0.1)
    rms = _rates_mode_rms("hover:z=2", 4.0, RateGains(), params=true, on_board=slow)
    assert rms["att_deg"] < 0.6 and rms["pos_m"] < 0.008
