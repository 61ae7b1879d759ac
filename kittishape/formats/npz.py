"""The per-tracklet ``.npz`` of ``kittishape export --format npz`` (NumPy, no pickles).

One file per tracklet, ``SSSS_TTTT.npz``, holding (F: the tracklet's completed frames kept)::

    points          (N, 3) float32  fused shape, canonical object frame, metres
    mesh_vertices   (V, 3) float32  its mesh, same frame ((0, 3) without a mesh)
    mesh_triangles  (T, 3) int32    counter-clockwise from outside
    frames          (F,)   int64    sequence frame numbers
    boxes           (F, 7) float64  tracker boxes, KITTI camera: h w l x y z ry
    refined_boxes   (F, 7) float64  refined boxes, the same columns
    poses           (F, 4, 4)       canonical object frame (metres) → velodyne, per frame
    quality         (F,)   float64  per-output quality (kittishape.products.quality)
    tracklet_quality ()    float64
    sequence, track_id, tracklet    () the ids (str, int, str)

:func:`read_tracklet_npz` reads it back with ``allow_pickle=False``.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from kittishape.errors import UserError
from kittishape.formats.atomic import atomic_write_bytes

KEYS = ("points", "mesh_vertices", "mesh_triangles", "frames", "boxes", "refined_boxes",
        "poses", "quality", "tracklet_quality", "sequence", "track_id", "tracklet")


def write_tracklet_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Write the :data:`KEYS` arrays (all of them) as an uncompressed ``.npz``, atomically."""
    missing = [k for k in KEYS if k not in arrays]
    if missing:
        raise ValueError(f"write_tracklet_npz: missing {', '.join(missing)}")
    buf = io.BytesIO()
    np.savez(buf, **{k: np.asarray(arrays[k]) for k in KEYS})
    atomic_write_bytes(Path(path), buf.getvalue())


def read_tracklet_npz(path: Path) -> dict[str, np.ndarray]:
    """The arrays of a file :func:`write_tracklet_npz` wrote (UserError if it is not one)."""
    try:
        with np.load(Path(path), allow_pickle=False) as z:
            out = {k: z[k] for k in z.files}
    except (OSError, ValueError) as e:
        raise UserError(f"{path}: not a readable .npz ({e})") from None
    missing = [k for k in KEYS if k not in out]
    if missing:
        raise UserError(f"{path}: not a kittishape tracklet file (no {', '.join(missing)})")
    return out
