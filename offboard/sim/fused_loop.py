"""The in-process closed loop as one numba kernel over a chunk of control steps (adaptive MRISE, MRISE, SE(3)).

`offboard.sim.simulate` steps the loop in Python: per control step a reference sample, a sensor sample, a controller
update, the metrics and a plant step, five calls with their Python glue (about 50 us a step for one vehicle, of
which the numba kernels are a few). For controllers with a `loop_kernel` the same kernels (`amrise_kernel` or
`se3._se3_kernel`, the plant's `step_kernel` and `outputs_kernel`, `offboard.sim.sensors._measure_kernel`,
`offboard.controllers.metrics._observe`) are called here from one kernel that runs many steps; Python only samples the
reference and draws the sensor noise for a chunk of steps ahead. The arithmetic is the Python loop's, operation
for operation and in the same order, so the two give the same numbers to the bit (tests/test_fused_loop.py
compares them field by field, noise, delay, ground start, faults and divergence included).

Noise: `Sensors` draws from numpy's default_rng, per step accelerometer noise, gyro noise, accelerometer bias walk,
gyro bias walk (each (N, 3), only those enabled). One `rng.normal(0, scale, (C, m, N, 3))` call with the scales
broadcast over the m kinds draws the same numbers in the same order for C steps, so the chunk's draws are made
in Python before the kernel runs.
"""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np

from offboard.controllers.amrise import amrise_kernel
from offboard.controllers.metrics import _observe
from offboard.controllers.se3 import _se3_kernel
from offboard.sim.sensors import _measure_kernel
from sitl_plant.model import C_GROUND, O_FORCE, O_XDOT, OUTPUT_DIM, outputs_kernel, step_kernel
from sitl_plant.vehicle.jit_cache import njit

# Reference table columns, one row per control step of a chunk.
R_P, R_V, R_A, R_J, R_S, R_YAW, R_YAW_RATE, R_YAW_ACC = 0, 3, 6, 9, 12, 15, 16, 17
R_DIM = 18
# The controller kernels run_chunk calls (LoopKernel.kind).
KINDS = {"amrise": 0, "se3": 1}
# Noise kinds in the order Sensors draws them each step.
N_ACCEL, N_GYRO, N_ACCEL_WALK, N_GYRO_WALK = 0, 1, 2, 3
# A packed estimate row: p, v, a, q, Omega, Omega_dot (the delay ring's layout).
E_P, E_V, E_A, E_Q, E_W, E_WD = 0, 3, 6, 9, 13, 16
E_DIM = 19


@njit(cache=True)
def _pack(p, v, a, q, w, wd, row):
    for k in range(3):
        row[E_P + k], row[E_V + k], row[E_A + k] = p[k], v[k], a[k]
        row[E_W + k], row[E_WD + k] = w[k], wd[k]
    for k in range(4):
        row[E_Q + k] = q[k]


@njit(cache=True)
def _unpack(row, p, v, a, q, w, wd):
    for k in range(3):
        p[k], v[k], a[k] = row[E_P + k], row[E_V + k], row[E_A + k]
        w[k], wd[k] = row[E_W + k], row[E_WD + k]
    for k in range(4):
        q[k] = row[E_Q + k]


@njit(cache=True, nogil=True)
def run_chunk(k0, k1, steps, control_dt, n_sub, ref, noise, noise_kinds,
              x, uc, params, config, terms, gusts, t_base, pk, physics_dt,
              gravity, tau, exact, bias_a, bias_g, w_prev, live, ring, head,
              kind, cols, state, out, g, t_prev, hold, held,
              windows, acc, run, diverged, t_div, bound, stop,
              every, buf_t, buf_x, buf_ref, buf_cmd, sig_every, sig_t, sig_out, sig_state, sig_rows):
    """Control steps k0 .. k1 - 1 of the loop in `offboard.sim.simulate.simulate` (its body, step for step).

    ref (k1 - k0, R_DIM): the reference of each step; noise (k1 - k0, m, N, 3): the chunk's draws of the m enabled
    `noise_kinds` (N_*), already scaled. live (6 arrays): the sensors' own estimate (p, v, a, q, Omega,
    Omega_dot), ring (d, N, E_DIM): the delay queue, oldest at `head`. kind (KINDS) picks the controller kernel,
    cols its output columns (LoopKernel.columns). Returns (last step run, plant step count, head,
    signal rows, previous control time, 1 if every vehicle has diverged (the loop stops) else 0).
    """
    n = x.shape[0]
    lp, lv, la, lq, lw, lwd = live
    p, v, a, q = np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 4))
    w, wd = np.empty((n, 3)), np.empty((n, 3))
    pd, vd, ad, jd, sd = np.empty(3), np.empty(3), np.empty(3), np.empty(3), np.empty(3)
    c_thrust, c_torque, c_u, c_sat, c_qsp, c_rsp = cols[0], cols[1], cols[2], cols[3], cols[4], cols[5]
    outs = np.empty((n, OUTPUT_DIM))
    u = np.empty((n, 4))
    row = np.empty(E_DIM)
    d = ring.shape[0]
    k = k0
    for k in range(k0, k1):
        c = k - k0
        t = k * control_dt
        for m in range(3):
            pd[m], vd[m], ad[m] = ref[c, R_P + m], ref[c, R_V + m], ref[c, R_A + m]
            jd[m], sd[m] = ref[c, R_J + m], ref[c, R_S + m]
        if k > 0:
            # Sensors.measure(plant, control_dt): the plant's outputs at its time, noise, bias walk, kernel.
            outputs_kernel(x, uc, params, config, terms, gusts, t_base + pk * physics_dt, outs)
            f = outs[:, O_FORCE:O_FORCE + 3]
            for i in range(n):
                for m in range(3):
                    lw[i, m] = x[i, 10 + m]
            for j in range(noise_kinds.shape[0]):     # each kind adds to its own array, once a step
                kind_j = noise_kinds[j]
                if kind_j == N_ACCEL:
                    f += noise[c, j]
                elif kind_j == N_GYRO:
                    lw += noise[c, j]
                elif kind_j == N_ACCEL_WALK:
                    bias_a += noise[c, j]
                else:
                    bias_g += noise[c, j]
            f += bias_a
            lw += bias_g
            _measure_kernel(x, f, gravity, control_dt, tau, not exact, lp, lv, la, lq, lw, w_prev, lwd)
            if exact:
                for i in range(n):
                    for m in range(3):
                        lwd[i, m] = outs[i, O_XDOT + 10 + m]
        for i in range(n):
            if d == 0 or k == 0:
                _pack(lp[i], lv[i], la[i], lq[i], lw[i], lwd[i], row)
            else:
                for m in range(E_DIM):
                    row[m] = ring[head, i, m]
                _pack(lp[i], lv[i], la[i], lq[i], lw[i], lwd[i], ring[head, i])
            _unpack(row, p[i], v[i], a[i], q[i], w[i], wd[i])
        if d > 0 and k > 0:
            head = (head + 1) % d
        if hold:
            for i in range(n):
                held[i] = config[i, C_GROUND] != 0.0 and x[i, 2] <= 0.0
        if kind == 0:      # AdaptiveMrise.update
            amrise_kernel(state, out, g, t - t_prev, pd, vd, ad, ref[c, R_YAW], ref[c, R_YAW_RATE],
                          ref[c, R_YAW_ACC], p, v, a, q, w, wd, held)
        else:              # Se3.update
            _se3_kernel(g, p, v, a, q, w, pd, vd, ad, jd, sd, ref[c, R_YAW], ref[c, R_YAW_RATE], ref[c, R_YAW_ACC],
                        out, state, max(t - t_prev, 0.0), held)
        t_prev = t
        j = -1
        if every > 0 and k % every == 0:
            j = k // every
        count = _observe(t, control_dt, x, pd, vd, ref[c, R_YAW], out[:, c_thrust], out[:, c_torque:c_torque + 3],
                         out[:, c_u:c_u + 4], out[:, c_sat] != 0.0, out[:, c_qsp:c_qsp + 4],
                         out[:, c_rsp:c_rsp + 3], windows, acc, run, diverged, t_div, bound, stop, j, buf_t, buf_x,
                         buf_ref, buf_cmd)
        if count == n:
            return k, pk, head, sig_rows, t_prev, 1
        if sig_every > 0 and k % sig_every == 0:
            sig_t[sig_rows] = t
            for i in range(n):
                for m in range(out.shape[1]):
                    sig_out[sig_rows, i, m] = out[i, m]
                for m in range(state.shape[1]):
                    sig_state[sig_rows, i, m] = state[i, m]
            sig_rows += 1
        if k < steps:
            for i in range(n):
                for m in range(4):
                    u[i, m] = out[i, c_u + m]
            step_kernel(x, u, uc, params, config, terms, gusts, t_base, pk, physics_dt, n_sub)
            pk += n_sub
    return k, pk, head, sig_rows, t_prev, 0


def supports(controller) -> bool:
    """True for the controllers this kernel runs: those with a `loop_kernel` (adaptive MRISE, MRISE, SE(3),
    SE(3)+I; the PX4 cascade runs in the Python loop)."""
    return controller.loop_kernel() is not None


def chunk_steps(n: int, noise_kinds: int) -> int:
    """Control steps per chunk: the reference table and the noise draws of a chunk stay below about 8 MB."""
    return int(max(16, min(4096, 2 ** 20 // max(1, n * 3 * noise_kinds))))


def lanes(n: int, threads: int, batch_only: bool) -> list[tuple[int, int]]:
    """The vehicle ranges [a, b) that run on separate threads: one range unless `threads` > 1, the run keeps no
    time series (`batch_only`) and there are at least two vehicles a thread."""
    if threads <= 1 or not batch_only or n < 2 * threads:
        return [(0, n)]
    edges = np.linspace(0, n, threads + 1).round().astype(int).tolist()
    return list(zip(edges[:-1], edges[1:]))


class _Lane:
    """Vehicles a .. b - 1 of a run and their loop state. The whole batch (one lane) uses the arrays themselves;
    a part gets views of the arrays whose rows are vehicles and copies of the two that are not contiguous per
    vehicle (the metrics' accumulators, the delay queue), written back by `finish`."""

    def __init__(self, a: int, b: int, n: int, pl, sn, lk, metrics, pk: int) -> None:
        whole = (a, b) == (0, n)
        part = slice(a, b)
        self.part, self.whole, self.metrics = part, whole, metrics
        self.acc = metrics.acc if whole else np.ascontiguousarray(metrics.acc[:, part])
        ring = sn.ring if whole else np.ascontiguousarray(sn.ring[:, part])
        live = sn.live if whole else tuple(v[part] for v in sn.live)
        self.plant = (pl.x[part], pl.uc[part], pl.params[part], pl.config[part], pl.terms[part], pl.gusts,
                      pl.t_base, pl.dt)
        self.sensors = (sn.gravity, sn.tau, sn.exact, sn.bias_a[part], sn.bias_g[part], sn.w_prev[part], live, ring)
        self.controller = (KINDS[lk.kind], np.array(lk.columns, dtype=np.int64), lk.state[part], lk.out[part],
                           lk.params)
        self.held = lk.held[part]
        # run[part] is a view (rows of vehicles): every per-run column, the ground contact's too, is written in place
        self.metric_arrays = (metrics.windows, self.acc, metrics.run[part], metrics.diverged[part],
                              metrics.t_diverged[part], metrics.bound, metrics.stop)
        self.pk, self.head, self.rows, self.t_prev, self.k_last, self.done = pk, 0, 0, 0.0, 0, False

    def step(self, k0: int, k1: int, steps: int, control_dt: float, n_sub: int, ref_tab, noise, noise_kinds, hold: bool,
             every: int, buffers, signals_every: int, sig) -> None:
        """Steps k0 .. k1 - 1 (noise: the whole batch's draws for them)."""
        if not self.whole:
            noise = np.ascontiguousarray(noise[:, :, self.part])
        x, uc, params, config, terms, gusts, t_base, dt = self.plant
        gravity, tau, exact, bias_a, bias_g, w_prev, live, ring = self.sensors
        kind, cols, state, out, g = self.controller
        windows, acc, run, diverged, t_div, bound, stop = self.metric_arrays
        buf_t, buf_x, buf_ref, buf_cmd = buffers
        sig_t, sig_out, sig_state = sig
        self.k_last, self.pk, self.head, self.rows, self.t_prev, done = run_chunk(
            k0, k1, steps, control_dt, n_sub, ref_tab, noise, noise_kinds, x, uc, params, config, terms, gusts, t_base,
            self.pk, dt, gravity, tau, exact, bias_a, bias_g, w_prev, live, ring, self.head, kind, cols, state,
            out, g, self.t_prev, hold, self.held, windows, acc, run, diverged, t_div, bound, stop,
            every, buf_t, buf_x, buf_ref, buf_cmd, signals_every, sig_t, sig_out, sig_state, self.rows)
        self.done = bool(done)

    def finish(self) -> None:
        if not self.whole:
            self.metrics.acc[:, self.part] = self.acc


def run(controller, trajectory, plant, sensors, metrics, series, steps: int, control_dt: float, n_sub: int,
        hold: bool, signals_every: int, ref0, threads: int = 1) -> None:
    """`simulate`'s loop for steps 0 .. steps (it has reset the plant, sensors and controller; `ref0` is the
    reference at t = 0): fills `metrics` and `series` as the Python loop does, and leaves the controller's state
    at its last update.

    threads > 1 (a batch that keeps no time series): the vehicles split into that many parts, each run by the
    kernel on its own thread (it releases the GIL). Vehicles are independent, so every metric is the same to the
    bit; a part whose vehicles have all diverged stops there, while the one-thread loop steps them on until the
    last vehicle diverges: only their controller states (which mean nothing then) differ.
    """
    n = plant.n
    pl = plant.kernel_arrays()
    sn = sensors.kernel_arrays(control_dt)
    lk = controller.loop_kernel()
    hold = hold and lk.holds_on_ground         # a law without ground hold (Se3) keeps its `held` all False
    sig_rows = (steps // signals_every + 1) if signals_every else 0
    sig = (np.zeros(sig_rows), np.zeros((sig_rows, n, lk.out.shape[1])), np.zeros((sig_rows, n, lk.state.shape[1])))
    noise_kinds = np.array([kind for kind, _ in sn.noise], dtype=np.int64)
    scales = np.array([scale for _, scale in sn.noise]).reshape(1, -1, 1, 1)
    per_chunk = chunk_steps(n, len(noise_kinds))
    ref_tab = np.zeros((per_chunk, R_DIM))
    every, buffers = series.every, series.buffers()
    parts = [_Lane(a, b, n, pl, sn, lk, metrics, pl.k)
             for a, b in lanes(n, threads, every == 0 and signals_every == 0)]
    pool = ThreadPoolExecutor(len(parts)) if len(parts) > 1 else None
    try:
        k0 = 0
        while k0 <= steps:
            k1 = min(steps + 1, k0 + per_chunk)
            for c, k in enumerate(range(k0, k1)):
                ref = ref0 if k == 0 else trajectory.sample(k * control_dt)
                r = ref_tab[c]
                r[R_P:R_P + 3], r[R_V:R_V + 3], r[R_A:R_A + 3] = ref.p_enu, ref.v_enu, ref.a_enu
                r[R_J:R_J + 3], r[R_S:R_S + 3] = ref.jerk_enu, ref.snap_enu
                r[R_YAW], r[R_YAW_RATE], r[R_YAW_ACC] = ref.yaw, ref.yaw_rate, ref.yaw_acc
            draws = k1 - k0 - (1 if k0 == 0 else 0)      # step 0 samples nothing
            noise = np.zeros((k1 - k0, len(noise_kinds), n, 3))
            if len(noise_kinds) and draws:
                noise[k1 - k0 - draws:] = sn.rng.normal(0.0, scales, (draws, len(noise_kinds), n, 3))
            args = (k0, k1, steps, control_dt, n_sub, ref_tab, noise, noise_kinds, hold, every, buffers, signals_every,
                    sig)
            active = [lane for lane in parts if not lane.done]
            if pool is None:
                active[0].step(*args)
            else:
                for future in [pool.submit(lane.step, *args) for lane in active]:
                    future.result()
            if all(lane.done for lane in parts):
                break
            k0 = k1
    finally:
        if pool is not None:
            pool.shutdown()
    for lane in parts:
        lane.finish()
    last = max(parts, key=lambda lane: lane.k_last)
    plant.advance(last.pk - pl.k)
    controller.set_time(last.t_prev)
    series.rows = last.k_last // every + 1 if every else 0
    rows = last.rows
    series.set_signals(sig[0][:rows], np.concatenate([sig[1][:rows], sig[2][:rows]], axis=2), controller)
