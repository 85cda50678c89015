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
