"""An in-process flight logged with `log_sim_result`, read back: every entity of the simulate path, its rows."""
from __future__ import annotations

import numpy as np
import pytest
from rerun.chunk import RrdReader

from offboard.controllers.amrise import AdaptiveMrise
from offboard.controllers.gains import load_gains
from offboard.logs.rrd import timed_rows, verify
from offboard.sim.record import log_sim_result
from offboard.sim.simulate import simulate
from offboard.trajectories.analytic import Helix
from sitl_plant.disturbances import Disturbance, StepTerm
from sitl_plant.vehicle.params import load_vehicle
from sitl_plant.vehicle.recording import (NOT_IN_SIMULATE, ONCE, PLANT_RATE, SIGNAL_RATE, TICK_RATE, RecordingError,
                                          entity_table)

DURATION_S, CONTROL_DT, SIGNALS_EVERY = 1.0, 0.004, 5
D1_N = (0.3, -0.2, 0.1)


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    params = load_vehicle("os4")
    nominal = params.scaled(mass=0.1)
    traj = Helix(centre_enu=(0.0, 0.0, 2.0))
    dist = Disturbance((StepTerm("d1", D1_N, 0.5),))
    result = simulate(AdaptiveMrise(nominal, load_gains("amrise")), traj, true_params=params, disturbance=dist,
                      duration_s=DURATION_S, control_dt=CONTROL_DT, signals_every=SIGNALS_EVERY)
    path = tmp_path_factory.mktemp("sim") / "sim.rrd"
    log_sim_result(result, traj, params, log_path=path, disturbance=dist, nominal=nominal)
    return path, result


def _chunks(path, entity):
    return [c for c in RrdReader(path).store().stream().to_chunks() if c.entity_path == "/" + entity]


def _scalars(path, entity) -> np.ndarray:
    (chunk,) = [c for c in _chunks(path, entity) if not c.is_static]
    return np.array(chunk.to_record_batch().column("Scalars:scalars").to_pylist())


def test_the_file_verifies_with_its_footer_and_holds_the_default_blueprint(flight):
    path, _ = flight
    assert verify(path) is None
    assert [b.application_id for b in RrdReader(path).blueprints()] == ["mrise-offboard"]


def test_every_documented_entity_of_the_simulate_path_has_its_rows(flight):
    path, result = flight
    steps, signal_rows = len(result.t), len(result.signals_t)
    assert steps == round(DURATION_S / CONTROL_DT) + 1 and signal_rows == (steps - 1) // SIGNALS_EVERY + 1
    expected = {PLANT_RATE: steps, TICK_RATE: steps, SIGNAL_RATE: signal_rows}
    rows = timed_rows(path)
    checked = 0
    for entity, *_, rate, _ in entity_table():
        if rate in expected:
            assert rows.get("/" + entity) == expected[rate], entity
            checked += 1
        elif NOT_IN_SIMULATE in rate:
            assert not _chunks(path, entity), f"{entity} is documented as absent from simulate recordings"
        elif rate.startswith(ONCE):
            assert any(c.is_static for c in _chunks(path, entity)), entity
    assert checked == len(expected_paths := [e for e, *_, rate, _ in entity_table() if rate in expected])
    documented = {"/" + e for e, *_ in entity_table()} | {"/__properties"}
    assert set(rows) - documented == set(), "every logged entity is in the docs table"
    assert rows["/world/takeoff"] == rows["/world/landing"] == 1 and len(expected_paths) > 40


def test_logged_values_are_the_run_and_the_plant_wrench(flight):
    path, result = flight
    np.testing.assert_allclose(_scalars(path, "plant/position"), result.p[:, 0])
    np.testing.assert_allclose(_scalars(path, "command/thrust")[:, 0], result.thrust_n[:, 0])
    np.testing.assert_allclose(_scalars(path, "controller/xi1"), result.signals["xi1"][:, 0])
    np.testing.assert_allclose(_scalars(path, "reference/position"), result.p_d)
    d1 = _scalars(path, "plant/d1")
    on = result.t >= 0.5
    np.testing.assert_allclose(d1[on], np.broadcast_to(D1_N, d1[on].shape))
    np.testing.assert_allclose(d1[~on], 0.0)
    np.testing.assert_allclose(_scalars(path, "plant/euler"), result.euler[:, 0], atol=1e-12)
    u2 = result.x[:, 0, 13:17] ** 2                                  # the paper's torque matrix on true speeds
    p = load_vehicle("os4")
    np.testing.assert_allclose(_scalars(path, "plant/thrust")[:, 0], p.thrust_coeff_n_s2_per_rad2 * u2.sum(1))
    np.testing.assert_allclose(_scalars(path, "plant/torque")[:, 1],
                               p.arm_length_m * p.thrust_coeff_n_s2_per_rad2 * (u2[:, 0] - u2[:, 2]))


def test_a_vehicle_index_out_of_range_is_one_line_error(flight, tmp_path):
    _, result = flight
    with pytest.raises(RecordingError, match=r"^vehicle: expected 0..0, got 3$"):
        log_sim_result(result, Helix(), load_vehicle("os4"), log_path=tmp_path / "x.rrd", vehicle=3)
