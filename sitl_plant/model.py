"""The paper's uncertain quadrotor (sys1) with motor lag, integrated by fixed-step RK4 in one numba kernel.

State (17 floats per vehicle, batch-first (N, 17)): p_enu [m], v_enu [m/s], q_enu_flu (w, x, y, z) body -> world,
omega_flu [rad/s], motor speeds u [rad/s]. Equations (docs/plant-model.md has the derivations):

  m V_dot     = [0, 0, -m g] + T R e3 - diag(K_d) V + d1(t)                                      (sys1a)
  I Omega_dot = -Omega x I Omega + tau - K_a o Omega o |Omega| + tau_g + tau_react + d2(t)       (sys1b)
  q_dot       = 1/2 q (x) (0, Omega)
  u_i_dot     = (k_tau / I_r)(u_ci - u_i),  u_ci clipped to [u_min, u_max]                       (actuator dynamics)

with T = K_T sum e_i u_i^2, tau = (l K_T (e4 u4^2 - e2 u2^2), l K_T (e1 u1^2 - e3 u3^2),
K_D (e1 u1^2 - e2 u2^2 + e3 u3^2 - e4 u4^2)) (the paper's torque matrix; e_i = motor effectiveness, 1 when
healthy), tau_g = I_r Omega x e3 (u1 - u2 + u3 - u4) and tau_react = I_r e3 (u1_dot - u2_dot + u3_dot - u4_dot).
The ground z = 0 is a projection after each step (see `_ground_project`).
"""
from __future__ import annotations

import math
from typing import NamedTuple, Sequence

import numpy as np

from sitl_plant.disturbances import Disturbance, evaluate_packed, pack_terms
from sitl_plant.vehicle.jit_cache import njit
from sitl_plant.vehicle.params import VehicleParams
from sitl_plant.vehicle.rotations import yaw_from_quat_one

STATE_DIM = 17
IDX_P = slice(0, 3)
IDX_V = slice(3, 6)
IDX_Q = slice(6, 10)
IDX_W = slice(10, 13)
IDX_U = slice(13, 17)

# Packed parameter vector (params_array): one row per vehicle.
P_MASS, P_GRAVITY, P_IXX, P_IYY, P_IZZ, P_KT, P_KD, P_ARM, P_IR, P_KTAU = range(10)
P_DRAG = 10          # 10:13 K_d [N/(m/s)]
P_FRICTION = 13      # 13:16 K_a [N m/(rad/s)^2]
P_UMIN, P_UMAX = 16, 17
# Derived, so the kernel multiplies instead of dividing: 1/m, 1/Ixx, 1/Iyy, 1/Izz, k_tau / I_r.
P_INV_MASS, P_INV_IXX, P_INV_IYY, P_INV_IZZ, P_LAG = 18, 19, 20, 21, 22
PARAMS_DIM = 23

# Per-vehicle configuration row: motor effectiveness e_1..e_4, the time it applies from [s], ground on (1) / off (0).
C_EFF, C_EFF_T0, C_GROUND = 0, 4, 5
CONFIG_DIM = 6


def params_array(p: VehicleParams) -> np.ndarray:
    """The packed float64 parameter vector (layout P_*) the kernels use."""
    a = np.empty(PARAMS_DIM)
    a[P_MASS], a[P_GRAVITY] = p.mass_kg, p.gravity_m_s2
    a[P_IXX:P_IZZ + 1] = p.inertia_kg_m2
    a[P_KT], a[P_KD], a[P_ARM] = p.thrust_coeff_n_s2_per_rad2, p.yaw_drag_coeff_nm_s2_per_rad2, p.arm_length_m
    a[P_IR], a[P_KTAU] = p.rotor_inertia_kg_m2, p.motor_k_tau_nm_s_per_rad
    a[P_DRAG:P_DRAG + 3] = p.drag_n_per_m_s
    a[P_FRICTION:P_FRICTION + 3] = p.rot_friction_nm_per_rad2_s2
    a[P_UMIN], a[P_UMAX] = p.motor_speed_min_rad_s, p.motor_speed_max_rad_s
    a[P_INV_MASS] = 1.0 / p.mass_kg
    a[P_INV_IXX:P_INV_IZZ + 1] = 1.0 / np.asarray(p.inertia_kg_m2)
    a[P_LAG] = p.motor_k_tau_nm_s_per_rad / p.rotor_inertia_kg_m2
    return a


def resting_state(n: int = 1, position_enu=(0.0, 0.0, 0.0), yaw: float = 0.0) -> np.ndarray:
    """(n, 17) vehicles at rest, level with heading `yaw` [rad] (ENU), motors stopped."""
    x = np.zeros((n, STATE_DIM))
    x[:, IDX_P] = position_enu
    x[:, 6] = math.cos(0.5 * yaw)
    x[:, 9] = math.sin(0.5 * yaw)
    return x


def hover_state(params: VehicleParams | Sequence[VehicleParams], n: int = 1, position_enu=(0.0, 0.0, 1.0),
                yaw: float = 0.0, velocity_enu=(0.0, 0.0, 0.0)) -> np.ndarray:
    """(n, 17) level vehicles with every motor at the analytic hover speed sqrt(m g / 4 K_T) of its params."""
    plist = _as_list(params, n)
    x = resting_state(len(plist), position_enu, yaw)
    x[:, IDX_V] = velocity_enu
    x[:, IDX_U] = np.array([p.hover_motor_speed_rad_s for p in plist])[:, None]
    return x


def _as_list(items, n: int | None) -> list:
    if isinstance(items, (list, tuple)):
        if n is not None and len(items) != n:
            raise ValueError(f"got {len(items)} items for n = {n} vehicles")
        return list(items)
    return [items] * (1 if n is None else n)


def _effectiveness(value, n: int) -> np.ndarray:
    if value is None:
        return np.ones((n, 4))
    e = np.asarray(value, dtype=np.float64)
    if e.shape not in ((4,), (n, 4)) or not np.all(np.isfinite(e)) or np.any(e < 0):
        raise ValueError(f"motor_effectiveness: expected ({n}, 4) or (4,) factors >= 0, got {e.tolist()!r}")
    return np.broadcast_to(e, (n, 4))


# --- kernels -------------------------------------------------------------------------------------------------
# Not inlined (numba's inline="always"): inlined into the four RK4 stages it made step_kernel's first compile 12.6 s
# instead of 2.4 s, for an RK4 step 11 % faster at N = 1000 and the same at N = 1 (docs/performance.md, cold start).
@njit(cache=True)
def _rhs(x, uc, t, prm, cfg, terms, gusts, dist, out):
    """Free-flight x_dot (17,) of one vehicle into `out`; `dist` (6,) receives d1_enu_n, d2_flu_nm at t."""
    if t >= cfg[C_EFF_T0]:
        e1, e2, e3, e4 = cfg[C_EFF], cfg[C_EFF + 1], cfg[C_EFF + 2], cfg[C_EFF + 3]
    else:
        e1 = e2 = e3 = e4 = 1.0
    u1, u2, u3, u4 = x[13], x[14], x[15], x[16]
    s1, s2, s3, s4 = e1 * u1 * u1, e2 * u2 * u2, e3 * u3 * u3, e4 * u4 * u4
    kt, kd, arm, ir = prm[P_KT], prm[P_KD], prm[P_ARM], prm[P_IR]
    thrust = kt * (s1 + s2 + s3 + s4)
    tx = arm * kt * (s4 - s2)                       # torque matrix row 2 (roll)
    ty = arm * kt * (s1 - s3)                       # row 3 (pitch)
    tz = kd * (s1 - s2 + s3 - s4)                   # row 4 (yaw): rotors 1, 3 spin clockwise
    lag = prm[P_LAG]
    for i in range(4):
        out[13 + i] = lag * (uc[i] - x[13 + i])     # actuator dynamics
    evaluate_packed(terms, gusts, t, dist)
    qw, qx, qy, qz = x[6], x[7], x[8], x[9]
    inv_m = prm[P_INV_MASS]
    # eq. (sys1a) with F_T = T R e3 (typos 1-2 fixed): R e3 is the third column of R(q).
    out[0], out[1], out[2] = x[3], x[4], x[5]
    out[3] = (thrust * 2.0 * (qx * qz + qw * qy) - prm[P_DRAG] * x[3] + dist[0]) * inv_m
    out[4] = (thrust * 2.0 * (qy * qz - qw * qx) - prm[P_DRAG + 1] * x[4] + dist[1]) * inv_m
    out[5] = (thrust * (1.0 - 2.0 * (qx * qx + qy * qy)) - prm[P_DRAG + 2] * x[5] + dist[2]) * inv_m - prm[P_GRAVITY]
    p, q, r = x[10], x[11], x[12]
    ixx, iyy, izz = prm[P_IXX], prm[P_IYY], prm[P_IZZ]
    spin = u1 - u2 + u3 - u4                        # tau_g = I_r Omega x e3 (u1 - u2 + u3 - u4)
    react = ir * (out[13] - out[14] + out[15] - out[16])
    ka = P_FRICTION
    # eq. (sys1b); friction -K_a o Omega o |Omega| damps (typo 4 fixed).
    out[10] = ((iyy - izz) * q * r + tx - prm[ka] * p * abs(p) + ir * spin * q + dist[3]) * prm[P_INV_IXX]
    out[11] = ((izz - ixx) * r * p + ty - prm[ka + 1] * q * abs(q) - ir * spin * p + dist[4]) * prm[P_INV_IYY]
    out[12] = ((ixx - iyy) * p * q + tz - prm[ka + 2] * r * abs(r) + react + dist[5]) * prm[P_INV_IZZ]
    out[6] = 0.5 * (-qx * p - qy * q - qz * r)
    out[7] = 0.5 * (qw * p + qy * r - qz * q)
    out[8] = 0.5 * (qw * q - qx * r + qz * p)
    out[9] = 0.5 * (qw * r + qx * q - qy * p)


@njit(cache=True, inline="always")
def _clip_command(u_in, row, prm, uc):
    for j in range(4):
        uc[j] = min(max(u_in[row, j], prm[P_UMIN]), prm[P_UMAX])


@njit(cache=True, inline="always")
def _level(x):
    """Make the attitude level keeping its ZYX yaw (unchanged if already level, so resting is a fixed point)."""
    if x[7] == 0.0 and x[8] == 0.0:
        return
    yaw = yaw_from_quat_one(x[6:10])
    x[6], x[7], x[8], x[9] = math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw)


@njit(cache=True, inline="always")
def _ground_project(x, x_old):
    """Ground z = 0 after a step that ended at z <= 0: inelastic contact, no sliding, no spin.

    A vehicle that was already on the ground keeps its old pose (the net force did not lift it); one that came
    down is caught where it is. Either way it ends level (yaw kept), at z = 0, with zero velocity and rates.
    """
    if x_old[2] <= 0.0:
        for a in range(10):
            x[a] = x_old[a]
    x[2] = 0.0
    for a in range(3, 6):
        x[a] = 0.0
    for a in range(10, 13):
        x[a] = 0.0
    _level(x)


@njit(cache=True, inline="always")
def _rk4_step(x, uc, t, dt, prm, cfg, terms, gusts, work):
    k1, k2, k3, k4, xs, dist = work[0], work[1], work[2], work[3], work[4], work[5]
    _rhs(x, uc, t, prm, cfg, terms, gusts, dist, k1)
    for a in range(STATE_DIM):
        xs[a] = x[a] + 0.5 * dt * k1[a]
    _rhs(xs, uc, t + 0.5 * dt, prm, cfg, terms, gusts, dist, k2)
    for a in range(STATE_DIM):
        xs[a] = x[a] + 0.5 * dt * k2[a]
    _rhs(xs, uc, t + 0.5 * dt, prm, cfg, terms, gusts, dist, k3)
    for a in range(STATE_DIM):
        xs[a] = x[a] + dt * k3[a]
    _rhs(xs, uc, t + dt, prm, cfg, terms, gusts, dist, k4)
    sixth = dt / 6.0
    for a in range(STATE_DIM):
        x[a] += sixth * (k1[a] + 2.0 * k2[a] + 2.0 * k3[a] + k4[a])
    inv_norm = 1.0 / math.sqrt(x[6] * x[6] + x[7] * x[7] + x[8] * x[8] + x[9] * x[9])   # renormalise q
    for a in range(6, 10):
        x[a] *= inv_norm


@njit(cache=True)
def step_kernel(x, u_in, uc, params, config, terms, gusts, t_base, k0, dt, n_steps):
    """Advance every vehicle n_steps of dt under the zero-order-held command u_in ((N, 4) or (1, 4) for all).

    Step j of vehicle i starts at t_base + (k0 + j) dt (an integer step count, so no drift in time). `uc` (N, 4)
    receives the clipped command.
    """
    work = np.empty((6, STATE_DIM))
    x_old = np.empty(STATE_DIM)
    for i in range(x.shape[0]):
        _clip_command(u_in, 0 if u_in.shape[0] == 1 else i, params[i], uc[i])
        ground = config[i, C_GROUND] != 0.0
        for j in range(n_steps):
            t = t_base + (k0 + j) * dt
            if ground:
                for a in range(STATE_DIM):     # element by element: a slice copy compiles numba's shape-error text
                    x_old[a] = x[i, a]
            _rk4_step(x[i], uc[i], t, dt, params[i], config[i], terms[i], gusts, work)
            if ground and x[i, 2] <= 0.0:
                _ground_project(x[i], x_old)


@njit(cache=True)
def _held(x, out, cfg):
    """On the ground with the net force not lifting: the ground holds the body still (only motors move)."""
    if cfg[C_GROUND] != 0.0 and x[2] <= 0.0 and out[5] <= 0.0:
        for a in range(13):
            out[a] = 0.0


# Output row of outputs_kernel: x_dot (17), specific force (3), thrust, motor torque (3), d1 (3), d2 (3),
# gyroscopic torque x, y (tau_g has no z part), reaction torque z.
O_XDOT, O_FORCE, O_THRUST, O_TORQUE, O_D1, O_D2, O_GYRO, O_REACT = 0, 17, 20, 21, 24, 27, 30, 32
OUTPUT_DIM = 33


@njit(cache=True)
def outputs_kernel(x, uc, params, config, terms, gusts, t, out):
    """Everything observable at the current state, held command and time t, per vehicle (layout O_*)."""
    for i in range(x.shape[0]):
        xi, prm, cfg, o = x[i], params[i], config[i], out[i]
        xd = o[O_XDOT:O_XDOT + STATE_DIM]
        _rhs(xi, uc[i], t, prm, cfg, terms[i], gusts, o[O_D1:O_D1 + 6], xd)
        _held(xi, xd, cfg)
        _specific_force(xi, xd, prm[P_GRAVITY], o)
        faulty = t >= cfg[C_EFF_T0]
        s = np.empty(4)
        for j in range(4):
            s[j] = (cfg[C_EFF + j] if faulty else 1.0) * xi[13 + j] * xi[13 + j]
        kt, arm, ir = prm[P_KT], prm[P_ARM], prm[P_IR]
        o[O_THRUST] = kt * (s[0] + s[1] + s[2] + s[3])
        o[O_TORQUE] = arm * kt * (s[3] - s[1])
        o[O_TORQUE + 1] = arm * kt * (s[0] - s[2])
        o[O_TORQUE + 2] = prm[P_KD] * (s[0] - s[1] + s[2] - s[3])
        spin = xi[13] - xi[14] + xi[15] - xi[16]
        o[O_GYRO] = ir * spin * xi[11]
        o[O_GYRO + 1] = -ir * spin * xi[10]
        o[O_REACT] = ir * (xd[13] - xd[14] + xd[15] - xd[16])


@njit(cache=True)
def _specific_force(x, xd, g, o):
    """Accelerometer R^T (V_dot + g e3) in body FLU; rows of R^T are the columns of R(q)."""
    fx, fy, fz = xd[3], xd[4], xd[5] + g
    qw, qx, qy, qz = x[6], x[7], x[8], x[9]
    o[O_FORCE] = (1 - 2 * (qy * qy + qz * qz)) * fx + 2 * (qx * qy + qw * qz) * fy + 2 * (qx * qz - qw * qy) * fz
    o[O_FORCE + 1] = 2 * (qx * qy - qw * qz) * fx + (1 - 2 * (qx * qx + qz * qz)) * fy + 2 * (qy * qz + qw * qx) * fz
    o[O_FORCE + 2] = 2 * (qx * qz + qw * qy) * fx + 2 * (qy * qz - qw * qx) * fy + (1 - 2 * (qx * qx + qy * qy)) * fz


# --- the Python face -----------------------------------------------------------------------------------------
class PlantArrays(NamedTuple):
    """`Plant.kernel_arrays()`: the state (N, 17), held command (N, 4), packed parameters, configuration,
    disturbance terms and gusts, and the clock: step k of length dt [s] starts at t_base + k dt."""

    x: np.ndarray
    uc: np.ndarray
    params: np.ndarray
    config: np.ndarray
    terms: np.ndarray
    gusts: np.ndarray
    t_base: float
    k: int
    dt: float


class Plant:
    """N quadrotors with their TRUE parameters, stepped together by one RK4 kernel (N = 1 for a single flight).

    `x` is the live (N, 17) state (read it; write it with `set_state`). `t` [s] is simulated time.
    `motor_effectiveness` (N, 4) or (4,) scales each rotor's thrust and drag torque (actuator fault) from
    `motor_fault_t0_s` [s] on.
    """

    def __init__(self, params: VehicleParams | Sequence[VehicleParams], *, n: int | None = None,
                 dt: float = 1e-3, disturbance: Disturbance | Sequence[Disturbance] | None = None,
                 x0: np.ndarray | None = None, ground: bool = True, motor_effectiveness=None,
                 motor_fault_t0_s: float = 0.0) -> None:
        self.params: list[VehicleParams] = _as_list(params, n)
        self.n = len(self.params)
        if not (dt > 0 and math.isfinite(dt)):
            raise ValueError(f"dt: must be a positive number of seconds, got {dt!r}")
        self.dt = float(dt)
        self.disturbances: list[Disturbance] = _as_list(Disturbance() if disturbance is None else disturbance,
                                                         self.n)
        packed: dict[int, np.ndarray] = {}     # each vehicle once: a linearisation's 505 rows are 5 vehicles
        for p in self.params:
            if id(p) not in packed:
                packed[id(p)] = params_array(p)
        self._params = np.ascontiguousarray([packed[id(p)] for p in self.params])
        self._terms, self._gusts = pack_terms(self.disturbances)
        self._config = np.zeros((self.n, CONFIG_DIM))
        self._config[:, C_EFF:C_EFF + 4] = _effectiveness(motor_effectiveness, self.n)
        self._config[:, C_EFF_T0] = motor_fault_t0_s
        self._config[:, C_GROUND] = 1.0 if ground else 0.0
        self.x = np.zeros((self.n, STATE_DIM))
        self._uc = np.zeros((self.n, 4))
        self._t_base, self._k = 0.0, 0
        self.set_state(resting_state(self.n) if x0 is None else x0, 0.0)

    @property
    def t(self) -> float:
        """Simulated time [s]."""
        return self._t_base + self._k * self.dt

    @property
    def u_cmd_rad_s(self) -> np.ndarray:
        """(N, 4) the last command as applied (clipped to the motor limits) [rad/s]."""
        return self._uc

    def set_state(self, x: np.ndarray, t: float | None = None) -> None:
        """Copy x ((N, 17), or (17,) for every vehicle) into the state, quaternion normalised; optionally set t.

        The held command is reset to the (clipped) motor speeds, so the motors are steady until the next step.
        """
        x = np.asarray(x, dtype=np.float64)
        if x.shape not in ((STATE_DIM,), (self.n, STATE_DIM)):
            raise ValueError(f"x: expected shape ({self.n}, {STATE_DIM}) or ({STATE_DIM},), got {x.shape}")
        norm = np.linalg.norm(np.atleast_2d(x)[:, IDX_Q], axis=1, keepdims=True)
        if not (np.all(np.isfinite(x)) and np.all(norm > 0)):
            raise ValueError("x: expected finite values and a non-zero quaternion")
        self.x[:] = x
        self.x[:, IDX_Q] /= np.linalg.norm(self.x[:, IDX_Q], axis=1, keepdims=True)
        self._uc[:] = np.clip(self.x[:, IDX_U], self._params[:, P_UMIN:P_UMIN + 1],
                              self._params[:, P_UMAX:P_UMAX + 1])
        if t is not None:
            self._t_base, self._k = float(t), 0

    def step(self, u_cmd_rad_s: np.ndarray, n_steps: int = 1) -> None:
        """Hold the motor command ((N, 4), or (4,) for every vehicle) [rad/s] for n_steps RK4 steps of dt."""
        # Contiguous float64 and a Python int: any other layout or type would compile a new kernel specialisation.
        u = np.ascontiguousarray(u_cmd_rad_s, dtype=np.float64)
        if u.ndim == 1:
            u = u.reshape(1, -1)
        if u.shape[1] != 4 or (u.shape[0] != self.n and u.shape[0] != 1):
            raise ValueError(f"u_cmd_rad_s: expected shape ({self.n}, 4) or (4,), got {np.shape(u_cmd_rad_s)}")
        n_steps = int(n_steps)
        if n_steps < 1:
            raise ValueError(f"n_steps: must be >= 1, got {n_steps}")
        step_kernel(self.x, u, self._uc, self._params, self._config, self._terms, self._gusts,
                    self._t_base, self._k, self.dt, n_steps)
        self._k += n_steps

    def kernel_arrays(self) -> PlantArrays:
        """The live arrays and step clock the kernels take, for a loop that calls `step_kernel` itself
        (offboard.sim.fused_loop); it then reports the steps it took with `advance`."""
        return PlantArrays(self.x, self._uc, self._params, self._config, self._terms, self._gusts, self._t_base,
                           self._k, self.dt)

    def advance(self, n_steps: int) -> None:
        """Count n_steps that a caller of `kernel_arrays` ran on the live arrays."""
        self._k += int(n_steps)

    def outputs(self) -> np.ndarray:
        """(N, OUTPUT_DIM) everything observable now in one kernel call (layout O_*); the methods below slice it."""
        out = np.empty((self.n, OUTPUT_DIM))
        outputs_kernel(self.x, self._uc, self._params, self._config, self._terms, self._gusts, self.t, out)
        return out

    def derivatives(self) -> np.ndarray:
        """(N, 17) x_dot at the current state, time and held command; exact V_dot and Omega_dot (ground applied)."""
        return self.outputs()[:, O_XDOT:O_XDOT + STATE_DIM]

    def specific_force_flu(self) -> np.ndarray:
        """(N, 3) ideal accelerometer [m/s^2]: (all forces except gravity) / m in body FLU; +g on body z at rest."""
        return self.outputs()[:, O_FORCE:O_FORCE + 3]

    def wrench(self) -> dict[str, np.ndarray]:
        """Forces and torques now: motors (thrust_n (N,), torque_flu_nm (N, 3)), disturbances (d1_enu_n,
        d2_flu_nm (N, 3)), rotor gyroscopic (gyro_flu_nm) and reaction (reaction_flu_nm) torques (N, 3)."""
        o = self.outputs()
        gyro = np.zeros((self.n, 3))
        gyro[:, :2] = o[:, O_GYRO:O_GYRO + 2]
        react = np.zeros((self.n, 3))
        react[:, 2] = o[:, O_REACT]
        return {"thrust_n": o[:, O_THRUST], "torque_flu_nm": o[:, O_TORQUE:O_TORQUE + 3],
                "d1_enu_n": o[:, O_D1:O_D1 + 3], "d2_flu_nm": o[:, O_D2:O_D2 + 3], "gyro_flu_nm": gyro,
                "reaction_flu_nm": react}

    def on_ground(self) -> np.ndarray:
        """(N,) bool: resting on (or below) the ground plane z = 0 with the ground enabled."""
        return (self._config[:, C_GROUND] != 0.0) & (self.x[:, 2] <= 0.0)
