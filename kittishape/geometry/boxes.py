"""3D boxes: KITTI camera boxes ↔ object poses in the velodyne frame, and points-in-box tests.

Object frame (metric): origin at the box's geometric centre, x along the heading (box length),
y to the left, z up. The *normalised* object frame is the same scaled by 1 / (box diagonal), so
the box fits the ball of radius 0.5.
"""

from __future__ import annotations

import math

import numpy as np

from kittishape.formats.kitti import Calib, TrackRow


def box_to_rect_pose(h: float, w: float, l: float, x: float, y: float, z: float, ry: float
                     ) -> np.ndarray:
    """Pose of the metric object frame in rectified camera coordinates.

    Returns:
        (4, 4) float64 rigid transform, object → rect camera.
    """
    c, s = math.cos(ry), math.sin(ry)
    # camera y points down: "up" is −y; heading after a yaw ry about camera y is (cos, 0, −sin)
    ex = (c, 0.0, -s)
    ez = (0.0, -1.0, 0.0)
    # ey = ez × ex in np.cross's products and differences (so its bits, zeros' signs included),
    # in floats: a box's pose costs no small-array calls
    ey = (ez[1] * ex[2] - ez[2] * ex[1], ez[2] * ex[0] - ez[0] * ex[2],
          ez[0] * ex[1] - ez[1] * ex[0])
    return np.array([[ex[0], ey[0], ez[0], x],
                     [ex[1], ey[1], ez[1], y - h / 2.0],  # bottom centre → geometric centre
                     [ex[2], ey[2], ez[2], z],
                     [0.0, 0.0, 0.0, 1.0]])


def rect_pose_to_box(pose: np.ndarray) -> tuple[float, float, float, float]:
    """Inverse of :func:`box_to_rect_pose` for the location and yaw.

    Args:
        pose: (4, 4) object → rect camera (rigid; a residual tilt is projected out).

    Returns:
        (x, y_centre, z, ry): geometric centre in rect camera coordinates and the yaw.
    """
    ex = pose[:3, 0]
    ry = math.atan2(-ex[2], ex[0])
    cx, cy, cz = pose[:3, 3]
    return float(cx), float(cy), float(cz), ry


def object_to_velo(row: TrackRow, calib: Calib) -> np.ndarray:
    """(4, 4) float64, metric object frame → velodyne frame (affine; rigid up to calib error)."""
    return calib.rect_to_velo @ box_to_rect_pose(row.h, row.w, row.l, row.x, row.y, row.z, row.ry)


def box_diagonal(row: TrackRow) -> float:
    """Box diagonal sqrt(h² + w² + l²) in metres: the normalisation scale."""
    return math.sqrt(row.h**2 + row.w**2 + row.l**2)


def points_in_box(points_obj: np.ndarray, l: float, w: float, h: float, margin: float = 0.0
                  ) -> np.ndarray:
    """Mask of points inside an axis-aligned object box enlarged by ``margin`` metres per side.

    Args:
        points_obj: (N, 3) points in the metric object frame.

    Returns:
        (N,) bool.
    """
    half = np.array([l / 2 + margin, w / 2 + margin, h / 2 + margin])
    return np.all(np.abs(points_obj) <= half, axis=1)


def transform(points: np.ndarray, m: np.ndarray) -> np.ndarray:
    """Apply a (4, 4) homogeneous transform to (N, 3) points."""
    return points @ m[:3, :3].T + m[:3, 3]


def box_corners(l: float, w: float, h: float) -> np.ndarray:
    """(8, 3) corners of a box in its own metric object frame."""
    sx, sy, sz = np.meshgrid([-1, 1], [-1, 1], [-1, 1], indexing="ij")
    return np.stack([sx.ravel() * l / 2, sy.ravel() * w / 2, sz.ravel() * h / 2], axis=1)


def matrix_to_rotvec(r: np.ndarray) -> np.ndarray:
    """(3, 3) rotation → (3,) axis · angle (radians), Rodrigues."""
    cos = np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)
    angle = math.acos(cos)
    if angle < 1e-12:
        return np.zeros(3)
    if math.pi - angle < 1e-6:  # near π the antisymmetric part vanishes: use the diagonal
        axis = np.sqrt(np.maximum((np.diag(r) + 1.0) / 2.0, 0.0))
        axis[1] = math.copysign(axis[1], r[0, 1] + r[1, 0])
        axis[2] = math.copysign(axis[2], r[0, 2] + r[2, 0])
        return axis / np.linalg.norm(axis) * angle
    w = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    return w / (2.0 * math.sin(angle)) * angle


_EYE = np.eye(3)


def undo_alignment(points: np.ndarray, rot: np.ndarray, trans: np.ndarray) -> np.ndarray:
    """(M, 3) canonical points → the frame the alignment ``canonical = R · p + t`` started
    from: Rᵀ(p − t), float64 (a new array). The identity (a method that does not align) is
    returned as it is, the same numbers without the arithmetic."""
    p = np.asarray(points, np.float64)
    if not np.any(trans) and np.array_equal(rot, _EYE):
        return p.copy() if p is points else p
    return (p - trans) @ rot


def rotvec_to_matrix(v: np.ndarray) -> np.ndarray:
    """(3,) axis · angle → (3, 3) rotation, Rodrigues."""
    angle = float(np.linalg.norm(v))
    if angle < 1e-12:
        return np.eye(3)
    k = np.asarray(v, float) / angle
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * kx + (1 - math.cos(angle)) * kx @ kx
