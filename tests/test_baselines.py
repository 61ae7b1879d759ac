"""The method registry and the classical baselines: ``template`` and ``accumulate-icp``."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from kittishape.cli.main import cli

from kittishape.errors import UserError
from kittishape.formats.kitti import TrackRow
from kittishape.methods import METHODS, make_method
from kittishape.methods.accumulate_icp import AccumulateICPMethod
from kittishape.methods.template import TemplateMethod, load_template, save_template
from kittishape.sim.partials import lidar_views
from kittishape.sim.pose_error import euler_to_matrix
from kittishape.sim.shapes import generate_car
from kittishape.tracking.frames import NormalisedFrame


def _frame(points_metric: np.ndarray, lwh: tuple[float, float, float], frame: int = 0
           ) -> NormalisedFrame:
    l, w, h = lwh
    diag = math.sqrt(l * l + w * w + h * h)
    row = TrackRow(frame, 1, "Car", h, w, l, 0.0, 0.0, 0.0, 0.0)
    obs = (points_metric / diag).astype(np.float32)
    return NormalisedFrame("1", row, obs, obs, np.eye(4), diag)


def test_one_registry_for_make_method_and_the_cli():
    assert list(METHODS) == ["temporal", "template", "accumulate", "accumulate-icp", "raw"]
    for name in ("template", "accumulate", "accumulate-icp", "raw"):
        assert make_method(name).name == name
    with pytest.raises(UserError, match="unknown method"):
        make_method("icp")
    choice = next(p for p in cli.commands["complete"].params if p.name == "method").type
    assert list(choice.choices) == sorted(METHODS)


def test_template_scales_exactly_to_the_tracker_box():
    method = make_method("template")  # the shipped weights/template.npz
    unit = method.unit
    # unit-box coordinates: the medoid car fills [-1/2, 1/2] on every axis (its true box)
    np.testing.assert_allclose(unit.max(0) - unit.min(0), 1.0, atol=0.01)
    for lwh in ((4.2, 1.7, 1.5), (3.1, 1.5, 1.9)):
        f = _frame(np.zeros((10, 3)), lwh)
        c = method.step([method.new_state(0)], [f])[0]
        metric = c.points.astype(np.float64) * f.scale
        np.testing.assert_allclose(metric.max(0) - metric.min(0), lwh, rtol=0.01)
        np.testing.assert_allclose(metric, unit * lwh, atol=1e-5)  # scaled per axis, no more
        np.testing.assert_array_equal(c.rotation, np.eye(3))  # the refined box is the tracker's
        np.testing.assert_array_equal(c.translation, np.zeros(3))


def test_template_file_round_trip_and_bad_files(tmp_path: Path):
    pts = np.random.default_rng(0).uniform(-0.5, 0.5, (100, 3))
    save_template(tmp_path / "t.npz", pts, {"medoid_seed": 7})
    back, info = load_template(tmp_path / "t.npz")
    np.testing.assert_allclose(back, pts, atol=1e-7)
    assert info["medoid_seed"] == 7
    m = TemplateMethod.from_file(tmp_path / "t.npz", n_out=64)  # resampled to n_out
    assert m.step([m.new_state(0)], [_frame(np.zeros((3, 3)), (4, 2, 1.5))])[0].points.shape == (
        64, 3)
    with pytest.raises(UserError, match="not found"):
        load_template(tmp_path / "none.npz")
    (tmp_path / "bad.npz").write_bytes(b"nope")
    with pytest.raises(UserError, match="not a kittishape template"):
        load_template(tmp_path / "bad.npz")


def test_make_template_is_the_medoid_of_the_training_split(sim_data: Path, tmp_path: Path):
    out = tmp_path / "template.npz"
    res = CliRunner().invoke(cli, ["make-template", "--data", str(sim_data), "--out", str(out),
                                   "--shapes", "3", "--points", "64", "-q"])
    assert res.exit_code == 0, res.output
    pts, info = load_template(out)
    assert info["n_candidates"] == 3 and pts.shape == (2048, 3)
    with np.load(sim_data / "train" / "shard_0000.npz") as z:
        k = list(z["seeds"]).index(info["medoid_seed"])
        gt, dims = z["gt"][k], z["dims"][k]
    np.testing.assert_allclose(pts, gt * np.linalg.norm(dims) / dims, atol=1e-5)
    res = CliRunner().invoke(cli, ["make-template", "--data", str(tmp_path / "no"), "--out",
                                   str(out)])
    assert res.exit_code == 2 and "no training shards" in res.output


def test_accumulate_icp_recovers_a_known_offset_between_two_frames():
    car = generate_car(3)
    diag = math.sqrt(sum(d * d for d in car.dims))
    views = lidar_views(car, np.random.default_rng(3), n_views=2)  # two scans, ~600 points
    e = np.eye(4)  # the second tracker box is off by a known yaw and shift
    e[:3, :3] = euler_to_matrix(np.radians([0.0, 0.0, 3.0]))
    e[:3, 3] = (0.12, -0.06, 0.02)
    p0 = views[0].astype(np.float64) * diag
    p1 = views[1].astype(np.float64) * diag @ e[:3, :3].T + e[:3, 3]
    m = AccumulateICPMethod()
    s = m.new_state(0)
    m.step([s], [_frame(p0, car.dims, 0)])
    c2 = m.step([s], [_frame(p1, car.dims, 1)])[0]
    assert s.n_registered == 2 and s.n_fallback == 0
    undo = s.poses[1] @ e  # the registration composed with the offset: the identity
    assert np.linalg.norm(undo[:3, 3]) < 0.02
    assert math.degrees(math.acos(np.clip((np.trace(undo[:3, :3]) - 1) / 2, -1, 1))) < 1.5
    # the canonical frame is the mean of the two registrations: halfway between the boxes
    half = np.linalg.norm(c2.translation * diag - 0.5 * np.linalg.inv(e)[:3, 3])
    assert half < 0.02
    # velodyne output: the stack in this frame's box = both scans where the car is
    back = c2.to_tracker_frame() * diag
    d = np.linalg.norm(back[:, None] - p1[None, ::4], axis=2).min(0)
    assert np.median(d) < 0.03


def test_accumulate_icp_falls_back_to_the_tracker_box():
    m = AccumulateICPMethod()
    s = m.new_state(0)
    rng = np.random.default_rng(0)
    m.step([s], [_frame(rng.uniform(-1, 1, (200, 3)), (4, 1.7, 1.5))])
    c = m.step([s], [_frame(rng.uniform(-1, 1, (4, 3)), (4, 1.7, 1.5), 1)])[0]  # too few points
    assert s.n_fallback == 1
    np.testing.assert_allclose(c.rotation, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(c.translation, 0.0, atol=1e-12)


@pytest.mark.parametrize("method", ["template", "accumulate-icp"])
def test_baselines_run_in_the_pipeline(tiny_root: Path, tmp_path: Path, method: str):
    import pandas as pd

    out = tmp_path / method
    res = CliRunner().invoke(cli, ["complete", "--seq", "3", "--root", str(tiny_root), "--tracks",
                                   "gt", "--out", str(out), "--method", method, "-q"])
    assert res.exit_code == 0, res.output
    df = pd.read_csv(out / "0003" / "frames.csv")
    assert (df.status == "ok").all() and len(df) == 8
    assert np.isfinite(df[["ref_x", "ref_y", "ref_z", "ref_ry"]].to_numpy()).all()
    shift = np.hypot(df.ref_x - df.x, df.ref_z - df.z)
    if method == "template":  # no alignment: the refined box is the tracker's
        assert shift.max() < 1e-6
    else:  # registered uniform-random crops: corrected, but not far
        assert shift.max() < 0.5


def test_accumulate_stack_is_the_last_crops_within_the_budget():
    """The append-only stack holds exactly the newest crops that fit ``max_points`` (oldest
    dropped first), across buffer growth and compaction, and samples from them."""
    from types import SimpleNamespace

    from kittishape.methods.accumulate import AccumulateMethod

    rng = np.random.default_rng(3)
    method = AccumulateMethod(n_out=256, max_points=3000)
    mem = method.new_state(0)
    crops = []
    for _ in range(40):
        obs = rng.normal(size=(int(rng.integers(1, 900)), 3)).astype(np.float32)
        crops.append(obs.astype(np.float64) * 2.0)
        out = method.step([mem], [SimpleNamespace(observed=obs, scale=2.0)])[0]
        keep = list(crops)
        while sum(map(len, keep)) > 3000 and len(keep) > 1:
            keep.pop(0)
        np.testing.assert_array_equal(mem.stack, np.concatenate(keep))
        assert out.points.shape == (256, 3)  # drawn from the live stack only, rescaled
        live = (np.concatenate(keep)[:, 0] / 2.0).astype(np.float32)
        assert np.isin(out.points[:, 0], live).all()
