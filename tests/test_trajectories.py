"""Trajectory library: analytic derivatives, the paper's helix, minimum snap, take-off / landing, file errors."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from offboard.trajectories.analytic import FigureEight, Helix, Hover
from offboard.trajectories.common import TrajectoryError, eval_scaled, make_reference, reference_stack
from offboard.trajectories.minsnap import MinimumSnap, min_derivative_spline
from offboard.trajectories.segments import PolynomialSegment, WithTakeoff, landing_segment
from offboard.trajectories.spec import from_spec
from offboard.trajectories.waypoints import load_waypoints

# Central differences with step H: truncation error h^2/6 max|f'''| of the differentiated quantity, which for
# every trajectory here is below ~1e-7 (helix: 3 w^6 H^2 / 6 ~ 5e-9), while rounding adds ~eps |f| / H ~ 1e-11.
# FD_TOL leaves two orders of margin over the truncation bound and is still far below any real mistake
# (a wrong sign or factor changes a derivative by O(1)).
H = 1e-4
FD_TOL = 1e-6


def stack_with_yaw(traj, t: float) -> tuple[np.ndarray, np.ndarray]:
    ref = traj.sample(t)
    return reference_stack(ref), np.array([ref.yaw, ref.yaw_rate, ref.yaw_acc])


def assert_derivatives_consistent(traj, times, h: float = H) -> None:
    """Each derivative (v, a, jerk, snap, yaw rate, yaw acc) equals the central difference of the lower one."""
    for t in times:
        lo, lo_yaw = stack_with_yaw(traj, t - h)
        hi, hi_yaw = stack_with_yaw(traj, t + h)
        mid, mid_yaw = stack_with_yaw(traj, t)
        scale = 1.0 + np.abs(mid).max()
        np.testing.assert_allclose((hi[:-1] - lo[:-1]) / (2 * h), mid[1:], rtol=0, atol=FD_TOL * scale,
                                   err_msg=f"{traj.name} at t={t}")
        np.testing.assert_allclose((hi_yaw[:-1] - lo_yaw[:-1]) / (2 * h), mid_yaw[1:], rtol=0,
                                   atol=FD_TOL * (1.0 + np.abs(mid_yaw).max()), err_msg=f"{traj.name} yaw at t={t}")


def test_helix_matches_paper_at_hand_picked_times():
    helix = Helix()
    r = helix.sample(0.0)
    np.testing.assert_allclose(r.p_enu, [0.0, 3.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(r.v_enu, [3.0, 0.0, 1.0], atol=1e-15)
    np.testing.assert_allclose(r.a_enu, [0.0, -3.0, 0.0], atol=1e-15)
    assert (r.yaw, r.yaw_rate, r.yaw_acc) == (0.0, 1.0, 0.0)
    r = helix.sample(math.pi / 2)
    np.testing.assert_allclose(r.p_enu, [3.0, 0.0, math.pi / 2], atol=1e-12)
    np.testing.assert_allclose(r.v_enu, [0.0, -3.0, 1.0], atol=1e-12)
    assert r.yaw == pytest.approx(1.0) and r.yaw_rate == pytest.approx(0.0, abs=1e-15)
    assert r.yaw_acc == pytest.approx(-1.0)
    # eq. (des_tra) literally at an arbitrary time
    t = 7.3
    r = helix.sample(t)
    np.testing.assert_allclose(r.p_enu, [3 * math.sin(t), 3 * math.cos(t), t], rtol=1e-15)
    assert r.yaw == math.sin(t)


def test_helix_parameters_and_centre():
    r = Helix(radius_m=2.0, omega_rad_s=0.5, climb_rate_m_s=0.0, centre_enu=(1.0, -1.0, 2.0)).sample(0.0)
    np.testing.assert_allclose(r.p_enu, [1.0, 1.0, 2.0])
    np.testing.assert_allclose(r.v_enu, [1.0, 0.0, 0.0])
    assert np.linalg.norm(r.a_enu) == pytest.approx(2.0 * 0.25)  # R w^2


def test_hover_is_constant():
    hover = Hover((1.0, 2.0, 3.0), yaw=0.5)
    for t in (0.0, 1.0, 1e4):
        r = hover.sample(t)
        np.testing.assert_array_equal(r.p_enu, [1.0, 2.0, 3.0])
        assert not reference_stack(r)[1:].any() and (r.yaw, r.yaw_rate, r.yaw_acc) == (0.5, 0.0, 0.0)
    assert hover.duration_s is None


def test_reference_arrays_are_float64_and_not_shared():
    hover = Hover((1.0, 2.0, 3.0))
    a, b = hover.sample(0.0), hover.sample(0.0)
    a.p_enu[0] = 99.0
    assert b.p_enu[0] == 1.0 and hover.sample(0.0).p_enu[0] == 1.0
    for arr in reference_stack(Helix().sample(1.0)):
        assert arr.dtype == np.float64 and arr.shape == (3,)


@pytest.mark.parametrize("traj", [Helix(), Helix(radius_m=1.5, omega_rad_s=2.0, yaw_omega_rad_s=0.3),
                                  FigureEight(), FigureEight.aggressive(), Hover((0.0, 0.0, 1.0))],
                         ids=lambda tr: tr.name)
def test_analytic_derivatives_match_finite_differences(traj):
    assert_derivatives_consistent(traj, np.linspace(0.0, 20.0, 57))


def test_figure_eight_shape_and_aggressive_peak():
    f8 = FigureEight(size_x_m=2.0, size_y_m=1.0, period_s=10.0, centre_enu=(0.0, 0.0, 2.5))
    ts = np.linspace(0.0, 10.0, 2001)
    p = np.array([f8.sample(t).p_enu for t in ts])
    assert np.allclose(p[:, 2], 2.5) and p[:, 0].max() == pytest.approx(2.0) and p[:, 1].max() == pytest.approx(1.0)
    np.testing.assert_allclose(f8.sample(10.0).p_enu, f8.sample(0.0).p_enu, atol=1e-12)  # periodic
    np.testing.assert_allclose(f8.sample(5.0).p_enu, [0.0, 0.0, 2.5], atol=1e-12)      # crosses the centre
    aggressive = FigureEight.aggressive()
    acc = np.array([np.linalg.norm(aggressive.sample(t).a_enu[:2])
                    for t in np.linspace(0.0, aggressive.period_s, 4001)])
    assert acc.max() == pytest.approx(0.5 * 9.80665, rel=1e-4)


# --- minimum snap --------------------------------------------------------------------------------------------

WAYPOINTS = np.array([[0.0, 0.0, 1.0], [2.0, 0.5, 1.5], [3.0, 3.0, 2.5], [0.0, 4.0, 2.0], [-1.0, 1.0, 1.0]])
TIMES = np.array([0.0, 2.0, 3.5, 6.0, 9.0])
GAUSS_S, GAUSS_W = np.polynomial.legendre.leggauss(8)  # exact for polynomials up to degree 15


def snap_integral_by_quadrature(sample, knots) -> float:
    """Integral of |snap|^2 from `sample(t).snap_enu`, Gauss-Legendre on each piece (independent of the solver)."""
    total = 0.0
    for t0, t1 in zip(knots[:-1], knots[1:]):
        for s, w in zip(GAUSS_S, GAUSS_W):
            total += 0.5 * (t1 - t0) * w * float(np.sum(sample(t0 + 0.5 * (t1 - t0) * (s + 1.0)).snap_enu ** 2))
    return total


def rest(p, yaw=0.0):
    d = np.zeros((5, 3))
    d[0] = p
    return make_reference(d, yaw, 0.0, 0.0)


@pytest.fixture(scope="module")
def minsnap():
    return MinimumSnap(WAYPOINTS, TIMES, yaws_rad=[0.0, 0.5, 1.5, 3.0, 2.0])


def test_minsnap_passes_through_waypoints_at_their_times(minsnap):
    for p, t, yaw in zip(WAYPOINTS, TIMES, [0.0, 0.5, 1.5, 3.0, 2.0]):
        r = minsnap.sample(t)
        np.testing.assert_allclose(r.p_enu, p, atol=1e-9)
        assert r.yaw == pytest.approx(yaw, abs=1e-9)
    assert minsnap.duration_s == 9.0


def test_minsnap_rest_to_rest_and_holds_outside(minsnap):
    for t in (0.0, 9.0):
        r = minsnap.sample(t)
        np.testing.assert_allclose(reference_stack(r)[1:4], 0.0, atol=1e-10)  # v, a, jerk
        assert abs(r.yaw_rate) < 1e-10 and abs(r.yaw_acc) < 1e-10
    before, after = minsnap.sample(-1.0), minsnap.sample(20.0)
    np.testing.assert_array_equal(before.p_enu, WAYPOINTS[0])
    np.testing.assert_array_equal(after.p_enu, WAYPOINTS[-1])
    assert not reference_stack(after)[1:].any() and after.yaw == 2.0


def test_minsnap_is_c6_at_interior_waypoints(minsnap):
    """Continuity up to snap is imposed; 5th and 6th come out continuous only at the optimum (Euler-Lagrange)."""
    for i in range(len(TIMES) - 2):
        left = eval_scaled(minsnap.coeffs_enu[i], 1.0, minsnap.durations_s[i], 7)
        right = eval_scaled(minsnap.coeffs_enu[i + 1], 0.0, minsnap.durations_s[i + 1], 7)
        scale = 1.0 + np.abs(left).max(axis=1, keepdims=True)
        assert (np.abs(left - right) <= 1e-8 * scale).all(), f"junction {i + 1}: {left - right}"
        ly = eval_scaled(minsnap.yaw_coeffs[i], 1.0, minsnap.durations_s[i], 5)
        ry = eval_scaled(minsnap.yaw_coeffs[i + 1], 0.0, minsnap.durations_s[i + 1], 5)
        np.testing.assert_allclose(ly, ry, atol=1e-8 * (1.0 + np.abs(ly).max()))  # min-jerk yaw: C^4


def test_minsnap_single_segment_is_the_rest_to_rest_septic():
    m = MinimumSnap([[0.0, 0.0, 0.0], [1.0, -2.0, 3.0]], [0.0, 4.0])
    for t in np.linspace(0.0, 4.0, 9):
        s = t / 4.0
        shape = 35 * s**4 - 84 * s**5 + 70 * s**6 - 20 * s**7
        np.testing.assert_allclose(m.sample(t).p_enu, shape * np.array([1.0, -2.0, 3.0]), atol=1e-12)


def test_minsnap_snap_integral_beats_feasible_alternatives(minsnap):
    cost = snap_integral_by_quadrature(minsnap.sample, TIMES)
    assert minsnap.snap_integral() == pytest.approx(cost, rel=1e-9)
    # Alternative 1: stop at every waypoint (degree 9, rest in v, a, jerk, snap): feasible, continuous to snap.
    stops = [PolynomialSegment(rest(p0), rest(p1), t1 - t0)
             for p0, p1, t0, t1 in zip(WAYPOINTS[:-1], WAYPOINTS[1:], TIMES[:-1], TIMES[1:])]

    def stop_and_go(t):
        i = min(int(np.searchsorted(TIMES, t, side="right")) - 1, len(stops) - 1)
        return stops[i].sample(t - TIMES[i])

    # Alternative 2: the minimum-crackle spline (degree 9, C^8), also rest-to-rest and through the waypoints.
    crackle = min_derivative_spline(WAYPOINTS, np.diff(TIMES), order=5)

    def min_crackle(t):
        i = min(int(np.searchsorted(TIMES, t, side="right")) - 1, len(crackle) - 1)
        d = eval_scaled(crackle[i], (t - TIMES[i]) / (TIMES[i + 1] - TIMES[i]), TIMES[i + 1] - TIMES[i], 5)
        return make_reference(d, 0.0, 0.0, 0.0)

    for alternative in (stop_and_go, min_crackle):
        assert np.allclose(alternative(TIMES[2]).p_enu, WAYPOINTS[2])
        assert np.allclose(reference_stack(alternative(0.0))[1:4], 0.0, atol=1e-9)
        assert snap_integral_by_quadrature(alternative, TIMES) > 1.01 * cost


def test_minsnap_derivatives_match_finite_differences(minsnap):
    times = np.linspace(0.05, 8.95, 61)
    times = times[np.min(np.abs(times[:, None] - TIMES[None, :]), axis=1) > 2 * H]
    assert_derivatives_consistent(minsnap, times)


def test_minsnap_average_speed_allocates_times_by_length():
    m = MinimumSnap([[0.0, 0.0, 2.0], [3.0, 0.0, 2.0], [3.0, 4.0, 2.0]], average_speed_m_s=0.5)
    np.testing.assert_allclose(m.times_s, [0.0, 6.0, 14.0])
    assert m.yaw_coeffs is None and m.sample(3.0).yaw == 0.0


# --- take-off and landing ------------------------------------------------------------------------------------

TAKEOFF_CASES = [Helix(centre_enu=(0.0, 0.0, 2.0)), FigureEight(), FigureEight.aggressive(), Hover((1.0, 2.0, 1.5)),
                 MinimumSnap(WAYPOINTS, TIMES)]


@pytest.mark.parametrize("traj", TAKEOFF_CASES, ids=["helix", "figure8", "figure8-aggressive", "hover", "minsnap"])
def test_takeoff_starts_at_rest_climbs_straight_up_and_joins_the_trajectory(traj):
    start = (0.5, -0.5, 0.0)
    flight = WithTakeoff(traj, start_position_enu=start, start_yaw=0.3, hover_s=0.5)
    for t in (0.0, 0.25, 0.5):
        r = flight.sample(t)
        np.testing.assert_allclose(r.p_enu, start, atol=1e-12)
        np.testing.assert_allclose(reference_stack(r)[1:], 0.0, atol=1e-12)
        assert r.yaw == pytest.approx(0.3) and r.yaw_rate == pytest.approx(0.0, abs=1e-12)
    climb, join = flight.segments          # every case starts away from the start's vertical
    for t in np.linspace(0.0, climb.duration_s, 23):   # no sideways motion, no turn, until 1 m up, at rest
        r = climb.sample(t)
        np.testing.assert_allclose(reference_stack(r)[:, 0:2], [start[0:2]] + [[0.0, 0.0]] * 4, atol=1e-12)
        assert r.yaw == pytest.approx(0.3) and 0.0 <= r.p_enu[2] <= 1.0 + 1e-9
    top = climb.sample(climb.duration_s)
    np.testing.assert_allclose(top.p_enu, [0.5, -0.5, 1.0], atol=1e-12)
    np.testing.assert_allclose(reference_stack(top)[1:], 0.0, atol=1e-9)
    end, target = join.sample(join.duration_s), traj.sample(0.0)
    np.testing.assert_allclose(reference_stack(end), reference_stack(target), rtol=0, atol=1e-9)
    assert (end.yaw, end.yaw_rate, end.yaw_acc) == pytest.approx((target.yaw, target.yaw_rate, target.yaw_acc),
                                                                 abs=1e-9)
    assert flight.takeoff_duration_s == pytest.approx(0.5 + climb.duration_s + join.duration_s)
    for t in (0.0, 1.3, 4.0):
        np.testing.assert_allclose(flight.sample(flight.takeoff_duration_s + t).p_enu, traj.sample(t).p_enu,
                                   atol=1e-12)  # (T + t) - T differs from t by rounding only
    assert join.peaks()[3] >= 0.5 - 1e-6  # the join stays above half the climb
    times = np.linspace(0.0, flight.takeoff_duration_s + 2.0, 61)
    junctions = np.array([0.5, 0.5 + climb.duration_s, flight.takeoff_duration_s])
    # The 2.3 s climb's degree-9 polynomial has a 7th derivative of ~600 m/s^7 (9!/2! / T^7 for 1 m): with H its
    # snap's central difference is off by H^2/6 x 600 = 1e-6; H / 4 cuts that 16-fold, rounding stays ~1e-10.
    h = H / 4
    assert_derivatives_consistent(flight, times[np.min(np.abs(times[:, None] - junctions), axis=1) > 2 * h], h)


def test_takeoff_straight_onto_a_state_at_rest_above_the_start_or_when_asked_is_one_segment():
    hover = WithTakeoff(Hover((1.0, 2.0, 1.5)), start_position_enu=(1.03, 1.98, 0.0))   # 3.6 cm off: estimate noise
    (direct,) = hover.segments
    assert hover.takeoff_duration_s == pytest.approx(0.5 + direct.duration_s)
    np.testing.assert_allclose(reference_stack(direct.sample(direct.duration_s))[0], [1.0, 2.0, 1.5], atol=1e-9)
    helix = Helix(centre_enu=(0.0, 0.0, 2.0))
    (one,) = WithTakeoff(helix, climb_first=False).segments
    np.testing.assert_allclose(reference_stack(one.sample(one.duration_s)), reference_stack(helix.sample(0.0)),
                               atol=1e-9)
    assert len(WithTakeoff(Hover((1.0, 0.0, 0.05))).segments) == 1     # less than MIN_CLIMB_M up: no climb


def test_takeoff_duration_heuristic_and_overrides():
    helix = Helix(centre_enu=(0.0, 0.0, 2.0))
    auto = WithTakeoff(helix, climb_first=False)
    speed, acc, yaw_rate, _ = auto.segments[0].peaks()
    # limits: max(1.5 m/s, 1.5 |v(0)|), max(2 m/s^2, 1.5 |a(0)|), max(1 rad/s, 1.5 |yaw rate(0)|)
    assert speed <= 1.5 * math.sqrt(10.0) and acc <= 1.5 * 3.0 and yaw_rate <= 1.5
    t_auto = auto.segments[0].duration_s
    shorter = WithTakeoff(helix, duration_s=0.95 * t_auto, hover_s=0.0, climb_first=False)
    assert max(np.array(shorter.segments[0].peaks()[:3]) / [1.5 * math.sqrt(10.0), 4.5, 1.5]) > 1.0
    assert shorter.takeoff_duration_s == pytest.approx(0.95 * t_auto)
    with pytest.raises(TrajectoryError, match="duration_s fixes the one direct segment"):
        WithTakeoff(helix, duration_s=3.0)
    np.testing.assert_allclose(WithTakeoff(helix).sample(0.0).p_enu, [0.0, 3.0, 0.0])  # default: below the start
    assert auto.duration_s is None and auto.name == "takeoff+helix"
    timed = WithTakeoff(MinimumSnap(WAYPOINTS, TIMES), hover_s=1.0)
    assert timed.duration_s == pytest.approx(timed.takeoff_duration_s + 9.0)


def test_takeoff_turns_the_short_way():
    flight = WithTakeoff(Hover((0.0, 0.0, 2.0), yaw=0.0), start_yaw=2 * math.pi - 0.1)
    assert flight.sample(0.0).yaw == pytest.approx(-0.1)
    assert flight.segments[0].peaks()[2] < 0.2


def test_takeoff_refuses_a_trajectory_starting_on_the_ground_while_climbing():
    with pytest.raises(TrajectoryError, match="below z = 0 m"):
        WithTakeoff(Helix())  # the paper's helix starts at z = 0 moving up: any climb onto it must dig in


@pytest.mark.parametrize("traj,t", [(Helix(centre_enu=(0.0, 0.0, 2.0)), 10.0), (FigureEight.aggressive(), 3.0),
                                    (Hover((1.0, 1.0, 2.0), yaw=1.0), 0.0)], ids=["helix", "figure8", "hover"])
def test_landing_from_any_state_ends_at_rest_on_the_ground(traj, t):
    start = traj.sample(t)
    landing = landing_segment(start, touchdown_position_enu=(0.0, 0.0, 0.0))
    np.testing.assert_allclose(reference_stack(landing.sample(0.0)), reference_stack(start), atol=1e-9)
    end = landing.sample(landing.duration_s)
    np.testing.assert_allclose(end.p_enu, [0.0, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(reference_stack(end)[1:], 0.0, atol=1e-9)
    assert end.yaw == pytest.approx(start.yaw) and abs(end.yaw_rate) < 1e-9
    assert landing.peaks()[3] >= -1e-6
    np.testing.assert_allclose(landing.sample(landing.duration_s + 5.0).p_enu, end.p_enu)
    assert_derivatives_consistent(landing, np.linspace(0.01, landing.duration_s - 0.01, 31))


def test_landing_default_touchdown_is_straight_below():
    landing = landing_segment(Hover((2.0, -1.0, 3.0)).sample(0.0))
    np.testing.assert_allclose(landing.sample(landing.duration_s).p_enu, [2.0, -1.0, 0.0], atol=1e-9)
    assert landing.peaks()[0] <= 1.0 and landing.name == "landing"


# --- waypoint files and specs --------------------------------------------------------------------------------

GOOD = """
[[waypoints]]
position_enu_m = [0, 0, 1]
time_s = 0
[[waypoints]]
position_enu_m = [1, 0, 1]
time_s = 2
"""
WP = "[[waypoints]]\nposition_enu_m = [0, 0, 1]\n"
BAD_FILES = {
    "missing waypoints": ("average_speed_m_s = 1.0\n", "waypoints: missing"),
    "missing position": ("average_speed_m_s = 1.0\n" + WP + "[[waypoints]]\ntime_s = 1\n",
                         "waypoints[1].position_enu_m: missing"),
    "position not a list": ("average_speed_m_s = 1.0\n" + WP + '[[waypoints]]\nposition_enu_m = "up"\n',
                            "waypoints[1].position_enu_m: expected a list of 3 numbers"),
    "position too short": ("average_speed_m_s = 1.0\n" + WP + "[[waypoints]]\nposition_enu_m = [1, 2]\n",
                           "waypoints[1].position_enu_m: expected 3 numbers"),
    "position element": ("average_speed_m_s = 1.0\n" + WP + '[[waypoints]]\nposition_enu_m = [1, "a", 2]\n',
                         "waypoints[1].position_enu_m[1]: expected a number"),
    "time wrong type": (GOOD.replace("time_s = 2", 'time_s = "2"'), "waypoints[1].time_s: expected a number"),
    "yaw bool": (GOOD.replace("time_s = 2", "time_s = 2\nyaw_rad = true").replace("time_s = 0",
                                                                                   "time_s = 0\nyaw_rad = 0"),
                 "waypoints[1].yaw_rad: expected a number"),
    "one waypoint": ("average_speed_m_s = 1.0\n" + WP, "waypoints: need at least 2, got 1"),
    "times not increasing": (GOOD.replace("time_s = 2", "time_s = 0"), "waypoints[1].time_s: must exceed"),
    "first time not zero": (GOOD.replace("time_s = 0", "time_s = 1").replace("time_s = 2", "time_s = 3"),
                            "waypoints[0].time_s: must be 0"),
    "unknown top key": ("speed = 2\n" + GOOD, "speed: unknown key"),
    "unknown waypoint key": (GOOD.replace("time_s = 2", "time_s = 2\nvelocity = [0, 0, 0]"),
                             "waypoints[1].velocity: unknown key"),
    "time at some waypoints": (GOOD.replace("time_s = 2\n", ""), "waypoints[1].time_s: missing"),
    "speed and times": ("average_speed_m_s = 1.0\n" + GOOD, "average_speed_m_s: not with time_s"),
    "no timing": (WP + "[[waypoints]]\nposition_enu_m = [1, 0, 1]\n", "give time_s at every waypoint or"),
    "zero speed": ("average_speed_m_s = 0.0\n" + WP + "[[waypoints]]\nposition_enu_m = [1, 0, 1]\n",
                   "average_speed_m_s: must be > 0"),
    "repeated point": ("average_speed_m_s = 1.0\n" + WP + WP, "waypoints[1].position_enu_m: same as the previous"),
    "waypoints not tables": ("waypoints = [1, 2]\n", "waypoints: expected an array of [[waypoints]] tables"),
    "name not a string": ("name = 3\n" + GOOD, "name: expected a non-empty string"),
    "invalid toml": ("waypoints = [\n", "not valid TOML"),
}


@pytest.mark.parametrize("name", BAD_FILES)
def test_bad_waypoint_file_gives_one_line_error(tmp_path, name):
    text, expected = BAD_FILES[name]
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(TrajectoryError) as info:
        load_waypoints(path)
    message = str(info.value)
    assert "\n" not in message and message.startswith(f"{path}: ") and expected in message, message


def test_missing_waypoint_file(tmp_path):
    with pytest.raises(TrajectoryError, match=r"nope\.toml: cannot read"):
        load_waypoints(tmp_path / "nope.toml")


def test_waypoint_file_loads(tmp_path):
    path = tmp_path / "good.toml"
    path.write_text(GOOD)
    m = load_waypoints(path)
    assert m.name == "good" and m.duration_s == 2.0
    np.testing.assert_allclose(m.sample(2.0).p_enu, [1.0, 0.0, 1.0], atol=1e-12)


@pytest.mark.parametrize("name", ["square", "slalom"])
def test_shipped_example_files_load_and_fly(name):
    m = from_spec(f"minsnap:{Path(__file__).parents[1] / 'scenarios' / 'files' / name}.toml")
    assert m.name == name and m.duration_s > 0
    flight = WithTakeoff(m)
    assert flight.duration_s == pytest.approx(flight.takeoff_duration_s + m.duration_s)


def test_from_spec_builds_each_kind():
    assert from_spec("helix") == Helix()
    assert from_spec("helix:radius=2,omega=0.5,z=2") == Helix(radius_m=2.0, omega_rad_s=0.5, centre_enu=(0, 0, 2))
    assert from_spec("hover") == Hover((0.0, 0.0, 2.0))
    assert from_spec("hover:x=1,y=2,z=3,yaw=0.5") == Hover((1.0, 2.0, 3.0), yaw=0.5)
    assert from_spec("figure8") == FigureEight()
    assert from_spec("figure8:period=6,size_x=3") == FigureEight(size_x_m=3.0, period_s=6.0)
    fast = from_spec("figure8:lateral_acc=4.9")
    assert fast.peak_lateral_acc_m_s2() == pytest.approx(4.9)


@pytest.mark.parametrize("spec,expected", [
    ("spiral", "unknown trajectory 'spiral' (known: helix, hover, figure8, minsnap:FILE, ulog:FILE)"),
    ("helix:rad=2", "rad: unknown option for helix"),
    ("helix:radius=big", "radius: expected key=number"),
    ("hover:z", "z: expected key=number"),
    ("minsnap", "minsnap needs a waypoint file"),
    ("figure8:period=-1", "period_s: must be > 0"),
    ("figure8:period=3,lateral_acc=2", "period, lateral_acc: give one or the other"),
])
def test_bad_spec_gives_clear_error(spec, expected):
    with pytest.raises(TrajectoryError) as info:
        from_spec(spec)
    assert expected in str(info.value) and "\n" not in str(info.value)
