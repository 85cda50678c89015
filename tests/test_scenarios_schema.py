"""Scenario files: every shipped file loads; every kind of bad file is one line naming file and key, also through
the CLI (exit 2, no traceback); the runner's plant configuration and disturbance shift are right."""
from __future__ import annotations

import math
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from scenarios.files import dumps_toml
from scenarios.runner import shift_disturbance
from scenarios.schema import (ScenarioError, load_scenario, scenario_from_dict, scenario_from_resolved,
                              shipped_scenarios)
from sitl_plant.disturbances import disturbance_from_dict

REPO = Path(__file__).resolve().parent.parent
BASE = 'trajectory = "hover:z=2"\n'


def _write(tmp_path: Path, text: str, name: str = "bad.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_every_shipped_scenario_loads():
    paths = shipped_scenarios()
    names = {p.stem for p in paths}
    assert {"paper_helix_10pct", "paper_gains_as_published", "hover_gust", "figure8_aggressive",
            "minsnap_waypoints", "lossy_link", "offboard_loss", "rates_mode_helix", "rates_mode_hover_gust",
            "paper_sweep"} <= names
    for path in paths:
        s = load_scenario(path)
        assert s.name == path.stem
        assert s.description


def test_paper_case_reads_as_the_paper():
    s = load_scenario(REPO / "scenarios" / "paper_helix_10pct.toml")
    assert s.uncertainty.level == pytest.approx(0.10)
    assert s.disturbance == {"d1": [{"kind": "paper_sinusoid", "amplitude_n": 0.5, "t0_s": 15.0}]}
    assert s.duration_s == 30.0 and s.clock == "lockstep" and s.controller == "amrise"
    deltas = s.true_deltas()
    assert all(abs(d) <= 0.10 for d in deltas.values())
    assert deltas == s.true_deltas()                       # seeded: the same vehicle every time
    paper = load_scenario(REPO / "scenarios" / "paper_gains_as_published.toml")
    assert paper.gains == "amrise_paper" and paper.criteria.app_exit == ("diverged",)   # the divergence guard


def test_resolved_scenario_round_trips_through_json(tmp_path):
    import json
    for path in shipped_scenarios():
        s = load_scenario(path)
        back = scenario_from_resolved(json.loads(json.dumps(s.to_dict())))
        assert back == s


BAD_FILES = [
    ("unknown top-level key", BASE + "durations = 3\n", "bad.toml: durations: unknown key"),
    ("unknown key in a table", BASE + "[controller]\nnme = 'amrise'\n", "bad.toml: controller.nme: unknown key"),
    ("wrong type", BASE + "duration_s = 'long'\n", "bad.toml: duration_s: expected a number, got 'long'"),
    ("out of range", BASE + "duration_s = -1\n", "bad.toml: duration_s: must be in (0, 600]"),
    ("bad choice", BASE + "clock = 'fast'\n", "bad.toml: clock: expected one of 'lockstep', 'realtime'"),
    ("missing trajectory", "seed = 1\n", "bad.toml: trajectory: missing"),
    ("bad trajectory", 'trajectory = "spiral"\n', "bad.toml: trajectory: trajectory 'spiral': unknown trajectory"),
    ("seed type", BASE + "seed = 1.5\n", "bad.toml: seed: expected an integer, got 1.5"),
    ("uncertainty level", BASE + "[uncertainty]\nlevel = 2.0\n", "bad.toml: uncertainty.level: must be in [0, 0.99]"),
    ("uncertainty parameter", BASE + "[uncertainty]\nlevel = {mas = 0.1}\n",
     "bad.toml: uncertainty.level.mas: unknown key"),
    ("vehicle", BASE + 'vehicle = "x500"\n', "bad.toml: vehicle: x500: no such vehicle"),
    ("controller", BASE + "[controller]\nname = 'pid'\n", "bad.toml: controller: unknown 'pid' (known: amrise"),
    ("gain override", BASE + "[controller]\nset = {k1 = -1.0}\n", "bad.toml: controller: <override>: position.k1"),
    ("gain file", BASE + "[controller]\ngains = 'nosuch'\n", "bad.toml: controller: nosuch: no such gain set"),
    ("setpoint mode", BASE + "[setpoints]\nmode = 'position'\n", "bad.toml: setpoints.mode: expected one of"),
    ("control rate", BASE + "[setpoints]\nrate_hz = 300\n", "bad.toml: setpoints.rate_hz: the control period"),
    ("disturbance", BASE + "[disturbance]\nd1 = [{kind = 'wind'}]\n", "bad.toml: disturbance.d1[0].kind: expected"),
    ("sensor noise", BASE + "[sensors]\ngyro_noise_rad_s = -1.0\n", "bad.toml: sensors.gyro_noise_rad_s: must be >= 0"),
    ("link", BASE + "[link]\ndrop_probability = 1.5\n", "bad.toml: link.drop_probability: must be a probability"),
    ("link key", BASE + "[link]\nloss = 0.1\n", "bad.toml: link.loss: unknown key"),
    ("failsafe", BASE + "[failsafe]\naction = 'panic'\n", "bad.toml: failsafe.action: expected one of"),
    ("px4 parameter", BASE + "[px4_params]\nMPC_WARP = 1.0\n", "bad.toml: px4_params.MPC_WARP: unknown parameter"),
    ("fault time", BASE + "duration_s = 10\n[faults]\nstop_setpoints_at_s = 12.0\n",
     "bad.toml: faults.stop_setpoints_at_s: must be in (0, 10]"),
    ("criterion signal", BASE + "[[criteria.error]]\nsignal = 'altitude'\nwindow_s = [0, 5]\nmax = 1\n",
     "bad.toml: criteria.error[0].signal: expected one of"),
    ("criterion window", BASE + "duration_s = 10\n[[criteria.error]]\nsignal = 'position'\nwindow_s = [5, 20]\n"
     "max = 1\n", "bad.toml: criteria.error[0].window_s[1]: must be in [0, 10]"),
    ("criterion bound", BASE + "[[criteria.error]]\nsignal = 'position'\nwindow_s = [0, 5]\n",
     "bad.toml: criteria.error[0].max: missing"),
    ("criterion bool", BASE + "[criteria]\nfailsafe = 'yes'\n", "bad.toml: criteria.failsafe: expected true or false"),
    ("app outcome", BASE + "[criteria]\napp_exit = ['crashed']\n", "bad.toml: criteria.app_exit[0]: expected one of"),
    ("sweep table in a flight", BASE + "[sweep]\nseeds = 2\n", "bad.toml: sweep: only for kind"),
    ("sweep controllers", 'kind = "sweep"\ntrajectory = "helix"\n[sweep]\ncontrollers = ["lqr"]\n',
     "bad.toml: sweep.controllers[0]: controller: unknown 'lqr'"),
    ("flight table in a sweep", 'kind = "sweep"\ntrajectory = "helix"\n[link]\ndelay_s = 0.1\n',
     "bad.toml: link: not used by a sweep"),
    ("criterion in a sweep", 'kind = "sweep"\ntrajectory = "helix"\n[criteria]\nland_and_disarm = true\n',
     "bad.toml: criteria.land_and_disarm: unknown key (known: diverged)"),
    ("bad name", BASE + 'name = "a b"\n', "bad.toml: name: use letters, digits"),
    ("not TOML", "trajectory = \n", "bad.toml: not valid TOML"),
]


@pytest.mark.parametrize("case, text, expected", BAD_FILES, ids=[c[0] for c in BAD_FILES])
def test_bad_file_is_one_line_naming_file_and_key(tmp_path, case, text, expected):
    with pytest.raises(ScenarioError) as info:
        load_scenario(_write(tmp_path, text))
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith(str(tmp_path / "bad.toml"))
    assert expected.removeprefix("bad.toml") in message, message


def test_missing_file_and_waypoint_file(tmp_path):
    with pytest.raises(ScenarioError, match=r"nosuch.toml: cannot read"):
        load_scenario(tmp_path / "nosuch.toml")
    with pytest.raises(ScenarioError, match=r"bad.toml: trajectory: .*nowhere.toml: cannot read"):
        load_scenario(_write(tmp_path, 'trajectory = "minsnap:nowhere.toml"\n'))


def test_waypoint_path_is_relative_to_the_scenario(tmp_path):
    (tmp_path / "wp").mkdir()
    (tmp_path / "wp" / "line.toml").write_text(
        "average_speed_m_s = 1.0\n[[waypoints]]\nposition_enu_m = [0.0, 0.0, 2.0]\n"
        "[[waypoints]]\nposition_enu_m = [2.0, 0.0, 2.0]\n")
    s = load_scenario(_write(tmp_path, 'trajectory = "minsnap:wp/line.toml"\n', "line.toml"))
    assert s.trajectory == f"minsnap:{tmp_path / 'wp' / 'line.toml'}"
    assert 0 < s.duration_s < 10                            # the trajectory's own length


def test_cli_reports_bad_files_in_one_line_exit_2(tmp_path):
    bad = _write(tmp_path, BASE + "[link]\ndrop_probability = 1.5\n")
    res = subprocess.run([sys.executable, "-m", "scenarios.cli", "check", str(bad)], capture_output=True, text=True,
                         cwd=REPO)
    assert res.returncode == 2
    assert res.stderr.count("\n") == 1 and "Traceback" not in res.stderr
    assert res.stderr.startswith(f"scenarios: error: {bad}: link.drop_probability:")
    res = subprocess.run([sys.executable, "-m", "scenarios.cli", "run", str(bad)], capture_output=True, text=True,
                         cwd=REPO)
    assert res.returncode == 2 and "Traceback" not in res.stderr and res.stdout == ""
    res = subprocess.run([sys.executable, "-m", "scenarios.cli", "sweep", "--seeds", "0"], capture_output=True,
                         text=True, cwd=REPO)
    assert res.returncode == 2 and res.stderr.startswith("scenarios: error: argument --seeds: must be >= 1")


def test_plant_config_is_valid_toml_for_the_plant():
    from scenarios.flight import flight_plan
    from scenarios.runner import Ports, plant_config
    from sitl_plant.config import config_from_dict
    s = load_scenario(REPO / "scenarios" / "hover_gust.toml")
    config = plant_config(s, flight_plan(s), Ports(1001, 1002, 1003, 1004), cpu=0)
    data = tomllib.loads(dumps_toml(config, "header\nline two"))
    plant = config_from_dict(data, "plant.toml")
    assert plant.lockstep.enabled and plant.lockstep.period_s == pytest.approx(0.004)
    assert plant.mavlink.offboard_remote_port == 1001 and plant.mavlink.gcs_remote_port == 1004
    true = plant.true_params()
    assert true.mass_kg == pytest.approx(s.true_params().mass_kg)


def test_disturbance_shift_reads_the_same_in_trajectory_time():
    table = {"d1": [{"kind": "paper_sinusoid", "amplitude_n": 0.5, "t0_s": 15.0},
                    {"kind": "step", "value_n": [0.1, 0.0, 0.0], "t0_s": 2.0}],
             "d2": [{"kind": "sinusoid", "amplitude_nm": [0.01, 0.0, 0.0], "omega_rad_s": 3.0}]}
    offset = 5.3
    original = disturbance_from_dict(table, "x")
    shifted = disturbance_from_dict(shift_disturbance(table, offset), "x")
    for t in np.linspace(0.0, 30.0, 301):
        for a, b in zip(original.evaluate(t), shifted.evaluate(t + offset)):
            np.testing.assert_allclose(a, b, atol=1e-12)
    assert not any(np.any(v) for v in shifted.evaluate(offset - 1e-6))


def test_toml_writer_round_trips():
    data = {"name": 'a "quoted" name', "n": 3, "x": 1e-5, "big": math.inf, "flag": False,
            "table": {"list": [1.0, 2.5], "nested": {"k": "v"}, "entries": [{"kind": "step", "t0_s": 1.0}]}}
    assert tomllib.loads(dumps_toml(data)) == data


def test_scenario_from_dict_defaults():
    s = scenario_from_dict({"trajectory": "hover"}, "mem", default_name="mem")
    assert (s.kind, s.seed, s.vehicle, s.clock, s.controller, s.setpoint_mode, s.rate_hz, s.duration_s) == (
        "flight", 0, "os4", "lockstep", "amrise", "actuator", 250.0, 30.0)
    assert s.criteria.app_exit == ("done",) and s.criteria.errors == ()
