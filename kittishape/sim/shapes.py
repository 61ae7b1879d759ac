"""Procedural car meshes: eleven body styles, lofted from side, plan and section profiles.

A car is a closed body (a loft of cross-sections along its length, capped at both ends), four
closed wheels, optional closed mirrors and optional closed bumpers, in the metric object frame
(x forward, y left, z up, origin at the box centre) and exactly inside its ``l × w × h`` box.
Beyond the style's side profile, each car draws its own proportions (hood and roof positions by
a monotone warp of the profile), roof and nose heights, how much of each end is rounded, plan-view
taper, section squareness, tumblehome, ride height, wheel size and track, and bumpers.
Dimensions are drawn from a normal fit to the per-track ``h w l`` of every Car in KITTI's 21
tracking training sequences (:data:`KITTI_CAR_DIMS`, refit by ``kittishape sim-dims``).

With ``beyond=True`` (``kittishape simulate --generator beyond``) every one of those shape
parameters is drawn instead from the bands just outside its training range (half the range's
width on either side): lofts of the training cars' kind in proportions the network never saw,
a fourth kind of car for fitting the quality calibration; never for training.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import partial

import numpy as np

# Fit over the 579 Car tracks of KITTI tracking training label_02 (per-track mean h, w, l), metres
KITTI_CAR_DIMS = {
    "mean": np.array([1.5078, 1.6205, 3.8974]),
    "std": np.array([0.1224, 0.1089, 0.4148]),
    "corr": np.array([[1.0, 0.377, 0.169], [0.377, 1.0, 0.375], [0.169, 0.375, 1.0]]),
    "p01": np.array([1.291, 1.335, 2.968]),
    "p99": np.array([1.911, 1.878, 4.915]),
}

# Side profiles (rear → front): (x along the length in [0, 1], top height in [0, 1] of h).
STYLES: dict[str, list[tuple[float, float]]] = {
    "sedan": [(0.0, 0.47), (0.03, 0.63), (0.22, 0.67), (0.33, 0.95), (0.6, 1.0), (0.76, 0.68),
              (0.96, 0.58), (1.0, 0.46)],
    "hatchback": [(0.0, 0.5), (0.02, 0.78), (0.09, 0.97), (0.55, 1.0), (0.74, 0.66),
                  (0.96, 0.56), (1.0, 0.45)],
    "wagon": [(0.0, 0.5), (0.015, 0.84), (0.05, 0.98), (0.62, 1.0), (0.77, 0.67), (0.96, 0.57),
              (1.0, 0.45)],
    "coupe": [(0.0, 0.47), (0.03, 0.62), (0.16, 0.68), (0.38, 0.96), (0.55, 1.0), (0.74, 0.62),
              (0.96, 0.52), (1.0, 0.42)],
    "suv": [(0.0, 0.52), (0.01, 0.88), (0.04, 0.99), (0.66, 1.0), (0.8, 0.73), (0.96, 0.67),
            (1.0, 0.52)],
    "van": [(0.0, 0.48), (0.01, 0.95), (0.03, 1.0), (0.77, 1.0), (0.91, 0.72), (0.985, 0.56),
            (1.0, 0.42)],
    "pickup": [(0.0, 0.5), (0.01, 0.66), (0.37, 0.66), (0.39, 0.97), (0.62, 1.0), (0.75, 0.72),
               (0.96, 0.64), (1.0, 0.48)],
    # low, long hood, fastback
    "sports": [(0.0, 0.5), (0.03, 0.62), (0.2, 0.72), (0.45, 1.0), (0.58, 0.98), (0.72, 0.6),
               (0.95, 0.45), (1.0, 0.38)],
    # one-box people carrier: short hood, long raked windscreen
    "mpv": [(0.0, 0.5), (0.015, 0.9), (0.05, 0.99), (0.55, 1.0), (0.8, 0.66), (0.96, 0.58),
            (1.0, 0.45)],
    # tall hatch with a sloping tailgate
    "crossover": [(0.0, 0.52), (0.02, 0.8), (0.1, 0.97), (0.6, 1.0), (0.77, 0.7), (0.96, 0.64),
                  (1.0, 0.5)],
    # city car: almost no hood, upright tail
    "micro": [(0.0, 0.5), (0.01, 0.85), (0.06, 0.98), (0.6, 1.0), (0.85, 0.68), (0.97, 0.6),
              (1.0, 0.48)],
}
STYLE_NAMES = tuple(STYLES)


@dataclass
class CarMesh:
    """A closed car mesh made of closed parts, in the metric object frame.

    Attributes:
        vertices: (V, 3) float64 metres; triangles: (T, 3) int32, outward-facing.
        part: (T,) int8 per triangle: 0 body, 1 wheel, 2 mirror, 3 bumper.
        dims: (l, w, h) of the box the mesh fits, metres.
        glass: (T,) bool, the body's windows (side glass, windscreen, rear window); None for
            meshes without that knowledge (all paint to the lidar).
    """

    vertices: np.ndarray
    triangles: np.ndarray
    part: np.ndarray
    dims: tuple[float, float, float]
    style: str
    seed: int
    glass: np.ndarray | None = None

    def surface_kinds(self) -> np.ndarray:
        """(T,) int8 the lidar's surface class per triangle (:mod:`kittishape.sim.lidar`):
        tyres for the wheels, glass for the windows, paint for the rest."""
        from kittishape.sim.lidar import GLASS, PAINT, TYRE

        kind = np.where(self.part == 1, TYRE, PAINT).astype(np.int8)
        if self.glass is not None:
            kind[self.glass] = GLASS
        return kind

    def parts(self, which: int) -> tuple[np.ndarray, np.ndarray]:
        """Vertices and re-indexed triangles of one part kind."""
        tri = self.triangles[self.part == which]
        used, inv = np.unique(tri, return_inverse=True)
        return self.vertices[used], inv.reshape(-1, 3).astype(np.int32)


def sample_dims(rng: np.random.Generator) -> tuple[float, float, float]:
    """(l, w, h) in metres from the KITTI fit, truncated to its 1st–99th percentiles."""
    d = KITTI_CAR_DIMS
    cov = d["corr"] * np.outer(d["std"], d["std"])
    for _ in range(100):
        h, w, l = rng.multivariate_normal(d["mean"], cov)
        if np.all((d["p01"] <= (h, w, l)) & ((h, w, l) <= d["p99"])):
            return float(l), float(w), float(h)
    return float(d["mean"][2]), float(d["mean"][1]), float(d["mean"][0])


def _style_for(h: float, l: float, rng: np.random.Generator) -> str:
    """Body style, weighted by what the box suggests (tall → SUV / van, long → sedan / wagon)."""
    w = {"sedan": 3.0, "hatchback": 3.0, "wagon": 2.0, "coupe": 1.0, "suv": 1.0, "van": 0.5,
         "pickup": 0.5, "sports": 0.6, "mpv": 0.7, "crossover": 1.5, "micro": 0.5}
    if h > 1.65:
        w.update(suv=4.0, van=2.5, pickup=1.5, coupe=0.2, sedan=1.0, sports=0.05, mpv=2.0,
                 crossover=3.0)
    if h < 1.42:
        w.update(suv=0.2, van=0.05, coupe=2.5, sports=2.0, mpv=0.2, crossover=0.3)
    if l < 3.6:
        w.update(hatchback=6.0, wagon=0.5, pickup=0.1, sedan=1.0, micro=3.0, sports=0.2)
    names = list(w)
    p = np.array([w[n] for n in names])
    return names[rng.choice(len(names), p=p / p.sum())]


def _draw(rng: np.random.Generator, lo: float, hi: float, size: int | None = None,
          beyond: bool = False, limits: tuple[float, float] | None = None):
    """``rng.uniform(lo, hi, size)``; with ``beyond``, uniform over the two bands of half the
    range's width just outside ``[lo, hi]`` (either side with equal odds), clipped to
    ``limits``."""
    if not beyond:
        return rng.uniform(lo, hi, size)
    u = rng.uniform(0.0, (hi - lo) / 2, size)
    v = np.where(rng.random(size) < 0.5, lo - u, hi + u)
    if limits is not None:
        v = np.clip(v, *limits)
    return v if size is not None else float(v)


def _ring_grid(n: int) -> np.ndarray:
    return np.linspace(0.0, 2 * np.pi, n, endpoint=False)


def generate_car(seed: int, dims: tuple[float, float, float] | None = None,
                 style: str | None = None, nx: int = 56, nr: int = 36,
                 beyond: bool = False) -> CarMesh:
    """Generate one car mesh deterministically from ``seed``.

    Args:
        dims: (l, w, h) metres; drawn from the KITTI fit when None.
        style: one of :data:`STYLE_NAMES`; chosen from the dims when None.
        nx, nr: cross-sections along the length and vertices per section.
        beyond: draw the shape parameters outside their training ranges (module docs); the
            style is then ``beyond-<style>``.
    """
    rng = np.random.default_rng(seed)
    draw = partial(_draw, rng, beyond=beyond)  # the training range's draw, or beyond it
    l, w, h = dims if dims is not None else sample_dims(rng)
    style = style or _style_for(h, l, rng)
    prof = np.array(STYLES[style], dtype=np.float64)
    prof[1:-1, 0] += draw(-0.025, 0.025, len(prof) - 2)
    # proportions: a monotone warp moves hood, cabin and tail along the length (|a·π| < 1)
    warp = draw(-0.06, 0.06)
    prof[:, 0] = prof[:, 0] + warp * np.sin(np.pi * prof[:, 0])
    prof[:, 1] = np.clip(prof[:, 1] + draw(-0.04, 0.04, len(prof)), 0.33, 1.0)
    prof[[0, -1], 1] = np.clip(prof[[0, -1], 1] + draw(-0.06, 0.06, 2), 0.33, 0.62)
    prof[np.argmax(prof[:, 1]), 1] = 1.0  # the roof touches the box top
    prof[:, 0] = np.maximum.accumulate(prof[:, 0])

    mirrors = rng.random() < 0.7
    mirror_out = 0.07 if mirrors else 0.0
    half_w = w / 2 - mirror_out
    tall = style in ("suv", "van", "pickup", "crossover", "mpv")
    clearance = (draw(0.12, 0.2) if tall else draw(0.07, 0.15, limits=(0.03, 1.0))) * h
    belt = draw(0.48, 0.64)
    tumble = draw(0.08, 0.32, limits=(0.0, 1.0))
    boxy = draw(2.4, 5.0, limits=(1.6, 8.0))  # superellipse exponent of the sections
    corner = draw(0.62, 0.88, limits=(0.0, 1.0))  # plan-view width left at the bumpers
    # where along each half-length the ends start to round
    rounded = draw(0.74, 0.88)
    r_wheel = float(np.clip(draw(0.18, 0.27) * h, 0.26, 0.45))
    t_wheel = draw(0.17, 0.26)
    wheelbase = draw(0.55, 0.66, limits=(0.0, 0.68)) * l
    # the wheelbase's centre: the front overhang differs from the rear
    x_mid = draw(-0.04, 0.03, limits=(-0.05, 0.04)) * l
    room = l / 2 - r_wheel  # the wheels stay inside the length (the training draws always do)
    wheel_x = tuple(float(np.clip(x, -room, room))
                    for x in (x_mid - wheelbase / 2, x_mid + wheelbase / 2))
    bumpers = rng.random() < 0.6
    z0 = -h / 2

    # cross-sections, denser towards the bumpers
    s = np.linspace(-1.0, 1.0, nx)
    u = np.sign(s) * np.abs(s) ** 0.8
    xs = u * l / 2
    top = z0 + h * np.interp((xs + l / 2) / l, prof[:, 0], prof[:, 1])
    end = np.clip((np.abs(u) - rounded) / (1.0 - rounded), 0.0, 1.0)
    bottom = z0 + clearance + (0.35 * clearance + 0.04 * h) * end**2
    plan = 1.0 - (1.0 - corner) * (1.0 - np.sqrt(np.clip(1.0 - end**2, 0.0, 1.0)))

    th = _ring_grid(nr)
    c, sn = np.cos(th), np.sin(th)
    ey = np.sign(c) * np.abs(c) ** (2.0 / boxy)
    ez = np.sign(sn) * np.abs(sn) ** (2.0 / boxy)
    verts = np.zeros((nx, nr, 3))
    z_belt = z0 + belt * h
    for i, x in enumerate(xs):
        zc, b = (top[i] + bottom[i]) / 2, (top[i] - bottom[i]) / 2
        z = zc + b * ez
        above = np.clip((z - z_belt) / max(h / 2 - (z_belt - z0 - h / 2), 1e-3), 0.0, 1.0)
        a = half_w * plan[i] * (1.0 - tumble * above**1.5)
        y = a * ey
        for xw in wheel_x:  # wheel arches: lift the lower outer corners of the section
            rr = 1.08 * r_wheel
            if abs(x - xw) < rr:
                arch = z0 + r_wheel + rr * math.sqrt(1.0 - ((x - xw) / rr) ** 2)
                lift = (z < zc) & (np.abs(y) > 0.62 * a)
                z = np.where(lift, np.maximum(z, min(arch, zc - 0.02)), z)
        verts[i, :, 0], verts[i, :, 1], verts[i, :, 2] = x, y, z
    body_v, body_t = _loft(verts)
    body_glass = _windows(body_v, body_t, xs, top, z_belt, h)

    parts_v, parts_t, kinds = [body_v], [body_t], [np.zeros(len(body_t), np.int8)]
    y_wheel = min(half_w - t_wheel / 2 + 0.015, w / 2 - t_wheel / 2)
    for xw in wheel_x:
        for side in (-1, 1):
            v, t = cylinder_y(r_wheel, t_wheel, (xw, side * y_wheel, z0 + r_wheel))
            parts_v.append(v)
            parts_t.append(t)
            kinds.append(np.ones(len(t), np.int8))
    if mirrors:
        # at the foot of the windshield: where the profile first drops ahead of the roof
        peak = prof[np.argmax(prof[:, 1]), 0]
        x_m = -l / 2 + l * (peak + 0.6 * (prof[-3, 0] - peak) + 0.04)
        x_m = min(x_m, l / 2 - 0.6)
        i_m = int(np.argmin(np.abs(xs - x_m)))
        z_m = z_belt + 0.05
        a_m = float(np.abs(verts[i_m, :, 1]).max())
        for side in (-1, 1):
            lo = (x_m - 0.08, side * (a_m - 0.04) if side > 0 else -w / 2, z_m - 0.05)
            hi = (x_m + 0.08, w / 2 if side > 0 else -(a_m - 0.04), z_m + 0.06)
            v, t = box_mesh(np.minimum(lo, hi), np.maximum(lo, hi))
            parts_v.append(v)
            parts_t.append(t)
            kinds.append(np.full(len(t), 2, np.int8))
    if bumpers:
        # a band at each end, proud of the rounded body: the rear and front faces lidar sees
        depth = draw(0.06, 0.12)
        tall_b = draw(0.12, 0.2) * h
        for sign in (-1, 1):
            i_e = 0 if sign < 0 else nx - 1
            z_lo = bottom[i_e] + 0.01
            z_hi = min(z_lo + tall_b, z0 + h * 0.5)
            y_half = min(half_w * (corner + 0.5 * (1.0 - corner)), w / 2 - 0.02)
            x_in, x_out = sign * (l / 2 - depth - 0.15), sign * l / 2
            lo = (min(x_in, x_out), -y_half, z_lo)
            hi = (max(x_in, x_out), y_half, z_hi)
            v, t = box_mesh(lo, hi)
            parts_v.append(v)
            parts_t.append(t)
            kinds.append(np.full(len(t), 3, np.int8))
    vertices, triangles = merge_parts(parts_v, parts_t)
    glass = np.zeros(len(triangles), bool)
    glass[:len(body_t)] = body_glass
    name = f"beyond-{style}" if beyond else style
    return CarMesh(vertices, triangles, np.concatenate(kinds), (l, w, h), name, seed, glass)


def _windows(v: np.ndarray, t: np.ndarray, xs: np.ndarray, top: np.ndarray, z_belt: float,
             h: float) -> np.ndarray:
    """(T,) bool: the body triangles that are glass — above the belt line where the cabin
    rises well above it (not the hood or the boot lid), and not the roof (facing up)."""
    c = v[t].mean(axis=1)
    n = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    nz = np.abs(n[:, 2]) / np.maximum(np.linalg.norm(n, axis=1), 1e-12)
    cabin = np.interp(c[:, 0], xs, top) > z_belt + 0.22 * h
    return cabin & (c[:, 2] > z_belt + 0.03 * h) & (nz < 0.9)


def _loft(rings: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closed surface through (nx, nr, 3) rings, capped with a fan at both ends."""
    nx, nr, _ = rings.shape
    v = rings.reshape(-1, 3)
    caps = np.stack([rings[0].mean(axis=0), rings[-1].mean(axis=0)])
    v = np.concatenate([v, caps])
    c0, c1 = nx * nr, nx * nr + 1
    i = np.arange(nx - 1)[:, None]
    j = np.arange(nr)[None, :]
    a, b = i * nr + j, i * nr + (j + 1) % nr
    c, d = a + nr, b + nr
    tris = [np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)]
    jj = np.arange(nr)
    tris.append(np.stack([np.full(nr, c0), jj, (jj + 1) % nr], -1))
    last = (nx - 1) * nr
    tris.append(np.stack([np.full(nr, c1), last + (jj + 1) % nr, last + jj], -1))
    t = np.concatenate(tris)
    return v, _outward(v, t)


def _outward(v: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Flip all triangles if the signed volume is negative (winding made them face inward)."""
    p0, p1, p2 = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
    vol = np.einsum("ij,ij->i", p0, np.cross(p1, p2)).sum() / 6.0
    return t if vol > 0 else t[:, ::-1].copy()


def cylinder_y(r: float, width: float, centre: tuple[float, float, float], n: int = 20
                ) -> tuple[np.ndarray, np.ndarray]:
    """Closed cylinder with its axis along y."""
    th = _ring_grid(n)
    ring = np.stack([r * np.cos(th), np.zeros(n), r * np.sin(th)], -1)
    rings = np.stack([ring + [0, -width / 2, 0], ring + [0, width / 2, 0]])
    v, t = _loft(rings)
    return v + np.asarray(centre), t


def box_mesh(lo, hi) -> tuple[np.ndarray, np.ndarray]:
    """Closed axis-aligned box between corners ``lo`` and ``hi``."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    v = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                  for z in (lo[2], hi[2])])
    t = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return v, _outward(v, t)


def triangle_areas(v: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(T,) triangle areas."""
    return 0.5 * np.linalg.norm(np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]]), axis=1)


def sample_surface(v: np.ndarray, t: np.ndarray, n: int, rng: np.random.Generator
                   ) -> np.ndarray:
    """(n, 3) points uniform by area on a triangle mesh."""
    area = triangle_areas(v, t)
    tri = rng.choice(len(t), n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s1 = np.sqrt(r1)
    a, b, c = v[t[tri, 0]], v[t[tri, 1]], v[t[tri, 2]]
    return (1 - s1)[:, None] * a + (s1 * (1 - r2))[:, None] * b + (s1 * r2)[:, None] * c


def merge_parts(vertices: list[np.ndarray], triangles: list[np.ndarray]
                ) -> tuple[np.ndarray, np.ndarray]:
    """One mesh of parts: (V, 3) vertices and (T, 3) int32 triangles, each part's indices
    offset by the vertices before it (parts keep their order)."""
    offs = np.cumsum([0] + [len(v) for v in vertices[:-1]])
    return (np.concatenate(vertices),
            np.concatenate([t + o for t, o in zip(triangles, offs)]).astype(np.int32))


def ground_truth_points(car: CarMesh, n: int = 2048, seed: int = 0) -> np.ndarray:
    """(n, 3) points uniform on the car's *outer* surface, metric object frame.

    Parts overlap (wheels tuck into the arches), so samples that fall inside another closed part
    are removed before drawing the final ``n``: ground truth has no hidden interior surface.
    """
    import open3d as o3d

    rng = np.random.default_rng(seed)
    pts = []
    kinds = tuple(int(k) for k in np.unique(car.part))
    for k in kinds:
        v, t = car.parts(k)
        others = [car.parts(o) for o in kinds if o != k]
        m = int(4 * n * triangle_areas(v, t).sum() / triangle_areas(car.vertices,
                                                                     car.triangles).sum()) + 8
        p = sample_surface(v, t, m, rng)
        inside = np.zeros(len(p), bool)
        for ov, ot in others:
            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(ov.astype(np.float32), ot.astype(np.uint32))
            occ = scene.compute_occupancy(o3d.core.Tensor(p.astype(np.float32)), nsamples=3)
            inside |= occ.numpy() > 0.5
        pts.append(p[~inside])
    allp = np.concatenate(pts)
    return allp[rng.choice(len(allp), n, replace=len(allp) < n)]
