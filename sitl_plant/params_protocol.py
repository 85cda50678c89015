"""The PX4 parameters the plant really has, and the MAVLink parameter protocol over them (pure, no I/O).

Every parameter here changes what the plant does: the commander's timers and failsafe action, the flight tasks'
speeds, every gain of the on-board position / attitude / rate loops (`sitl_plant.vehicle.px4_control`, whose field
names are the PX4 names in lower case) and the simulated battery (BAT1_*, sitl_plant.battery). MAV_SYS_ID and MAV_TYPE are read-only (PX4 applies them after a reboot).

Protocol (https://mavlink.io/en/services/parameter.html, PX4 `mavlink_parameters.cpp`):
- PARAM_REQUEST_LIST: one PARAM_VALUE per parameter, param_index 0..param_count-1 in name order;
- PARAM_REQUEST_READ: by param_index when it is >= 0, else by param_id; an unknown one gets no answer (PX4);
- PARAM_SET: the new value is applied and echoed in a PARAM_VALUE; a refused value (unknown type, out of range,
  read-only) is answered with the unchanged value and a STATUSTEXT, which is how the protocol says "no".
Integer parameters travel byte-wise in the float field, as PX4 sends them (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_
BYTEWISE): the int32's four bytes reinterpreted as a float32. A pymavlink client decodes them with
`struct.unpack("<i", struct.pack("<f", value))[0]`.
"""
from __future__ import annotations

import dataclasses
import math
import struct
from dataclasses import dataclass
from typing import Callable

from mavlink_bridge import px4
from mavlink_bridge.codec import mavlink
from sitl_plant.commander import CommanderParams, FailsafeAction
from sitl_plant.navigator import NavParams
from sitl_plant.vehicle.px4_control import (AttitudeGains, PositionGains, Px4ControlError, RateGains,
                                            pack_attitude_gains, pack_position_gains, pack_rate_gains)

REAL32, INT32 = mavlink.MAV_PARAM_TYPE_REAL32, mavlink.MAV_PARAM_TYPE_INT32
MAV_PARAM_ERROR_TYPE_MISMATCH = 7    # in MAVLink's development.xml, not yet in pymavlink's common dialect


class ParamError(ValueError):
    """A start-up parameter value that cannot be used; one line `params.NAME: problem`."""


@dataclass(frozen=True)
class ParamSpec:
    name: str
    default: float
    kind: int = REAL32                  # MAV_PARAM_TYPE
    minimum: float = -math.inf
    maximum: float = math.inf
    read_only: bool = False
    choices: tuple[int, ...] = ()       # allowed values of an enum parameter
    unit: str = ""

    def problem(self, value: object) -> str | None:
        """Why `value` is not acceptable, or None."""
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            return f"expected a finite number, got {value!r}"
        if self.kind == INT32 and value != int(value):
            return f"expected an integer, got {value!r}"
        if self.choices and int(value) not in self.choices:
            return f"expected one of {', '.join(map(str, self.choices))}, got {value!r}"
        if not self.minimum <= value <= self.maximum:
            return f"must be in [{self.minimum:g}, {self.maximum:g}] {self.unit}".rstrip() + f", got {value!r}"
        return None


# Flight-task parameters (PX4 mc_pos_control / navigator params): speeds of the Land and Takeoff modes.
MPC_LAND_SPEED = 0.7        # [m/s] landing descent speed below MPC_LAND_ALT2 (v1.13 default)
MPC_LAND_ALT1 = 10.0        # [m] above this height Land descends at MPC_Z_VEL_MAX_DN
MPC_LAND_ALT2 = 5.0         # [m] below this height Land descends at MPC_LAND_SPEED
MPC_TKO_SPEED = 1.5         # [m/s] takeoff climb speed
MIS_TAKEOFF_ALT = 2.5       # [m] takeoff altitude above home when NAV_TAKEOFF gives none
# The navigator's (sitl_plant.navigator): PX4 v1.14 defaults (navigator_params.c, rtl_params.c,
# mc_pos_control_params.c).
NAV_DEFAULTS = NavParams()
# The simulated battery (sitl_plant.battery): a 3S 2200 mAh pack, PX4 v1.13's cell voltages. PX4's own defaults
# for capacity and resistance are -1 ("unknown", "estimate"); a simulation needs the true values.
BAT1_N_CELLS = 3
BAT1_CAPACITY = 2200.0      # [mAh]
BAT1_V_CHARGED = 4.05       # [V] per cell, full
BAT1_V_EMPTY = 3.5          # [V] per cell, empty (under no load)
BAT1_R_INTERNAL = 0.05      # [Ohm] the whole pack


def _gain_specs(cls) -> list[ParamSpec]:
    """One REAL32 parameter per gain field (PX4 name = field name upper case), default = PX4 v1.13's."""
    specs = []
    for f in dataclasses.fields(cls):
        hi = 1.0 if f.name in ("mpc_thr_min", "mpc_thr_max", "mpc_thr_xy_marg", "mc_yaw_weight") else 1000.0
        if f.name == "mpc_tiltmax_air":
            hi = 89.0
        specs.append(ParamSpec(f.name.upper(), f.default, minimum=0.0, maximum=hi))
    return specs


def _all_specs() -> dict[str, ParamSpec]:
    c = CommanderParams()
    specs = [
        ParamSpec("COM_OF_LOSS_T", c.of_loss_t_s, minimum=0.0, maximum=60.0, unit="s"),
        ParamSpec("COM_OBL_RC_ACT", int(c.failsafe_action), INT32, choices=tuple(int(a) for a in FailsafeAction)),
        ParamSpec("COM_FAIL_ACT_T", c.failsafe_hold_delay_s, minimum=0.0, maximum=300.0, unit="s"),
        ParamSpec("COM_DISARM_LAND", c.disarm_land_s, minimum=-1.0, maximum=20.0, unit="s"),
        ParamSpec("COM_DISARM_PRFLT", c.disarm_preflight_s, minimum=-1.0, maximum=20.0, unit="s"),
        ParamSpec("MPC_LAND_SPEED", MPC_LAND_SPEED, minimum=0.1, maximum=5.0, unit="m/s"),
        ParamSpec("MPC_LAND_ALT1", MPC_LAND_ALT1, minimum=0.0, maximum=122.0, unit="m"),
        ParamSpec("MPC_LAND_ALT2", MPC_LAND_ALT2, minimum=0.0, maximum=122.0, unit="m"),
        ParamSpec("MPC_TKO_SPEED", MPC_TKO_SPEED, minimum=0.1, maximum=5.0, unit="m/s"),
        ParamSpec("MIS_TAKEOFF_ALT", MIS_TAKEOFF_ALT, minimum=0.0, maximum=100.0, unit="m"),
        ParamSpec("NAV_ACC_RAD", NAV_DEFAULTS.acc_rad_m, minimum=0.05, maximum=200.0, unit="m"),
        ParamSpec("NAV_MC_ALT_RAD", NAV_DEFAULTS.mc_alt_rad_m, minimum=0.05, maximum=5.0, unit="m"),
        ParamSpec("MPC_XY_CRUISE", NAV_DEFAULTS.xy_cruise_m_s, minimum=3.0, maximum=20.0, unit="m/s"),
        ParamSpec("MPC_Z_V_AUTO_UP", NAV_DEFAULTS.z_v_auto_up_m_s, minimum=0.5, maximum=8.0, unit="m/s"),
        ParamSpec("MPC_Z_V_AUTO_DN", NAV_DEFAULTS.z_v_auto_dn_m_s, minimum=0.5, maximum=4.0, unit="m/s"),
        ParamSpec("MPC_ACC_HOR", NAV_DEFAULTS.acc_hor_m_s2, minimum=2.0, maximum=15.0, unit="m/s^2"),
        ParamSpec("MPC_ACC_UP_MAX", NAV_DEFAULTS.acc_up_m_s2, minimum=2.0, maximum=15.0, unit="m/s^2"),
        ParamSpec("MPC_ACC_DOWN_MAX", NAV_DEFAULTS.acc_down_m_s2, minimum=2.0, maximum=15.0, unit="m/s^2"),
        ParamSpec("RTL_RETURN_ALT", NAV_DEFAULTS.rtl_return_alt_m, minimum=0.0, maximum=150.0, unit="m"),
        ParamSpec("RTL_DESCEND_ALT", NAV_DEFAULTS.rtl_descend_alt_m, minimum=2.0, maximum=100.0, unit="m"),
        ParamSpec("RTL_LAND_DELAY", NAV_DEFAULTS.rtl_land_delay_s, minimum=-1.0, maximum=300.0, unit="s"),
        # PX4's hover thrust estimator converges to the true value; the plant's position loop starts there.
        ParamSpec("MPC_THR_HOVER", 0.5, minimum=0.05, maximum=0.95),
        ParamSpec("BAT1_N_CELLS", BAT1_N_CELLS, INT32, minimum=1, maximum=16),
        ParamSpec("BAT1_CAPACITY", BAT1_CAPACITY, minimum=1.0, maximum=100000.0, unit="mAh"),
        ParamSpec("BAT1_V_CHARGED", BAT1_V_CHARGED, minimum=2.5, maximum=5.0, unit="V"),
        ParamSpec("BAT1_V_EMPTY", BAT1_V_EMPTY, minimum=2.5, maximum=4.5, unit="V"),
        ParamSpec("BAT1_R_INTERNAL", BAT1_R_INTERNAL, minimum=0.0, maximum=0.2, unit="Ohm"),
        ParamSpec("MAV_SYS_ID", px4.PX4_SYSID, INT32, minimum=1, maximum=250, read_only=True),
        ParamSpec("MAV_TYPE", mavlink.MAV_TYPE_QUADROTOR, INT32, minimum=0, maximum=255, read_only=True),
    ]
    specs += _gain_specs(PositionGains) + _gain_specs(AttitudeGains) + _gain_specs(RateGains)
    return {s.name: s for s in sorted(specs, key=lambda s: s.name)}


PARAM_SPECS: dict[str, ParamSpec] = _all_specs()


def encode_value(spec: ParamSpec, value: float) -> float:
    """The float32 that goes in param_value: the number itself, or an int32's bytes (PX4 byte-wise encoding)."""
    if spec.kind == INT32:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(value)


def decode_value(spec: ParamSpec, wire: float) -> float:
    if spec.kind == INT32:
        return float(struct.unpack("<i", struct.pack("<f", wire))[0])
    return float(wire)


class ParamStore:
    """Current values of every parameter; `on_change(name, value)` is called after a successful set."""

    def __init__(self, initial: dict[str, float] | None = None,
                 on_change: Callable[[str, float], None] | None = None) -> None:
        self.values = {name: float(spec.default) for name, spec in PARAM_SPECS.items()}
        self.names = list(PARAM_SPECS)               # index order = name order
        self.on_change = on_change
        for name, value in (initial or {}).items():
            problem = self.set(name, value, startup=True)
            if problem:
                raise ParamError(f"params.{name}: {problem}")

    def set(self, name: str, value: float, *, startup: bool = False) -> str | None:
        """Set one parameter; returns why it was refused, or None. `startup` may set read-only ones."""
        spec = PARAM_SPECS.get(name)
        if spec is None:
            return "unknown parameter"
        if spec.read_only and not startup:
            return "read-only (applied after a reboot on PX4)"
        problem = spec.problem(value) or self._gains_problem(name, value)
        if problem:
            return problem
        self.values[name] = float(value)
        if self.on_change is not None:
            self.on_change(name, float(value))
        return None

    def _gains_problem(self, name: str, value: float) -> str | None:
        """Cross-field rules of the loops (e.g. MPC_THR_MIN < MPC_THR_MAX), checked by packing the candidate, and
        of the battery's cell voltages."""
        trial = dict(self.values, **{name: float(value)})
        if trial["BAT1_V_CHARGED"] <= trial["BAT1_V_EMPTY"]:
            return "BAT1_V_CHARGED must be above BAT1_V_EMPTY"
        try:
            pack_position_gains(gains(PositionGains, trial))
            pack_attitude_gains(gains(AttitudeGains, trial))
            pack_rate_gains(gains(RateGains, trial))
        except Px4ControlError as exc:
            return str(exc).split(": ", 2)[-1]
        return None

    # --- the protocol ------------------------------------------------------------------------------------------
    def value_message(self, name: str) -> mavlink.MAVLink_param_value_message:
        spec = PARAM_SPECS[name]
        return mavlink.MAVLink_param_value_message(name.encode(), encode_value(spec, self.values[name]), spec.kind,
                                                   len(self.names), self.names.index(name))

    def read(self, param_id: str, param_index: int) -> str | None:
        """The name PARAM_REQUEST_READ asks for (by index when >= 0), or None if there is no such parameter."""
        if param_index >= 0:
            return self.names[param_index] if param_index < len(self.names) else None
        return param_id if param_id in PARAM_SPECS else None

    def handle_set(self, param_id: str, wire_value: float, param_type: int) -> tuple[str | None, str | None]:
        """PARAM_SET -> (name to echo in a PARAM_VALUE or None if unknown, refusal text or None)."""
        name, refusal, _ = self.handle_set_error(param_id, wire_value, param_type)
        return name, refusal

    def handle_set_error(self, param_id: str, wire_value: float,
                         param_type: int) -> tuple[str | None, str | None, int | None]:
        """`handle_set` and the MAV_PARAM_ERROR of a refusal (for PARAM_ERROR), None when the value was set."""
        spec = PARAM_SPECS.get(param_id)
        if spec is None:
            return None, f"param {param_id}: unknown parameter", mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST
        if param_type not in (spec.kind, 0):      # 0: some clients leave the type unset
            return (param_id, f"param {param_id}: wrong type {param_type}, expected {spec.kind}",
                    MAV_PARAM_ERROR_TYPE_MISMATCH)
        problem = self.set(param_id, decode_value(spec, wire_value))
        if problem is None:
            return param_id, None, None
        error = (mavlink.MAV_PARAM_ERROR_READ_ONLY if spec.read_only else mavlink.MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE)
        return param_id, f"param {param_id}: {problem}", error


# --- what the plant's components read --------------------------------------------------------------------------
def gains(cls, values: dict[str, float]):
    """PositionGains / AttitudeGains / RateGains from parameter values."""
    return cls(**{f.name: values[f.name.upper()] for f in dataclasses.fields(cls)})


def commander_params(values: dict[str, float]) -> CommanderParams:
    return CommanderParams(of_loss_t_s=values["COM_OF_LOSS_T"],
                           failsafe_action=FailsafeAction(int(values["COM_OBL_RC_ACT"])),
                           failsafe_hold_delay_s=values["COM_FAIL_ACT_T"],
                           disarm_land_s=values["COM_DISARM_LAND"], disarm_preflight_s=values["COM_DISARM_PRFLT"])
