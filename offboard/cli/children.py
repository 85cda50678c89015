"""Child processes that never outlive their parent (issue 17): `spawn` and `spawn_async` start a command whose
kernel-side parent-death signal is set (Linux `prctl(PR_SET_PDEATHSIG)`), so a parent that is SIGKILLed, or
crashes, takes its children with it; a plant left flying its real-time loop with nobody to stop it was found
37 minutes after its runner died (docs/offboard-app.md, "Child processes").

The signal is SIGTERM by default: an `sitl-plant` stops on it as on Ctrl-C, closing its sockets and its recording.
PR_SET_PDEATHSIG fires when the thread that forked the child ends, so spawn from the main thread (asyncio's
subprocesses are forked in the event loop's thread). Elsewhere than Linux the children are started as before.
"""
from __future__ import annotations

import asyncio
import ctypes
import os
import signal
import subprocess
import sys
from collections.abc import Callable, Sequence

PR_SET_PDEATHSIG = 1          # <linux/prctl.h>


def _die_with(parent_pid: int, sig: int) -> Callable[[], None]:
    """The child's pre-exec step: ask the kernel for `sig` when the parent dies, and exit if it already has (it
    died between the fork and this call, so no signal will come)."""
    libc = ctypes.CDLL(None, use_errno=True)

    def preexec() -> None:
        if libc.prctl(PR_SET_PDEATHSIG, sig, 0, 0, 0) != 0:
            os._exit(127)
        if os.getppid() != parent_pid:
            os._exit(127)
    return preexec


def _options(kwargs: dict, sig: int) -> dict:
    if sys.platform.startswith("linux"):
        if "preexec_fn" in kwargs:
            raise TypeError("spawn sets preexec_fn itself")
        kwargs["preexec_fn"] = _die_with(os.getpid(), sig)
    return kwargs


def spawn(argv: Sequence[str], *, death_signal: int = signal.SIGTERM, **popen_kwargs) -> subprocess.Popen:
    """`subprocess.Popen(argv, **popen_kwargs)` whose child gets `death_signal` when this process dies."""
    return subprocess.Popen(list(argv), **_options(popen_kwargs, death_signal))


async def spawn_async(argv: Sequence[str], *, death_signal: int = signal.SIGTERM,
                      **kwargs) -> asyncio.subprocess.Process:
    """`asyncio.create_subprocess_exec(*argv, **kwargs)` whose child gets `death_signal` when this process dies."""
    return await asyncio.create_subprocess_exec(*argv, **_options(kwargs, death_signal))
