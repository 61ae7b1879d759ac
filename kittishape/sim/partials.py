"""Partial observations of one car: 16 lidar-like views along a trajectory, or 16 depth views.

- ``lidar``: the car drives past the HDL-64E model along a relative trajectory placed as KITTI's
  labelled cars are (distance, lateral offset and heading from the fit in :data:`KITTI_PLACEMENT`),
  on the road, often in a row of parked cars that hide part of it; each view is the
  ring-structured, sparse set of returns KITTI gives (the calibrated sensor of
  :mod:`kittishape.sim.lidar`: its beams, paint drawn per car, windows that let rays through).
  Beside the car's own returns a view keeps its *context*: the returns of the road and the
  neighbours within :data:`CONTEXT_MARGIN` of the box, which a tracker box's crop lets in.
- ``depth``: the paper's (PCN's) dense partials: a 160 × 120 depth image from a random viewpoint
  on a sphere around the car, back-projected.

All views are in the car's normalised object frame (centre, heading x, z up, / box diagonal) with
no pose disturbance: that is applied at load time (:mod:`kittishape.datasets.simcars`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from kittishape.geometry.boxes import transform
from kittishape.sim.lidar import GROUND, LidarModel, RayScene
from kittishape.sim.scene import pose_matrix
from kittishape.sim.shapes import CarMesh, generate_car

N_VIEWS = 16
CONTEXT_MARGIN = 0.4  # metres around the box: the crop margin plus what a tracker box's error adds

# Where KITTI's labelled cars are (all 27 300 Car rows of the 21 tracking training sequences):
# distance quantiles (m), lateral offset |x| quantiles (m), share of headings within 15° of the
# ego's axis, share of parked-row neighbours (bumper gap quantiles, m)
KITTI_PLACEMENT = {
    "distance_q": ((0.05, 6.6), (0.10, 10.0), (0.25, 17.9), (0.50, 28.6), (0.75, 41.4),
                   (0.90, 55.1), (0.95, 63.2)),
    "lateral_q": ((0.10, 0.8), (0.25, 2.9), (0.50, 4.5), (0.75, 8.9), (0.90, 16.7)),
    "parallel": 0.8,
    "gap_q": ((0.10, 0.77), (0.25, 1.73), (0.50, 3.5), (0.75, 7.57), (0.90, 16.2)),
}
NEIGHBOURS_P = (0.45, 0.35, 0.20)  # 0, 1 or 2 cars in the row with the target
LANE_P = 0.35  # a car in the next lane, between the target and the sensor's side of the road


@dataclass
class LidarView:
    """One lidar view of a car (normalised object frame of the true box).

    Attributes:
        points: (k, 3) float32, the car's own returns.
        context: (c, 3) float32, other returns within :data:`CONTEXT_MARGIN` of the box.
        distance: metres from the sensor to the box centre.
        bearing: where the sensor is seen from the car, degrees (0 ahead, ±180 behind).
        visible: own returns with the neighbours there over without them (1: unoccluded).
    """

    points: np.ndarray
    context: np.ndarray
    distance: float
    bearing: float
    visible: float


def _quantile_draw(q: tuple[tuple[float, float], ...], u: float) -> float:
    """Inverse of a piecewise-linear CDF through quantile pairs (extrapolated flat)."""
    p, v = zip(*q)
    return float(np.interp(u, p, v))


def parked_gap(rng: np.random.Generator) -> float:
    """Bumper gap (m) between neighbours of a parked row: the shortest 40% of KITTI's gaps
    between cars one behind the other (the rest are moving traffic's following distances)."""
    return _quantile_draw(KITTI_PLACEMENT["gap_q"], 0.4 * rng.random())


def lidar_trajectory(car: CarMesh, rng: np.random.Generator, n_views: int = N_VIEWS,
                     lidar: LidarModel = LidarModel(), min_points: int = 4,
                     max_points: int = 4096, far: float = 60.0,
                     neighbours: tuple[float, ...] = NEIGHBOURS_P, lane: float = LANE_P
                     ) -> list[LidarView]:
    """Lidar views along one relative trajectory, with context and occluding neighbours: 0–2
    cars in a row with the target (``neighbours``: their probabilities), and with probability
    ``lane`` one more in the next lane on the sensor's side, level with it give or take 8 m;
    they move with the target. Their shares were set so that the views' visible shares match
    how often KITTI labels cars occluded (docs/history.md)."""
    l, w, h = car.dims
    diag = math.sqrt(l * l + w * w + h * h)
    paint = lidar.returns.draw_paint(rng)
    kp = KITTI_PLACEMENT
    for attempt in range(20):
        reach = far if attempt < 10 else 20.0
        d0 = min(max(_quantile_draw(kp["distance_q"], rng.random()), 5.0), reach)
        lat = min(_quantile_draw(kp["lateral_q"], rng.random()), d0 * 0.9)
        side = 1.0 if rng.random() < 0.5 else -1.0
        ahead = 1.0 if rng.random() < 0.9 else -1.0  # KITTI labels the camera's view: ahead
        p = np.array([ahead * math.sqrt(max(d0 * d0 - lat * lat, 0.0)), side * lat])
        if rng.random() < kp["parallel"]:
            yaw = rng.choice([0.0, math.pi]) + math.radians(rng.normal(0.0, 4.0))
        else:
            yaw = rng.uniform(-math.pi, math.pi)
        speed = rng.uniform(0.0, 8.0)
        yaw_rate = rng.normal(0.0, 0.15)
        k = int(rng.choice(len(neighbours), p=np.asarray(neighbours) / sum(neighbours)))
        others = []  # (car, offset along the target's heading, across it towards the sensor, paint)
        first = 1.0 if rng.random() < 0.5 else -1.0
        for j in range(k):  # one ahead of it or behind, a second on the other end
            nb = generate_car(int(rng.integers(1 << 30)))
            gap = parked_gap(rng)
            sign = first if j == 0 else -first
            others.append((nb, sign * ((l + nb.dims[0]) / 2 + gap), 0.0,
                           lidar.returns.draw_paint(rng)))
        if rng.random() < lane:
            nb = generate_car(int(rng.integers(1 << 30)))
            others.append((nb, rng.uniform(-8.0, 8.0), rng.uniform(2.5, 3.5),
                           lidar.returns.draw_paint(rng)))
        views = []
        for _ in range(n_views):
            views.append(_view(car, paint, others, p, yaw, diag, lidar, rng, max_points))
            p = p + 0.2 * speed * np.array([math.cos(yaw), math.sin(yaw)])
            yaw += 0.2 * yaw_rate
        if min(len(v.points) for v in views) >= min_points:
            return views
    raise RuntimeError(f"car {car.seed}: no trajectory with {min_points}+ points per view")


def _view(car: CarMesh, paint: float, others: list, p: np.ndarray, yaw: float, diag: float,
          lidar: LidarModel, rng: np.random.Generator, max_points: int) -> LidarView:
    h = car.dims[2]
    m = pose_matrix(p[0], p[1], -lidar.height + h / 2, yaw)
    dist = float(np.linalg.norm(p))
    bearing = math.atan2(p[1], p[0])
    half = math.atan2(diag / 2 + 0.3 + CONTEXT_MARGIN, max(dist - diag / 2, 0.5))
    rays = lidar.rays((bearing - half, bearing + half))
    rs = RayScene()
    target = rs.add_car(car, m, paint)
    c, s = math.cos(yaw), math.sin(yaw)
    toward = -1.0 if (p[1] * c - p[0] * s) < 0 else 1.0  # the sensor's side of the target
    for nb, off, across, nb_paint in others:
        q = p + off * np.array([c, s]) - toward * across * np.array([-s, c])
        rs.add_car(nb, pose_matrix(q[0], q[1], -lidar.height + nb.dims[2] / 2, yaw), nb_paint)
    z = -lidar.height
    rs.add(np.array([[p[0] - 20, p[1] - 20, z], [p[0] + 20, p[1] - 20, z],
                     [p[0] + 20, p[1] + 20, z], [p[0] - 20, p[1] + 20, z]]),
           np.array([[0, 1, 2], [0, 2, 3]]), GROUND)
    pts, oid = rs.cast(rays, lidar, rng)
    obj = transform(pts[:, :3].astype(np.float64), np.linalg.inv(m))
    own = oid == target
    near = np.all(np.abs(obj) <= np.asarray(car.dims) / 2 + CONTEXT_MARGIN, axis=1) & ~own
    visible = 1.0
    if others:  # the same rays at the car alone: how much of it the neighbours hide
        alone = RayScene()
        alone.add_car(car, m, paint)
        h_alone = alone.hits(rays, lidar)
        n_alone = int(np.isfinite(h_alone["t"]).sum() + np.isfinite(h_alone["glass_t"]).sum())
        h_all = rs.hits(rays, lidar)
        n_all = int(((h_all["oid"] == target) & np.isfinite(h_all["t"])).sum()
                    + ((h_all["glass_oid"] == target) & np.isfinite(h_all["glass_t"])).sum())
        visible = n_all / max(n_alone, 1)
    car_pts = obj[own] / diag
    if len(car_pts) > max_points:
        car_pts = car_pts[rng.choice(len(car_pts), max_points, replace=False)]
    sensor = np.linalg.inv(m)[:2, 3]
    return LidarView(car_pts.astype(np.float32), (obj[near] / diag).astype(np.float32), dist,
                     math.degrees(math.atan2(sensor[1], sensor[0])), float(min(visible, 1.0)))


def lidar_views(car: CarMesh, rng: np.random.Generator, n_views: int = N_VIEWS,
                lidar: LidarModel = LidarModel(), min_points: int = 4,
                max_points: int = 4096) -> list[np.ndarray]:
    """The car's own returns of :func:`lidar_trajectory` (list of (k_i, 3) float32,
    normalised), with no neighbours (clean partials: the evaluation's and the paper's)."""
    return [v.points for v in lidar_trajectory(car, rng, n_views, lidar, min_points, max_points,
                                               neighbours=(1.0,), lane=0.0)]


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
