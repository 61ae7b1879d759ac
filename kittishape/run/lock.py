"""One run per results folder: ``OUT/.kittishape.lock`` holds the owner's pid and host.

The lock is an ``flock`` on that file, so the kernel releases it when its owner dies, however it
dies (SIGKILL included): a lock file left by a dead process is stale and the next run takes it
over. A second run into the same folder while the first is alive is refused with one line that
names the owner. On file systems without ``flock`` the owner's pid is checked instead.

The lock is never opened through a symbolic link (``O_NOFOLLOW``): a link in its place is
refused, so that its target, wherever it is, is never emptied and written.
"""

from __future__ import annotations

import errno
import json
import os
import socket
import stat
import time
from pathlib import Path

from kittishape.errors import UserError

LOCK_NAME = ".kittishape.lock"


class RunLock:
    """Context manager: hold ``folder/.kittishape.lock`` for the duration of a run.

    Attributes:
        stale_owner: the owner record of a run whose lock was taken over (it no longer held
            it), else None; :meth:`stale_note` says so in one line.
    """

    def __init__(self, folder: Path) -> None:
        self.folder = Path(folder)
        self.path = self.folder / LOCK_NAME
        self.stale_owner: dict | None = None
        self._fd: int | None = None
        self._made_folder = False

    def __enter__(self) -> RunLock:
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()

    def acquire(self) -> None:
        try:
            self._made_folder = not self.folder.exists()
            self.folder.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise UserError(f"cannot create the results folder {self.folder} "
                            f"({e.strerror or e})") from None
        while True:
            fd = self._open()
            if not _try_flock(fd, self.path):
                owner = _read_owner(fd)
                os.close(fd)
                raise UserError(f"{self.folder} is in use by another kittishape run "
                                f"({_describe(owner)}): wait for it, or choose another --out")
            try:  # the previous owner may have unlinked the file between our open and flock
                st, now = os.fstat(fd), os.lstat(self.path)
                same = (st.st_dev, st.st_ino) == (now.st_dev, now.st_ino)
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        old = _read_owner(fd)
        if old and old.get("pid") != os.getpid():
            self.stale_owner = old
        record = {"pid": os.getpid(), "host": socket.gethostname(),
                  "started": time.strftime("%Y-%m-%dT%H:%M:%S")}
        try:
            os.ftruncate(fd, 0)
            data = json.dumps(record).encode()
            if os.pwrite(fd, data, 0) != len(data):
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        except OSError as e:  # a full disk: leave no empty lock (we hold it: no one else uses it)
            self._fd = fd
            self.release()
            raise UserError(f"cannot write the lock {self.path} ({e.strerror or e})") from None
        self._fd = fd

    def _open(self) -> int:
        """The lock file's descriptor (created if need be), never through a link."""
        flags = os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
        try:
            fd = os.open(self.path, flags, 0o644)
        except OSError as e:
            self._remove_made_folder()
            if e.errno == errno.ELOOP or os.path.islink(self.path):
                raise UserError(f"{self.path} is a symbolic link: remove it (a run's lock is "
                                "never written through a link)") from None
            raise UserError(f"cannot write the lock {self.path} ({e.strerror or e})") from None
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            os.close(fd)
            raise UserError(f"{self.path} is not a regular file: remove it")
        return fd

    def stale_note(self) -> str | None:
        """One line about the lock taken over (None if there was none): a dead run's, or one
        whose recorded pid is alive but is not holding it (another process has that pid now)."""
        owner = self.stale_owner
        if not owner:
            return None
        pid = owner.get("pid")
        if owner.get("host") not in (None, socket.gethostname()):
            return (f"{self.folder}: took over the lock of pid {pid} on {owner.get('host')}, "
                    "which no longer holds it")
        if _alive(owner):
            return (f"{self.folder}: took over a stale lock: pid {pid} is alive but does not "
                    "hold it (not the kittishape run that wrote it)")
        return f"{self.folder}: took over the lock of a run that died (pid {pid})"

    def release(self) -> None:
        if self._fd is None:
            return
        try:
            self.path.unlink(missing_ok=True)
        except OSError:
            pass  # a folder made read-only under us: the flock still goes with the descriptor
        finally:
            os.close(self._fd)  # closing releases the flock
            self._fd = None
        self._remove_made_folder()

    def _remove_made_folder(self) -> None:
        if self._made_folder:  # a run that wrote nothing leaves no folder behind
            try:
                self.folder.rmdir()
            except OSError:
                pass


def _try_flock(fd: int, path: Path) -> bool:
    """Take the lock without waiting; False if a live process holds it."""
    import fcntl

    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return True
    except BlockingIOError:
        return False
    except OSError as e:  # no flock on this file system: fall back to the recorded pid
        if e.errno not in (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS):
            raise UserError(f"cannot lock {path} ({e.strerror or e})") from None
        owner = _read_owner(fd)
        return not (owner and _alive(owner))


def _read_owner(fd: int) -> dict | None:
    try:
        data = os.pread(fd, 4096, 0)
        owner = json.loads(data.decode("utf-8")) if data.strip() else None
    except (OSError, ValueError):
        return None
    return owner if isinstance(owner, dict) else None


def _alive(owner: dict) -> bool:
    if owner.get("host") != socket.gethostname():
        return True  # cannot tell: assume the other host's run is alive
    try:
        os.kill(int(owner.get("pid", -1)), 0)
    except ProcessLookupError:
        return False
    except (PermissionError, ValueError, TypeError, OverflowError):
        return True
    return True


def _describe(owner: dict | None) -> str:
    if not owner:
        return "owner unknown"
    return (f"pid {owner.get('pid')} on {owner.get('host')}, since {owner.get('started')}; lock "
            "file .kittishape.lock")
