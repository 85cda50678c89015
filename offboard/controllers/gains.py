"""Gain files of the (adaptive) MRISE controller: TOML tables -> one frozen dataclass, validated on load.

A gain file (see `offboard/controllers/gains/*.toml`) has two top-level keys (`kinematics`, `adapt`) and the tables
`[position]`, `[attitude]`, `[command_filter]`, `[limits]`, `[antiwindup]`; the keys of each table are the
fields of `AmriseGains` that carry that section in their metadata. Names follow the paper's symbols (k1, alpha_F,
...), units are in the field comments below. Every problem raises `GainsError` with one line
`file: section.key: problem` (unknown key, missing key, wrong type, negative or out-of-range value, bad file).

Overrides (`with_overrides(k1=4.0, adapt=False)`, `make_controller(..., alpha2=30)`) use the flat field names and
go through the same validation.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

from sitl_plant.vehicle.tomlfile import read_toml

Vec3 = tuple[float, float, float]


class GainsError(ValueError):
    """A gain file or value is wrong; the message is one line naming the file, the key and the problem."""


KINEMATICS = ("consistent", "paper")
# The yaw phi_d, theta_d are solved at (docs/control-law-choices.md section 5): "measured" psi, so that a yaw
# error never turns the thrust vector away from F_V; "desired" psi_d, the paper (eq. for phi_d, theta_d, typo 11).
TILT_HEADINGS = ("measured", "desired")
_CHOICES = {"kinematics": KINEMATICS, "tilt_heading": TILT_HEADINGS}


def _g(section: str, kind: str = "float", *, lo: float = 0.0, strict: bool = False, hi: float = math.inf,
       allow_inf: bool = False, **kw):
    """A dataclass field with its file section and validation rule in the metadata."""
    meta = {"section": section, "kind": kind, "lo": lo, "strict": strict, "hi": hi, "allow_inf": allow_inf}
    return field(metadata=meta, **kw)


@dataclass(frozen=True, kw_only=True)
class AmriseGains:
    """Gains and options of the adaptive MRISE law (control-law.md sections 3-4; paper eqs. (FV), (tauomega))."""

    kinematics: str = _g("", "choice")            # "consistent": omega_dot = W Omega; "paper": omega_dot = Omega
    adapt: bool = _g("", "bool")                  # lambda-hat adaptation on (adaptive MRISE) / off (MRISE)
    tilt_heading: str = _g("", "choice", default="desired")   # TILT_HEADINGS; default the paper's psi_d
    # [position] eqs. (xi2), (eta1), (FV), (lamda1hatdot)
    k1: float = _g("position", strict=True)       # [1/s]
    k2: float = _g("position", strict=True)       # [1/s]
    alpha1: float = _g("position")                # [1/s], (alpha1 + 1) multiplies eta1 in dF_V/dt
    alpha_f: float = _g("position")               # alpha_F [1/s], multiplies ||F_V|| tanh(kappa1 eta1)
    kappa1: float = _g("position", strict=True)   # tanh slope replacing sgn(eta1) [s^2/m]
    beta1: float = _g("position")                 # adaptation gain [1/s^2]
    lambda1_0: Vec3 = _g("position", "vec3")      # lambda_hat_1(0) [m/s^3] per axis
    lambda1_min: float = _g("position", default=0.0)   # projection floor of lambda_hat_1 [m/s^3]
    lambda1_max: float = _g("position", strict=True, allow_inf=True, default=math.inf)  # cap [m/s^3]; inf = off
    sigma1: float = _g("position", default=0.0)   # sigma-leakage towards lambda1_0 [1/s]; 0 = off (the paper)
    deadzone1: float = _g("position", default=0.0)   # no adaptation of lambda_hat_1 while |eta1| <= it [m/s^3]
    # [attitude] eqs. (xi3), (xi4), (eta2), (tauomega), (lamda2hatdot)
    k3: float = _g("attitude", strict=True)       # [1/s]
    k4: float = _g("attitude", strict=True)       # [1/s]
    alpha2: float = _g("attitude")                # [1/s]
    alpha_tau: float = _g("attitude")             # alpha_tau (= the paper's alpha_Omega, typo 8) [1/s]
    kappa2: float = _g("attitude", strict=True)   # [s^2/rad]
    beta2: float = _g("attitude")                 # [1/s^2]
    lambda2_0: Vec3 = _g("attitude", "vec3")      # lambda_hat_2(0) [rad/s^3] per axis
    lambda2_min: float = _g("attitude", default=0.0)   # [rad/s^3]
    lambda2_max: float = _g("attitude", strict=True, allow_inf=True, default=math.inf)
    sigma2: float = _g("attitude", default=0.0)   # [1/s]
    deadzone2: float = _g("attitude", default=0.0)   # [rad/s^3]; at the IMU noise level of eta2 (section 12)
    # |psi - psi_d| the attitude loop sees, clipped to this [rad]; inf = off (the paper). A yaw error the mixer
    # could not correct (no yaw authority at full thrust) is otherwise integrated at its full size, and the yaw
    # overshoots once authority returns (docs/control-law-choices.md section 7)
    yaw_error_max_rad: float = _g("attitude", strict=True, allow_inf=True, default=math.inf)
    # The body torque scaled by rho = ||F_V|| / ||g e3 + a_d + K_d V / m|| (the nominal vehicle's need), low-passed
    # with this time constant [s] and kept in [1, torque_scale_max]: F_V's hover value measures the thrust
    # coefficient's shortfall, which weakens the roll and pitch torque as much (docs/control-law-choices.md
    # section 14). 0 = off (the paper)
    torque_scale_filter_s: float = _g("attitude", default=0.0)
    torque_scale_max: float = _g("attitude", lo=1.0, default=2.0)
    # [command_filter] second-order filter on phi_d, theta_d supplying their first two derivatives
    omega_n_rad_s: float = _g("command_filter", strict=True)
    zeta: float = _g("command_filter", strict=True)
    # [limits]
    tilt_max_deg: float = _g("limits", strict=True, hi=89.0)   # largest angle of F_V from world z
    thrust_acc_min_m_s2: float = _g("limits", strict=True)     # floor on F_V,z (keeps F_z > 0)
    # [antiwindup] back-calculation of F_V and tau_Omega towards what the mixer realised [1/s]; 0 = off
    back_calc_rate_1_s: float = _g("antiwindup")
    # tau_Omega clamped per axis to the nominal mixer's angular-acceleration authority (at half thrust); it binds
    # on yaw, whose authority is a tenth of roll's and nil while the thrust saturates. Off: the paper
    authority_clamp: bool = _g("antiwindup", "bool", default=False)
    # When the nominal mixer cuts the yaw torque, cut the roll and pitch torque that W^-1 adds to realise that yaw
    # too, so that roll and pitch get the Euler accelerations the law asked for (section 7). Off: the paper's
    # torque I W^-1 tau_Omega as it is, whatever part of it the mixer realises
    yaw_consistent_mix: bool = _g("antiwindup", "bool", default=False)

    def with_overrides(self, source: str = "<override>", **overrides: object) -> "AmriseGains":
        """A copy with some fields replaced, each validated like a file entry."""
        fields = _fields()
        values = {}
        for name, raw in overrides.items():
            if name not in fields:
                raise GainsError(f"{source}: {name}: unknown gain (known: {', '.join(fields)})")
            values[name] = _value(source, name, fields[name], raw)
        return _checked(dataclasses.replace(self, **values), source)


def _fields() -> dict[str, dataclasses.Field]:
    return {f.name: f for f in dataclasses.fields(AmriseGains)}


def _key(f: dataclasses.Field) -> str:
    section = f.metadata["section"]
    return f"{section}.{f.name}" if section else f.name


def _number(source: str, key: str, raw: object, meta) -> float:
    if isinstance(raw, bool) or not isinstance(raw, (int, float)):
        raise GainsError(f"{source}: {key}: expected a number, got {raw!r}")
    x = float(raw)
    if math.isnan(x) or (math.isinf(x) and not (meta["allow_inf"] and x > 0)):
        raise GainsError(f"{source}: {key}: must be finite{' or inf' if meta['allow_inf'] else ''}, got {raw!r}")
    lo, hi = meta["lo"], meta["hi"]
    if x < lo or (meta["strict"] and x == lo):
        raise GainsError(f"{source}: {key}: must be {'>' if meta['strict'] else '>='} {lo:g}, got {raw!r}")
    if x > hi:
        raise GainsError(f"{source}: {key}: must be <= {hi:g}, got {raw!r}")
    return x


def _value(source: str, name: str, f: dataclasses.Field, raw: object):
    key, meta = _key(f), f.metadata
    kind = meta["kind"]
    if kind == "bool":
        if not isinstance(raw, bool):
            raise GainsError(f"{source}: {key}: expected true or false, got {raw!r}")
        return raw
    if kind == "choice":
        if raw not in _CHOICES[name]:
            raise GainsError(f"{source}: {key}: expected one of {', '.join(map(repr, _CHOICES[name]))}, got {raw!r}")
        return raw
    if kind == "vec3":
        if isinstance(raw, (list, tuple)):
            if len(raw) != 3:
                raise GainsError(f"{source}: {key}: expected a number or a list of 3 numbers, got {raw!r}")
            return tuple(_number(source, f"{key}[{i}]", v, meta) for i, v in enumerate(raw))
        x = _number(source, key, raw, meta)
        return (x, x, x)
    return _number(source, key, raw, meta)


def _checked(g: AmriseGains, source: str) -> AmriseGains:
    """Cross-field rules."""
    for axis in ("1", "2"):
        cap, start = getattr(g, f"lambda{axis}_max"), getattr(g, f"lambda{axis}_0")
        floor = getattr(g, f"lambda{axis}_min")
        section = "position" if axis == "1" else "attitude"
        if max(start) > cap:
            raise GainsError(f"{source}: {section}.lambda{axis}_max: must be >= lambda{axis}_0 = {max(start):g}, "
                             f"got {cap:g}")
        if min(start) < floor:
            raise GainsError(f"{source}: {section}.lambda{axis}_min: must be <= lambda{axis}_0 = {min(start):g}, "
                             f"got {floor:g}")
    return g


def gains_from_dict(data: dict, source: str = "<dict>") -> AmriseGains:
    """Validate a mapping (as read from TOML) into `AmriseGains`; errors name `source` and `section.key`."""
    fields = _fields()
    sections: dict[str, dict[str, dataclasses.Field]] = {}
    for name, f in fields.items():
        sections.setdefault(f.metadata["section"], {})[name] = f
    top = sections.pop("")
    for key in data:
        if key not in top and key not in sections:
            raise GainsError(f"{source}: {key}: unknown key (known: {', '.join([*top, *sections])})")
    flat = {name: data[name] for name in top if name in data}
    for section, members in sections.items():   # problems in what is there first, then what is missing
        table = data.get(section, {})
        if not isinstance(table, dict):
            raise GainsError(f"{source}: {section}: expected a table, got {table!r}")
        for key in table:
            if key not in members:
                raise GainsError(f"{source}: {section}.{key}: unknown key (known: {', '.join(members)})")
        flat.update(table)
    values = {name: _value(source, name, f, flat[name]) for name, f in fields.items() if name in flat}
    for section in sections:
        if section not in data:
            raise GainsError(f"{source}: {section}: missing table")
    for name, f in fields.items():
        if name not in values and f.default is dataclasses.MISSING:
            raise GainsError(f"{source}: {_key(f)}: missing")
    return _checked(AmriseGains(**values), source)


SHIPPED_GAINS = ("offboard.controllers", "gains", "gain set")


def load_gains(path_or_name: str | Path) -> AmriseGains:
    """Load a gain file by path, or a shipped set by name ("amrise", "amrise_paper", "mrise")."""
    data, source = read_toml(path_or_name, GainsError, shipped=SHIPPED_GAINS)
    return gains_from_dict(data, source)
