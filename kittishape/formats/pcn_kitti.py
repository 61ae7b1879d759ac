"""PCN's KITTI car layout, as PCN's and PoinTr's KITTI readers read it.

::

    cars/<id>.pcd          the car's crop, velodyne frame, metres (N, 3)
    bboxes/<id>.txt        its box: 8 corners, velodyne frame, one "x y z" row each (8, 3)
    tracklets/tracklet_<k>.txt   the ids of one tracklet, one per line
    KITTI.json             [{"taxonomy_id": "kitti-car", "taxonomy_name": "Car", "test": [ids]}]

What the readers do (matched here, and checked by ``tests/test_products.py``):

- PCN ``test_kitti.py`` and PoinTr ``datasets/KITTIDataset.py`` (its ``IO.get``) read the crop
  with open3d's ``read_point_cloud`` and the box with ``numpy.loadtxt``; PoinTr lists the ids
  from ``KITTI.json`` (``CATEGORY_FILE_PATH``; ``cars/%s.pcd``, ``bboxes/%s.txt``), PCN from
  the file names up to the first dot (so ids have no dot);
- both normalise the crop by the box (PoinTr ``NormalizeObjectPose``, after PCN): centre =
  (min + max) / 2 of the corners, yaw = atan2 of corner 3 − corner 0, scale = the length
  along that axis (corner 3 − corner 0 after the rotation), then y and z swapped;
- PCN's ``kitti_util/process_kitti_raw.py`` writes the corners in this order: x = l/2 ×
  (−, −, +, +, −, −, +, +), y = w/2 × (+, −, −, +, +, −, −, +), z = h × (0, 0, 0, 0, 1, 1, 1,
  1) from the box's bottom, rotated by the yaw about z and moved to the bottom centre.

So corner 3 − corner 0 is the heading times the length, which :func:`pcn_corners` keeps.
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np

from kittishape.formats.atomic import atomic_write_bytes, atomic_write_text
from kittishape.formats.ply import write_pcd

SIGNS_X = np.array([-1, -1, 1, 1, -1, -1, 1, 1], np.float64) / 2
SIGNS_Y = np.array([1, -1, -1, 1, 1, -1, -1, 1], np.float64) / 2
LEVEL_Z = np.array([0, 0, 0, 0, 1, 1, 1, 1], np.float64)
TAXONOMY = {"taxonomy_id": "kitti-car", "taxonomy_name": "Car"}


def pcn_corners(l: float, w: float, h: float, object_to_velo: np.ndarray) -> np.ndarray:
    """(8, 3) the box's corners in PCN's order, velodyne frame, the box levelled there (yaw
    only, as PCN's tracklet boxes are and as the readers assume: KITTI's calib tilts a camera-
    frame box's up axis by about 0.6° in the velodyne frame).

    Args:
        l, w, h: the box's length (along its x), width, height, metres.
        object_to_velo: (4, 4) the box's metric object frame (origin at its geometric centre,
            x heading, z up) → velodyne.
    """
    hx, hy = object_to_velo[0, 0], object_to_velo[1, 0]
    yaw = np.arctan2(hy, hx)
    rot = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    local = np.stack([SIGNS_X * l, SIGNS_Y * w, LEVEL_Z * h - h / 2], axis=1)
    return local @ rot.T + object_to_velo[:3, 3]


def pcn_normalise(points: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """What PCN's and PoinTr's KITTI readers do with a crop and its corners (module docs):
    (N, 3) velodyne points → their normalised frame (x along the box, y up, scale 1/l)."""
    b = np.asarray(corners, np.float64)
    centre = (b.min(0) + b.max(0)) / 2
    b = b - centre
    yaw = np.arctan2(b[3, 1] - b[0, 1], b[3, 0] - b[0, 0])
    rot = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    scale = (b @ rot)[3, 0] - (b @ rot)[0, 0]
    p = (np.asarray(points, np.float64) - centre) @ rot / scale
    return p @ np.array([[1, 0, 0], [0, 0, 1], [0, 1, 0]])


def write_bbox(path: Path, corners: np.ndarray) -> None:
    """``bboxes/<id>.txt``: the (8, 3) corners as ``numpy.savetxt`` writes them."""
    buf = io.StringIO()
    np.savetxt(buf, np.asarray(corners, np.float64).reshape(8, 3))
    atomic_write_text(Path(path), buf.getvalue())


def write_car(path: Path, points: np.ndarray) -> None:
    """``cars/<id>.pcd``: the (N, 3) crop, ASCII PCD (open3d reads it)."""
    write_pcd(Path(path), points)


def write_tracklet(path: Path, ids: list[str]) -> None:
    atomic_write_text(Path(path), "".join(f"{i}\n" for i in ids))


def write_category_file(path: Path, ids: list[str]) -> None:
    """``KITTI.json``: PoinTr's (and GRNet's) category file, every id in the test split."""
    atomic_write_bytes(Path(path), json.dumps([{**TAXONOMY, "test": list(ids)}],
                                              indent=1).encode())
