"""numba's cache invalidated across files: a kernel of ours is cached under a stamp of every kernel file of the
project, not of its own file only (docs/performance.md, "Cold start").

numba stamps a kernel's cache entry with its own source file (numba/core/caching.py,
`_SourceFileBackedLocatorMixin.get_source_stamp`), but a kernel that calls a kernel of another file has the
callee compiled into it: after an edit of only the callee, a warm cache ran the old callee (the fused loop flew
without the eta2 dead-zone just added to `controllers/amrise.py`). Importing this module puts locators in front
of numba's list (`CacheImpl._locator_classes`) that place entries where numba's would (NUMBA_CACHE_DIR, the
in-tree __pycache__, the user-wide directory) for the source files of a project (`PROJECTS`: ours is
sitl_plant/, offboard/ and scenarios/), and stamp them with the file's own stamp and the project's: a SHA-256 of
every file of the project that defines a kernel (`kernel_files`), computed once per process (~5 ms). Files
elsewhere (numba's own, other libraries, the tests') are left to numba's locators (`from_function` -> None).

The project stamp is in the entry's file names too (`amrise.amrise_kernel-120.3f9a0c1d2e4b.py311.nbi`), not only
in the index: numba writes an index before its data file, and two processes with different views (one started
before an edit, one after) that compiled at once under the same names could leave one view's index over the
other's code. With the names apart they share no file; at worst both compile. A process's first save into a
cache directory deletes the entries of other project stamps there (a still running process of that view finds
its entry gone and compiles), so edits do not pile up old entries.

The locator is chosen when `@njit(cache=True)` decorates, so every module of ours that defines kernels takes
`njit` from here (`from sitl_plant.vehicle.jit_cache import njit`, numba's own, re-exported), which installs the
locators first (tests/test_jit_cache.py checks every kernel). Not covered: numba's own and other libraries'
kernels (a numba upgrade changes numba's version, which numba checks), and NUMBA_CACHE_LOCATOR_CLASSES, which
replaces numba's list and so ours.
"""
from __future__ import annotations

import contextlib
import functools
import hashlib
import os
import re

from numba import njit
from numba.core import caching

__all__ = ["PROJECTS", "add_project", "kernel_files", "njit", "project_of", "project_stamp"]

# A file that defines a kernel has "jit" (it imports njit from here) and one of the markers (decorator or call); a
# mention in a docstring only adds that file to the stamp. Looking for "jit" first halves the check (1.2 MB).
KERNEL_MARKERS = (b"njit", b"@jit", b"@numba.", b"vectorize", b"@cfunc", b"@stencil")
TAG_CHARS = 12              # hex digits of the project stamp in an entry's file name (48 bits)

_TOP = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
# Groups of directories hashed together: a kernel of one may call a kernel of any other of its group.
PROJECTS: list[tuple[str, ...]] = [tuple(os.path.join(_TOP, name) for name in ("sitl_plant", "offboard", "scenarios"))]

# A tagged entry of a cache directory: "<name>-<line>.<tag>.py<version><abiflags>.nbi" or ".<n>.nbc".
_TAGGED = re.compile(rf"-\d+\.([0-9a-f]{{{TAG_CHARS}}})\.py\d+[a-z]*\.(?:nbi|\d+\.nbc)$")
_PRUNED: set[str] = set()   # cache directories this process has pruned


def add_project(*dirs: str | os.PathLike) -> tuple[str, ...]:
    """One more group of source directories whose kernels get a project stamp (a test's package); before its
    kernels are decorated."""
    project = tuple(os.path.abspath(d) for d in dirs)
    if project not in PROJECTS:
        PROJECTS.append(project)
    return project


def project_of(py_file: str) -> tuple[str, ...] | None:
    """The project whose directories hold `py_file`, None when none does."""
    path = os.path.abspath(py_file)
    for project in PROJECTS:
        if any(path.startswith(d + os.sep) for d in project):
            return project
    return None


def _py_files(root: str):
    try:
        with os.scandir(root) as it:
            entries = sorted(it, key=lambda e: e.name)
    except OSError:                         # a directory of the group that is not there (scenarios/ not installed)
        return
    for entry in entries:
        if entry.is_dir(follow_symlinks=False):
            if entry.name != "__pycache__" and not entry.name.startswith("."):
                yield from _py_files(entry.path)
        elif entry.name.endswith(".py"):
            yield entry.path


def kernel_files(project: tuple[str, ...]) -> dict[str, bytes]:
    """Every .py file of `project` that may define a kernel: path -> source."""
    found = {}
    for root in project:
        for path in _py_files(root):
            with open(path, "rb") as f:
                data = f.read()
            if b"jit" in data and any(marker in data for marker in KERNEL_MARKERS):
                found[path] = data
    return found


@functools.cache
def project_stamp(project: tuple[str, ...]) -> str:
    """SHA-256 (hex) of the kernel files of `project`, names and contents; once per process and project, so a
    process keeps one view of the sources however long it runs."""
    digest = hashlib.sha256()
    top = os.path.dirname(project[0])
    for path, data in kernel_files(project).items():
        digest.update(os.path.relpath(path, top).encode() + b"\0" + hashlib.sha256(data).digest())
    return digest.hexdigest()


def _prune_once(cache_path: str, tag: str) -> None:
    """Delete the entries of other project stamps in `cache_path`, once per process (only complete .nbi / .nbc
    files: numba's temporary files are left to numba's os.replace)."""
    if cache_path in _PRUNED:
        return
    _PRUNED.add(cache_path)
    try:
        names = os.listdir(cache_path)
    except OSError:
        return
    for name in names:
        match = _TAGGED.search(name)
        if match and match.group(1) != tag:
            with contextlib.suppress(OSError):    # another process pruned it first
                os.unlink(os.path.join(cache_path, name))


class _ProjectStamped:
    """In front of one of numba's source-file locators: for a file of a project the same directory, with the
    project stamp added to the source stamp and to the file names; for any other file None (numba's turn)."""

    _project: tuple[str, ...] = ()
    _decorated = False          # from_function returned: ensure_cache_path is now called before a save

    @classmethod
    def from_function(cls, py_func, py_file):
        project = project_of(py_file)
        if project is None:
            return None
        locator = super().from_function(py_func, py_file)
        if locator is not None:
            locator._project, locator._decorated = project, True
        return locator

    def get_source_stamp(self):
        return super().get_source_stamp(), project_stamp(self._project)

    def get_disambiguator(self):
        return f"{super().get_disambiguator()}.{project_stamp(self._project)[:TAG_CHARS]}"

    def ensure_cache_path(self):
        super().ensure_cache_path()
        if self._decorated:       # numba is about to save an entry (caching.Cache._save_overload)
            _prune_once(self.get_cache_path(), project_stamp(self._project)[:TAG_CHARS])


class ProjectUserProvidedLocator(_ProjectStamped, caching.UserProvidedCacheLocator):
    """NUMBA_CACHE_DIR, with the project stamp."""


class ProjectInTreeLocator(_ProjectStamped, caching.InTreeCacheLocator):
    """The source directory's __pycache__, with the project stamp."""


class ProjectUserWideLocator(_ProjectStamped, caching.UserWideCacheLocator):
    """The user's cache directory (a read-only install), with the project stamp."""


LOCATORS = (ProjectUserProvidedLocator, ProjectInTreeLocator, ProjectUserWideLocator)   # numba's order


def install() -> None:
    """Put `LOCATORS` in front of numba's locator list, once (importing this module does it). The list is shared by
    every CacheImpl subclass: njit, vectorize and cfunc caches."""
    classes = caching.CacheImpl._locator_classes
    if not any(getattr(c, "__module__", None) == __name__ for c in classes):
        classes[0:0] = LOCATORS


install()
