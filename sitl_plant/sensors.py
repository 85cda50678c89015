"""The plant's IMU, magnetometer and barometer as HIGHRES_IMU reports them (pure, seeded, no I/O).

PX4's HIGHRES_IMU (streams/HIGHRES_IMU.hpp) carries the *bias-corrected* accelerometer and gyro of the primary
IMU. The model here is what is left after that correction: white noise per sample plus a residual bias that
starts at `*_bias` and random-walks. Inputs are the plant's ideal signals in body FLU (specific force [m/s^2],
rates [rad/s]); outputs stay in FLU, the FRD conversion is mavlink_bridge.frames' business.

Magnetometer: a constant earth field (Zurich, where PX4 SITL's default home is) rotated into the body.
Barometer: the ISA standard atmosphere at the AMSL altitude. Both are sampled at their own rate, so
`fields_updated` says honestly which of them are new in a given HIGHRES_IMU (bits 0-5 accel and gyro always,
6-8 mag, 9/11/12 baro, as the PX4 stream sets them; bit 10, differential pressure, never: no airspeed sensor).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sitl_plant.vehicle.jit_cache import njit
from sitl_plant.vehicle.rotations import quat_to_rotmat

Vec3 = tuple[float, float, float]

# Earth field at 47.40 N 8.55 E (WMM2020, 2025), world ENU [gauss]: 0.0094 E, 0.2160 N, 0.4240 down.
EARTH_FIELD_ENU_GAUSS = np.array([0.0094, 0.2160, -0.4240])
# ISA troposphere (ICAO Doc 7488): p = p0 (1 - L h / T0)^(g M / (R L)).
_P0_PA, _T0_K, _LAPSE_K_PER_M, _ISA_EXP = 101325.0, 288.15, 0.0065, 5.25588

FIELDS_ACCEL_GYRO = 0b111111        # bits 0-5: xacc..zgyro
FIELDS_MAG = 0b111 << 6             # bits 6-8: xmag..zmag
FIELDS_BARO = (1 << 9) | (1 << 11) | (1 << 12)   # abs_pressure, pressure_alt, temperature

MAG_RATE_HZ = 100.0                 # PX4 SITL magnetometer rate (gz plugin default)
BARO_RATE_HZ = 50.0                 # PX4 SITL barometer rate


@dataclass(frozen=True)
class ImuNoise:
    """Noise of the bias-corrected IMU, per sample (standard deviations), and its residual bias."""

    accel_noise_m_s2: float = 0.02          # white noise on each specific-force sample [m/s^2]
    gyro_noise_rad_s: float = 0.002         # white noise on each rate sample [rad/s]
    accel_bias_m_s2: Vec3 = (0.0, 0.0, 0.0)  # residual accelerometer bias at t = 0, body FLU [m/s^2]
    gyro_bias_rad_s: Vec3 = (0.0, 0.0, 0.0)  # residual gyro bias at t = 0, body FLU [rad/s]
    accel_bias_walk_m_s2_per_sqrt_s: float = 0.0   # bias random walk [m/s^2 / sqrt(s)]
    gyro_bias_walk_rad_s_per_sqrt_s: float = 0.0   # bias random walk [rad/s / sqrt(s)]
    mag_noise_gauss: float = 0.002
    baro_noise_pa: float = 1.0


@dataclass(frozen=True)
class ImuSample:
    """One HIGHRES_IMU worth of measurements, body FLU."""

    vectors_flu: np.ndarray       # (3, 3): rows accel [m/s^2], gyro [rad/s], mag [gauss]
    abs_pressure_hpa: float
    pressure_alt_m: float
    temperature_c: float
    fields_updated: int

    @property
    def accel_flu_m_s2(self) -> np.ndarray:
        return self.vectors_flu[0]

    @property
    def gyro_flu_rad_s(self) -> np.ndarray:
        return self.vectors_flu[1]


def isa_pressure_pa(alt_amsl_m: float) -> float:
    # The troposphere formula reaches zero pressure at 44.3 km; clamped there, so that an absurd altitude never
    # raises a negative base to a fractional power.
    return _P0_PA * max(1.0 - _LAPSE_K_PER_M * alt_amsl_m / _T0_K, 0.0) ** _ISA_EXP


def isa_altitude_m(pressure_pa: float) -> float:
    return _T0_K / _LAPSE_K_PER_M * (1.0 - (pressure_pa / _P0_PA) ** (1.0 / _ISA_EXP))


@njit(cache=True)
def _imu_vectors(f, w, q, acc_bias, gyro_bias, z, acc_noise, gyro_noise, mag_noise, mag_due, mag_prev, out):
    """out (3, 3) = accel, gyro, mag (FLU); the mag is the earth field rotated into the body when due, else kept."""
    for i in range(3):
        out[0, i] = f[i] + acc_bias[i] + z[i] * acc_noise
        out[1, i] = w[i] + gyro_bias[i] + z[3 + i] * gyro_noise
    if mag_due:
        r = quat_to_rotmat(q)
        for i in range(3):
            field = r[0, i] * EARTH_FIELD_ENU_GAUSS[0] + r[1, i] * EARTH_FIELD_ENU_GAUSS[1] \
                + r[2, i] * EARTH_FIELD_ENU_GAUSS[2]
            out[2, i] = field + z[6 + i] * mag_noise
    else:
        for i in range(3):
            out[2, i] = mag_prev[i]


# Standard normals are drawn in blocks of rows, one row per sample whatever is sampled (so the noise of one sensor
# does not depend on the rates of the others): accel 0:3, gyro 3:6, mag 6:9, accel walk 9:12, gyro walk 12:15, baro 15.
_ROW, _BLOCK_ROWS = 16, 256


class Sensors:
    """Seeded sensor model; call `sample` with nondecreasing simulated times."""

    def __init__(self, noise: ImuNoise, seed: int) -> None:
        self.noise = noise
        self._rng = np.random.default_rng(seed)
        self._accel_bias = np.array(noise.accel_bias_m_s2, dtype=float)
        self._gyro_bias = np.array(noise.gyro_bias_rad_s, dtype=float)
        self._walk = noise.accel_bias_walk_m_s2_per_sqrt_s > 0 or noise.gyro_bias_walk_rad_s_per_sqrt_s > 0
        self._t_last: float | None = None
        self._mag_t = -math.inf
        self._baro_t = -math.inf
        self._mag = EARTH_FIELD_ENU_GAUSS.copy()
        self._baro = (0.0, 0.0, 15.0)
        self._block = np.empty((0, _ROW))
        self._row = 0

    def _normals(self) -> np.ndarray:
        if self._row >= self._block.shape[0]:
            self._block, self._row = self._rng.standard_normal((_BLOCK_ROWS, _ROW)), 0
        self._row += 1
        return self._block[self._row - 1]

    def sample(self, t: float, specific_force_flu: np.ndarray, omega_flu: np.ndarray, q_enu_flu: np.ndarray,
               alt_amsl_m: float) -> ImuSample:
        """Measurements at time t [s] from the true specific force, rates, attitude and AMSL altitude."""
        n = self.noise
        z = self._normals()
        if self._walk and self._t_last is not None and t > self._t_last:
            root_dt = math.sqrt(t - self._t_last)
            self._accel_bias += z[9:12] * (n.accel_bias_walk_m_s2_per_sqrt_s * root_dt)
            self._gyro_bias += z[12:15] * (n.gyro_bias_walk_rad_s_per_sqrt_s * root_dt)
        self._t_last = t
        mag_due = t - self._mag_t >= 1.0 / MAG_RATE_HZ - 1e-9
        out = np.empty((3, 3))
        _imu_vectors(specific_force_flu, omega_flu, np.ascontiguousarray(q_enu_flu), self._accel_bias,
                     self._gyro_bias, z, n.accel_noise_m_s2, n.gyro_noise_rad_s, n.mag_noise_gauss, mag_due,
                     self._mag, out)
        fields = FIELDS_ACCEL_GYRO
        if mag_due:
            self._mag_t = t
            self._mag = out[2].copy()
            fields |= FIELDS_MAG
        if t - self._baro_t >= 1.0 / BARO_RATE_HZ - 1e-9:
            self._baro_t = t
            p = isa_pressure_pa(alt_amsl_m) + z[15] * n.baro_noise_pa
            temp_c = _T0_K - _LAPSE_K_PER_M * alt_amsl_m - 273.15
            self._baro = (p * 0.01, isa_altitude_m(p), temp_c)
            fields |= FIELDS_BARO
        return ImuSample(out, self._baro[0], self._baro[1], self._baro[2], fields)
