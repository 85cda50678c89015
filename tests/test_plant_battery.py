"""The simulated battery (sitl_plant.battery), I/O-free: power from the rotors, the current that delivers it,
charge integrated, open-circuit voltage from the state of charge, sag = current x R_internal."""
from __future__ import annotations

import math

import numpy as np
import pytest

from sitl_plant.battery import MAH_PER_AS, Battery, current_for_power, open_circuit_v, shaft_power_w
from sitl_plant.battery import ELECTRICAL_EFFICIENCY
from sitl_plant.params_protocol import ParamStore
from sitl_plant.vehicle.params import load_vehicle

OS4 = load_vehicle("os4")
HOVER = np.full(4, OS4.hover_motor_speed_rad_s)


def _battery(**params):
    store = ParamStore(params)
    return Battery(store.values, OS4), store


def test_hover_power_current_and_voltage_are_consistent():
    bat, store = _battery()
    bat.update(0.001, HOVER)
    v = store.values
    p_shaft = 4 * OS4.yaw_drag_coeff_nm_s2_per_rad2 * OS4.hover_motor_speed_rad_s ** 3
    assert bat.power_w == pytest.approx(p_shaft / ELECTRICAL_EFFICIENCY)
    s = bat.state()
    # the terminals deliver the electrical power, and the sag is I R below the open-circuit voltage
    assert s.voltage_v * s.current_a == pytest.approx(bat.power_w, rel=1e-9)
    assert open_circuit_v(v, s.remaining) - s.voltage_v == pytest.approx(s.current_a * v["BAT1_R_INTERNAL"])
    # a 650 g quadrotor on a 3S pack: tens of watts, a few amperes
    assert 20.0 < bat.power_w < 100.0 and 2.0 < s.current_a < 8.0 and s.n_cells == 3


def test_stopped_motors_draw_nothing_and_show_the_charged_voltage():
    bat, store = _battery()
    bat.update(1.0, np.zeros(4))
    s = bat.state()
    assert (s.current_a, s.used_mah, s.remaining) == (0.0, 0.0, 1.0)
    assert s.voltage_v == pytest.approx(3 * store.values["BAT1_V_CHARGED"])


def test_more_thrust_more_sag():
    hover, _ = _battery()
    climb, _ = _battery()
    hover.update(0.001, HOVER)
    climb.update(0.001, HOVER * 1.15)
    assert climb.current_a > 1.4 * hover.current_a            # power ~ u^3
    assert climb.state().voltage_v < hover.state().voltage_v - 0.02


def test_charge_used_is_the_integral_of_the_current_and_the_voltage_falls():
    bat, store = _battery(BAT1_CAPACITY=500.0)
    dt, n = 0.004, 5000                                           # 20 s of hover
    bat.update(dt, HOVER)
    v0, charge_as = bat.state().voltage_v, 0.0
    for k in range(2, n + 1):
        charge_as += bat.current_a * dt                         # the current held over the step is charged
        bat.update(k * dt, HOVER)
    s = bat.state()
    assert s.used_mah == pytest.approx(bat.state().current_a * n * dt * MAH_PER_AS, rel=0.02)
    assert s.used_mah == pytest.approx(charge_as * MAH_PER_AS, rel=1e-12)
    assert s.remaining == pytest.approx(1.0 - s.used_mah / 500.0)
    # the open-circuit voltage falls with the charge drawn: 3 cells x 0.55 V x the fraction used
    expected_drop = 3 * (store.values["BAT1_V_CHARGED"] - store.values["BAT1_V_EMPTY"]) * s.used_mah / 500.0
    assert v0 - s.voltage_v == pytest.approx(expected_drop, rel=0.05)


def test_a_parameter_change_applies_at_once():
    bat, store = _battery()
    bat.update(0.001, HOVER)
    sag = bat.current_a * store.values["BAT1_R_INTERNAL"]
    assert store.set("BAT1_R_INTERNAL", 0.1) is None
    bat.update(0.002, HOVER)
    assert bat.current_a * 0.1 > 1.9 * sag
    assert store.set("BAT1_N_CELLS", 4) is None
    bat.update(0.003, np.zeros(4))
    assert bat.state().voltage_v == pytest.approx(4 * store.values["BAT1_V_CHARGED"], abs=1e-3)
    assert store.set("BAT1_V_EMPTY", 4.2) is not None           # not below the charged voltage


@pytest.mark.parametrize("value", [math.nan, math.inf, 1e30, -1e30])
def test_a_broken_state_draws_no_absurd_charge(value):
    bat, _ = _battery()
    bat.update(0.004, np.full(4, value))
    s = bat.state()
    assert math.isfinite(s.voltage_v) and math.isfinite(s.current_a)
    assert s.current_a <= current_for_power(12.15, 0.05, shaft_power_w(OS4.yaw_drag_coeff_nm_s2_per_rad2,
                                                                       np.full(4, 300.0)) / 0.7) + 1e-9


def test_current_for_power_beyond_the_maximum_and_without_resistance():
    assert current_for_power(12.0, 0.0, 24.0) == 2.0
    assert current_for_power(12.0, 1.0, 1000.0) == 6.0           # v^2/4R = 36 W is the most it can deliver
    assert current_for_power(12.0, 0.05, 0.0) == 0.0
