"""From a method's alignment to the box it stands for."""

from __future__ import annotations

import numpy as np


def alignment_box(rot: np.ndarray, trans: np.ndarray, scale: float) -> np.ndarray:
    """(4, 4) the box of the alignment ``canonical = rot · p + trans`` (normalised units, p in
    a tracker box's normalised frame) in that tracker box's metric frame: axes rotᵀ, centre
    −rotᵀ trans · scale. The identity alignment is the tracker box itself."""
    m = np.eye(4)
    m[:3, :3] = np.asarray(rot, np.float64).T
    m[:3, 3] = -scale * (m[:3, :3] @ np.asarray(trans, np.float64))
    return m
