"""A spinning lidar shaped like KITTI's Velodyne HDL-64E, ray cast with open3d.

64 beams over +2° … −24.8° (upper block of 32 at ~1/3°, lower block of 32 at ~1/2°, as the
HDL-64E), 0.17° azimuth step (2118 columns), mounted 1.73 m above the ground, Gaussian range
noise, random and range-dependent dropout, 80 m maximum range. Rays are cast in the velodyne
frame against every mesh in the scene, so cars occlude each other and the ground.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class LidarModel:
    """Sensor parameters (degrees, metres)."""

    elev_top: float = 2.0
    elev_split: tuple[float, float] = (-8.33, -8.87)  # end of the upper block, start of the lower
    elev_bottom: float = -24.8
    az_step: float = 0.17
    height: float = 1.73  # above the ground
    max_range: float = 80.0
    min_range: float = 2.0
    range_noise: float = 0.02  # σ, metres
    dropout: float = 0.03  # random loss
    far_dropout: float = 0.1  # extra loss at max range (linear in range)

    @property
    def elevations(self) -> np.ndarray:
        """(64,) beam elevations in degrees, top first."""
        up = np.linspace(self.elev_top, self.elev_split[0], 32)
        lo = np.linspace(self.elev_split[1], self.elev_bottom, 32)
        return np.concatenate([up, lo])

    def directions(self, az_range: tuple[float, float] | None = None) -> np.ndarray:
        """Unit ray directions, (64 · A, 3) float32, for azimuths in ``az_range`` (radians)."""
        if az_range is None:
            az = np.radians(np.arange(0.0, 360.0, self.az_step))
        else:
            step = np.radians(self.az_step)
            k0, k1 = np.floor(az_range[0] / step), np.ceil(az_range[1] / step)
            az = np.arange(k0, k1 + 1) * step
        el = np.radians(self.elevations)
        e, a = np.meshgrid(el, az, indexing="ij")
        return np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)],
                        -1).reshape(-1, 3).astype(np.float32)


class RayScene:
    """Triangle meshes in the velodyne frame, with a cast that returns lidar points."""

    def __init__(self) -> None:
        import open3d as o3d

        self._o3d = o3d
        self.scene = o3d.t.geometry.RaycastingScene()
        self.ids: list[int] = []

    def add(self, vertices: np.ndarray, triangles: np.ndarray) -> int:
        """Add a mesh (velodyne-frame vertices); returns its geometry id."""
        gid = self.scene.add_triangles(np.ascontiguousarray(vertices, np.float32),
                                       np.ascontiguousarray(triangles, np.uint32))
        self.ids.append(gid)
        return gid

    def add_ground(self, z: float, half: float = 120.0) -> int:
        v = np.array([[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]])
        return self.add(v, np.array([[0, 1, 2], [0, 2, 3]]))

    def cast(self, dirs: np.ndarray, lidar: LidarModel, rng: np.random.Generator
             ) -> tuple[np.ndarray, np.ndarray]:
        """Cast rays from the origin.

        Returns:
            points (K, 4) float32 (x, y, z, reflectance) and the geometry id hit by each (K,).
        """
        rays = np.concatenate([np.zeros_like(dirs), dirs], axis=1)
        ans = self.scene.cast_rays(self._o3d.core.Tensor(rays))
        t = ans["t_hit"].numpy()
        gid = ans["geometry_ids"].numpy().astype(np.int64)
        hit = np.isfinite(t) & (t <= lidar.max_range) & (t >= lidar.min_range)
        p_drop = lidar.dropout + lidar.far_dropout * np.clip(t / lidar.max_range, 0, 1)
        hit &= rng.random(len(t)) >= np.where(np.isfinite(p_drop), p_drop, 1.0)
        r = t[hit] + rng.normal(0.0, lidar.range_noise, hit.sum())
        pts = dirs[hit] * r[:, None]
        refl = np.clip(rng.normal(0.3, 0.12, len(pts)), 0.0, 1.0)
        return np.c_[pts, refl].astype(np.float32), gid[hit]
