"""The `sitl-plant` process around its server: the event loop (select(), for the real-time clock's resolution),
real-time priority and CPU pinning, the signals that stop it, and the --stats file written at the end.
"""
from __future__ import annotations

import asyncio
import errno
import json
import os
import selectors
import signal

from mavlink_bridge.files import OutputFileError, write_replacing
from sitl_plant.config import PlantConfig
from sitl_plant.core import PlantHook
from sitl_plant.server import PlantServer


def run_process(config: PlantConfig, *, hooks: tuple[PlantHook, ...] = (), banner=None,
                stats_path: str | None = None, exit_when_orphaned_s: float | None = None) -> str | None:
    """`run` on an event loop whose selector is select(): its timeout has microsecond resolution where epoll
    rounds up to whole milliseconds, which would put up to 1 ms of jitter on every real-time tick (with two or
    three sockets select() costs nothing)."""
    with asyncio.Runner(loop_factory=lambda: asyncio.SelectorEventLoop(selectors.SelectSelector())) as runner:
        return runner.run(run(config, hooks=hooks, banner=banner, stats_path=stats_path,
                              exit_when_orphaned_s=exit_when_orphaned_s))


async def run(config: PlantConfig, *, hooks: tuple[PlantHook, ...] = (), banner=None,
              stats_path: str | None = None, exit_when_orphaned_s: float | None = None) -> str | None:
    """The whole process: open, banner, serve until SIGINT/SIGTERM/SIGHUP (or orphaned), close, write the
    statistics file. The orphan watch's reason when it ended it, else None."""
    if config.rt_priority is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(config.rt_priority))
        except PermissionError:
            raise PermissionError(f"--rt-priority {config.rt_priority}: SCHED_FIFO not permitted "
                                  f"(needs CAP_SYS_NICE or an rtprio limit)") from None
    server = PlantServer(config, hooks)
    await server.open()
    if config.cpu is not None:     # after the warm-up: a cold cache compiles on every CPU (docs/performance.md)
        os.sched_setaffinity(0, {config.cpu})
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        loop.add_signal_handler(sig, stop.set)
    if banner is not None:
        server.say = banner
        banner(server.banner())
    try:
        await server.serve(stop, exit_when_orphaned_s)
    finally:
        server.close()
        if stats_path:
            write_stats(stats_path, server.stats_dict())
    return server.orphaned


def write_stats(path: str, stats: dict) -> None:
    """The --stats file, written next to its place and renamed over it, so that a reader never sees half of it
    and an existing file is replaced only by a complete one, and only a regular file (mavlink_bridge.files: a
    device node or a symbolic link put there since the start is refused); OSError names the path."""
    try:
        write_replacing(path, json.dumps(stats, indent=1), "--stats", fsync=False)
    except OutputFileError as exc:
        raise OSError(errno.EEXIST, str(exc)) from None
