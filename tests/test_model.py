"""The network and its ops / losses, with the tiny config."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from kittishape.datasets.simcars import draw_disturbance
from kittishape.loss import chamfer_distance, emd_corresponding, laplacian_loss, translation_huber
from kittishape.model.config import PRESETS
from kittishape.model.io import load_weights, save_weights
from kittishape.model.network import TemporalCompletionNet, TrackState
from kittishape.model.tnet import AlignTNet
from kittishape.ops import ball_query, furthest_point_sample, knn_indices, rotation_6d_to_matrix

TINY = PRESETS["tiny"]


@pytest.fixture
def net() -> TemporalCompletionNet:
    torch.manual_seed(0)
    return TemporalCompletionNet(TINY).eval()


def test_shapes_of_every_part(net):
    b, n = 3, TINY.n_points
    x = torch.rand(b, n, 3) - 0.5
    out = net(x)
    assert [a.shape for a in out.enc.aligned] == [(b, n, 3), (b, n // 2, 3), (b, n // 4, 3)]
    assert all(r.shape == (b, 3, 3) for r in out.enc.rot)
    assert all(t.shape == (b, 3) for t in out.enc.trans)
    assert out.enc.code.shape == (b, TINY.code_dim)
    assert out.hidden.shape == (TINY.gru_layers, b, TINY.code_dim)
    assert out.coarse.shape == (b, TINY.n_coarse, 3)
    assert out.p_in.shape == out.final.shape == (b, TINY.n_out, 3)
    assert out.graph.shape == (b, TINY.n_out, TINY.graph_k)
    c1 = TINY.enc_widths1[-1]
    assert all(m.shape == (b, c1, c1) for m in out.enc.feat_transforms)
    # the control points of P_in are points of P_align⁰
    d = torch.cdist(out.p_in[:, : TINY.n_control], out.enc.aligned[0],
                    compute_mode="donot_use_mm_for_euclid_dist").min(-1).values
    assert d.max() < 1e-5


def test_6d_rotation_is_orthonormal_with_det_one():
    r = rotation_6d_to_matrix(torch.randn(1000, 6, dtype=torch.float64))
    eye = torch.eye(3, dtype=torch.float64).expand(1000, 3, 3)
    torch.testing.assert_close(r @ r.transpose(1, 2), eye, atol=1e-12, rtol=0)
    torch.testing.assert_close(torch.linalg.det(r), torch.ones(1000, dtype=torch.float64))


def test_align_tnet_recovers_a_known_rotation():
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    canon = torch.as_tensor(rng.uniform(-1, 1, (1, 256, 3)) * [0.4, 0.15, 0.1],
                            dtype=torch.float32)
    r_e, t_e = draw_disturbance(rng, 1)
    x = canon @ torch.as_tensor(r_e, dtype=torch.float32).transpose(1, 2) + torch.as_tensor(
        t_e, dtype=torch.float32)[:, None]
    tnet = AlignTNet((16, 32), (16,))
    opt = torch.optim.Adam(tnet.parameters(), lr=1e-2)
    for _ in range(300):
        r, t = tnet(x)
        loss = emd_corresponding(x @ r.transpose(1, 2) + t[:, None], canon).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    r, t = tnet(x)
    r_true = torch.as_tensor(r_e[0].T, dtype=torch.float32)
    angle = torch.rad2deg(torch.arccos(((torch.trace(r[0] @ r_true.T) - 1) / 2).clamp(-1, 1)))
    assert angle < 2.0
    assert loss < 0.01


def test_batched_tracklets_equal_one_by_one(net):
    torch.manual_seed(1)
    seqs = torch.rand(4, 3, TINY.n_points, 3) - 0.5  # 4 tracklets x 3 frames
    states = [TrackState() for _ in range(4)]
    batched = [net.step(states, seqs[:, t]).final for t in range(3)]
    for i in range(4):
        s = [TrackState()]
        for t in range(3):
            single = net.step(s, seqs[i:i + 1, t]).final
            torch.testing.assert_close(single[0], batched[t][i], atol=2e-5, rtol=1e-4)


def test_tracklets_of_different_ages_batch_together(net):
    torch.manual_seed(2)
    a = torch.rand(3, TINY.n_points, 3) - 0.5
    b = torch.rand(1, TINY.n_points, 3) - 0.5
    s_old = TrackState()
    for t in range(2):
        net.step([s_old], a[t:t + 1])
    ref_old = net.step([TrackState(hidden=s_old.hidden, window=list(s_old.window))], a[2:3])
    ref_new = net.step([TrackState()], b)
    both = net.step([s_old, TrackState()], torch.cat([a[2:3], b]))
    torch.testing.assert_close(both.final[0], ref_old.final[0], atol=2e-5, rtol=1e-4)
    torch.testing.assert_close(both.final[1], ref_new.final[0], atol=2e-5, rtol=1e-4)


def test_memory_changes_the_output(net):
    x = torch.rand(2, 1, TINY.n_points, 3) - 0.5
    with torch.no_grad():
        for p in net.gru.parameters():
            p.add_(0.5 * torch.randn_like(p))
    s = [TrackState()]
    net.step(s, x[0])
    with_memory = net.step(s, x[1]).final
    fresh = net.step([TrackState()], x[1]).final
    assert (with_memory - fresh).abs().max() > 1e-4


def test_save_reload_identical(net, tmp_path):
    p = tmp_path / "w.safetensors"
    save_weights(net, p, {"stage": 1})
    net2, info = load_weights(p)
    assert info["stage"] == 1
    x = torch.rand(2, TINY.n_points, 3) - 0.5
    torch.testing.assert_close(net(x).final, net2(x).final, atol=0, rtol=0)


def test_bad_weights_are_user_errors(tmp_path):
    from kittishape.errors import UserError

    with pytest.raises(UserError, match="not found"):
        load_weights(tmp_path / "none.safetensors")
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not a file")
    with pytest.raises(UserError, match="safetensors"):
        load_weights(bad)
    from safetensors.torch import save_file

    other = tmp_path / "other.safetensors"
    save_file({"x": torch.zeros(2)}, str(other), metadata={"format": "something"})
    with pytest.raises(UserError, match="not a kittishape"):
        load_weights(other)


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


def test_ball_query_and_knn():
    torch.manual_seed(0)
    p = torch.rand(1, 200, 3)
    c = p[:, :10]
    idx = ball_query(c, p, 0.2, 8)
    d = (torch.gather(p, 1, idx.reshape(1, -1, 1).expand(-1, -1, 3)).reshape(1, 10, 8, 3)
         - c[:, :, None]).norm(dim=-1)
    assert (d <= 0.2 + 1e-6).all()
    knn = knn_indices(p, p, 5)
    brute = torch.cdist(p, p, compute_mode="donot_use_mm_for_euclid_dist").topk(
        5, largest=False).indices
    assert torch.equal(knn, brute)


def test_losses():
    torch.manual_seed(0)
    a = torch.rand(2, 100, 3)
    assert torch.allclose(chamfer_distance(a, a), torch.zeros(2), atol=1e-6)  # fp32 rounding
    assert float(chamfer_distance(a[0].double(), a[0].double())) < 1e-14
    b = a + torch.tensor([0.1, 0, 0])
    assert torch.allclose(emd_corresponding(a, b), torch.full((2,), 0.1))
    # CD of a 0.1 shift is at most 2 · 0.01 and positive
    cd = chamfer_distance(a, b)
    assert (cd > 0).all() and (cd <= 0.02 + 1e-6).all()
    h = translation_huber(torch.zeros(1, 3), torch.tensor([[3.0, 4.0, 0.0]]), delta=2.0)
    assert float(h) == pytest.approx(2.0 * (5.0 - 1.0))  # linear part of Huber past δ
    nbr = knn_indices(a, a, 6)[..., 1:]
    assert torch.allclose(laplacian_loss(a + 0.3, a, nbr), torch.zeros(2), atol=1e-10)
    assert (laplacian_loss(a + 0.01 * torch.randn_like(a), a, nbr) > 0).all()
