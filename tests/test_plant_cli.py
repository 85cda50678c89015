"""The `sitl-plant` command line: configuration errors are one line and exit status 2, a taken port too,
SIGTERM and SIGINT stop it cleanly; flags override the file."""
from __future__ import annotations

import signal
import socket
import subprocess
import sys

import pytest
from plant_harness import REPO, PlantProcess, free_udp_ports

from sitl_plant.cli import _parser, _with_flags, main
from sitl_plant.config import ConfigError, PlantConfig, config_from_dict, load_config
from sitl_plant.server import PlantServer


def run_cli(*args: str, timeout: float = 30.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "sitl_plant", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout)


@pytest.mark.parametrize("text, expected", [
    ("colour = 3\n", "bad.toml: colour: unknown key"),
    ("[lockstep]\nperiod_s = 'fast'\n", "bad.toml: lockstep.period_s: expected a finite number"),
    ("[mavlink]\noffboard_port = 70000\n", "bad.toml: mavlink.offboard_port: must be a UDP port"),
    ("[imu]\ngyro_noise = 0.1\n", "bad.toml: imu.gyro_noise: unknown key"),
    ("[failsafe]\naction = 'pray'\n", "bad.toml: failsafe.action: expected one of"),
    ("[params]\nMPC_LAND_SPEED = 99\n", "bad.toml: params.MPC_LAND_SPEED: must be in"),
    ("[disturbance]\nd1 = [{kind = 'step', value_n = [1, 2]}]\n", "bad.toml: disturbance.d1[0].value_n"),
    ("[uncertainty]\ndeltas = {mass = 'heavy'}\n", "bad.toml: uncertainty.deltas.mass: expected a finite number"),
    ("vehicle = 'nosuch'\n", "nosuch: no such vehicle"),
    ("x = = 1\n", "bad.toml: not valid TOML"),
])
def test_bad_config_is_one_line_exit_2(tmp_path, capsys, text, expected):
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    old = signal.getsignal(signal.SIGTERM)
    try:
        rc = main(["--config", str(bad), "--no-gcs", "--port", str(free_udp_ports(1)[0])])
    finally:
        signal.signal(signal.SIGTERM, old)
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and expected in err, err


def test_bad_config_in_a_real_process(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[link]\ndrop_probability = 2\n")
    r = run_cli("--config", str(bad))
    assert r.returncode == 2 and r.stderr == f"sitl-plant: error: {bad}: link.drop_probability: must be a " \
                                             f"probability in [0, 1]\n"


def test_port_in_use_is_one_line_exit_2():
    taken = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    taken.bind(("127.0.0.1", 0))
    try:
        r = run_cli("--no-gcs", "--port", str(taken.getsockname()[1]))
    finally:
        taken.close()
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "already in use" in r.stderr, r.stderr


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_stops_cleanly(tmp_path, sig):
    with PlantProcess(tmp_path) as plant:
        assert "mode: Onboard, on udp port" in plant.banner
        plant.proc.send_signal(sig)
        _, err = plant.proc.communicate(timeout=20)
        assert plant.proc.returncode == 0 and err == ""      # nothing per message, nothing at exit
        # the sockets are closed: the port can be bound again
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", plant.port))
        s.close()


def test_help_says_loopback():
    r = run_cli("--help")
    assert r.returncode == 0 and "loopback" in r.stdout and "14580" in r.stdout


def test_defaults_are_px4_sitl():
    """No arguments: os4, real time, PX4 SITL instance 0's ports, loopback, on the ground, disarmed, in Hold."""
    config = _with_flags(PlantConfig(), _parser().parse_args([]))
    server = PlantServer(config)
    assert server.banner() == ("sitl-plant os4 (real time, 127.0.0.1): mode: Onboard, on udp port 14580 remote "
                               "port 14540 (talks to 127.0.0.1:14540 only); mode: Normal, on udp port 18570 remote "
                               "port 14550 (commands from 127.0.0.1:14550 only)")
    c = server.commander
    assert (c.armed, c.mode.label, server.plant.x[0, 2]) == (False, "AUTO.LOITER", 0.0)


def test_flags_override_the_file(tmp_path):
    f = tmp_path / "plant.toml"
    f.write_text("seed = 5\n[lockstep]\nperiod_s = 0.002\n[mavlink]\noffboard_port = 15000\n")
    config = _with_flags(load_config(f), _parser().parse_args(["--port", "15001", "--lockstep", "--seed", "6"]))
    assert (config.mavlink.offboard_port, config.lockstep.enabled, config.lockstep.period_s, config.seed) == \
        (15001, True, 0.002, 6)
    with pytest.raises(ConfigError, match="lockstep.period_s: must be a whole number of physics steps"):
        _with_flags(config, _parser().parse_args(["--lockstep-period", "0.0025"]))


def test_uncertainty_sampled_with_the_seed():
    a = config_from_dict({"seed": 1, "uncertainty": {"level": 0.2}}).true_params()
    b = config_from_dict({"seed": 1, "uncertainty": {"level": 0.2}}).true_params()
    c = config_from_dict({"seed": 2, "uncertainty": {"level": 0.2}}).true_params()
    nominal = PlantConfig().nominal_params()
    assert a == b and a != c and a != nominal
    assert abs(a.mass_kg / nominal.mass_kg - 1) <= 0.2
    fixed = config_from_dict({"uncertainty": {"deltas": {"mass": 0.1}}}).true_params()
    assert fixed.mass_kg == pytest.approx(nominal.mass_kg * 1.1) and fixed.inertia_kg_m2 == nominal.inertia_kg_m2


@pytest.mark.parametrize("args, expected", [
    (["--log", "truth.txt"], "--log truth.txt: expected a file name ending in .rrd"),
    (["--log", "/no/such/dir/truth.rrd"], "--log /no/such/dir/truth.rrd: directory /no/such/dir does not exist"),
    (["--connect", "http://127.0.0.1:9876"], "--connect http://127.0.0.1:9876: expected rerun+http://HOST:PORT/proxy"),
    (["--log", "t.rrd", "--log-rate", "0"], "argument --log-rate: must be > 0"),
])
def test_bad_recording_flags_are_one_line_exit_2(args, expected):
    r = run_cli("--no-gcs", "--port", str(free_udp_ports(1)[0]), *args)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and expected in r.stderr, r.stderr


def test_log_writes_the_plants_part_with_its_recording_id(tmp_path):
    """The part a flight's app merges: complete once the plant has stopped, with the id it was given."""
    from rerun.chunk import RrdReader

    from offboard.logs.rrd import verify
    part = tmp_path / "flight.plant.rrd"
    with PlantProcess(tmp_path, "--log", str(part), "--recording-id", "flight-7") as plant:
        rc, _, err = plant.stop()
    assert rc == 0 and err == "" and verify(part) is None
    reader = RrdReader(part)
    assert [(r.application_id, r.recording_id) for r in reader.recordings()] == [("mrise-offboard", "flight-7")]
    entities = {c.entity_path for c in reader.stream().to_chunks()}
    assert {"/plant/parameters", "/world/vehicle/arms"} <= entities
