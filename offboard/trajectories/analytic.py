"""Closed-form trajectories: hover, the paper's helix, a figure eight. All in world ENU, t [s] since the start."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from offboard.controllers.base import Reference
from offboard.trajectories.common import TrajectoryError, finite, make_reference, vec3

STANDARD_GRAVITY_M_S2 = 9.80665


@dataclass(frozen=True)
class Hover:
    """Hold a position and a yaw; every derivative is zero."""

    position_enu: tuple[float, float, float]  # [m]
    yaw: float = 0.0                          # [rad]
    name = "hover"
    duration_s = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "position_enu", tuple(vec3("hover: position_enu", self.position_enu).tolist()))
        object.__setattr__(self, "yaw", finite("hover: yaw", self.yaw))

    def sample(self, t: float) -> Reference:
        d = np.zeros((5, 3))
        d[0] = self.position_enu
        return make_reference(d, self.yaw, 0.0, 0.0)


@dataclass(frozen=True)
class Helix:
    """The paper's desired trajectory, eq. (des_tra): [3 sin t, 3 cos t, t, psi = sin t] with the defaults.

    p(t) = centre + [R sin(w t), R cos(w t), c t], psi(t) = A sin(w_psi t). Clockwise seen from above for w > 0.
    Note that with the paper's centre (0, 0, 0) the helix starts at z = 0, on the ground: lift `centre_enu`
    for a flight (e.g. (0, 0, 2)) and reach the start with `WithTakeoff`.
    """

    radius_m: float = 3.0
    omega_rad_s: float = 1.0
    climb_rate_m_s: float = 1.0
    yaw_amplitude_rad: float = 1.0
    yaw_omega_rad_s: float = 1.0
    centre_enu: tuple[float, float, float] = (0.0, 0.0, 0.0)  # [m], the axis point at t = 0
    name = "helix"
    duration_s = None

    def __post_init__(self) -> None:
        for field in ("radius_m", "omega_rad_s", "climb_rate_m_s", "yaw_amplitude_rad", "yaw_omega_rad_s"):
            object.__setattr__(self, field, finite(f"helix: {field}", getattr(self, field)))
        object.__setattr__(self, "centre_enu", tuple(vec3("helix: centre_enu", self.centre_enu).tolist()))

    def sample(self, t: float) -> Reference:
        r, w, vz = self.radius_m, self.omega_rad_s, self.climb_rate_m_s
        s, c = math.sin(w * t), math.cos(w * t)
        cx, cy, cz = self.centre_enu
        # d^k/dt^k of (R sin wt, R cos wt): R w^k times (s, c) rotated by k quarter turns. One flat array whose
        # rows the Reference views (fresh per call, so nothing aliases): 1.9 us per sample against 5.9 us for a
        # nested list copied into make_reference, a quarter of the in-process closed loop's step (bench).
        r1, r2, r3, r4 = r * w, r * w**2, r * w**3, r * w**4
        d = np.array((r * s + cx, r * c + cy, vz * t + cz, r1 * c, -r1 * s, vz, -r2 * s, -r2 * c, 0.0,
                      -r3 * c, r3 * s, 0.0, r4 * s, r4 * c, 0.0))
        a, wy = self.yaw_amplitude_rad, self.yaw_omega_rad_s
        sy = math.sin(wy * t)
        return Reference(d[0:3], d[3:6], d[6:9], d[9:12], d[12:15], a * sy, a * wy * math.cos(wy * t),
                         -a * wy**2 * sy)


@dataclass(frozen=True)
class FigureEight:
    """A 1:2 Lissajous figure eight (lemniscate of Gerono) at constant altitude and yaw.

    p(t) = centre + [X sin(w t), Y sin(2 w t), 0] with w = 2 pi / period: it crosses the centre at t = 0 and at
    half period, heading +x then -x. `FigureEight.aggressive()` picks the period for a 0.5 g lateral peak.
    """

    size_x_m: float = 2.0       # X, half the length along x [m]
    size_y_m: float = 1.0       # Y, half the width of a lobe along y [m]
    period_s: float = 12.0      # time of one full eight [s]
    centre_enu: tuple[float, float, float] = (0.0, 0.0, 2.0)  # [m], z is the altitude
    yaw: float = 0.0            # constant [rad]
    name = "figure8"
    duration_s = None

    def __post_init__(self) -> None:
        for field in ("size_x_m", "size_y_m", "period_s", "yaw"):
            object.__setattr__(self, field, finite(f"figure8: {field}", getattr(self, field)))
        object.__setattr__(self, "centre_enu", tuple(vec3("figure8: centre_enu", self.centre_enu).tolist()))
        if self.period_s <= 0:
            raise TrajectoryError(f"figure8: period_s: must be > 0, got {self.period_s!r}")
        if self.size_x_m < 0 or self.size_y_m < 0:
            raise TrajectoryError("figure8: size_x_m, size_y_m: must be >= 0")

    @classmethod
    def aggressive(cls, lateral_acc_m_s2: float = 0.5 * STANDARD_GRAVITY_M_S2, size_x_m: float = 3.0,
                   size_y_m: float = 1.5, **kwargs) -> "FigureEight":
        """The figure eight of this size whose peak horizontal acceleration is `lateral_acc_m_s2`."""
        lateral_acc_m_s2 = finite("figure8: lateral_acc_m_s2", lateral_acc_m_s2)
        if lateral_acc_m_s2 <= 0:
            raise TrajectoryError(f"figure8: lateral_acc_m_s2: must be > 0, got {lateral_acc_m_s2!r}")
        unit = cls(size_x_m, size_y_m, 2.0 * math.pi, **kwargs).peak_lateral_acc_m_s2()  # w = 1 rad/s
        if unit == 0:
            raise TrajectoryError("figure8: size_x_m, size_y_m: both zero, no acceleration to scale")
        omega = math.sqrt(lateral_acc_m_s2 / unit)  # acceleration scales with w^2
        return cls(size_x_m, size_y_m, 2.0 * math.pi / omega, **kwargs)

    def peak_lateral_acc_m_s2(self) -> float:
        """max over a period of |a_xy| [m/s^2] (dense grid of 20001 points, refined at the maximum)."""
        w = 2.0 * math.pi / self.period_s
        phase = np.linspace(0.0, 2.0 * math.pi, 20001)
        acc = w**2 * np.hypot(self.size_x_m * np.sin(phase), 4.0 * self.size_y_m * np.sin(2.0 * phase))
        k = int(np.argmax(acc))
        fine = np.linspace(phase[k] - 1e-3, phase[k] + 1e-3, 2001)
        return float(np.max(w**2 * np.hypot(self.size_x_m * np.sin(fine), 4.0 * self.size_y_m * np.sin(2 * fine))))

    def sample(self, t: float) -> Reference:
        w = 2.0 * math.pi / self.period_s
        d = np.zeros((5, 3))
        for k in range(5):
            # d^k/dt^k sin(n w t) = (n w)^k sin(n w t + k pi / 2)
            d[k, 0] = self.size_x_m * w**k * math.sin(w * t + k * math.pi / 2)
            d[k, 1] = self.size_y_m * (2 * w)**k * math.sin(2 * w * t + k * math.pi / 2)
        d[0] += self.centre_enu
        return make_reference(d, self.yaw, 0.0, 0.0)
