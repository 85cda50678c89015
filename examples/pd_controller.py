"""A PD hover-and-track controller as a plugin: `offboard simulate --controller examples/pd_controller.py:make_pd`
(docs/controllers.md). World ENU, body FLU, SI units; batch-first arrays of N vehicles."""
import numpy as np

from offboard.controllers.base import Command, Controller
from sitl_plant.vehicle.mixer import Mixer
from sitl_plant.vehicle.rotations import rotmats, yaw_from_quat


class Pd(Controller):
    name = "pd"

    def __init__(self, nominal, kp=16.0, kd=7.0, k_att=100.0, k_rate=20.0):
        self.m, self.g, self.j = nominal.mass_kg, nominal.gravity_m_s2, np.array(nominal.inertia_kg_m2)
        self.kp, self.kd, self.k_att, self.k_rate, self.mixer = kp, kd, k_att, k_rate, Mixer(nominal)

    def reset(self, n, t, est, ref):
        self.n = n

    def update(self, t, est, ref):
        # Force [N] world ENU from the position and velocity errors, gravity and the reference acceleration.
        f = self.m * (ref.a_enu + self.kp * (ref.p_enu - est.p_enu) + self.kd * (ref.v_enu - est.v_enu))
        f[:, 2] += self.m * self.g
        q = est.q_enu_flu
        b3 = rotmats(q)[:, :, 2]                                   # body z axis in the world (R e3)
        b3d = f / np.linalg.norm(f, axis=1, keepdims=True)
        thrust = np.maximum(np.einsum("ni,ni->n", f, b3), 0.0)
        # Small-angle attitude error in the body frame: tilt from b3 x b3d, yaw from the quaternion.
        tilt_world = np.cross(b3, b3d)
        yaw = yaw_from_quat(q)
        c, s = np.cos(yaw), np.sin(yaw)
        e = np.stack([c * tilt_world[:, 0] + s * tilt_world[:, 1], -s * tilt_world[:, 0] + c * tilt_world[:, 1],
                      np.angle(np.exp(1j * (ref.yaw - yaw)))], axis=1)
        torque = self.j * (self.k_att * e - self.k_rate * est.omega_flu)   # [N m] body FLU
        u, sat = self.mixer.motor_speeds(thrust, torque)
        return Command(thrust, torque, u, sat, q.copy(), np.zeros((self.n, 3)))

    def signals(self):
        return {}


def make_pd(nominal, gains=None, **overrides):
    """The factory: `gains` is unused (no gain file), overrides by name (`kp=8`)."""
    return Pd(nominal, **overrides)
