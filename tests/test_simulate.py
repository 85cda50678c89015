"""The in-process closed loop: helix tracking, disturbance, the paper's gains, ground start, metrics, CLI."""
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from offboard.controllers.metrics import GROUND_CONTACT_M
from offboard.controllers.registry import CONTROLLERS, make_controller
from offboard.flight.core.flight_types import EXIT_DIVERGED, EXIT_GROUND
from offboard.sim.sensors import SensorConfig
from offboard.sim.simulate import SimulationError, simulate
from offboard.trajectories.analytic import Helix, Hover
from sitl_plant import disturbances
from sitl_plant.uncertainty import sample_uncertainty
from sitl_plant.vehicle.params import load_vehicle

REPO = Path(__file__).resolve().parents[1]
NOMINAL = load_vehicle("os4")
# Bound on the helix position RMS over 5-30 s: the independent reimplementation of control-law.md section 4
# reached ~3.5 cm with 20 ms motor lag; the tuned default measures 1.5 cm (MRISE 1.5 cm), so 3 cm keeps a 2x
# margin and still fails anything worse than the section-4 reference.
HELIX_RMS_BOUND_M = 0.03


def _run(name, **kw):
    kw.setdefault("true_params", NOMINAL)
    return simulate(make_controller(name, NOMINAL, **kw.pop("gains_overrides", {})), kw.pop("trajectory", Helix()),
                    **kw)


@pytest.mark.parametrize("name", ["amrise", "mrise"])
def test_mrise_family_tracks_the_helix_on_the_nominal_plant(name):
    res = _run(name, windows=((5.0, 30.0),))
    assert not res.diverged[0]
    assert res.metrics["5-30 s"]["pos_rms_m"][0] < HELIX_RMS_BOUND_M
    assert res.metrics["run"]["saturated_s"][0] == 0.0


def test_mrise_without_the_alpha_terms_tracks_about_twice_as_badly():
    # measured 1.49 cm with alpha_F ||F_V|| and alpha_tau ||tau_Omega|| (the tuned 0.25 / 0.4), 3.07 cm without
    full = _run("mrise", windows=((5.0, 30.0),)).metrics["5-30 s"]["pos_rms_m"][0]
    bare = _run("mrise", gains_overrides=dict(alpha_f=0.0, alpha_tau=0.0),
                windows=((5.0, 30.0),)).metrics["5-30 s"]["pos_rms_m"][0]
    assert 1.5 * full < bare < 0.05


@pytest.mark.parametrize("name, bound_m", [("px4", 1.0), ("se3", 0.01)])
def test_baselines_run_in_the_same_loop(name, bound_m):
    # measured: px4 0.49 m (a decade worse than MRISE; reported to its owner), se3 0.4 mm (exact model feed-forward
    # on the nominal plant)
    res = _run(name, windows=((5.0, 30.0),))
    assert not res.diverged[0] and res.metrics["5-30 s"]["pos_rms_m"][0] < bound_m


def test_adaptive_mrise_recovers_from_the_disturbance_and_lambda_hat_grows():
    windows = ((5.0, 15.0), (15.0, 20.0), (20.0, 30.0))
    calm = _run("amrise", windows=windows)
    hit = _run("amrise", windows=windows, disturbance=disturbances.paper_sinusoid(1.0, 15.0))
    m = hit.metrics
    assert not hit.diverged[0]
    assert m["5-15 s"]["pos_rms_m"][0] == pytest.approx(calm.metrics["5-15 s"]["pos_rms_m"][0])   # not yet on
    assert m["20-30 s"]["pos_rms_m"][0] < m["15-20 s"]["pos_rms_m"][0] < 2 * HELIX_RMS_BOUND_M
    assert m["20-30 s"]["pos_max_m"][0] < 0.04
    i15 = np.searchsorted(hit.signals_t, 15.0)

    def growth(res):
        lam = res.signals["lambda_hat_1"][:, 0]
        return lam[-1] - lam[i15]
    # the helix has no vertical jerk: lambda_hat_1,z only moves when the disturbance pushes
    assert growth(calm)[2] == pytest.approx(0.0, abs=1e-3) and growth(hit)[2] > 0.02
    assert growth(hit).sum() > 1.5 * growth(calm).sum()


@pytest.mark.parametrize("kinematics", ["consistent", "paper"])
def test_the_papers_published_gains_diverge_on_the_default_plant(kinematics):
    """The documented outcome (docs/control-law-choices.md): alpha2 = 5 violates the linearised attitude condition
    with 20 ms motor lag; the run diverges within 2 s (measured 1.38 s consistent, 1.55 s paper) and stops."""
    c = make_controller("amrise", NOMINAL, "amrise_paper", kinematics=kinematics)
    res = simulate(c, Helix(), true_params=NOMINAL, duration_s=30.0)
    assert res.diverged[0] and 0.5 < res.t_diverged[0] < 2.0
    assert res.t[-1] == pytest.approx(res.t_diverged[0]) and np.isnan(res.metrics["5-15 s"]["pos_rms_m"][0])


def test_ground_start_takes_off_and_tracks():
    res = _run("amrise", trajectory=Helix(centre_enu=(0.0, 0.0, 2.0)), start="ground", duration_s=35.0,
               windows=((10.0, 35.0),))
    assert res.x[0, 0, 2] == 0.0 and np.all(res.x[0, 0, 13:17] == 0.0)   # at rest, motors stopped
    assert not res.diverged[0] and res.metrics["10-35 s"]["pos_rms_m"][0] < HELIX_RMS_BOUND_M
    assert not res.never_lifted[0] and np.isnan(res.t_ground_contact[0]) and not res.grounded[0]
    assert res.max_height_m[0] == pytest.approx(res.p[:, 0, 2].max())
    assert "NEVER LIFTED" not in res.table() and "STRUCK" not in res.table()


def test_a_vehicle_that_cannot_lift_its_weight_never_lifts_off_and_says_so():
    """True K_T -60 % (T/W 0.71): the motors saturate and it sits on the ground, never diverging (2 m off its
    reference); every vehicle of a batch of 12 is grounded, the table names 10 of them and counts the rest."""
    weak = NOMINAL.scaled(thrust_coeff=-0.6)
    res = _run("amrise", true_params=[weak] * 12, trajectory=Hover((0.0, 0.0, 2.0)), start="ground",
               duration_s=4.0, windows=((2.0, 4.0),), record_every=0, signals_every=0)
    assert res.never_lifted.all() and res.grounded.all() and not res.diverged.any()
    assert np.isnan(res.t_ground_contact).all() and np.all(res.max_height_m == 0.0)
    lines = res.table().splitlines()
    assert lines[-11:] == [f"vehicle {i} NEVER LIFTED OFF (highest 0.00 m)" for i in range(10)] + \
        ["... 12 of 12 vehicles never lifted off or struck the ground"]


def test_a_vehicle_that_loses_its_thrust_in_the_air_strikes_the_ground():
    """Every motor at 30 % from 5 s (T/W 0.53) in a 2 m hover: the vehicle comes down level (no divergence) and
    hits the ground at 5.88 s (measured). Started on the trajectory there is no ground in the plant: not grounded."""
    fault = {"trajectory": Hover((0.0, 0.0, 2.0)), "duration_s": 8.0, "windows": ((4.0, 8.0),),
             "motor_effectiveness": [0.3] * 4, "motor_fault_t0_s": 5.0}
    res = _run("amrise", start="ground", **fault)
    assert not res.diverged[0] and not res.never_lifted[0] and res.grounded[0]
    assert 5.0 < res.t_ground_contact[0] < 6.5 and res.max_height_m[0] > 1.9
    k = np.searchsorted(res.t, res.t_ground_contact[0])
    assert res.p[k, 0, 2] <= GROUND_CONTACT_M < res.p[k - 1, 0, 2]          # the first step on the ground
    assert res.table().splitlines()[-1] == f"vehicle 0 STRUCK THE GROUND at t = {res.t_ground_contact[0]:.3f} s"
    air = _run("amrise", **fault)
    assert air.p[-1, 0, 2] < 0.0 and not air.grounded[0] and np.isnan(air.t_ground_contact[0])


@pytest.mark.parametrize("name, hover_bound_m, helix_bound_m", [("amrise", 1e-3, HELIX_RMS_BOUND_M),
                                                                  ("px4", 0.01, 1.0)])
def test_a_vehicle_with_less_thrust_than_nominal_lifts_off_and_tracks(name, hover_bound_m, helix_bound_m):
    """True K_T -10 %: on the ground the vertical integrator builds the missing thrust (AdaptiveMrise used to reset
    F_V to the nominal hover value at every step, so the vehicle never left the ground and the run diverged).
    Measured, vertical take-off: lift-off (5 cm) at 1.14 s (amrise) / 1.11 s (px4), no saturation. Helix take-off:
    the segment leaves laterally while the vehicle is still held, so amrise catches up saturated for 2.3 s (true
    T/W 1.59), then tracks at 1.4 cm."""
    weak = NOMINAL.scaled(thrust_coeff=-0.1)
    res = _run(name, true_params=weak, trajectory=Hover((0.0, 0.0, 2.0)), start="ground", duration_s=12.0,
               windows=((8.0, 12.0),))
    z = res.x[:, 0, 2]
    assert not res.diverged[0] and not res.grounded[0] and res.t[np.argmax(z > 0.05)] < 2.0
    assert res.metrics["8-12 s"]["pos_rms_m"][0] < hover_bound_m and res.metrics["run"]["saturated_s"][0] == 0.0
    res = _run(name, true_params=weak, trajectory=Helix(centre_enu=(0.0, 0.0, 2.0)), start="ground",
               duration_s=35.0, windows=((10.0, 35.0),))
    assert not res.diverged[0] and not res.grounded[0] and res.metrics["10-35 s"]["pos_rms_m"][0] < helix_bound_m


def test_uncertain_batch_does_not_diverge():
    params, _ = sample_uncertainty(NOMINAL, 0.1, 8, seed=1)
    res = _run("amrise", true_params=params, record_every=0, signals_every=0)
    assert res.x.shape[0] == 0 and not res.diverged.any()
    assert np.max(res.metrics["15-30 s"]["pos_rms_m"]) < HELIX_RMS_BOUND_M


def test_streaming_metrics_match_the_recorded_series():
    res = _run("amrise", duration_s=8.0, windows=((2.0, 8.0),))
    t = res.t
    sel = (t >= 2.0 - 1e-9) & (t <= 8.0 + 1e-9)
    pos = np.linalg.norm(res.p[sel, 0] - res.p_d[sel], axis=1)
    rate = np.linalg.norm(res.omega[sel, 0] - res.rates_sp[sel, 0], axis=1)
    att = np.degrees(2 * np.arccos(np.clip(np.abs(np.sum(res.x[sel, 0, 6:10] * res.q_sp[sel, 0], axis=1)), 0, 1)))
    m = res.metrics["2-8 s"]
    assert m["pos_rms_m"][0] == pytest.approx(np.sqrt(np.mean(pos ** 2)), rel=1e-9)
    assert m["pos_max_m"][0] == pytest.approx(pos.max(), rel=1e-12)
    assert m["rate_rms_rad/s"][0] == pytest.approx(np.sqrt(np.mean(rate ** 2)), rel=1e-9)
    assert m["att_max_deg"][0] == pytest.approx(att.max(), rel=1e-9)
    u = res.x[:, 0, 13:17]
    assert res.metrics["run"]["effort_rad2_s"][0] == pytest.approx(np.sum(u ** 2) * 2e-3, rel=1e-9)


def test_sensor_noise_is_off_by_default_and_seeded_when_on():
    noisy = SensorConfig(accel_noise_std_m_s2=0.05, gyro_noise_std_rad_s=0.002)
    runs = [_run("amrise", duration_s=1.0, sensors=cfg, seed=seed)
            for cfg, seed in ((SensorConfig(), 0), (SensorConfig(), 7), (noisy, 1), (noisy, 1), (noisy, 2))]
    np.testing.assert_array_equal(runs[0].x, runs[1].x)      # no noise: the seed does not matter
    np.testing.assert_array_equal(runs[2].x, runs[3].x)      # same seed, same noise
    assert not np.array_equal(runs[2].x, runs[4].x) and not np.array_equal(runs[0].x, runs[2].x)


def test_every_registered_controller_has_a_factory():
    for name in CONTROLLERS:
        assert make_controller(name, NOMINAL).name == name


@pytest.mark.parametrize("kw, problem", [
    (dict(start="air"), "start"), (dict(control_dt=1.5e-3), "whole multiple"), (dict(duration_s=-1.0), "duration_s"),
    (dict(windows=((5.0, 1.0),)), "windows"), (dict(record_every=-1), "record_every"),
])
def test_bad_arguments_raise_one_line_simulation_errors(kw, problem):
    with pytest.raises(SimulationError, match=problem):
        _run("amrise", **kw)


def test_cli_simulate_prints_gain_warnings_and_the_metrics_table():
    proc = subprocess.run([sys.executable, "-m", "offboard.cli", "simulate", "--controller", "amrise", "--gains",
                           "amrise_paper", "--duration", "4"], cwd=REPO, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == EXIT_DIVERGED, proc.stderr
    assert "warning: gain check attitude_linear" in proc.stderr and "6.21" in proc.stderr
    assert proc.stderr.splitlines()[-1] == "offboard: 1 of 1 vehicle diverged"
    assert "pos_rms_m" in proc.stdout and "DIVERGED at t = 1.38" in proc.stdout
    proc = subprocess.run([sys.executable, "-m", "offboard.cli", "simulate", "--duration", "6", "--uncertainty",
                           "0.1", "--seed", "1", "--disturbance", "paper", "--n", "2"], cwd=REPO,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and proc.stderr == "" and "vehicle 1" in proc.stdout


def test_cli_simulate_exits_7_when_a_vehicle_never_lifts_off_from_the_ground():
    """At +-50 % uncertainty, seed 0's first vehicle has a thrust-to-weight ratio of 0.84 (the second 2.23): from
    the ground it never lifts off, and simulate exits EXIT_GROUND after its table; the same start with the nominal
    vehicle exits 0."""
    def cli(*args):
        return subprocess.run([sys.executable, "-m", "offboard.cli", "simulate", "--trajectory", "hover", "--start",
                               "ground", "--duration", "6", *args], cwd=REPO, capture_output=True, text=True,
                              timeout=120, check=False)
    for n, line in (("2", "offboard: 1 of 2 vehicles never lifted off or struck the ground"),
                    ("1", "offboard: 1 of 1 vehicle never lifted off or struck the ground")):
        proc = cli("--uncertainty", "0.5", "--seed", "0", "--n", n)
        assert proc.returncode == EXIT_GROUND, proc.stderr
        assert proc.stderr.splitlines()[-1] == line
        assert "vehicle 0 NEVER LIFTED OFF (highest 0.00 m)" in proc.stdout and "vehicle 1 NEVER" not in proc.stdout
    proc = cli()
    assert proc.returncode == 0 and proc.stderr == "" and "NEVER LIFTED" not in proc.stdout, proc.stderr
