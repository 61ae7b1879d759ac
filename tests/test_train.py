"""Pose-error models of the training data, and training that resumes exactly."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from kittishape.sim.pose_error import observe, rotation_angle, yaw_of


def _car_view(n: int = 400, seed: int = 0) -> tuple[np.ndarray, np.ndarray, tuple]:
    """Points on the faces of a 4 × 1.7 × 1.5 m box, true normalised frame; its gt."""
    rng = np.random.default_rng(seed)
    dims = (4.0, 1.7, 1.5)
    half = np.array(dims) / 2
    p = rng.uniform(-1, 1, (n, 3)) * half
    face = rng.integers(0, 3, n)
    p[np.arange(n), face] = np.sign(p[np.arange(n), face]) * half[face]
    d = np.linalg.norm(dims)
    return (p / d).astype(np.float32), (p / d).astype(np.float32), dims


def test_no_error_without_crop_is_the_identity():
    v, gt, dims = _car_view()
    ob = observe([v, v], gt, dims, "none", np.random.default_rng(0), 256, crop=None)
    np.testing.assert_allclose(ob.partial, ob.aligned, atol=1e-7)
    np.testing.assert_allclose(ob.rot, np.tile(np.eye(3), (2, 1, 1)), atol=1e-7)
    assert ob.scale == 1.0
    np.testing.assert_allclose(ob.box[0], np.array(dims) / np.linalg.norm(dims), rtol=1e-6)


@pytest.mark.parametrize("model", ["kitti", "paper"])
def test_alignment_undoes_the_error_exactly(model):
    v, gt, dims = _car_view()
    ob = observe([v] * 4, gt, dims, model, np.random.default_rng(1), 512)
    rec = np.einsum("tij,tnj->tni", ob.rot, ob.partial) + ob.trans[:, None]
    np.testing.assert_allclose(rec, ob.aligned, atol=1e-5)
    # the canonical frame is scaled by the tracker diagonal: the truth shrinks by 1 / scale
    np.testing.assert_allclose(ob.gt, gt / ob.scale, rtol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(ob.box, axis=1), 1.0, rtol=1e-5)


def test_kitti_error_statistics():
    """Yaw-only rotations of ~1.5 deg, centre errors of ~0.1 m, a few % of size error."""
    v, gt, dims = _car_view(200)
    yaws, centres, scales = [], [], []
    for s in range(200):
        ob = observe([v], gt, dims, "kitti", np.random.default_rng(s), 64)
        yaws.append(np.degrees(yaw_of(ob.rot[0])))
        assert np.degrees(rotation_angle(ob.rot[0].astype(np.float64))) == pytest.approx(
            abs(yaws[-1]), abs=1e-2)  # a rotation about z only
        centres.append(np.linalg.norm(ob.trans[0]) * ob.diag)
        scales.append(ob.scale)
    assert 1.0 < np.std(yaws) < 2.0
    assert 0.05 < np.mean(centres) < 0.2
    assert 0.005 < np.std(scales) < 0.05


def test_box_slack_loosens_kitti_boxes_and_draws_nothing_by_default():
    from kittishape.sim.tracker import TrackerNoise

    v, gt, dims = _car_view(200)
    base = observe([v], gt, dims, "kitti", np.random.default_rng(5), 64)
    same = observe([v], gt, dims, "kitti", np.random.default_rng(5), 64, noise=TrackerNoise())
    np.testing.assert_array_equal(base.partial, same.partial)  # (0, 0, 0): the old stream
    slack = (0.04, 0.10, 0.05)
    ratios = []
    for s in range(300):
        plain = observe([v], gt, dims, "kitti", np.random.default_rng(s), 64)
        loose = observe([v], gt, dims, "kitti", np.random.default_rng(s), 64,
                        noise=TrackerNoise(box_slack=slack))
        # the same size error, then each axis enlarged by 1 + U(0, slack)
        ratios.append((loose.box[0] * loose.diag) / (plain.box[0] * plain.diag))
    ratios = np.array(ratios)
    assert (ratios >= 1.0 - 1e-6).all() and (ratios <= 1.0 + np.array(slack) + 1e-6).all()
    np.testing.assert_allclose(ratios.mean(0), 1.0 + np.array(slack) / 2, atol=0.01)
    # the shape did not change: only the box around it (the truth shrinks with the diagonal)
    np.testing.assert_allclose(loose.gt * loose.scale, gt, rtol=1e-5)


def test_paper_disturbance_bounds():
    v, gt, dims = _car_view()
    ob = observe([v] * 20, gt, dims, "paper", np.random.default_rng(2), 64)
    assert (np.degrees(rotation_angle(ob.rot)) <= 20.0 * np.sqrt(3) + 1e-3).all()
    t_e = -np.einsum("tji,tj->ti", ob.rot, ob.trans)  # the translation that was applied
    assert (np.abs(t_e) <= 0.1 + 1e-6).all()
    assert ob.scale == 1.0


def test_crop_cuts_by_the_tracker_box_and_drops_ground():
    v, gt, dims = _car_view(300)
    d = np.linalg.norm(dims)
    far = np.array([[3.0, 0.0, 0.0]]) / d  # 1 m beyond the front: outside box + margin
    low = np.array([[0.0, 0.0, -0.72]]) / d  # 3 cm above the bottom: ground the crop drops
    ob = observe([np.concatenate([v, far, low]).astype(np.float32)], gt, dims, "none",
                 np.random.default_rng(0), 512)
    obs = ob.observed[0] * ob.diag
    assert len(obs) <= 300
    assert obs[:, 0].max() <= dims[0] / 2 + 0.1 + 1e-6
    assert obs[:, 2].min() >= -dims[2] / 2 + 0.1 - 1e-6


def _losses(path) -> dict[int, float]:
    with open(path) as f:
        return {int(r["step"]): float(r["loss"]) for r in csv.DictReader(f)}


def test_training_resumes_exactly(tmp_path):
    from kittishape.datasets.simcars import write_split
    from kittishape.research.train import TrainConfig, train

    data = tmp_path / "data"
    write_split(data, "train", 4)
    base = dict(data=str(data), stage=1, batch_size=2, preset="tiny", ckpt_every=2,
                log_every=1, precision="fp32", device="cpu")
    train(TrainConfig(run=str(tmp_path / "a"), steps=4, **base), quiet=True)
    train(TrainConfig(run=str(tmp_path / "b"), steps=4, until=2, **base), quiet=True)
    train(TrainConfig(run=str(tmp_path / "b"), steps=4, **base), quiet=True)  # resumes at 2
    a, b = _losses(tmp_path / "a" / "loss.csv"), _losses(tmp_path / "b" / "loss.csv")
    assert sorted(b) == [1, 2, 3, 4]
    for step in (3, 4):
        assert b[step] == pytest.approx(a[step], rel=1e-6)
    assert a[4] != a[3]  # the steps see different batches


def test_stage0_trains_only_new_wider_tnets(tmp_path):
    """Stage 0 with new T-Net widths: the T-Nets are the new shape and learn, every other
    tensor is the init's, bit for bit."""
    import torch

    from kittishape.datasets.simcars import write_split
    from kittishape.model.io import load_weights
    from kittishape.research.train import TrainConfig, train

    data = tmp_path / "data"
    write_split(data, "train", 2)
    base = dict(data=str(data), batch_size=2, preset="tiny", ckpt_every=10, log_every=1,
                precision="fp32", device="cpu", error="paper", lr=3e-3)
    init = train(TrainConfig(run=str(tmp_path / "s1"), stage=1, steps=1, **base), quiet=True)
    out = train(TrainConfig(run=str(tmp_path / "s0"), stage=0, steps=3, init=str(init),
                            tnet_widths=(16, 32, 48), align_fc=(24,), **base), quiet=True)
    a, _ = load_weights(init)
    b, _ = load_weights(out)
    assert b.cfg.tnet_widths == (16, 32, 48) and b.cfg.align_fc == (24,)
    assert b.cfg.tnet_fc == a.cfg.tnet_fc  # the feature T-Nets keep theirs
    sa, sb = a.state_dict(), b.state_dict()
    assert sb["encoder.tnets.0.fc.0.weight"].shape[0] == 24
    head = sb["encoder.tnets.0.head.weight"]
    assert head.abs().sum() > 0  # the new heads start at zero: they learned
    for k, v in sb.items():
        if not k.startswith("encoder.tnets."):
            assert torch.equal(sa[k], v), k


def test_stage0_loss_is_stage1s_alignment_terms(tmp_path):
    """The alignment-only forward of stage 0 gives exactly the alignment terms the whole
    network's forward gives stage 1."""
    import torch

    from kittishape.datasets.simcars import SimCarsDataset, write_split
    from kittishape.model.config import PRESETS
    from kittishape.model.network import TemporalCompletionNet
    from kittishape.research.train import LossWeights, align_losses, frame_losses

    write_split(tmp_path, "train", 2)
    ds = SimCarsDataset(tmp_path, "train", n_frames=1, n_points=128, error="paper")
    batch = {k: torch.stack([ds[i][k] for i in range(2)]) for k in ds[0]}
    torch.manual_seed(0)
    net = TemporalCompletionNet(PRESETS["tiny"])
    with torch.no_grad():  # away from the identity start, so the terms are not trivial
        for p in net.encoder.tnets.parameters():
            p.add_(0.1 * torch.randn_like(p))
        full = frame_losses(net(batch["partial"][:, 0], refine=False, box=batch["box"][:, 0]),
                            batch, 0, LossWeights(), 1)
        alone = align_losses(net, batch, LossWeights())
    assert set(alone) == {"emd", "huber", "rot"}
    for k, v in alone.items():
        assert float(v) > 0
        torch.testing.assert_close(v, full[k], rtol=1e-6, atol=1e-8)


def test_train_cli_refuses_stage0_without_init_and_bad_widths(tmp_path):
    """Stage 0 has nothing to fit new T-Nets into without --init; a bad width list is a usage
    error: each one line, exit 2, no training started."""
    from click.testing import CliRunner
    from kittishape.cli.main import cli

    run = tmp_path / "run"
    res = CliRunner().invoke(cli, ["train", "--stage", "0", "--steps", "1", "--run", str(run)])
    assert res.exit_code == 2 and "pass --init" in res.output
    res = CliRunner().invoke(cli, ["train", "--stage", "0", "--steps", "1", "--run", str(run),
                                   "--tnet-widths", "64,x"])
    assert res.exit_code == 2 and "--tnet-widths" in res.output
    assert not (run / "loss.csv").exists()
