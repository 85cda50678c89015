"""numba's cache invalidated across files (`sitl_plant.vehicle.jit_cache`, docs/performance.md "Cold start").

A tiny package of two files in a tmp dir, `caller.py`'s cached kernel calling `callee.py`'s; real child
interpreters call it with a cache directory of the test's, then only the callee's constant is edited:
- with the project stamp the next run flies the new callee, compiles once (`jit.is_cached` says cold first),
  and a run after that loads everything from the cache; the old view's entries are gone, numba's and foreign
  files are left alone; a process of the old view still running costs a recompile, never a stale kernel;
- with numba alone (the control) the edit is not seen: the bug, so the fixture does reproduce it;
- every cached kernel of ours has the project's locator, and takes `njit` from `jit_cache`.
"""
from __future__ import annotations

import importlib
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from numba.core import caching
from numba.core.registry import CPUDispatcher

from sitl_plant.vehicle import jit_cache

ROOT = Path(__file__).resolve().parents[1]
TIMEOUT_S = 120

CALLEE = """{njit_import}

SCALE = {scale}


@njit(cache=True)
def scale(x):
    return SCALE * x
"""
CALLER = """{njit_import}

from twofiles.callee import scale


@njit(cache=True)
def twice_scaled(x):
    return scale(x) + scale(x)
"""
FIX, NUMBA_ALONE = "from sitl_plant.vehicle.jit_cache import njit", "from numba import njit"

# argv: the package's directory, "fix" or "numba", "wait" to read a line of stdin before the call.
CHILD = """
import json, sys
from numba.core import event
from sitl_plant.vehicle import jit
if sys.argv[2] == "fix":
    from sitl_plant.vehicle import jit_cache
    jit_cache.add_project(sys.argv[1])
from twofiles import caller
if sys.argv[3] == "wait":
    print("ready", flush=True)
    sys.stdin.readline()
cached = jit.is_cached(caller.twice_scaled)
with event.install_recorder("numba:compile") as rec:
    y = caller.twice_scaled(1.0)
compiled = sorted({ev.data["dispatcher"].py_func.__name__ for _, ev in rec.buffer if ev.is_start})
print(json.dumps({"y": y, "cached": cached, "compiled": compiled}), flush=True)
"""


class TwoFiles:
    """The package on disk, and its child processes with one cache: NUMBA_CACHE_DIR or the in-tree __pycache__."""

    def __init__(self, tmp: Path, mode: str, cache: str):
        self.src, self.mode = tmp / "src", mode
        self.pkg = self.src / "twofiles"
        self.pkg.mkdir(parents=True)
        njit_import = FIX if mode == "fix" else NUMBA_ALONE
        (self.pkg / "__init__.py").write_text("")
        (self.pkg / "caller.py").write_text(CALLER.format(njit_import=njit_import))
        self.set_scale(2.0)
        self.cache_dir = tmp / "numba-cache" if cache == "NUMBA_CACHE_DIR" else self.pkg / "__pycache__"
        # No .pyc: Python checks a .pyc by the source's mtime in whole seconds and its size, and an edit within the
        # second of an import, to the same size, would run the old bytecode (Python's staleness, not numba's).
        self.env = {"PATH": "/usr/bin:/bin", "PYTHONPATH": f"{ROOT}{os.pathsep}{self.src}",
                    "PYTHONDONTWRITEBYTECODE": "1"}
        if cache == "NUMBA_CACHE_DIR":
            self.env["NUMBA_CACHE_DIR"] = str(self.cache_dir)

    def set_scale(self, value: float) -> None:
        njit_import = FIX if self.mode == "fix" else NUMBA_ALONE
        (self.pkg / "callee.py").write_text(CALLEE.format(njit_import=njit_import, scale=value))

    def args(self, wait: bool = False) -> list[str]:
        return [sys.executable, "-c", CHILD, str(self.pkg), self.mode, "wait" if wait else "go"]

    def run(self) -> dict:
        res = subprocess.run(self.args(), check=False, cwd=self.src, env=self.env, capture_output=True, text=True,
                             timeout=TIMEOUT_S)
        assert res.returncode == 0, res.stderr
        return json.loads(res.stdout.splitlines()[-1])

    def start_waiting(self) -> subprocess.Popen:
        child = subprocess.Popen(self.args(wait=True), cwd=self.src, env=self.env, stdin=subprocess.PIPE,
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        assert child.stdout.readline().strip() == "ready", child.communicate(timeout=TIMEOUT_S)[1]
        return child

    def tags(self) -> set[str]:
        """The project stamps in the names of the cache's index files."""
        names = [p.name for p in self.cache_dir.rglob("*.nbi")]
        return {m.group(1) for m in map(jit_cache._TAGGED.search, names) if m}


def finish(child: subprocess.Popen) -> dict:
    out, err = child.communicate("go\n", timeout=TIMEOUT_S)
    assert child.returncode == 0, err
    return json.loads(out.splitlines()[-1])


@pytest.mark.parametrize("cache", ["NUMBA_CACHE_DIR", "__pycache__"])
def test_an_edit_of_only_the_callee_reaches_the_cached_caller(tmp_path, cache):
    pkg = TwoFiles(tmp_path, "fix", cache)
    assert pkg.run() == {"y": 4.0, "cached": False, "compiled": ["scale", "twice_scaled"]}
    assert pkg.run() == {"y": 4.0, "cached": True, "compiled": []}          # warm: loaded, nothing compiled
    old = pkg.tags()
    index = next(pkg.cache_dir.rglob("*.nbi"))
    foreign = [index.with_name("other.f-1.py311.nbi"),              # numba's own naming: not ours to delete
               index.with_name(index.name + ".tmp.0123abcd")]       # numba's file being written (os.replace next)
    for path in foreign:
        path.write_bytes(b"")

    pkg.set_scale(3.0)                                                      # only the callee's file changes
    assert pkg.run() == {"y": 6.0, "cached": False, "compiled": ["scale", "twice_scaled"]}
    assert pkg.run() == {"y": 6.0, "cached": True, "compiled": []}
    new = pkg.tags()
    assert len(old) == len(new) == 1 and new != old         # the old view's entries were pruned on the first save
    assert all(path.exists() for path in foreign)


def test_numba_alone_flies_the_old_callee_after_the_edit(tmp_path):
    # The control: without the project stamp the caller's entry is still "fresh" (its own file did not change).
    pkg = TwoFiles(tmp_path, "numba", "NUMBA_CACHE_DIR")
    assert pkg.run()["y"] == 4.0
    pkg.set_scale(3.0)
    assert pkg.run() == {"y": 4.0, "cached": True, "compiled": []}


def test_a_process_of_the_older_view_costs_a_recompile_not_a_stale_kernel(tmp_path):
    # Old imports its modules, the edit lands, new compiles and saves, then old compiles (its view: the old
    # callee) and saves under its own stamp, pruning new's entries. The next process compiles the new callee again.
    pkg = TwoFiles(tmp_path, "fix", "NUMBA_CACHE_DIR")
    old = pkg.start_waiting()
    try:
        pkg.set_scale(3.0)
        assert pkg.run() == {"y": 6.0, "cached": False, "compiled": ["scale", "twice_scaled"]}
    finally:
        assert finish(old) == {"y": 4.0, "cached": False, "compiled": ["scale", "twice_scaled"]}
    assert pkg.run() == {"y": 6.0, "cached": False, "compiled": ["scale", "twice_scaled"]}
    assert pkg.run() == {"y": 6.0, "cached": True, "compiled": []}


KERNEL_DECORATOR = re.compile(r"^[ \t]*@(numba\.)?(n?jit|vectorize|guvectorize|cfunc|stencil)\b", re.MULTILINE)


def _our_kernel_modules() -> list[str]:
    """The modules of our packages with a numba decorator, found apart from `jit_cache.kernel_files`."""
    paths = [p for name in ("sitl_plant", "offboard", "scenarios") for p in sorted((ROOT / name).rglob("*.py"))]
    return [".".join(p.relative_to(ROOT).with_suffix("").parts) for p in paths
            if KERNEL_DECORATOR.search(p.read_text())]


@pytest.mark.parametrize("module", _our_kernel_modules())
def test_every_cached_kernel_of_ours_carries_the_project_stamp(module):
    path = ROOT / (module.replace(".", "/") + ".py")
    assert str(path) in jit_cache.kernel_files(jit_cache.PROJECTS[0])     # in the project stamp
    source = path.read_text()
    assert "from sitl_plant.vehicle.jit_cache import njit" in source      # the locators before its first kernel
    assert not re.search(r"^\s*(from numba import .*\bn?jit\b|import numba\b)", source, re.MULTILINE)
    cached = [k for k in vars(importlib.import_module(module)).values() if isinstance(k, CPUDispatcher) and
              k.__module__ == module and not isinstance(k._cache, caching.NullCache)]
    assert cached
    for kernel in cached:
        locator = kernel._cache._impl.locator
        assert isinstance(locator, jit_cache._ProjectStamped), kernel
        assert locator.get_source_stamp()[1] == jit_cache.project_stamp(jit_cache.PROJECTS[0])


def test_files_outside_the_projects_are_left_to_numba():
    def f():
        pass

    assert jit_cache.project_of(caching.__file__) is None and jit_cache.project_of(__file__) is None
    assert all(cls.from_function(f, caching.__file__) is None for cls in jit_cache.LOCATORS)
    jit_cache.install()                                                     # a second install adds nothing
    classes = caching.CacheImpl._locator_classes
    assert classes[:3] == list(jit_cache.LOCATORS)
    assert caching.UserProvidedCacheLocator in classes[3:] and caching.InTreeCacheLocator in classes[3:]
