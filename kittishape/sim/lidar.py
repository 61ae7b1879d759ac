"""A spinning lidar measured on KITTI's Velodyne HDL-64E, ray cast with open3d.

The beams are KITTI's own (``docs/design.md``, "The simulator"): every KITTI point lies on one of
64 cones ``z = r_xy · tan(elevation) + z0`` (residual 0.4 mm), so each beam is cast from
``(0, 0, z0)`` at its elevation; the 64 pairs below were fitted to scans of tracking sequences
0000 and 0012 (the two agree within 0.01° and 1 mm). Azimuth: KITTI's firing step is 0.18° with
one half step every ~6.8 firings (6.0 returns per degree on a solid target), reproduced here.
Mounted 1.73 m above the ground, 80 m maximum range (KITTI clips there), Gaussian range noise.

Whether a ray that hits a surface gives a return depends on what it hits
(:class:`ReturnModel`): each triangle carries a surface class (paint, its strength drawn per car;
glass, which mostly lets the ray through; tyres; the road), and the detection probability falls
with strength × cos^k(incidence) / range², as a pulse lidar's received power does (glossy paint
and glass falling faster with incidence than rough surfaces).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

SIM_VERSION = "sim-v3"  # the simulator's identity: part of every cache key that holds its output

# (elevation °, cone apex height m) of the 64 beams, top first: fitted to KITTI scans
HDL64E_ELEVATIONS = (
    1.937, 1.574, 1.305, 0.872, 0.579, 0.181, -0.089, -0.452, -0.803, -1.201, -1.494, -1.833,
    -2.208, -2.547, -2.874, -3.236, -3.539, -3.936, -4.216, -4.588, -4.914, -5.251, -5.611,
    -5.958, -6.329, -6.676, -6.999, -7.287, -7.679, -8.058, -8.310, -8.711, -9.026, -9.573,
    -10.063, -10.471, -10.957, -11.599, -12.115, -12.562, -13.041, -13.485, -14.049, -14.597,
    -15.190, -15.657, -16.177, -16.553, -17.188, -17.732, -18.323, -18.797, -19.320, -19.735,
    -20.223, -20.783, -21.312, -21.935, -22.438, -22.857, -23.322, -23.972, -24.502, -25.001)
HDL64E_BEAM_Z = (
    0.2091, 0.2086, 0.2083, 0.2077, 0.2073, 0.2068, 0.2065, 0.2060, 0.2056, 0.2051, 0.2048,
    0.2044, 0.2040, 0.2036, 0.2032, 0.2028, 0.2025, 0.2021, 0.2018, 0.2015, 0.2011, 0.2008,
    0.2005, 0.2002, 0.1998, 0.1995, 0.1993, 0.1990, 0.1987, 0.1984, 0.1981, 0.1978, 0.1258,
    0.1254, 0.1251, 0.1248, 0.1244, 0.1239, 0.1236, 0.1232, 0.1229, 0.1227, 0.1223, 0.1218,
    0.1217, 0.1213, 0.1209, 0.1206, 0.1204, 0.1201, 0.1196, 0.1194, 0.1191, 0.1187, 0.1186,
    0.1178, 0.1174, 0.1176, 0.1174, 0.1172, 0.1169, 0.1167, 0.1159, 0.1162)

# surface classes a triangle can carry (RayScene.add); reflectivities in ReturnModel
PAINT, GLASS, TYRE, GROUND, OTHER, INTERIOR = 0, 1, 2, 3, 4, 5


@dataclass(frozen=True)
class ReturnModel:
    """Which hits give a return.

    A hit at incidence θ and range r on a surface of return strength ``a`` returns with
    probability ``(1 − dropout) · (1 − exp(−a · cos^k θ / (r / 10 m)²))``: a pulse lidar
    detects when the received power (∝ reflectivity · cos θ / r², for a rough surface) clears
    a threshold, and the threshold's noise makes it gradual. Glossy surfaces (car paint and
    glass: a clear coat mirrors light away unless it meets it square on) fall off faster
    with incidence (``k = glossy_power``) than rough ones (the road, tyres, a cabin's inside,
    anything else: ``k = 1``). Paint's strength is drawn per car (log-normal: cars are black,
    grey or white). Glass mostly transmits: a ray a pane does not return goes on into the
    cabin (:class:`RayScene`). Fitted to KITTI 0000 (docs/history.md).
    """

    glossy_power: float = 2.66
    paint_log_mean: float = 8.5  # log strength: most paint returns at any range to 80 m, ...
    paint_log_sd: float = 4.0  # ... a third of cars (dark) lose their oblique panels
    glass: float = 0.042  # strengths of the other classes
    tyre: float = 0.95
    ground: float = 3000.0
    other: float = 3000.0
    interior: float = 3000.0
    dropout: float = 0.0  # random loss of any return
    no_returns: bool = False  # every hit returns (geometry only)
    # sim-v2's loss instead (a share lost at 0 m, one more at 80 m, linear; the same for every
    # surface): kept to measure the old simulator beside the new one
    range_dropout: tuple[float, float] | None = None

    def draw_paint(self, rng: np.random.Generator) -> float:
        """One car's paint strength."""
        return float(math.exp(rng.normal(self.paint_log_mean, self.paint_log_sd)))

    def strength(self, kind: np.ndarray, paint: np.ndarray) -> np.ndarray:
        """(K,) return strength of hits of surface classes ``kind`` on meshes painted
        ``paint``."""
        fixed = np.array([0.0, self.glass, self.tyre, self.ground, self.other, self.interior])
        return np.where(kind == PAINT, paint, fixed[kind])

    def p_return(self, kind: np.ndarray, strength: np.ndarray, cos_inc: np.ndarray,
                 rng_m: np.ndarray) -> np.ndarray:
        """(K,) probability of a return."""
        if self.no_returns:
            return np.ones_like(rng_m)
        if self.range_dropout is not None:
            d0, d1 = self.range_dropout
            return 1.0 - d0 - d1 * np.clip(rng_m / 80.0, 0.0, 1.0)
        glossy = (kind == PAINT) | (kind == GLASS)
        c = np.clip(cos_inc, 1e-3, 1.0)
        s = strength * np.where(glossy, c ** self.glossy_power, c) / (rng_m / 10.0) ** 2
        return (1.0 - self.dropout) * (1.0 - np.exp(-s))


@dataclass(frozen=True)
class LidarModel:
    """Sensor parameters (degrees, metres)."""

    elevation_deg: tuple[float, ...] = HDL64E_ELEVATIONS
    beam_z: tuple[float, ...] = HDL64E_BEAM_Z
    az_step: float = 0.18
    half_step_every: float = 6.78  # firings per half step (0: a uniform grid)
    height: float = 1.73  # velodyne origin above the ground
    max_range: float = 80.0
    min_range: float = 2.0
    range_noise: float = 0.02  # σ, metres
    returns: ReturnModel = field(default_factory=ReturnModel)

    @classmethod
    def sim_v2(cls, dropout: float = 0.03, far_dropout: float = 0.1) -> LidarModel:
        """The simulator's sensor before its calibration (sim-v2): 64 beams spread evenly over
        +2° … −8.33° and −8.87° … −24.8° from the origin, a 0.17° azimuth step, any surface
        lost at ``dropout`` + ``far_dropout`` · range / 80 m (training data: 0.06, 0.25)."""
        el = np.r_[np.linspace(2.0, -8.33, 32), np.linspace(-8.87, -24.8, 32)]
        return cls(elevation_deg=tuple(float(e) for e in el), beam_z=(0.0,) * 64, az_step=0.17,
                   half_step_every=0.0,
                   returns=ReturnModel(range_dropout=(dropout, far_dropout)))

    @property
    def elevations(self) -> np.ndarray:
        """(64,) beam elevations in degrees, top first."""
        return np.asarray(self.elevation_deg, np.float64)

    def azimuths(self, az_range: tuple[float, float] | None = None) -> np.ndarray:
        """(A,) firing azimuths in radians, all around or those within ``az_range``."""
        step = self.az_step
        mean = step - (step / 2 / self.half_step_every if self.half_step_every else 0.0)
        n = math.ceil(360.0 / mean)
        j = np.arange(n)
        az = j * step - (step / 2 * np.floor(j / self.half_step_every)
                         if self.half_step_every else 0.0)
        az = np.radians(az[az < 360.0])
        if az_range is None:
            return az
        lo, hi = az_range
        rel = (az - lo) % (2 * math.pi)
        return np.sort(lo + rel[rel <= hi - lo])

    def rays(self, az_range: tuple[float, float] | None = None) -> np.ndarray:
        """(64 · A, 6) float32 rays (origin, unit direction) in the velodyne frame."""
        az = self.azimuths(az_range)
        el = np.radians(self.elevations)
        e, a = np.meshgrid(el, az, indexing="ij")
        d = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], -1)
        o = np.zeros_like(d)
        o[..., 2] = np.asarray(self.beam_z)[:, None]
        return np.concatenate([o, d], -1).reshape(-1, 6).astype(np.float32)

    def directions(self, az_range: tuple[float, float] | None = None) -> np.ndarray:
        """(64 · A, 3) float32 unit directions of :meth:`rays`."""
        return self.rays(az_range)[:, 3:]


class RayScene:
    """Triangle meshes in the velodyne frame, with a cast that returns lidar points.

    Glass is kept in a scene of its own: a ray that meets a window either returns from the
    pane or goes on through it (into the cabin, whose inner faces are ``INTERIOR`` hits, or out
    through the far window to whatever is behind the car), as lidar through real glass does.
    """

    def __init__(self) -> None:
        import open3d as o3d

        self._o3d = o3d
        self.scene = o3d.t.geometry.RaycastingScene()
        self.glass = o3d.t.geometry.RaycastingScene()
        self.ids: list[int] = []  # one per object added, in order
        self._obj = {"scene": {}, "glass": {}}  # open3d geometry id → object id, per scene
        self._kinds: dict[int, np.ndarray] = {}  # open3d id in ``scene`` → class per triangle
        self.paint: list[float] = []

    def add(self, vertices: np.ndarray, triangles: np.ndarray,
            kind: np.ndarray | int = OTHER, paint: float = 0.3) -> int:
        """Add a mesh (velodyne-frame vertices) with a surface class per triangle (or one for
        all) and the paint reflectivity its ``PAINT`` triangles have; returns its object id."""
        oid = len(self.ids)
        self.ids.append(oid)
        self.paint.append(float(paint))
        v = np.ascontiguousarray(vertices, np.float32)
        tri = np.asarray(triangles, np.uint32)
        kind = np.broadcast_to(np.asarray(kind, np.int8), (len(tri),))
        glass = kind == GLASS
        if (~glass).any():
            g = self.scene.add_triangles(v, np.ascontiguousarray(tri[~glass]))
            self._obj["scene"][g] = oid
            self._kinds[g] = np.ascontiguousarray(kind[~glass])
        if glass.any():
            self._obj["glass"][self.glass.add_triangles(v, np.ascontiguousarray(tri[glass]))] = oid
        return oid

    def add_car(self, car, pose: np.ndarray, paint: float) -> int:
        """Add a :class:`~kittishape.sim.shapes.CarMesh` placed by ``pose`` (object → velodyne)."""
        from kittishape.geometry.boxes import transform

        return self.add(transform(car.vertices, pose), car.triangles, car.surface_kinds(), paint)

    def add_ground(self, z: float, half: float = 120.0) -> int:
        v = np.array([[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]])
        return self.add(v, np.array([[0, 1, 2], [0, 2, 3]]), GROUND)

    def cast(self, rays: np.ndarray, lidar: LidarModel, rng: np.random.Generator
             ) -> tuple[np.ndarray, np.ndarray]:
        """Cast rays (:meth:`LidarModel.rays`; (K, 3) directions are cast from the origin).

        Returns:
            points (K', 4) float32 (x, y, z, reflectance) and the object id each came from (K').
        """
        pts, oid, _ = self.cast_hits(rays, lidar, rng)
        return pts, oid

    def _first(self, which: str, rays: np.ndarray) -> dict[str, np.ndarray]:
        scene = self.scene if which == "scene" else self.glass
        ans = scene.cast_rays(self._o3d.core.Tensor(rays))
        t = ans["t_hit"].numpy().astype(np.float64)
        gid = ans["geometry_ids"].numpy().astype(np.int64)
        ok = np.isfinite(t)
        oid = np.full(len(t), -1, np.int64)
        kind = np.full(len(t), GLASS if which == "glass" else OTHER, np.int8)
        prim = ans["primitive_ids"].numpy().astype(np.int64)
        for g in np.unique(gid[ok]):
            m = ok & (gid == g)
            oid[m] = self._obj[which][int(g)]
            if which == "scene":
                kind[m] = self._kinds[int(g)][prim[m]]
        normal = ans["primitive_normals"].numpy()
        facing = np.einsum("ij,ij->i", normal, rays[:, 3:])
        if which == "scene":  # a face seen from behind is the inside of a cabin panel
            kind[ok & (facing > 0) & (kind == PAINT)] = INTERIOR
        return {"t": t, "oid": oid, "kind": kind, "cos": np.abs(facing)}

    def hits(self, rays: np.ndarray, lidar: LidarModel) -> dict[str, np.ndarray]:
        """Every ray's first opaque hit and the first pane in front of it, within range,
        before the return model.

        Returns:
            ``ray`` (H,) index into ``rays``; ``t``, ``oid``, ``kind``, ``cos`` (H,) the opaque
            hit (range along the ray, object id, surface class, |cos| of the incidence; ``t``
            inf where the ray meets only glass); ``glass_t``, ``glass_oid``, ``glass_cos`` (H,)
            the pane it crosses first (``glass_t`` inf where none is in front of the hit).
        """
        rays = np.asarray(rays, np.float32)
        if rays.shape[1] == 3:
            rays = np.concatenate([np.zeros_like(rays), rays], axis=1)
        op = self._first("scene", rays)
        gl = self._first("glass", rays) if len(self._obj["glass"]) else None
        lo, hi = lidar.min_range, lidar.max_range
        t_op = np.where((op["t"] >= lo) & (op["t"] <= hi), op["t"], np.inf)
        if gl is None:
            t_gl = np.full(len(rays), np.inf)
        else:
            t_gl = np.where((gl["t"] >= lo) & (gl["t"] <= hi) & (gl["t"] < t_op), gl["t"], np.inf)
        idx = np.flatnonzero(np.isfinite(t_op) | np.isfinite(t_gl))
        out = {"ray": idx, "t": t_op[idx], "oid": op["oid"][idx], "kind": op["kind"][idx],
               "cos": op["cos"][idx], "glass_t": t_gl[idx]}
        out["glass_oid"] = gl["oid"][idx] if gl is not None else np.full(len(idx), -1)
        out["glass_cos"] = gl["cos"][idx] if gl is not None else np.zeros(len(idx))
        out["paint"] = np.asarray(self.paint + [0.0])[out["oid"]]
        return out

    def cast_hits(self, rays: np.ndarray, lidar: LidarModel, rng: np.random.Generator
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`cast`, and the surface class of each return (K')."""
        rays = np.asarray(rays, np.float32)
        if rays.shape[1] == 3:
            rays = np.concatenate([np.zeros_like(rays), rays], axis=1)
        h = self.hits(rays, lidar)
        rm = lidar.returns
        # a pane in front: it returns, or the ray goes on to the opaque hit behind it
        pane = np.isfinite(h["glass_t"])
        glass = np.full(len(pane), GLASS, np.int8)
        p_pane = np.where(pane, rm.p_return(glass, np.full(len(pane), rm.glass), h["glass_cos"],
                                            np.where(pane, h["glass_t"], 1.0)), 0.0)
        at_pane = rng.random(len(pane)) < p_pane
        rho = rm.strength(h["kind"], h["paint"])
        p_op = np.where(np.isfinite(h["t"]), rm.p_return(h["kind"], rho, h["cos"], np.where(
            np.isfinite(h["t"]), h["t"], 1.0)), 0.0)
        at_op = ~at_pane & (rng.random(len(pane)) < p_op)
        keep = at_pane | at_op
        t = np.where(at_pane, h["glass_t"], h["t"])[keep]
        kind = np.where(at_pane, GLASS, h["kind"])[keep].astype(np.int8)
        oid = np.where(at_pane, h["glass_oid"], h["oid"])[keep]
        inc = np.where(at_pane, h["glass_cos"], h["cos"])[keep]
        r = t + rng.normal(0.0, lidar.range_noise, len(t))
        ray = rays[h["ray"][keep]]
        pts = ray[:, :3] + ray[:, 3:] * r[:, None]
        refl = _reflectance(kind, inc, rng)
        return np.c_[pts, refl].astype(np.float32), oid, kind


# KITTI's reflectance (0000 / 0012): car points 0 for 56% (median 0, q75 0.23, q90 0.36), the
# road median 0.27; the network reads x, y, z only, so this is for the look of a scan
_REFLECTANCE = np.array([0.1, 0.03, 0.05, 0.27, 0.3, 0.1])


def _reflectance(kind: np.ndarray, cos_inc: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    base = _REFLECTANCE[kind] * (0.5 + 0.5 * np.clip(cos_inc, 0.0, 1.0))
    spread = rng.lognormal(0.0, 0.6, len(kind))
    refl = base * spread
    refl[(kind == PAINT) & (spread < 1.0)] = 0.0  # KITTI reads 0 on half the paint (one draw)
    return np.clip(refl, 0.0, 0.99).astype(np.float32)
