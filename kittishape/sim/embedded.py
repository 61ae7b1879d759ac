"""The embedded default: simulated sequences generated on first use into a cache folder.

``kittishape complete --seq 17`` with no ``--root`` (and no ``$KITTISHAPE_ROOT``) runs on a
simulated sequence 0017 generated here, deterministically from the sequence number, so a newcomer
sees the whole job work without any dataset. The cache is ``$KITTISHAPE_CACHE`` or
``~/.cache/kittishape``; the sequence is built in a temporary folder and renamed into place.
"""

from __future__ import annotations

import os
import shutil
import sys
import tempfile
from pathlib import Path

from kittishape import settings
from kittishape.sim.lidar import SIM_VERSION

# the cache folder's name: a new simulator (v3: the sensor calibrated on real KITTI) is a new
# folder, so a sequence another simulator made is never reused
EMBEDDED_VERSION = SIM_VERSION
EMBEDDED_FRAMES = 40
EMBEDDED_CARS = 10  # parked rows that hide each other, as KITTI's streets


def cache_dir() -> Path:
    return settings.cache_dir()


def embedded_root(seq: int, quiet: bool = False) -> Path:
    """Root of the embedded simulated KITTI tree holding sequence ``seq`` (generated if needed)."""
    from kittishape.sim.sequence import simulate_sequence

    root = cache_dir() / EMBEDDED_VERSION
    name = f"{seq:04d}"
    done = root / "training" / "shapes" / name / "scene.json"
    if done.is_file():
        return root
    if not quiet:
        print(f"no --root given: generating the embedded simulated sequence {name} into {root} "
              "(once)", file=sys.stderr)
    root.mkdir(parents=True, exist_ok=True)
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
        # scene.json moved with shapes/ last-but-one: write the marker again to be sure it is last
        os.utime(done)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return root
