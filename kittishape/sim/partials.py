"""Partial observations of one car: 16 lidar-like views along a trajectory, or 16 depth views.

- ``lidar``: the car drives past the HDL-64E model along a plausible relative trajectory
  (5–45 m, 0.2 s apart); each view is the ring-structured, sparse set of returns KITTI gives.
- ``depth``: the paper's (PCN's) dense partials: a 160 × 120 depth image from a random viewpoint
  on a sphere around the car, back-projected.

All views are in the car's normalised object frame (centre, heading x, z up, / box diagonal) with
no pose disturbance: that is applied at load time (:mod:`kittishape.datasets.simcars`).
"""

from __future__ import annotations

import math

import numpy as np

from kittishape.geometry.boxes import transform
from kittishape.sim.lidar import LidarModel, RayScene
from kittishape.sim.scene import pose_matrix
from kittishape.sim.shapes import CarMesh

N_VIEWS = 16


def lidar_views(car: CarMesh, rng: np.random.Generator, n_views: int = N_VIEWS,
                lidar: LidarModel = LidarModel(), min_points: int = 4,
                max_points: int = 4096) -> list[np.ndarray]:
    """Lidar partials along one relative trajectory (list of (k_i, 3) float32, normalised)."""
    l, w, h = car.dims
    diag = math.sqrt(l * l + w * w + h * h)
    for attempt in range(20):
        far = 45.0 if attempt < 10 else 20.0
        d0 = 5.0 + (far - 5.0) * rng.random() ** 0.8  # KITTI cars are mostly 10-45 m away
        b0 = rng.uniform(-math.pi, math.pi)
        p = np.array([d0 * math.cos(b0), d0 * math.sin(b0)])
        yaw = rng.uniform(-math.pi, math.pi)
        speed = rng.uniform(0.0, 8.0)
        yaw_rate = rng.normal(0.0, 0.15)
        views = []
        for _ in range(n_views):
            m = pose_matrix(p[0], p[1], -lidar.height + h / 2, yaw)
            rs = RayScene()
            rs.add(transform(car.vertices, m), car.triangles)
            bearing = math.atan2(p[1], p[0])
            half = math.atan2(diag / 2 + 0.3, max(np.linalg.norm(p) - diag / 2, 0.5))
            pts, _ = rs.cast(lidar.directions((bearing - half, bearing + half)), lidar, rng)
            obj = transform(pts[:, :3].astype(np.float64), np.linalg.inv(m)) / diag
            if len(obj) > max_points:
                obj = obj[rng.choice(len(obj), max_points, replace=False)]
            views.append(obj.astype(np.float32))
            p = p + 0.2 * speed * np.array([math.cos(yaw), math.sin(yaw)])
            yaw += 0.2 * yaw_rate
        if min(len(v) for v in views) >= min_points:
            return views
    raise RuntimeError(f"car {car.seed}: no trajectory with {min_points}+ points per view")


def depth_views(car: CarMesh, rng: np.random.Generator, n_views: int = N_VIEWS,
                size: tuple[int, int] = (160, 120), max_points: int = 2048) -> list[np.ndarray]:
    """Dense depth-image partials from random viewpoints (list of (k_i, 3) float32, normalised)."""
    import open3d as o3d

    l, w, h = car.dims
    diag = math.sqrt(l * l + w * w + h * h)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(car.vertices.astype(np.float32), car.triangles.astype(np.uint32))
    views = []
    for _ in range(n_views):
        az, el = rng.uniform(0, 2 * math.pi), math.radians(rng.uniform(0.0, 35.0))
        r = rng.uniform(1.4, 1.9) * diag
        eye = [r * math.cos(el) * math.cos(az), r * math.cos(el) * math.sin(az), r * math.sin(el)]
        rays = scene.create_rays_pinhole(fov_deg=45.0, center=[0, 0, 0], eye=eye, up=[0, 0, 1],
                                         width_px=size[0], height_px=size[1])
        ans = scene.cast_rays(rays)
        t = ans["t_hit"].numpy().reshape(-1)
        rv = rays.numpy().reshape(-1, 6)
        ok = np.isfinite(t)
        pts = rv[ok, :3] + rv[ok, 3:] * t[ok, None]
        if len(pts) > max_points:
            pts = pts[rng.choice(len(pts), max_points, replace=False)]
        views.append((pts / diag).astype(np.float32))
    return views
