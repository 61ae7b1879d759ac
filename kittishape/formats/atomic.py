"""Atomic file writes: write to a temporary file in the same folder, then rename over the target.

A process killed mid-write leaves at most a ``.NAME.XXXX.tmp`` file beside the target, never a
partial target; :func:`remove_stale_temps` clears those (the pipeline calls it under its lock).
"""

from __future__ import annotations

import itertools
import os
import threading
from pathlib import Path

from kittishape.errors import UserError

TEMP_SUFFIX = ".tmp"


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that readers see either the old file or the whole new one."""
    path = Path(path)
    view = memoryview(data)  # a str fails here, before any file exists
    try:
        fd, tmp = _create_temp(path)
    except OSError as e:
        raise UserError(f"cannot write {path} ({e.strerror or e})") from None
    try:
        try:
            while view:  # a regular file takes it all at once, short of an error
                view = view[os.write(fd, view):]
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except OSError as e:
        _unlink(tmp)
        raise UserError(f"cannot write {path} ({e.strerror or e})") from None
    except BaseException:
        _unlink(tmp)
        raise


_FLAGS = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0) | getattr(
    os, "O_CLOEXEC", 0)
_calls = itertools.count()


def _create_temp(path: Path) -> tuple[int, str]:
    """Open a new temporary file beside ``path`` (creating its folder if need be): its fd and
    name. The name is unique to this process, thread and call, and O_EXCL refuses one that a
    killed run left behind, so no random names are drawn; mode 0o666 under the umask, as a
    plain open() gives (what tempfile's 0o600 would need a chmod for)."""
    head = f"{path.parent}{os.sep}.{path.name}.{os.getpid()}-{threading.get_ident()}-"
    made = False
    for _ in range(100):
        tmp = f"{head}{next(_calls)}{TEMP_SUFFIX}"
        try:
            return os.open(tmp, _FLAGS, 0o666), tmp
        except FileExistsError:
            continue
        except FileNotFoundError:
            if made:
                raise
            path.parent.mkdir(parents=True, exist_ok=True)
            made = True
    raise FileExistsError(17, "no free temporary name", head)


def _unlink(tmp: str) -> None:
    try:
        os.unlink(tmp)
    except OSError:
        pass


def remove_stale_temps(folder: Path) -> int:
    """Delete the temporary files that killed writers left under ``folder``; returns how many.

    Only call this while no other process writes there (under the run lock).
    """
    n = 0
    for p in Path(folder).rglob(f".*{TEMP_SUFFIX}"):
        if p.is_file():
            p.unlink(missing_ok=True)
            n += 1
    return n


def atomic_write_text(path: Path, text: str) -> None:
    """Text version of :func:`atomic_write_bytes` (UTF-8)."""
    atomic_write_bytes(path, text.encode("utf-8"))
