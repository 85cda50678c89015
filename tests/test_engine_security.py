"""The Dask cluster of a batch command (issue 28, docs/security.md "Batches"): nobody but this run's client can run
code on it, and --cluster / --scheduler-file are checked before Dask reads anything from them.

Real processes: the local cluster's scheduler and worker processes, and the intruder, another Python process
that knows the scheduler's address (as `ss -tlnp` shows any local user) and tries to run a function on every
worker, without certificates, with a certificate of its own CA, and over plain TCP. Another uid is not needed
for the point: the intruder has nothing this run did not give out.
"""
from __future__ import annotations

import json
import socket
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from scenarios.engine import Engine, EngineError, read_scheduler_file

REPO = Path(__file__).resolve().parents[1]

INTRUDER = r"""
import json, sys
import distributed
from distributed import Security
out = {}
for label, address, security in (
        ("no certificate", sys.argv[1], None),
        ("plain tcp", sys.argv[1].replace("tls://", "tcp://"), None),
        ("a certificate of another CA", sys.argv[1], Security.temporary())):
    try:
        kwargs = {} if security is None else {"security": security}
        client = distributed.Client(address, timeout=5, **kwargs)
        out[label] = "ran: " + repr(client.run(lambda: "code ran on the worker"))
        client.close()
    except Exception as exc:
        out[label] = "refused: " + type(exc).__name__
print(json.dumps(out))
"""


def _intrude(address: str) -> dict[str, str]:
    proc = subprocess.run([sys.executable, "-c", INTRUDER, address], capture_output=True, text=True, timeout=120,
                          cwd=REPO)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_another_process_cannot_run_code_on_the_local_cluster():
    with Engine.open(1, in_process=False) as engine:
        assert engine.authenticated and "TLS" in engine.description, engine.description
        assert [r for _, r in engine.map(abs, [-3])] == [3]          # this run's own client works
        info = engine.client.scheduler_info()
        addresses = [engine.cluster.scheduler_address] + list(info["workers"])
        assert all(a.startswith("tls://127.0.0.1:") for a in addresses), addresses
        results = {a: _intrude(a) for a in addresses}               # the scheduler, and each worker directly
    ran = {a: r for a, r in results.items() for v in r.values() if not v.startswith("refused")}
    assert not ran, ran
    assert all(len(r) == 3 for r in results.values()), results


def test_the_dashboard_is_off_unless_asked_and_on_loopback_when_asked():
    with Engine.open(1, in_process=False) as engine:
        assert engine.dashboard is None
    pytest.importorskip("bokeh")
    with Engine.open(1, in_process=False, dashboard=True) as engine:
        assert engine.dashboard is not None and "127.0.0.1" in engine.dashboard, engine.dashboard


def _server(reply: bytes | None) -> tuple[socket.socket, int]:
    """A TCP server that is not Dask: it sends `reply` to each connection (None: nothing) and keeps it open."""
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen()
    held = []

    def serve():
        while True:
            try:
                conn, _ = srv.accept()
            except OSError:
                return
            held.append(conn)
            if reply is not None:
                conn.sendall(reply)

    threading.Thread(target=serve, daemon=True).start()
    return srv, srv.getsockname()[1]


@pytest.mark.parametrize("reply", [b"HTTP/1.1 400 Bad Request\r\n\r\n", b"SSH-2.0-OpenSSH_9.6\r\n", None])
def test_cluster_pointed_at_a_non_dask_port_is_one_line(reply):
    srv, port = _server(reply)
    try:
        with pytest.raises(EngineError) as info:
            with Engine.open(cluster=f"tcp://127.0.0.1:{port}"):
                pass
    finally:
        srv.close()
    text = str(info.value)
    assert f"--cluster tcp://127.0.0.1:{port}" in text and "\n" not in text, text
    assert "Dask" in text, text


@pytest.mark.parametrize("content, expected", [
    (b"\x00\xff garbage", "not JSON"),
    (b"[1, 2]", "no \"address\""),
    (b'{"address": 7}', "no \"address\""),
    (b'{"address": "http://x"}', "expected tcp://HOST:PORT"),
    (b'{"address": "tcp://127.0.0.1:99999"}', "out of range"),
    (b"[" * 100000, "not JSON"),
])
def test_a_garbage_scheduler_file_is_one_line(tmp_path, content, expected):
    path = tmp_path / "scheduler.json"
    path.write_bytes(content)
    with pytest.raises(EngineError) as info:
        read_scheduler_file(path)
    assert expected in str(info.value) and str(path) in str(info.value), str(info.value)


def test_scheduler_file_that_is_not_a_regular_file_or_too_big(tmp_path):
    with pytest.raises(EngineError, match="not a regular file"):
        read_scheduler_file(tmp_path)
    big = tmp_path / "big.json"
    with open(big, "wb") as f:
        f.truncate(2 * 2**20)              # sparse: nothing is written
    with pytest.raises(EngineError, match="at most"):
        read_scheduler_file(big)
    with pytest.raises(EngineError, match="no such file"):
        read_scheduler_file(tmp_path / "absent.json")


def test_a_good_scheduler_file_gives_its_address(tmp_path):
    path = tmp_path / "s.json"
    path.write_text(json.dumps({"type": "Scheduler", "address": "tls://10.0.0.5:8786", "workers": {}}))
    assert read_scheduler_file(path) == "tls://10.0.0.5:8786"


@pytest.mark.parametrize("args, line", [
    (["compare", "--vehicles", "1000000000"], "--vehicles 1000000000: at most 10,000 vehicles per cell"),
    (["sweep", "--seeds", "1000000000"], "--seeds 1000000000: at most 10,000 seeds per cell"),
    (["tune", "se3", "--jobs", "100000"], "--jobs 100000: at most"),
    (["tune", "se3", "--budget", "100000"], "--budget 100000: at most 10,000 trials"),
    (["sweep", "--cluster", "http://x:1"], "--cluster http://x:1: expected tcp://HOST:PORT or tls://HOST:PORT"),
    (["sweep", "--tls-cert", "c.pem"], "--tls-ca-file and --tls-cert go together"),
])
def test_batch_sizes_and_addresses_are_refused_in_one_line_before_anything_runs(tmp_path, args, line):
    res = subprocess.run([sys.executable, "-m", "scenarios.cli", *args, "--out", str(tmp_path / "out")], cwd=REPO,
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and res.stderr.count("\n") == 1 and "Traceback" not in res.stderr, res.stderr
    assert res.stderr.startswith("scenarios: error: ") and line in res.stderr, res.stderr
