"""Boxes in the ground plane (bird's-eye view): corners, areas and the overlap of two boxes."""

from __future__ import annotations

import math

import numpy as np


def bev_corners(x: float, z: float, l: float, w: float, ry: float) -> np.ndarray:
    """(4, 2) corners (camera x, z) of a KITTI box seen from above, counter-clockwise in (x, z).

    The heading after a yaw ``ry`` about camera y is (cos ry, −sin ry) in (x, z).
    """
    u = np.array([math.cos(ry), -math.sin(ry)]) * (l / 2)
    v = np.array([math.sin(ry), math.cos(ry)]) * (w / 2)
    c = np.array([x, z])
    return np.stack([c + u + v, c - u + v, c - u - v, c + u - v])


def polygon_area(p: np.ndarray) -> float:
    """Signed area of a (K, 2) polygon (positive counter-clockwise; shoelace)."""
    if len(p) < 3:
        return 0.0
    x, y = p[:, 0], p[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def _clip(subject: list[np.ndarray], a: np.ndarray, b: np.ndarray) -> list[np.ndarray]:
    """Sutherland–Hodgman: the part of ``subject`` left of the directed edge a → b."""
    def side(p: np.ndarray) -> float:
        return float((b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0]))

    out: list[np.ndarray] = []
    for i, cur in enumerate(subject):
        prev = subject[i - 1]
        sc, sp = side(cur), side(prev)
        if sc >= 0:
            if sp < 0:
                out.append(prev + (cur - prev) * (sp / (sp - sc)))
            out.append(cur)
        elif sp >= 0:
            out.append(prev + (cur - prev) * (sp / (sp - sc)))
    return out


def convex_overlap(p: np.ndarray, q: np.ndarray) -> float:
    """Area of the intersection of two convex (K, 2) polygons."""
    if polygon_area(p) < 0:
        p = p[::-1]
    if polygon_area(q) < 0:
        q = q[::-1]
    poly = list(p)
    for i in range(len(q)):
        if not poly:
            return 0.0
        poly = _clip(poly, q[i], q[(i + 1) % len(q)])
    return abs(polygon_area(np.array(poly))) if len(poly) >= 3 else 0.0


def bev_iou(a: tuple[float, float, float, float, float],
            b: tuple[float, float, float, float, float]) -> float:
    """Intersection over union of two boxes seen from above, each (x, z, l, w, ry)."""
    pa, pb = bev_corners(*a), bev_corners(*b)
    inter = convex_overlap(pa, pb)
    union = a[2] * a[3] + b[2] * b[3] - inter
    return inter / union if union > 0 else 0.0
