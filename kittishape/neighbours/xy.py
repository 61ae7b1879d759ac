"""The crops' candidate search: the scan rows near each box in xy, for all of a scan's boxes in
one pass (:func:`kittishape.tracking.frames.crop_boxes`)."""

from __future__ import annotations

import numpy as np

from kittishape.native import nn_kernel as _nn_native  # None: the NumPy test per box

_NATIVE = _nn_native is not None  # tests switch the kernel off to check the fallback


def native_within_xy() -> bool:
    """Whether :func:`within_xy` runs its native kernel (built, and not switched off)."""
    return _NATIVE


def within_xy(points: np.ndarray, centres: np.ndarray, reach2: np.ndarray) -> list[np.ndarray]:
    """For each of B circles, the rows of ``points`` whose xy lie within it, by the test
    ``(x − cx)² + (y − cy)² ≤ reach2`` in float64 (NumPy's arithmetic, no FMA), rows ascending.

    Args:
        points: (N, C ≥ 2) float32; another dtype takes the NumPy path, in its own precision.
        centres: (B, 2) xy; reach2: (B,) squared radii (NaN or negative: nothing inside).

    Returns:
        B int64 arrays of row indices. The native kernel passes over the points once for all
        circles; the fallback tests every point against every circle.
    """
    centres = np.ascontiguousarray(centres, np.float64).reshape(-1, 2)
    reach2 = np.ascontiguousarray(reach2, np.float64).reshape(-1)
    pts = np.asarray(points)
    if (native_within_xy() and pts.dtype == np.float32
            and pts.ndim == 2 and pts.shape[1] >= 2):
        pts = np.ascontiguousarray(pts)
        counts = np.empty(len(centres), np.int64)
        rows = np.frombuffer(_nn_native.near_xy(pts, len(pts), pts.shape[1], centres, reach2,
                                                len(centres), counts), np.int64)
        return np.split(rows, np.cumsum(counts)[:-1]) if len(centres) else []
    out = []
    for c, r2 in zip(centres, reach2):
        d = pts[:, :2] - c
        out.append(np.flatnonzero((d * d).sum(axis=1) <= r2))
    return out
