"""k-nearest-neighbour queries between point clouds: exact, without dense distance matrices.

**Tie rule** (every neighbour op in this package): the neighbours of a query q are ordered by the
key ``(d², j)``, where ``d² = ((q_x − r_x)² + (q_y − r_y)²) + (q_z − r_z)²`` is evaluated in
float64 from the given coordinates (in that order) and ``j`` is the index of r: equal distances go
to the smaller index. A pair's key depends on the two points only, so indices do not depend on the
batch size or on the rest of the batch. (The former dense path, ``|q|² − 2 q·r + |r|²`` as one
fp32 matmul, did: its rounding, up to ~1e-8 on 1e-4-sized squared distances, came from the BLAS
blocking, and it swapped near-equal neighbours.) Duplicated points (lifted inputs repeat points)
are exact ties, so the copy with the smaller index comes first.

**Paths** (all give the same indices, by construction and by ``tests/test_ops.py``):

- CPU, large clouds: scipy's ``cKDTree`` per cloud finds ``k + 4`` candidates (2 for k = 1;
  ``workers`` = the torch thread count); their keys are recomputed as above and sorted; a row
  whose candidate set could cut through a tie at the k-th key (heavy duplicates) is redone by
  brute force.
- CPU, small clouds (``N · M ≤ 2¹⁶`` per cloud, where building trees costs more than a dense
  pass) and every other device (CUDA: no tree there): the dense reference ``_knn_dense``.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree

_MARGIN = 4  # candidates beyond k (1 for k = 1): absorb ties at the k-th key without a redo
_DENSE_MAX = 1 << 16  # N · M per cloud up to which the dense pass beats the trees on the CPU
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
    if k == 1:  # argmin returns the first minimum: the tie rule, without a sort
        idx = key.argmin(dim=-1, keepdim=True)
    else:
        idx = key.sort(dim=-1, stable=True).indices[..., :k]
    return idx, key.gather(-1, idx)


def _keys_np(q: np.ndarray, r: np.ndarray) -> np.ndarray:
    """q (..., 3), r (..., 3) float64, broadcast → d² of the tie rule (same arithmetic as torch)."""
    d = r - q
    return d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] + d[..., 2] * d[..., 2]


def _knn_tree(q: np.ndarray, r: np.ndarray, k: int, bound: float | None = None
              ) -> tuple[np.ndarray, np.ndarray]:
    """cKDTree path: q (B, N, 3), r (B, M, 3) float64 → idx (B, N, k) int64, keys (B, N, k).

    Exact by the tie rule for every slot whose key is ≤ ``bound²`` (all slots without a bound);
    slots past the bound, or past M, hold index M and key inf.
    """
    b, n, _ = q.shape
    m = r.shape[1]
    kk = min(k + (1 if k == 1 else _MARGIN), m)
    ub = np.inf if bound is None else bound * (1 + 1e-6) + 1e-300  # strictly above the bound
    workers = max(1, torch.get_num_threads())
    tree_d = np.empty((b, n, kk))
    cand = np.empty((b, n, kk), np.int64)
    for i in range(b):
        dd, ii = cKDTree(r[i]).query(q[i], kk, distance_upper_bound=ub, workers=workers)
        tree_d[i] = dd.reshape(n, kk)
        cand[i] = ii.reshape(n, kk)
    found = cand < m
    safe = np.where(found, cand, 0)
    key = _keys_np(q[:, :, None], np.take_along_axis(r[:, None], safe[..., None], axis=2))
    key[~found] = np.inf
    cand[~found] = m
    # the tree orders by its own rounding; restore (key, index) order where it differs
    ordered = (key[..., 1:] > key[..., :-1]) | (
        (key[..., 1:] == key[..., :-1]) & (cand[..., 1:] >= cand[..., :-1]))
    rows = ~ordered.all(-1)
    if rows.any():
        sub_k, sub_c = key[rows], cand[rows]
        order = np.lexsort((sub_c, sub_k), axis=-1)
        key[rows] = np.take_along_axis(sub_k, order, -1)
        cand[rows] = np.take_along_axis(sub_c, order, -1)
    out_i = np.full((b, n, k), m, np.int64)
    out_k = np.full((b, n, k), np.inf)
    kf = min(k, kk)
    out_i[..., :kf] = cand[..., :kf]
    out_k[..., :kf] = key[..., :kf]
    if kk < m:
        # a point the tree left out has a key ≥ its last candidate's distance² (up to the tree's
        # rounding): if that bound does not clear the k-th key (or the bound), a left-out point
        # could precede or tie it. Redo those rows densely.
        limit = key[..., kf - 1] if bound is None else np.minimum(key[..., kf - 1], bound * bound)
        left_out = tree_d[..., -1] ** 2 * (1 - _TREE_EPS)
        redo = np.isfinite(tree_d[..., -1]) & (left_out <= limit)
        if redo.any():
            bi, ni = np.nonzero(redo)
            full = _keys_np(q[bi, ni][:, None], r[bi])  # (R, M)
            order = np.argsort(full, axis=-1, kind="stable")[:, :kf]
            out_i[bi, ni, :kf] = order
            out_k[bi, ni, :kf] = np.take_along_axis(full, order, -1)
    if bound is not None:
        past = out_k > bound * bound
        out_i[past] = m
        out_k[past] = np.inf
    return out_i, out_k


def _use_tree(query: torch.Tensor, ref: torch.Tensor) -> bool:
    return query.device.type == "cpu" and query.shape[1] * ref.shape[1] > _DENSE_MAX


def _knn(query: torch.Tensor, ref: torch.Tensor, k: int) -> torch.Tensor:
    """(B, N, k) int64 indices by the tie rule, k ≤ M, on the query's device; no gradient."""
    if not _use_tree(query, ref):
        return _knn_dense(query, ref, k)[0]
    q = query.detach().double().numpy()
    r = ref.detach().double().numpy()
    return torch.from_numpy(_knn_tree(q, r, k)[0])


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
    """a (B, N, 3), b (B, M, 3), idx (B, N) → |a − b[idx]|² (B, N), differentiable."""
    dt = torch.promote_types(a.dtype, torch.float32)
    nb = torch.gather(b, 1, idx[..., None].expand(-1, -1, 3)).to(dt)
    d = a.to(dt) - nb
    return d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] + d[..., 2] * d[..., 2]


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
