"""The tensor ops against their brute-force twins: k-NN, ball query, nearest distance, Chamfer,
FPS (C kernel, NumPy, torch), 6D rotations; tie rules, edge cases, gradients, argument checks."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import kittishape.neighbours.search as nn_np
import kittishape.neighbours.tree as tree_mod
import kittishape.neighbours.xy as xy_mod
import kittishape.ops.knn as knn_mod
from kittishape.datasets.simcars import draw_disturbance
from kittishape.native import fps_kernel, nn_kernel
from kittishape.ops import (
    ball_query,
    chamfer_distance,
    furthest_point_sample,
    knn_indices,
    nn_sq_dist,
    rotation_6d_to_matrix,
)
from kittishape.ops import fps as fps_mod
from kittishape.ops.ball_query import ball_query_naive
from kittishape.ops.chamfer import chamfer_distance_naive, chamfer_np
from kittishape.ops.fps import _fps_c, _fps_numpy, _fps_torch
from kittishape.ops.knn import knn_indices_naive, nn_sq_dist_naive
from tests.helpers import car

CUDA = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
# the kernel-vs-reference checks; a build without the kernel fails test_fps_kernel_is_built only
FPS_KERNEL = pytest.mark.skipif(fps_kernel is None, reason="the FPS kernel is not built")


def lifted(x: torch.Tensor, distinct: int, seed: int) -> torch.Tensor:
    """Keep ``distinct`` points of each cloud and repeat them at random (frames.resample)."""
    g = torch.Generator().manual_seed(seed)
    rep = torch.randint(0, distinct, (x.shape[1] - distinct,), generator=g)
    return torch.cat([x[:, :distinct], x[:, rep]], dim=1)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


@pytest.fixture(params=["native", "tree", "dense"])
def path(request, monkeypatch):
    """Run a test through the C grid kernel, the k-d tree path (also on small clouds) and the
    dense path."""
    if request.param == "native" and nn_kernel is None:
        pytest.skip("the neighbour kernel is not built")
    monkeypatch.setattr(nn_np, "_NATIVE", request.param == "native")
    monkeypatch.setattr(knn_mod, "_DENSE_MAX", 1 << 40 if request.param == "dense" else 0)
    return request.param


CLOUDS = {  # name → (query, reference), small enough for the brute-force twins
    "random": lambda: (torch.rand(2, 150, 3), torch.rand(2, 100, 3)),
    "car": lambda: (car(2, 250, 1), car(2, 200, 2)),
    "duplicates": lambda: (car(2, 200, 3), lifted(car(2, 150, 4), 40, 0)),
    "five distinct": lambda: (car(2, 100, 5), lifted(car(2, 120, 6), 5, 1)),
    "grid (exact ties)": lambda: (torch.rand(1, 150, 3).mul(6).round().div(6),
                                  torch.stack(torch.meshgrid(*[torch.linspace(0, 1, 7)] * 3,
                                                             indexing="ij"), -1).reshape(1, -1, 3)),
}


# ---------------------------------------------------------------- k-NN


@pytest.mark.parametrize("name", CLOUDS)
@pytest.mark.parametrize("k", [1, 2, 9, 16])
def test_knn_equals_brute_force(path, name, k):
    q, r = CLOUDS[name]()
    assert torch.equal(knn_indices(q, r, k), knn_indices_naive(q, r, k))
    assert torch.equal(knn_indices(r, r, k), knn_indices_naive(r, r, k))  # self-query


def test_knn_at_the_network_shape():
    """The refiner's graph: 2048 × 2048, k = 9, through the tree path (the default there)."""
    p = torch.cat([car(1, 2048, 7), lifted(car(1, 2048, 8), 200, 2)])
    assert knn_mod.use_tree(p, p)
    assert torch.equal(knn_indices(p, p, 9), knn_indices_naive(p, p, 9))


def test_knn_tie_rule_smaller_index_first(path):
    # four points at distance 1 from the origin, and a copy of one of them
    r = torch.tensor([[[0.0, 1, 0], [1, 0, 0], [0, 0, 1], [0, -1, 0], [1, 0, 0], [3, 3, 3]]])
    q = torch.zeros(1, 1, 3)
    assert knn_indices(q, r, 5).tolist() == [[[0, 1, 2, 3, 4]]]
    # self-query with a duplicate of lower index: the copy comes first, then the point
    assert knn_indices(r, r, 2)[0, 4].tolist() == [1, 4]
    assert knn_indices(r, r, 2)[0, 1].tolist() == [1, 4]


def test_knn_is_independent_of_the_batch(path):
    x = torch.cat([car(3, 300, 9), lifted(car(2, 300, 10), 60, 3)])
    full = knn_indices(x, x, 9)
    for b in range(len(x)):
        assert torch.equal(knn_indices(x[b:b + 1], x[b:b + 1], 9)[0], full[b])
    assert torch.equal(knn_indices(x.flip(0), x.flip(0), 9), full.flip(0))
    c = car(5, 200, 23)
    balls = ball_query(c, x, 0.05, 8)
    for b in range(len(x)):
        assert torch.equal(ball_query(c[b:b + 1], x[b:b + 1], 0.05, 8)[0], balls[b])


def test_knn_k_equals_m_and_dtypes(path):
    q, r = car(2, 50, 11), car(2, 12, 12)
    idx = knn_indices(q, r, 12)
    assert idx.shape == (2, 50, 12) and idx.dtype == torch.int64
    assert torch.equal(idx.sort(-1).values, torch.arange(12).expand(2, 50, 12))
    assert torch.equal(knn_indices(q.double(), r.double(), 5), knn_indices(q, r, 5))
    assert torch.equal(knn_indices(q.bfloat16(), r.bfloat16(), 5),
                       knn_indices_naive(q.bfloat16(), r.bfloat16(), 5))


# ---------------------------------------------------------------- ball query


@pytest.mark.parametrize("name", CLOUDS)
@pytest.mark.parametrize("radius", [1e-3, 0.05, 0.2, 2.0])
def test_ball_query_equals_brute_force(path, name, radius):
    c, p = CLOUDS[name]()
    assert torch.equal(ball_query(c, p, radius, 8), ball_query_naive(c, p, radius, 8))


def test_ball_query_semantics(path):
    c, p = car(2, 300, 13), car(2, 200, 14)
    idx = ball_query(c, p, 0.05, 8)
    d = (torch.gather(p, 1, idx.reshape(2, -1, 1).expand(-1, -1, 3)).reshape(2, 300, 8, 3)
         - c[:, :, None]).norm(dim=-1)
    nearest = knn_indices(c, p, 1)[..., 0]
    assert torch.equal(idx[..., 0], nearest)  # slot 0 is always the nearest point
    inside = d <= 0.05 + 1e-6
    # slots are either inside the ball or repeat the nearest point
    assert (inside | (idx == idx[..., :1])).all()
    empty = ~inside[..., 0]
    assert empty.any() and (idx[empty] == nearest[empty][:, None]).all()


def test_ball_query_fewer_points_than_k(path):
    c, p = car(2, 40, 15), car(2, 5, 16)
    idx = ball_query(c, p, 10.0, 8)  # every point inside: 5 of them, then the nearest again
    assert idx.shape == (2, 40, 8)
    assert torch.equal(idx[..., :5].sort(-1).values, torch.arange(5).expand(2, 40, 5))
    assert (idx[..., 5:] == idx[..., :1]).all()
    assert torch.equal(idx, ball_query_naive(c, p, 10.0, 8))


# ---------------------------------------------------------------- nearest distance, Chamfer


@pytest.mark.parametrize("name", CLOUDS)
def test_nn_sq_dist_and_chamfer_equal_brute_force(path, name):
    a, b = CLOUDS[name]()
    torch.testing.assert_close(nn_sq_dist(a, b), nn_sq_dist_naive(a, b), rtol=1e-5, atol=1e-12)
    torch.testing.assert_close(chamfer_distance(a, b), chamfer_distance_naive(a, b),
                               rtol=1e-4, atol=0)
    a64, b64 = a.double(), b.double()
    for i in range(len(a)):
        assert chamfer_np(a64[i].numpy(), b64[i].numpy()) == pytest.approx(
            float(chamfer_distance_naive(a64[i], b64[i])), rel=1e-12)


@pytest.mark.parametrize("n", [1792, 2048])
def test_chamfer_at_the_training_shape(n):
    a, b = car(2, n, 17), car(2, 2048, 18)
    assert knn_mod.use_tree(a, b)
    torch.testing.assert_close(chamfer_distance(a, b), chamfer_distance_naive(a, b),
                               rtol=1e-4, atol=0)
    assert chamfer_np(a[0].double().numpy(), b[0].double().numpy()) == pytest.approx(
        float(chamfer_distance_naive(a[0].double(), b[0].double())), rel=1e-10)


@pytest.mark.parametrize("name", ["random", "car", "duplicates"])
def test_chamfer_and_nn_gradients_match_brute_force(path, name):
    a, b = (x.double() for x in CLOUDS[name]())
    grads = []
    for fn in (chamfer_distance, chamfer_distance_naive):
        ag, bg = a.clone().requires_grad_(True), b.clone().requires_grad_(True)
        fn(ag, bg).sum().backward()
        grads.append((ag.grad, bg.grad))
    torch.testing.assert_close(grads[0], grads[1], rtol=1e-10, atol=1e-12)
    for fn in (nn_sq_dist, nn_sq_dist_naive):
        ag, bg = a.clone().requires_grad_(True), b.clone().requires_grad_(True)
        (fn(ag, bg) * torch.arange(ag.shape[1], dtype=a.dtype)).sum().backward()
        grads.append((ag.grad, bg.grad))
    torch.testing.assert_close(grads[2], grads[3], rtol=1e-10, atol=1e-12)
    assert grads[0][1].abs().sum() > 0  # the gradient reaches the reference cloud


def test_chamfer_gradcheck(path):
    a = torch.rand(1, 12, 3, dtype=torch.float64, requires_grad=True)
    b = torch.rand(1, 9, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(chamfer_distance, (a, b))


def test_chamfer_unbatched_and_identity():
    a = car(2, 300, 19)
    assert chamfer_distance(a[0], a[1]).shape == ()
    assert float(chamfer_distance(a[0], a[1])) == pytest.approx(
        float(chamfer_distance(a, a[[1, 0]])[0]))
    assert torch.equal(chamfer_distance(a, a), torch.zeros(2))


# ---------------------------------------------------------------- the C grid kernel


def test_neighbour_kernel_is_built():
    assert nn_kernel is not None, "the neighbour kernel did not build (setup.py)"


def test_result_tables_import_no_torch():
    """The neighbour search of the tables (nn_np, consistency, fidelity) stays torch-free, so
    ``complete --method accumulate / raw`` never pays torch's import."""
    import subprocess
    import sys

    code = ("import sys, kittishape.neighbours.search, kittishape.metrics.consistency, "
            "kittishape.metrics.fidelity; print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_ops_exports_the_functions():
    # the submodule kittishape.ops.ball_query must not shadow the function of the same name
    import kittishape.ops as ops
    import kittishape.ops.ball_query  # noqa: F401

    assert callable(ops.ball_query) and ops.ball_query is ball_query


def awkward_clouds(seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """(query, reference) float64 pairs that stress a grid: flat, a line, one point, all equal,
    queries far outside, metre-scale and 1e4-scale coordinates, clustered, exact ties."""
    rng = np.random.default_rng(seed)
    flat = rng.random((1, 300, 3))
    flat[..., 2] = 0.25
    line = np.zeros((1, 200, 3))
    line[..., 0] = rng.random(200)
    cluster = np.concatenate([rng.normal(0, 1e-4, (1, 250, 3)), rng.random((1, 50, 3)) * 10], 1)
    grid = np.stack(np.meshgrid(*[np.arange(6.0)] * 3, indexing="ij"), -1).reshape(1, -1, 3)
    far = rng.random((1, 100, 3)) * 100 - 50
    return [
        (rng.random((1, 200, 3)), flat), (flat, flat), (line, line), (far, line),
        (rng.random((1, 50, 3)), rng.random((1, 1, 3))),
        (rng.random((1, 50, 3)), np.full((1, 40, 3), 0.5)),
        (far, rng.random((1, 300, 3))), (cluster, cluster),
        (rng.random((1, 200, 3)) * 80 - 40, rng.random((1, 400, 3)) * 80 - 40),
        (rng.random((1, 100, 3)) * 1e4, rng.random((1, 300, 3)) * 1e4 + 0.5),
        (np.round(rng.random((1, 150, 3)) * 5), grid), (grid, grid),
    ]


@pytest.mark.skipif(nn_kernel is None, reason="the neighbour kernel is not built")
@pytest.mark.parametrize("seed", [0, 1])
def test_neighbour_kernel_on_awkward_clouds(seed, monkeypatch):
    """The grid prunes only: on clouds that make cell sizes or bounds awkward it still gives the
    brute-force indices and keys, for k-NN, bounded k-NN and ball queries."""
    for q, r in awkward_clouds(seed):
        qt, rt = torch.from_numpy(q), torch.from_numpy(r)
        m = r.shape[1]
        for k in sorted({1, 3, 9, min(16, m)}):
            if k > m:
                continue
            idx, key = nn_np.knn_np(q, r, k)
            want_i, want_k = knn_mod.knn_dense(qt, rt, k)
            assert np.array_equal(idx, want_i.numpy()) and np.array_equal(key, want_k.numpy())
        scale = float(np.ptp(r)) or 1.0
        for radius in (1e-3 * scale, 0.1 * scale, 0.7 * scale):
            got = nn_np.knn_np(q, r, 8, bound=radius, ball=True)[0]
            assert np.array_equal(got, ball_query_naive(qt, rt, radius, 8).numpy())
            idx, key = nn_np.knn_np(q, r, 8, bound=radius)
            monkeypatch.setattr(nn_np, "_NATIVE", False)
            t_idx, t_key = nn_np.knn_np(q, r, 8, bound=radius)
            monkeypatch.setattr(nn_np, "_NATIVE", True)
            assert np.array_equal(idx, t_idx) and np.array_equal(key, t_key)


@pytest.mark.skipif(nn_kernel is None, reason="the neighbour kernel is not built")
def test_neighbour_kernel_threads_change_nothing():
    x = torch.cat([car(5, 700, 30), lifted(car(3, 700, 31), 90, 4)]).double().numpy()
    one = nn_np.knn_np(x, x, 9, workers=1)
    for w in (2, 3, 8, 64, 100):
        got = nn_np.knn_np(x, x, 9, workers=w)
        assert np.array_equal(got[0], one[0]) and np.array_equal(got[1], one[1])
    assert np.array_equal(nn_np.knn_np(x, x[:, ::-1], 8, bound=0.05, ball=True, workers=3)[0],
                          nn_np.knn_np(x, x[:, ::-1], 8, bound=0.05, ball=True)[0])


# ---------------------------------------------------------------- the k = 1 kernel (nn_sq, chamfer)

NN1 = pytest.mark.skipif(nn_kernel is None, reason="the neighbour kernel is not built")


def brute_nn_sq(q: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Every pair's key by the tie rule's arithmetic, the smallest per query (NumPy; 256
    queries at a time)."""
    return np.concatenate([np.min(tree_mod.keys_np(q[i:i + 256, None, :], r[None, :, :]), axis=1)
                           for i in range(0, len(q), 256)] or [np.zeros(0)])


def nn1_clouds() -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """(query, reference) float64 pairs: both sides of the brute-force threshold (64 queries),
    sizes off the leaf size, copies, one point, far apart, identical, awkward grids."""
    rng = np.random.default_rng(7)
    c = car(2, 2048, 40).double().numpy()
    dup = lifted(car(1, 2048, 41), 37, 5).double().numpy()[0]  # 37 distinct, repeated
    crowd = np.concatenate([rng.normal(0, 1e-9, (300, 3)), rng.random((20, 3)) * 50])
    column = np.concatenate([np.full((200, 3), 0.3), [[5.0, 5.0, 5.0]]])  # one Morton code
    column[:200, 2] += np.arange(200) * 1e-7  # ... but distinct points
    grid = np.stack(np.meshgrid(*[np.arange(7.0)] * 3, indexing="ij"), -1).reshape(-1, 3)
    signed = grid - 3  # zeros of both signs below
    signed[::2] *= -1.0
    out = {
        "car 2048 x 2048": (c[0], c[1]),
        "car 2048 x copies": (c[0], dup),
        "copies x car": (dup, c[1]),
        "identical": (c[0], c[0].copy()),
        "one reference point": (c[0][:500], c[1][:1]),
        "one query": (c[0][:1], c[1]),
        "64 and 65 queries": (c[0][:64], c[1][:333]),
        "65 queries": (c[0][:65], c[1][:333]),
        "far apart": (c[0][:700] + np.array([40.0, -3.0, 7.0]), c[1][:900]),
        "far, one side": (c[0] * 3.0, c[1][c[1][:, 0] > 0.2]),
        "all equal": (c[0][:300], np.full((100, 3), 0.25)),
        "crowded codes": (crowd[::-1].copy(), crowd),
        "crowded copies": (crowd[:40], crowd[rng.integers(0, 60, 900)]),
        "same x, y": (column[rng.permutation(200)] + [0, 0, 5e-8], column),
        "grid (exact ties)": (np.round(rng.random((400, 3)) * 6), grid),
        "signed zeros": (signed, -signed),
        "1e4 scale": (rng.random((500, 3)) * 1e4, rng.random((777, 3)) * 1e4 + 0.5),
        "float32 points": (c[0].astype(np.float32).astype(np.float64),
                           dup.astype(np.float32).astype(np.float64)),
    }
    for n in (1, 2, 31, 33, 1000):  # reference sizes around and off the leaf size (32)
        out[f"{n} reference points"] = (c[1][:200], c[0][:n])
    return out


NN1_CLOUDS = nn1_clouds()


@NN1
@pytest.mark.parametrize("name", NN1_CLOUDS)
def test_nn_sq_kernel_equals_brute_force(name):
    """The k = 1 path's keys are the brute-force float64 keys, bit for bit, each way."""
    q, r = NN1_CLOUDS[name]
    for a, b in ((q, r), (r, q)):
        want = brute_nn_sq(a, b)
        got = nn_np.nn_sq_np(a, b)
        assert got.dtype == np.float64 and got.shape == (len(a),)
        assert np.array_equal(got, want)
        assert np.array_equal(got, nn_np.knn_np(a[None], b[None], 1)[1][0, :, 0])  # the grid


@NN1
@pytest.mark.parametrize("name", NN1_CLOUDS)
def test_chamfer_kernel_equals_brute_force(name):
    """Both directions in one call (one or two threads): the brute-force keys' means."""
    a, b = NN1_CLOUDS[name]
    want_ab, want_ba = brute_nn_sq(a, b), brute_nn_sq(b, a)
    ab, ba = np.empty(len(a)), np.empty(len(b))
    for workers in (1, 2):
        nn_kernel.chamfer(np.ascontiguousarray(a), np.ascontiguousarray(b), len(a),
                                 len(b), workers, ab, ba)
        assert np.array_equal(ab, want_ab) and np.array_equal(ba, want_ba)
        assert chamfer_np(a, b, workers=workers) == float(want_ab.mean()) + float(want_ba.mean())


@NN1
@pytest.mark.parametrize("seed", range(3))
def test_nn_sq_kernel_stress(seed):
    """Random clouds (uniform, box faces, a lattice with ties, clusters) against queries near,
    off and far from them: the brute-force keys every time."""
    rng = np.random.default_rng(100 + seed)
    for trial in range(8):
        n, m = int(rng.integers(65, 700)), int(rng.integers(1, 700))
        kind = trial % 4
        if kind == 0:
            r = rng.random((m, 3))
        elif kind == 1:
            half = np.array([0.44, 0.18, 0.16])
            r = rng.uniform(-1, 1, (m, 3)) * half
            face = rng.integers(0, 3, m)
            r[np.arange(m), face] = np.sign(r[np.arange(m), face]) * half[face]
        elif kind == 2:
            r = np.round(rng.random((m, 3)) * 5) / 5
        else:
            r = rng.normal(0, 0.01, (m, 3)) + rng.integers(0, 4, (m, 1)) * 0.3
        base = r[rng.integers(0, m, n)]
        for q in [base + rng.normal(0, s, base.shape) for s in (0, 1e-6, 1e-3, 0.05, 0.3)] + [
                base * 2 + 5, rng.random((n, 3)) * 3 - 1]:
            assert np.array_equal(nn_np.nn_sq_np(q, r), brute_nn_sq(q, r))


def test_chamfer_np_native_and_fallback_agree(monkeypatch):
    a, b = NN1_CLOUDS["car 2048 x copies"]
    got = chamfer_np(a, b)
    monkeypatch.setattr(nn_np, "_NATIVE", False)  # the cKDTree path
    assert chamfer_np(a, b) == got
    assert np.array_equal(nn_np.nn_sq_np(b, a), brute_nn_sq(b, a))


@NN1
def test_nn_sq_kernel_arguments():
    x = np.zeros((4, 3))
    with pytest.raises(ValueError, match="buffer sizes"):
        nn_kernel.nn_sq(x, x, 5, 4, np.empty(5))
    with pytest.raises(ValueError, match="need m >= 1"):
        nn_kernel.nn_sq(x, x[:0], 4, 0, np.empty(4))
    with pytest.raises(ValueError, match="need n, m >= 1"):
        nn_kernel.chamfer(x[:0], x, 0, 4, 1, np.empty(0), np.empty(4))
    assert nn_np.nn_sq_np(np.zeros((0, 3)), x).shape == (0,)
    assert np.isnan(nn_np.nn_sq_np(x, np.zeros((0, 3)))).all()
    with pytest.raises(ValueError, match="finite"):
        nn_np.nn_sq_np(np.full((100, 3), np.nan), x)
    with pytest.raises(ValueError, match="finite"):
        chamfer_np(x, np.full((100, 3), np.inf))


def brute_within_xy(points: np.ndarray, centres: np.ndarray, reach2: np.ndarray) -> list:
    """Row by row, circle by circle: the crop's pre-filter as crop_box writes it."""
    out = []
    for c, r2 in zip(centres, reach2):
        rows = []
        for i, p in enumerate(points):
            dx, dy = float(p[0]) - float(c[0]), float(p[1]) - float(c[1])
            if dx * dx + dy * dy <= r2:
                rows.append(i)
        out.append(np.array(rows, np.int64))
    return out


@pytest.mark.parametrize("seed", range(6))
def test_within_xy_equals_brute_force(seed):
    """The crop's one-pass pre-filter (native kernel and NumPy fallback) against a loop over
    rows and circles: duplicates, points on the circle, NaN and inf points, NaN / negative /
    -0 / infinite radii, NaN centres, far outliers, no circles, no points."""
    rng = np.random.default_rng(seed)
    n, b = (0, 3) if seed == 0 else (int(rng.integers(50, 700)), int(rng.integers(1, 25)))
    pts = (rng.normal(size=(n, 4)) * rng.uniform(2, 30)).astype(np.float32)
    centres = rng.normal(size=(b, 2)) * 15
    reach2 = rng.uniform(0, 6, b) ** 2
    if n:
        pts[rng.integers(0, n, 20)] = pts[0]  # copies
        centres[0], pts[1, :2] = (1.5, -2.25), (3.5, -2.25)  # exactly on the circle
        reach2[0] = 4.0
        pts[2, 0], pts[3, 1], pts[4, :2] = np.nan, np.inf, (9e6, -9e6)
        centres[min(1, b - 1)] = pts[5, :2]
    if b > 4:
        reach2[2], reach2[3], reach2[4] = np.nan, -1.0, -0.0
        centres[b - 1, 0] = np.nan
        reach2[1] = np.inf
    for native in (True, False):
        if native and not xy_mod.native_within_xy():
            continue
        saved, xy_mod._NATIVE = xy_mod._NATIVE, native
        try:
            got = xy_mod.within_xy(pts, centres, reach2)
        finally:
            xy_mod._NATIVE = saved
        want = brute_within_xy(pts, centres, reach2)
        assert len(got) == b and all(np.array_equal(g, w) for g, w in zip(got, want))
    if n and b > 4:
        assert len(got[1]) == n - 1 and 1 in got[0] and len(got[2]) == len(got[3]) == 0
    assert xy_mod.within_xy(pts, np.zeros((0, 2)), np.zeros(0)) == []


@pytest.mark.parametrize("name", list(NN1_CLOUDS))
def test_clouds_give_nn_sq_and_chamfer_values(name):
    """Trees built once (Cloud) answer as the one-shot functions do, bit for bit: both ways,
    few queries (the brute-force pass) and many, and the fallback without a tree."""
    a, b = NN1_CLOUDS[name]
    ca, cb = nn_np.Cloud(a), nn_np.Cloud(b)
    assert np.array_equal(nn_np.nn_sq_clouds(ca, cb), nn_np.nn_sq_np(a, b))
    assert np.array_equal(nn_np.nn_sq_clouds(cb, ca), brute_nn_sq(b, a))
    assert nn_np.chamfer_clouds(ca, cb) == chamfer_np(a, b)
    few = nn_np.Cloud(a[:5])
    assert np.array_equal(nn_np.nn_sq_clouds(few, cb), brute_nn_sq(a[:5], b))
    bare = nn_np.Cloud(np.zeros((0, 3)))
    assert bare.tree is None and nn_np.nn_sq_clouds(bare, cb).shape == (0,)
    if ca.tree is not None:  # the kernel refuses non-finite points when it builds
        with pytest.raises(ValueError, match="finite"):
            nn_np.Cloud(np.full((100, 3), np.nan))


def test_within_xy_kernel_arguments():
    if not xy_mod.native_within_xy():
        pytest.skip("the neighbour kernel is not built")
    pts = np.zeros((4, 3), np.float32)
    with pytest.raises(ValueError, match="buffer sizes"):
        nn_kernel.near_xy(pts, 5, 3, np.zeros((1, 2)), np.ones(1), 1,
                                 np.empty(1, np.int64))
    with pytest.raises(ValueError, match="stride"):
        nn_kernel.near_xy(pts, 4, 1, np.zeros((1, 2)), np.ones(1), 1,
                                 np.empty(1, np.int64))


# ---------------------------------------------------------------- FPS


def fps_clouds() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    rand = rng.random((3, 2048, 3)).astype(np.float32)
    out = {"random": rand, "car": car(3, 2048, 20).numpy()}
    for distinct in (1500, 700, 300, 1):  # lifted inputs; 300 < k: the order runs out
        out[f"lifted {distinct}"] = lifted(torch.from_numpy(rand), distinct, distinct).numpy()
    grid = np.stack(np.meshgrid(*[np.arange(10.0)] * 3, indexing="ij"), -1).reshape(1, -1, 3)
    out["grid (exact ties)"] = grid.astype(np.float32)
    return out


FPS_CLOUDS = fps_clouds()


def test_fps_kernel_is_built():
    assert fps_kernel is not None, "the C kernel did not build (setup.py)"


@FPS_KERNEL
@pytest.mark.parametrize("name", FPS_CLOUDS)
@pytest.mark.parametrize("start", [0, 5])
def test_fps_kernel_equals_numpy(name, start):
    p = FPS_CLOUDS[name]
    k = min(1024, p.shape[1])
    ref = _fps_numpy(p, k, start)
    assert np.array_equal(_fps_c(p, k, start), ref)
    assert torch.equal(furthest_point_sample(torch.from_numpy(p), k, start),
                       torch.from_numpy(ref))


@FPS_KERNEL
def test_fps_kernel_threads_change_nothing():
    p = np.concatenate([FPS_CLOUDS["car"], FPS_CLOUDS["lifted 300"], FPS_CLOUDS["random"]])
    one = _fps_c(p, 700, 3, threads=1)
    for t in (2, 3, 16, 64):
        assert np.array_equal(_fps_c(p, 700, 3, threads=t), one)


@pytest.mark.parametrize("name", ["random", "lifted 300", "grid (exact ties)"])
def test_fps_torch_equals_numpy(name):
    p = FPS_CLOUDS[name][:, :600]
    assert np.array_equal(_fps_torch(torch.from_numpy(p), 300, 2).numpy(),
                          _fps_numpy(p, 300, 2))


@FPS_KERNEL
def test_fps_sizes_and_tie_rule():
    rng = np.random.default_rng(1)
    for n in (1, 2, 3, 4, 5, 7, 8, 9, 13):  # around the kernel's 4-wide blocks
        p = rng.random((2, n, 3)).astype(np.float32)
        for k in range(1, n + 1):
            assert np.array_equal(_fps_c(p, k, n - 1), _fps_numpy(p, k, n - 1)), (n, k)
    # copies: the first copy is taken; once the distinct points are used up, index 0 repeats
    p = np.array([[[0, 0, 0], [1, 0, 0], [1, 0, 0], [0.5, 0, 0]]], np.float32)
    assert _fps_c(p, 4, 0).tolist() == _fps_numpy(p, 4, 0).tolist() == [[0, 1, 3, 0]]
    full = furthest_point_sample(torch.rand(2, 50, 3), 50)  # k = N: the whole FPS order
    assert torch.equal(full.sort(-1).values, torch.arange(50).expand(2, 50))


def test_fps_is_prefix_consistent_and_spreads_points():
    torch.manual_seed(0)
    x = torch.rand(2, 300, 3)
    x[:, 150:] = x[:, :150]  # duplicates, as lifting to N makes
    order = furthest_point_sample(x, 120)
    assert torch.equal(furthest_point_sample(x, 40), order[:, :40])
    sub = torch.gather(x, 1, order[..., None].expand(-1, -1, 3))
    assert torch.equal(torch.gather(order, 1, furthest_point_sample(sub, 30)), order[:, :30])
    # no duplicate is picked while distinct points remain
    assert all(len(torch.unique(sub[b], dim=0)) == 120 for b in range(2))
    rot = torch.as_tensor(draw_disturbance(np.random.default_rng(0), 1)[0], dtype=torch.float32)
    assert torch.equal(furthest_point_sample(x @ rot.transpose(1, 2) + 0.3, 120), order)


def test_fps_without_the_kernel_falls_back_to_numpy(monkeypatch):
    p = torch.from_numpy(FPS_CLOUDS["lifted 700"])
    want = furthest_point_sample(p, 512)
    monkeypatch.setattr(fps_mod, "_fps_native", None)
    assert torch.equal(furthest_point_sample(p, 512), want)


# ---------------------------------------------------------------- CUDA (dense path, torch FPS)


@CUDA
def test_ops_on_cuda_match_the_cpu():
    q, r = car(2, 2048, 21), lifted(car(2, 2048, 22), 300, 4)
    dev = torch.device("cuda")
    assert torch.equal(knn_indices(q.to(dev), r.to(dev), 9).cpu(), knn_indices(q, r, 9))
    assert torch.equal(ball_query(q.to(dev), r.to(dev), 0.08, 8).cpu(), ball_query(q, r, 0.08, 8))
    torch.testing.assert_close(chamfer_distance(q.to(dev), r.to(dev)).cpu(),
                               chamfer_distance(q, r), rtol=1e-5, atol=0)
    assert torch.equal(furthest_point_sample(r.to(dev), 1024).cpu(), furthest_point_sample(r, 1024))


# ---------------------------------------------------------------- argument checks


@pytest.mark.parametrize("call, match", [
    (lambda: knn_indices(torch.rand(10, 3), torch.rand(10, 3), 2), r"query must be \(B, N, 3\)"),
    (lambda: knn_indices(torch.rand(1, 10, 2), torch.rand(1, 10, 2), 2), r"\(B, N, 3\)"),
    (lambda: knn_indices(torch.rand(2, 10, 3), torch.rand(3, 10, 3), 2), "batch sizes differ"),
    (lambda: knn_indices(torch.rand(1, 10, 3), torch.rand(1, 4, 3), 5), r"k = 5 > 4"),
    (lambda: knn_indices(torch.rand(1, 10, 3), torch.rand(1, 4, 3), 0), "k must be an int"),
    (lambda: knn_indices(torch.rand(1, 10, 3), torch.rand(1, 0, 3), 1), "no points"),
    (lambda: knn_indices(torch.ones(1, 4, 3, dtype=torch.long), torch.rand(1, 4, 3), 1),
     "floating point"),
    (lambda: knn_indices(torch.full((1, 300, 3), float("nan")), torch.rand(1, 300, 3), 1),
     "finite"),
    (lambda: ball_query(torch.rand(1, 10, 3), torch.rand(1, 10, 3), 0.0, 4), "radius"),
    (lambda: ball_query(torch.rand(1, 10, 3), torch.rand(2, 10, 3), 0.1, 4), "batch sizes"),
    (lambda: nn_sq_dist(torch.rand(1, 10, 3), torch.rand(1, 10)), r"ref must be \(B, N, 3\)"),
    (lambda: chamfer_distance(torch.rand(10, 3), torch.rand(2, 10, 3)), "both be"),
    (lambda: chamfer_distance(torch.rand(0, 3), torch.rand(4, 3)), "no points"),
    (lambda: chamfer_np(np.zeros((0, 3)), np.zeros((4, 3))), r"\(N, 3\) with N ≥ 1"),
    (lambda: furthest_point_sample(torch.rand(10, 3), 2), r"\(B, N, 3\)"),
    (lambda: furthest_point_sample(torch.rand(1, 10, 3), 11), r"1 ≤ k ≤ N = 10"),
    (lambda: furthest_point_sample(torch.rand(1, 10, 3), 0), "k = 0"),
    (lambda: furthest_point_sample(torch.rand(1, 10, 3), 3, start=10), "start"),
    (lambda: furthest_point_sample(torch.full((1, 10, 3), float("nan")), 3), "finite"),
])
def test_bad_arguments_raise_value_error(call, match):
    with pytest.raises(ValueError, match=match):
        call()


# ---------------------------------------------------------------- 6D rotation


def test_6d_rotation_is_orthonormal_with_det_one():
    r = rotation_6d_to_matrix(torch.randn(1000, 6, dtype=torch.float64))
    eye = torch.eye(3, dtype=torch.float64).expand(1000, 3, 3)
    torch.testing.assert_close(r @ r.transpose(1, 2), eye, atol=1e-12, rtol=0)
    torch.testing.assert_close(torch.linalg.det(r), torch.ones(1000, dtype=torch.float64))
