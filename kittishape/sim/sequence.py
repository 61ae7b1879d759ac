"""Write a simulated sequence in KITTI tracking layout, with tracker output and true shapes.

``ROOT/training/``::

    velodyne/SSSS/FFFFFF.bin     simulated HDL-64E scans (N × 4 float32)
    calib/SSSS.txt               KITTI's own calibration values, devkit key style
    label_02/SSSS.txt            ground truth (17 columns)
    tracker/data_0/SSSS.txt      simulated AB3DMOT output (18 columns)
    shapes/SSSS/TTTT.npy         true complete shape per track id (GT and tracker ids),
                                 2048 points, metric object frame
    shapes/SSSS/scene.json       how it was made: each car's style, dims and seed (and what
                                 the car source adds: a mesh car's file)

The cars are procedural unless a :class:`CarSource` gives others (the validation meshes:
:class:`kittishape.datasets.meshes.MeshCars`, ``kittishape simulate --meshes``).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from kittishape.errors import UserError
from kittishape.formats.atomic import atomic_write_bytes, atomic_write_text
from kittishape.formats.kitti import (
    Calib,
    TrackRow,
    format_track_line,
    velodyne_dir,
    write_calib,
    write_velodyne,
)
from kittishape.geometry.boxes import box_corners, rect_pose_to_box, transform
from kittishape.sim.lidar import SIM_VERSION, LidarModel
from kittishape.sim.scene import make_scene, render_frame
from kittishape.sim.shapes import CarMesh, ground_truth_points
from kittishape.sim.tracker import simulate_tracks

# KITTI's calibration (2011_09_26 drive day): the values every KITTI sequence of that day uses
KITTI_CALIB = Calib(
    P2=np.array([[721.5377, 0.0, 609.5593, 44.85728], [0.0, 721.5377, 172.854, 0.2163791],
                 [0.0, 0.0, 1.0, 0.002745884]]),
    R_rect=np.array([[0.9999239, 0.00983776, -0.007445048, 0], [-0.009869795, 0.9999421,
                     -0.004278459, 0], [0.007402527, 0.004351614, 0.9999631, 0], [0, 0, 0, 1]]),
    Tr_velo_cam=np.array([[0.007533745, -0.9999714, -0.000616602, -0.004069766],
                          [0.01480249, 0.0007280733, -0.9998902, -0.07631618],
                          [0.9998621, 0.00752379, 0.01480755, -0.2717806], [0, 0, 0, 1]]),
    Tr_imu_velo=np.array([[0.9999976, 0.0007553071, -0.002035826, -0.8086759],
                          [-0.0007854027, 0.9998898, -0.01482298, 0.3195559],
                          [0.002024406, 0.01482454, 0.9998881, -0.7997231], [0, 0, 0, 1]]),
)
IMAGE_SIZE = (1242, 375)


class CarSource(Protocol):
    """Where a sequence's cars come from (procedural cars when there is none)."""

    def make(self, i: int, seed: int) -> CarMesh:
        """The i-th car of the scene, from its seed."""

    def truth(self, car: CarMesh, n: int, seed: int) -> np.ndarray:
        """(n, 3) its true shape, metric object frame."""

    def info(self, i: int) -> dict:
        """What scene.json records about the i-th car besides its style, dims and seed."""


@dataclass
class SimReport:
    frames: int
    cars: int
    points_per_scan: float
    seconds: float
    gt_rows: int
    tracker_rows: int


def _label(frame: int, tid: int, pose_velo: np.ndarray, dims: tuple[float, float, float],
           calib: Calib) -> TrackRow | None:
    """A KITTI label row for a car pose, or None if it is outside the camera's view."""
    l, w, h = dims
    rect = calib.velo_to_rect @ pose_velo
    x, yc, z, ry = rect_pose_to_box(rect)
    if z < 1.0:
        return None
    corners = transform(box_corners(l, w, h), rect)
    uvw = np.c_[corners, np.ones(8)] @ calib.P2.T
    uv = uvw[:, :2] / uvw[:, 2:3]
    x1, y1 = np.clip(uv.min(0), 0, IMAGE_SIZE)
    x2, y2 = np.clip(uv.max(0), 0, IMAGE_SIZE)
    if x2 - x1 < 2 or y2 - y1 < 2:
        return None
    alpha = (ry - math.atan2(x, z) + math.pi) % (2 * math.pi) - math.pi
    return TrackRow(frame, tid, "Car", h, w, l, x, yc + h / 2, z, ry, math.inf, alpha,
                    (float(x1), float(y1), float(x2), float(y2)))


def simulate_sequence(root: Path, seq: int, n_frames: int = 40, n_cars: int = 6, seed: int = 0,
                      lidar: LidarModel = LidarModel(), progress=None,
                      cars: CarSource | None = None) -> SimReport:
    """Simulate and write one sequence (see module docstring).

    Args:
        progress: optional callable(frame) for a progress display.
        cars: where the cars come from [default: procedural cars].
    """
    t0 = time.perf_counter()
    base = Path(root) / "training"
    name = f"{seq:04d}"
    rng = np.random.default_rng([seed, seq])
    scene = make_scene(n_frames, n_cars, int(rng.integers(1 << 30)), lidar,
                       cars.make if cars is not None else None)
    calib = KITTI_CALIB
    gt_rows: list[TrackRow] = []
    counts: dict[tuple[int, int], int] = {}
    total_pts = 0
    for f in range(n_frames):
        pts, n_hit, poses = render_frame(scene, f, lidar, rng)
        total_pts += len(pts)
        write_velodyne(velodyne_dir(root, "training", seq) / f"{f:06d}.bin", pts)
        for a in scene.actors:
            row = _label(f, a.track_id, poses[a.track_id], a.car.dims, calib)
            if row is not None and math.hypot(row.x, row.z) <= 70.0:
                gt_rows.append(row)
                counts[(a.track_id, f)] = n_hit[a.track_id]
        if progress:
            progress(f)
    write_calib(base / "calib" / f"{name}.txt", calib)
    gt_rows.sort(key=lambda r: (r.frame, r.track_id))
    atomic_write_text(base / "label_02" / f"{name}.txt",
                      "\n".join(format_track_line(r, with_score=False) for r in gt_rows) + "\n")
    trk, id_map = simulate_tracks(gt_rows, counts, seed=int(rng.integers(1 << 30)))
    atomic_write_text(base / "tracker" / "data_0" / f"{name}.txt",
                      "\n".join(format_track_line(r, with_score=True) for r in trk) + "\n")
    shapes = {a.track_id: (cars.truth(a.car, 2048, a.car.seed) if cars is not None
                           else ground_truth_points(a.car, 2048, seed=a.car.seed))
              for a in scene.actors}
    for tid, pts in shapes.items():
        _save_npy(base / "shapes" / name / f"{tid:04d}.npy", pts.astype(np.float32))
    for trk_id, gt_id in id_map.items():
        _save_npy(base / "shapes" / name / f"{trk_id:04d}.npy", shapes[gt_id].astype(np.float32))
    meta = {"seq": seq, "seed": seed, "frames": n_frames, "sim_version": SIM_VERSION,
            "cars": [{"track_id": a.track_id, "kind": a.kind, "style": a.car.style,
                      "dims_lwh": [round(d, 4) for d in a.car.dims], "shape_seed": a.car.seed,
                      **(cars.info(k) if cars is not None else {})}
                     for k, a in enumerate(scene.actors)],
            "tracker_ids": {str(k): v for k, v in id_map.items()}}
    atomic_write_text(base / "shapes" / name / "scene.json", json.dumps(meta, indent=2))
    return SimReport(n_frames, n_cars, total_pts / max(n_frames, 1), time.perf_counter() - t0,
                     len(gt_rows), len(trk))


def _save_npy(path: Path, arr: np.ndarray) -> None:
    import io

    buf = io.BytesIO()
    np.save(buf, arr)
    atomic_write_bytes(path, buf.getvalue())


def check_new_sequence(root: Path, seq: int, overwrite: bool) -> None:
    """UserError if ``root`` holds sequence ``seq`` already and not ``overwrite``."""
    if velodyne_dir(root, "training", seq).exists() and not overwrite:
        raise UserError(f"{root}: sequence {seq:04d} exists: pass --overwrite")
