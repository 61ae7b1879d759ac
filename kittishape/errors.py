"""The one exception type that the CLI turns into a one-line message and exit status 2."""

from __future__ import annotations

from pathlib import Path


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
