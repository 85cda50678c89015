"""The full closed loop of (adaptive) MRISE linearised about hover, numerically, from the real step functions.

One control period of the in-process loop (`offboard.sim.simulate`) is a map z_{k+1} = F(z_k): the sensor model
samples the plant (dirty derivative of the gyro), the controller updates once (position and attitude RISE
integrators, command filter, nominal mixer), and the plant integrates the held motor command for control_dt
(RK4 at physics_dt, first-order motor lag). Everything the loop carries from one period to the next is in z:

  plant       p (3), v (3), attitude as a rotation vector about the hover attitude (3), Omega (3), rotor speeds (4)
  controller  F_V (3), tau_Omega (3), command filter phi_d, phi_d_dot, theta_d, theta_d_dot (4)
  sensors     previous gyro sample (3), filtered Omega_dot (3)
  delay       per delayed sample (the sensor model's `delay_steps`, one in the realistic protocol): the estimate
              the controller will see, p, v, a, attitude (rotation vector), Omega, Omega_dot (18)

(lambda-hat is held as a parameter: its rate beta eta tanh(kappa eta) is second order in eta, so about hover it
is a pure integrator with eigenvalue 1 that nothing feeds; the anti-windup errors are zero while unsaturated.)
The Jacobian A = dF/dz comes from central differences, all 2 D perturbed copies flown as one batch of the real
kernels. Its eigenvalues z_i are the discrete-time poles; s_i = ln(z_i) / control_dt the continuous ones. So the
zero-order hold, the control period, the motor lag, the command filter and the derivative filter are all in it,
with the coupling between the loops that the per-loop checks (offboard.controllers.gain_checks) leave out.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from offboard.controllers.amrise import S_CF, S_FV, S_TAU, AdaptiveMrise
from offboard.controllers.base import Estimate, Reference
from offboard.controllers.gains import AmriseGains
from offboard.sim.sensors import SensorConfig, Sensors
from sitl_plant.model import Plant, hover_state
from sitl_plant.vehicle.params import VehicleParams
from sitl_plant.vehicle.rotations import quat_from_euler

HOVER_ENU_M = (0.0, 0.0, 2.0)
STATE_NAMES = (*(f"p_{a}" for a in "xyz"), *(f"v_{a}" for a in "xyz"), *(f"att_{a}" for a in "xyz"),
               *(f"Omega_{a}" for a in "xyz"), *(f"u_{i}" for i in range(1, 5)),
               *(f"F_V_{a}" for a in "xyz"), *(f"tau_Omega_{a}" for a in "xyz"),
               "phi_d", "phi_d_dot", "theta_d", "theta_d_dot",
               *(f"gyro_prev_{a}" for a in "xyz"), *(f"Omega_dot_{a}" for a in "xyz"))
D = len(STATE_NAMES)   # 32: the states without a delay
DELAY_NAMES = (*(f"p_{a}" for a in "xyz"), *(f"v_{a}" for a in "xyz"), *(f"a_{a}" for a in "xyz"),
               *(f"att_{a}" for a in "xyz"), *(f"Omega_{a}" for a in "xyz"), *(f"Omega_dot_{a}" for a in "xyz"))
D_DELAY = len(DELAY_NAMES)   # 18 per delayed sample


def state_names(delay_steps: int = 0) -> tuple[str, ...]:
    """The names of z for a loop with `delay_steps` delayed samples (each delayed name prefixed `delayK_`)."""
    return STATE_NAMES + tuple(f"delay{k}_{n}" for k in range(delay_steps) for n in DELAY_NAMES)


def noise_free(sensors: SensorConfig) -> SensorConfig:
    """`sensors` without its noise and bias terms: the linearisation is about the noise-free hover (the filter,
    the delay and g stay)."""
    return dataclasses.replace(sensors, accel_noise_std_m_s2=0.0, gyro_noise_std_rad_s=0.0, accel_bias_std_m_s2=0.0,
                               gyro_bias_std_rad_s=0.0, accel_bias_walk_m_s2_per_sqrt_s=0.0,
                               gyro_bias_walk_rad_s_per_sqrt_s=0.0)
_CTRL = np.r_[S_FV:S_FV + 3, S_TAU:S_TAU + 3, S_CF:S_CF + 4]


def with_motor_lag(params: VehicleParams, tau_m_s: float) -> VehicleParams:
    """`params` with motor time constant tau_m = I_r / k_tau set to tau_m_s [s] (k_tau changed, I_r kept)."""
    return dataclasses.replace(params, motor_k_tau_nm_s_per_rad=params.rotor_inertia_kg_m2 / tau_m_s)


def hover_reference() -> Reference:
    z3 = np.zeros(3)
    return Reference(p_enu=np.array(HOVER_ENU_M), v_enu=z3, a_enu=z3.copy(), jerk_enu=z3.copy(),
                     snap_enu=z3.copy(), yaw=0.0, yaw_rate=0.0, yaw_acc=0.0)


class HoverLoop:
    """The closed-loop map F of one control period (module docstring) for a batch of states z, each row flown on
    its own true vehicle (a list of `VehicleParams`; the nominal one when None). Only parameters that leave the
    hover point where it is may differ from the nominal ones (the motor lag: `with_motor_lag`; the inertia:
    `loop_stability.with_attitude_effectiveness`); `linearise`
    reports how far z0 is from a fixed point. The sensor model's noise is left out (`noise_free`); its delay
    (`delay_steps` samples) is in z."""

    def __init__(self, gains: AmriseGains, nominal: VehicleParams, *, control_dt: float = 2e-3,
                 physics_dt: float = 1e-3, sensors: SensorConfig = SensorConfig()) -> None:
        self.gains, self.nominal = gains, nominal
        self.control_dt, self.physics_dt, self.sensors = control_dt, physics_dt, noise_free(sensors)
        self.n_sub = int(round(control_dt / physics_dt))
        self.ref = hover_reference()
        self.delay_steps = self.sensors.delay_steps
        self.d = D + D_DELAY * self.delay_steps

    @property
    def state_names(self) -> tuple[str, ...]:
        return state_names(self.delay_steps)

    def equilibrium(self, true: VehicleParams | None = None) -> np.ndarray:
        """z at hover: the true vehicle's hover motor speed, F_V = g e3 (nominal), everything else zero; each
        delayed sample the estimate at hover (its measured acceleration from the sensor model)."""
        z = np.zeros(self.d)
        z[0:3] = HOVER_ENU_M
        z[12:16] = (true or self.nominal).hover_motor_speed_rad_s
        z[18] = self.nominal.gravity_m_s2
        if self.delay_steps:
            x = hover_state([true or self.nominal], 1, HOVER_ENU_M)
            est = Sensors(self.sensors, 1).reset(Plant([true or self.nominal], dt=self.physics_dt, x0=x,
                                                       ground=False))
            for k in range(self.delay_steps):
                z[D + D_DELAY * k:D + D_DELAY * (k + 1)] = _pack(est)[0]
        return z

    def step(self, z: np.ndarray, true: list[VehicleParams] | None = None) -> np.ndarray:
        """F(z) for a batch (M, D) of states: one control period of the real sensor, controller and plant code."""
        z = np.atleast_2d(z)
        m = z.shape[0]
        true = [self.nominal] * m if true is None else true
        x = hover_state(true, m, HOVER_ENU_M)
        x[:, 0:6] = z[:, 0:6]
        x[:, 6:10] = _quat_from_rotvec(z[:, 6:9])
        x[:, 10:17] = z[:, 9:16]
        plant = Plant(true, dt=self.physics_dt, x0=x, ground=False)
        sens = Sensors(self.sensors, m)
        est = sens.reset(plant)
        ctrl = AdaptiveMrise(self.nominal, self.gains)
        ctrl.reset(m, 0.0, est, self.ref)
        ctrl.state[:, _CTRL] = z[:, 16:26]
        sens.set_filter_state(z[:, 26:29], z[:, 29:32])
        if self.delay_steps:
            sens.set_delay_queue([_unpack(z[:, D + D_DELAY * k:D + D_DELAY * (k + 1)])
                                  for k in range(self.delay_steps)])
        est = sens.measure(plant, self.control_dt)
        cmd = ctrl.update(self.control_dt, est, self.ref)
        plant.step(cmd.motor_speed_cmd_rad_s, self.n_sub)
        w_prev, omega_dot = sens.filter_state
        out = np.empty((m, self.d))
        out[:, 0:6] = plant.x[:, 0:6]
        out[:, 6:9] = _rotvec_from_quat(plant.x[:, 6:10])
        out[:, 9:16] = plant.x[:, 10:17]
        out[:, 16:26] = ctrl.state[:, _CTRL]
        out[:, 26:29], out[:, 29:32] = w_prev, omega_dot
        for k, queued in enumerate(sens.delay_queue):
            out[:, D + D_DELAY * k:D + D_DELAY * (k + 1)] = _pack(queued)
        return out


def _pack(est: Estimate) -> np.ndarray:
    """(N, 18) p, v, a, attitude (rotation vector), Omega, Omega_dot of an estimate."""
    return np.concatenate([est.p_enu, est.v_enu, est.a_enu, _rotvec_from_quat(est.q_enu_flu), est.omega_flu,
                           est.omega_dot_flu], axis=1)


def _unpack(z: np.ndarray) -> Estimate:
    return Estimate(p_enu=z[:, 0:3].copy(), v_enu=z[:, 3:6].copy(), a_enu=z[:, 6:9].copy(),
                    q_enu_flu=_quat_from_rotvec(z[:, 9:12]), omega_flu=z[:, 12:15].copy(),
                    omega_dot_flu=z[:, 15:18].copy())


@dataclass(frozen=True)
class Linearisation:
    """A = dF/dz at z0 (discrete, one control period) and what follows from it."""

    a: np.ndarray           # (d, d), d = D + D_DELAY delay_steps
    z0: np.ndarray          # (d,) the point linearised about
    residual: float         # max |F(z0) - z0|: how close z0 is to a fixed point
    control_dt: float       # [s]
    names: tuple[str, ...] = STATE_NAMES

    @property
    def poles_z(self) -> np.ndarray:
        return np.linalg.eigvals(self.a)

    @property
    def poles_s(self) -> np.ndarray:
        """Continuous-time equivalents ln(z) / control_dt [1/s] (z = 0 modes, pure delays, left out)."""
        z = self.poles_z
        z = z[np.abs(z) > 1e-12]
        return np.log(z.astype(complex)) / self.control_dt

    @property
    def spectral_radius(self) -> float:
        """max |z_i|: below 1 the loop is stable about z0."""
        return float(np.max(np.abs(self.poles_z)))

    @property
    def slowest(self) -> complex:
        """The continuous pole with the largest real part (the slowest decay, or the fastest growth if > 0)."""
        s = self.poles_s
        return complex(s[np.argmax(s.real)])

    def mode_states(self, pole: complex, top: int = 4) -> list[tuple[str, float]]:
        """The states that carry most of the eigenvector of the pole nearest `pole` (scaled per state)."""
        z = np.exp(pole * self.control_dt)
        vals, vecs = np.linalg.eig(self.a)
        v = np.abs(vecs[:, np.argmin(np.abs(vals - z))])
        v = v / v.max()
        order = np.argsort(v)[::-1][:top]
        return [(self.names[i], float(v[i])) for i in order]


# Finite-difference steps per state: small against the boundary layers 1 / kappa (eta1 ~ k1 k2 dp, eta2 ~ k3 k4 da)
# and large against rounding; rotor speeds are ~400 rad/s.
_STEP = np.array([1e-6] * 12 + [1e-4] * 4 + [1e-6] * 16)


def _steps(d: int) -> np.ndarray:
    return np.r_[_STEP, np.full(d - D, 1e-6)]


def linearise(loop: HoverLoop, true: list[VehicleParams] | None = None) -> list[Linearisation]:
    """The Jacobian of `loop` at hover on each true vehicle (default: the nominal one), by central differences:
    2 D + 1 states per vehicle, every vehicle's in the same batch of the real kernels."""
    true = [loop.nominal] if true is None else list(true)
    d = loop.d
    step = _steps(d)
    idx = np.arange(d)
    z0s, batch, rows = [], [], []
    for prm in true:
        z0 = loop.equilibrium(prm)
        b = np.repeat(z0[None, :], 2 * d + 1, axis=0)
        b[1 + idx, idx] += step
        b[1 + d + idx, idx] -= step
        z0s.append(z0)
        batch.append(b)
        rows += [prm] * (2 * d + 1)
    f = loop.step(np.concatenate(batch), rows).reshape(len(true), 2 * d + 1, d)
    return [Linearisation(a=((fi[1:1 + d] - fi[1 + d:]) / (2.0 * step[:, None])).T, z0=z0,
                          residual=float(np.max(np.abs(fi[0] - z0))), control_dt=loop.control_dt,
                          names=loop.state_names)
            for fi, z0 in zip(f, z0s)]


# The two conversions work on a whole batch at once: one row at a time they were 45 % of a linearisation, and the
# tuner's gate, which linearises ~30 times a point, held its workers idle (bench/bench_compare.py). Each row comes
# out with the bits of the one-row formula (tests/test_linearise.py::
# test_the_batched_attitude_conversions_give_the_row_wise_bits), so the Jacobians and the gate did not move.
def _quat_from_rotvec(r: np.ndarray) -> np.ndarray:
    """(N, 4) unit quaternions (w, x, y, z) of the (N, 3) rotation vectors r [rad], about the level, yaw-0 hover
    attitude."""
    angle = np.linalg.norm(r, axis=1)
    q = np.tile(quat_from_euler(0.0, 0.0, 0.0), (r.shape[0], 1))
    turned = angle >= 1e-300
    half = 0.5 * angle[turned]
    q[turned, 0] = np.cos(half)
    q[turned, 1:] = np.sin(half)[:, None] * r[turned] / angle[turned, None]
    return q


def _rotvec_from_quat(q: np.ndarray) -> np.ndarray:
    """(N, 3) rotation vectors [rad] of the (N, 4) unit quaternions q (w, x, y, z); q and -q alike."""
    q = np.where(q[:, :1] >= 0, q, -q)
    s = np.linalg.norm(q[:, 1:], axis=1)
    r = np.zeros((q.shape[0], 3))
    turned = s >= 1e-300
    r[turned] = (2.0 * np.arctan2(s[turned], q[turned, 0]))[:, None] * q[turned, 1:] / s[turned, None]
    return r
