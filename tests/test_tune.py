"""`scenarios tune`: one tuner for every controller (scenarios/tune.py)."""
import math
from pathlib import Path

import pytest

from offboard.controllers.registry import make_controller
from scenarios.tune import (SPACES, Task, budget_for, evaluate, feasible_overrides, lag_extremes,
                            neighbours, space_overrides, start_point, train_vehicles, tune, write_tuned)
from sitl_plant.vehicle.params import load_vehicle

NOMINAL = load_vehicle("os4")
GAINS = Path(__file__).resolve().parents[1] / "offboard" / "controllers" / "gains"
TINY = dict(trajectories=("helix",), duration_s=6.0, window_s=(2.0, 6.0))
BAD_SE3 = {"kx_per_kg": 4.0, "kv_per_kg": 1.4, "kr_per_inertia": 27.0, "komega_per_inertia": 7.8}
# a sluggish MRISE position loop (the attitude loop as shipped: outside the full-loop gate, so repaired first)
BAD_MRISE = {"k1": 1.0, "k2": 0.5, "alpha1": 0.0, "kappa1": 0.5, "alpha_f": 0.25, "lambda1_0": 0.0}
# attitude gains stable over the whole +-30 % lag range at one period of delay (found by hand, issue 25)
ROBUST = {"k3": 3.0, "k4": 3.0, "alpha2": 40.0, "kappa1": 1.0, "lambda2_0": 0.02}
BAD = {"se3": BAD_SE3, "mrise": BAD_MRISE}


def _tiny(controller="se3", seed=0, budget=6):
    return tune(controller, budget=budget, batch=3, seed=seed, protocol="idealised", start=BAD[controller],
                seeds=(1001,), wide=False, flights=TINY)


@pytest.mark.parametrize("controller, budget", [("se3", 6), ("mrise", 10)])
def test_tuner_improves_a_deliberately_bad_start_and_same_seed_gives_same_gains(controller, budget):
    a = _tiny(controller, budget=budget)
    assert a.history[0] == pytest.approx(a.start["objective"])   # trial 0 is the bad start
    assert a.best["objective"] < 0.5 * a.start["objective"], (a.start["objective"], a.best["objective"])
    b = _tiny(controller, budget=budget)
    assert a.best_overrides == b.best_overrides and a.history == b.history
    assert a.provenance["seed"] == 0 and a.provenance["library"].startswith("optuna ")


def test_every_search_space_contains_the_shipped_start_and_training_seeds_are_not_evaluation_seeds():
    from scenarios.compare import vehicle_seed
    for controller, space in SPACES.items():
        start = start_point(controller)
        assert set(start) == {p.name for p in space}
        assert all(p.low <= start[p.name] <= p.high for p in space)
    evaluation = {vehicle_seed(lv, i) for lv in (0.0, 0.1, 0.2, 0.3) for i in range(1, 1000)}
    assert not {sd for _, sd in train_vehicles()} & evaluation
    assert budget_for(len(SPACES["amrise"])) > budget_for(len(SPACES["se3"]))    # the budget grows with d


def test_training_spans_the_lag_extremes_of_the_widest_level():
    """Issue 25 item 3: besides the +-10 % vehicles, the shortest- and longest-lag vehicles at +-30 % (of those
    with thrust to track with)."""
    from sitl_plant.uncertainty import sample_uncertainty
    vehicles = train_vehicles()
    wide = [sd for lv, sd in vehicles if lv == 0.3]
    assert len(wide) == 4 and wide == list(lag_extremes())
    drawn = [sample_uncertainty(NOMINAL, 0.3, 1, sd)[0][0] for sd in wide]
    lags = [p.motor_time_constant_s for p in drawn]
    assert lags[0] < 0.013 and lags[3] > 0.032                                   # 20 ms nominal
    assert max(p.hover_motor_speed_rad_s / p.motor_speed_max_rad_s for p in drawn) <= 0.8


def test_neighbours_move_one_coordinate_each():
    space = SPACES["se3"]
    start = start_point("se3")
    near = neighbours(space, start, 0.15)
    assert len(near) == 2 * len(space)
    for point in near:
        assert sum(point[k] != start[k] for k in start) == 1


def test_the_full_loop_gate_refuses_the_shipped_attitude_gains_and_passes_lag_robust_ones():
    """The gate (mrise_space.gate): the shipped MRISE gains are unstable at the lag extremes of +-30 % at one
    control period of delay (issue 25 item 1), the hand-found robust set is not, and a point of the space maps to
    gains with lambda(0) under the full-loop caps the gate writes into the gain set."""
    why: list = []
    assert feasible_overrides("amrise", {}, NOMINAL, why=why) is None
    assert "UNSTABLE" in why[0] and "10.8-37.1 ms" in why[0]
    ok = feasible_overrides("amrise", ROBUST, NOMINAL)
    assert ok is not None and 0 < ok["lambda2_max"] < 0.1 and ok["lambda1_max"] > 1.0
    for controller in ("amrise", "mrise"):
        point = {**start_point(controller, start=ROBUST), "lambda1_frac": 0.5, "lambda2_frac": 1.0}
        gains = space_overrides(controller, point)
        assert gains["lambda2_0"] <= gains["lambda2_max"] and gains["lambda1_0"] == pytest.approx(
            0.5 * gains["lambda1_max"], rel=1e-5)
        assert feasible_overrides(controller, gains, NOMINAL) is not None


def test_mrise_gains_outside_their_own_stability_conditions_are_not_flown():
    assert feasible_overrides("amrise", {**ROBUST, "alpha2": 5.0}, NOMINAL) is None
    res = evaluate(Task("amrise", (("alpha2", 5.0),), vehicles=((0.1, 1001),), protocol="idealised", **TINY))
    assert not res["feasible"] and not res["flown"] and res["pos_rms_m"] == []
    assert feasible_overrides("se3i", {"ki_per_kg": 50.0}, NOMINAL) == {"ki_per_kg": 50.0}
    res = evaluate(Task("se3i", (("ki_per_kg", 100.0),), vehicles=((0.1, 1001),), protocol="idealised", **TINY))
    assert not res["feasible"]                                                   # Routh: k_i < k_x k_v = 89.6


def test_tuned_gain_file_carries_provenance_and_loads(tmp_path):
    result = _tiny(budget=3)
    path = write_tuned(result, tmp_path / "se3_tuned.toml")
    text = path.read_text()
    for key in ("library: optuna", "sampler: TPESampler", "procedure: start, its 2d coordinate neighbours", "seed: 0",
                "budget_trials: 3", "training_seeds: 1001", "final_objective_m", "final_objective_10pct_m"):
        assert key in text
    ctrl = make_controller("se3", NOMINAL, path)
    assert ctrl.gains.kx_per_kg == pytest.approx(result.best_overrides["kx_per_kg"])
    assert math.isfinite(result.provenance["final_objective_m"])


def test_cli_tune_refuses_bad_input_with_one_line_and_exit_2():
    import subprocess
    import sys
    for args, problem in ((["nope"], "controller: unknown 'nope'"),
                          (["se3", "--protocol", "bogus"], "protocol: unknown 'bogus'"),
                          (["se3", "--also-try", "nope.toml"], "--also-try: nope.toml: no such file")):
        proc = subprocess.run([sys.executable, "-m", "scenarios.cli", "tune", *args], capture_output=True,
                              text=True, timeout=120)
        assert proc.returncode == 2 and "Traceback" not in proc.stderr
        lines = proc.stderr.splitlines()
        assert len(lines) == 1 and lines[0].startswith("scenarios: error: ") and problem in lines[0]


def test_a_study_on_a_local_dask_cluster_gives_the_serial_gains():
    """The tuner's trials on the execution engine (scenarios.engine, two real worker processes) come back in task
    order, so the sampler, and with it the gains, do not depend on where they were flown."""
    from scenarios.engine import Engine
    from scenarios.tune import on_engine
    serial = _tiny(budget=4)
    with Engine.open(2, dashboard=False) as engine:
        spread = tune("se3", budget=4, batch=3, seed=0, protocol="idealised", start=BAD_SE3, seeds=(1001,),
                      wide=False, flights=TINY, evaluate_many=on_engine(engine))
    assert spread.history == serial.history and spread.best_overrides == serial.best_overrides


def test_a_point_we_were_shown_is_flown_after_the_start_and_the_result_is_never_worse(tmp_path):
    """`also_try` (--also-try FILE): the shipped SE(3) gains, flown right after a deliberately bad start, are
    trial 1; with a budget of 2 nothing else is flown, so the best is that point, and the provenance says so. A
    shown point outside the gate (the paper's MRISE gains) is not flown, and the provenance says that too."""
    shown = tmp_path / "shown.toml"
    shown.write_text((GAINS / "se3.toml").read_text())
    res = tune("se3", budget=2, batch=3, seed=0, protocol="idealised", start=BAD_SE3, seeds=(1001,), wide=False,
               flights=TINY, also_try=(str(shown),))
    assert len(res.history) == 2 and res.history[0] == pytest.approx(res.start["objective"])
    assert res.history[1] < 0.5 * res.history[0]                   # the shown point is far better than the start
    assert res.best["objective"] == pytest.approx(res.history[1])
    assert res.provenance["also_tried"].startswith(f"{shown}: ") and " cm (" in res.provenance["also_tried"]
    paper = str(GAINS / "amrise_paper.toml")
    res = tune("mrise", budget=3, batch=3, seed=0, protocol="idealised", seeds=(1001,), wide=False, flights=TINY,
               also_try=(paper,))
    assert res.provenance["also_tried"] == f"{paper}: refused by the gate" and len(res.history) == 3
