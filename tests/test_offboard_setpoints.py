"""Command -> MAVLink setpoint, checked on the wire and against the plant's own decoder (sitl_plant.setpoints)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from mavlink_bridge import Link, mavlink
from offboard.controllers.base import Command
from offboard.flight.core.setpoints import NonFiniteCommand, SetpointEncoder, SetpointMode
from sitl_plant import setpoints as plant_setpoints
from sitl_plant.onboard import SP_CONTROLS, SP_RATES, SP_THRUST
from sitl_plant.vehicle.mixer import Mixer
from sitl_plant.vehicle.params import load_vehicle

NOMINAL = load_vehicle("os4")


def command(thrust=6.4, torque=(0.01, -0.02, 0.003), rates=(0.3, -0.2, 0.1)) -> Command:
    """A command as a controller builds it: the wrench and its mix by the nominal mixer (the encoder sends the mix)."""
    u, sat = Mixer(NOMINAL).motor_speeds(np.array([thrust]), np.array([torque]))
    return Command(thrust_n=np.array([thrust]), torque_flu_nm=np.array([torque]),
                   motor_speed_cmd_rad_s=u, saturated=sat,
                   q_sp_enu_flu=np.array([[1.0, 0.0, 0.0, 0.0]]), rates_sp_flu=np.array([rates]))


def on_the_wire(msg):
    """Encode with one Link and decode with another, as the plant receives it (float32 fields)."""
    (out,) = Link(1, 1).receive_datagram(Link(245, 190).encode(msg))
    return out


def test_actuator_controls_reach_the_plant_as_the_nominal_wrench():
    enc = SetpointEncoder(SetpointMode.ACTUATOR, NOMINAL)
    msg = on_the_wire(enc.command(command(), 123456))
    assert isinstance(msg, mavlink.MAVLink_set_actuator_control_target_message)
    assert msg.time_usec == 123456 and (msg.target_system, msg.target_component) == (1, 1)
    sp = plant_setpoints.actuator_target(msg)
    assert isinstance(sp, plant_setpoints.Setpoint)
    thrust, torque = Mixer(NOMINAL).denormalise(sp.values[SP_CONTROLS][None, :])
    assert thrust[0] == pytest.approx(6.4, rel=1e-6)
    np.testing.assert_allclose(torque[0], [0.01, -0.02, 0.003], rtol=1e-5)


def test_actuator_controls_use_px4_frd_signs():
    enc = SetpointEncoder(SetpointMode.ACTUATOR, NOMINAL)
    roll, pitch, yaw, thrust = enc.actuator_controls(command(torque=(0.1, 0.1, 0.01)))[:4]
    assert roll > 0 and pitch < 0 and yaw < 0
    # PX4 output semantics: the thrust control is the mean output, about sqrt(T / (4 K_T u_max^2)) for small torques.
    assert thrust == pytest.approx(math.sqrt(6.4 / enc.max_thrust_n), rel=1e-2)


def test_actuator_controls_are_desaturated_into_the_message_ranges():
    enc = SetpointEncoder(SetpointMode.ACTUATOR, NOMINAL)
    controls = enc.actuator_controls(command(thrust=1e3, torque=(50.0, -50.0, 5.0)))
    # The nominal mixer's desaturation: yaw dropped, thrust to the middle of the band, full roll and pitch.
    assert controls == pytest.approx([0.5, 0.5, 0.0, 0.5, 0.0, 0.0, 0.0, 0.0], abs=1e-12)
    assert isinstance(plant_setpoints.actuator_target(on_the_wire(enc.command(command(thrust=-1.0), 1))),
                      plant_setpoints.Setpoint)


def test_body_rates_and_normalised_thrust_for_px4_1_14():
    enc = SetpointEncoder(SetpointMode.RATES, NOMINAL)
    msg = on_the_wire(enc.command(command(), 8_004_999))
    assert isinstance(msg, mavlink.MAVLink_set_attitude_target_message)
    assert msg.type_mask == 128 and msg.time_boot_ms == 8004
    assert (msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate) == pytest.approx((0.3, 0.2, -0.1))
    max_thrust = 4 * NOMINAL.thrust_coeff_n_s2_per_rad2 * NOMINAL.motor_speed_max_rad_s ** 2
    assert msg.thrust == pytest.approx(math.sqrt(6.4 / max_thrust), rel=1e-6)     # rotor speed linear in thrust
    sp = plant_setpoints.attitude_target(msg)
    np.testing.assert_allclose(sp.values[SP_RATES], [0.3, -0.2, 0.1], rtol=1e-6)
    assert sp.values[SP_THRUST] == pytest.approx(math.sqrt(6.4 / max_thrust), rel=1e-6)
    # the plant's mixer turns it back into 6.4 N at zero torque
    u, _ = Mixer(NOMINAL).motor_speeds_from_normalised(np.array([[0.0, 0.0, 0.0, sp.values[SP_THRUST]]]))
    assert Mixer(NOMINAL).wrench(u)[0][0] == pytest.approx(6.4, rel=1e-6)


def test_idle_setpoints_are_valid_proof_of_life_with_zero_thrust():
    for mode, decode in ((SetpointMode.ACTUATOR, plant_setpoints.actuator_target),
                         (SetpointMode.RATES, plant_setpoints.attitude_target)):
        sp = decode(on_the_wire(SetpointEncoder(mode, NOMINAL).idle(4000)))
        assert isinstance(sp, plant_setpoints.Setpoint)
        assert np.nansum(np.abs(sp.values)) == 0.0


BAD = {"thrust": dict(thrust=math.nan), "torque": dict(torque=(0.0, math.inf, 0.0)),
       "rates": dict(rates=(math.nan, 0.0, 0.0))}


@pytest.mark.parametrize("mode, field", [(SetpointMode.ACTUATOR, "thrust"), (SetpointMode.ACTUATOR, "torque"),
                                         (SetpointMode.RATES, "thrust"), (SetpointMode.RATES, "rates")])
def test_a_non_finite_command_is_never_encoded(mode, field):
    with pytest.raises(NonFiniteCommand), np.errstate(invalid="ignore"):
        SetpointEncoder(mode, NOMINAL).command(command(**BAD[field]), 0)


@pytest.mark.parametrize("mode, field", [(SetpointMode.ACTUATOR, "rates"), (SetpointMode.RATES, "torque")])
def test_a_field_the_mode_does_not_send_does_not_matter(mode, field):
    assert SetpointEncoder(mode, NOMINAL).command(command(**BAD[field]), 0) is not None


@pytest.mark.parametrize("mode", list(SetpointMode))
def test_repeat_resends_the_last_command_with_a_new_stamp_and_idle_before_any(mode):
    enc = SetpointEncoder(mode, NOMINAL)
    assert on_the_wire(enc.repeat(4000)).to_dict() == on_the_wire(enc.idle(4000)).to_dict()
    first = on_the_wire(enc.command(command(), 4000)).to_dict()
    again = on_the_wire(enc.repeat(8000)).to_dict()
    stamp = "time_usec" if mode is SetpointMode.ACTUATOR else "time_boot_ms"
    assert again.pop(stamp) == (8000 if mode is SetpointMode.ACTUATOR else 8)
    first.pop(stamp)
    assert again == first
    with pytest.raises(NonFiniteCommand):
        enc.command(command(thrust=math.nan), 12000)
    assert on_the_wire(enc.repeat(12000)).to_dict() | {stamp: 0} == first | {stamp: 0}, "a refused command is not kept"


def test_a_stale_telemetry_hold_keeps_the_thrust_with_zero_torques_or_the_last_rates_setpoint():
    enc = SetpointEncoder(SetpointMode.ACTUATOR, NOMINAL)
    assert on_the_wire(enc.hold(4000)).to_dict() == on_the_wire(enc.idle(4000)).to_dict()   # nothing sent yet
    sent = on_the_wire(enc.command(command(), 4000)).controls
    held = on_the_wire(enc.hold(8000))
    assert held.time_usec == 8000 and list(held.controls[:3]) == [0.0, 0.0, 0.0]
    assert list(held.controls[3:]) == list(sent[3:]) and sent[0] != 0.0     # the thrust (and the unused rest) kept
    rates = SetpointEncoder(SetpointMode.RATES, NOMINAL)
    first = on_the_wire(rates.command(command(), 4000)).to_dict()
    assert on_the_wire(rates.hold(4000)).to_dict() == first                  # the vehicle's rate loop holds it
