"""The cKDTree path of :mod:`kittishape.neighbours.search` (no C kernel): the same indices and
keys, by the tie rule.

Per query ``k + 4`` candidates (2 for k = 1) from scipy's ``cKDTree``; their keys are recomputed
by the rule and sorted; a row whose candidate set could cut through a tie at the k-th key (heavy
duplicates) is redone by brute force. For k = 1 the trees hold each distinct point once,
standing for its first copy, so lifted clouds cause no redos.
"""

from __future__ import annotations

import numpy as np

MARGIN = 4  # candidates beyond k (1 for k = 1): absorb ties at the k-th key without a redo
CHUNK = 1 << 22  # float64 entries of one dense block (32 MiB): bounds the reference's memory
_TREE_EPS = 1e-9  # relative slack between cKDTree's own float64 distances and the keys


def _tree(points: np.ndarray):
    from scipy.spatial import cKDTree  # only the fallback needs scipy (a slow import)

    return cKDTree(points)



def keys_np(q: np.ndarray, r: np.ndarray) -> np.ndarray:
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
    key = keys_np(qf[:, None], r[bi[:, None], np.where(found, cand, 0)])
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
    step = max(1, CHUNK // (3 * m))
    for j in range(0, len(rows), step):
        sel = rows[j:j + step]
        out_i[sel, :kf], out_k[sel, :kf] = _smallest_by_key(keys_np(qf[sel, None], r[bi[sel]]),
                                                            kf)
    if bound is not None:
        past = out_k > bound * bound
        out_i[past] = m
        out_k[past] = np.inf
    return out_i, out_k


def knn_tree(q: np.ndarray, r: np.ndarray, k: int, bound: float | None = None, workers: int = 1
              ) -> tuple[np.ndarray, np.ndarray]:
    """cKDTree path: q (B, N, 3), r (B, M, 3) float64 → idx (B, N, k) int64, keys (B, N, k).

    Exact by the tie rule for every slot whose key is ≤ ``bound²`` (all slots without a bound);
    slots past the bound, or past M, hold index M and key inf. With a bound, a row with no
    point inside gets the nearest point (wherever it is) in slot 0 instead (ball query's rule).
    """
    b, n, _ = q.shape
    m = r.shape[1]
    kk = min(k + (1 if k == 1 else MARGIN), m)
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
    (trees of the distinct points, as for k = 1 in :func:`knn_tree`)."""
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
