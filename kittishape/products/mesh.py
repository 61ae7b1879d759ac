"""A triangle mesh per tracklet from its fused shape: open3d's screened Poisson reconstruction.

1. **normals** by PCA over each point's neighbours, oriented **outward**: away from the car's
   core, the segment along x through the box centre (a car is long: one centre point would
   turn the normals of the bonnet and the boot sideways);
2. **Poisson** at ``depth`` (an octree of 2^depth cells over ``scale`` × the points'
   extent). Its surface is a level set of an indicator function, closed by construction, but
   where two sheets nearly touch (a wheel in its arch) open3d's triangulation can pinch them
   into edges of four faces, which are not manifold, or into faces that cross or touch:
   finer grids (smaller scales) pinch more, coarser ones give a smoother, less accurate
   surface. So the mesh is made over 1.4 ×, tested, made again over 1.5 × if pinched, then at
   depth − 1 over each, and the first watertight one is kept (``attempts``; if none is, the
   first). On the validation meshes' sequences 95% of the meshes come from depth 6 and a
   mesh takes 1.2 Poisson runs on average (docs/history.md);
3. **cleaning**: connected components below ``min_component`` of the faces (floating pieces)
   and triangles with an edge longer than ``long_edge`` (slivers across a gap) are removed,
   then degenerate and duplicated faces. On a Poisson surface of a whole car neither usually
   finds anything; where it does the mesh is open, and the test below says so;
4. **orientation**: faces counter-clockwise seen from outside (the enclosed volume positive).

``watertight`` is tested, not assumed, as open3d's ``is_watertight`` tests it (edge- and
vertex-manifold, no self-intersection) and with the orientation too: every edge in exactly two
faces, in opposite directions; every vertex manifold; no two faces that share no vertex cross
(:func:`self_intersecting`: exact orientation signs on the pairs whose bounding boxes overlap,
tens of milliseconds where open3d's test of every pair takes a second); and no surface that
touches itself where two vertices nearly meet (:func:`touching`: open3d's own test on the faces
around those vertices, for the slivers that meet only within rounding). The evaluation
(:mod:`kittishape.research.fuse_eval`) still runs open3d's test on the whole mesh.

Ball pivoting, the other method the issue names, interpolates the points and leaves holes
where they are sparse (the fused density varies by side), so it is rarely watertight; Poisson
is used.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class MeshConfig:
    """Settings of :func:`mesh_points` (lengths in the shape's normalised units)."""

    depth: int = 6
    scales: tuple[float, ...] = (1.4, 1.5)  # Poisson's box over the points' extent, in turn
    coarser: bool = True  # then depth - 1 (at each scale)
    normal_k: int = 24  # neighbours for each normal
    long_edge: float = 0.08
    min_component: float = 0.01
    threads: int = 1


@dataclass
class Mesh:
    """A triangle mesh.

    Attributes:
        vertices: (V, 3) float64; triangles: (T, 3) int32, counter-clockwise from outside;
        normals: (V, 3) unit vertex normals; watertight: closed and manifold (module docs);
        depth: the Poisson depth used; attempts: Poisson runs made.
    """

    vertices: np.ndarray
    triangles: np.ndarray
    normals: np.ndarray
    watertight: bool
    depth: int = 0
    attempts: int = 1


def outward_normals(points: np.ndarray, k: int = 24) -> np.ndarray:
    """(N, 3) unit normals of (N, 3) points (PCA of k neighbours), flipped to point away from
    the core segment (:func:`core_point`)."""
    import open3d as o3d

    p = np.asarray(points, np.float64)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(k))
    n = np.asarray(pcd.normals)
    return n * np.where(((p - core_point(p)) * n).sum(1) < 0, -1.0, 1.0)[:, None]


def core_point(points: np.ndarray) -> np.ndarray:
    """(N, 3) the nearest point of each point on the core segment: along x through the
    centre of the points' bounding box, shorter than the box's length by its larger cross
    dimension (a point for a box that is not longest along x)."""
    p = np.asarray(points, np.float64)
    lo, hi = p.min(0), p.max(0)
    c = (lo + hi) / 2
    half = max((hi[0] - lo[0]) / 2 - max(hi[1] - lo[1], hi[2] - lo[2]) / 2, 0.0)
    out = np.broadcast_to(c, p.shape).copy()
    out[:, 0] = np.clip(p[:, 0], c[0] - half, c[0] + half)
    return out


def mesh_points(points: np.ndarray, cfg: MeshConfig = MeshConfig()) -> Mesh:
    """The cleaned Poisson mesh of (N, 3) points, N ≥ 16 (see the module docstring)."""
    import open3d as o3d

    pts = np.asarray(points, np.float64)
    if len(pts) < 16 or not np.isfinite(pts).all():
        raise ValueError("mesh_points: need at least 16 finite points")
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pcd.normals = o3d.utility.Vector3dVector(outward_normals(pts, cfg.normal_k))
    tries = [(cfg.depth, s) for s in cfg.scales]
    if cfg.coarser and cfg.depth > 1:
        tries += [(cfg.depth - 1, s) for s in cfg.scales]
    best, attempts = None, 0
    for depth, scale in tries:
        attempts += 1
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            m, _ = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
                pcd, depth=depth, scale=scale, n_threads=cfg.threads)
        _clean(m, cfg)
        v, t = np.asarray(m.vertices).copy(), np.asarray(m.triangles, np.int64).copy()
        closed = (closed_manifold(t) and bool(m.is_vertex_manifold())
                  and not self_intersecting(v, t) and not touching(v, t))
        if best is None or closed:
            best = (v, t, closed, depth)
        if closed:
            break
    v, t, closed, depth = best
    if signed_volume(v, t) < 0:
        t = t[:, ::-1].copy()
    return Mesh(v, t.astype(np.int32), vertex_normals(v, t), closed, depth, attempts)


def _clean(mesh, cfg: MeshConfig) -> None:
    """Small components, long triangles, degenerate and duplicated faces, in place."""
    v = np.asarray(mesh.vertices)
    t = np.asarray(mesh.triangles)
    if cfg.long_edge > 0 and len(t):
        e = np.stack([np.linalg.norm(v[t[:, a]] - v[t[:, b]], axis=1)
                      for a, b in ((0, 1), (1, 2), (2, 0))], 1).max(1)
        if (e > cfg.long_edge).any():
            mesh.remove_triangles_by_mask(e > cfg.long_edge)
    if len(mesh.triangles):
        cluster, count, _ = mesh.cluster_connected_triangles()
        cluster, count = np.asarray(cluster), np.asarray(count)
        small = count[cluster] < cfg.min_component * len(cluster)
        if small.any():
            mesh.remove_triangles_by_mask(small)
    mesh.remove_degenerate_triangles()
    mesh.remove_duplicated_triangles()
    mesh.remove_unreferenced_vertices()


def closed_manifold(triangles: np.ndarray) -> bool:
    """Whether (T, 3) faces form a closed, consistently oriented surface: every undirected
    edge in exactly two faces, and every directed edge in one (T ≥ 1)."""
    t = np.asarray(triangles, np.int64)
    if not len(t):
        return False
    e = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
    und = np.sort(e, 1)
    n = int(t.max()) + 1
    _, cnt = np.unique(und[:, 0] * n + und[:, 1], return_counts=True)
    _, dcnt = np.unique(e[:, 0] * n + e[:, 1], return_counts=True)
    return bool((cnt == 2).all() and (dcnt == 1).all())


def self_intersecting(vertices: np.ndarray, triangles: np.ndarray) -> bool:
    """Whether two faces that share no vertex cross: an edge of one passes through the other
    (exact orientation signs, strictly: faces that only touch, as the slivers of a Poisson
    surface at a grid corner can within rounding, do not count). open3d's
    ``is_self_intersecting`` tests every pair of faces (seconds per mesh); here only the pairs
    whose bounding boxes overlap (:func:`box_pairs`), and of those only the ones whose vertices
    lie on both sides of each other's plane go on to the edge tests."""
    v = np.asarray(vertices, np.float64)
    t = np.asarray(triangles, np.int64)
    if len(t) < 2:
        return False
    p = v[t]  # (T, 3 corners, 3)
    a, b = box_pairs(p.min(1), p.max(1))
    apart = ~(t[a][:, :, None] == t[b][:, None, :]).any((1, 2))
    a, b = a[apart], b[apart]
    x, y = p[a], p[b]
    sx = np.einsum("kj,kij->ki", np.cross(y[:, 1] - y[:, 0], y[:, 2] - y[:, 0]), x - y[:, None, 0])
    sy = np.einsum("kj,kij->ki", np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0]), y - x[:, None, 0])
    both = (sx.min(1) < 0) & (sx.max(1) > 0) & (sy.min(1) < 0) & (sy.max(1) > 0)
    x, y, sx, sy = x[both], y[both], sx[both], sy[both]
    # two faces that cross meet in a segment whose ends lie on edges: some edge pierces a face
    for e, f, s in ((x, y, sx), (y, x, sy)):
        for i, j in ((0, 1), (1, 2), (2, 0)):
            e0, d = e[:, i], e[:, j] - e[:, i]
            o = np.stack([np.einsum("kj,kj->k", np.cross(d, f[:, m] - e0), f[:, n] - e0)
                          for m, n in ((0, 1), (1, 2), (2, 0))], 1)
            if ((s[:, i] * s[:, j] < 0) & ((o > 0).all(1) | (o < 0).all(1))).any():
                return True
    return False


def touching(vertices: np.ndarray, triangles: np.ndarray, gap: float = 5e-4) -> bool:
    """Whether the surface touches itself where two vertices closer than ``gap`` share no
    edge: open3d's ``is_self_intersecting`` on the faces around such pairs. Where a Poisson
    surface pinches (a wheel in its arch) it leaves slivers at a grid corner that meet another
    face only within rounding, which :func:`self_intersecting` does not count and open3d's
    test does; around the close pairs (a few dozen faces) it costs a millisecond, not the
    seconds of the whole mesh."""
    import open3d as o3d
    from scipy.spatial import cKDTree

    v = np.asarray(vertices, np.float64)
    t = np.asarray(triangles, np.int64)
    pairs = cKDTree(v).query_pairs(gap, output_type="ndarray")
    if not len(pairs):
        return False
    n = len(v)
    e = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]], t[:, [1, 0]], t[:, [2, 1]],
                        t[:, [0, 2]]])
    near = pairs[~np.isin(pairs[:, 0] * n + pairs[:, 1], e[:, 0] * n + e[:, 1])]
    if not len(near):
        return False
    around = np.isin(t, near.ravel()).any(1)
    sub = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v),
                                    o3d.utility.Vector3iVector(t[around].astype(np.int32)))
    return bool(sub.is_self_intersecting())


def box_pairs(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(K,) a and (K,) b: every pair of the (T, 3) boxes [lo, hi] that overlap, once each.

    Each box is entered into the cells it covers of a grid (cell: twice the median box size),
    pairs are made within a cell and kept in the one cell that holds the corner where both
    boxes begin, so that a pair met in several cells counts once."""
    lo = np.asarray(lo, np.float64)
    hi = np.asarray(hi, np.float64)
    cell = max(2.0 * float(np.median((hi - lo).max(1))), 1e-12)
    c0 = np.floor((lo - lo.min(0)) / cell).astype(np.int64)
    c1 = np.floor((hi - lo.min(0)) / cell).astype(np.int64)
    n = c1 - c0 + 1
    cnt = n.prod(1)
    box = np.repeat(np.arange(len(lo)), cnt)
    k = np.arange(len(box)) - np.repeat(np.cumsum(cnt) - cnt, cnt)  # the cell within the box
    g = int(c1.max()) + 2
    key = (((c0[box, 0] + k % n[box, 0]) * g + c0[box, 1] + (k // n[box, 0]) % n[box, 1]) * g
           + c0[box, 2] + k // (n[box, 0] * n[box, 1]))
    order = np.argsort(key, kind="stable")
    key, box = key[order], box[order]
    out_a, out_b = [], []
    i = np.arange(len(key))
    d = 1
    while True:  # i: the entries whose cell holds d more entries after them
        i = i[i + d < len(key)]
        i = i[key[i + d] == key[i]]
        if not len(i):
            break
        a, b = box[i], box[i + d]
        m = np.maximum(c0[a], c0[b])
        once = (m[:, 0] * g + m[:, 1]) * g + m[:, 2] == key[i]
        out_a.append(a[once])
        out_b.append(b[once])
        d += 1
    a = np.concatenate(out_a) if out_a else np.zeros(0, np.int64)
    b = np.concatenate(out_b) if out_b else np.zeros(0, np.int64)
    ok = ((lo[a] <= hi[b]) & (lo[b] <= hi[a])).all(1)
    return a[ok], b[ok]


def signed_volume(vertices: np.ndarray, triangles: np.ndarray) -> float:
    """The volume a closed mesh encloses, positive when its faces are counter-clockwise seen
    from outside (the divergence theorem: Σ v0 · (v1 × v2) / 6)."""
    a, b, c = (np.asarray(vertices, np.float64)[np.asarray(triangles)[:, i]] for i in range(3))
    return float(np.einsum("ij,ij->", a, np.cross(b, c)) / 6.0)


def vertex_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(V, 3) unit vertex normals: the area-weighted sum of the adjacent faces' normals."""
    v = np.asarray(vertices, np.float64)
    t = np.asarray(triangles, np.int64)
    fn = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    n = np.zeros_like(v)
    for i in range(3):
        np.add.at(n, t[:, i], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def surface_samples(mesh: Mesh, n: int, seed: int = 0) -> np.ndarray:
    """(n, 3) points uniform by area on the mesh (seeded)."""
    rng = np.random.default_rng(seed)
    v, t = mesh.vertices, np.asarray(mesh.triangles, np.int64)
    a, b, c = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    tri = rng.choice(len(t), n, p=area / area.sum())
    s, r = np.sqrt(rng.random(n))[:, None], rng.random(n)[:, None]
    return (1 - s) * a[tri] + s * (1 - r) * b[tri] + s * r * c[tri]
