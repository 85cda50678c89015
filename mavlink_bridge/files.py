"""Reading a file the user named, bounded: the one way every loader of the project reads its input.

Only regular files are read. A FIFO would block the reader forever, /dev/zero would be read until memory runs out
(issue 17: 1.5 GB in 2-5 s), a directory cannot be read: each is refused with one line naming the path and what it
is, before anything is read from it (the FIFO is opened non-blocking, and only to check it has not been swapped in
after the first look). A regular file is read up to `max_bytes`; a longer one is refused.
It lives in mavlink_bridge, the package nothing of ours sits below, so that the signing key loader can use it too.
"""
from __future__ import annotations

import os
import stat
import tempfile
from pathlib import Path

_KINDS = ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"),
          (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"))


class InputFileError(ValueError):
    """A file that cannot be read as input; the message is one line naming the file and the problem."""


def _not_regular(path: Path, what: str, mode: int) -> InputFileError | None:
    if stat.S_ISREG(mode):
        return None
    kind = next((name for test, name in _KINDS if test(mode)), "something else")
    return InputFileError(f"{path}: {_subject(what)} {kind}, not a regular file")


def _subject(what: str) -> str:
    return f"{what} is" if what else "this is"


def read_input(path: str | os.PathLike, max_bytes: int, what: str = "") -> bytes:
    """The bytes of regular file `path`, at most `max_bytes` of them; InputFileError otherwise. `what` names the
    file in messages ("signing key": "KEY: cannot read signing key: ...")."""
    path = Path(path)
    try:
        refusal = _not_regular(path, what, os.stat(path).st_mode)   # never open a device or a FIFO for real
        if refusal is not None:
            raise refusal
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY | os.O_CLOEXEC)
    except OSError as exc:
        raise InputFileError(f"{path}: cannot read{' ' + what if what else ''}: {exc.strerror or exc}") from None
    try:
        st = os.fstat(fd)
        refusal = _not_regular(path, what, st.st_mode)              # swapped between stat() and open()
        if refusal is not None:
            raise refusal
        if st.st_size > max_bytes:
            raise _too_large(path, what, max_bytes)
        chunks, size = [], 0
        while size <= max_bytes:                                    # a file growing while we read stops here too
            chunk = os.read(fd, max_bytes + 1 - size)
            if not chunk:
                break
            chunks.append(chunk)
            size += len(chunk)
    except OSError as exc:
        raise InputFileError(f"{path}: cannot read{' ' + what if what else ''}: {exc.strerror or exc}") from None
    finally:
        os.close(fd)
    if size > max_bytes:
        raise _too_large(path, what, max_bytes)
    return b"".join(chunks)


def _too_large(path: Path, what: str, max_bytes: int) -> InputFileError:
    return InputFileError(f"{path}: {_subject(what)} larger than {max_bytes:,} bytes")


# --- writing --------------------------------------------------------------------------------------------------------
# Issue 28: run as root, `scenarios sweep --png /dev/full` replaced the device node with a PNG, because a write
# through a temporary file and os.replace renames over whatever the path names. So every writer of the project
# goes through `check_output` (before a run starts: a bad path is one line at once, not a traceback after an hour)
# and `write_replacing` (at the end: checked again just before the rename, which replaces only a regular file).


class OutputFileError(ValueError):
    """An output path that must not be written; the message is one line naming the path (and flag) and why."""


def _output_refusal(path: Path, what: str, overwrite: bool, parents: bool = False) -> str | None:
    """Why `path` must not be (re)placed by a file of ours, or None: absent, or a regular file (`overwrite`)."""
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        st = None
    except OSError as exc:
        return f"cannot look at it: {exc.strerror or exc}"
    if st is not None:
        if stat.S_ISLNK(st.st_mode):
            try:
                target = os.readlink(path)
            except OSError:
                target = "?"
            return f"is a symbolic link (to {target}), not a regular file: not replaced; name the file itself"
        if not stat.S_ISREG(st.st_mode):
            kind = next((name for test, name in _KINDS if test(st.st_mode)), "something else")
            return f"is {kind}, not a regular file (only a regular file is replaced)"
        if not overwrite:
            return "exists (not overwritten)"
    parent = path.parent
    while parents and not os.path.lexists(parent) and parent != parent.parent:
        parent = parent.parent                  # the folders a writer will make: the first one there must do
    try:
        pst = os.stat(parent)
    except OSError:
        pst = None
    if pst is None or not stat.S_ISDIR(pst.st_mode) or not os.access(parent, os.W_OK | os.X_OK):
        return f"directory {parent} does not exist or is not writable"
    return None


def check_output(path: str | os.PathLike, what: str = "", *, overwrite: bool = True, parents: bool = False) -> Path:
    """`path` if a file of ours may be written there: absent (in a writable folder) or a regular file we may
    replace (`overwrite`); OutputFileError with one line otherwise. Devices, FIFOs, sockets, directories and
    symbolic links are refused. `what` names it in the message ("--png", "plant stats"); `parents`: folders that
    do not exist yet will be made (the nearest existing one must be a writable folder)."""
    path = Path(path)
    refusal = _output_refusal(path, what, overwrite, parents)
    if refusal is not None:
        raise OutputFileError(f"{what + ' ' if what else ''}{path}: {refusal}")
    return path


def write_replacing(path: str | os.PathLike, content: str | bytes, what: str = "", *, fsync: bool = True) -> None:
    """Write `content` to `path` completely or not at all: a temporary file beside it, then a rename that replaces
    only what `check_output` allows (checked again just before it). OutputFileError for a refused path, OSError
    (one line with the path) for a failed write; the temporary file never stays behind."""
    path = check_output(path, what)
    named = f"{what + ' ' if what else ''}{path}"
    data = content.encode() if isinstance(content, str) else content
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise OSError(exc.errno, f"{named}: cannot write: {exc.strerror or exc}") from None
    try:
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
                f.flush()
                if fsync:
                    os.fsync(f.fileno())
        except OSError as exc:           # a full disk, a quota: the path named, once
            raise OSError(exc.errno, f"{named}: cannot write: {exc.strerror or exc}") from None
        replace_checked(tmp, path, what)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def replace_checked(tmp: str | os.PathLike, path: str | os.PathLike, what: str = "") -> None:
    """os.replace(tmp, path) after `check_output(path)`: a finished temporary file (ours) takes the place of an
    absent or regular file only. The caller removes `tmp` on an error."""
    check_output(path, what)
    try:
        os.replace(tmp, path)
    except OSError as exc:
        raise OSError(exc.errno, f"{what + ' ' if what else ''}{path}: cannot write: {exc.strerror or exc}") from None
