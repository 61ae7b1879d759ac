"""The simulator: car meshes, lidar, scenes, written sequences."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from kittishape.geometry.boxes import transform
from kittishape.sim.lidar import LidarModel, RayScene, ReturnModel
from kittishape.sim.scene import pose_matrix
from kittishape.sim.shapes import (
    KITTI_CAR_DIMS,
    STYLE_NAMES,
    generate_car,
    ground_truth_points,
    sample_dims,
)
from tests.helpers import TRACKING, need


@pytest.mark.parametrize("style", STYLE_NAMES)
def test_meshes_are_closed_and_inside_their_box(style):
    for seed in range(3):
        car = generate_car(seed, style=style)
        m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(car.vertices),
                                      o3d.utility.Vector3iVector(car.triangles))
        assert m.is_edge_manifold(allow_boundary_edges=False)
        l, w, h = car.dims
        ext = np.abs(car.vertices).max(axis=0)
        assert np.all(ext <= np.array([l, w, h]) / 2 + 1e-9)
        assert ext[0] > 0.49 * l and ext[2] > 0.49 * h  # fills its box
        # every closed part encloses a positive volume (outward winding)
        for k in np.unique(car.part):
            v, t = car.parts(k)
            vol = np.einsum("ij,ij->i", v[t[:, 0]], np.cross(v[t[:, 1]], v[t[:, 2]])).sum() / 6
            assert vol > 0


def test_shapes_are_distinct_and_seeded():
    a, b, a2 = generate_car(1), generate_car(2), generate_car(1)
    np.testing.assert_array_equal(a.vertices, a2.vertices)
    assert a.vertices.shape != b.vertices.shape or not np.allclose(a.vertices, b.vertices)
    styles = {generate_car(s).style for s in range(60)}
    assert len(styles) >= 5


def test_dimension_distribution_matches_the_fit():
    rng = np.random.default_rng(0)
    d = np.array([sample_dims(rng) for _ in range(3000)])[:, ::-1]  # → h, w, l
    np.testing.assert_allclose(d.mean(0), KITTI_CAR_DIMS["mean"], atol=0.03)
    np.testing.assert_allclose(d.std(0), KITTI_CAR_DIMS["std"], rtol=0.2)


def test_fit_constants_come_from_the_real_labels():
    from kittishape.sim.dims import fit_kitti_dims

    fit = fit_kitti_dims(need(TRACKING / "training" / "label_02"))
    np.testing.assert_allclose(fit["mean"], KITTI_CAR_DIMS["mean"], atol=1e-3)
    np.testing.assert_allclose(fit["std"], KITTI_CAR_DIMS["std"], atol=1e-3)


def test_ground_truth_is_on_the_outer_surface():
    from kittishape.sim.shapes import sample_surface

    car = generate_car(5)
    gt = ground_truth_points(car, 2048, seed=0)
    assert gt.shape == (2048, 3)
    body_v, body_t = car.parts(0)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(body_v.astype(np.float32), body_t.astype(np.uint32))

    def deep_inside(p):
        sd = scene.compute_signed_distance(o3d.core.Tensor(p.astype(np.float32))).numpy()
        return (sd < -0.01).mean()

    wheel_v, wheel_t = car.parts(1)
    raw_wheel = sample_surface(wheel_v, wheel_t, 2000, np.random.default_rng(0))
    assert deep_inside(raw_wheel) > 0.02  # the wheels do tuck into the body ...
    assert deep_inside(gt) < 0.002  # ... but no hidden surface reaches the ground truth


def _car_points(dist: float, occluder: bool = False, seed: int = 0) -> int:
    lidar = LidarModel(returns=ReturnModel(no_returns=True))
    car = generate_car(3)
    rs = RayScene()
    rs.add_ground(-lidar.height)
    gid = rs.add(transform(car.vertices, pose_matrix(dist, 0.0, -lidar.height + car.dims[2] / 2,
                                                     0.4)), car.triangles)
    if occluder:
        front = generate_car(4)
        rs.add(transform(front.vertices, pose_matrix(dist / 2, 0.3, -lidar.height
                                                     + front.dims[2] / 2, 0.0)), front.triangles)
    _, hit = rs.cast(lidar.rays((-0.6, 0.6)), lidar, np.random.default_rng(seed))
    return int((hit == gid).sum())


def test_points_fall_with_range_and_occlusion():
    n10, n40 = _car_points(10.0), _car_points(40.0)
    assert n10 > 5 * n40 > 0
    assert _car_points(20.0, occluder=True) < 0.5 * _car_points(20.0)


def test_scan_has_kitti_ring_structure(tmp_path):
    from kittishape.sim.scene import make_scene, render_frame

    scene = make_scene(1, 4, seed=1)
    lidar = LidarModel()
    pts, counts, _ = render_frame(scene, 0, lidar, np.random.default_rng(0))
    assert 80_000 < len(pts) < 140_000
    # every point on one of the 64 cones z = r_xy · tan(elevation) + z0, as KITTI's points are
    r = np.linalg.norm(pts[:, :2], axis=1).astype(np.float64)
    cone = r[:, None] * np.tan(np.radians(lidar.elevations))[None] + np.asarray(lidar.beam_z)
    off = np.abs(pts[:, 2:3] - cone)
    nearest = off.argmin(1)
    assert len(np.unique(nearest)) == 64
    assert off.min(1).max() < 5e-3  # metres (float32 points up to 80 m)
    assert np.linalg.norm(pts[:, :3], axis=1).max() <= 80.5
    assert sum(counts.values()) > 0


def test_simulated_sequence_parses_and_completes(tmp_path):
    import pandas as pd
    from click.testing import CliRunner
    from kittishape.cli.main import cli

    from kittishape.datasets.kitti_tracking import KittiTrackingSequence
    from kittishape.formats.kitti import read_calib

    res = CliRunner().invoke(cli, ["simulate", "--seq", "4", "--out", str(tmp_path / "sim"),
                                   "--frames", "6", "--cars", "3", "-q"])
    assert res.exit_code == 0, res.output
    seq = KittiTrackingSequence(tmp_path / "sim", "training", 4)
    assert seq.scan_frames == list(range(6))
    assert read_calib(seq.calib_path).velo_to_rect.shape == (4, 4)
    gt = seq.tracks("gt")
    trk = seq.tracks(None)
    assert gt and trk and all(r.score < np.inf for r in trk)
    # labels put the box where the car's points are: crop of a GT box is not empty
    from kittishape.tracking.frames import CropConfig, crop_box

    near = min(gt, key=lambda r: r.z)
    obj, _, _ = crop_box(seq.scan(near.frame)[:, :3], near, seq.calib, CropConfig())
    assert len(obj) > 20
    out = tmp_path / "out"
    res = CliRunner().invoke(cli, ["complete", "--seq", "4", "--root", str(tmp_path / "sim"),
                                   "--method", "accumulate", "--out", str(out), "-q",
                                   "--min-score", "0"])
    assert res.exit_code == 0, res.output
    frames = pd.read_csv(out / "0004" / "frames.csv")
    ok = frames[frames.status == "ok"]
    assert len(ok) > 0 and (ok.cd_gt_x1e4 > 0).all()
    again = CliRunner().invoke(cli, ["simulate", "--seq", "4", "--out", str(tmp_path / "sim")])
    assert again.exit_code == 2 and "--overwrite" in again.output


def test_training_shards_and_disturbance(tmp_path):
    import torch

    from kittishape.datasets.simcars import SimCarsDataset, write_split
    from kittishape.sim.partials import N_VIEWS

    assert write_split(tmp_path, "train", 2) == 1
    assert write_split(tmp_path, "train", 2) == 0  # resumable: nothing left to make
    ds = SimCarsDataset(tmp_path, "train", n_frames=3, n_points=256, kind="lidar")
    assert len(ds) == 2
    views = [ds.view(0, "lidar", v) for v in range(N_VIEWS)]
    assert all(3 <= len(v) for v in views)
    # partials live in the normalised frame: inside the ball of radius 0.5 (plus range noise)
    assert max(np.abs(v).max() for v in views) <= 0.5 + 0.02
    item = ds[0]
    rot, trans = item["rot"].double(), item["trans"].double()
    # aligned = rot · partial + trans, exactly
    rec = torch.einsum("tij,tnj->tni", rot, item["partial"].double()) + trans[:, None]
    torch.testing.assert_close(rec, item["aligned"].double(), atol=1e-5, rtol=0)
    # the disturbance: |angles| <= 20 deg about each axis (so <= ~35 deg in all), |t| <= 0.1
    angle = torch.rad2deg(torch.arccos((rot.diagonal(dim1=1, dim2=2).sum(-1) - 1) / 2))
    assert (angle <= 35.0).all() and (angle > 0.1).all()
    t_e = -torch.einsum("tji,tj->ti", rot, trans)  # the translation that was applied
    assert (t_e.abs() <= 0.1 + 1e-6).all()
    # frames are disturbed independently, and differently in another epoch
    assert not torch.allclose(rot[0], rot[1])
    ds.epoch = 1
    assert not torch.allclose(ds[0]["rot"], item["rot"])
    clean = SimCarsDataset(tmp_path, "train", n_frames=2, n_points=256, disturb=False)[1]
    torch.testing.assert_close(clean["partial"], clean["aligned"])
