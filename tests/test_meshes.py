"""Real car meshes: OBJ reading, per-axis scaling, outer surface, lidar scans of them."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from kittishape.datasets.meshes import (
    load_mesh_car,
    mesh_draw,
    mesh_files,
    outer_surface_points,
    read_obj,
)
from kittishape.errors import UserError
from kittishape.sim.lidar import LidarModel
from kittishape.sim.partials import lidar_views
from kittishape.sim.shapes import CarMesh, box_mesh
from tests.helpers import SHARED, need

MESHES = SHARED / "meshes"


def _write_obj(path: Path, v: np.ndarray, t: np.ndarray) -> Path:
    lines = [f"v {x} {y} {z}" for x, y, z in v] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in t]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_read_obj_polygons_and_references(tmp_path: Path):
    p = tmp_path / "quad.obj"
    p.write_text("# a unit square as one quad\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvn 0 0 1\n"
                 "o thing\nf 1/1/1 2/2/1 3/3/1 -1//1\n")
    v, t = read_obj(p)
    assert v.shape == (4, 3)
    np.testing.assert_array_equal(t, [[0, 1, 2], [0, 2, 3]])
    (tmp_path / "bad.obj").write_text("v 0 0 0\nf 1 2 x\n")
    with pytest.raises(UserError, match=r"bad\.obj:2"):
        read_obj(tmp_path / "bad.obj")
    (tmp_path / "range.obj").write_text("v 0 0 0\nv 1 0 0\nf 1 2 5\n")
    with pytest.raises(UserError, match="out of range"):
        read_obj(tmp_path / "range.obj")
    (tmp_path / "empty").mkdir()
    with pytest.raises(UserError, match=r"no \.obj"):
        mesh_files(tmp_path / "empty")
    with pytest.raises(UserError, match="not found"):
        mesh_files(tmp_path / "none")


def test_mesh_is_scaled_per_axis_to_given_dimensions(tmp_path: Path):
    v, t = box_mesh((-3.0, -1.0, 0.0), (5.0, 2.0, 0.5))  # other units, off centre
    car = load_mesh_car(_write_obj(tmp_path / "b.obj", v, t), (4.1, 1.7, 1.45))
    np.testing.assert_allclose(car.vertices.max(0) - car.vertices.min(0), (4.1, 1.7, 1.45))
    np.testing.assert_allclose((car.vertices.max(0) + car.vertices.min(0)) / 2, 0.0, atol=1e-12)
    assert car.style == "b" and (car.part == 0).all()


def test_real_mesh_scaled_and_scanned_points_lie_on_its_surface():
    path = need(MESHES / "kenney_sedan.obj")
    dims = (4.3, 1.75, 1.5)
    car = load_mesh_car(path, dims)
    np.testing.assert_allclose(car.vertices.max(0) - car.vertices.min(0), dims, rtol=1e-9)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(car.vertices.astype(np.float32), car.triangles.astype(np.uint32))
    diag = math.sqrt(sum(d * d for d in dims))
    for noise in (0.0, 0.02):
        views = lidar_views(car, np.random.default_rng(0), n_views=2,
                            lidar=LidarModel(range_noise=noise))
        pts = np.concatenate(views).astype(np.float64) * diag
        assert len(pts) > 50
        d = scene.compute_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy()
        # a point is off the surface by its range noise at most (5 sigma; float32 slack)
        assert d.max() <= 5 * noise + 2e-3


def test_outer_surface_leaves_out_what_cannot_be_seen(tmp_path: Path):
    shell_v, shell_t = box_mesh((-2.0, -0.8, -0.7), (2.0, 0.8, 0.7))
    inner_v, inner_t = box_mesh((-0.3, -0.3, -0.3), (0.3, 0.3, 0.3))
    v = np.concatenate([shell_v, inner_v])
    t = np.concatenate([shell_t, inner_t + len(shell_v)])
    closed = CarMesh(v, t.astype(np.int32), np.zeros(len(t), np.int8), (4.0, 1.6, 1.4), "c", 0)
    pts = outer_surface_points(closed, 500, seed=0, n_views=60)
    assert np.abs(pts).max(axis=1).min() > 0.69  # nothing of the hidden inner box
    # open the shell's +y side (a window): the inner box becomes visible through it, and counts
    centroid_y = v[t].mean(axis=1)[:, 1]
    open_t = t[~((centroid_y > 0.79) & (np.arange(len(t)) < len(shell_t)))]
    opened = CarMesh(v, open_t.astype(np.int32), np.zeros(len(open_t), np.int8),
                     (4.0, 1.6, 1.4), "o", 0)
    pts = outer_surface_points(opened, 2000, seed=0, n_views=60)
    inner = np.abs(pts).max(axis=1) < 0.31
    assert inner.any()
    far = pts[inner][pts[inner][:, 1] < -0.29]  # its face turned away from the opening:
    assert (np.abs(far[:, [0, 2]]).max(axis=1) > 0.29).all()  # at most grazed at its edges


@pytest.mark.slow
def test_mesh_draws_are_seeded_and_kitti_sized():
    path = need(MESHES / "kenney_van.obj")
    a, b, a2 = mesh_draw(path, 0), mesh_draw(path, 1), mesh_draw(path, 0)
    assert a.car.dims == a2.car.dims and a.car.dims != b.car.dims
    np.testing.assert_array_equal(a.gt, a2.gt)
    assert 2.9 < a.car.dims[0] < 5.0 and 1.3 < a.car.dims[1] < 1.9
    assert a.gt.shape == a.gt2.shape == (2048, 3)
    assert np.abs(a.gt).max() <= 0.5 + 1e-6  # true normalised frame: inside the unit ball
