"""Every environment variable kittishape reads, in one place (an empty value counts as unset).

=========================  ===================================================================
``KITTISHAPE_ROOT``        KITTI tracking root of ``complete`` when ``--root`` is not given
                           (else the embedded simulated sequences)
``KITTISHAPE_CACHE``       where the embedded sequences are generated [``~/.cache/kittishape``]
``KITTISHAPE_WEIGHTS``     the network weights when ``--weights`` is not given [the shipped]
``KITTISHAPE_FUSED``       ``0``: the plain torch layers instead of the fused native ones
``OMP_WAIT_POLICY``        read by torch's OpenMP; the CLI sets ``PASSIVE`` unless given
                           (:func:`passive_omp_wait`)
=========================  ===================================================================

The benchmark's child processes also get ``KITTISHAPE_PEAK_FILE`` (:data:`PEAK_FILE`), where
each writes its peak memory.
"""

from __future__ import annotations

import os
from pathlib import Path

ROOT = "KITTISHAPE_ROOT"
CACHE = "KITTISHAPE_CACHE"
WEIGHTS = "KITTISHAPE_WEIGHTS"
FUSED = "KITTISHAPE_FUSED"
PEAK_FILE = "KITTISHAPE_PEAK_FILE"


def _path(name: str) -> Path | None:
    value = os.environ.get(name)
    return Path(value) if value else None


def root() -> Path | None:
    """``$KITTISHAPE_ROOT``, or None."""
    return _path(ROOT)


def cache_dir() -> Path:
    """``$KITTISHAPE_CACHE``, else ``~/.cache/kittishape``."""
    return _path(CACHE) or Path.home() / ".cache" / "kittishape"


def weights() -> Path | None:
    """``$KITTISHAPE_WEIGHTS``, or None (the shipped weights)."""
    return _path(WEIGHTS)


def fused_enabled() -> bool:
    """False where ``$KITTISHAPE_FUSED`` is ``0``."""
    return os.environ.get(FUSED, "1") != "0"


def passive_omp_wait() -> None:
    """``OMP_WAIT_POLICY=PASSIVE`` unless the environment sets it: torch's OpenMP threads
    otherwise spin for a while after every parallel region, and on a machine whose cores are
    shared (another job, the stream's own helper threads) the spinning thread takes the core
    from the one with work (docs/history.md). Read when torch loads, so it must run before
    anything imports torch."""
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def omp_wait_policy() -> str:
    """The ``OMP_WAIT_POLICY`` in effect ('' if none)."""
    return os.environ.get("OMP_WAIT_POLICY", "")
