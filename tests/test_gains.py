"""Gain files (validation, one-line errors, also through the CLI) and the gain checks."""
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from offboard.controllers.gain_checks import _max_real, check_gains, uncertainty_bounds, violations
from offboard.controllers.gains import AmriseGains, GainsError, load_gains
from offboard.controllers.registry import make_controller
from sitl_plant.vehicle.params import load_vehicle

REPO = Path(__file__).resolve().parents[1]
NOMINAL = load_vehicle("os4")
GOOD = (REPO / "offboard" / "controllers" / "gains" / "amrise.toml").read_text()


def test_shipped_sets_load_and_the_paper_set_has_the_published_gains():
    paper = load_gains("amrise_paper")
    published = dict(alpha_f=0.01, alpha1=2.0, k1=5.0, k2=2.5, alpha_tau=0.01, alpha2=5.0, k3=20.0, k4=9.0)
    assert {k: getattr(paper, k) for k in published} == published
    assert paper.lambda1_max == math.inf and paper.sigma1 == paper.sigma2 == 0.0 and paper.back_calc_rate_1_s == 0
    assert load_gains("amrise").adapt and not load_gains("mrise").adapt
    assert load_gains("amrise").lambda2_0 == (2.0, 2.0, 2.0)


def _write(tmp_path, text: str) -> Path:
    path = tmp_path / "g.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize("change, problem", [
    (("k1 = 5.0", "k1 = 5.0\nk9 = 1.0"), "position.k9: unknown key"),
    (("[limits]", "[limit]"), "limit: unknown key"),
    (("k3 = 10.0", 'k3 = "ten"'), "attitude.k3: expected a number"),
    (("alpha2 = 40.0", "alpha2 = -40.0"), "attitude.alpha2: must be >= 0"),
    (("k2 = 2.5", "k2 = 0.0"), "position.k2: must be > 0"),
    (("k4 = 9.0\n", ""), "attitude.k4: missing"),
    (("adapt = true", "adapt = 1"), "adapt: expected true or false"),
    (('kinematics = "consistent"', 'kinematics = "euler"'), "kinematics: expected one of"),
    (('tilt_heading = "measured"', 'tilt_heading = "north"'), "tilt_heading: expected one of 'measured', 'desired'"),
    (("authority_clamp = true", "authority_clamp = 1"), "antiwindup.authority_clamp: expected true or false"),
    (("torque_scale_max = 2.0", "torque_scale_max = 0.5"), "attitude.torque_scale_max: must be >= 1, got 0.5"),
    (("torque_scale_filter_s = 1.0", "torque_scale_filter_s = -1.0"), "attitude.torque_scale_filter_s: must be >= 0"),
    (("lambda1_0 = 1.0", "lambda1_0 = [1.0, 2.0]"), "position.lambda1_0: expected a number or a list of 3"),
    (("lambda2_max = 2.03", "lambda2_max = 1.0"), "attitude.lambda2_max: must be >= lambda2_0"),
    (("lambda1_min = 0.0", "lambda1_min = 1.5"), "position.lambda1_min: must be <= lambda1_0"),
    (("alpha1 = 4.0", "alpha1 = nan"), "position.alpha1: must be finite"),
    (("tilt_max_deg = 45.0", "tilt_max_deg = 95.0"), "limits.tilt_max_deg: must be <= 89"),
    (("k1 = 5.0", "k1 = 5.0 ="), "not valid TOML"),
])
def test_bad_gain_files_give_one_line_errors_naming_file_and_key(tmp_path, change, problem):
    old, new = change
    assert old in GOOD
    path = _write(tmp_path, GOOD.replace(old, new, 1))
    with pytest.raises(GainsError) as exc:
        load_gains(path)
    message = str(exc.value)
    assert "\n" not in message and message.startswith(f"{path}: ") and problem in message


def test_missing_file_and_unknown_shipped_name():
    with pytest.raises(GainsError, match="nope.toml: cannot read"):
        load_gains("/nonexistent/nope.toml")
    with pytest.raises(GainsError, match="no such gain set"):
        load_gains("nope")


def test_overrides_are_validated_like_file_entries():
    g = load_gains("amrise").with_overrides(alpha2=30, adapt=False, lambda1_0=[1, 2, 2.5])
    assert isinstance(g, AmriseGains) and g.alpha2 == 30.0 and not g.adapt and g.lambda1_0 == (1.0, 2.0, 2.5)
    with pytest.raises(GainsError, match="<override>: alpha3: unknown gain"):
        load_gains("amrise").with_overrides(alpha3=1.0)
    with pytest.raises(GainsError, match="attitude.k3: must be > 0"):
        load_gains("amrise").with_overrides(k3=-1.0)


def test_gain_checks_flag_the_papers_gains_and_pass_the_tuned_ones():
    # the setting the CLI uses: +-10 % uncertainty, 5 ms gyro-derivative filter, half a 2 ms control period
    kw = dict(uncertainty=0.1, omega_dot_tau_s=0.005, delay_s=0.001)
    paper = {f.name for f in violations(check_gains(load_gains("amrise_paper"), NOMINAL, **kw))}
    assert {"condition2_position", "condition2_attitude", "attitude_linear", "attitude_lag",
            "position_lag"} == paper
    assert violations(check_gains(load_gains("amrise"), NOMINAL, **kw)) == []
    assert violations(check_gains(load_gains("mrise"), NOMINAL, **kw)) == []


def test_controllers_expose_their_findings():
    c = make_controller("amrise", NOMINAL, "amrise_paper")
    assert "attitude_linear" in {f.name for f in violations(c.findings)}
    assert violations(make_controller("amrise", NOMINAL).findings) == []


def test_attitude_linear_condition_is_routh_and_lag_shrinks_the_stable_range():
    k3, k4 = 20.0, 9.0
    bound = k3 * k4 / (k3 + k4)   # 6.21: the paper's alpha2 + 1 = 6 is just below
    one = (np.array([1.0]), np.array([1.0]))
    assert _max_real(bound * 0.99, k3, k4, one, one) > 0 > _max_real(bound * 1.01, k3, k4, one, one)
    findings = {f.name: f for f in check_gains(load_gains("amrise_paper"), NOMINAL)}
    assert "6.21" in findings["attitude_linear"].message
    # tau_m = 20 ms alone (control-law.md section 4: alpha + 1 >~ 15): stable range starts near alpha2 = 13.8
    assert "stable for alpha2 in [13.8" in findings["attitude_lag"].message


def test_condition2_uses_the_worst_case_mismatch_of_the_uncertainty_box():
    d1, d2 = uncertainty_bounds(0.1)
    assert d1 == pytest.approx(1.1 / 0.9 - 1.0) and d2 == pytest.approx(1.21 / 0.9 - 1.0)
    ok = {f.name: f.ok for f in check_gains(load_gains("amrise"), NOMINAL, uncertainty=0.1)}
    assert ok["condition2_position"] and ok["condition2_attitude"]
    ok = {f.name: f.ok for f in check_gains(load_gains("amrise"), NOMINAL, uncertainty=0.15)}
    assert not ok["condition2_position"]


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "offboard.cli", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=120)


@pytest.mark.parametrize("content, problem", [
    (None, "cannot read"),
    ("[position]\nk1 = -1\n", "position.k1: must be > 0"),
    ('kinematics = "consistent"\nbogus = 1\n', "bogus: unknown key"),
    ("[position]\nk1 = true\n", "position.k1: expected a number"),
])
def test_cli_bad_gain_file_exits_2_with_one_line(tmp_path, content, problem):
    path = tmp_path / "bad.toml"
    if content is not None:
        path.write_text(content)
    proc = _cli("simulate", "--gains", str(path), "--duration", "1")
    assert proc.returncode == 2
    assert proc.stdout == ""
    lines = proc.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("offboard: error: ") and problem in lines[0]
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize("u", [0.05, 0.1, 0.2, 0.3])
def test_worst_case_mismatch_matches_a_brute_force_grid_over_the_box(u):
    # every parameter in [1 - u, 1 + u] x nominal (corners included): Delta_V = (m_nom / m)(K_T / K_T,nom) - 1,
    # Delta_Omega = (I_nom / I)(l K_T / (l K_T)_nom) - 1
    r = np.linspace(1.0 - u, 1.0 + u, 41)
    m, kt = np.meshgrid(r, r, indexing="ij")
    inertia, arm, kt3 = np.meshgrid(r, r, r, indexing="ij")
    d1, d2 = uncertainty_bounds(u)
    assert np.max(np.abs(kt / m - 1.0)) == pytest.approx(d1, rel=1e-12)
    assert np.max(np.abs(arm * kt3 / inertia - 1.0)) == pytest.approx(d2, rel=1e-12)
