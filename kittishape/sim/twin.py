"""Real labelled frames replayed in the simulator: the same boxes, the same sensor poses.

Each labelled object of a real frame (``label_02``) is put where the label puts it: a Car or a
Van becomes a procedural car of the label's l × w × h (seeded by sequence and track id, so a
track keeps its car and its paint), anything else a box. Each car stands on a patch of ground
at its box bottom, tilted as real roads are under real boxes (:class:`GroundUnderBox`), over a
plane under them all. Casting the simulated HDL-64E at that scene gives a
scan to compare with the real one box by box: what differs is the sensor model and the cars'
shapes, not the scene (its distances, headings and who hides whom).
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass

import numpy as np

from kittishape.formats.kitti import Calib, TrackRow
from kittishape.geometry.boxes import object_to_velo, transform
from kittishape.sim.lidar import GROUND, OTHER, LidarModel, RayScene
from kittishape.sim.shapes import box_mesh, generate_car

CAR_TYPES = ("Car", "Van")


@dataclass(frozen=True)
class GroundUnderBox:
    """The road under a KITTI box, relative to the box: measured on 0000 and 0012 (a plane
    fitted to the real ground 0.2–2.5 m around each Car box; docs/history.md)."""

    offset: tuple[float, float] = (-0.01, 0.04)  # height over the box bottom: mean, sd (m)
    pitch: tuple[float, float] = (0.0, 0.7)  # slope along the car (°)
    roll: tuple[float, float] = (-1.0, 1.5)  # slope across it: roads fall to the kerb (°)

    def patch(self, l: float, w: float, h: float, rng: np.random.Generator, pad: float = 1.5
              ) -> np.ndarray:
        """(4, 3) corners of a ground patch under a box, its object frame."""
        off = rng.normal(*self.offset)
        tx, ty = (math.tan(math.radians(rng.normal(*a))) for a in (self.pitch, self.roll))
        xy = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * [l / 2 + pad, w / 2 + pad]
        return np.c_[xy, -h / 2 + off + xy[:, 0] * tx + xy[:, 1] * ty]


def track_seed(seq: int, track_id: int) -> int:
    """The car seed of a real track (stable across runs and machines)."""
    return zlib.crc32(f"kitti:{seq}:{track_id}".encode())


def replay_scene(rows: list[TrackRow], calib: Calib, seq: int, lidar: LidarModel,
                 ground: GroundUnderBox = GroundUnderBox(), draw: int = 0
                 ) -> tuple[RayScene, dict[int, TrackRow]]:
    """The scene of one real frame's labelled objects (DontCare rows are skipped); ``draw``
    redraws each car's paint and the ground under it (the shape stays the track's).

    Returns:
        the scene and its geometry id → label row for every object placed.
    """
    rs = RayScene()
    placed: dict[int, TrackRow] = {}
    bottoms = []
    for r in rows:
        if r.type == "DontCare":
            continue
        pose = object_to_velo(r, calib)
        bottom = pose[:3, 3] - pose[:3, 2] * r.h / 2
        bottoms.append(bottom[2])
        if r.type in CAR_TYPES:
            seed = track_seed(seq, r.track_id)
            car = generate_car(seed, dims=(r.l, r.w, r.h),
                               style="van" if r.type == "Van" else None)
            paint = lidar.returns.draw_paint(np.random.default_rng([seed, 1, draw]))
            placed[rs.add_car(car, pose, paint)] = r
            g = ground.patch(r.l, r.w, r.h, np.random.default_rng([seed, r.frame, 2, draw]))
            rs.add(transform(g, pose), np.array([[0, 1, 2], [0, 2, 3]]), GROUND)
        else:
            for v, t in _thin_object(r):
                placed[rs.add(transform(v, pose), t, OTHER)] = r
    z = min(bottoms) - 0.1 if bottoms else -lidar.height
    rs.add_ground(z)
    return rs, placed


def _thin_object(r: TrackRow) -> list[tuple[np.ndarray, np.ndarray]]:
    """Meshes (object frame) of a labelled object that is not a car: a person is a column
    0.4 m across (a solid box of the label would hide what a real person's outline does
    not), a cyclist that column on a bike 6 cm thick, anything else its box."""
    if r.type in ("Pedestrian", "Person_sitting", "Cyclist"):
        th = np.linspace(0.0, 2 * np.pi, 12, endpoint=False)
        ring = np.c_[0.2 * np.cos(th), 0.2 * np.sin(th)]
        z0 = -r.h / 2 + (0.5 if r.type == "Cyclist" else 0.0)  # a rider sits on the saddle
        v = np.r_[np.c_[ring, np.full(12, z0)], np.c_[ring, np.full(12, r.h / 2)],
                  [[0, 0, z0], [0, 0, r.h / 2]]]
        j = np.arange(12)
        k = (j + 1) % 12
        t = np.r_[np.c_[j, k, j + 12], np.c_[k, k + 12, j + 12],
                  np.c_[np.full(12, 24), k, j], np.c_[np.full(12, 25), j + 12, k + 12]]
        parts = [(v, t)]
        if r.type == "Cyclist":
            parts.append(box_mesh([-r.l / 2, -0.03, -r.h / 2], [r.l / 2, 0.03, -r.h / 2 + 1.0]))
        return parts
    dims = np.array([r.l, r.w, r.h])
    return [box_mesh(-dims / 2, dims / 2)]


def replay_scan(rows: list[TrackRow], calib: Calib, seq: int, lidar: LidarModel,
                rng: np.random.Generator, x_min: float | None = None, draw: int = 0
                ) -> np.ndarray:
    """(N, 4) float32 simulated scan of one real frame; ``x_min`` keeps only x > x_min (0000
    in ../shared holds the front half of each scan only)."""
    rs, _ = replay_scene(rows, calib, seq, lidar, draw=draw)
    pts, _ = rs.cast(lidar.rays(), lidar, rng)
    if x_min is not None:
        pts = pts[pts[:, 0] > x_min]
    return pts


def sensor_bearing(row: TrackRow, calib: Calib) -> float:
    """Where the sensor is seen from the car, degrees in the object frame: 0 ahead of the car
    (its front in view), ±90 beside it, ±180 behind it."""
    inv = np.linalg.inv(object_to_velo(row, calib))
    return math.degrees(math.atan2(inv[1, 3], inv[0, 3]))
