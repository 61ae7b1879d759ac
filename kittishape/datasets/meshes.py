"""Real car meshes (``NAME.obj``) as :class:`~kittishape.sim.shapes.CarMesh` objects, for
validation only (never training): scaled per axis to KITTI-like dimensions, scanned by the
lidar simulator, and compared against points of their *outer surface*.

The files' axes are the project's (x forward, y left, z up, centred on the bounding box), their
units are not: each mesh is scaled per axis so that its bounding box is exactly the l × w × h
drawn from the KITTI fit (:func:`kittishape.sim.shapes.sample_dims`).

**Outer surface.** Some models are open (no glass: a lidar sees the seats) or carry interior
parts. A surface point counts as *outer* if it is visible from outside: seen unoccluded from
at least one of ``n_views`` viewpoints spread evenly (a Fibonacci sphere) on a sphere of
radius 2 × the box diagonal around the car, below it included (the procedural ground truth
has the underbody too). Candidates are drawn uniformly by area, kept if visible, and the
2048 ground-truth points are a uniform subset of the kept ones, so the ground truth is uniform
on the visible surface. Interior parts seen through an open window are visible, and count: a
lidar would see them too; interior parts hidden behind closed panels (and the inner faces of
double-sided panels) do not.
"""

from __future__ import annotations

import functools
import math
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kittishape.errors import UserError
from kittishape.sim.shapes import CarMesh, sample_dims, sample_surface, triangle_areas


def read_obj(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) float64 and triangles (T, 3) int32 of a Wavefront OBJ file.

    Polygons are fanned into triangles; ``v/vt/vn`` references and negative (relative)
    indices are accepted; every other statement is ignored.
    """
    path = Path(path)
    if not path.is_file():
        raise UserError(f"mesh file not found: {path}")
    verts: list[list[float]] = []
    tris: list[list[int]] = []
    for lineno, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        try:
            if parts[0] == "v":
                verts.append([float(x) for x in parts[1:4]])
            elif parts[0] == "f":
                idx = [int(p.split("/")[0]) for p in parts[1:]]
                idx = [i - 1 if i > 0 else len(verts) + i for i in idx]
                tris += [[idx[0], idx[k], idx[k + 1]] for k in range(1, len(idx) - 1)]
        except ValueError:
            raise UserError(f"{path}:{lineno}: cannot parse {parts[0]!r} line") from None
    if not verts or not tris:
        raise UserError(f"{path}: no vertices or faces")
    v = np.asarray(verts, np.float64)
    t = np.asarray(tris, np.int64)
    if t.min() < 0 or t.max() >= len(v):
        raise UserError(f"{path}: face index out of range (1..{len(v)})")
    return v, t.astype(np.int32)


@functools.lru_cache(maxsize=32)
def _read_cached(path: str) -> tuple[np.ndarray, np.ndarray]:
    return read_obj(Path(path))


def load_mesh_car(path: Path, dims: tuple[float, float, float], seed: int = 0) -> CarMesh:
    """A mesh file scaled per axis so that its bounding box is ``dims`` = (l, w, h) metres.

    Returns:
        A :class:`CarMesh` centred on its box (x forward, y left, z up); every triangle is
        part 0 (body); ``style`` is the file's stem.
    """
    v, t = _read_cached(str(Path(path).resolve()))
    lo, hi = v.min(axis=0), v.max(axis=0)
    ext = hi - lo
    if np.any(ext <= 0):
        raise UserError(f"{path}: the mesh is flat along an axis (extent {ext})")
    scaled = (v - (lo + hi) / 2) / ext * np.asarray(dims, np.float64)
    return CarMesh(scaled, t.copy(), np.zeros(len(t), np.int8),
                   tuple(float(d) for d in dims), Path(path).stem, seed)


def mesh_files(folder: Path) -> list[Path]:
    """The ``*.obj`` files of a folder, sorted by name."""
    folder = Path(folder)
    if not folder.is_dir():
        raise UserError(f"meshes folder not found: {folder}")
    files = sorted(folder.glob("*.obj"))
    if not files:
        raise UserError(f"{folder}: no .obj meshes")
    return files


def mesh_seed(name: str, draw: int, seed: int = 0) -> list[int]:
    """The random-generator seed of one mesh in one evaluation draw (dims, scan, surface)."""
    return [seed, zlib.crc32(name.encode()), draw]


def fibonacci_sphere(n: int) -> np.ndarray:
    """(n, 3) unit vectors spread evenly over the sphere."""
    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n
    r = np.sqrt(1.0 - z * z)
    phi = k * math.pi * (3.0 - math.sqrt(5.0))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def outer_surface_points(car: CarMesh, n: int = 2048, seed: int = 0, n_views: int = 162,
                         oversample: int = 8) -> np.ndarray:
    """(n, 3) points uniform on the part of the mesh visible from outside (see module
    docstring), metric object frame."""
    import open3d as o3d

    rng = np.random.default_rng(seed)
    v, t = car.vertices, car.triangles
    keep_tri = triangle_areas(v, t) > 0
    v_t = t[keep_tri]
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(v.astype(np.float32), v_t.astype(np.uint32))
    diag = math.sqrt(sum(d * d for d in car.dims))
    eyes = 2.0 * diag * fibonacci_sphere(n_views)
    visible = np.zeros(0, bool)
    cand = np.zeros((0, 3))
    for _ in range(4):  # rarely needed: more candidates if too few are visible
        c = sample_surface(v, v_t, oversample * n, rng)
        vis = np.zeros(len(c), bool)
        for e in eyes:
            d = c - e
            dist = np.linalg.norm(d, axis=1)
            rays = np.concatenate([np.broadcast_to(e, d.shape), d / dist[:, None]], axis=1)
            hit = scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["t_hit"].numpy()
            # visible: nothing in front of the point (1 mm, float32 ray casting's slack)
            vis |= hit >= dist - 1e-3 * diag
        cand = np.concatenate([cand, c])
        visible = np.concatenate([visible, vis])
        if visible.sum() >= n:
            break
    pts = cand[visible]
    if len(pts) == 0:
        raise UserError(f"mesh {car.style}: no surface point is visible from outside")
    return pts[rng.choice(len(pts), n, replace=len(pts) < n)]


@dataclass
class MeshCarDraw:
    """One mesh in one evaluation draw: dims, the scaled mesh, its outer surface (two samples)."""

    name: str
    car: CarMesh
    gt: np.ndarray  # (n, 3) outer surface, true normalised frame (/ diagonal)
    gt2: np.ndarray  # an independent second sample (the sampling floor)
    rng: np.random.Generator  # continues the draw's stream (for the scan)


def mesh_draw(path: Path, draw: int, seed: int = 0, n: int = 2048) -> MeshCarDraw:
    """Scale one mesh to KITTI-fit dimensions drawn for ``draw`` and sample its outer surface."""
    name = Path(path).stem
    rng = np.random.default_rng(mesh_seed(name, draw, seed))
    dims = sample_dims(rng)
    car = load_mesh_car(path, dims, seed=int(rng.integers(2**31)))
    diag = math.sqrt(sum(d * d for d in dims))
    both = outer_surface_points(car, 2 * n, seed=int(rng.integers(2**31)))
    return MeshCarDraw(name, car, both[:n] / diag, both[n:] / diag, rng)


class MeshCars:
    """A simulated sequence's cars from mesh files (``kittishape simulate --meshes``; a
    :class:`~kittishape.sim.sequence.CarSource`): car i is file ``first + i`` (in turn), scaled
    to dims drawn from its seed; its true shape is the outer surface."""

    def __init__(self, files: list[Path], first: int = 0) -> None:
        if not files:
            raise UserError("no mesh files")
        self.files, self.first = [Path(f) for f in files], first

    def file(self, i: int) -> Path:
        return self.files[(self.first + i) % len(self.files)]

    def make(self, i: int, seed: int) -> CarMesh:
        return mesh_car(self.file(i), seed)

    def truth(self, car: CarMesh, n: int, seed: int) -> np.ndarray:
        return outer_surface_points(car, n, seed=seed)

    def info(self, i: int) -> dict:
        return {"mesh": str(self.file(i).resolve())}


def mesh_car(path: Path, seed: int) -> CarMesh:
    """A mesh file as a car of a simulated sequence: scaled to dims drawn from ``seed``."""
    return load_mesh_car(path, sample_dims(np.random.default_rng(seed)), seed=seed)
