"""`scenarios tune`: one tuner for every controller (scenarios/tune.py)."""
import math

import numpy as np
import pytest

from offboard.controllers.registry import make_controller
from scenarios import mrise_space
from scenarios.tune import (SPACES, TRAIN_SEEDS, Task, evaluate, feasible_overrides, space_overrides, start_point, tune,
                            write_tuned)
from sitl_plant.vehicle.params import load_vehicle

NOMINAL = load_vehicle("os4")
TINY = dict(trajectories=("helix",), duration_s=6.0, window_s=(2.0, 6.0))
BAD_SE3 = {"kx_per_kg": 4.0, "kv_per_kg": 1.4, "kr_per_inertia": 27.0, "komega_per_inertia": 7.8}
# a sluggish but feasible MRISE position loop (the attitude loop as shipped)
BAD_MRISE = {"k1": 1.0, "k2": 0.5, "alpha1": 0.0, "kappa1": 0.5, "alpha_f": 0.25, "lambda1_0": 0.0}
BAD = {"se3": BAD_SE3, "mrise": BAD_MRISE}


def _tiny(controller="se3", seed=0, budget=6):
    return tune(controller, budget=budget, batch=3, seed=seed, protocol="idealised", start=BAD[controller],
                seeds=(1001,), flights=TINY)


@pytest.mark.parametrize("controller", ["se3", "mrise"])
def test_tuner_improves_a_deliberately_bad_start_and_same_seed_gives_same_gains(controller):
    a = _tiny(controller)
    assert a.history[0] == pytest.approx(a.start["objective"])   # trial 0 is the bad start
    assert a.best["objective"] < 0.5 * a.start["objective"], (a.start["objective"], a.best["objective"])
    b = _tiny(controller)
    assert a.best_overrides == b.best_overrides and a.history == b.history
    assert a.provenance["seed"] == 0 and a.provenance["library"].startswith("optuna ")


def test_every_search_space_contains_the_shipped_start_and_training_seeds_are_not_evaluation_seeds():
    for controller, space in SPACES.items():
        start = start_point(controller)
        assert set(start) == {p.name for p in space}
        assert all(p.low <= start[p.name] <= p.high for p in space)
    assert min(TRAIN_SEEDS) > 999


@pytest.mark.parametrize("controller", ["amrise", "mrise"])
def test_the_mrise_start_point_maps_back_to_the_shipped_gains(controller):
    gains = space_overrides(controller, start_point(controller))
    shipped = make_controller(controller, NOMINAL).gains
    for name, value in gains.items():
        want = getattr(shipped, name)
        assert value == (max(want) if isinstance(want, tuple) else want), name      # exactly: trial 0 is the start


def test_the_mrise_space_is_feasible_by_construction():
    """Uniform draws of the MRISE search space, mapped to gains and put through the tuner's own gate
    (feasible_overrides: Condition 2, the lag-limited loops, lambda_0 under its cap), counted without flying:
    issue 15's box gave 1 feasible trial of 48. Every mapped gain lies in the documented box."""
    rng = np.random.default_rng(7)
    for controller, n in (("mrise", 200), ("amrise", 100)):
        space = SPACES[controller]
        draws = [{p.name: float(rng.uniform(p.low, p.high)) for p in space} for _ in range(n)]
        draws += [{p.name: end if p.fraction else p.low for p in space} for end in (0.0, 1.0)]   # the ends
        feasible = 0
        for values in draws:
            gains = space_overrides(controller, values)
            assert all(mrise_space.BOX[k][0] <= gains[k] <= mrise_space.BOX[k][1] for k in mrise_space.ORDER), gains
            feasible += feasible_overrides(controller, gains, NOMINAL) is not None
        assert feasible >= 0.9 * len(draws), (controller, feasible, len(draws))


def test_mrise_gains_outside_their_own_stability_conditions_are_not_flown():
    assert feasible_overrides("amrise", {"alpha2": 5.0}, NOMINAL) is None        # attitude_lag fails
    ok = feasible_overrides("amrise", {}, NOMINAL)
    assert ok["lambda1_max"] == 2.7 and ok["lambda2_max"] == 2.03               # the projection caps, per gain set
    res = evaluate(Task("amrise", (("alpha2", 5.0),), seeds=(1001,), protocol="idealised", **TINY))
    assert not res["feasible"] and res["pos_rms_m"] == []
    assert feasible_overrides("se3i", {"ki_per_kg": 50.0}, NOMINAL) == {"ki_per_kg": 50.0}
    res = evaluate(Task("se3i", (("ki_per_kg", 100.0),), seeds=(1001,), protocol="idealised", **TINY))
    assert not res["feasible"]                                                   # Routh: k_i < k_x k_v = 89.6


def test_tuned_gain_file_carries_provenance_and_loads(tmp_path):
    result = _tiny(budget=3)
    path = write_tuned(result, tmp_path / "se3_tuned.toml")
    text = path.read_text()
    for key in ("library: optuna", "sampler: TPESampler", "seed: 0", "budget_trials: 3", "training_seeds: 1001",
                "final_objective_m"):
        assert key in text
    ctrl = make_controller("se3", NOMINAL, path)
    assert ctrl.gains.kx_per_kg == pytest.approx(result.best_overrides["kx_per_kg"])
    assert math.isfinite(result.provenance["final_objective_m"])


def test_cli_tune_refuses_bad_input_with_one_line_and_exit_2():
    import subprocess
    import sys
    for args, problem in ((["nope"], "controller: unknown 'nope'"), (["se3", "--protocol", "bogus"],
                                                                     "protocol: unknown 'bogus'")):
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
                      flights=TINY, evaluate_many=on_engine(engine))
    assert spread.history == serial.history and spread.best_overrides == serial.best_overrides
