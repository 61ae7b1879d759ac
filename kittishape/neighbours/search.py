"""Exact neighbour search on NumPy arrays, without torch: the C kernels, or scipy's cKDTree.

The tie rule of :mod:`kittishape.ops.knn`: neighbours ordered by ``(d², j)`` with
``d² = ((r_x − q_x)² + (r_y − q_y)²) + (r_z − q_z)²`` in float64 and ``j`` the index into the
reference; equal keys go to the smaller index.

Two implementations, one result:

- the native kernel (:data:`kittishape.native.nn_kernel`, built by ``setup.py``): a uniform
  grid per reference cloud; each query visits the cells overlapping a cube around it, growing
  the cube until no unvisited point can precede or tie the k-th key. Exact by construction (keys
  in float64 by the rule, the grid only prunes, with a margin far above the rounding of the
  cell assignment). The nearest-neighbour keys alone (:func:`nn_sq_np`, :func:`chamfer_np`)
  take the kernel's k = 1 path instead: a tree of boxes over the distinct points in Morton
  order, queries 16 at a time, pruned by gaps summed as keys are (no margin needed); the same
  float64 keys.
- scipy's ``cKDTree`` (the fallback without a compiler, :mod:`kittishape.neighbours.tree`):
  ``k + 4`` candidates per query, keys recomputed and sorted, rows that could cut through a tie
  redone by brute force.

This module imports no torch, so the result tables (:func:`chamfer_np`, fidelity) cost no torch
import for the methods that do not run the network.
"""

from __future__ import annotations

import numpy as np

from kittishape.native import nn_kernel as _nn_native  # None: the cKDTree path, same indices
from kittishape.neighbours.tree import knn_tree

_NATIVE = _nn_native is not None  # tests switch the kernel off to check the fallback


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
    idx, key = knn_tree(q, r, k, bound, workers)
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
