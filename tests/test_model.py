"""The network, with the tiny config (ops: tests/test_ops.py, losses: tests/test_loss.py)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from kittishape.datasets.simcars import draw_disturbance
from kittishape.loss import emd_corresponding
from kittishape.model.config import PRESETS
from kittishape.model.io import load_weights, save_weights
from kittishape.model.network import TemporalCompletionNet, TrackState
from kittishape.model.tnet import AlignTNet

TINY = PRESETS["tiny"]


@pytest.fixture
def net() -> TemporalCompletionNet:
    torch.manual_seed(0)
    n = TemporalCompletionNet(TINY).eval()
    with torch.no_grad():  # the refiner's head starts at zero: give it a say, as training does
        n.refiner.head.weight.normal_(0.0, 0.5)
    return n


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
    # a young tracklet's window slots must not change what FE sees (no duplicates of its frame)
    young = net.step([TrackState(), TrackState()], torch.cat([b, b]))
    assert (ref_new.final[0] - ref_new.p_in[0]).abs().max() > 1e-4  # the refiner acts
    torch.testing.assert_close(young.final[1], ref_new.final[0], atol=2e-5, rtol=1e-4)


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
