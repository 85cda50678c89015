"""Bad command lines (issue 9): wrong types, missing and unusable files, ports in use, for `sitl-plant`, `offboard`
and `scenarios`, each as a real process. Every one must end with one line `<prog>: error: ...` on stderr, no
traceback, and exit status 2 (bad usage, a port in use included: nothing was sent; docs/offboard-app.md,
docs/sitl-plant.md)."""
from __future__ import annotations

import os
import socket
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
MODULES = {"sitl-plant": "sitl_plant", "offboard": "offboard.cli", "scenarios": "scenarios.cli"}


@pytest.fixture(scope="module")
def busy_port():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        yield s.getsockname()[1]


def cases(tmp: Path, busy: int) -> list[tuple[str, list[str], int, str]]:
    """(program, arguments, exit status, text the error line must contain)."""
    loose = tmp / "loose.key"
    loose.write_text("00" * 32 + "\n")
    loose.chmod(0o644)
    not_toml = tmp / "bad.toml"
    not_toml.write_bytes(b"\xff\xfe not = [toml")
    a_file = tmp / "a_file"
    a_file.write_text("x")
    return [
        ("sitl-plant", ["--port", "abc"], 2, "--port: expected an integer"),
        ("sitl-plant", ["--port", "70000"], 2, "UDP port 1..65535"),
        ("sitl-plant", ["--seed", "-1"], 2, "--seed: must be >= 0"),
        ("sitl-plant", ["--uncertainty", "lots"], 2, "--uncertainty"),
        ("sitl-plant", ["--uncertainty", "1.5"], 2, "uncertainty"),
        ("sitl-plant", ["--lockstep-period", "0.0045", "--lockstep"], 2, "lockstep.period_s"),
        ("sitl-plant", ["--failsafe", "explode"], 2, "--failsafe: invalid choice"),
        ("sitl-plant", ["--config", str(tmp / "missing.toml")], 2, "missing.toml: cannot read"),
        ("sitl-plant", ["--config", str(not_toml)], 2, "bad.toml: not valid TOML"),
        ("sitl-plant", ["--vehicle", "nosuch"], 2, "nosuch: no such vehicle"),
        ("sitl-plant", ["--vehicle", str(tmp / "missing.toml")], 2, "missing.toml: cannot read"),
        ("sitl-plant", ["--signing-key", str(tmp / "missing.key")], 2, "missing.key"),
        ("sitl-plant", ["--signing-key", str(loose)], 2, "permissions 0644 are too open"),
        ("sitl-plant", ["--port", str(busy)], 2, f"127.0.0.1:{busy} is already in use"),
        ("sitl-plant", ["--gcs-port", str(busy)], 2, f"127.0.0.1:{busy} is already in use"),
        ("sitl-plant", ["--bind", "no.such.host.invalid"], 2, "sitl-plant: error"),
        ("offboard", ["--udp", "abc"], 2, "--udp"),
        ("offboard", ["--rate", "fast"], 2, "--rate: expected a number"),
        ("offboard", ["--duration", "-1"], 2, "--duration: must be > 0"),
        ("offboard", ["--connect-timeout", "nan"], 2, "--connect-timeout"),
        ("offboard", ["--gains", str(tmp / "missing.toml")], 2, "missing.toml: cannot read"),
        ("offboard", ["--gains", str(not_toml)], 2, "bad.toml: not valid TOML"),
        ("offboard", ["--vehicle", str(tmp / "missing.toml")], 2, "missing.toml: cannot read"),
        ("offboard", ["--trajectory", f"minsnap:{tmp / 'missing.toml'}"], 2, "missing.toml: cannot read"),
        ("offboard", ["--signing-key", str(tmp / "missing.key")], 2, "missing.key"),
        ("offboard", ["--signing-key", str(loose)], 2, "permissions 0644 are too open"),
        ("offboard", ["--log", str(tmp / "no" / "dir" / "f.rrd")], 2, "does not exist"),
        ("offboard", ["--log", str(a_file / "f.rrd")], 2, "f.rrd"),
        ("offboard", ["--udp", str(busy), "--connect-timeout", "1"], 2, f"127.0.0.1:{busy} is already in use"),
        ("offboard", ["simulate", "--duration", "abc"], 2, "--duration"),
        ("offboard", ["simulate", "--vehicle", str(not_toml)], 2, "bad.toml"),
        ("offboard", ["demo", "--app-port", str(busy), "--no-log"], 2, f"127.0.0.1:{busy} is already in use"),
        ("scenarios", ["frobnicate"], 2, "invalid choice"),
        ("scenarios", ["run", str(tmp / "missing.toml")], 2, "missing.toml"),
        ("scenarios", ["check", str(not_toml)], 2, "bad.toml: not valid TOML"),
        ("scenarios", ["check", "no_such_scenario"], 2, "no such file or shipped scenario"),
        ("scenarios", ["run", "hover_gust", "--jobs", "two"], 2, "--jobs"),
        ("scenarios", ["run", "hover_gust", "--out", str(a_file)], 2, "a_file"),
        ("scenarios", ["sweep", "--seeds", "many"], 2, "--seeds"),
        ("scenarios", ["sweep", "--levels", "a,b"], 2, "--levels"),
        ("scenarios", ["sweep", "--duration", "inf"], 2, "--duration: must be in (0, 600]"),
        ("offboard", ["--guard-tilt-max", "-1"], 2, "--guard-tilt-max: must be > 0 (inf: off)"),
        ("scenarios", ["sweep", "--out", str(a_file / "sub")], 2, "a_file"),
    ]


def _run(case, env) -> tuple[tuple, int, str, str]:
    prog, args, _, _ = case
    res = subprocess.run([sys.executable, "-m", MODULES[prog], *args], cwd=REPO, capture_output=True, text=True,
                         env=env, timeout=60)
    return case, res.returncode, res.stdout, res.stderr


def test_bad_arguments_files_and_ports_are_one_line_with_the_documented_exit(tmp_path, busy_port, reliability):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    with ThreadPoolExecutor(max_workers=2) as pool:
        results = list(pool.map(lambda c: _run(c, env), cases(tmp_path, busy_port)))
    problems: dict[str, list[str]] = {prog: [] for prog in MODULES}
    for (prog, args, code, text), rc, out, err in results:
        lines = err.splitlines()
        ok = (rc == code and len(lines) == 1 and lines[0].startswith(f"{prog}: error: ") and text in lines[0]
              and "Traceback" not in out + err)
        if not ok:
            problems[prog].append(f"{' '.join(args)} -> exit {rc}: {err.strip()[-200:]!r}")
    for prog, found in problems.items():
        case = f"cli/{prog}"
        n = sum(1 for c, *_ in results if c[0] == prog)
        reliability.case(case, family="cli", title=f"bad arguments, files and ports of `{prog}`",
                         expectation="one line `prog: error: ...`, documented exit status, no traceback",
                         figure="command lines", unit="count")
        reliability.run(case, not found, n, "; ".join(found))
    assert not any(problems.values()), problems
