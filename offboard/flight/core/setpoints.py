"""A controller `Command` as the MAVLink setpoint the vehicle takes: actuator controls or body rates + thrust.

Two modes (`--mode`):
- "actuator": SET_ACTUATOR_CONTROL_TARGET, group 0 = [roll, pitch, yaw, thrust, 0, 0, 0, 0] (PX4 <= v1.13 and our
  plant). The physical thrust [N] and torque [N m, FLU] were mixed once, by the controller's *nominal* mixer, into
  `Command.motor_speed_cmd_rad_s` u_i; PX4 SITL output semantics: outputs out_i = u_i / u_max, controls = their
  linear geometric inverse (`Mixer.realised_normalised`), so that the vehicle's mixer, out_i = t + p + y, ..., and
  its motors, u_i = u_max out_i, reproduce u_i), and the vehicle's true K_T, K_D, l turn them into the actuator uncertainty
  of the paper's (x2)/(x4). PX4's group-0
  torques are about the body FRD axes, so the torque part goes through `frames.vec_flu_to_frd` (pitch and yaw
  change sign); thrust is 0..1 along -z FRD. The values are clipped to the message's ranges (roll, pitch, yaw in
  [-1, 1], thrust in [0, 1]), the constraint PX4 v1.13's `MultirotorMixer::mix` applies first anyway; our plant
  refuses values outside them (a refused setpoint does not advance lockstep).
- "rates": SET_ATTITUDE_TARGET with type_mask 128 (attitude ignored; MAVSDK `set_attitude_rate`), body rates
  `Command.rates_sp_flu` through `frames.rates_flu_to_frd`, and the normalised thrust
  sqrt(thrust_n / (4 K_T u_max^2)) with the nominal K_T, u_max, clipped to PX4's 0..1: the output whose rotor
  speed u_max out holds thrust_n at zero torque (PX4 SITL: rotor speed linear in the output, thrust ~ out^2; the
  plant's mixer does the same), so the nominal vehicle hovers at sqrt(m g / (4 K_T u_max^2)) = MPC_THR_HOVER. A
  real vehicle with another thrust curve needs its own model here.
  The desired attitude `q_sp_enu_flu` rides along in `q` (ignored by PX4 under mask 128, shown by tools).
Each setpoint echoes the telemetry time it was computed from (docs/lockstep.md): `time_usec` of
SET_ACTUATOR_CONTROL_TARGET, `time_boot_ms` of SET_ATTITUDE_TARGET; PX4 itself ignores both.
"""
from __future__ import annotations

import enum
import math

from mavlink_bridge import frames, messages
from mavlink_bridge.codec import MAVLinkMessage
from mavlink_bridge.px4 import PX4_COMPID, PX4_SYSID
from offboard.controllers.base import Command
from sitl_plant.vehicle.mixer import Mixer
from sitl_plant.vehicle.params import VehicleParams


class NonFiniteCommand(ValueError):
    """A command with a NaN or infinite field: never sent."""


class SetpointMode(enum.Enum):
    ACTUATOR = "actuator"
    RATES = "rates"


_UNUSED_CONTROLS = (0.0, 0.0, 0.0, 0.0)   # group 0 channels 4..7 (flaps, spoilers, airbrakes, gear)


class SetpointEncoder:
    """Builds the setpoint messages of one mode for one vehicle (row 0 of a batch-first `Command`)."""

    def __init__(self, mode: SetpointMode, nominal: VehicleParams, *, target_system: int = PX4_SYSID,
                 target_component: int = PX4_COMPID) -> None:
        self.mode = mode
        self.mixer = Mixer(nominal)
        self.max_thrust_n = float(self.mixer.thrust_scale_n[0])    # 4 K_T u_max^2, the thrust of thrust = 1
        self.target = dict(target_system=target_system, target_component=target_component)
        self._last: dict | None = None      # the keyword arguments of the last command's message

    def normalised_thrust(self, thrust_n: float) -> float:
        """SET_ATTITUDE_TARGET.thrust: sqrt(thrust / nominal maximum thrust), within PX4's 0..1."""
        return math.sqrt(_clip(thrust_n / self.max_thrust_n, 0.0))

    def actuator_controls(self, cmd: Command) -> list[float]:
        """The 8 group-0 controls of `cmd`, torques in body FRD (module docstring)."""
        wrench = [float(cmd.thrust_n[0]), *cmd.torque_flu_nm[0].tolist()]
        if not _finite(wrench):              # the mixer would clamp an inf into a valid-looking command
            raise NonFiniteCommand(f"thrust {wrench[0]} N, torque {wrench[1:]} N m")
        c = self.mixer.realised_normalised(cmd.motor_speed_cmd_rad_s[:1])[0]   # the controller's own mix
        roll, pitch, yaw = frames.vec_flu_to_frd(c[:3]).tolist()
        controls = [_clip(roll, -1.0), _clip(pitch, -1.0), _clip(yaw, -1.0), _clip(float(c[3]), 0.0),
                    *_UNUSED_CONTROLS]
        if not _finite(controls):
            raise NonFiniteCommand(f"actuator controls {controls[:4]}")
        return controls

    def command(self, cmd: Command, time_usec: int) -> MAVLinkMessage:
        """The setpoint for `cmd`, echoing the telemetry time `time_usec` [us]; NonFiniteCommand if it has a NaN.
        The values are kept for `repeat`."""
        if self.mode is SetpointMode.ACTUATOR:
            self._last = dict(controls=self.actuator_controls(cmd))
        else:
            thrust = float(cmd.thrust_n[0])
            rates = frames.rates_flu_to_frd(cmd.rates_sp_flu[0]).tolist()
            if not _finite([thrust, *rates]):
                raise NonFiniteCommand(f"thrust {thrust} N, rates {rates} rad/s")
            self._last = dict(thrust=self.normalised_thrust(thrust), rates_frd=rates,
                              q_ned_frd=frames.quat_enu_flu_to_ned_frd(cmd.q_sp_enu_flu[0]))
        return self.repeat(time_usec)

    def repeat(self, time_usec: int) -> MAVLinkMessage:
        """The last command's setpoint again with a new time stamp (idle if there was none)."""
        if self._last is None:
            return self.idle(time_usec)
        if self.mode is SetpointMode.ACTUATOR:
            return messages.set_actuator_control_target(time_usec=time_usec, **self._last, **self.target)
        return messages.set_attitude_target(type_mask=messages.ATTITUDE_MASK_RATES_THRUST,
                                            time_boot_ms=time_usec // 1000, **self._last, **self.target)

    def hold(self, time_usec: int) -> MAVLinkMessage:
        """What to send while the telemetry is stale: in rates mode the last setpoint again (the vehicle's rate
        loop holds it); in actuator mode the last thrust with zero torques: a torque held open loop keeps
        accelerating the rotation, zero torque leaves the rates it had (docs/offboard-app.md, "Why it is so")."""
        if self.mode is not SetpointMode.ACTUATOR or self._last is None:
            return self.repeat(time_usec)
        controls = [0.0, 0.0, 0.0, *self._last["controls"][3:]]
        return messages.set_actuator_control_target(time_usec=time_usec, controls=controls, **self.target)

    def idle(self, time_usec: int) -> MAVLinkMessage:
        """Zero thrust, zero torque / rates: the proof-of-life stream on the ground before arming."""
        if self.mode is SetpointMode.ACTUATOR:
            return messages.set_actuator_control_target(controls=[0.0] * 8, time_usec=time_usec, **self.target)
        return messages.set_attitude_target(thrust=0.0, rates_frd=(0.0, 0.0, 0.0),
                                            type_mask=messages.ATTITUDE_MASK_RATES_THRUST,
                                            time_boot_ms=time_usec // 1000, **self.target)


def _clip(x: float, low: float) -> float:
    """x within [low, 1]."""
    return low if x < low else 1.0 if x > 1.0 else x


def _finite(values: list[float]) -> bool:
    return all(map(math.isfinite, values))
