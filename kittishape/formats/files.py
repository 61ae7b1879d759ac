"""Opening input files safely: regular files only, and a size check before anything is allocated.

A FIFO named like a scan (``000005.bin``) would block its reader forever, a device would never
end, and a sparse 64 GiB file would be allocated in full: each of them is refused here with a
reason, which the callers turn into their one-line errors (a ``bad_scan`` row, a failed
sequence).
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

_KINDS = ((stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"),
          (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"),
          (stat.S_ISDIR, "a folder"))


class NotReadableError(Exception):
    """A file that is not read: not a regular file, or larger than the reader accepts."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


def open_regular(path: Path, limit: int | None = None) -> tuple[int, int]:
    """Open a regular file for reading: its descriptor and size in bytes.

    Raises:
        OSError: as ``open`` raises it (missing, no permission, ...).
        NotReadableError: not a regular file (checked without blocking on a FIFO), or larger than
            ``limit`` bytes.
    """
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            kind = next((k for test, k in _KINDS if test(st.st_mode)), "not a plain file")
            raise NotReadableError(f"not a regular file ({kind})")
        if limit is not None and st.st_size > limit:
            raise NotReadableError(f"size {st.st_size} B is more than the {_size(limit)} accepted")
        if hasattr(os, "set_blocking"):
            os.set_blocking(fd, True)
        return fd, st.st_size
    except BaseException:
        os.close(fd)
        raise


def read_regular(path: Path, limit: int | None = None) -> bytes:
    """The bytes of a regular file (see :func:`open_regular` for what it raises)."""
    fd, _ = open_regular(path, limit)
    with open(fd, "rb") as f:
        data = f.read() if limit is None else f.read(limit + 1)
    if limit is not None and len(data) > limit:  # it grew since it was checked
        raise NotReadableError(f"more than the {_size(limit)} accepted")
    return data


def _size(n: int) -> str:
    for unit, scale in (("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if n >= scale and n % scale == 0:
            return f"{n // scale} {unit}"
    return f"{n} B"
