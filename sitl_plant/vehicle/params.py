"""Vehicle parameter sets: one frozen dataclass, loaded from TOML data files with units in the key names.

A parameter file (see `sitl_plant/vehicle/*.toml`) has exactly the keys of `VehicleParams`; every key carries its
unit in its name (`mass_kg`, `thrust_coeff_n_s2_per_rad2`, ...). Loading validates every field and raises
`ParamsError` with one line `file: field: problem` for a missing, unknown, negative or non-numeric field.

Conventions (paper, section "Mathematical model", with the corrections of control-law.md section 3):
- world frame ENU (z up), body frame FLU (z up along the thrust), thrust F_i = K_T u_i^2 along body z;
- "+" rotor layout: rotor 1 at -x (rear), 2 at -y (right), 3 at +x (front), 4 at +y (left), all at distance l;
- rotors 1 and 3 spin clockwise seen from above (angular velocity -u_i e3), 2 and 4 counter-clockwise, so the
  reaction (yaw) torque is K_D (u1^2 - u2^2 + u3^2 - u4^2), the paper's yaw row;
- first-order motor lag du_i/dt = (k_tau / I_r)(u_ci - u_i), time constant tau_m = I_r / k_tau.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

from sitl_plant.vehicle.tomlfile import read_toml

Vec3 = tuple[float, float, float]


class ParamsError(ValueError):
    """A parameter file or value is wrong; the message is one line naming the file and the field."""


@dataclass(frozen=True)
class VehicleParams:
    """Physical parameters of one quadrotor. Units are in the field names."""

    name: str
    mass_kg: float                        # m
    arm_length_m: float                   # l, rotor axis to centre of mass
    inertia_kg_m2: Vec3                   # diag(Ixx, Iyy, Izz) in body FLU
    thrust_coeff_n_s2_per_rad2: float     # K_T: F_i = K_T u_i^2 [N]
    yaw_drag_coeff_nm_s2_per_rad2: float  # K_D: reaction torque K_D u_i^2 [N m]
    rotor_inertia_kg_m2: float            # I_r, one rotor about its axis
    motor_k_tau_nm_s_per_rad: float       # k_tau: du/dt = (k_tau / I_r)(u_c - u)
    drag_n_per_m_s: Vec3                  # K_d: F_d = -diag(K_d) V_enu [N]
    rot_friction_nm_per_rad2_s2: Vec3     # K_a: tau_a = -K_a o Omega o |Omega| [N m] (damping; paper typo 4 fixed)
    motor_speed_min_rad_s: float          # lower limit on the commanded speed u_ci
    motor_speed_max_rad_s: float          # upper limit on the commanded speed u_ci
    gravity_m_s2: float = 9.81

    # --- derived quantities -------------------------------------------------------------------------------------
    @property
    def weight_n(self) -> float:
        return self.mass_kg * self.gravity_m_s2

    @property
    def hover_motor_speed_rad_s(self) -> float:
        """Speed of each motor that balances gravity exactly: sqrt(m g / (4 K_T))."""
        return math.sqrt(self.weight_n / (4.0 * self.thrust_coeff_n_s2_per_rad2))

    @property
    def motor_time_constant_s(self) -> float:
        """tau_m = I_r / k_tau [s]."""
        return self.rotor_inertia_kg_m2 / self.motor_k_tau_nm_s_per_rad

    @property
    def max_thrust_n(self) -> float:
        """Total thrust with all motors at the speed limit [N]."""
        return 4.0 * self.thrust_coeff_n_s2_per_rad2 * self.motor_speed_max_rad_s ** 2

    def scaled(self, **deltas: float) -> "VehicleParams":
        """A copy with parameters multiplied by (1 + delta). Keys: see `UNCERTAIN_FIELDS`."""
        changes = {}
        for key, delta in deltas.items():
            if key not in UNCERTAIN_FIELDS:
                raise ParamsError(f"uncertainty: {key}: unknown parameter (known: {', '.join(UNCERTAIN_FIELDS)})")
            for field in UNCERTAIN_FIELDS[key]:
                value = getattr(self, field)
                if isinstance(value, tuple):
                    changes[field] = tuple(v * (1.0 + delta) for v in value)
                else:
                    changes[field] = value * (1.0 + delta)
        return dataclasses.replace(self, **changes)


# Uncertainty names (as used in scenario and config files) -> the fields each one scales.
UNCERTAIN_FIELDS: dict[str, tuple[str, ...]] = {
    "mass": ("mass_kg",),
    "inertia": ("inertia_kg_m2",),
    "thrust_coeff": ("thrust_coeff_n_s2_per_rad2",),
    "yaw_drag_coeff": ("yaw_drag_coeff_nm_s2_per_rad2",),
    "arm_length": ("arm_length_m",),
    "rotor_inertia": ("rotor_inertia_kg_m2",),
    "drag": ("drag_n_per_m_s", "rot_friction_nm_per_rad2_s2"),
    "motor_k_tau": ("motor_k_tau_nm_s_per_rad",),
}

_VECTOR_FIELDS = {"inertia_kg_m2", "drag_n_per_m_s", "rot_friction_nm_per_rad2_s2"}
_MAY_BE_ZERO = {"drag_n_per_m_s", "rot_friction_nm_per_rad2_s2", "motor_speed_min_rad_s",
                "yaw_drag_coeff_nm_s2_per_rad2"}


def _number(source: str, field: str, value: object, may_be_zero: bool) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ParamsError(f"{source}: {field}: expected a number, got {value!r}")
    x = float(value)
    if not math.isfinite(x):
        raise ParamsError(f"{source}: {field}: must be finite, got {value!r}")
    if x < 0 or (x == 0 and not may_be_zero):
        raise ParamsError(f"{source}: {field}: must be {'>= 0' if may_be_zero else '> 0'}, got {value!r}")
    return x


def params_from_dict(data: dict, source: str = "<dict>") -> VehicleParams:
    """Validate a mapping of fields (as read from TOML) into `VehicleParams`; errors name `source` and the field."""
    fields = {f.name: f for f in dataclasses.fields(VehicleParams)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ParamsError(f"{source}: {unknown[0]}: unknown field (known: {', '.join(fields)})")
    values: dict[str, object] = {}
    for name, field in fields.items():
        if name not in data:
            if field.default is not dataclasses.MISSING:
                continue
            raise ParamsError(f"{source}: {name}: missing")
        raw = data[name]
        if name == "name":
            if not isinstance(raw, str) or not raw:
                raise ParamsError(f"{source}: name: expected a non-empty string, got {raw!r}")
            values[name] = raw
        elif name in _VECTOR_FIELDS:
            if not isinstance(raw, list) or len(raw) != 3:
                raise ParamsError(f"{source}: {name}: expected a list of 3 numbers, got {raw!r}")
            values[name] = tuple(_number(source, f"{name}[{i}]", v, name in _MAY_BE_ZERO)
                                 for i, v in enumerate(raw))
        else:
            values[name] = _number(source, name, raw, name in _MAY_BE_ZERO)
    params = VehicleParams(**values)  # type: ignore[arg-type]
    if params.motor_speed_max_rad_s <= params.motor_speed_min_rad_s:
        raise ParamsError(f"{source}: motor_speed_max_rad_s: must exceed motor_speed_min_rad_s")
    try:
        max_thrust = params.max_thrust_n
    except OverflowError:                     # u_max ** 2 beyond a float: no vehicle is that fast
        raise ParamsError(f"{source}: motor_speed_max_rad_s: too large, got {params.motor_speed_max_rad_s!r}") \
            from None
    if max_thrust <= params.weight_n:
        raise ParamsError(f"{source}: motor_speed_max_rad_s: maximum thrust {params.max_thrust_n:.2f} N does not "
                          f"exceed the weight {params.weight_n:.2f} N")
    return params


def load_vehicle(path_or_name: str | Path) -> VehicleParams:
    """Load a vehicle parameter file by path, or a shipped set by name ("os4", "luukkonen")."""
    data, source = read_toml(path_or_name, ParamsError, shipped=_SHIPPED)
    return params_from_dict(data, source)


_SHIPPED = ("sitl_plant.vehicle", ".", "vehicle")   # the .toml files next to this module
DEFAULT_VEHICLE = "os4"
