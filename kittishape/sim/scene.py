"""Driving scenes over time: an ego vehicle and cars that drive, turn and park, at 10 Hz.

World frame: x along the road, y to the left, z up, ground at z = 0. The velodyne sits 1.73 m
above the ego's ground position, so in the velodyne frame the ground is at z = −1.73.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from kittishape.sim.lidar import LidarModel, RayScene
from kittishape.sim.shapes import CarMesh, generate_car

DT = 0.1  # seconds between frames (10 Hz)


@dataclass
class Actor:
    """A car and its trajectory: per frame (x, y, yaw) on the ground, world frame."""

    track_id: int
    car: CarMesh
    poses: np.ndarray  # (F, 3)
    kind: str
    paint: float = 3e4  # the paint's return strength (:class:`~kittishape.sim.lidar.ReturnModel`)


@dataclass
class Scene:
    ego: np.ndarray  # (F, 3) x, y, yaw of the ego on the ground
    actors: list[Actor]
    buildings: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)

    @property
    def n_frames(self) -> int:
        return len(self.ego)


def _integrate(x: float, y: float, yaw: float, speed: float, yaw_rate: np.ndarray
               ) -> np.ndarray:
    out = np.zeros((len(yaw_rate), 3))
    for k, w in enumerate(yaw_rate):
        out[k] = (x, y, yaw)
        x += speed * DT * math.cos(yaw)
        y += speed * DT * math.sin(yaw)
        yaw += w * DT
    return out


def make_scene(n_frames: int, n_cars: int, seed: int, lidar: LidarModel | None = None,
               make_car: Callable[[int, int], CarMesh] | None = None) -> Scene:
    """A random but plausible scene: cars ahead, oncoming and turning at 5–60 m, and rows of
    parked cars along both kerbs (:func:`~kittishape.sim.partials.parked_gap`), which hide
    each other as real parked rows do.

    ``make_car(i, seed)``: the i-th car from its seed [default: the procedural car of that
    seed]; the scene's random stream is the same whichever builds the cars."""
    from kittishape.sim.partials import parked_gap

    returns = (lidar or LidarModel()).returns
    rng = np.random.default_rng(seed)
    ego_speed = rng.choice([0.0, rng.uniform(3.0, 12.0)], p=[0.3, 0.7])
    ego = _integrate(0.0, 0.0, 0.0, ego_speed, np.zeros(n_frames))
    actors: list[Actor] = []
    kinds = ["parked", "ahead", "parked", "oncoming", "parked", "turning", "parked", "ahead"]
    taken: list[tuple[float, float]] = []
    rows: dict[int, tuple[float, float, float]] = {}  # kerb side → (x, lateral, length) last
    for i in range(n_cars):
        kind = kinds[i % len(kinds)] if i < len(kinds) else str(rng.choice(kinds))
        car_seed = int(rng.integers(1 << 30))
        car = make_car(i, car_seed) if make_car is not None else generate_car(car_seed)
        paint = returns.draw_paint(rng)
        rate = np.zeros(n_frames)
        if kind == "parked":  # the next car of a row along a kerb, bumper gaps as KITTI's
            side = int(rng.choice([-1, 1]))
            if side in rows:
                px, lane, pl = rows[side]
                x0 = px + (pl + car.dims[0]) / 2 + parked_gap(rng)
            else:
                # the right kerb beside the ego's lane, the left one beyond the oncoming lane
                lane = -rng.uniform(3.0, 4.0) if side < 0 else rng.uniform(6.0, 7.0)
                x0 = ego[0, 0] + rng.uniform(5.0, 20.0)
            rows[side] = (x0, lane, car.dims[0])
            yaw = rng.choice([0.0, math.pi]) + rng.normal(0, 0.03)
            taken.append((x0, lane))
            actors.append(Actor(i + 1, car, _integrate(x0, lane, yaw, 0.0, rate), kind, paint))
            continue
        for _ in range(50):
            dist = rng.uniform(5.0, 60.0)
            if kind == "ahead":
                lane, yaw, v = 0.0, 0.0, max(ego_speed + rng.normal(0, 2), 0)
            elif kind == "oncoming":
                lane, yaw, v = 3.5, math.pi, rng.uniform(4.0, 12.0)
            else:  # turning: drives on a side lane and turns off with a constant yaw rate
                lane = float(rng.choice([0.0, 3.5]))
                yaw, v = (0.0 if lane == 0.0 else math.pi), 5.0
                k0 = int(rng.integers(0, max(n_frames // 2, 1)))
                rate[k0:k0 + 15] = rng.choice([-1, 1]) * math.radians(rng.uniform(30, 60))
            x0 = ego[0, 0] + dist
            if all(abs(x0 - a) > 7.0 or abs(lane - b) > 2.0 for a, b in taken):
                break
        taken.append((x0, lane))
        actors.append(Actor(i + 1, car, _integrate(x0, lane, yaw, v, rate), kind, paint))
    buildings = []
    for side in (-1, 1):  # facades along the road give the upper beams something to hit
        x = -40.0
        while x < 140.0:
            lx, ly, hz = rng.uniform(8, 25), rng.uniform(6, 12), rng.uniform(4, 12)
            y0 = side * rng.uniform(12.0, 20.0)
            lo = np.array([x, y0 if side > 0 else y0 - ly, 0.0])
            buildings.append((lo, lo + [lx, ly, hz]))
            x += lx + rng.uniform(2, 10)
    return Scene(ego, actors, buildings)


def pose_matrix(x: float, y: float, z: float, yaw: float) -> np.ndarray:
    """(4, 4) rigid transform: rotation yaw about z, then translation."""
    c, s = math.cos(yaw), math.sin(yaw)
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    m[:3, 3] = (x, y, z)
    return m


def car_to_velo(scene: Scene, actor: Actor, frame: int, lidar: LidarModel) -> np.ndarray:
    """(4, 4) metric object frame of an actor → velodyne frame at ``frame``."""
    ex, ey, eyaw = scene.ego[frame]
    world_velo = pose_matrix(ex, ey, lidar.height, eyaw)
    ax, ay, ayaw = actor.poses[frame]
    world_obj = pose_matrix(ax, ay, actor.car.dims[2] / 2, ayaw)
    return np.linalg.inv(world_velo) @ world_obj


def render_frame(scene: Scene, frame: int, lidar: LidarModel, rng: np.random.Generator
                 ) -> tuple[np.ndarray, dict[int, int], dict[int, np.ndarray]]:
    """Simulate one scan.

    Returns:
        scan (N, 4) float32; points hitting each actor {track_id: count}; and each actor's
        (4, 4) object → velodyne pose.
    """
    from kittishape.geometry.boxes import transform
    from kittishape.sim.lidar import OTHER
    from kittishape.sim.shapes import box_mesh

    rs = RayScene()
    rs.add_ground(-lidar.height)
    ex, ey, eyaw = scene.ego[frame]
    velo_world = np.linalg.inv(pose_matrix(ex, ey, lidar.height, eyaw))
    for lo, hi in scene.buildings:
        v, t = box_mesh(lo, hi)
        rs.add(transform(v, velo_world), t, OTHER)
    gid_to_track, poses = {}, {}
    for a in scene.actors:
        m = car_to_velo(scene, a, frame, lidar)
        poses[a.track_id] = m
        if np.linalg.norm(m[:2, 3]) > lidar.max_range + 5:
            continue
        gid_to_track[rs.add_car(a.car, m, a.paint)] = a.track_id
    pts, gid = rs.cast(lidar.rays(), lidar, rng)
    counts = {a.track_id: 0 for a in scene.actors}
    for g, n in zip(*np.unique(gid, return_counts=True)):
        if int(g) in gid_to_track:
            counts[gid_to_track[int(g)]] = int(n)
    return pts, counts, poses
