"""The `offboard` command line outside a flight: `simulate --log`, `scenario`, and their one-line errors."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from offboard.logs.rrd import timed_rows, verify

REPO = Path(__file__).resolve().parents[1]


def offboard(*args: str, cwd: Path = REPO) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "offboard.cli", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=120)


def test_simulate_log_writes_a_recording_with_the_controller_signals(tmp_path):
    path = tmp_path / "sim.rrd"
    r = offboard("simulate", "--duration", "1", "--uncertainty", "0.1", "--seed", "2", "--log", str(path))
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.splitlines()[-1].endswith(f": {path} (vehicle 0)")
    assert verify(path) is None
    rows = timed_rows(path)
    steps = rows["/plant/position"]
    assert steps == 1 + round(1.0 / 2e-3)                        # every control step, t = 0 included
    assert rows["/controller/lambda_hat_1"] == rows["/command/thrust"] == steps


def test_simulate_refuses_a_bad_log_name_before_running(tmp_path):
    r = offboard("simulate", "--duration", "30", "--log", str(tmp_path / "sim.txt"))
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr == f"offboard: error: --log {tmp_path / 'sim.txt'}: expected a file name ending in .rrd\n"


def test_scenario_is_scenarios_run():
    r = offboard("scenario", "no_such_scenario")
    assert r.returncode == 2 and r.stderr.startswith("scenarios: error: no_such_scenario: no such file or shipped "
                                                     "scenario (shipped: ")
    assert "scenario" in offboard("--help").stdout


def test_simulate_refuses_an_absurd_duration_in_one_line():
    r = offboard("simulate", "--duration", "1e12")
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr == "offboard: error: duration_s: at most 3600 s, got 1000000000000.0\n"


def test_a_logged_path_is_flown_for_its_own_length_unless_duration_says_otherwise(tmp_path):
    """`--trajectory ulog:LOG` without --duration: the logged path's length (issue 27 item 6), not 30 s; the
    recording's last control step says how long was really flown."""
    from offboard.trajectories.spec import DEFAULT_DURATION_S, from_spec, trajectory_duration
    log = REPO / "tests" / "data" / "px4-ulog" / "sample_log_small.ulg"
    spec = f"ulog:{log},start=0.5,end=6"
    traj = from_spec(spec)
    assert trajectory_duration(traj, None) == traj.duration_s == 5.5
    assert trajectory_duration(traj, 2.0) == 2.0 and trajectory_duration(from_spec("helix"), None) == DEFAULT_DURATION_S
    for extra, flown_s in (((), 5.5), (("--duration", "3"), 3.0)):
        path = tmp_path / f"sim{len(extra)}.rrd"
        r = offboard("simulate", "--trajectory", spec, "--log", str(path), *extra)
        assert r.returncode == 0, r.stdout + r.stderr
        assert timed_rows(path)["/plant/position"] == 1 + round(flown_s / 2e-3)


def test_simulate_protocol_flies_the_comparisons_flight_and_says_the_full_loop_check():
    """`offboard simulate --protocol realistic` is the flight `scenarios compare` flies (the same protocol object:
    sensors, delay, take-off, onset): the same RMS to the printed digit as simulate() with that protocol, and it
    says the full-loop check over the lag range of the level flown (the shipped gains fail it at 30 %)."""
    import math

    from offboard.controllers.registry import make_controller
    from offboard.sim.protocol import get_protocol
    from offboard.sim.simulate import simulate
    from offboard.trajectories.spec import from_spec
    from sitl_plant.uncertainty import sample_uncertainty
    from sitl_plant.vehicle.params import load_vehicle
    r = offboard("simulate", "--protocol", "realistic", "--trajectory", "helix:z=2", "--duration", "20",
                 "--uncertainty", "0.3", "--seed", "3", "--disturbance", "paper:0.5:5")
    assert r.returncode == 0, r.stderr
    assert "protocol realistic: PX4 SITL IMU noise" in r.stdout
    assert "warning: gain check full_loop:" in r.stderr and "UNSTABLE" in r.stderr and "10.8-37.1 ms" in r.stderr
    assert (r.stdout + r.stderr).count("gain check full_loop:") == 1     # said once, as the warning
    rms = float(next(line for line in r.stdout.splitlines() if "pos_rms_m" in line).split()[-1])
    nominal = load_vehicle("os4")
    proto = get_protocol("realistic")
    traj = from_spec("helix:z=2")
    off = proto.offset_s(traj)
    res = simulate(make_controller("amrise", nominal), traj, true_params=sample_uncertainty(nominal, 0.3, 1, 3)[0],
                   duration_s=20.0, sensors=proto.sensors, start=proto.start, seed=3,
                   disturbance=proto.paper_disturbance(0.5, 5.0, off), windows=((off + 5.0, 20.0),),
                   record_every=0, signals_every=0)
    want = float(next(iter(res.metrics.values()))["pos_rms_m"][0])
    assert math.isclose(rms, want, rel_tol=1e-3), (rms, want)
    bad = offboard("simulate", "--protocol", "realistic", "--start", "ground")
    assert bad.returncode == 2 and bad.stderr.strip().endswith("give one or the other")


# The ninth session's tuned MRISE gains: the per-loop position check at the nominal lag finds no stable alpha1,
# the full loop linearised over the +-30 % lag range is stable.
_PER_LOOP_FAILS_FULL_LOOP_PASSES = """
kinematics = "consistent"
adapt = false
[position]
k1 = 5.42541413636
k2 = 4.14030790486
alpha1 = 4.39309960556
alpha_f = 0.246110223399
kappa1 = 2.25315977832
beta1 = 0.1
lambda1_0 = 0.182196
lambda1_max = 1.12
[attitude]
k3 = 3.57055778123
k4 = 7.60613881662
alpha2 = 32.356999734
alpha_tau = 0.614820075905
kappa2 = 30.0334884895
beta2 = 0.1
lambda2_0 = 0.0
lambda2_max = 0.224
[command_filter]
omega_n_rad_s = 40.0
zeta = 1.0
[limits]
tilt_max_deg = 45.0
thrust_acc_min_m_s2 = 1.0
[antiwindup]
back_calc_rate_1_s = 50.0
"""


def test_simulate_gives_a_per_loop_check_the_full_loop_overrules_as_a_note_not_a_warning(tmp_path):
    gains = tmp_path / "g.toml"
    gains.write_text(_PER_LOOP_FAILS_FULL_LOOP_PASSES)
    r = offboard("simulate", "--controller", "mrise", "--gains", str(gains), "--protocol", "realistic",
                 "--uncertainty", "0.3", "--trajectory", "hover", "--duration", "8")
    assert r.returncode == 0, r.stderr
    assert "warning: gain check position_lag" not in r.stderr
    assert "note: gain check position_lag: per loop, at the nominal lag" in r.stderr
    assert "gain check full_loop:" in r.stdout and ": stable;" in r.stdout
    bad = offboard("simulate", "--controller", "mrise", "--gains", str(gains), "--protocol", "realistic",
                   "--uncertainty", "0.3", "--trajectory", "hover", "--duration", "8", "--set", "k3=10")
    assert "warning: gain check full_loop:" in bad.stderr
    assert "note: gain check" not in bad.stderr


def test_simulate_exits_8_when_a_vehicle_flew_but_did_not_track():
    """PX4's default gains (`px4.toml`, untuned for this vehicle) fly the helix without diverging but half a metre
    off: that is a failed flight by the comparison's threshold (FAILURE_RMS_M), and the exit status says so."""
    r = offboard("simulate", "--controller", "px4", "--duration", "8")
    assert r.returncode == 8, r.stdout + r.stderr
    worst = max(float(line.split()[-1]) for line in r.stdout.splitlines() if " pos_rms_m " in line)
    assert worst > 0.10                                           # the table says what the exit status says
    head = "offboard: 1 of 1 vehicle tracked worse than --max-rms 0.1 m (position RMS, worst window "
    assert r.stderr.startswith(head) and r.stderr.endswith(" m)\n")
    assert abs(float(r.stderr[len(head):-4]) - worst) < 2e-3
    off = offboard("simulate", "--controller", "px4", "--duration", "8", "--max-rms", "inf")
    assert off.returncode == 0 and off.stderr == ""
    tight = offboard("simulate", "--duration", "2", "--max-rms", "1e-9")    # the shipped MRISE, ~mm off
    assert tight.returncode == 8 and "tracked worse than --max-rms 1e-09 m" in tight.stderr
    assert offboard("simulate", "--duration", "2").returncode == 0
    bad = offboard("simulate", "--max-rms", "-1")
    assert bad.returncode == 2 and bad.stderr.splitlines()[-1].endswith(
        "argument --max-rms: must be > 0 (inf: off), got '-1'")
