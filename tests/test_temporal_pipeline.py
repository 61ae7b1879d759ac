"""The network as the pipeline's `temporal` method, and the embedded default."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from click.testing import CliRunner
from kittishape.cli.main import cli

from kittishape.formats.kitti import read_calib
from kittishape.formats.ply import read_ply
from kittishape.geometry.boxes import box_to_rect_pose, matrix_to_rotvec, rotvec_to_matrix
from kittishape.model.io import save_weights
from kittishape.model.network import TemporalCompletionNet
from kittishape.sim.embedded import EMBEDDED_VERSION
from tests.helpers import SMALL


@pytest.fixture(scope="module")
def small_weights(tmp_path_factory) -> Path:
    torch.manual_seed(0)
    net = TemporalCompletionNet(SMALL)
    with torch.no_grad():  # a visible, non-identity alignment so the round trip means something
        net.encoder.tnets[0].head.bias.copy_(torch.tensor([1.0, 0.2, 0, -0.2, 1.0, 0.1,
                                                           0.02, -0.03, 0.01]))
    p = tmp_path_factory.mktemp("w") / "small.safetensors"
    save_weights(net, p, {"stage": 0})
    return p


def test_rotvec_round_trip():
    rng = np.random.default_rng(0)
    for v in rng.normal(size=(50, 3)):
        v = v / np.linalg.norm(v) * rng.uniform(0, np.pi - 1e-3)  # angles in [0, π)
        r = rotvec_to_matrix(v)
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(matrix_to_rotvec(r), v, atol=1e-9)
    flip = rotvec_to_matrix(np.array([0.0, 0.0, np.pi]))
    np.testing.assert_allclose(rotvec_to_matrix(matrix_to_rotvec(flip)), flip, atol=1e-9)


def test_temporal_method_outputs_and_velodyne_frame(tiny_root: Path, tmp_path: Path,
                                                    small_weights: Path):
    out = tmp_path / "t"
    res = CliRunner().invoke(cli, ["complete", "--seq", "3", "--root", str(tiny_root), "--tracks",
                                   "gt", "--out", str(out), "--weights", str(small_weights), "-q"])
    assert res.exit_code == 0, res.output
    frames = pd.read_csv(out / "0003" / "frames.csv")
    ok = frames[frames.status == "ok"]
    assert len(ok) == 8 and sorted(ok.track_id.unique()) == [7, 8]
    cfg = json.loads((out / "0003" / "config.json").read_text())
    assert cfg["method_config"]["method"] == "temporal"
    calib = read_calib(tiny_root / "training" / "calib" / "0003.txt")
    for r in ok.itertuples():
        canon = read_ply(out / "0003" / r.ply).astype(np.float64)
        velo = read_ply(out / "0003" / r.ply_velo).astype(np.float64)
        assert canon.shape == (2048, 3)
        rot = rotvec_to_matrix(np.array([r.align_rx, r.align_ry, r.align_rz]))
        t = np.array([r.align_tx, r.align_ty, r.align_tz])
        # a real correction (the pose gate keeps half of the network's turn of this box)
        assert np.degrees(np.linalg.norm(matrix_to_rotvec(rot))) > 2
        # velodyne = tracker box ∘ (R, t)⁻¹ applied to the canonical output
        o2v = calib.rect_to_velo @ box_to_rect_pose(r.h, r.w, r.l, r.x, r.y, r.z, r.ry)
        diag = np.sqrt(r.h**2 + r.w**2 + r.l**2)
        expect = ((canon - t) @ rot * diag) @ o2v[:3, :3].T + o2v[:3, 3]
        np.testing.assert_allclose(velo, expect, atol=1e-4)
        # the refined box differs from the tracker box by the predicted translation
        assert abs(r.ref_x - r.x) + abs(r.ref_z - r.z) > 1e-3


def test_temporal_is_deterministic_and_batch_invariant(tiny_root: Path, tmp_path: Path,
                                                       small_weights: Path):
    outs = []
    for bs in (1, 4, 1):
        o = tmp_path / f"bs{bs}_{len(outs)}"
        res = CliRunner().invoke(cli, ["complete", "--seq", "3", "--root", str(tiny_root),
                                       "--tracks", "gt", "--out", str(o), "--weights",
                                       str(small_weights), "--batch-size", str(bs), "-q"])
        assert res.exit_code == 0, res.output
        outs.append({p.relative_to(o): read_ply(p) for p in sorted(o.rglob("*.ply"))})
    assert outs[0].keys() == outs[1].keys() == outs[2].keys()
    for k in outs[0]:
        np.testing.assert_array_equal(outs[0][k], outs[2][k])  # same run twice: identical
        np.testing.assert_allclose(outs[0][k], outs[1][k], atol=1e-5)  # batched: same to fp32


def _complete(root: Path, out: Path, *extra: str) -> pd.DataFrame:
    res = CliRunner().invoke(cli, ["complete", "--seq", "3", "--root", str(root), "--tracks",
                                   "gt", "--out", str(out), "-q", *extra])
    assert res.exit_code == 0, res.output
    return pd.read_csv(out / "0003" / "frames.csv")


def test_offline_accumulate_fuses_the_whole_tracklet(tiny_root: Path, tmp_path: Path):
    on = _complete(tiny_root, tmp_path / "on", "--method", "accumulate")
    off = _complete(tiny_root, tmp_path / "off", "--method", "accumulate", "--offline")
    assert list(off.status) == list(on.status)
    first = on[(on.track_id == 7) & (on.frame == 0)].iloc[0]
    last = on[(on.track_id == 7) & (on.frame == 3)].iloc[0]
    # frame 0 online holds frame 0's crop only; offline it holds all four frames' crops
    obs3 = read_ply(tmp_path / "on" / "0003" / last.ply.replace(".ply", "_obs.ply"))
    from kittishape.ops.chamfer import chamfer_np

    def near(ply_path):
        pts = read_ply(ply_path).astype(np.float64)
        d = ((obs3[:, None, :] - pts[None]) ** 2).sum(-1).min(1)
        return float(np.mean(d < 1e-10))

    assert near(tmp_path / "on" / "0003" / first.ply) < 0.5
    assert near(tmp_path / "off" / "0003" / first.ply) > 0.2
    cfg = json.loads((tmp_path / "off" / "0003" / "config.json").read_text())
    assert cfg["identity"]["offline"] is True
    assert chamfer_np(read_ply(tmp_path / "off" / "0003" / first.ply),
                      read_ply(tmp_path / "off" / "0003" / last.ply)) < 0.01


def test_offline_temporal_starts_every_frame_from_the_final_memory(tiny_root: Path,
                                                                  tmp_path: Path,
                                                                  small_weights: Path):
    w = ("--weights", str(small_weights))
    on = _complete(tiny_root, tmp_path / "on", *w)
    off = _complete(tiny_root, tmp_path / "off", *w, "--offline")
    again = _complete(tiny_root, tmp_path / "again", *w, "--offline")
    assert list(off.status) == list(on.status) and (off.status == "ok").sum() == 8
    for a, b, c in zip(on.ply, off.ply, again.ply):
        pa, pb = (read_ply(tmp_path / d / "0003" / f) for d, f in (("on", a), ("off", b)))
        assert np.abs(pa - pb).max() > 1e-6  # the memory changed the output
        np.testing.assert_array_equal(pb, read_ply(tmp_path / "again" / "0003" / c))
    res = CliRunner().invoke(cli, ["complete", "--seq", "3", "--root", str(tiny_root),
                                   "--tracks", "gt", "--out", str(tmp_path / "raw"),
                                   "--method", "raw", "--offline", "-q"])
    assert res.exit_code == 2 and "offline" in res.stderr


def test_missing_weights_is_one_clear_error(tiny_root: Path, tmp_path: Path):
    res = CliRunner().invoke(cli, ["complete", "--seq", "3", "--root", str(tiny_root), "--tracks",
                                   "gt", "--out", str(tmp_path / "o"), "--weights",
                                   str(tmp_path / "nope.safetensors")])
    assert res.exit_code == 2 and "weights file not found" in res.output
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
def test_embedded_default_main_job(tmp_path: Path, monkeypatch, small_weights: Path):
    """`kittishape complete --seq 17` with no root: the embedded simulated sequence."""
    monkeypatch.setenv("KITTISHAPE_CACHE", str(tmp_path / "cache"))
    monkeypatch.delenv("KITTISHAPE_ROOT", raising=False)
    monkeypatch.chdir(tmp_path)
    res = CliRunner().invoke(cli, ["complete", "--seq", "17", "--weights", str(small_weights)])
    assert res.exit_code == 0, res.output
    assert "generating the embedded simulated sequence 0017" in res.output
    seq_dir = tmp_path / "results" / "temporal" / "0017"
    assert f"-> {Path('results') / 'temporal' / '0017'}" in res.output
    frames = pd.read_csv(seq_dir / "frames.csv")
    sim_tracks = {int(k) for k in json.loads((tmp_path / "cache" / EMBEDDED_VERSION / "training" /
                                              "shapes" / "0017" / "scene.json").read_text())
                  ["tracker_ids"]}
    ok = frames[frames.status == "ok"]
    confident = set(frames.track_id)
    assert confident <= sim_tracks and len(confident) >= 3
    assert set(ok.track_id) == confident  # every simulated (confident) track has outputs
    assert ok.cd_gt_x1e4.notna().all()


@pytest.mark.slow
def test_shipped_weights_run_the_default_main_job(tmp_path: Path, monkeypatch):
    """The README's main job with the shipped network: outputs for every track, and closer to
    the true shapes than the raw crops."""
    from kittishape.methods.temporal import default_weights

    if not default_weights().is_file():
        pytest.skip(f"no shipped weights at {default_weights()}")
    monkeypatch.setenv("KITTISHAPE_CACHE", str(tmp_path / "cache"))
    monkeypatch.delenv("KITTISHAPE_ROOT", raising=False)
    monkeypatch.delenv("KITTISHAPE_WEIGHTS", raising=False)
    monkeypatch.chdir(tmp_path)
    res = CliRunner().invoke(cli, ["complete", "--seq", "17", "-q"])
    assert res.exit_code == 0, res.output
    res = CliRunner().invoke(cli, ["complete", "--seq", "17", "-q", "--method", "raw"])
    assert res.exit_code == 0, res.output
    net = pd.read_csv(tmp_path / "results" / "temporal" / "0017" / "frames.csv")
    raw = pd.read_csv(tmp_path / "results" / "raw" / "0017" / "frames.csv")
    ok = net[net.status == "ok"]
    assert set(ok.track_id) == set(net.track_id) and len(ok) > 50
    for r in ok.head(5).itertuples():
        pts = read_ply(tmp_path / "results" / "temporal" / "0017" / r.ply)
        assert pts.shape == (2048, 3) and np.isfinite(pts).all()
        assert np.abs(pts).max() < 0.8
    assert ok.cd_gt_x1e4.mean() < 0.5 * raw[raw.status == "ok"].cd_gt_x1e4.mean()
