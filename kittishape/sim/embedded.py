"""The embedded default: simulated sequences generated on first use into a cache folder.

``kittishape complete --seq 17`` with no ``--root`` (and no ``$KITTISHAPE_ROOT``) runs on a
simulated sequence 0017 generated here, deterministically from the sequence number, so a newcomer
sees the whole job work without any dataset. The cache is ``$KITTISHAPE_CACHE`` or
``~/.cache/kittishape``; the sequence is built in a temporary folder and renamed into place.

Generations hold ``.generate.lock`` (an ``flock``, released by the kernel however its holder
dies), so two runs never build into the cache at once, and every temporary folder found while
holding it was left by a killed generation: it is removed, by the next generation or by the next
run that finds its sequence ready. A cache that cannot be set up (read-only, a file in its place,
a name too long) is one line naming it.
"""

from __future__ import annotations

import errno
import os
import re
import shutil
import sys
import tempfile
from contextlib import contextmanager
from pathlib import Path

from kittishape import settings
from kittishape.errors import UserError
from kittishape.sim.lidar import SIM_VERSION

# the cache folder's name: a new simulator (v3: the sensor calibrated on real KITTI) is a new
# folder, so a sequence another simulator made is never reused
EMBEDDED_VERSION = SIM_VERSION
EMBEDDED_FRAMES = 40
EMBEDDED_CARS = 10  # parked rows that hide each other, as KITTI's streets
LOCK_NAME = ".generate.lock"
_TEMP = re.compile(r"\.[0-9]{4}\..+")  # tempfile.mkdtemp(prefix=".SSSS.") below


def cache_dir() -> Path:
    try:
        return settings.cache_dir()
    except RuntimeError as e:  # no HOME and no passwd entry
        raise UserError(f"no cache folder for the embedded sequences ({e}): set "
                        "KITTISHAPE_CACHE, or pass --root") from None


def embedded_root(seq: int, quiet: bool = False) -> Path:
    """Root of the embedded simulated KITTI tree holding sequence ``seq`` (generated if needed)."""
    root = cache_dir() / EMBEDDED_VERSION
    try:
        return _embedded_root(root, seq, quiet)
    except OSError as e:
        where = e.filename or root
        raise UserError(f"cannot set up the embedded sequence {seq:04d} in {where} "
                        f"({e.strerror or e}): set KITTISHAPE_CACHE to a writable folder, or "
                        "pass --root") from None


def _embedded_root(root: Path, seq: int, quiet: bool) -> Path:
    from kittishape.sim.sequence import simulate_sequence

    name = f"{seq:04d}"
    done = root / "training" / "shapes" / name / "scene.json"
    if done.is_file():
        with _generation_lock(root, wait=False) as held:
            if held:  # no generation running: whatever temporary folder is here was killed
                _remove_temps(root)
        return root
    if not quiet:
        print(f"no --root given: generating the embedded simulated sequence {name} into {root} "
              "(once)", file=sys.stderr)
    root.mkdir(parents=True, exist_ok=True)
    with _generation_lock(root, wait=True) as held:
        if done.is_file():  # another run generated it while this one waited
            return root
        if held:
            _remove_temps(root)
        tmp = Path(tempfile.mkdtemp(dir=root, prefix=f".{name}."))
        try:
            simulate_sequence(tmp, seq, EMBEDDED_FRAMES, EMBEDDED_CARS, seed=seq)
            for sub in (Path("velodyne") / name, Path("shapes") / name):
                dst = root / "training" / sub
                if dst.exists():
                    shutil.rmtree(dst)
                dst.parent.mkdir(parents=True, exist_ok=True)
                os.replace(tmp / "training" / sub, dst)
            for sub in ("calib", "label_02", Path("tracker") / "data_0"):
                src = tmp / "training" / sub / f"{name}.txt"
                dst = root / "training" / sub / f"{name}.txt"
                dst.parent.mkdir(parents=True, exist_ok=True)
                os.replace(src, dst)
            # scene.json moved with shapes/ last-but-one: write the marker again to be sure it
            # is last
            os.utime(done)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    return root


@contextmanager
def _generation_lock(root: Path, wait: bool):
    """Hold ``root/.generate.lock``; yields whether it is held: not with ``wait=False`` when
    another process holds it or the cache is read-only (a ready cache may be), nor on a file
    system without ``flock``."""
    import fcntl

    try:
        fd = os.open(root / LOCK_NAME, os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0)
                     | getattr(os, "O_CLOEXEC", 0), 0o644)
    except OSError:
        if wait:
            raise
        yield False
        return
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
            held = True
        except OSError as e:  # held by a generation, or no flock here: leave its folders alone
            if wait and e.errno not in (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS):
                raise
            held = False
        yield held
    finally:
        os.close(fd)


def _remove_temps(root: Path) -> None:
    """The temporary folders of killed generations (call with the generation lock held)."""
    for p in root.iterdir():
        if _TEMP.fullmatch(p.name) and p.is_dir() and not p.is_symlink():
            shutil.rmtree(p, ignore_errors=True)
