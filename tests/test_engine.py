"""The execution engine (scenarios.engine) on real Dask clusters: the same sweep CSV bit for bit in this process
(--jobs 1), on the default local cluster and on an external cluster started with Dask's own command-line tools
(`dask scheduler`, two `dask worker`, loopback TCP, ports the kernel picks); MAVLink flights on that cluster with
one worker SIGKILLed mid-run (every result there, equal to the serial one); a task that kills its worker twice
reported failed; an unreachable cluster is one line and exit status 2."""
from __future__ import annotations

import asyncio
import json
import logging
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from scenarios.engine import Engine, Failed

REPO = Path(__file__).resolve().parent.parent
DASK = str(Path(sys.executable).with_name("dask"))
# a small sweep: 2 controllers x 2 levels x off/on x 2 seeds, 6 s each (one chunk per controller)
SWEEP = ["sweep", "--controllers", "amrise,mrise", "--levels", "0,0.1", "--seeds", "2", "--duration", "6"]
HOVER = """
name = "{name}"
description = "a short hover on the engine"
seed = {seed}
trajectory = "hover:z=1"
duration_s = {duration}

[uncertainty]
level = 0.1

[criteria]
land_and_disarm = true
diverged = false

[[criteria.error]]
signal = "position"
window_s = [0.5, {duration}]
max = 0.5
"""


def _cli(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "scenarios.cli", *args], capture_output=True, text=True, cwd=REPO,
                          timeout=timeout)


def _free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def dask_cluster(tmp_path_factory):
    """`dask scheduler` and two `dask worker` (no nanny: a killed worker stays dead) on loopback TCP."""
    d = tmp_path_factory.mktemp("cluster")
    sched_file = d / "scheduler.json"
    env = {**os.environ, "NUMBA_NUM_THREADS": "1"}
    procs = [subprocess.Popen([DASK, "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                               "--scheduler-file", str(sched_file)], cwd=REPO, env=env,
                              stdout=subprocess.DEVNULL, stderr=open(d / "scheduler.log", "wb"))]
    try:
        deadline = time.monotonic() + 60
        while not sched_file.exists() and time.monotonic() < deadline:
            time.sleep(0.2)
        address = json.loads(sched_file.read_text())["address"]
        for k in range(2):
            procs.append(subprocess.Popen(
                [DASK, "worker", address, "--nthreads", "1", "--no-nanny", "--no-dashboard", "--host", "127.0.0.1",
                 "--name", f"w{k}"], cwd=REPO, env=env, stdout=subprocess.DEVNULL,
                stderr=open(d / f"worker{k}.log", "wb")))
        from distributed import Client
        with Client(address, timeout=60) as client:
            client.wait_for_workers(2, timeout=120)
        yield {"address": address, "scheduler_file": sched_file, "workers": procs[1:]}
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.terminate()
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()


def test_the_sweep_csv_is_the_same_on_every_engine(tmp_path, dask_cluster):
    outs = {"serial": ["--jobs", "1"], "local": [], "external": ["--cluster", dask_cluster["address"]]}
    for name, engine_args in outs.items():
        res = _cli(*SWEEP, "--out", str(tmp_path / name), *engine_args)
        assert res.returncode == 0, res.stdout + res.stderr
        assert "Traceback" not in res.stderr
        # how the flights are flown, and where the batch runs, each said once and as it is (issue 27 item 7)
        assert "(closed loop simulated, no MAVLink)" in res.stdout and "(in-process)" not in res.stdout
        if name == "external":
            assert f"engine: cluster {dask_cluster['address']}" in res.stdout and "dashboard" not in res.stdout
    assert "engine: in-process" in _cli("sweep", "--seeds", "1", "--duration", "1", "--controllers", "mrise",
                                        "--levels", "0", "--out", str(tmp_path / "x"), "--jobs", "1").stdout
    for table in ("sweep_vehicles.csv", "sweep.csv"):
        serial = (tmp_path / "serial" / table).read_bytes()
        assert serial.count(b"\n") > 8
        assert (tmp_path / "local" / table).read_bytes() == serial, table
        assert (tmp_path / "external" / table).read_bytes() == serial, table


def _flight_pids(out: Path) -> dict[int, int]:
    """{pid: parent pid} of the processes whose command line names the run folder (flight processes, plants)."""
    pids = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if str(out).encode() in (entry / "cmdline").read_bytes():
                    stat = (entry / "stat").read_text()
                    pids[int(entry.name)] = int(stat.rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
    return pids


def test_flights_survive_a_killed_worker(tmp_path, dask_cluster):
    """Four short lockstep hovers on the external cluster; the worker running the first flight seen is SIGKILLed:
    its flight is rerun on the other worker (its processes died with it), and every result equals the serial
    run's to the digit (lockstep is deterministic)."""
    files = []
    for k in range(4):
        path = tmp_path / f"hover{k}.toml"
        path.write_text(HOVER.format(name=f"hover{k}", seed=k + 1, duration=2.0))
        files.append(str(path))
    serial = _cli("run", *files, "--out", str(tmp_path / "serial"), "--no-record", "--jobs", "1")
    assert serial.returncode == 0, serial.stdout + serial.stderr
    out = tmp_path / "cluster"
    proc = subprocess.Popen([sys.executable, "-m", "scenarios.cli", "run", *files, "--out", str(out), "--no-record",
                             "--scheduler-file", str(dask_cluster["scheduler_file"])],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
    workers = {p.pid for p in dask_cluster["workers"]}
    victim, deadline = None, time.monotonic() + 120
    while victim is None and time.monotonic() < deadline and proc.poll() is None:
        victim = next((ppid for ppid in _flight_pids(out).values() if ppid in workers), None)
        time.sleep(0.05)
    assert victim is not None, "no flight started on a worker"
    os.kill(victim, signal.SIGKILL)
    stdout, stderr = proc.communicate(timeout=600)
    assert proc.returncode == 0, stdout + stderr
    assert stdout.count("PASS in") == 4 and "Traceback" not in stderr
    # the loss is said, not silent (issue 27 item 7): which worker, and that its flight is retried
    assert re.search(r"scenarios: engine: worker w[01] \(tcp://127\.0\.0\.1:\d+\) lost; its task is retried on "
                     r"the 1 left", stderr), stderr
    deadline = time.monotonic() + 10
    while _flight_pids(out) and time.monotonic() < deadline:     # the killed worker's children: SIGTERM, exiting
        time.sleep(0.1)
    assert not _flight_pids(out)
    for k in range(4):
        a = json.loads((tmp_path / "serial" / f"hover{k}" / "result.json").read_text())
        b = json.loads((out / f"hover{k}" / "result.json").read_text())
        assert b["passed"] and [c["measured"] for c in b["criteria"]] == [c["measured"] for c in a["criteria"]]
        assert b["flight"]["windows"] == a["flight"]["windows"]
    index = (out / "summary.md").read_text()
    assert all(f"| hover{k} | PASS |" in index for k in range(4))


def test_a_task_that_kills_its_worker_twice_is_failed():
    """os._exit takes the worker process down; the scheduler reruns the task once on a new worker, then gives
    up: Failed, not retried forever; the cluster still runs the next batch."""
    with Engine.open(2, dashboard=False) as engine:
        (i, result), = list(engine.map(os._exit, [3]))
        assert i == 0 and isinstance(result, Failed) and "died 2 times" in result.reason
        assert sorted(engine.map(abs, [-2, 5, -7])) == [(0, 2), (1, 5), (2, 7)]


def test_without_a_dashboard_none_is_printed_and_no_fixed_http_port_is_taken():
    """dashboard=False (--no-dashboard): no dashboard address, and the scheduler's HTTP server (health and metrics
    routes; it runs without a dashboard too) on a port the kernel picks, not distributed's default 8787 (which a
    second run found taken: "Port 8787 is already in use"). Linux's ephemeral ports (32768 and up) never give 8787."""
    import warnings
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with Engine.open(1, in_process=False, dashboard=False) as engine:
            assert engine.dashboard is None
            port = engine.client.scheduler_info()["services"].get("dashboard")
            assert port is not None and port != 8787
    assert not [w for w in caught if "already in use" in str(w.message)]


def test_a_cluster_without_a_dashboard_prints_no_dashboard_address(dask_cluster):
    """`dask scheduler --no-dashboard` still serves HTTP under the service name "dashboard" (health, metrics), so
    the name alone printed an address that answers 404 (issue 27 item 7): the page itself is asked."""
    with Engine.open(scheduler_file=dask_cluster["scheduler_file"]) as engine:
        assert "dashboard" in engine.client.scheduler_info()["services"]         # the HTTP server is there ...
        assert engine.dashboard is None                                           # ... but no dashboard


def test_functions_of_main_are_refused():
    def task(x):
        return x
    task.__module__ = "__main__"
    with pytest.raises(TypeError, match="defined in __main__"):
        list(Engine().map(task, [1]))


def test_an_unreachable_cluster_is_one_line_and_exit_2(tmp_path):
    port = _free_tcp_port()          # nothing listens there
    res = _cli(*SWEEP, "--out", str(tmp_path / "a"), "--cluster", f"tcp://127.0.0.1:{port}", timeout=120)
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert res.stderr.strip().count("\n") == 0
    assert res.stderr.startswith(f"scenarios: error: --cluster tcp://127.0.0.1:{port}: no Dask scheduler answered")
    res = _cli(*SWEEP, "--out", str(tmp_path / "b"), "--scheduler-file", str(tmp_path / "missing.json"))
    assert res.returncode == 2 and res.stderr == f"scenarios: error: --scheduler-file {tmp_path / 'missing.json'}: " \
                                                 "no such file\n"
    res = _cli(*SWEEP, "--jobs", "1", "--cluster", "tcp://127.0.0.1:1")
    assert res.returncode == 2 and "not allowed with argument" in res.stderr


COLD_MODULE = '''
import numba

@numba.njit(cache=True)
def _twice(x):
    return 2.0 * x

def compile_now():
    return _twice(1.5)

def task(x):
    return _twice(float(x))
'''
COLD_DRIVER = '''
import numba                                      # as the `scenarios` console script: numba before the cluster
import coldmod
from scenarios.engine import Engine
if __name__ == "__main__":
    with Engine.open(jobs=2) as engine:
        engine.warm(coldmod.compile_now)
        print(sorted(r for _, r in engine.map(coldmod.task, [1, 2, 3])))
'''


def test_workers_compile_on_a_cold_cache_when_the_client_imported_numba_first(tmp_path):
    """Spawned workers re-import the client's __main__; when it imports numba (every console script does), their
    numba config predates the nanny's NUMBA_NUM_THREADS=1, and a compile on a cold cache raised "Cannot set
    NUMBA_NUM_THREADS to a different value" (first `scenarios sweep` after install). A fresh cache directory and a
    kernel nothing has compiled: the warm-up and the tasks compile on both workers."""
    (tmp_path / "coldmod.py").write_text(COLD_MODULE)
    driver = tmp_path / "driver.py"
    driver.write_text(COLD_DRIVER)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), str(REPO)]),
           "NUMBA_CACHE_DIR": str(tmp_path / "numba-cache")}
    env.pop("NUMBA_NUM_THREADS", None)
    res = subprocess.run([sys.executable, str(driver)], capture_output=True, text=True, cwd=tmp_path, env=env,
                         timeout=300)
    assert res.returncode == 0 and res.stdout.strip().splitlines()[-1] == "[2.0, 4.0, 6.0]", res.stderr[-2000:]
    assert "Cannot set NUMBA_NUM_THREADS" not in res.stderr


def _heartbeat_failure(exc: BaseException) -> logging.LogRecord:
    """The record distributed's Worker.heartbeat logs (logger.exception) for `exc`."""
    return logging.getLogger("distributed.worker").makeRecord(
        "distributed.worker", logging.ERROR, "worker.py", 1206, "Failed to communicate with scheduler during "
        "heartbeat.", (), (type(exc), exc, exc.__traceback__))


def test_a_worker_closing_its_own_pool_mid_heartbeat_logs_nothing_but_a_lost_scheduler_still_does():
    """The race a clean-clone CI run met: a worker's close shuts its connection pool while its heartbeat is still
    connecting, and distributed logs that as a heartbeat failure with a traceback. Both exceptions are made by the
    real library: a connect in flight to a listener that never answers the handshake, cancelled by closing the
    pool; and a connect refused by a port nobody listens on (a scheduler really gone)."""
    from distributed.core import ConnectionPool

    from scenarios.engine import _OwnCloseHeartbeat

    async def own_close() -> BaseException:
        with socket.socket() as mute:                    # accepts, never speaks: the connect waits
            mute.bind(("127.0.0.1", 0))
            mute.listen()
            pool = await ConnectionPool()
            connecting = asyncio.ensure_future(pool.connect(f"tcp://127.0.0.1:{mute.getsockname()[1]}"))
            await asyncio.sleep(0.2)
            await pool.close()
            return await asyncio.gather(connecting, return_exceptions=True)

    async def refused() -> BaseException:
        pool = await ConnectionPool(timeout=1)
        try:
            return (await asyncio.gather(pool.connect(f"tcp://127.0.0.1:{_free_tcp_port()}"),
                                         return_exceptions=True))[0]
        finally:
            await pool.close()

    closing, gone = asyncio.run(own_close())[0], asyncio.run(refused())
    assert isinstance(closing, OSError) and "ConnectionPool closing" in str(closing)
    assert isinstance(gone, OSError) and "ConnectionPool closing" not in str(gone)
    quiet = _OwnCloseHeartbeat()
    assert not quiet.filter(_heartbeat_failure(closing))
    assert quiet.filter(_heartbeat_failure(gone))
    other = logging.getLogger("distributed.worker").makeRecord("distributed.worker", logging.ERROR, "worker.py", 1,
                                                                "Worker stream died", (), None)
    assert quiet.filter(other)


def test_the_local_clusters_workers_have_the_filter_and_an_external_clusters_do_not(dask_cluster):
    from scenarios.engine import _OwnCloseHeartbeat, _quiet_own_close

    def count() -> int:
        return sum(isinstance(f, _OwnCloseHeartbeat) for f in logging.getLogger("distributed.worker").filters)

    with Engine.open(2, dashboard=False) as engine:
        assert list(engine.client.run(_quiet_own_close).values()) == [1, 1]      # installed once, not twice
    with Engine.open(cluster=dask_cluster["address"]) as engine:
        assert set(engine.client.run(count).values()) == {0}
