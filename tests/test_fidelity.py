"""Ground-truth-free fidelity: observed crop → output, and frame t+5's crop → output of t."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner
from kittishape.cli.main import cli

from kittishape.formats.kitti import Calib, read_label_02, write_calib, write_velodyne
from kittishape.geometry.boxes import object_to_velo, rotvec_to_matrix, transform
from kittishape.methods.base import Completion, CompletionMethod
from kittishape.metrics.fidelity import FUTURE, fidelity, fidelity_table
from kittishape.run.config import PipelineConfig
from kittishape.run.pipeline import CompletionPipeline
from kittishape.tracking.frames import NormalisedFrame
from tests.helpers import car_label


def _grid(spacing: float = 0.1) -> np.ndarray:
    g = np.arange(-0.3, 0.31, spacing)
    return np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)


def test_fidelity_zero_when_output_contains_the_observation():
    rng = np.random.default_rng(0)
    obs = rng.uniform(-0.4, 0.4, (300, 3))
    out = np.concatenate([rng.uniform(-0.5, 0.5, (2000, 3)), obs])
    assert fidelity(obs, out) == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("d", [0.005, 0.01, 0.03])
def test_fidelity_of_a_shifted_cloud_is_d_squared(d: float):
    obs = _grid()  # spacing 0.1 > 2d: every point's nearest is its own shifted copy
    direction = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    assert fidelity(obs, obs + d * direction) == pytest.approx(1e4 * d * d, rel=1e-6)


def test_fidelity_empty_is_nan():
    assert np.isnan(fidelity(np.zeros((0, 3)), _grid()))


# ----------------------------------------------------------------------- through the pipeline
CAR = np.random.default_rng(3).uniform(-1, 1, (250, 3)) * [2.0, 0.8, 0.75]
CAR[:, 2] = np.abs(CAR[:, 2]) * 0.95  # above the ground slab the crop drops


def _moving_root(tmp_path: Path, calib: Calib, frames: list[int]) -> Path:
    """Sequence 0004: one car (track 5) driving 3 m a frame and turning, the same object-frame
    points in every scan, boxes exact."""
    base = tmp_path / "kitti" / "training"
    write_calib(base / "calib" / "0004.txt", calib)
    (base / "label_02").mkdir(parents=True)
    lines = [car_label(f, 5, -2.0 + 0.4 * f, 10.0 + 3.0 * f, ry=0.1 + 0.15 * f) for f in frames]
    (base / "label_02" / "0004.txt").write_text("\n".join(lines) + "\n")
    rows = {r.frame: r for r in read_label_02(base / "label_02" / "0004.txt")}
    for f in range(max(frames) + 1):
        pts = [np.random.default_rng(f).uniform(-40, 40, (200, 3))]
        if f in rows:
            pts.append(transform(CAR, object_to_velo(rows[f], calib)))
        p = np.concatenate(pts)
        write_velodyne(base / "velodyne" / "0004" / f"{f:06d}.bin", np.c_[p, np.zeros(len(p))])
    return tmp_path / "kitti"


class _Shifted(CompletionMethod):
    """Outputs the observed crop moved by a known alignment and shift (canonical frame)."""

    name = "shifted"

    def __init__(self, shift: np.ndarray, rotvec: np.ndarray, t: np.ndarray) -> None:
        self.shift, self.r, self.t = shift, rotvec_to_matrix(rotvec), t

    def new_state(self, seed: int) -> None:
        return None

    def step(self, states, frames: list[NormalisedFrame]) -> list[Completion]:
        # canonical = R · tracker + t; the shift is applied in the tracker frame
        return [Completion(points=((f.observed + self.shift) @ self.r.T + self.t)
                           .astype(np.float32), rotation=self.r, translation=self.t)
                for f in frames]


def _run(root: Path, out: Path, method: str = "raw", impl: CompletionMethod | None = None
         ) -> Path:
    from unittest import mock

    from kittishape.methods import METHODS

    cfg = PipelineConfig(seq=4, root=str(root), tracks="gt", out=str(out), method=method)
    # a run's method is a registered one (its capabilities make the folder's identity)
    with mock.patch.dict(METHODS, {"shifted": f"{__name__}:_Shifted"}):
        return CompletionPipeline(cfg, quiet=True, method=impl).run().out_dir


def test_raw_fidelity_zero_and_future_uses_own_box(tmp_path: Path, tiny_calib: Calib):
    frames = [f for f in range(12) if f != 7]  # frame 7 absent: frame 2 has no t+5
    out = _run(_moving_root(tmp_path, tiny_calib, frames), tmp_path / "o")
    fid = pd.read_csv(out / "fidelity.csv")
    assert list(fid.frame) == frames
    assert np.allclose(fid.fidelity_x1e4, 0.0, atol=1e-6)  # raw output contains its crop
    has = fid[fid.frame + FUTURE <= 11]
    has = has[has.frame != 2]
    assert (has.future_frame == has.frame + FUTURE).all()
    # same car points in every frame, moved 15 m and turned 43° by t+5: with t+5's own box the
    # future crop lands on the output of t; with the box of t it would be metres away
    assert np.allclose(has.future_fidelity_x1e4, 0.0, atol=1e-3)
    missing = fid[(fid.frame == 2) | (fid.frame + FUTURE > 11)]
    assert missing.future_fidelity_x1e4.isna().all() and missing.future_frame.isna().all()
    # and the tracker box of t would not do: the same crop seen from frame t's box
    from kittishape.formats.ply import read_ply

    obs5 = read_ply(out / "0005" / "000005_obs.ply")
    rows = {r.frame: r for r in read_label_02(tmp_path / "kitti" / "training" / "label_02"
                                              / "0004.txt")}
    r0, r5 = rows[0], rows[5]
    diag = np.sqrt(r0.h**2 + r0.w**2 + r0.l**2)
    velo = transform(obs5.astype(float) * diag, object_to_velo(r5, tiny_calib))
    in_box0 = transform(velo, np.linalg.inv(object_to_velo(r0, tiny_calib))) / diag
    assert fidelity(in_box0, read_ply(out / "0005" / "000000.ply")) > 1e3


def test_fidelity_undoes_the_alignment_and_sees_a_shift(tmp_path: Path, tiny_calib: Calib):
    root = _moving_root(tmp_path, tiny_calib, list(range(3)))
    rv, t = np.array([0.05, -0.1, 0.3]), np.array([0.02, -0.03, 0.01])
    aligned = _run(root, tmp_path / "a", "shifted", _Shifted(np.zeros(3), rv, t))
    fid = pd.read_csv(aligned / "fidelity.csv")
    assert np.allclose(fid.fidelity_x1e4, 0.0, atol=1e-4)
    d = 0.004  # the crop's points are further apart than 2d (normalised units)
    shifted = _run(root, tmp_path / "s", "shifted",
                   _Shifted(np.array([0.0, 0.0, d]), rv, t))
    table, note = fidelity_table(shifted)
    assert note is None
    assert table.fidelity_x1e4.to_numpy() == pytest.approx(1e4 * d * d, rel=0.05)


def test_run_without_observed_crops_gives_a_note_not_a_crash(tiny_root: Path, tmp_path: Path):
    out = tmp_path / "o"
    res = CliRunner().invoke(cli, ["complete", "--seq", "3", "--root", str(tiny_root),
                                   "--tracks", "gt", "--out", str(out), "--method", "raw", "-q"])
    assert res.exit_code == 0, res.output
    for p in out.rglob("*_obs.ply"):
        p.unlink()
    res = CliRunner().invoke(cli, ["consistency", str(out)])
    assert res.exit_code == 0, res.output
    notes = [ln for ln in res.output.splitlines() if "no observed crop" in ln]
    assert len(notes) == 1
    fid = pd.read_csv(out / "0003" / "fidelity.csv")
    assert len(fid) == 8 and fid.fidelity_x1e4.isna().all()
    assert "Fidelity" in res.output
