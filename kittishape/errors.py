"""The one exception type that the CLI turns into a one-line message and exit status 2, and the
operating-system errors that it reports the same way (:func:`os_error_line`)."""

from __future__ import annotations

import errno
from pathlib import Path

# OSError numbers that describe the user's situation (a path, a disk, permissions), not a bug:
# wherever they come from, the CLI reports them in one line naming the path
USER_ERRNOS = frozenset({
    errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.ENAMETOOLONG, errno.EROFS, errno.ENOTDIR,
    errno.EISDIR, errno.EACCES, errno.EPERM, errno.ELOOP, errno.ENOENT, errno.EEXIST,
    errno.EMFILE, errno.ENFILE, errno.EIO, errno.ENXIO, errno.ENODEV, errno.ETXTBSY,
})


class UserError(Exception):
    """A problem with the user's input (paths, files, options), not a bug in kittishape."""


class BadScanError(UserError):
    """A velodyne scan that cannot be used (missing, unreadable, truncated, corrupt).

    A batch run records the frame as ``bad_scan`` with :attr:`reason` and goes on
    (``--strict`` makes it an error).
    """

    def __init__(self, path: Path, reason: str) -> None:
        super().__init__(f"{path}: {reason}")
        self.path, self.reason = Path(path), reason

    def __reduce__(self):  # picklable (Dask sends exceptions between processes)
        return (type(self), (self.path, self.reason))


class NoTracksError(UserError):
    """A sequence with no tracks left after the class / score / frame filters."""


def os_error_line(e: OSError) -> str | None:
    """One line for an OSError of :data:`USER_ERRNOS`, naming its path(s); None for others
    (a bug, to be shown as one)."""
    if e.errno not in USER_ERRNOS:
        return None
    what = e.strerror or str(e)
    if e.filename is None:
        return what
    paths = f"{e.filename}" + (f" -> {e.filename2}" if e.filename2 is not None else "")
    return f"{paths}: {what}"
