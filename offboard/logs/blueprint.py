"""The default rerun layout of a flight: it opens on the paper's figures, paused at t = 0 on `sim_time`.

Left: Fig. 1 (the 3D flight: true vehicle, estimate axes, desired path, flown path and desired points up to the
time cursor, the d_1 arrow, take-off and landing; then x, y, z, roll, pitch, yaw against their desired values).
Right, one tab each: the paper's figures (Fig. 2 position errors xi_1, Fig. 3 attitude errors xi_3, Fig. 4
adaptive estimates lambda-hat_1, lambda-hat_2, Fig. 5 control inputs T and tau; the paper's labels Fig1, Fig2,
Fig3, adapgains, control), the controller's other signals, motors, estimate against truth, link and events.
Series are picked out of 3-vector entities with `visible_series` overrides, so no signal is logged twice.
"""
from __future__ import annotations

import rerun as rr
import rerun.blueprint as rrb

from sitl_plant.vehicle.recording import (APP_CHANNELS, APP_EVENTS, CONTROLLER_SIGNALS, DESIRED, FLOWN_PATH,
                                          PLANT_CHANNELS, PLANT_EULER, PLANT_EVENTS, PLANT_PARAMETERS, SIM_TIMELINE,
                                          STATUSTEXT)

TRUE, DESIRED_COLOR, ESTIMATE = (60, 140, 255), (210, 210, 210), (255, 150, 0)
_UP_TO_CURSOR = rrb.VisibleTimeRanges(rrb.VisibleTimeRange(
    SIM_TIMELINE, start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.cursor_relative()))
_CHANNELS = {ch.path: ch for ch in PLANT_CHANNELS + APP_CHANNELS + (PLANT_EULER,)}


def _series(path: str) -> tuple[str, ...]:
    if path in _CHANNELS:
        return _CHANNELS[path].series
    return CONTROLLER_SIGNALS[path.removeprefix("controller/")][0]


def _pick(path: str, axis: int, name: str, color) -> rr.SeriesLines:
    """Show only series `axis` of entity `path`, renamed and recoloured (the others stay in the legend, hidden;
    rerun tells series apart by name, so they keep theirs)."""
    names = list(_series(path))
    names[axis] = name
    colors = [(120, 120, 120)] * len(names)
    colors[axis] = color
    return rr.SeriesLines(names=names, colors=colors, visible_series=[i == axis for i in range(len(names))])


# The small Fig. 1 panels carry no legend: rerun lists every series of an entity in it, the hidden ones too, so
# each legend had nine entries for three curves and covered about a third of its panel at the default window
# size (a headless screenshot, bench/screenshot.py, showed it). The colours are the same in all six and in the 3D
# view, and the 3D view's title says them once (in each small title they were cut off).
FIG1_KEY = "grey desired, blue true, orange estimate"


def _versus(title: str, curves: list[tuple[str, int, str, tuple]], *, legend: bool = True) -> rrb.TimeSeriesView:
    """One series of several entities in one plot: curves of (path, axis, legend name, color)."""
    return rrb.TimeSeriesView(name=title, contents=[path for path, *_ in curves],
                              overrides={path: _pick(path, axis, name, color) for path, axis, name, color in curves},
                              plot_legend=None if legend else rrb.PlotLegend(visible=False))


def _plot(title: str, *paths: str) -> rrb.TimeSeriesView:
    return rrb.TimeSeriesView(name=title, contents=list(paths))


def figure_1() -> rrb.Container:
    positions = [_versus(f"Fig. 1: {a} [m]", [("reference/position", i, f"{a}_d", DESIRED_COLOR),
                                                          ("plant/position", i, f"{a} true", TRUE),
                                                          ("estimate/position", i, f"{a} estimate", ESTIMATE)],
                         legend=False)
                 for i, a in enumerate("xyz")]
    attitude = [_versus("Fig. 1: roll phi [rad]", [("controller/phi_d", 0, "phi_d", DESIRED_COLOR),
                                                                 ("plant/euler", 0, "phi true", TRUE),
                                                                 ("estimate/euler", 0, "phi estimate", ESTIMATE)],
                        legend=False),
                _versus("Fig. 1: pitch theta [rad]",
                        [("controller/theta_d", 0, "theta_d", DESIRED_COLOR), ("plant/euler", 1, "theta true", TRUE),
                         ("estimate/euler", 1, "theta estimate", ESTIMATE)], legend=False),
                _versus("Fig. 1: yaw psi [rad]", [("reference/yaw", 0, "psi_d", DESIRED_COLOR),
                                                                ("plant/euler", 2, "psi true", TRUE),
                                                                ("estimate/euler", 2, "psi estimate", ESTIMATE)],
                        legend=False)]
    world = rrb.Spatial3DView(name=f"Fig. 1: flight (ENU, m); in the plots below {FIG1_KEY}", origin="world",
                              overrides={FLOWN_PATH: _UP_TO_CURSOR, DESIRED: _UP_TO_CURSOR})
    return rrb.Vertical(world, rrb.Grid(*positions, *attitude, grid_columns=3), row_shares=[0.6, 0.4])


def paper_figures() -> rrb.Container:
    return rrb.Vertical(
        _plot("Fig. 2: position errors xi_1 = P - P_d [m]", "controller/xi1"),
        _plot("Fig. 3: attitude errors xi_3 [rad]", "controller/xi3"),
        rrb.Horizontal(_plot("Fig. 4: lambda-hat_1 [m/s^3]", "controller/lambda_hat_1"),
                       _plot("Fig. 4: lambda-hat_2 [rad/s^3]", "controller/lambda_hat_2")),
        rrb.Horizontal(_plot("Fig. 5: thrust T [N]", "command/thrust"),
                       _plot("Fig. 5: torque tau [N m]", "command/torque")),
        name="Paper figures")


def controller_internals() -> rrb.Container:
    return rrb.Grid(
        _plot("xi_2 [m/s]", "controller/xi2"), _plot("eta_1 [m/s^2]", "controller/eta1"),
        _plot("F_V [m/s^2]", "controller/F_V"), _plot("xi_4 [rad/s]", "controller/xi4"),
        _plot("eta_2 [rad/s^2]", "controller/eta2"), _plot("tau_Omega [rad/s^2]", "controller/tau_Omega"),
        _plot("omega_d, command filter [rad]", "controller/omega_d"),
        _plot("omega_d_dot [rad/s]", "controller/omega_d_dot"),
        _plot("phi_d, theta_d before the filter [rad]", "controller/phi_d_raw", "controller/theta_d_raw"),
        _plot("torque scale rho [-]: F_V over the nominal need, >= 1", "controller/torque_scale"),
        grid_columns=3, name="Controller")


def motors() -> rrb.Container:
    return rrb.Vertical(
        _plot("motor speed, true [rad/s]", "plant/motor_speed"),
        _plot("motor command: controller / as applied [rad/s]", "command/motor_speed", "plant/motor_command"),
        rrb.Horizontal(_plot("thrust produced [N]", "plant/thrust"), _plot("torque produced [N m]", "plant/torque")),
        _plot("mixer saturated, tilt limited", "command/saturated", "controller/tilt_limited"),
        name="Motors")


def estimate_vs_truth() -> rrb.Container:
    return rrb.Grid(
        _plot("position [m]", "plant/position", "estimate/position"),
        _plot("velocity [m/s]", "plant/velocity", "estimate/velocity"),
        _plot("Euler angles [rad]", "plant/euler", "estimate/euler"),
        _plot("body rates [rad/s]", "plant/body_rates", "estimate/body_rates"),
        _plot("disturbance d_1 [N]", "plant/d1"), _plot("disturbance d_2 [N m]", "plant/d2"),
        grid_columns=2, name="Estimate vs truth")


def link() -> rrb.Container:
    return rrb.Vertical(
        rrb.Horizontal(_plot("messages per simulated second", "link/rx_per_s", "link/tx_per_s"),
                       _plot("lost, signature failures, deadline misses", "link/lost", "link/signature_failures",
                             "link/deadline_misses")),
        rrb.Horizontal(_plot("latency [s]", "link/latency_s"), _plot("control step [s]", "link/loop_compute_s")),
        rrb.TextLogView(name="events and STATUSTEXT", origin="/",
                        contents=[APP_EVENTS, PLANT_EVENTS, STATUSTEXT]),
        rrb.TextDocumentView(name="plant parameters", origin=PLANT_PARAMETERS),
        name="Link and events")


def default_blueprint() -> rrb.Blueprint:
    return rrb.Blueprint(
        rrb.Horizontal(figure_1(),
                       rrb.Tabs(paper_figures(), controller_internals(), motors(), estimate_vs_truth(), link(),
                                active_tab=0),
                       column_shares=[0.55, 0.45]),
        rrb.TimePanel(timeline=SIM_TIMELINE, play_state="paused", state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        auto_views=False)
