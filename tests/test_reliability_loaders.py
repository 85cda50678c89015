"""Bad files (issue 9): every data-file loader, fed mutated copies of a shipped file by hypothesis.

A mutation deletes a key, replaces a value by one of any TOML type (NaN, infinities, huge and negative numbers,
strings, lists, tables, booleans), adds an unknown key, or damages the text itself (bytes that are not UTF-8 or not
TOML). Whatever the file, the loader either returns or raises its own error type with one line that names the file;
never another exception. The figure is the number of files tried per loader; a finding is counted per loader.
The examples are derandomized (the same files every run, so CI is repeatable); bigger runs with other seeds found
the bugs fixed with this suite (a control character in a key, u_max ** 2 overflowing, dt_s = 0, negative seeds).
"""
from __future__ import annotations

import json
import math
import re
import tomllib
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

REPO = Path(__file__).resolve().parents[1]
KEY = re.compile(r"^[A-Za-z0-9_-]+$")


# --- a TOML writer for any nesting (inline tables and arrays only, which TOML allows everywhere) ---------------
def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(map(_toml_value, v)) + "]"
    return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"


def _toml_key(k: str) -> str:
    return k if KEY.match(k) else json.dumps(k)


def dumps(doc: dict) -> str:
    return "".join(f"{_toml_key(k)} = {_toml_value(v)}\n" for k, v in doc.items())


# --- mutations -------------------------------------------------------------------------------------------------
SCALARS = st.one_of(st.booleans(), st.integers(-2 ** 63, 2 ** 63 - 1),
                    st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([0, -1, 1e308, -0.0, 1e-320]),
                    st.text(max_size=12), st.sampled_from(["", "os4", "helix", "minsnap:x.toml", "../x.toml"]))
VALUES = st.one_of(SCALARS, st.lists(SCALARS, max_size=4), st.dictionaries(st.text(min_size=1, max_size=8), SCALARS,
                                                                           max_size=3))


def _paths(node, prefix=()) -> list[tuple]:
    """Every path to a value in a parsed document (dict keys and list indices)."""
    out = []
    items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
    for k, v in items:
        out.append(prefix + (k,))
        out += _paths(v, prefix + (k,))
    return out


def _parent(doc, path):
    for k in path[:-1]:
        doc = doc[k]
    return doc


@st.composite
def mutated_text(draw, seed: dict) -> str | bytes:
    """The seed document with 1-3 structural mutations, or its text damaged."""
    doc = json.loads(json.dumps(seed))                 # a deep copy (seeds hold plain JSON-able values)
    for _ in range(draw(st.integers(1, 3))):
        paths = _paths(doc)
        op = draw(st.sampled_from(["replace", "replace", "delete", "add"]))
        if op == "add" or not paths:
            target = draw(st.sampled_from([()] + [p for p in paths if isinstance(_parent(doc, p + (0,)), dict)]))
            node = _parent(doc, target + ("x",)) if target else doc
            if isinstance(node, dict):
                node[draw(st.text(min_size=1, max_size=10))] = draw(VALUES)
            continue
        path = draw(st.sampled_from(paths))
        parent = _parent(doc, path)
        if op == "delete":
            del parent[path[-1]]
        else:
            parent[path[-1]] = draw(VALUES)
    text = dumps(doc)
    damage = draw(st.sampled_from(["none"] * 6 + ["bytes", "cut", "garbage"]))
    if damage == "bytes":
        at = draw(st.integers(0, len(text)))
        return text[:at].encode() + draw(st.binary(min_size=1, max_size=4)) + text[at:].encode()
    if damage == "cut":
        return text[:draw(st.integers(0, len(text)))]
    if damage == "garbage":
        return draw(st.text(max_size=60))
    return text


def _check(loader, error: type[Exception], text: str | bytes, tmp: Path, name: str) -> None:
    path = tmp / name
    if isinstance(text, bytes):
        path.write_bytes(text)
    else:
        path.write_text(text, errors="surrogatepass")
    try:
        loader(path)
    except error as exc:
        message = str(exc)
        assert "\n" not in message, f"{type(exc).__name__} over several lines: {message!r}"
        assert str(path) in message or name in message, f"the message does not name the file: {message!r}"
    # any other exception fails the test with its traceback (hypothesis shrinks it to a small file)


# --- the loaders ---------------------------------------------------------------------------------------------
def _seed(path: Path) -> dict:
    return tomllib.loads(path.read_text())


def _vehicle(path):
    from sitl_plant.vehicle.params import load_vehicle
    return load_vehicle(path)


def _gains(path):
    from offboard.controllers.gains import load_gains
    return load_gains(path)


def _baseline_gains(name):
    def load(path):
        from offboard.controllers.registry import make_controller
        from sitl_plant.vehicle.params import load_vehicle
        return make_controller(name, load_vehicle("os4"), path)
    return load


def _config(path):
    from sitl_plant.config import load_config
    return load_config(path).true_params()


def _waypoints(path):
    from offboard.trajectories.waypoints import load_waypoints
    return load_waypoints(path)


def _scenario(path):
    from scenarios.schema import load_scenario
    return load_scenario(path)


def _disturbance(path):
    """disturbance_from_dict on a file's [disturbance] table, with the file as its source."""
    from sitl_plant.disturbances import DisturbanceError, disturbance_from_dict
    from sitl_plant.vehicle.tomlfile import read_toml
    data, source = read_toml(path, DisturbanceError)
    return disturbance_from_dict(data.get("disturbance", data), source, "disturbance.")


CONFIG_SEED = {
    "vehicle": "os4", "seed": 3, "uncertainty": {"level": 0.1, "distribution": "uniform",
                                                 "deltas": {"thrust_coeff": -0.1}, "seed": 7},
    "disturbance": {"d1": [{"kind": "paper_sinusoid", "amplitude_n": 0.5, "t0_s": 15.0}],
                    "d2": [{"kind": "gusts", "sigma_nm": [0.002, 0.002, 0.001], "tau_s": 0.5, "seed": 8}]},
    "initial": {"position_enu_m": [0.0, 0.0, 0.0], "yaw_rad": 0.0},
    "home": {"lat_deg": 47.397742, "lon_deg": 8.545594, "alt_amsl_m": 488.0},
    "imu": {"accel_noise_m_s2": 0.02, "gyro_bias_rad_s": [0.0, 0.0, 0.0]},
    "link": {"drop_probability": 0.1, "delay_s": 0.02, "directions": "both"},
    "failsafe": {"action": "land", "hold_delay_s": 0.0, "offboard_loss_timeout_s": 1.0},
    "params": {"MPC_LAND_SPEED": 0.7, "COM_OBL_RC_ACT": 4},
    "lockstep": {"enabled": False, "period_s": 0.004, "timeout_s": 0.5},
    "mavlink": {"bind_host": "127.0.0.1", "offboard_port": 14580, "gcs": True},
    "physics": {"dt_s": 0.001},
}
DISTURBANCE_SEED = {"disturbance": CONFIG_SEED["disturbance"] | {
    "d1": [{"kind": "step", "value_n": [0.1, 0.0, 0.0], "t0_s": 1.0},
           {"kind": "smooth_step", "value_n": [0.0, 0.2, 0.0], "t0_s": 2.0, "rise_time_s": 0.5},
           {"kind": "sinusoid", "amplitude_n": [0.1, 0.1, 0.0], "omega_rad_s": 2.0, "phase_rad": [0, 1, 0]}]}}

LOADERS = {   # name: (loader, its error type (import path), seed document, file name, examples)
    "vehicle": (_vehicle, "sitl_plant.vehicle.params:ParamsError", lambda: _seed(REPO / "sitl_plant/vehicle/os4.toml"),
                "vehicle.toml", 400),
    "gains-amrise": (_gains, "offboard.controllers.gains:GainsError", lambda: _seed(REPO / "offboard/controllers/gains/amrise.toml"),
                     "gains.toml", 400),
    "gains-px4": (_baseline_gains("px4"), "offboard.controllers.gains:GainsError", lambda: _seed(REPO / "offboard/controllers/gains/px4.toml"),
                  "px4.toml", 200),
    "gains-se3": (_baseline_gains("se3"), "offboard.controllers.gains:GainsError", lambda: _seed(REPO / "offboard/controllers/gains/se3.toml"),
                  "se3.toml", 200),
    "plant-config": (_config, "sitl_plant.config:ConfigError", lambda: CONFIG_SEED, "plant.toml", 400),
    "waypoints": (_waypoints, "offboard.trajectories.common:TrajectoryError",
                  lambda: _seed(REPO / "scenarios/files/slalom.toml"), "waypoints.toml", 300),
    "disturbance": (_disturbance, "sitl_plant.disturbances:DisturbanceError", lambda: DISTURBANCE_SEED,
                    "disturbance.toml", 400),
    "scenario": (_scenario, "scenarios.schema:ScenarioError", lambda: _seed(REPO / "scenarios/hover_gust.toml"),
                 "scenario.toml", 250),
    "scenario-sweep": (_scenario, "scenarios.schema:ScenarioError",
                       lambda: _seed(REPO / "scenarios/paper_sweep.toml"), "sweep.toml", 100),
}


def _error_type(spec: str) -> type[Exception]:
    module, name = spec.split(":")
    return getattr(__import__(module, fromlist=[name]), name)


# Absurd magnitudes (1e154 m) that a loader accepts as finite make numpy warn about overflow while it builds a
# trajectory; the property is about exceptions, and the warnings are expected.
@pytest.mark.filterwarnings("ignore::RuntimeWarning")
@pytest.mark.parametrize("name", list(LOADERS))
def test_every_bad_file_is_one_line_naming_it(name, tmp_path, reliability):
    loader, error_spec, seed, filename, examples = LOADERS[name]
    error = _error_type(error_spec)
    tried = [0]

    @settings(max_examples=examples, deadline=None, database=None, derandomize=True,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
    @given(mutated_text(seed()))
    def fuzz(text):
        tried[0] += 1
        _check(loader, error, text, tmp_path, filename)

    case = f"loaders/{name}"
    reliability.case(case, family="loaders", title=f"mutated {name} files ({error.__name__})",
                     expectation=f"{error.__name__}, one line naming the file; nothing else",
                     figure="files", unit="files")
    try:
        fuzz()
    except BaseException as exc:
        reliability.run(case, False, tried[0], f"{type(exc).__name__}: {str(exc).splitlines()[0][:140]}")
        raise
    reliability.run(case, True, tried[0], "")
