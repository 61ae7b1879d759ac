"""Rotations as NumPy arrays: Euler angles, heading, angle, wrapping (radians throughout)."""

from __future__ import annotations

import math

import numpy as np


def euler_to_matrix(angles: np.ndarray) -> np.ndarray:
    """(..., 3) rotations about x, y, z (radians) → (..., 3, 3) R = Rz · Ry · Rx."""
    a, b, c = angles[..., 0], angles[..., 1], angles[..., 2]
    ca, sa, cb, sb, cc, sc = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(c), np.sin(c)
    one, zero = np.ones_like(a), np.zeros_like(a)
    rx = np.stack([one, zero, zero, zero, ca, -sa, zero, sa, ca], -1).reshape(*a.shape, 3, 3)
    ry = np.stack([cb, zero, sb, zero, one, zero, -sb, zero, cb], -1).reshape(*a.shape, 3, 3)
    rz = np.stack([cc, -sc, zero, sc, cc, zero, zero, zero, one], -1).reshape(*a.shape, 3, 3)
    return rz @ ry @ rx


def yaw_of(rot: np.ndarray) -> np.ndarray:
    """(..., 3, 3) → (...,) the heading (rotation about z) of R's x axis, radians."""
    return np.arctan2(rot[..., 1, 0], rot[..., 0, 0])


def rotation_angle(rot: np.ndarray) -> np.ndarray:
    """(..., 3, 3) → (...,) the full rotation angle, radians."""
    tr = np.trace(rot, axis1=-2, axis2=-1)
    return np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0))


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    """Angles wrapped to [−π, π)."""
    return (np.asarray(a) + math.pi) % (2 * math.pi) - math.pi
