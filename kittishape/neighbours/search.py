"""Exact neighbour search on NumPy arrays, without torch: the C grid kernel, and the cKDTree path.

The tie rule of :mod:`kittishape.ops.knn`: neighbours ordered by ``(d², j)`` with
``d² = ((r_x − q_x)² + (r_y − q_y)²) + (r_z − q_z)²`` in float64 and ``j`` the index into the
reference; equal keys go to the smaller index.

Two implementations, one result:

- ``native/nn.c`` (built by ``setup.py``): a uniform grid per reference cloud; each query visits
  the cells overlapping a cube around it, growing the cube until no unvisited point can precede or
  tie the k-th key. Exact by construction (keys in float64 by the rule, the grid only prunes,
  with a margin far above the rounding of the cell assignment). About 1.5 ms for the
  2048 × 2048, k = 9 graph (one core). The nearest-neighbour keys alone (:func:`nn_sq_np`,
  :func:`chamfer_np`) take the kernel's k = 1 path instead: a tree of boxes over the distinct
  points in Morton order, queries 16 at a time, pruned by gaps summed as keys are (no margin
  needed); the same float64 keys. A 2048 × 2048 Chamfer distance (both ways, one call): about
  0.2 ms between ``raw`` outputs (1.4–1.7 ms on the grid: partial crops full of copies), 0.4–0.6
  ms between ``accumulate`` outputs (1.0–1.5 ms), 0.5 ms between two full surface samples of a
  car (0.85 ms).
- scipy's ``cKDTree`` (the fallback without a compiler; part A's path): ``k + 4`` candidates per
  query, keys recomputed and sorted, rows that could cut through a tie redone by brute force.

This module imports no torch, so the result tables (:func:`chamfer_np`, fidelity) cost no torch
import for the methods that do not run the network.
"""

from __future__ import annotations

import numpy as np

from kittishape.native import nn_kernel as _nn_native  # None: the cKDTree path, same indices

_MARGIN = 4  # candidates beyond k (1 for k = 1): absorb ties at the k-th key without a redo
_CHUNK = 1 << 22  # float64 entries of one dense block (32 MiB): bounds the reference's memory
_TREE_EPS = 1e-9  # relative slack between cKDTree's own float64 distances and the keys
_NATIVE = _nn_native is not None  # tests switch the kernel off to check the fallback


def _tree(points: np.ndarray):
    from scipy.spatial import cKDTree  # only the fallback needs scipy (an import of ~0.2 s)

    return cKDTree(points)


def knn_np(q: np.ndarray, r: np.ndarray, k: int, bound: float | None = None, ball: bool = False,
           workers: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """The k nearest points of ``r`` for every point of ``q``, by the tie rule.

    Args:
        q: (B, N, 3), r: (B, M, 3) finite float64 (other dtypes are converted), M ≥ 1.
        k: ≥ 1; ≤ M unless ``bound`` is given.
        bound: only points with d² ≤ bound² count; slots left empty hold index M and key inf.
        ball: with ``bound``, PointNet++'s ball query instead: empty slots repeat slot 0, and a
            query with no point inside gets its nearest point (anywhere) in every slot.
        workers: threads over the clouds of the batch (native) or cKDTree's ``workers``.

    Returns:
        idx (B, N, k) int64 and keys (B, N, k) float64 (d² of each slot).
    """
    q = np.ascontiguousarray(q, np.float64)
    r = np.ascontiguousarray(r, np.float64)
    b, n, _ = q.shape
    m = r.shape[1]
    if _NATIVE:
        idx = np.empty((b, n, k), np.int64)
        key = np.empty((b, n, k), np.float64)
        bound2 = -1.0 if bound is None else float(bound) * float(bound)
        _nn_native.knn(q, r, b, n, m, k, bound2, int(ball and bound is not None),
                       max(1, int(workers)), idx, key)
        return idx, key
    idx, key = _knn_tree(q, r, k, bound, workers)
    if bound is None:
        return idx, key
    if ball:  # the tree path leaves index M in the empty slots, the nearest in slot 0
        return np.where(idx == m, idx[..., :1], idx), np.where(idx == m, key[..., :1], key)
    past = key > float(bound) * float(bound)  # an empty ball's slot 0: not inside either
    idx[past] = m
    key[past] = np.inf
    return idx, key


def _finite(*clouds: np.ndarray) -> None:
    if not all(np.isfinite(x).all() for x in clouds):
        raise ValueError("neighbour search: points must be finite (got NaN or inf)")


def nn_sq_np(query: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """(N,) squared distance (the key) from every point of ``query`` (N, 3) to its nearest point
    in ``ref`` (M, 3), float64; NaN for every query point if ``ref`` is empty."""
    q = np.ascontiguousarray(query, np.float64).reshape(-1, 3)
    r = np.ascontiguousarray(ref, np.float64).reshape(-1, 3)
    if len(q) == 0 or len(r) == 0:
        return np.full(len(q), np.nan)
    if _NATIVE:  # the kernel's k = 1 path: the same keys (it refuses non-finite points)
        out = np.empty(len(q), np.float64)
        _nn_native.nn_sq(q, r, len(q), len(r), out)
        return out
    _finite(q, r)
    return knn_np(q[None], r[None], 1)[1][0, :, 0]


def chamfer_np(a: np.ndarray, b: np.ndarray, workers: int = 1) -> float:
    """Chamfer distance of two (N, 3) / (M, 3) numpy clouds, in float64 (the results tables):
    the mean squared nearest-neighbour distance each way, summed; the same value as
    :func:`kittishape.ops.chamfer.chamfer_distance` on float64 tensors.

    Args:
        workers: 2 or more: the two directions side by side on two threads (native kernel;
            the GIL is released either way, so calls on several threads overlap).

    Raises:
        ValueError: a cloud that is not (N, 3) with N ≥ 1, or non-finite points.
    """
    a = np.ascontiguousarray(a, np.float64)
    b = np.ascontiguousarray(b, np.float64)
    for name, x in (("a", a), ("b", b)):
        if x.ndim != 2 or x.shape[1] != 3 or len(x) == 0:
            raise ValueError(f"chamfer_np: {name} must be (N, 3) with N ≥ 1, got {x.shape}")
    if not _NATIVE:
        return float(nn_sq_np(a, b).mean()) + float(nn_sq_np(b, a).mean())
    ab = np.empty(len(a), np.float64)  # (the kernel refuses non-finite points)
    ba = np.empty(len(b), np.float64)
    _nn_native.chamfer(a, b, len(a), len(b), max(1, int(workers)), ab, ba)
    return float(ab.mean()) + float(ba.mean())


class Cloud:
    """A point cloud with its search tree, built once for many nearest-neighbour queries (the
    result tables query each output up to five times): :func:`nn_sq_clouds` and
    :func:`chamfer_clouds` give :func:`nn_sq_np`'s and :func:`chamfer_np`'s values exactly.

    Args:
        points: (N, 3), converted to float64; N ≥ 1 and finite for the tree (else none is
            built and the queries take the functions above, which say what is wrong).
    """

    __slots__ = ("points", "tree")

    def __init__(self, points: np.ndarray) -> None:
        self.points = np.ascontiguousarray(points, np.float64).reshape(-1, 3)
        self.tree = None
        if _NATIVE and len(self.points):
            self.tree = _nn_native.cloud(self.points, len(self.points))

    def __len__(self) -> int:
        return len(self.points)


def nn_sq_clouds(query: Cloud, ref: Cloud) -> np.ndarray:
    """:func:`nn_sq_np` of two clouds (:class:`Cloud`), on their trees."""
    if query.tree is None or ref.tree is None:
        return nn_sq_np(query.points, ref.points)
    out = np.empty(len(query), np.float64)
    _nn_native.cloud_nn_sq(query.tree, ref.tree, out)
    return out


def chamfer_clouds(a: Cloud, b: Cloud) -> float:
    """:func:`chamfer_np` of two clouds (:class:`Cloud`), on their trees (the same value)."""
    if a.tree is None or b.tree is None:
        return chamfer_np(a.points, b.points)
    return float(nn_sq_clouds(a, b).mean()) + float(nn_sq_clouds(b, a).mean())


def native_within_xy() -> bool:
    """Whether :func:`within_xy` runs its native kernel (built, and not switched off)."""
    return _NATIVE


def within_xy(points: np.ndarray, centres: np.ndarray, reach2: np.ndarray) -> list[np.ndarray]:
    """For each of B circles, the rows of ``points`` whose xy lie within it, by the test
    ``(x − cx)² + (y − cy)² ≤ reach2`` in float64 (NumPy's arithmetic, no FMA), rows ascending.

    Args:
        points: (N, C ≥ 2) float32; another dtype takes the NumPy path, in its own precision.
        centres: (B, 2) xy; reach2: (B,) squared radii (NaN or negative: nothing inside).

    Returns:
        B int64 arrays of row indices. The native kernel passes over the points once for all
        circles; the fallback tests every point against every circle.
    """
    centres = np.ascontiguousarray(centres, np.float64).reshape(-1, 2)
    reach2 = np.ascontiguousarray(reach2, np.float64).reshape(-1)
    pts = np.asarray(points)
    if (native_within_xy() and pts.dtype == np.float32
            and pts.ndim == 2 and pts.shape[1] >= 2):
        pts = np.ascontiguousarray(pts)
        counts = np.empty(len(centres), np.int64)
        rows = np.frombuffer(_nn_native.near_xy(pts, len(pts), pts.shape[1], centres, reach2,
                                                len(centres), counts), np.int64)
        return np.split(rows, np.cumsum(counts)[:-1]) if len(centres) else []
    out = []
    for c, r2 in zip(centres, reach2):
        d = pts[:, :2] - c
        out.append(np.flatnonzero((d * d).sum(axis=1) <= r2))
    return out


def _keys_np(q: np.ndarray, r: np.ndarray) -> np.ndarray:
    """q (..., 3), r (..., 3) float64, broadcast → d² of the tie rule (same arithmetic as torch)."""
    d = r - q
    return d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] + d[..., 2] * d[..., 2]


def _unique_first(r: np.ndarray) -> np.ndarray:
    """(M, 3) float64 → indices of the first copy of every distinct point (bitwise; -0.0 and
    0.0 stay apart, which only costs a redo of the rows they tie in)."""
    v = np.ascontiguousarray(r).view(np.dtype((np.void, r.itemsize * 3)))[:, 0]
    return np.unique(v, return_index=True)[1]


def _candidates(q: np.ndarray, r: np.ndarray, kk: int, ub: float, dedupe: bool, workers: int = 1
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One cKDTree per cloud: q (B, N, 3), r (B, M, 3) → the tree's distances (B, N, kk), the
    candidates' indices into r (B, N, kk; M where the bound left a slot empty) and the number
    of points each tree holds (B,). ``dedupe`` builds the trees on the distinct points only, each
    standing for its first copy: a k = 1 query then never ties between copies."""
    b, n, _ = q.shape
    m = r.shape[1]
    tree_d = np.full((b, n, kk), np.inf)
    cand = np.full((b, n, kk), m, np.int64)
    held = np.empty(b, np.int64)
    for i in range(b):
        first = _unique_first(r[i]) if dedupe else None
        pts = r[i] if first is None else r[i][first]
        held[i] = len(pts)
        kq = min(kk, len(pts))
        dd, ii = _tree(pts).query(q[i], kq, distance_upper_bound=ub, workers=workers)
        dd, ii = dd.reshape(n, kq), ii.reshape(n, kq)
        hit = ii < len(pts)
        if first is not None:
            ii = first[np.where(hit, ii, 0)]
        tree_d[i, :, :kq] = dd
        cand[i, :, :kq] = np.where(hit, ii, m)
    return tree_d, cand, held


def _exact(qf: np.ndarray, bi: np.ndarray, r: np.ndarray, tree_d: np.ndarray, cand: np.ndarray,
           held: np.ndarray, k: int, bound: float | None) -> tuple[np.ndarray, np.ndarray]:
    """Rows of tree candidates → the exact k nearest by the tie rule.

    Args:
        qf: (R, 3) query points; bi: (R,) their cloud; r: (B, M, 3).
        tree_d, cand: (R, kk) from :func:`_candidates`; held: (R,) points in the row's tree.

    Returns:
        idx (R, k) int64 and keys (R, k); slots past ``bound`` (or past M) hold M and inf.
    """
    m = r.shape[1]
    kk = cand.shape[1]
    found = cand < m
    key = _keys_np(qf[:, None], r[bi[:, None], np.where(found, cand, 0)])
    key[~found] = np.inf
    # the tree orders by its own rounding; restore (key, index) order where that differs
    ordered = (key[:, 1:] > key[:, :-1]) | (
        (key[:, 1:] == key[:, :-1]) & (cand[:, 1:] >= cand[:, :-1]))
    rows = ~ordered.all(-1)
    if rows.any():
        sub_k, sub_c = key[rows], cand[rows]
        order = np.lexsort((sub_c, sub_k), axis=-1)
        key[rows] = np.take_along_axis(sub_k, order, -1)
        cand[rows] = np.take_along_axis(sub_c, order, -1)
    kf = min(k, kk)
    out_i = np.full((len(qf), k), m, np.int64)
    out_k = np.full((len(qf), k), np.inf)
    out_i[:, :kf] = cand[:, :kf]
    out_k[:, :kf] = key[:, :kf]
    # a point the tree left out has a key ≥ the last candidate's distance² (up to the tree's
    # rounding): where that does not clear the k-th key (or the bound), a left-out point could
    # precede or tie it, so the row is redone by brute force (heavy duplicates do this)
    limit = key[:, kf - 1] if bound is None else np.minimum(key[:, kf - 1], bound * bound)
    redo = (held > kk) & np.isfinite(tree_d[:, -1]) & (
        tree_d[:, -1] ** 2 * (1 - _TREE_EPS) <= limit)
    rows = np.nonzero(redo)[0]
    step = max(1, _CHUNK // (3 * m))
    for j in range(0, len(rows), step):
        sel = rows[j:j + step]
        out_i[sel, :kf], out_k[sel, :kf] = _smallest_by_key(_keys_np(qf[sel, None], r[bi[sel]]),
                                                            kf)
    if bound is not None:
        past = out_k > bound * bound
        out_i[past] = m
        out_k[past] = np.inf
    return out_i, out_k


def _knn_tree(q: np.ndarray, r: np.ndarray, k: int, bound: float | None = None, workers: int = 1
              ) -> tuple[np.ndarray, np.ndarray]:
    """cKDTree path: q (B, N, 3), r (B, M, 3) float64 → idx (B, N, k) int64, keys (B, N, k).

    Exact by the tie rule for every slot whose key is ≤ ``bound²`` (all slots without a bound);
    slots past the bound, or past M, hold index M and key inf. With a bound, a row with no
    point inside gets the nearest point (wherever it is) in slot 0 instead (ball query's rule).
    """
    b, n, _ = q.shape
    m = r.shape[1]
    kk = min(k + (1 if k == 1 else _MARGIN), m)
    ub = np.inf if bound is None else bound * (1 + 1e-6) + 1e-300  # strictly above the bound
    tree_d, cand, held = _candidates(q, r, kk, ub, dedupe=k == 1 and bound is None,
                                     workers=workers)
    bi = np.repeat(np.arange(b), n)
    idx, key = _exact(q.reshape(-1, 3), bi, r, tree_d.reshape(b * n, kk),
                      cand.reshape(b * n, kk), held[bi], k, bound)
    if bound is not None:
        empty = np.nonzero(idx[:, 0] == m)[0]
        if len(empty):  # the nearest point, outside the ball: one more query for those rows
            e_i, e_k = _nearest_rows(q.reshape(-1, 3)[empty], bi[empty], r, workers)
            idx[empty, 0], key[empty, 0] = e_i, e_k
    return idx.reshape(b, n, k), key.reshape(b, n, k)


def _nearest_rows(qf: np.ndarray, bi: np.ndarray, r: np.ndarray, workers: int = 1
                  ) -> tuple[np.ndarray, np.ndarray]:
    """(R, 3) queries of clouds bi (R,) → the nearest point of r (B, M, 3) by the tie rule
    (trees of the distinct points, as for k = 1 in :func:`_knn_tree`)."""
    m = r.shape[1]
    tree_d = np.full((len(qf), 2), np.inf)
    cand = np.full((len(qf), 2), m, np.int64)
    held = np.empty(len(qf), np.int64)
    for c in np.unique(bi):
        sel = np.nonzero(bi == c)[0]
        first = _unique_first(r[c])
        kq = min(2, len(first))
        dd, ii = _tree(r[c][first]).query(qf[sel], kq, workers=workers)
        tree_d[sel, :kq] = dd.reshape(len(sel), kq)
        cand[sel, :kq] = first[ii.reshape(len(sel), kq)]
        held[sel] = len(first)
    i, k = _exact(qf, bi, r, tree_d, cand, held, 1, None)
    return i[:, 0], k[:, 0]


def _smallest_by_key(key: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(S, M) keys → the k smallest by (key, index) per row: (S, k) indices and keys.

    A partition finds each row's k-th key; only the entries up to it (k, or more on ties) are
    then sorted, instead of whole rows."""
    kth = np.partition(key, k - 1, axis=1)[:, k - 1]
    rows, cols = np.nonzero(key <= kth[:, None])  # row-major: columns ascend within a row
    vals = key[rows, cols]
    order = np.lexsort((cols, vals, rows))
    rows, cols, vals = rows[order], cols[order], vals[order]
    start = np.searchsorted(rows, np.arange(len(key)))
    take = start[:, None] + np.arange(k)
    return cols[take], vals[take]
