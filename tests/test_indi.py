"""INDI's numba law against a numpy reading of its equations (the module docstring of offboard.controllers.indi,
the form it was first written in), step by step over a batch, and an in-process helix flight."""
from __future__ import annotations

import math

import numpy as np
import pytest

from offboard.controllers.base import Estimate
from offboard.controllers.registry import make_controller
from offboard.sim.simulate import simulate
from offboard.trajectories.spec import from_spec
from sitl_plant.vehicle.params import load_vehicle
from sitl_plant.vehicle.rotations import quat_from_euler, quats_from_rotmats, rotmats


def _unit(v):
    return v / np.linalg.norm(v, axis=1)[:, None]


class _NumpyIndi:
    """The law of offboard/controllers/indi.py in numpy over (N, 3) arrays, from the same start as Indi.reset."""

    def __init__(self, ctrl, est):
        g, p = ctrl.gains, ctrl.params
        self.g, self.mixer, self.m, self.grav = g, ctrl.mixer, p.mass_kg, p.gravity_m_s2
        self.j, self.tau_m = np.array(p.inertia_kg_m2), p.motor_time_constant_s
        w = 2.0 * math.pi * g.filter_hz
        self.w2, self.c = w * w, 2.0 * math.sqrt(0.5) * w
        n = est.n
        thrust = self.m * np.linalg.norm(est.a_enu + [0.0, 0.0, self.grav], axis=1)
        self.u_model, _ = self.mixer.motor_speeds(thrust, np.zeros((n, 3)))
        self.queue = [self.u_model.copy() for _ in range(int(g.model_delay_steps) + 1)]
        thr0, tau0 = self.mixer.wrench(self.u_model)
        self.x = {"gyro": est.omega_flu.copy(), "acc": est.a_enu.copy(), "tau": tau0,
                  "thr": thr0[:, None] / self.m * rotmats(est.q_enu_flu)[:, :, 2]}
        self.xd = {k: np.zeros((n, 3)) for k in self.x}
        self.t_prev, self.held, self.applied = 0.0, np.zeros(n, dtype=bool), True

    def _filter(self, key, u, dt):
        self.xd[key] = self.xd[key] + dt * (self.w2 * (u - self.x[key]) - self.c * self.xd[key])
        self.x[key] = self.x[key] + dt * self.xd[key]

    def update(self, t, est, ref):
        g, m = self.g, self.m
        dt, self.t_prev = max(t - self.t_prev, 0.0), t
        r = rotmats(est.q_enu_flu)
        b3 = r[:, :, 2]
        if dt > 0.0:
            self.u_model = self.u_model + (1.0 - math.exp(-dt / self.tau_m)) * (self.queue[0] - self.u_model)
        thr_model, tau_model = self.mixer.wrench(self.u_model)
        self._filter("tau", tau_model, dt)
        self._filter("thr", thr_model[:, None] / m * b3, dt)
        self._filter("gyro", est.omega_flu, dt)
        self._filter("acc", est.a_enu, dt)
        e_x = est.p_enu - ref.p_enu
        a_ref = ref.a_enu - g.kx * e_x - g.kv * (est.v_enu - ref.v_enu)
        t_c = np.where(self.held[:, None], [0.0, 0.0, self.grav] + a_ref, self.x["thr"] + a_ref - self.x["acc"])
        t_c[:, 2] = np.maximum(t_c[:, 2], 0.1 * self.grav)
        cos_tilt = math.cos(math.radians(g.tilt_max_deg))
        h_max = t_c[:, 2] * math.sqrt(1.0 - cos_tilt ** 2) / cos_tilt
        t_c[:, :2] *= np.minimum(1.0, h_max / np.maximum(np.hypot(t_c[:, 0], t_c[:, 1]), 1e-12))[:, None]
        thrust = np.maximum(m * np.einsum("ni,ni->n", t_c, b3), 0.0)
        b3d = _unit(t_c)
        b2d = _unit(np.cross(b3d, [math.cos(ref.yaw), math.sin(ref.yaw), 0.0]))
        b1d = np.cross(b2d, b3d)
        rd = np.stack([b1d, b2d, b3d], axis=2)
        b3d_dot = (ref.jerk_enu - b3d * (b3d @ ref.jerk_enu)[:, None]) / np.linalg.norm(t_c, axis=1)[:, None]
        w_ff = np.stack([-np.einsum("ni,ni->n", b2d, b3d_dot), np.einsum("ni,ni->n", b1d, b3d_dot),
                         ref.yaw_rate * b3d[:, 2]], axis=1)
        rtrd = np.einsum("nji,njk->nik", r, rd)
        skew = np.einsum("nji,njk->nik", rd, r) - rtrd
        e_r = 0.5 * skew[:, (2, 0, 1), (1, 2, 0)]
        rates_sp = np.einsum("nij,nj->ni", rtrd, w_ff) - g.k_att * e_r
        alpha_ref = g.k_rate * (rates_sp - est.omega_flu)
        torque = self.x["tau"] + self.j * (alpha_ref - self.xd["gyro"]) if self.applied else self.j * alpha_ref
        u, sat = self.mixer.motor_speeds(thrust, torque)
        self.queue = self.queue[1:] + [u]
        signals = {"e_x": e_x, "a_ref": a_ref, "a_f": self.x["acc"], "t_c": t_c, "alpha_ref": alpha_ref,
                   "omega_dot_f": self.xd["gyro"], "tau_f": self.x["tau"]}
        return (thrust, torque, u, sat, quats_from_rotmats(rd), rates_sp), signals


@pytest.mark.parametrize("applied", [True, False])
def test_the_numba_law_is_the_numpy_reading_of_its_equations(applied):
    """Six vehicles, one resting (the ground hold), over 300 steps of a noisy, tilted, moving estimate on the
    figure eight: every command field and signal equal to rounding."""
    n, rng = 6, np.random.default_rng(3)
    traj = from_spec("figure8")
    ctrl = make_controller("indi", load_vehicle("os4"))

    def estimate(t):
        ref = traj.sample(t)
        q = np.array([quat_from_euler(*a) for a in rng.normal(0.0, 0.2, (n, 3))])
        return Estimate(p_enu=ref.p_enu + rng.normal(0.0, 0.05, (n, 3)), v_enu=ref.v_enu + rng.normal(0.0, 0.2, (n, 3)),
                        a_enu=ref.a_enu + rng.normal(0.0, 0.5, (n, 3)), q_enu_flu=q,
                        omega_flu=rng.normal(0.0, 0.5, (n, 3)), omega_dot_flu=np.zeros((n, 3))), ref

    est, ref = estimate(0.0)
    ctrl.reset(n, 0.0, est, ref)
    ctrl.set_torque_applied(applied)
    held = np.arange(n) == 2
    ctrl.set_ground_hold(held)
    numpy_law = _NumpyIndi(ctrl, est)
    numpy_law.held, numpy_law.applied = held, applied
    for k in range(1, 300):
        est, ref = estimate(k * 0.002)
        cmd = ctrl.update(k * 0.002, est, ref)
        fields, signals = numpy_law.update(k * 0.002, est, ref)
        got = (cmd.thrust_n, cmd.torque_flu_nm, cmd.motor_speed_cmd_rad_s, cmd.saturated, cmd.q_sp_enu_flu,
               cmd.rates_sp_flu)
        for a, b in zip(got, fields):
            assert a.shape == b.shape
            np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9)
        mine = ctrl.signals()
        assert mine.keys() == signals.keys()
        for key, value in signals.items():
            np.testing.assert_allclose(mine[key], value, rtol=1e-9, atol=1e-9, err_msg=key)


def test_indi_tracks_the_helix_in_process_below_a_millimetre():
    """The idealised helix (docs/controllers.md: 0.052 / 0.043 cm): below 1 mm in both windows, no saturation."""
    res = simulate(make_controller("indi", load_vehicle("os4")), from_spec("helix"), true_params=load_vehicle("os4"),
                   duration_s=30.0, record_every=0, signals_every=0)
    rms = [float(w["pos_rms_m"][0]) for label, w in res.metrics.items() if label != "run"]
    assert len(rms) == 2 and max(rms) < 1e-3 and not res.diverged[0]
