"""k-nearest-neighbour queries between point clouds: exact, without dense distance matrices.

**Tie rule** (every neighbour op in this package): the neighbours of a query q are ordered by the
key ``(d², j)``, where ``d² = ((q_x − r_x)² + (q_y − r_y)²) + (q_z − r_z)²`` is evaluated in
float64 from the given coordinates (in that order) and ``j`` is the index of r: equal distances go
to the smaller index. A pair's key depends on the two points only, so indices do not depend on the
batch size or on the rest of the batch. (The former dense path, ``|q|² − 2 q·r + |r|²`` as one
fp32 matmul, did: its rounding, ~1e-8 absolute against squared neighbour distances of ~1e-3,
depended on the BLAS blocking, and it swapped near-equal neighbours.) Duplicated points (lifted
inputs repeat points) are exact ties, so the copy with the smaller index comes first.

**Paths** (all give the same indices, by construction and by ``tests/test_ops.py``):

- CPU, large clouds: scipy's ``cKDTree`` per cloud finds ``k + 4`` candidates (2 for k = 1;
  ``workers`` = the torch thread count); their keys are recomputed as above and sorted; a row
  whose candidate set could cut through a tie at the k-th key (heavy duplicates) is redone by
  brute force. For k = 1 the trees hold each distinct point once, standing for its first copy,
  so lifted clouds cause no redos.
- CPU, tiny batches (``B · N · M ≤ 2¹³``, e.g. one 64-point cloud, where building trees costs
  more than a dense pass; measured, see docs/design.md) and every other device (CUDA: no tree
  there): the dense reference ``_knn_dense``.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree

_MARGIN = 4  # candidates beyond k (1 for k = 1): absorb ties at the k-th key without a redo
_DENSE_MAX = 1 << 13  # B · N · M up to which the dense pass beats the trees on the CPU
_CHUNK = 1 << 22  # float64 entries of one dense block (32 MiB): bounds the reference's memory
_TREE_EPS = 1e-9  # relative slack between cKDTree's own float64 distances and the keys


def _check_clouds(op: str, query: torch.Tensor, ref: torch.Tensor, k: int | None = None) -> None:
    """Raise ``ValueError`` unless query (B, N, 3) and ref (B, M, 3) fit, with N, M ≥ 1 and
    k ≥ 1 (k ≤ M is up to each op)."""
    for name, t in (("query", query), ("ref", ref)):
        if not isinstance(t, torch.Tensor):
            raise ValueError(f"{op}: {name} must be a torch.Tensor, got {type(t).__name__}")
        if t.dim() != 3 or t.shape[-1] != 3:
            raise ValueError(f"{op}: {name} must be (B, N, 3), got shape {tuple(t.shape)}")
        if t.shape[1] == 0:
            raise ValueError(f"{op}: {name} has no points (shape {tuple(t.shape)})")
        if not t.is_floating_point():
            raise ValueError(f"{op}: {name} must be floating point, got {t.dtype}")
    if query.shape[0] != ref.shape[0]:
        raise ValueError(f"{op}: batch sizes differ: query {tuple(query.shape)}, "
                         f"ref {tuple(ref.shape)}")
    if query.device != ref.device:
        raise ValueError(f"{op}: query on {query.device}, ref on {ref.device}")
    if k is not None and (not isinstance(k, int) or isinstance(k, bool) or k < 1):
        raise ValueError(f"{op}: k must be an int ≥ 1, got {k!r}")


def _sq_dists_exact(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(B, N, 3), (B, M, 3) → (B, N, M) float64 keys d² of the tie rule (dense, by differences).

    Shared by the dense path and the tests' references; the arithmetic (float64, differences, the
    sum in x, y, z order) is the tie rule's, which the tree path reproduces in NumPy.
    """
    a, b = a.detach().double(), b.detach().double()
    rows = max(1, _CHUNK // max(1, a.shape[0] * b.shape[1] * 3))
    out = []
    for i in range(0, a.shape[1], rows):
        d = b[:, None] - a[:, i:i + rows, None]
        out.append(d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] + d[..., 2] * d[..., 2])
    return torch.cat(out, dim=1)


def _knn_dense(query: torch.Tensor, ref: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Reference: (B, N, k) indices and (B, N, k) float64 keys by the tie rule, k ≤ M, on the
    tensors' device. A stable sort of the keys keeps equal keys in index order."""
    key = _sq_dists_exact(query, ref)
    if not bool(torch.isfinite(key).all()):
        raise ValueError("neighbour search: points must be finite (got NaN or inf)")
    if k == 1:  # argmin returns the first minimum: the tie rule, without a sort
        idx = key.argmin(dim=-1, keepdim=True)
    else:
        idx = key.sort(dim=-1, stable=True).indices[..., :k]
    return idx, key.gather(-1, idx)


def _keys_np(q: np.ndarray, r: np.ndarray) -> np.ndarray:
    """q (..., 3), r (..., 3) float64, broadcast → d² of the tie rule (same arithmetic as torch)."""
    d = r - q
    return d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] + d[..., 2] * d[..., 2]


def _workers() -> int:
    """cKDTree's ``workers``: the torch thread count, so one setting bounds both."""
    return max(1, torch.get_num_threads())


def _unique_first(r: np.ndarray) -> np.ndarray:
    """(M, 3) float64 → indices of the first copy of every distinct point (bitwise; -0.0 and
    0.0 stay apart, which only costs a redo of the rows they tie in)."""
    v = np.ascontiguousarray(r).view(np.dtype((np.void, r.itemsize * 3)))[:, 0]
    return np.unique(v, return_index=True)[1]


def _candidates(q: np.ndarray, r: np.ndarray, kk: int, ub: float, dedupe: bool
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One cKDTree per cloud: q (B, N, 3), r (B, M, 3) → the tree's distances (B, N, kk), the
    candidates' indices into r (B, N, kk; M where the bound left a slot empty) and the number
    of points each tree holds (B,). ``dedupe`` builds the trees on the distinct points only, each
    standing for its first copy: a k = 1 query then never ties between copies."""
    b, n, _ = q.shape
    m = r.shape[1]
    workers = _workers()
    tree_d = np.full((b, n, kk), np.inf)
    cand = np.full((b, n, kk), m, np.int64)
    held = np.empty(b, np.int64)
    for i in range(b):
        first = _unique_first(r[i]) if dedupe else None
        pts = r[i] if first is None else r[i][first]
        held[i] = len(pts)
        kq = min(kk, len(pts))
        dd, ii = cKDTree(pts).query(q[i], kq, distance_upper_bound=ub, workers=workers)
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


def _knn_tree(q: np.ndarray, r: np.ndarray, k: int, bound: float | None = None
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
    tree_d, cand, held = _candidates(q, r, kk, ub, dedupe=k == 1 and bound is None)
    bi = np.repeat(np.arange(b), n)
    idx, key = _exact(q.reshape(-1, 3), bi, r, tree_d.reshape(b * n, kk),
                      cand.reshape(b * n, kk), held[bi], k, bound)
    if bound is not None:
        empty = np.nonzero(idx[:, 0] == m)[0]
        if len(empty):  # the nearest point, outside the ball: one more query for those rows
            e_i, e_k = _nearest_rows(q.reshape(-1, 3)[empty], bi[empty], r)
            idx[empty, 0], key[empty, 0] = e_i, e_k
    return idx.reshape(b, n, k), key.reshape(b, n, k)


def _nearest_rows(qf: np.ndarray, bi: np.ndarray, r: np.ndarray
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
        dd, ii = cKDTree(r[c][first]).query(qf[sel], kq, workers=_workers())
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


def _use_tree(query: torch.Tensor, ref: torch.Tensor) -> bool:
    b, n, _ = query.shape
    return query.device.type == "cpu" and b * n * ref.shape[1] > _DENSE_MAX


def _knn(query: torch.Tensor, ref: torch.Tensor, k: int) -> torch.Tensor:
    """(B, N, k) int64 indices by the tie rule, k ≤ M, on the query's device; no gradient."""
    if not _use_tree(query, ref):
        return _knn_dense(query, ref, k)[0]
    return torch.from_numpy(_knn_tree(_np64(query), _np64(ref), k)[0])


def _np64(t: torch.Tensor) -> np.ndarray:
    """A CPU tensor as a float64 array, converted by NumPy: a torch cast would run on the intra-op
    thread pool, whose barrier stalls for milliseconds on a busy machine."""
    t = t.detach()
    if t.dtype not in (torch.float32, torch.float64):
        t = t.float()
    a = np.asarray(t.numpy(), np.float64)
    if not np.isfinite(a).all():
        raise ValueError("neighbour search: points must be finite (got NaN or inf)")
    return a


def nn_sq_dist(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Squared distance from every point of ``a`` to its nearest neighbour in ``b``.

    The neighbour is found without gradient (tie rule above); the distance is then computed from
    the gathered point, so autograd reaches both ``a`` and the chosen points of ``b``.

    Args:
        a: (B, N, 3) queries, N ≥ 1.
        b: (B, M, 3) references, M ≥ 1.

    Returns:
        (B, N), in ``a``'s dtype (float32 for half inputs), squared input units.

    Raises:
        ValueError: on shapes that do not fit (see ``_check_clouds``).
    """
    _check_clouds("nn_sq_dist", a, b)
    return _gathered_sq_dist(a, b, _knn(a, b, 1)[..., 0])


def _gathered_sq_dist(a: torch.Tensor, b: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """a (B, N, 3), b (B, M, 3), idx (B, N) → |a − b[idx]|² (B, N), differentiable.

    Few, whole-tensor ops (each small torch op may wait on the intra-op pool)."""
    dt = torch.promote_types(a.dtype, torch.float32)
    d = a.to(dt) - torch.gather(b.to(dt), 1, idx[..., None].expand(-1, -1, 3))
    return (d * d).sum(-1)


def knn_indices(query: torch.Tensor, ref: torch.Tensor, k: int) -> torch.Tensor:
    """Indices of the k nearest points of ``ref`` for every point of ``query``.

    Exact, ordered by the tie rule above (nearest first, equal distances by index). A self-query
    (``query is ref``) puts a point first, unless a duplicate of it has a smaller index: then the
    duplicate comes first and the point second (same coordinates either way).

    Args:
        query: (B, N, 3).
        ref: (B, M, 3).
        k: 1 ≤ k ≤ M.

    Returns:
        (B, N, k) int64, on the query's device; no gradient (indices).

    Raises:
        ValueError: shapes that do not fit, k < 1 or k > M.
    """
    _check_clouds("knn_indices", query, ref, k)
    if k > ref.shape[1]:
        raise ValueError(f"knn_indices: k = {k} > {ref.shape[1]} reference points")
    return _knn(query, ref, k)


def knn_indices_naive(query: torch.Tensor, ref: torch.Tensor, k: int) -> torch.Tensor:
    """Dense reference of :func:`knn_indices` (B·N·M float64 keys, stable sort); tests only."""
    _check_clouds("knn_indices_naive", query, ref, k)
    return _knn_dense(query, ref, k)[0]


def nn_sq_dist_naive(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Dense reference of :func:`nn_sq_dist`: (B, N, M) distances by differences in ``a``'s
    dtype, min over M (the gradient goes to the first minimum); tests only."""
    _check_clouds("nn_sq_dist_naive", a, b)
    dt = torch.promote_types(a.dtype, torch.float32)
    d = b.to(dt)[:, None] - a.to(dt)[:, :, None]
    return (d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] + d[..., 2] * d[..., 2]).min(-1).values
