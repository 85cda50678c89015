"""Injected faults of the plant, for tests (issue 9): corrupted telemetry on the offboard link, a weak motor.

Configuration (`[faults]` of the plant's file, times in plant time [s]):

    [faults]
    motor_effectiveness = [1.0, 1.0, 1.0, 0.7]   # thrust and drag-torque factor of rotors 1..4 ("+" layout)
    motor_fault_t0_s = 5.0                       # the factors apply from this time on

    [[faults.sensor]]
    message = "odometry"                         # "odometry" or "highres_imu"
    kind = "nan"                                 # "nan", "inf", "frozen" or "spike"
    t0_s = 6.0                                   # active for t0_s <= t < t0_s + duration_s
    duration_s = 0.3
    spike_m_s2 = 50.0                            # "spike" only (highres_imu): added to each accelerometer axis

- nan / inf: every float the estimator reads (ODOMETRY: position, velocity, quaternion, rates; HIGHRES_IMU:
  accelerometer and gyro) becomes NaN / +inf.
- frozen: those fields repeat the values of the first sample in the window, with fresh time stamps (a sensor
  driver that stopped updating its data but not its clock).
- spike: the accelerometer reads spike_m_s2 more on every axis (a knock, a saturating sensor).

Only the offboard link's messages are corrupted (the ground-station link stays clean, as with the `[link]`
impairments), and only what the plant sends: its own physics and on-board loops use the true state.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

from mavlink_bridge.codec import mavlink
from sitl_plant.vehicle.tomlfile import number_in

MESSAGES = {"odometry": mavlink.MAVLINK_MSG_ID_ODOMETRY, "highres_imu": mavlink.MAVLINK_MSG_ID_HIGHRES_IMU}
KINDS = ("nan", "inf", "frozen", "spike")
# The fields the offboard app's estimator uses (offboard/flight/core/estimator.py), per message.
FIELDS = {mavlink.MAVLINK_MSG_ID_ODOMETRY: ("x", "y", "z", "vx", "vy", "vz", "rollspeed", "pitchspeed", "yawspeed"),
          mavlink.MAVLINK_MSG_ID_HIGHRES_IMU: ("xacc", "yacc", "zacc", "xgyro", "ygyro", "zgyro")}
MAX_DURATION_S = 3600.0


class FaultError(ValueError):
    """A `[faults]` key or value is wrong; the message is one line `source: faults.key: problem`."""


@dataclass(frozen=True)
class SensorFault:
    message: str                      # "odometry" | "highres_imu"
    kind: str                         # "nan" | "inf" | "frozen" | "spike"
    t0_s: float
    duration_s: float
    spike_m_s2: float = 0.0

    @property
    def msgid(self) -> int:
        return MESSAGES[self.message]

    def active(self, t_s: float) -> bool:
        return self.t0_s <= t_s < self.t0_s + self.duration_s


@dataclass(frozen=True)
class Faults:
    motor_effectiveness: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    motor_fault_t0_s: float = 0.0
    sensor: tuple[SensorFault, ...] = field(default_factory=tuple)

    @property
    def motor_fault(self) -> bool:
        return any(e != 1.0 for e in self.motor_effectiveness)


class FaultInjector:
    """Corrupts the telemetry messages of the offboard link in place, as `Faults.sensor` says; counts per fault."""

    def __init__(self, faults: tuple[SensorFault, ...]) -> None:
        self.faults = faults
        self.injected = [0] * len(faults)
        self._frozen: list[tuple | None] = [None] * len(faults)
        self._ids = {f.msgid for f in faults}

    def apply(self, t_s: float, msg) -> None:
        """Corrupt `msg` (a pymavlink message about to be sent at plant time t_s) if a fault is active for it."""
        msgid = msg.get_msgId()
        if msgid not in self._ids:
            return
        for i, fault in enumerate(self.faults):
            if fault.msgid == msgid and fault.active(t_s):
                self._corrupt(i, fault, msg)
                self.injected[i] += 1

    def _corrupt(self, i: int, fault: SensorFault, msg) -> None:
        names = FIELDS[fault.msgid]
        if fault.kind in ("nan", "inf"):
            bad = math.nan if fault.kind == "nan" else math.inf
            for name in names:
                setattr(msg, name, bad)
            if fault.msgid == mavlink.MAVLINK_MSG_ID_ODOMETRY:
                msg.q = [bad] * 4
        elif fault.kind == "frozen":
            q = list(msg.q) if fault.msgid == mavlink.MAVLINK_MSG_ID_ODOMETRY else None
            if self._frozen[i] is None:
                self._frozen[i] = (tuple(getattr(msg, name) for name in names), q)
            values, q0 = self._frozen[i]
            for name, value in zip(names, values):
                setattr(msg, name, value)
            if q0 is not None:
                msg.q = list(q0)
        else:                                                  # spike
            for name in ("xacc", "yacc", "zacc"):
                setattr(msg, name, getattr(msg, name) + fault.spike_m_s2)

    def stats(self) -> list[dict]:
        return [{"message": f.message, "kind": f.kind, "t0_s": f.t0_s, "duration_s": f.duration_s,
                 "injected": n} for f, n in zip(self.faults, self.injected)]


# --- the [faults] table --------------------------------------------------------------------------------------
def _number(value: object, where: str, lo: float, hi: float, *, strict_lo: bool = False) -> float:
    return number_in(value, lo, hi, strict_lo, lambda problem: FaultError(f"{where}: {problem}"))


def _choice(value: object, where: str, choices) -> str:
    if not isinstance(value, str) or value not in choices:
        raise FaultError(f"{where}: expected one of {', '.join(choices)}, got {value!r}")
    return value


def _check_keys(table: dict, known: tuple[str, ...], where: str) -> None:
    unknown = sorted(set(table) - set(known))
    if unknown:
        raise FaultError(f"{where}.{unknown[0]}: unknown key (known: {', '.join(known)})")


def _sensor(entry: object, where: str) -> SensorFault:
    if not isinstance(entry, dict):
        raise FaultError(f"{where}: expected a table, got {entry!r}")
    _check_keys(entry, ("message", "kind", "t0_s", "duration_s", "spike_m_s2"), where)
    for key in ("message", "kind", "t0_s", "duration_s"):
        if key not in entry:
            raise FaultError(f"{where}.{key}: missing")
    message = _choice(entry["message"], f"{where}.message", tuple(MESSAGES))
    kind = _choice(entry["kind"], f"{where}.kind", KINDS)
    spike = _number(entry.get("spike_m_s2", 0.0), f"{where}.spike_m_s2", -1e6, 1e6)
    if kind == "spike" and message != "highres_imu":
        raise FaultError(f"{where}.kind: a spike is an accelerometer fault (message = \"highres_imu\")")
    if (kind == "spike") != ("spike_m_s2" in entry):
        problem = "missing" if kind == "spike" else 'only for kind = "spike"'
        raise FaultError(f"{where}.spike_m_s2: {problem}")
    return SensorFault(message, kind, _number(entry["t0_s"], f"{where}.t0_s", 0.0, 1e6),
                       _number(entry["duration_s"], f"{where}.duration_s", 0.0, MAX_DURATION_S, strict_lo=True),
                       spike)


def faults_from_dict(data: object, source: str) -> Faults:
    """The `[faults]` table of a plant configuration; FaultError("source: faults.key: problem") otherwise."""
    where = f"{source}: faults"
    if not isinstance(data, dict):
        raise FaultError(f"{where}: expected a table, got {data!r}")
    _check_keys(data, ("motor_effectiveness", "motor_fault_t0_s", "sensor"), where)
    eff = data.get("motor_effectiveness", [1.0] * 4)
    if not isinstance(eff, list) or len(eff) != 4:
        raise FaultError(f"{where}.motor_effectiveness: expected a list of 4 factors (rotors 1..4), got {eff!r}")
    factors = tuple(_number(e, f"{where}.motor_effectiveness[{i}]", 0.0, 1.0) for i, e in enumerate(eff))
    t0 = _number(data.get("motor_fault_t0_s", 0.0), f"{where}.motor_fault_t0_s", 0.0, 1e6)
    sensors = data.get("sensor", [])
    if isinstance(sensors, dict):
        sensors = [sensors]
    if not isinstance(sensors, list):
        raise FaultError(f"{where}.sensor: expected a list of [[faults.sensor]] tables, got {sensors!r}")
    return Faults(factors, t0, tuple(_sensor(e, f"{where}.sensor[{i}]") for i, e in enumerate(sensors)))
