"""Controllers from outside the project (issue 26, docs/controllers.md): `MODULE:NAME`, an installed entry point,
the worked example, and every bad-plugin case, through the real command lines; the flights over real MAVLink
against a real `sitl-plant` process on loopback UDP.

The entry point is real: a package and its `.dist-info` (METADATA, entry_points.txt) in a temporary directory put
on the child's PYTHONPATH, found by importlib.metadata as an installed distribution is.
"""
from __future__ import annotations

import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from offboard.controllers.registry import (ENTRY_POINT_GROUP, SHIPPED, ControllerError, check_controller,
                                           controller_info, make_controller)
from offboard.flight.core.flight_types import EXIT_DIVERGED, EXIT_OK, EXIT_USAGE
from offboard.sim.simulate import simulate
from offboard.trajectories.spec import from_spec
from plant_harness import PlantProcess, free_udp_ports
from sitl_plant.vehicle.params import load_vehicle

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = str(REPO / "examples" / "pd_controller.py")
HANG_S = 180.0          # bounds a wait for a hung process; never a timing assertion
RMS = re.compile(r"position RMS ([\d.]+) m")
# The example flies the helix at 3.8 cm in-process (docs/controllers.md); over MAVLink the estimate comes from
# telemetry one lockstep period late. Bounds a factor 2 above what was measured.
PD_RMS_BOUND_M = 0.08

WRAP_SE3 = """
from offboard.controllers.registry import make_controller

def make(nominal, gains=None, **overrides):
    return make_controller("se3", nominal, gains, **overrides)
"""


def run(*args: str, env: dict | None = None, cwd: Path = REPO) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "offboard.cli", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=HANG_S, env={**os.environ, "PYTHONPATH": str(REPO), **(env or {})})


def fly(plant: PlantProcess, *args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return run(*plant.app_link(), "--lockstep", "--duration", "4", *args, env=env)


@pytest.fixture
def fast_land(tmp_path) -> str:
    cfg = tmp_path / "plant.toml"
    cfg.write_text("[params]\nMPC_LAND_SPEED = 1.0\n")
    return str(cfg)


def plugin(tmp_path: Path, body: str, name: str = "plug.py") -> str:
    path = tmp_path / name
    path.write_text(textwrap.dedent(body))
    return str(path)


@pytest.fixture
def installed(tmp_path) -> dict:
    """A distribution `pdplug` (the worked example as a package) with the entry point `pdx = pdplug:make` in ENTRY_POINT_GROUP, on PYTHONPATH."""
    site = tmp_path / "site"
    (site / "pdplug").mkdir(parents=True)
    (site / "pdplug" / "laws.py").write_text(Path(EXAMPLE).read_text())      # the worked example, packaged
    (site / "pdplug" / "__init__.py").write_text("from pdplug.laws import make_pd as make\n")
    info = site / "pdplug-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: pdplug\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(f"[{ENTRY_POINT_GROUP}]\npdx = pdplug:make\n")
    return {"PYTHONPATH": f"{site}{os.pathsep}{REPO}"}


# --- in-process ---------------------------------------------------------------------------------------------------
def test_module_name_that_wraps_a_shipped_law_flies_exactly_its_numbers(tmp_path):
    wrapped = run("simulate", "--controller", plugin(tmp_path, WRAP_SE3) + ":make", "--duration", "6")
    shipped = run("simulate", "--controller", "se3", "--duration", "6")
    assert wrapped.returncode == 0 and shipped.returncode == 0, wrapped.stderr + shipped.stderr
    table = lambda out: out.split("\n", 1)[1]          # noqa: E731 (line 1 names the controller the same way)
    assert table(wrapped.stdout) == table(shipped.stdout)
    assert "pos_rms_m" in wrapped.stdout


def test_worked_example_flies_the_helix_in_process():
    ctrl = make_controller(EXAMPLE + ":make_pd", load_vehicle("os4"))
    res = simulate(ctrl, from_spec("helix"), true_params=load_vehicle("os4"), duration_s=20.0, record_every=0,
                   signals_every=0)
    rms = res.metrics["15-30 s"]["pos_rms_m"][0] if "15-30 s" in res.metrics else res.metrics["5-15 s"]["pos_rms_m"][0]
    assert not res.diverged.any() and rms < PD_RMS_BOUND_M / 2


def test_installed_entry_point_is_found_by_name_and_flies(installed):
    out = run("simulate", "--controller", "pdx", "--duration", "6", env=installed)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("pd on helix") and "DIVERGED" not in out.stdout
    missing = run("simulate", "--controller", "pdx", "--duration", "6")       # not installed here
    assert missing.returncode == EXIT_USAGE and "unknown 'pdx'" in missing.stderr


def test_indi_is_a_checked_plugin_of_the_registry():
    info = controller_info("indi")
    assert not info.trusted and info.tuning is not None and info.tuning.table == "indi"
    assert {"amrise", "mrise", "px4", "se3", "se3i", "indi"} <= set(SHIPPED)


# --- bad plugins: one line naming the module and the problem, exit 2, before anything flies ----------------------
BAD = {
    "does_not_import": ("import numpy\nraise ImportError('no such law')\n", "make",
                        r"module .*plug\.py does not import: ImportError: no such law"),
    "missing_name": ("x = 1\n", "make", r"module .*plug\.py has no 'make'"),
    "not_callable": ("make = 3\n", "make", r"not callable"),
    "missing_update": ("class C:\n    name = 'c'\n    def reset(self, *a): pass\n    def signals(self): return {}\n"
                       "def make(nominal, gains=None, **o): return C()\n", "make", r"has no update\(\)"),
    "wrong_shape": (f"import sys; sys.path.insert(0, {str(REPO / 'examples')!r})\n"
                    "import numpy as np\nfrom pd_controller import Pd\n"
                    "class C(Pd):\n    def update(self, t, est, ref):\n        c = super().update(t, est, ref)\n"
                    "        c.thrust_n = c.thrust_n[:1]\n        return c\n"
                    "def make(nominal, gains=None, **o): return C(nominal)\n", "make",
                    r"Command\.thrust_n: expected float \(2,\), got float64 \(1,\)"),
    "wrong_dtype": (f"import sys; sys.path.insert(0, {str(REPO / 'examples')!r})\n"
                    "import numpy as np\nfrom pd_controller import Pd\n"
                    "class C(Pd):\n    def update(self, t, est, ref):\n        c = super().update(t, est, ref)\n"
                    "        c.saturated = c.saturated.astype(float)\n        return c\n"
                    "def make(nominal, gains=None, **o): return C(nominal)\n", "make",
                    r"Command\.saturated: expected bool \(2,\), got float64 \(2,\)"),
    "factory_raises": ("def make(nominal, gains=None, **o): raise ValueError('kp: must be > 0')\n", "make",
                       r"plug\.py\): kp: must be > 0"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_plugin_is_one_line_and_exit_2(tmp_path, case):
    body, attr, pattern = BAD[case]
    spec = plugin(tmp_path, body) + ":" + attr
    port = free_udp_ports(1)[0]            # nothing listens there: the check fails before anything is bound
    for args in (("simulate", "--controller", spec), ("--udp", str(port), "--controller", spec)):
        out = run(*args)
        assert out.returncode == EXIT_USAGE, out.stdout + out.stderr
        lines = out.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("offboard: error: controller"), out.stderr
        assert re.search(pattern, lines[0]), lines[0]
        assert "Traceback" not in out.stderr and "waiting for" not in out.stdout


def test_dotted_module_that_does_not_exist():
    with pytest.raises(ControllerError, match=r"module no_such_pkg\.laws does not import: ModuleNotFoundError"):
        make_controller("no_such_pkg.laws:make", load_vehicle("os4"))
    with pytest.raises(ControllerError, match="unknown 'nothing'"):
        controller_info("nothing")


def test_an_object_without_the_optional_methods_is_adapted():
    class Bare:
        name = "bare"

        def reset(self, n, t, est, ref):
            self.n = n

        def update(self, t, est, ref):
            n = est.n
            from offboard.controllers.base import Command
            return Command(np.full(n, 6.4), np.zeros((n, 3)), np.full((n, 4), 226.0), np.zeros(n, bool),
                           np.tile([1.0, 0, 0, 0], (n, 1)), np.zeros((n, 3)))

        def signals(self):
            return {}

    ctrl = check_controller(Bare(), load_vehicle("os4"), "bare")
    assert ctrl.lambda_hat() == {} and ctrl.loop_kernel() is None and ctrl.signal_layout() is None
    ctrl.set_ground_hold(np.zeros(1, bool))
    ctrl.set_torque_applied(False)
    assert ctrl.name == "bare" and ctrl.n == 2


# --- over MAVLink against a real plant process ---------------------------------------------------------------------
def test_worked_example_and_entry_point_fly_over_mavlink_to_flight_complete(tmp_path, fast_land, installed):
    with PlantProcess(tmp_path, "--lockstep", "--config", fast_land) as p1, \
            PlantProcess(tmp_path, "--lockstep", "--config", fast_land) as p2:
        apps = [subprocess.Popen([sys.executable, "-m", "offboard.cli", *p.app_link(), "--lockstep",
                                  "--duration", "6", "--controller", spec], cwd=REPO, stdout=subprocess.PIPE,
                                 stderr=subprocess.PIPE, text=True, env={**os.environ, **env})
                for p, spec, env in ((p1, EXAMPLE + ":make_pd", {"PYTHONPATH": str(REPO)}), (p2, "pdx", installed))]
        results = [app.communicate(timeout=HANG_S) + (app.returncode,) for app in apps]
    for out, err, rc in results:
        assert rc == EXIT_OK, out + err
        assert "flight complete: landed and disarmed" in out
        assert float(RMS.search(out).group(1)) < PD_RMS_BOUND_M


def test_wrapped_shipped_law_flies_over_mavlink_to_the_same_tracking_line(tmp_path, fast_land):
    """Lockstep flights are deterministic (the same summary to the digit run after run), so the wrapper and the law
    it wraps must print the same tracking and timing lines."""
    spec = plugin(tmp_path, WRAP_SE3) + ":make"
    with PlantProcess(tmp_path, "--lockstep", "--config", fast_land) as p1, \
            PlantProcess(tmp_path, "--lockstep", "--config", fast_land) as p2:
        apps = [subprocess.Popen([sys.executable, "-m", "offboard.cli", *p.app_link(), "--lockstep",
                                  "--duration", "4", "--controller", name], cwd=REPO, stdout=subprocess.PIPE,
                                 stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(REPO)})
                for p, name in ((p1, spec), (p2, "se3"))]
        results = [app.communicate(timeout=HANG_S) + (app.returncode,) for app in apps]
    lines = []
    for out, err, rc in results:
        assert rc == EXIT_OK and "flight complete: landed and disarmed" in out, out + err
        lines.append([line for line in out.splitlines() if line.startswith(("offboard: tracking", "offboard: timing"))])
    assert lines[0] == lines[1] and len(lines[0]) == 2, lines


FAILS_IN_FLIGHT = """
import sys; sys.path.insert(0, {examples!r})
import numpy as np
from pd_controller import Pd

class Failing(Pd):
    name = "failing"
    def update(self, t, est, ref):
        cmd = super().update(t, est, ref)
        if t > 8.0:                     # in the trajectory phase, in the air at 2 m
            {action}
        return cmd

def make(nominal, gains=None, **o):
    return Failing(nominal)
"""


@pytest.mark.parametrize("action, error", [("raise RuntimeError('boom')", "RuntimeError: boom"),
                                           ("cmd.thrust_n[:] = np.nan", "non-finite")])
def test_controller_failing_in_flight_lands_through_the_failsafe_path(tmp_path, fast_land, action, error):
    spec = plugin(tmp_path, FAILS_IN_FLIGHT.format(examples=str(REPO / "examples"), action=action)) + ":make"
    with PlantProcess(tmp_path, "--lockstep", "--config", fast_land) as plant:
        out = fly(plant, "--controller", spec)
    assert out.returncode == EXIT_DIVERGED, out.stdout + out.stderr
    assert "landing (AUTO.LAND)" in out.stdout and "disarm accepted" in out.stdout
    assert "tracking (trajectory phase): position RMS" in out.stdout      # it flew the trajectory until then
    last = out.stderr.strip().splitlines()
    assert len(last) == 1 and last[0].startswith("offboard: error: controller failing failed at t = 8.0"), last
    assert error in last[0] and last[0].endswith("; landed and disarmed (exit 6)"), last


# --- the scenarios harnesses: scenario files, tune, compare, sweep, Dask workers -----------------------------------
def test_scenario_file_names_a_plugin_relative_to_itself(tmp_path):
    from scenarios.schema import ScenarioError, load_scenario
    (tmp_path / "laws").mkdir()
    (tmp_path / "laws" / "pd.py").write_text(Path(EXAMPLE).read_text())
    good = tmp_path / "pd_hover.toml"
    good.write_text('trajectory = "hover:z=1"\nduration_s = 3.0\ncontroller = "laws/pd.py:make_pd"\n')
    s = load_scenario(good)
    assert s.controller == f"{tmp_path / 'laws' / 'pd.py'}:make_pd"
    table = tmp_path / "pd_table.toml"
    table.write_text('trajectory = "hover:z=1"\nduration_s = 3.0\n[controller]\nname = "laws/pd.py:make_pd"\n'
                     'set = { kp = 12.0 }\n')
    assert load_scenario(table).gain_overrides == {"kp": 12.0}
    bad = tmp_path / "bad.toml"
    bad.write_text('trajectory = "hover:z=1"\ncontroller = "laws/pd.py:nope"\n')
    with pytest.raises(ScenarioError, match=r"bad\.toml: controller: controller '.*pd\.py:nope': module .* has no "
                                            r"'nope'"):
        load_scenario(bad)


def test_scenarios_run_flies_a_plugin_over_mavlink_with_its_criteria(tmp_path):
    import json
    (tmp_path / "laws").mkdir()
    (tmp_path / "laws" / "pd.py").write_text(Path(EXAMPLE).read_text())
    path = tmp_path / "pd_hover.toml"
    path.write_text('name = "pd_hover"\ntrajectory = "hover:z=1"\nduration_s = 3.0\ncontroller = "laws/pd.py:make_pd"\n'
                    '[criteria]\nland_and_disarm = true\ndiverged = false\n[[criteria.error]]\nsignal = "position"\n'
                    'window_s = [1.0, 3.0]\nmax = 0.05\n')
    out = subprocess.run([sys.executable, "-m", "scenarios.cli", "run", str(path), "--out", str(tmp_path / "runs"),
                          "--no-record", "--jobs", "1"], cwd=REPO, capture_output=True, text=True, timeout=HANG_S,
                         env={**os.environ, "PYTHONPATH": str(REPO)})
    assert out.returncode == 0, out.stdout + out.stderr
    result = json.loads((tmp_path / "runs" / "pd_hover" / "result.json").read_text())
    assert result["passed"] and result["flight"]["outcome"] == "done"
    assert result["scenario_resolved"]["controller"].endswith("laws/pd.py:make_pd")


def test_tuner_searches_a_declared_space_and_writes_a_file_the_factory_reads(tmp_path):
    from scenarios.tune import SPACES, start_point, tune, write_tuned
    assert "indi" in SPACES and [p.name for p in SPACES["indi"]] == ["kx", "kv", "k_att", "k_rate", "filter_hz"]
    assert "se3" in SPACES and "nothing:here" not in SPACES
    start = start_point("indi", start={"kx": 4.0, "kv": 1.5})          # a sluggish start inside the space
    assert start["kx"] == 4.0 and start["filter_hz"] == pytest.approx(10.0)
    result = tune("indi", budget=3, batch=3, seed=0, protocol="idealised", start={"kx": 4.0, "kv": 1.5},
                  seeds=(1001,), flights=dict(trajectories=("helix",), duration_s=4.0, window_s=(1.0, 4.0)))
    assert result.best["objective"] <= result.start["objective"] and result.best["feasible"]
    path = write_tuned(result, tmp_path / "indi.toml")
    assert "[indi]" in path.read_text()
    assert make_controller("indi", load_vehicle("os4"), path).gains.kx == pytest.approx(result.best_overrides["kx"])


def test_compare_takes_a_plugin_row_and_has_the_indi_rows():
    from scenarios.compare import ROWS, plugin_rows
    keys = {r.key: r for r in ROWS}
    assert keys["indi_tuned"].tuned and keys["indi_tuned"].controller == "indi" and "indi" in keys
    (row,) = plugin_rows([EXAMPLE + ":make_pd"])
    assert row.controller == EXAMPLE + ":make_pd" and not row.tuned and row.label.endswith("its own gains")
    with pytest.raises(ControllerError, match="has no 'nope'"):
        plugin_rows([EXAMPLE + ":nope"])


def test_sweep_flies_a_plugin_row_beside_a_shipped_one(tmp_path):
    out = subprocess.run([sys.executable, "-m", "scenarios.cli", "sweep", "--controllers", f"se3,{EXAMPLE}:make_pd",
                          "--levels", "0", "--disturbance", "off", "--seeds", "1", "--jobs", "1", "--out",
                          str(tmp_path / "sweep")], cwd=REPO, capture_output=True, text=True, timeout=HANG_S,
                         env={**os.environ, "PYTHONPATH": str(REPO)})
    assert out.returncode == 0, out.stdout + out.stderr
    csv = next((tmp_path / "sweep").glob("*vehicles*.csv")).read_text()
    assert "make_pd" in csv and "\nse3," in csv
    bad = subprocess.run([sys.executable, "-m", "scenarios.cli", "sweep", "--controllers", "se3,nothing:here",
                          "--jobs", "1"], cwd=REPO, capture_output=True, text=True, timeout=HANG_S,
                         env={**os.environ, "PYTHONPATH": str(REPO)})
    assert bad.returncode == EXIT_USAGE and bad.stderr.count("\n") == 1 and "module nothing does not import" in bad.stderr


def test_dask_workers_that_cannot_import_the_plugin_say_so_in_one_line(tmp_path, monkeypatch):
    """A module put on this process's sys.path after the LocalCluster's worker process started: the worker does
    not have it (as a cluster machine without the plugin installed)."""
    from scenarios.engine import Engine, EngineError
    (tmp_path / "only_here_plug.py").write_text(f"import sys\nsys.path.insert(0, {str(REPO / 'examples')!r})\n"
                                                "from pd_controller import make_pd\n")
    with Engine.open(1, in_process=False, dashboard=False) as engine:
        monkeypatch.syspath_prepend(str(tmp_path))
        make_controller("only_here_plug:make_pd", load_vehicle("os4"))      # resolves here
        engine.check_controllers(["se3", EXAMPLE + ":make_pd"])        # a file path resolves on the worker too
        with pytest.raises(EngineError, match=r"^worker tls://\S+: controller 'only_here_plug:make_pd': module "
                                              r"only_here_plug does not import: ModuleNotFoundError"):
            engine.check_controllers(["only_here_plug:make_pd"])


def test_batch_quaternions_of_rotation_matrices_match_the_kernel_form():
    from sitl_plant.vehicle.rotations import quat_from_rotmat, quats_from_rotmats, rotmats
    q = np.random.default_rng(0).normal(size=(500, 4))
    q = np.vstack([q / np.linalg.norm(q, axis=1)[:, None], np.eye(4), [[0.5, 0.5, 0.5, 0.5]]])
    r = rotmats(q)
    assert np.allclose(quats_from_rotmats(r), [quat_from_rotmat(m) for m in r], atol=1e-14, rtol=0)
    assert np.allclose(np.abs(quats_from_rotmats(r)), np.abs(q), atol=1e-12, rtol=0)


def test_batch_rotation_matrices_and_euler_angles_are_the_kernel_forms_to_the_bit():
    from sitl_plant.vehicle.rotations import euler_from_quat, euler_zyx, quat_to_rotmat, rotmats
    q = np.random.default_rng(1).normal(size=(6, 50, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    r, e = rotmats(q), euler_zyx(q)
    assert r.shape == (6, 50, 3, 3) and e.shape == (6, 50, 3)
    flat = q.reshape(-1, 4)
    assert np.array_equal(r.reshape(-1, 3, 3), np.array([quat_to_rotmat(x) for x in flat]))
    assert np.array_equal(e.reshape(-1, 3), np.array([euler_from_quat(x) for x in flat]))
    assert np.array_equal(rotmats(q[0, 0]), quat_to_rotmat(q[0, 0]))       # one quaternion, no batch axis


def test_indi_on_the_rates_path_does_not_wind_its_torque_up():
    """A vehicle turning at a constant 0.5 rad/s that never answers the torque (the rates path: its own rate loop
    makes the torque): with the torque applied the increments accumulate against the model, without they do not."""
    from offboard.controllers.base import Estimate
    from sitl_plant.vehicle.rotations import quat_from_euler
    nominal = load_vehicle("os4")
    ref = from_spec("hover:z=1").sample(0.0)
    est = Estimate(p_enu=np.array([[0.0, 0.0, 1.0]]), v_enu=np.zeros((1, 3)), a_enu=np.zeros((1, 3)),
                   q_enu_flu=quat_from_euler(0.0, 0.0, 0.0)[None, :], omega_flu=np.array([[0.5, 0.0, 0.0]]),
                   omega_dot_flu=np.zeros((1, 3)))
    torque = {}
    for applied in (True, False):
        ctrl = make_controller("indi", nominal)
        ctrl.reset(1, 0.0, est, ref)
        ctrl.set_torque_applied(applied)
        for k in range(1, 500):
            cmd = ctrl.update(k * 0.002, est, ref)
        torque[applied] = abs(cmd.torque_flu_nm[0, 0])
    j_alpha = nominal.inertia_kg_m2[0] * abs(ctrl.signals()["alpha_ref"][0, 0])
    assert torque[False] == pytest.approx(j_alpha) and torque[True] > 3 * torque[False]


def test_tune_refuses_a_controller_without_a_space_or_that_does_not_resolve_before_any_cluster_starts():
    for spec, says in ((EXAMPLE + ":make_pd", "no tuning space"), ("nothing_here:make", "module nothing_here does "
                                                                   "not import")):
        out = subprocess.run([sys.executable, "-m", "scenarios.cli", "tune", spec], cwd=REPO, capture_output=True,
                             text=True, timeout=HANG_S, env={**os.environ, "PYTHONPATH": str(REPO)})
        assert out.returncode == EXIT_USAGE and out.stderr.count("\n") == 1 and says in out.stderr, out.stderr
        assert "engine:" not in out.stdout                     # refused before a cluster was started


def test_the_worked_example_in_the_docs_is_the_file():
    docs = (REPO / "docs" / "controllers.md").read_text()
    assert f"```python\n{Path(EXAMPLE).read_text()}```" in docs


def test_demo_refuses_a_bad_plugin_before_it_starts_a_plant():
    out = run("demo", "--controller", EXAMPLE + ":nope", "--no-log")
    assert out.returncode == EXIT_USAGE and out.stderr.count("\n") == 1 and "has no 'nope'" in out.stderr
    assert "sitl-plant" not in out.stdout and "plant" not in out.stdout     # nothing was started
