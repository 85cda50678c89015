"""The one execution layer of every batch command (sweep chunks, MAVLink flights, tuner trials): Dask distributed.

    with Engine.open(jobs=None) as engine:          # a LocalCluster: one worker process per core, 1 thread each
        for index, result in engine.map(fn, tasks):  # results as they complete; Failed(...) for a lost task
            ...

`Engine.open(cluster="tcp://host:8786")` or `Engine.open(scheduler_file="...")` uses an existing cluster;
`Engine.open(jobs=1)` runs every task in this process, in order, with no cluster (debugging, tests). The local
default is just a cluster this command started itself: the same submit / as-completed path as an external one.

Security (issue 28, docs/security.md "Batches"): a Dask client that reaches a scheduler can run any code on every
worker, as the workers' user. So the local cluster talks TLS with certificates made for this run only
(`distributed.Security.temporary()`: a fresh CA, one certificate signed by it, kept in memory and handed to the
workers): a client without that certificate (another user's process on this machine, a stray script) fails the
handshake and runs nothing. Its dashboard is off unless asked (`dashboard=True`) and bound to loopback. An
external cluster's security is its own: `security` (the --tls-* flags, `TlsFiles`) or, without it, what Dask's
configuration says (`distributed.comm.tls.*`, DASK_DISTRIBUTED__COMM__TLS__* variables); a tcp:// address is
unauthenticated and `describe()` says so.

Rules a task function follows (docs/scaling.md): it is a module-level function of an installed module (nothing
from `__main__`: a worker imports it by name), it takes one picklable task and returns a picklable result, and
it is worth shipping (about a second of work or more). A worker that dies under a task has it rerun on another
worker once (`ALLOWED_FAILURES`); a task that kills its worker twice comes back as `Failed`, not retried forever.
"""
from __future__ import annotations

import contextlib
import json
import logging
import os
import re
import socket
import struct
import sys
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

# Worker deaths a task may cause before it is reported failed: 1 = rerun once on another worker. Dask's own
# default (3) would fly a flight that crashes its worker four times.
ALLOWED_FAILURES = 1
CONNECT_TIMEOUT_S = 10.0        # an external scheduler that does not answer within this is a usage error
# The first thing a Dask server sends on a TCP connection is its handshake, framed by an 8-byte length. A server
# of something else (HTTP, ssh, ...) answers with text, which Dask would read as a length of petabytes and try to
# allocate (issue 28): so the first 8 bytes are read here first, and anything above this is "not Dask".
PROBE_MAX_FRAME_BYTES = 64 * 2**20
PROBE_TIMEOUT_S = 5.0
MAX_SCHEDULER_FILE_BYTES = 1 * 2**20     # a scheduler file is a few hundred bytes of JSON
_ADDRESS = re.compile(r"^(tcp|tls)://(\[[0-9a-fA-F:.]+\]|[A-Za-z0-9_.-]+):(\d{1,5})$")
# Environment of local worker processes: one numba / BLAS thread each, since one worker runs per core.
WORKER_ENV = {"NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


class EngineError(Exception):
    """The cluster cannot be used (unreachable address, unreadable scheduler file): one line, exit status 2."""


@dataclass(frozen=True)
class TlsFiles:
    """The certificate files for an external TLS cluster (PEM): its CA, our client certificate and key."""

    ca_file: Path
    cert: Path
    key: Path | None = None


def cluster_address(text: str, what: str = "--cluster") -> tuple[str, str, int]:
    """'tcp://HOST:PORT' or 'tls://HOST:PORT' -> (scheme, host, port); EngineError (one line) otherwise."""
    m = _ADDRESS.match(text.strip()) if isinstance(text, str) and len(text) <= 300 else None
    said = what if isinstance(text, str) and text in what else f"{what} {str(text)[:80]!r}"
    if m is None:
        raise EngineError(f"{said}: expected tcp://HOST:PORT or tls://HOST:PORT")
    port = int(m.group(3))
    if not 1 <= port <= 65535:
        raise EngineError(f"{said}: port {port} is out of range 1-65535")
    return m.group(1), m.group(2).strip("[]"), port


def read_scheduler_file(path: Path | str) -> str:
    """The scheduler address in a Dask scheduler file (JSON with "address"), checked; EngineError otherwise."""
    what = f"--scheduler-file {path}"
    try:
        st = os.stat(path)
        if not os.path.isfile(path):
            raise EngineError(f"{what}: not a regular file")
        if st.st_size > MAX_SCHEDULER_FILE_BYTES:
            raise EngineError(f"{what}: {st.st_size} bytes, a scheduler file has at most {MAX_SCHEDULER_FILE_BYTES}")
        with open(path, "rb") as f:
            data = f.read(MAX_SCHEDULER_FILE_BYTES + 1)
    except FileNotFoundError:
        raise EngineError(f"{what}: no such file") from None
    except OSError as exc:
        raise EngineError(f"{what}: cannot read it: {exc.strerror or exc}") from None
    try:
        info = json.loads(data)
    except (ValueError, RecursionError) as exc:
        raise EngineError(f"{what}: not JSON ({str(exc).splitlines()[0][:80]})") from None
    address = info.get("address") if isinstance(info, dict) else None
    if not isinstance(address, str):
        raise EngineError(f"{what}: no \"address\" string in it (is it a Dask scheduler file?)")
    cluster_address(address, f"{what}: address")
    return address


def probe_scheduler(address: str, what: str, timeout_s: float = PROBE_TIMEOUT_S) -> None:
    """For tcp://: connect and read the server's first 8 bytes, which a Dask server sends at once (its handshake's
    frame length); EngineError unless they look like Dask. tls:// is left to the TLS handshake."""
    scheme, host, port = cluster_address(address, what)
    if scheme != "tcp":
        return
    try:
        with socket.create_connection((host, port), timeout=timeout_s) as s:
            head = b""
            while len(head) < 8:
                chunk = s.recv(8 - len(head))
                if not chunk:
                    break
                head += chunk
    except TimeoutError:
        raise EngineError(f"{what}: the server at {host}:{port} sent nothing within {timeout_s:g} s: not a Dask "
                          f"scheduler") from None
    except OSError as exc:
        raise EngineError(f"{what}: no Dask scheduler answered ({exc.strerror or exc})") from None
    if len(head) < 8 or not 0 < struct.unpack("<Q", head)[0] <= PROBE_MAX_FRAME_BYTES:
        raise EngineError(f"{what}: the server at {host}:{port} does not speak Dask's protocol (it sent "
                          f"{head[:8]!r})")


@dataclass(frozen=True)
class Failed:
    """A task that did not return: its worker died ALLOWED_FAILURES + 1 times under it, or it was cancelled."""

    reason: str


def default_jobs() -> int:
    """One worker per core this process may run on."""
    return len(os.sched_getaffinity(0))


def _set_allowed_failures(n: int, dask_scheduler=None) -> int:
    """Run on the scheduler (client.run_on_scheduler): the retry bound holds for an external cluster too."""
    dask_scheduler.allowed_failures = n
    return n


class _OwnCloseHeartbeat(logging.Filter):
    """Drops the one record a worker logs when closing itself races its own heartbeat: Worker.close stops the
    heartbeat's periodic callback but not a heartbeat already connecting, then closes its connection pool, which
    cancels that connect with CommClosedError("ConnectionPool closing.") and distributed logs it at ERROR as
    "Failed to communicate with scheduler during heartbeat", with a traceback, into the user's terminal (a
    clean-clone CI run met it once in three; distributed 2026.11). Only that cause is dropped: a scheduler that
    cannot be reached fails otherwise (refused, timed out, closed stream) and is still logged."""

    def filter(self, record: logging.LogRecord) -> bool:
        exc = record.exc_info[1] if record.exc_info else None
        return not (record.getMessage().startswith("Failed to communicate with scheduler during heartbeat")
                    and exc is not None and "ConnectionPool closing" in str(exc))


def _quiet_own_close() -> int:
    """Run on every worker of a LocalCluster this command started (not on someone else's cluster): the filter
    on distributed's worker log, once; returns how many it has (1)."""
    worker_log = logging.getLogger("distributed.worker")
    if not any(isinstance(f, _OwnCloseHeartbeat) for f in worker_log.filters):
        worker_log.addFilter(_OwnCloseHeartbeat())
    return sum(isinstance(f, _OwnCloseHeartbeat) for f in worker_log.filters)


def _one_thread() -> None:
    """Run on every worker: numba's thread pool to one thread (a worker per core already fills the machine).

    A worker spawned from a console script re-imports its __main__ (`scenarios`), and so numba, before the nanny
    sets WORKER_ENV: numba's config then holds the machine's core count while NUMBA_NUM_THREADS says 1, and numba's
    next compile refuses the change ("Cannot set NUMBA_NUM_THREADS to a different value once the threads have been
    launched"): every first run on a cold cache failed its warm-up. So the variable is put back to what numba
    read; set_num_threads(1) still limits the worker to one thread."""
    with contextlib.suppress(ImportError, ValueError):
        import numba
        os.environ["NUMBA_NUM_THREADS"] = str(numba.config.NUMBA_NUM_THREADS)
        numba.set_num_threads(1)


def _check_shippable(fn: Callable) -> None:
    if getattr(fn, "__module__", None) == "__main__":
        raise TypeError(f"engine: {fn.__qualname__} is defined in __main__: a worker cannot import it; "
                        "move it into a module")


class _WarmUp:
    """A worker plugin: `fn()` once on every worker, also on one that joins later (a restarted worker)."""

    def __init__(self, fn: Callable[[], object]) -> None:
        self.fn = fn

    def setup(self, worker) -> None:
        _one_thread()
        self.fn()


DASHBOARD_PROBE_S = 3.0       # the dashboard page must answer within this to be printed


class Engine:
    """Runs tasks on a Dask cluster (or in this process when `client` is None). Use `Engine.open`.
    `note(line)` receives what a batch command should tell its user while tasks run (a lost worker)."""

    def __init__(self, client=None, cluster=None, description: str = "in-process") -> None:
        self.client = client
        self.cluster = cluster                # the LocalCluster this engine started, closed with it
        self.description = description        # "in-process", "local cluster of 2 workers", "cluster tcp://..."
        self.dashboard: str | None = None
        self.authenticated = client is None      # in-process: nobody to authenticate
        self._warmed: set[str] = set()
        self.note: Callable[[str], None] = lambda line: print(f"scenarios: engine: {line}", file=sys.stderr,
                                                              flush=True)

    # --- opening -------------------------------------------------------------------------------------------------
    @classmethod
    @contextlib.contextmanager
    def open(cls, jobs: int | None = None, *, cluster: str | None = None, scheduler_file: Path | str | None = None,
             dashboard: bool = False, in_process: bool | None = None,
             security: TlsFiles | None = None) -> Iterator["Engine"]:
        """The engine for one command: in-process (`in_process`, by default jobs == 1 and no cluster named), an
        existing cluster (`security`: its TLS files; see the module docstring), or a LocalCluster of `jobs` workers
        (default: one per core) with temporary TLS certificates, closed on exit; `dashboard` for the local one."""
        if in_process is None:
            in_process = cluster is None and scheduler_file is None and jobs == 1
        if in_process:
            yield cls()
            return
        import dask
        import distributed
        with dask.config.set({"distributed.scheduler.allowed-failures": ALLOWED_FAILURES}):
            if cluster is not None or scheduler_file is not None:
                client = _connect(cluster, scheduler_file, security)
                address = client.scheduler.address
                tls = address.startswith("tls://")
                engine = cls(client, None, f"cluster {address}" + ("" if tls else " (unauthenticated: tcp)"))
                engine.authenticated = tls
            else:
                dashboard = dashboard and _has_bokeh()
                sec = distributed.Security.temporary()
                local = _local_cluster(jobs or default_jobs(), dashboard, sec)
                client = distributed.Client(local, security=sec)
                engine = cls(client, local, f"local cluster of {len(local.workers)} worker(s) at "
                                            f"{local.scheduler_address} (TLS, this run's certificates)")
                engine.authenticated = True
            try:
                client.run_on_scheduler(_set_allowed_failures, ALLOWED_FAILURES)
                client.run(_one_thread)
                if engine.cluster is not None:
                    client.run(_quiet_own_close)
                engine.dashboard = _dashboard_link(client) if dashboard else None
                yield engine
            finally:
                engine.close()

    def close(self) -> None:
        with contextlib.suppress(Exception):      # closing after a Ctrl-C or a lost scheduler: nothing to keep
            if self.client is not None:
                self.client.close()
            if self.cluster is not None:
                self.cluster.close()

    @property
    def workers(self) -> int:
        """Worker processes now (1 in-process)."""
        if self.client is None:
            return 1
        return max(1, len(self.client.scheduler_info()["workers"]))

    # --- running -------------------------------------------------------------------------------------------------
    def warm(self, fn: Callable[[], object]) -> None:
        """`fn()` once per worker process (numba kernels loaded once per worker, not once per task), including
        workers that join later; once in this process when in-process."""
        _check_shippable(fn)
        key = f"{fn.__module__}.{fn.__qualname__}"
        if key in self._warmed:
            return
        self._warmed.add(key)
        if self.client is None:
            fn()
            return
        from distributed.diagnostics.plugin import WorkerPlugin
        plugin = type("WarmUp", (_WarmUp, WorkerPlugin), {})(fn)
        self.client.register_plugin(plugin, name=f"warm-{key}")

    def check_controllers(self, names: Iterable[str]) -> None:
        """Every worker resolves the controllers `names` that are not shipped (a plugin's module must import on the
        workers too: docs/controllers.md); EngineError, one line naming the first worker that cannot and why.
        In-process there is nothing to ask: this process has resolved them already."""
        from offboard.controllers.registry import SHIPPED
        plugins = sorted({n for n in names if n not in SHIPPED})
        if self.client is None or not plugins:
            return
        for worker, problem in sorted(self.client.run(_resolve_controllers, plugins).items()):
            if problem:
                raise EngineError(f"worker {worker}: {problem}")

    def map(self, fn: Callable, tasks: Iterable, *, key: str | None = None) -> Iterator[tuple[int, object]]:
        """(index into tasks, fn(task)) as each task completes; `Failed` for a task lost to worker deaths.
        In-process: in order. An exception raised by fn itself propagates (a bug, not a lost worker). Leaving
        the loop early (break, Ctrl-C) cancels what has not finished."""
        _check_shippable(fn)
        tasks = list(tasks)
        if self.client is None:
            for i, task in enumerate(tasks):
                yield i, fn(task)
            return
        from distributed import as_completed
        from distributed.scheduler import KilledWorker
        prefix = key or fn.__name__
        futures = [self.client.submit(fn, task, key=f"{prefix}-{i}-{os.urandom(4).hex()}", pure=False)
                   for i, task in enumerate(tasks)]
        index = {f.key: i for i, f in enumerate(futures)}
        seen = self._worker_names()
        try:
            for future in as_completed(futures):
                try:
                    result = future.result()
                except KilledWorker as exc:
                    result = Failed(f"its worker died {ALLOWED_FAILURES + 1} times while running it ({exc})")
                seen = self._report_lost(seen, len(futures) - sum(f.done() for f in futures))
                yield index[future.key], result
        finally:
            self.client.cancel([f for f in futures if not f.done()], force=True)


    def _worker_names(self) -> dict[str, str]:
        """address -> name of the workers the scheduler knows now."""
        with contextlib.suppress(Exception):
            self.client.sync(self.client._update_scheduler_info)     # fresh, not up to its heartbeat period old
        with contextlib.suppress(Exception):
            return {addr: str(w.get("name", addr)) for addr, w in self.client.scheduler_info()["workers"].items()}
        return {}

    def _report_lost(self, seen: dict[str, str], pending: int) -> dict[str, str]:
        """Say which workers left since `seen`: the scheduler hands their tasks to the others (up to
        ALLOWED_FAILURES + 1 deaths per task), which is why a batch goes on; silence hid it."""
        now = self._worker_names()
        for addr in sorted(set(seen) - set(now)):
            self.note(f"worker {seen[addr]} ({addr}) lost; its task is retried on the {len(now)} left "
                      f"({pending} task(s) not done yet)")
        return {**now, **{a: n for a, n in seen.items() if a in now}}


def _resolve_controllers(names: list[str]) -> str:
    """Run on every worker (Engine.check_controllers): '' if each name resolves there, else its one line."""
    from offboard.controllers.registry import ControllerError, controller_info
    for name in names:
        try:
            controller_info(name)
        except ControllerError as exc:
            return str(exc)
    return ""


# --- clusters -----------------------------------------------------------------------------------------------------
def _security(files: TlsFiles | None):
    """distributed.Security for the --tls-* files (checked readable first), or None: Dask's configuration."""
    if files is None:
        return None
    import distributed
    for flag, path in (("--tls-ca-file", files.ca_file), ("--tls-cert", files.cert), ("--tls-key", files.key)):
        if path is not None and not os.path.isfile(path):
            raise EngineError(f"{flag} {path}: no such file")
    return distributed.Security(tls_ca_file=str(files.ca_file), tls_client_cert=str(files.cert),
                                tls_client_key=None if files.key is None else str(files.key),
                                require_encryption=True)


def _connect(address: str | None, scheduler_file: Path | str | None, files: TlsFiles | None = None):
    import distributed
    what = f"--cluster {address}" if address is not None else f"--scheduler-file {scheduler_file}"
    if scheduler_file is not None:
        address = read_scheduler_file(scheduler_file)
    probe_scheduler(address, what)
    security = _security(files)
    if address.startswith("tcp://") and security is not None:
        raise EngineError(f"{what}: the --tls-* files need a tls:// address")
    try:
        kwargs = {} if security is None else {"security": security}
        return distributed.Client(address, timeout=CONNECT_TIMEOUT_S, **kwargs)
    except (OSError, TimeoutError, ValueError, TypeError) as exc:   # TypeError: tls:// without TLS settings
        raise EngineError(f"{what}: no Dask scheduler answered within {CONNECT_TIMEOUT_S:g} s "
                          f"({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else 'no detail'})") from None


def _local_cluster(jobs: int, dashboard: bool, security):
    """A LocalCluster on loopback, TLS with `security` (Security.temporary()): scheduler and dashboard on ports
    the kernel picks (two runs at once do not clash), `jobs` worker processes with one thread each; `dashboard`
    False: no dashboard (the caller checks that bokeh, an optional Dask extra it needs, is there)."""
    import distributed
    # The scheduler serves HTTP (health, metrics) even without a dashboard, on distributed's default port 8787
    # when dashboard_address is None (a second run warns "Port 8787 is already in use"): so always port 0, and
    # the dashboard itself switched off by the scheduler's own flag.
    return distributed.LocalCluster(n_workers=jobs, threads_per_worker=1, processes=True, host="127.0.0.1",
                                    protocol="tls://", security=security, scheduler_port=0,
                                    dashboard_address="127.0.0.1:0",
                                    scheduler_kwargs={"dashboard": dashboard}, silence_logs=logging.ERROR,
                                    env=dict(WORKER_ENV))


def _has_bokeh() -> bool:
    try:
        import bokeh  # noqa: F401
    except ImportError:
        return False
    return True


def _dashboard_link(client) -> str | None:
    """The dashboard's address when one answers there. A scheduler started without a dashboard (`dask scheduler
    --no-dashboard`, or ours with --no-dashboard) still runs its HTTP server under the service name "dashboard"
    (health and metrics routes), so the name alone gave an address that answers 404: ask the page itself."""
    import urllib.request
    with contextlib.suppress(Exception):
        if "dashboard" not in client.scheduler_info().get("services", {}):
            return None
        link = client.dashboard_link
        with urllib.request.urlopen(link, timeout=DASHBOARD_PROBE_S) as page:
            return link if page.status == 200 else None
    return None
