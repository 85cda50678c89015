"""The app's tracking metrics are simulate's: `TrackLog` fed what an in-process run saw gives its numbers; divergence
is flagged without ending the metrics; the summary lines say what happened."""
from __future__ import annotations

import numpy as np
import pytest

from mavlink_bridge.link import LinkStats
from offboard.controllers.base import Command, Estimate
from offboard.controllers.metrics import GROUND_CONTACT_M, LIFTOFF_M, TrackingMetrics
from offboard.controllers.registry import make_controller
from offboard.flight.core.control_step import LoopStats
from offboard.flight.core.summary import FlightSummary, TrackLog, finish_summary
from offboard.sim.simulate import SimulationError, simulate
from offboard.trajectories.spec import from_spec
from sitl_plant.vehicle.params import load_vehicle

DT = 0.004
WINDOWS = [(0.5, 2.0), (1.0, 1.5)]


def estimate(x: np.ndarray) -> Estimate:
    z = np.zeros((1, 3))
    return Estimate(p_enu=x[None, 0:3], v_enu=x[None, 3:6], a_enu=z, q_enu_flu=x[None, 6:10],
                    omega_flu=x[None, 10:13], omega_dot_flu=z)


def command(res, k: int) -> Command:
    return Command(thrust_n=res.thrust_n[k], torque_flu_nm=res.torque_flu_nm[k],
                   motor_speed_cmd_rad_s=res.u_cmd_rad_s[k], saturated=res.saturated[k], q_sp_enu_flu=res.q_sp[k],
                   rates_sp_flu=res.rates_sp[k])


def test_tracklog_on_the_states_of_an_in_process_run_gives_its_metrics():
    nominal = load_vehicle("os4")
    trajectory = from_spec("figure8")
    res = simulate(make_controller("amrise", nominal), trajectory, true_params=nominal.scaled(mass=0.1),
                   duration_s=2.0, control_dt=DT, windows=WINDOWS, signals_every=0)
    log = TrackLog(WINDOWS, DT)
    for k, t in enumerate(res.t):
        log.record(float(t), estimate(res.x[k, 0]), trajectory.sample(float(t)), command(res, k))
    for i, (a, b) in enumerate(WINDOWS):
        expected = res.metrics[TrackingMetrics.label(a, b)]
        got = log.metrics(i)
        assert got.pop("saturated_s") == pytest.approx(res.metrics["run"]["saturated_s"][0])
        assert got == pytest.approx({name: v[0] for name, v in expected.items()}, rel=1e-12)
        assert 0 < got["pos_rms_m"] < 0.05
    assert log.diverged_at_s is None and log.k == len(res.t)


def test_divergence_is_flagged_with_its_time_and_the_metrics_go_on():
    ref = from_spec("hover:z=2").sample(0.0)
    cmd = Command(thrust_n=np.array([5.0]), torque_flu_nm=np.zeros((1, 3)), motor_speed_cmd_rad_s=np.zeros((1, 4)),
                  saturated=np.array([False]), q_sp_enu_flu=np.array([[1.0, 0, 0, 0]]), rates_sp_flu=np.zeros((1, 3)))
    x = np.zeros(17)
    x[6] = 1.0
    log = TrackLog([(0.0, 1.0)], DT)
    for k, z in enumerate((2.0, 2.0, 14.0, 2.0)):        # 12 m off at t = 0.008 s, back after
        x[2] = z
        log.record(k * DT, estimate(x), ref, cmd)
    assert log.diverged_at_s == pytest.approx(2 * DT)
    assert log.metrics()["pos_max_m"] == pytest.approx(12.0)       # counted: the metrics did not stop
    stopping = TrackingMetrics(1, [(0.0, 1.0)], DT)               # simulate's default: they stop there
    for k, z in enumerate((2.0, 2.0, 14.0, 2.0)):
        x[2] = z
        stopping.observe(k * DT, x[None, :], ref, cmd)
    assert stopping.window(0)["pos_max_m"][0] == 0.0 and stopping.diverged[0]


def _fly_heights(heights, ref_z) -> TrackingMetrics:
    """TrackingMetrics (simulate's: stopping at divergence) fed level vehicles at heights[k][i] [m] under a hover
    reference at ref_z[k] [m], one step each."""
    zero = np.zeros(len(heights[0]))
    cmd = Command(thrust_n=zero, torque_flu_nm=np.zeros((len(zero), 3)), motor_speed_cmd_rad_s=np.zeros((len(zero), 4)),
                  saturated=zero != 0, q_sp_enu_flu=np.tile([1.0, 0, 0, 0], (len(zero), 1)),
                  rates_sp_flu=np.zeros((len(zero), 3)))
    m = TrackingMetrics(len(zero), [(0.0, 1.0)], DT)
    for k, (row, zr) in enumerate(zip(heights, ref_z)):
        x = np.zeros((len(row), 17))
        x[:, 6], x[:, 2] = 1.0, row
        m.observe(k * DT, x, from_spec(f"hover:z={zr}").sample(0.0), cmd)
    return m


def test_ground_contact_is_the_first_step_on_the_ground_after_the_lift_off():
    """The outcome judge's rule on the ENU height: lifted off above LIFTOFF_M, then at or below GROUND_CONTACT_M.
    Vehicle 0 lands at step 3; 1 never lifts off; 2 diverges (12 m off) before it falls (not counted: its metrics
    stopped); 3 touches the ground exactly at GROUND_CONTACT_M at step 2 and diverges after (counted)."""
    heights = [(0.0, 0.0, 0.0, 0.0), (0.3, 0.1, 0.3, 0.3), (1.0, 0.15, 14.0, GROUND_CONTACT_M),
               (0.04, 0.04, 0.0, 14.0), (0.5, 0.0, 0.0, 0.0)]
    m = _fly_heights(heights, [2.0] * 5)
    assert np.array_equal(m.t_ground_contact, [3 * DT, np.nan, np.nan, 2 * DT], equal_nan=True)
    assert np.array_equal(m.max_height_m, [1.0, 0.15, 14.0, 14.0])         # up to the divergence, included
    assert m.max_height_m[1] <= LIFTOFF_M and np.array_equal(m.diverged, [False, False, True, True])


def test_a_reference_on_the_ground_makes_a_landing_not_a_contact():
    # down to the ground with the reference at 0.1 m (below LIFTOFF_M): no contact; still there once it climbs: one
    m = _fly_heights([(0.0,), (1.0,), (0.0,), (0.0,)], [2.0, 2.0, 0.1, 2.0])
    assert m.t_ground_contact[0] == 3 * DT


def test_bad_windows_are_refused():
    with pytest.raises(SimulationError, match=r"^windows: expected \(start, end\) with 0 <= start < end"):
        TrackingMetrics(1, [(2.0, 1.0)], DT)


def test_summary_lines_name_divergence_and_heartbeat_gaps():
    s = FlightSummary(controlled_s=10.0, diverged_at_s=3.25, heartbeat_gaps=2, messages_received=90,
                      messages_lost=10)
    lines = s.lines()
    assert "diverged at t = 3.25 s under control (position error > 10 m or tilt > 90 deg)" in lines
    assert lines[-1] == "link: 90 received, 0 sent, 10 lost (10.00 %), 0 dropped as invalid, 2 heartbeat gaps"


def test_summary_counts_the_heartbeats_the_gate_ignored():
    from offboard.flight.core.supervisor import HeartbeatGate
    gate = HeartbeatGate()
    assert not gate.admit((1, 1), 1, 2, 0.0)                 # the vehicle's system, another component
    gate.mode(0.0, None, 1)
    gate.mode(1.0, None, 2)                                  # said once ...
    gate.mode(2.0, None, 1)                                  # ... and not repeated
    s = finish_summary(FlightSummary(), plan=None, track=None, loop=LoopStats(), link=LinkStats(), refused={},
                       heartbeat_gaps=0, wall_s=1.0, heartbeats=gate)
    assert s.lines()[-1].endswith("0 heartbeat gaps; 1 HEARTBEATs from another component ignored; 1 unconfirmed "
                                  "mode changes ignored")
