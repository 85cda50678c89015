"""Saying so while numba compiles: which kernels of a process have no usable cache entry, and a progress line on
stderr while its warm-up compiles them (docs/performance.md, "Cold start").

A fresh clone has no numba cache: the first `sitl-plant`, `offboard --udp` or `offboard demo` compiles every
kernel it runs, tens of seconds on this 2-core machine, and without a word the terminal looks frozen. The
warm-ups (the plant's and the app's, `offboard simulate`, `scenarios sweep`) run inside `compiling(...)`: when
numba starts a real compilation (its "numba:compile" event; a load from the cache fires none) it prints

    compiling the plant's kernels (first run only) 0/31 ...

then a line as kernels finish, and the time at the end. The count is of the kernels of the modules the warm-up
hands it (module objects, so readers and tools see the imports) that have no cache entry for their current source
(numba's own index file: present, of this numba version and of the source's stamp, which for our kernels covers
every kernel file of the project, `jit_cache`: after an edit of a callee's file its callers count as cold too).
With a warm cache it prints nothing. No thread, no I/O but the writes to the given stream.

After a warm-up, `compiling` notes which of those kernels the process really compiled or loaded (a small JSON file
beside numba's cache of the first module): `warm(what, modules)` then tells a parent that does not run the
warm-up itself (`scenarios run`) whether that warm-up would compile, from the kernels it uses, not from every
kernel of the modules: some (the in-process batch forms) are never compiled by a flight and so never cached, and
counting them made `scenarios run` say "compiling" on every run.
"""
from __future__ import annotations

import contextlib
import json
import os
import sys
import time
import zlib
from collections.abc import Iterable, Iterator
from pathlib import Path
from types import ModuleType
from typing import TextIO

from numba.core import event
from numba.core.registry import CPUDispatcher

PROGRESS_PERIOD_S = 3.0     # at most one progress line this often on a pipe (a terminal gets one updated line)


def kernels(modules: Iterable[ModuleType]) -> list[CPUDispatcher]:
    """The numba kernels defined in these (imported) modules that are called as functions of their own (an
    `inline='always'` kernel is compiled into its callers, never on its own)."""
    found: list[CPUDispatcher] = []
    for module in modules:
        for value in vars(module).values():
            if isinstance(value, CPUDispatcher) and value.__module__ == module.__name__ and \
                    value.targetoptions.get("inline", "never") != "always" and value not in found:
                found.append(value)
    return found


def module_of(obj: object) -> ModuleType:
    """The module that defines the class of `obj` (a controller's kernels live beside its class)."""
    return sys.modules[type(obj).__module__]


def is_cached(kernel: CPUDispatcher) -> bool:
    """True when numba's cache holds at least one compiled specialisation of `kernel` for its current source (its
    index file exists, has this numba's version and the source's stamp: the locator's, so for our kernels the
    project stamp of `jit_cache` too), or it is compiled in this process already."""
    if kernel.overloads:
        return True
    cache = getattr(kernel, "_cache", None)
    impl = getattr(cache, "_cache_file", None)
    if impl is None:                              # cache=False: compiled on every run
        return False
    try:
        return bool(impl._load_index())
    except Exception:                             # an unreadable index is a cold one: numba will recompile
        return False


class _Progress(event.Listener):
    """Counts the first compilation of each kernel of `pending` and writes a progress line."""

    def __init__(self, what: str, pending: list[CPUDispatcher], stream: TextIO):
        self.what, self.stream, self.t0 = what, stream, time.monotonic()
        self.pending, self.done = {id(k) for k in pending}, 0
        self.total, self._last_line, self.started = len(pending), 0.0, False
        self.tty = bool(getattr(stream, "isatty", lambda: False)())

    def on_start(self, ev: event.Event) -> None:
        if not self.started:                      # numba fires this for a real compile only, not a cache load
            self.started = True
            self.line()

    def on_end(self, ev: event.Event) -> None:
        key = id(ev.data.get("dispatcher")) if isinstance(ev.data, dict) else None
        if key in self.pending:
            self.pending.discard(key)
            self.done += 1
            self.line()

    def line(self, final: bool = False) -> None:
        now = time.monotonic()
        if final:
            text = f"compiled {self.what} kernels in {now - self.t0:.0f} s (cached for the next run)"
        elif self.tty or now - self._last_line >= PROGRESS_PERIOD_S or self.done == 0:
            text = f"compiling {self.what} kernels (first run only) {self.done}/{self.total} ..."
        else:
            return
        self._last_line = now
        end = "\n" if final or not self.tty else ""
        self.stream.write(("\r\033[K" if self.tty else "") + text + end)
        self.stream.flush()


def _stamp(what: str, modules: tuple[ModuleType, ...]) -> Path:
    """Where `compiling` notes the kernels a warm-up used: numba's cache directory of the first module."""
    env = os.environ.get("NUMBA_CACHE_DIR")
    root = Path(env) if env else Path(modules[0].__file__).parent / "__pycache__"
    slug = "".join(c if c.isalnum() else "_" for c in what).strip("_")
    names = " ".join(m.__name__ for m in modules)
    return root / f"warm-up-{slug}-{zlib.crc32(names.encode()):08x}.json"


def _note_used(what: str, modules: tuple[ModuleType, ...]) -> None:
    used = [f"{k.__module__}:{k.__qualname__}" for k in kernels(modules) if k.overloads]
    try:
        path = _stamp(what, modules)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(json.dumps(used))
        os.replace(tmp, path)
    except OSError:              # a read-only checkout: `warm` then says "unknown" and the parent says it may compile
        pass


def warm(what: str, modules: Iterable[ModuleType]) -> bool | None:
    """Would the warm-up `compiling(what, modules)` load every kernel it uses from numba's cache? None when no
    warm-up of it has run here yet (nothing is known: treat as cold)."""
    modules = tuple(modules)
    try:
        used = set(json.loads(_stamp(what, modules).read_text()))
    except (OSError, ValueError):
        return None
    return all(is_cached(k) for k in kernels(modules) if f"{k.__module__}:{k.__qualname__}" in used)


@contextlib.contextmanager
def compiling(what: str, modules: Iterable[ModuleType], stream: TextIO | None = None) -> Iterator[int]:
    """Around a warm-up: once numba compiles, say so on `stream` (stderr), with the kernels of `modules` that were
    not cached as the count; silent when nothing compiles. Yields the number of those kernels."""
    out = sys.stderr if stream is None else stream
    modules = tuple(modules)
    cold = [k for k in kernels(modules) if not is_cached(k)]
    if not cold:
        yield 0
        _note_used(what, modules)
        return
    progress = _Progress(what, cold, out)
    with event.install_listener("numba:compile", progress):
        yield len(cold)
    if progress.started:
        progress.line(final=True)
    _note_used(what, modules)
