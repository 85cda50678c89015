"""The comparison's test protocols (offboard.sim.protocol) and the sensor options they use."""
import math

import numpy as np
import pytest

from offboard.controllers.registry import make_controller
from offboard.sim.protocol import PROTOCOLS, ProtocolError, get_protocol
from offboard.sim.sensors import PX4_SITL_IMU, SensorConfig, SensorError, Sensors
from offboard.sim.simulate import simulate
from offboard.trajectories.spec import from_spec
from sitl_plant.model import Plant, hover_state
from sitl_plant.vehicle.params import load_vehicle

NOMINAL = load_vehicle("os4")


def test_px4_sitl_imu_densities_per_sample_at_500_hz():
    # PX4-SITL_gazebo-classic gazebo_imu_plugin.h: 2 x 35 / 3600 deg/s/sqrt(Hz), 4e-3 m/s^2/sqrt(Hz)
    assert PX4_SITL_IMU["gyro_noise_std_rad_s"] == pytest.approx(math.radians(70 / 3600) * math.sqrt(500), rel=1e-3)
    assert PX4_SITL_IMU["accel_noise_std_m_s2"] == pytest.approx(4e-3 * math.sqrt(500))


def test_one_step_delay_hands_the_controller_the_previous_sample():
    x = hover_state([NOMINAL], 1, (0.0, 0.0, 2.0))
    plant = Plant([NOMINAL], x0=x, ground=False)
    now, late = Sensors(SensorConfig(), 1), Sensors(SensorConfig(delay_steps=1), 1)
    p0 = late.reset(plant).p_enu.copy()
    now.reset(plant)
    plant.set_state(x + np.r_[0.1, 0.0, 0.0, np.zeros(14)])
    assert late.measure(plant, 2e-3).p_enu[0, 0] == p0[0, 0]           # the sample before the move
    assert now.measure(plant, 2e-3).p_enu[0, 0] == pytest.approx(0.1)
    assert late.measure(plant, 2e-3).p_enu[0, 0] == pytest.approx(0.1)  # one period later


def test_bias_is_drawn_per_vehicle_and_walks_and_bad_values_are_refused():
    plant = Plant([NOMINAL] * 2, x0=hover_state([NOMINAL] * 2, 2), ground=False)
    sens = Sensors(SensorConfig(gyro_bias_std_rad_s=0.01, gyro_bias_walk_rad_s_per_sqrt_s=0.1), 2, seed=3)
    w0 = sens.reset(plant).omega_flu.copy()
    assert np.all(np.abs(w0) > 0) and not np.allclose(w0[0], w0[1])
    w1 = sens.measure(plant, 1.0).omega_flu.copy()
    assert np.max(np.abs(w1 - w0)) > 0.01                                # walked by ~0.1 rad/s in 1 s
    with pytest.raises(SensorError, match="delay_steps: must be an integer >= 0"):
        SensorConfig(delay_steps=-1)
    with pytest.raises(ProtocolError, match="unknown 'nope'"):
        get_protocol("nope")


def test_ramped_onset_has_no_jump_and_reaches_the_paper_amplitude():
    ramp, step = get_protocol("realistic_ramp"), get_protocol("realistic")
    d_ramp, d_step = ramp.paper_disturbance(0.5, 15.0), step.paper_disturbance(0.5, 15.0)
    t0 = 15.0 + 1e-6
    assert np.linalg.norm(d_ramp.evaluate(t0)[0]) < 1e-6 < np.linalg.norm(d_step.evaluate(t0)[0])
    assert d_ramp.evaluate(20.0)[0] == pytest.approx(d_step.evaluate(20.0)[0])


@pytest.mark.parametrize("name", list(PROTOCOLS))
def test_adaptive_mrise_flies_every_protocol(name):
    proto = get_protocol(name)
    traj = from_spec("helix:z=2")
    offset = proto.offset_s(traj)
    res = simulate(make_controller("amrise", NOMINAL), traj, true_params=NOMINAL, duration_s=20.0 + offset,
                   sensors=proto.sensors, start=proto.start, windows=((10.0 + offset, 20.0 + offset),),
                   disturbance=proto.paper_disturbance(0.5, 15.0, offset), record_every=0, signals_every=0)
    assert not res.diverged[0]
    rms = next(iter(res.metrics.values()))["pos_rms_m"][0]
    assert rms < 0.05, f"{name}: {rms * 100:.2f} cm"
