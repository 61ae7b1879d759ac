"""Atomic file writes: write to a temporary file in the same folder, then rename over the target.

A process killed mid-write leaves at most a ``.NAME.PID-THREAD-N.tmp`` file beside the target,
never a partial target; :func:`remove_stale_temps` clears those, and only those (the pipeline
calls it under its lock, in a folder it has checked is a run's). Nothing is written through a
symbolic link: the temporary file is created new (``O_EXCL``), and the rename replaces a link at
the target's path, never its target.
"""

from __future__ import annotations

import itertools
import os
import re
import threading
from pathlib import Path

from kittishape.errors import UserError

TEMP_SUFFIX = ".tmp"
NAME_MAX = 255  # bytes in one path component (Linux, macOS): a temporary name is kept under it
# what _create_temp names, exactly (the target's name may be shortened to fit NAME_MAX)
TEMP_NAME = re.compile(r"\.(?P<name>.+)\.[0-9]+-[0-9]+-[0-9]+" + re.escape(TEMP_SUFFIX),
                       re.DOTALL)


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
    tag = f"{os.getpid()}-{threading.get_ident()}-"
    head = f"{path.parent}{os.sep}.{_fit(path.name, len(tag) + 24)}.{tag}"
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


def _fit(name: str, room: int) -> str:
    """``name``, shortened if need be so that a temporary name of it (``room`` more bytes)
    fits in one path component."""
    while name and len(os.fsencode(name)) + room > NAME_MAX:
        name = name[:-1]
    return name


def remove_stale_temps(folder: Path, recursive: bool = True, name: str | None = None) -> int:
    """Delete the temporary files that killed writers of this module left under ``folder``
    (their exact pattern: nothing else, never through a link); returns how many.

    Args:
        recursive: also in the folders below (not followed through links).
        name: only the temporary files of this target name (e.g. ``summary.csv``).

    Only call this while no other process writes there (under the run lock), in a folder that
    is known to be a run's.
    """
    n = 0
    for top, _dirs, files in os.walk(folder):
        for f in files:
            m = TEMP_NAME.fullmatch(f)
            p = os.path.join(top, f)
            if m and (name is None or m["name"] == name) and not os.path.islink(p):
                try:
                    os.unlink(p)
                    n += 1
                except FileNotFoundError:
                    pass
        if not recursive:
            break
    return n


def atomic_write_text(path: Path, text: str) -> None:
    """Text version of :func:`atomic_write_bytes` (UTF-8)."""
    atomic_write_bytes(path, text.encode("utf-8"))
