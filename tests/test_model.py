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
from kittishape.ops import fused as fused_mod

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


@pytest.mark.skipif(torch.get_num_threads() < 2, reason="needs 2 torch threads")
def test_small_batches_on_one_thread_give_the_same_bits(monkeypatch):
    """A batch of up to ``SMALL_BATCH`` rows steps on one torch thread (faster there); the
    caller's thread count is restored and the outputs are those of a step on all threads."""
    import kittishape.model.network as network

    torch.manual_seed(0)
    big = TemporalCompletionNet(PRESETS["cpu512"]).eval()
    x = torch.rand(2, 1, big.cfg.n_points, 3) - 0.5
    box = network.typical_box(1)
    threads = torch.get_num_threads()
    outs = {}
    for small in (network.SMALL_BATCH, 0):  # 0: every batch on all threads
        monkeypatch.setattr(network, "SMALL_BATCH", small)
        states = [TrackState()]
        outs[small] = [big.step(states, x[t], box=box).final for t in range(2)]
        assert torch.get_num_threads() == threads
    for a, b in zip(*outs.values()):
        torch.testing.assert_close(a, b, atol=0, rtol=0)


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


# ------------------------------------------------------------------ fused inference kernels
def _perturbed(cfg) -> TemporalCompletionNet:
    """A network whose every LayerNorm and zero-initialised head does something."""
    torch.manual_seed(3)
    net = TemporalCompletionNet(cfg).eval()
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, torch.nn.LayerNorm):
                m.weight.add_(0.3 * torch.randn_like(m.weight))
                m.bias.add_(0.2 * torch.randn_like(m.bias))
        net.refiner.head.weight.normal_(0, 0.1)
    return net


@pytest.mark.skipif(not fused_mod._ENABLED, reason="the fused kernels are not built")
@pytest.mark.parametrize("preset", ["tiny", "cpu512"])
def test_fused_inference_equals_the_plain_layers(preset, monkeypatch):
    """The fused path (mm + one pass per row, pooled and split layers, gather-mean GCN) gives
    the plain torch layers' outputs to float32 rounding: the encoder and the refiner on the same
    inputs, and whole steps (where a neighbour whose distance ties to ~1e-7 may flip: rare)."""
    cfg = PRESETS[preset]
    net = _perturbed(cfg)
    torch.manual_seed(4)
    x = torch.rand(3, 3, cfg.n_points, 3) - 0.5
    box = torch.rand(3, 3) * 0.5 + 0.3
    outs, parts = {}, {}
    for on in (True, False):
        monkeypatch.setattr(fused_mod, "_ENABLED", on)
        states = [TrackState() for _ in range(3)]
        outs[on] = [net.step(states, x[t], box=box) for t in range(3)]
        with torch.no_grad():
            ref = outs[True][2]  # the same refiner inputs for both paths
            is_ctrl = torch.arange(cfg.n_out) < cfg.n_control
            current = ref.enc.aligned[0][:, : cfg.n_fe]
            parts[on] = (net.encoder(x[2], box), net.refiner(ref.p_in, is_ctrl, current,
                                                             current.repeat(1, 2, 1)))
    (enc_a, (fin_a, g_a)), (enc_b, (fin_b, g_b)) = parts[True], parts[False]
    torch.testing.assert_close(enc_a.code, enc_b.code, atol=1e-5, rtol=1e-5)
    for r_a, r_b in zip(enc_a.rot + enc_a.trans, enc_b.rot + enc_b.trans):
        torch.testing.assert_close(r_a, r_b, atol=1e-5, rtol=0)
    assert torch.equal(g_a, g_b)
    assert (fin_a - fin_b).abs().max() < 1e-5
    assert (fin_a - ref.p_in).abs().max() > 1e-3  # the refiner acted
    for a, b in zip(outs[True], outs[False]):
        close = ((a.final - b.final).abs().max(-1).values < 1e-5).float().mean()
        assert close > 0.99
        torch.testing.assert_close(a.rotation, b.rotation, atol=1e-5, rtol=0)


@pytest.mark.skipif(not fused_mod._ENABLED, reason="the fused kernels are not built")
def test_fused_kernels_match_torch_on_odd_sizes():
    torch.manual_seed(5)
    for r, c, group, nb in [(7, 5, 0, 1), (9, 48, 3, 3), (12, 32, 4, 1), (1, 256, 1, 1),
                            (10, 37, 5, 2), (0, 16, 0, 1)]:
        y = torch.randn(r, c)
        bias = torch.randn(nb, c)
        norm = torch.nn.LayerNorm(c)
        with torch.no_grad():
            norm.weight.normal_()
            norm.bias.normal_()
            want = torch.relu(norm(y + bias.repeat_interleave(max(r // nb, 1), 0)[:r]))
            got = fused_mod.ln_relu(y.clone(), bias, norm, group)
        if group:
            want = want.view(-1, group, c).max(1).values
        torch.testing.assert_close(got, want, atol=2e-5, rtol=1e-5)
    # the local feature's first layer, from the indices
    pts, ctr = torch.rand(2, 30, 3), torch.rand(2, 11, 3)
    idx = torch.randint(0, 30, (2, 11, 4))
    lin, norm = torch.nn.Linear(3, 24), torch.nn.LayerNorm(24)
    with torch.no_grad():
        rel = (torch.gather(pts, 1, idx.reshape(2, -1, 1).expand(-1, -1, 3)).view(2, 11, 4, 3)
               - ctr[:, :, None]) / 0.2
        want = torch.relu(norm(lin(rel))).reshape(-1, 24)
        got = fused_mod.ball_linear_ln_relu(pts, ctr, idx, 0.2, lin, norm)
    torch.testing.assert_close(got, want, atol=2e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="out of range"):
        fused_mod.ball_linear_ln_relu(pts, ctr, idx + 30, 0.2, lin, norm)


def test_fused_kernels_only_for_plain_fp32_inference():
    """Training (autograd), autocast and bf16 take the plain layers: the kernels have no
    backward and compute in float32 only."""
    x = torch.zeros(2, 3)
    with torch.no_grad():
        assert fused_mod.usable(x) == fused_mod._ENABLED
        assert not fused_mod.usable(x.bfloat16())
        with torch.autocast("cpu", dtype=torch.bfloat16):
            assert not fused_mod.usable(x)
    assert not fused_mod.usable(x)  # grad enabled
