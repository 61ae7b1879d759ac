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

- CPU, with the C kernel built (``native/nn.c``, see :mod:`kittishape.neighbours.search`): a uniform
  grid per reference cloud, every size; the clouds of a batch are split over the torch thread
  count.
- CPU without the kernel, large clouds: scipy's ``cKDTree`` per cloud finds ``k + 4`` candidates
  (2 for k = 1; ``workers`` = the torch thread count); their keys are recomputed as above and
  sorted; a row whose candidate set could cut through a tie at the k-th key (heavy duplicates)
  is redone by brute force. For k = 1 the trees hold each distinct point once, standing for its
  first copy, so lifted clouds cause no redos.
- CPU without the kernel, tiny batches (``B · N · M ≤ 2¹³``, e.g. one 64-point cloud, where
  building trees costs more than a dense pass; docs/history.md) and every other
  device (CUDA: no tree there): the dense reference ``knn_dense``.
"""

from __future__ import annotations

import numpy as np
import torch

from kittishape.neighbours import search as nn_np
from kittishape.neighbours.search import knn_np
from kittishape.neighbours.tree import CHUNK

_DENSE_MAX = 1 << 13  # B · N · M up to which the dense pass beats the trees on the CPU


def check_clouds(op: str, query: torch.Tensor, ref: torch.Tensor, k: int | None = None) -> None:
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
    rows = max(1, CHUNK // max(1, a.shape[0] * b.shape[1] * 3))
    out = []
    for i in range(0, a.shape[1], rows):
        d = b[:, None] - a[:, i:i + rows, None]
        out.append(d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] + d[..., 2] * d[..., 2])
    return torch.cat(out, dim=1)


def knn_dense(query: torch.Tensor, ref: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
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


def tree_workers() -> int:
    """Threads of the host search (the kernel's, or cKDTree's ``workers``): the torch thread
    count, so one setting bounds both."""
    return max(1, torch.get_num_threads())


def use_tree(query: torch.Tensor, ref: torch.Tensor) -> bool:
    """Whether the search runs on the host (C kernel or cKDTree) rather than densely."""
    b, n, _ = query.shape
    return query.device.type == "cpu" and (nn_np._NATIVE or b * n * ref.shape[1] > _DENSE_MAX)


def knn_exact(query: torch.Tensor, ref: torch.Tensor, k: int) -> torch.Tensor:
    """(B, N, k) int64 indices by the tie rule, k ≤ M, on the query's device; no gradient."""
    if not use_tree(query, ref):
        return knn_dense(query, ref, k)[0]
    idx, _ = knn_np(as_float64(query), as_float64(ref), k, workers=tree_workers())
    return torch.from_numpy(idx)


def as_float64(t: torch.Tensor) -> np.ndarray:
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
        ValueError: on shapes that do not fit (see ``check_clouds``).
    """
    check_clouds("nn_sq_dist", a, b)
    return gathered_sq_dist(a, b, knn_exact(a, b, 1)[..., 0])


def gathered_sq_dist(a: torch.Tensor, b: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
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
    check_clouds("knn_indices", query, ref, k)
    if k > ref.shape[1]:
        raise ValueError(f"knn_indices: k = {k} > {ref.shape[1]} reference points")
    return knn_exact(query, ref, k)


def knn_indices_naive(query: torch.Tensor, ref: torch.Tensor, k: int) -> torch.Tensor:
    """Dense reference of :func:`knn_indices` (B·N·M float64 keys, stable sort); tests only."""
    check_clouds("knn_indices_naive", query, ref, k)
    return knn_dense(query, ref, k)[0]


def nn_sq_dist_naive(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Dense reference of :func:`nn_sq_dist`: (B, N, M) distances by differences in ``a``'s
    dtype, min over M (the gradient goes to the first minimum); tests only."""
    check_clouds("nn_sq_dist_naive", a, b)
    dt = torch.promote_types(a.dtype, torch.float32)
    d = b.to(dt)[:, None] - a.to(dt)[:, :, None]
    return (d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] + d[..., 2] * d[..., 2]).min(-1).values
