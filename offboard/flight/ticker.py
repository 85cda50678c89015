"""A fixed-rate schedule for asyncio: slot k at t0 + k * period on CLOCK_MONOTONIC (`time.monotonic`), no drift.

asyncio's own timers wake up to a millisecond late: the selector rounds its timeout up to whole milliseconds
(epoll_wait takes ms), which alone is a quarter of a 4 ms period. On Linux the schedule is therefore a periodic
timerfd (timerfd_create(2), CLOCK_MONOTONIC, absolute start) that the event loop watches like a socket: the kernel's
high-resolution timer makes the fd readable at each slot (within the timer slack, 50 us by default), and a read
returns how many slots have expired since the last one, which is exactly the deadline-miss count. Where timerfd is
not available (Python 3.11 has no os.timerfd_create; other systems) it falls back to `asyncio.sleep` until the next
slot, with the millisecond rounding.
"""
from __future__ import annotations

import asyncio
import ctypes
import os
import time

_CLOCK_MONOTONIC = 1
_TFD_NONBLOCK, _TFD_CLOEXEC, _TFD_TIMER_ABSTIME = 0o4000, 0o2000000, 1


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


class _Itimerspec(ctypes.Structure):
    _fields_ = [("it_interval", _Timespec), ("it_value", _Timespec)]


def _timespec(seconds: float) -> _Timespec:
    ns = round(seconds * 1e9)
    return _Timespec(ns // 1_000_000_000, ns % 1_000_000_000)


class Ticker:
    """`await wait()` returns at the next slot with the number of slots that expired (1, or more after a miss)."""

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self.t0 = time.monotonic()
        self.k = 0                              # index of the last slot returned
        self._fd = self._timerfd()
        self._ready: asyncio.Future | None = None

    def _timerfd(self) -> int | None:
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            fd = libc.timerfd_create(_CLOCK_MONOTONIC, _TFD_NONBLOCK | _TFD_CLOEXEC)
        except (OSError, AttributeError):
            return None
        if fd < 0:
            return None
        spec = _Itimerspec(_timespec(self.period_s), _timespec(self.t0 + self.period_s))
        if libc.timerfd_settime(fd, _TFD_TIMER_ABSTIME, ctypes.byref(spec), None) != 0:
            os.close(fd)
            return None
        asyncio.get_running_loop().add_reader(fd, self._readable)
        return fd

    def _readable(self) -> None:
        if self._ready is not None and not self._ready.done():
            self._ready.set_result(None)

    def slot_time(self, k: int) -> float:
        return self.t0 + k * self.period_s

    async def wait(self) -> int:
        if self._fd is None:
            return await self._sleep()
        while True:
            try:
                expired = int.from_bytes(os.read(self._fd, 8), "little")
                self.k += expired
                return expired
            except BlockingIOError:
                self._ready = asyncio.get_running_loop().create_future()
                await self._ready

    async def _sleep(self) -> int:
        delay = self.slot_time(self.k + 1) - time.monotonic()
        if delay > 0:
            await asyncio.sleep(delay)
        due = int((time.monotonic() - self.t0) // self.period_s)
        expired = max(due - self.k, 1)
        self.k += expired
        return expired

    def close(self) -> None:
        if self._fd is not None:
            asyncio.get_running_loop().remove_reader(self._fd)
            os.close(self._fd)
            self._fd = None
