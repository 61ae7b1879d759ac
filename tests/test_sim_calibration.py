"""The simulator calibrated on real KITTI (sim-v3): beams, returns, glass, the twin, the data's
identity. The bands come from the real tables of docs/history.md."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from kittishape.errors import UserError
from kittishape.geometry.boxes import transform
from kittishape.sim.lidar import (
    GLASS,
    PAINT,
    SIM_VERSION,
    LidarModel,
    RayScene,
    ReturnModel,
)
from kittishape.sim.scene import pose_matrix
from kittishape.sim.shapes import generate_car
from tests.helpers import TRACKING, need


def _lone_car_points(dist: float, bearing_deg: float, seed: int, lidar: LidarModel) -> int:
    """Returns in the box of a car alone on the road, ``dist`` m ahead, the sensor seen from
    the car at ``bearing_deg`` (180: from behind)."""
    car = generate_car(seed)
    rs = RayScene()
    rs.add_ground(-lidar.height)
    yaw = math.pi - math.radians(bearing_deg)  # the sensor (at the origin) at that bearing
    pose = pose_matrix(dist, 0.0, -lidar.height + car.dims[2] / 2, yaw)
    rs.add_car(car, pose, lidar.returns.draw_paint(np.random.default_rng(seed)))
    pts, _ = rs.cast(lidar.rays((-0.4, 0.4)), lidar, np.random.default_rng(seed))
    obj = transform(pts[:, :3].astype(np.float64), np.linalg.inv(pose))
    return int(np.all(np.abs(obj) <= np.asarray(car.dims) / 2, axis=1).sum())


@pytest.mark.parametrize("dist, bearing, lo, hi", [
    # real unoccluded Car boxes of 0000 / 0012 at 8–12 m (seen from behind, bearing ~160°):
    # points q10–q90 672–1576; at 28–36 m (0012 car 1, bearing ~110°): 140–217; ±30%
    (10.0, 160.0, 0.7 * 672, 1.3 * 1576),
    (30.0, 110.0, 0.7 * 140, 1.3 * 217),
])
def test_points_per_box_match_real_unoccluded_cars(dist, bearing, lo, hi):
    lidar = LidarModel()
    n = np.median([_lone_car_points(dist, bearing, s, lidar) for s in range(8)])
    assert lo <= n <= hi
    # sim-v2's sensor gave more than real cars do at 30 m: the band tells the two apart
    if dist == 30.0:
        old = np.median([_lone_car_points(dist, bearing, s, LidarModel.sim_v2())
                         for s in range(8)])
        assert old > n


def test_glass_returns_fewer_than_body():
    lidar = LidarModel()
    car = generate_car(7)
    assert car.glass.any() and (car.surface_kinds()[car.glass] == GLASS).all()
    rs = RayScene()
    pose = pose_matrix(0.0, 8.0, -lidar.height + car.dims[2] / 2, 0.0)  # broadside, 8 m left
    oid = rs.add_car(car, pose, paint=lidar.returns.draw_paint(np.random.default_rng(1)))
    rays = lidar.rays((math.radians(60), math.radians(120)))
    h = rs.hits(rays, lidar)
    pane = np.isfinite(h["glass_t"]) & (h["glass_oid"] == oid)
    body = ~pane & np.isfinite(h["t"]) & (h["kind"] == PAINT)
    assert pane.sum() > 50 and body.sum() > 50
    _, _, kind = rs.cast_hits(rays, lidar, np.random.default_rng(0))
    # the panes return a small share of the rays that meet them, the body most of its own
    assert (kind == GLASS).sum() / pane.sum() < 0.3
    assert (kind == PAINT).sum() / body.sum() > 0.6
    # rays through a window go on: the cabin's inside is hit, not the pane only
    assert (h["kind"][pane] != PAINT).mean() > 0.5


def test_dark_paint_loses_oblique_returns_first():
    rm = ReturnModel()
    kind = np.full(3, PAINT, np.int8)
    cos = np.array([1.0, 0.5, 0.15])
    dark = rm.p_return(kind, np.full(3, math.exp(1.0)), cos, np.full(3, 15.0))
    bright = rm.p_return(kind, np.full(3, math.exp(10.0)), cos, np.full(3, 15.0))
    assert dark[0] > dark[1] > dark[2] and dark[2] < 0.1
    assert bright.min() > 0.9
    far = rm.p_return(kind, np.full(3, math.exp(1.0)), cos, np.full(3, 45.0))
    assert (far < dark).all()


def test_beam_table_is_kittis():
    """The 64 cones of a real scan (0012, frame 0) are the table's (0.02°, 2 mm)."""
    from kittishape.formats.kitti import read_velodyne

    p = read_velodyne(need(TRACKING / "training" / "velodyne" / "0012" / "000000.bin"))
    p = p.astype(np.float64)
    r = np.linalg.norm(p[:, :2], axis=1)
    lidar = LidarModel()
    far = (r > 5.0) & (r < 60.0)
    cone = r[far, None] * np.tan(np.radians(lidar.elevations))[None] + np.asarray(lidar.beam_z)
    off = np.abs(p[far, 2:3] - cone).min(1)
    assert np.median(off) < 2e-3 and np.quantile(off, 0.99) < 0.02


def test_twin_puts_points_in_the_label_boxes_and_measures_occlusion(tiny_calib):
    from kittishape.formats.kitti import TrackRow
    from kittishape.research.sim_report import measure_box, visible_shares
    from kittishape.sim.twin import replay_scan

    lidar = LidarModel()
    # a car 12 m ahead, another straight behind it at 20 m (camera z forward, x right)
    front = TrackRow(0, 1, "Car", 1.5, 1.6, 4.0, 0.0, 1.7, 12.0, -math.pi / 2)
    back = TrackRow(0, 2, "Car", 1.5, 1.6, 4.0, 0.0, 1.7, 20.0, -math.pi / 2)
    side = TrackRow(0, 3, "Car", 1.5, 1.6, 4.0, -6.0, 1.7, 20.0, -math.pi / 2)
    rows = [front, back, side]
    scan = replay_scan(rows, tiny_calib, 3, lidar, np.random.default_rng(0))
    n = {r.track_id: measure_box(scan[:, :3], r, tiny_calib)["points"] for r in rows}
    assert n[1] > 200 and n[3] > 50
    vis = visible_shares(rows, tiny_calib, 3, lidar)
    assert vis[1] == pytest.approx(1.0) and vis[3] == pytest.approx(1.0, abs=0.02)
    assert vis[2] < 0.5  # mostly behind the front car (its windows let a little through)


def test_training_views_have_context_neighbours_and_kitti_like_reach():
    from kittishape.sim.partials import CONTEXT_MARGIN, lidar_trajectory

    car = generate_car(11)
    diag = float(np.linalg.norm(car.dims))
    views = lidar_trajectory(car, np.random.default_rng(3), n_views=4, neighbours=(0.0, 0.0, 1.0),
                             lane=1.0)
    half = np.asarray(car.dims) / 2 / diag
    for v in views:
        assert len(v.points) >= 4 and 5.0 <= v.distance <= 80.0
        if len(v.context):
            assert (np.abs(v.context) <= half + CONTEXT_MARGIN / diag + 1e-4).all()
    assert any(len(v.context) for v in views)  # the road under it, at least
    clean = lidar_trajectory(car, np.random.default_rng(3), n_views=4, neighbours=(1.0,),
                             lane=0.0)
    assert all(v.visible == 1.0 for v in clean)


def test_crops_take_the_context_the_box_holds():
    from kittishape.sim.pose_error import CropSpec, observe

    dims = (4.0, 1.6, 1.5)
    diag = float(np.linalg.norm(dims))
    rng = np.random.default_rng(0)
    car = rng.uniform(-1, 1, (50, 3)) * np.array(dims) / 2 * [1, 1, 0.8] / diag  # above the cut
    # metric, object frame: beside the car within the margin (kept), the road below the
    # ground cut (dropped), a neighbour 0.5 m off (dropped)
    ctx = np.array([[0.0, 0.85, 0.0], [1.0, 0.0, -0.74], [0.0, 1.3, 0.0]]) / diag
    ob = observe([car], car, dims, "none", rng, 64, crop=CropSpec(), context=[ctx])
    assert len(ob.observed[0]) == 51
    assert np.isclose(ob.observed[0] * diag, [0.0, 0.85, 0.0], atol=1e-5).all(1).any()
    # the paper's protocol feeds whole views: no context
    ob = observe([car], car, dims, "paper", rng, 64, crop=CropSpec(), context=[ctx])
    assert len(ob.observed[0]) == 50
    # --paper-crop: cut by the true box first, then disturbed by ±20°: the same 51 points,
    # the disturbance undone by the observation's own alignment
    ob = observe([car], car, dims, "paper", rng, 64, crop=CropSpec(), context=[ctx],
                 paper_crop=True)
    assert len(ob.observed[0]) == 51
    back = ob.observed[0].astype(np.float64) @ ob.rot[0].T.astype(np.float64) + ob.trans[0]
    assert np.isclose(back * diag, [0.0, 0.85, 0.0], atol=1e-4).all(1).any()
    assert not np.allclose(ob.rot[0], np.eye(3), atol=1e-3)  # it was disturbed


def test_simulator_version_is_in_every_cache_key(tmp_path, monkeypatch):
    from kittishape.datasets.simcars import check_identity, write_split
    from kittishape.sim import embedded

    assert embedded.EMBEDDED_VERSION == SIM_VERSION
    monkeypatch.setenv("KITTISHAPE_CACHE", str(tmp_path / "cache"))
    assert SIM_VERSION in str(embedded.cache_dir() / embedded.EMBEDDED_VERSION)
    from kittishape.datasets.simcars import SimCarsDataset

    write_split(tmp_path / "d", "val", 1)
    ds = SimCarsDataset(tmp_path / "d", "val", kind="lidar")
    assert sum(len(ds.context(0, v)) for v in range(16)) > 0  # the road near it, at least
    ident = json.loads((tmp_path / "d" / "identity.json").read_text())
    assert ident["sim_version"] == SIM_VERSION
    assert write_split(tmp_path / "d", "val", 1) == 0  # same identity: topped up, nothing to do
    (tmp_path / "d" / "identity.json").write_text(json.dumps({**ident, "sim_version": "sim-v2"}))
    with pytest.raises(UserError, match="sim-v2"):
        write_split(tmp_path / "d", "val", 2)
    old = tmp_path / "old" / "train"
    old.mkdir(parents=True)
    (old / "shard_0000.npz").write_bytes(b"")
    with pytest.raises(UserError, match="identity"):
        check_identity(tmp_path / "old", 0, False)


def test_twin_matches_real_0012():
    """Real 0012 frames 0–9 against their twin: median points per Car box within ±30%."""
    from kittishape.research.sim_report import sequence_boxes

    root = need(TRACKING)
    real = sequence_boxes(root, 12, "real", frames=10, visibility=False)
    twin = sequence_boxes(root, 12, "twin", frames=10, visibility=False, draws=2)
    ratio = twin.points.median() / real.points.median()
    assert 0.7 <= ratio <= 1.3
