"""Dataset products (issue 20): fused shapes, meshes, exports, on tiny runs (the quality score:
test_quality.py)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from kittishape.cli.main import cli

from kittishape.formats.kitti import TrackRow, read_calib
from kittishape.formats.ply import read_ply
from kittishape.formats.table import read_rows
from kittishape.geometry.boxes import object_to_velo, transform
from kittishape.neighbours.search import nn_sq_np
from kittishape.products.fuse import FrameInput, FuseConfig, fuse
from kittishape.products.mesh import mesh_points, signed_volume
from tests.helpers import car_points

SEQ = 3


def run(*args) -> object:
    return CliRunner().invoke(cli, [str(a) for a in args], catch_exceptions=False)


@pytest.fixture(scope="module")
def sim_root(tmp_path_factory) -> Path:
    """A short ray-cast sequence (3 procedural cars, 10 frames) with true shapes."""
    from kittishape.sim.sequence import simulate_sequence

    root = tmp_path_factory.mktemp("sim")
    simulate_sequence(root, SEQ, n_frames=10, n_cars=3, seed=4)
    return root


@pytest.fixture(scope="module")
def fused_run(sim_root: Path, tmp_path_factory) -> Path:
    """``complete --offline`` of the accumulate method: the run and its products."""
    out = tmp_path_factory.mktemp("run")
    res = run("complete", "--seq", SEQ, "--root", sim_root, "--method", "accumulate",
              "--offline", "--out", out, "--quiet")
    assert res.exit_code == 0, res.output
    return out / f"{SEQ:04d}"


def rows_of(path: Path) -> list[dict[str, str]]:
    got = read_rows(path)
    assert got is not None, path
    return got[1]


# ----------------------------------------------------------------------------------- fusion
def test_fused_shape_of_a_car_seen_from_two_sides_covers_both():
    """Six frames see (and output) only the car's left side, four only its right: the fused
    shape has both, although each side has only part of the frames behind it."""
    truth = car_points()
    rng = np.random.default_rng(0)
    left, right = truth[truth[:, 1] > 0.02], truth[truth[:, 1] < -0.02]
    frames = []
    for k in range(10):
        side = left if k < 6 else right
        pick = side[rng.choice(len(side), 1500, replace=False)]
        frames.append(FrameInput(k, pick + rng.normal(0, 0.003, pick.shape),
                                 pick[:300] + rng.normal(0, 0.002, (300, 3)), 300))
    fused = fuse(frames, FuseConfig(n_points=4096, mirror=False))
    for side in (left, right):
        covered = np.sqrt(nn_sq_np(side, fused.points)) < 0.03
        assert covered.mean() > 0.9
    assert len(fused.points) == 4096 and np.isfinite(fused.points).all()


def test_fusion_removes_a_frames_stray_points_and_registers_a_shifted_crop():
    truth = car_points(5)
    rng = np.random.default_rng(1)
    frames = []
    for k in range(8):
        out = truth[rng.choice(len(truth), 2048, replace=False)]
        corner = out[(out[:, 0] > 0.25) & (out[:, 1] > 0.05)][:200]  # a front corner
        obs = corner + (np.array([0.03, -0.02, 0.0]) if k == 3 else 0.0)
        if k == 5:  # one frame's output has a blob 0.3 above the roof
            out = np.concatenate([out[:1800], rng.normal([0, 0, 0.45], 0.01, (248, 3))])
        frames.append(FrameInput(k, out, obs, len(obs)))
    fused = fuse(frames, FuseConfig(n_points=4096))
    assert (fused.points[:, 2] > 0.35).sum() == 0
    r, t = fused.registration[3]  # the shifted crop is moved back onto the car
    moved = frames[3].observed @ r.T + t
    assert np.sqrt(nn_sq_np(moved, truth)).mean() < 0.006
    assert np.sqrt(nn_sq_np(frames[3].observed, truth)).mean() > 0.015
    assert fused.residual[3] < 0.02 and fused.agreement[5] > fused.agreement[4]


# ------------------------------------------------------------------------------------- mesh
def test_mesh_of_a_sphere_is_watertight_with_the_right_radius():
    rng = np.random.default_rng(2)
    p = rng.normal(size=(8000, 3))
    p = 0.4 * p / np.linalg.norm(p, axis=1, keepdims=True)
    m = mesh_points(p)
    assert m.watertight
    r = np.linalg.norm(m.vertices, axis=1)
    assert abs(r.mean() - 0.4) < 0.01 and r.std() < 0.01
    # faces counter-clockwise from outside: the enclosed volume is the ball's, positive
    assert signed_volume(m.vertices, m.triangles) == pytest.approx(4 / 3 * math.pi * 0.4**3,
                                                                   rel=0.05)
    assert ((m.normals * m.vertices).sum(1) > 0).mean() > 0.99


def test_an_open_cup_is_reported_not_watertight():
    from kittishape.products.mesh import closed_manifold

    t = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 1]])  # a tetrahedron without its base
    assert not closed_manifold(t)
    assert closed_manifold(np.vstack([t, [[1, 3, 2]]]))


def test_self_intersection_finds_crossing_faces_and_not_touching_or_separate_ones():
    from kittishape.products.mesh import self_intersecting

    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0.2, 0.2, -0.5], [0.3, 0.2, 0.5],
                  [0.2, 0.4, 0.5]], float)
    t = np.array([[0, 1, 2], [3, 4, 5]])
    assert self_intersecting(v, t)  # the second face pierces the first
    apart = v.copy()
    apart[3:, 2] += 1.0
    assert not self_intersecting(apart, t)
    touch = v.copy()
    touch[3:, 2] += 0.5  # its lowest corner on the first face: touching, not crossing
    assert not self_intersecting(touch, t)
    # faces sharing a vertex are neighbours, never a crossing (open3d's rule too)
    assert not self_intersecting(v, np.array([[0, 1, 2], [0, 4, 5]]))
    # a sphere's Poisson mesh does not cross itself; the same mesh folded through itself does
    rng = np.random.default_rng(3)
    p = rng.normal(size=(4000, 3))
    m = mesh_points(0.4 * p / np.linalg.norm(p, axis=1, keepdims=True))
    assert not self_intersecting(m.vertices, m.triangles)
    folded = m.vertices.copy()
    folded[folded[:, 0] > 0.1, 0] -= 0.3
    assert self_intersecting(folded, m.triangles)


def test_box_pairs_are_every_overlapping_pair_once():
    from kittishape.products.mesh import box_pairs

    rng = np.random.default_rng(4)
    lo = rng.random((300, 3))
    hi = lo + rng.random((300, 3)) * rng.choice([0.01, 0.1, 0.4], (300, 1))
    a, b = box_pairs(lo, hi)
    over = ((lo[:, None] <= hi[None]) & (lo[None] <= hi[:, None])).all(2)
    want = {(i, j) for i, j in np.argwhere(np.triu(over, 1)).tolist()}
    got = [tuple(sorted(x)) for x in zip(a.tolist(), b.tolist())]
    assert len(got) == len(set(got)) and set(got) == want


# ------------------------------------------------------------------------------ the command
def test_complete_offline_writes_the_products(fused_run: Path):
    tracklets = rows_of(fused_run / "tracklets.csv")
    fused = [t for t in tracklets if t["status"] == "fused"]
    assert fused and all((fused_run / t["shape"]).is_file() and (fused_run / t["mesh"]).is_file()
                         for t in fused)
    for t in fused:
        assert 0 < float(t["quality"]) < 1 and int(t["points"]) == 16384
        assert len(read_ply(fused_run / t["shape"])) == 16384
    frames = rows_of(fused_run / "frames.csv")
    ok = [r for r in frames if r["status"] == "ok"]
    fused_keys = {t["tracklet"] for t in fused}
    assert all(0 < float(r["quality"]) < 1 for r in ok if r["tracklet"] in fused_keys)
    assert all(r["quality"] == "" for r in frames if r["status"] != "ok")


def test_fused_shape_is_near_the_truth(fused_run: Path, sim_root: Path):
    """The fused shape of accumulate's stacked crops lies on the true car (CD to truth below
    the union of crops: the outliers go)."""
    from kittishape.products.inputs import by_tracklet, check_run, load_frames, tracklet_scale
    from kittishape.research.fuse_truth import DenseTruth

    info = check_run(fused_run)
    truth = DenseTruth(sim_root / "training" / "shapes" / f"{SEQ:04d}", n=4096)
    for t in rows_of(fused_run / "tracklets.csv"):
        if t["status"] != "fused":
            continue
        ok = [r for r in by_tracklet(info.rows)[t["tracklet"]] if r["status"] == "ok"]
        scale = tracklet_scale(ok)
        pts = read_ply(fused_run / t["shape"]).astype(np.float64)
        true = truth.points(int(t["track_id"])) / scale
        acc = np.sqrt(nn_sq_np(pts, true)).mean()
        crops = np.concatenate([f.observed for f in load_frames(fused_run, ok, scale)])
        assert acc < 0.03 and acc < 1.5 * np.sqrt(nn_sq_np(crops, true)).mean() + 0.005


def test_rerun_keeps_fused_tracklets_and_overwrite_redoes_them(fused_run: Path):
    t = next(t for t in rows_of(fused_run / "tracklets.csv") if t["status"] == "fused")
    shape = fused_run / t["shape"]
    before = shape.stat().st_mtime_ns
    res = run("fuse", fused_run, "--quiet")
    assert res.exit_code == 0 and " 0 tracklet(s) fused" in res.output
    assert shape.stat().st_mtime_ns == before
    frames = (fused_run / "frames.csv").read_bytes()
    res = run("complete", "--seq", SEQ, "--root", json.loads(
        (fused_run / "config.json").read_text())["identity"]["root"], "--method", "accumulate",
        "--offline", "--out", fused_run.parent, "--quiet")
    assert res.exit_code == 0, res.output
    assert (fused_run / "frames.csv").read_bytes() == frames  # quality kept by complete


def test_too_few_outputs_are_skipped_with_the_reason(fused_run: Path, tmp_path: Path):
    import shutil

    copy = tmp_path / "copy" / fused_run.name
    shutil.copytree(fused_run, copy)
    res = run("fuse", copy, "--min-outputs", "1000", "--no-mesh", "--quiet")
    assert res.exit_code == 0, res.output
    rows = rows_of(copy / "tracklets.csv")
    assert all(r["status"] == "skipped" and "fewer than the 1000" in r["reason"] for r in rows)
    assert not list(copy.glob("*/shape.ply"))


def test_bad_run_folders_are_one_line_exit_2(fused_run: Path, tmp_path: Path):
    import shutil

    for name, edit in (("version", lambda c: c.update(results_version=99)),
                       ("raw", lambda c: c["identity"].update(method="raw"))):
        copy = tmp_path / name / fused_run.name
        shutil.copytree(fused_run, copy)
        cfg = json.loads((copy / "config.json").read_text())
        edit(cfg)
        (copy / "config.json").write_text(json.dumps(cfg))
        res = CliRunner().invoke(cli, ["fuse", str(copy)])
        assert res.exit_code == 2
        assert len(res.output.strip().splitlines()) == 1 and "kittishape: error:" in res.output
        assert ("version 99" in res.output) if name == "version" else ("'raw'" in res.output)
    res = CliRunner().invoke(cli, ["fuse", str(tmp_path / "nothing")])
    assert res.exit_code == 2


# ---------------------------------------------------------------------------------- exports
def _truth_pose(sim_root: Path, r: dict[str, str], refined: bool) -> np.ndarray:
    """(4, 4) metric object frame → velodyne of a frames.csv box (the refined one: its own
    length and centre, grown to the scan's points), from the calib."""
    calib = read_calib(sim_root / "training" / "calib" / f"{SEQ:04d}.txt")
    k = ("ref_x", "ref_y", "ref_z", "ref_ry") if refined else ("x", "y", "z", "ry")
    row = TrackRow(int(r["frame"]), int(r["track_id"]), "Car", float(r["h"]), float(r["w"]),
                   float(r["ref_l" if refined else "l"]), *(float(r[c]) for c in k))
    return object_to_velo(row, calib)


def _shape_pose(sim_root: Path, r: dict[str, str]) -> np.ndarray:
    """(4, 4) metric canonical frame → velodyne: the tracker box composed with the inverse
    of the row's alignment (the shape's frame; the grown box only moves the box)."""
    from kittishape.geometry.alignment import alignment_box
    from kittishape.products.inputs import alignment

    diag = math.sqrt(sum(float(r[k]) ** 2 for k in ("h", "w", "l")))
    return _truth_pose(sim_root, r, False) @ alignment_box(*alignment(r), diag)


@pytest.fixture(scope="module")
def exports(fused_run: Path, tmp_path_factory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("exports")
    out = {}
    for fmt in ("ply", "obj", "npz", "pcn-kitti"):
        res = run("export", fused_run, "--format", fmt, "--out", base / fmt, "--quiet")
        assert res.exit_code == 0, res.output
        out[fmt] = base / fmt
    return out


def _first_fused(fused_run: Path) -> tuple[dict, list[dict]]:
    t = next(t for t in rows_of(fused_run / "tracklets.csv") if t["status"] == "fused")
    ok = [r for r in rows_of(fused_run / "frames.csv")
          if r["tracklet"] == t["tracklet"] and r["status"] == "ok"]
    return t, ok


def test_ply_and_obj_exports_read_back_with_open3d(fused_run, exports, sim_root):
    import open3d as o3d

    from kittishape.formats.mesh import read_mesh_ply

    t, ok = _first_fused(fused_run)
    scale = float(t["scale_m"])
    d = exports["ply"] / fused_run.name / t["shape"].split("/")[0]
    shape_m = read_ply(fused_run / t["shape"]).astype(np.float64) * scale
    got = np.asarray(o3d.io.read_point_cloud(str(d / "shape.ply")).points)
    np.testing.assert_allclose(got, shape_m, atol=1e-5)
    v, tri = read_mesh_ply(fused_run / t["mesh"])
    m = o3d.io.read_triangle_mesh(str(d / "mesh.ply"))
    np.testing.assert_allclose(np.asarray(m.vertices), v * scale, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(m.triangles), tri)
    # placed in a frame's velodyne frame: the refined box's pose, from the calib
    r = ok[len(ok) // 2]
    placed = np.asarray(o3d.io.read_point_cloud(str(d / f"{int(r['frame']):06d}_shape_velo.ply")
                                                ).points)
    np.testing.assert_allclose(placed, transform(shape_m, _shape_pose(sim_root, r)), atol=2e-3)
    mo = o3d.io.read_triangle_mesh(str(exports["obj"] / fused_run.name / d.name / "mesh.obj"))
    assert len(mo.triangles) == len(tri)
    np.testing.assert_allclose(np.sort(np.asarray(mo.vertices), axis=0),
                               np.sort(v.astype(np.float64) * scale, axis=0), atol=1e-5)


def test_npz_export_reads_back_with_numpy(fused_run, exports):
    t, ok = _first_fused(fused_run)
    name = f"{fused_run.name}_{t['shape'].split('/')[0]}.npz"
    with np.load(exports["npz"] / name, allow_pickle=False) as z:
        np.testing.assert_allclose(z["points"], read_ply(fused_run / t["shape"]).astype(
            np.float64) * float(t["scale_m"]), atol=1e-5)
        np.testing.assert_array_equal(z["frames"], [int(r["frame"]) for r in ok])
        np.testing.assert_allclose(z["boxes"][:, 3], [float(r["x"]) for r in ok])
        np.testing.assert_allclose(z["refined_boxes"][:, 6], [float(r["ref_ry"]) for r in ok])
        np.testing.assert_allclose(z["refined_boxes"][:, 2], [float(r["ref_l"]) for r in ok])
        np.testing.assert_allclose(z["quality"], [float(r["quality"]) for r in ok], rtol=1e-5)
        assert z["poses"].shape == (len(ok), 4, 4) and str(z["tracklet"]) == t["tracklet"]


def test_manifest_reads_back_with_pandas(fused_run, exports):
    import pandas as pd

    for fmt, folder in exports.items():
        m = pd.read_csv(folder / "manifest.csv", dtype={"tracklet": str, "sequence": str})
        fused = [t for t in rows_of(fused_run / "tracklets.csv") if t["status"] == "fused"]
        n_ok = sum(int(t["outputs"]) for t in fused)
        assert (m.kind == "tracklet").sum() == len(fused) and (m.kind == "frame").sum() == n_ok
        paths = m.path.dropna().tolist() + m.mesh_path.dropna().tolist()
        assert paths and all((folder / p).is_file() for p in paths), fmt


def test_pcn_kitti_export_matches_pcn_and_pointr_readers(fused_run, exports, sim_root):
    import open3d as o3d

    from kittishape.formats.pcn_kitti import pcn_normalise

    folder = exports["pcn-kitti"]
    t, ok = _first_fused(fused_run)
    ids = json.loads((folder / "KITTI.json").read_text())[0]["test"]
    r = ok[0]
    cid = f"{fused_run.name}_frame_{int(r['frame'])}_car_{t['tracklet'].replace('.', '_')}"
    assert cid in ids and "." not in cid
    crop = np.asarray(o3d.io.read_point_cloud(str(folder / "cars" / f"{cid}.pcd")).points)
    obs = read_ply(fused_run / r["ply"].replace(".ply", "_obs.ply")).astype(np.float64)
    diag = math.sqrt(sum(float(r[k]) ** 2 for k in ("h", "w", "l")))
    np.testing.assert_allclose(crop, transform(obs * diag, _truth_pose(sim_root, r, False)),
                               atol=2e-3)
    corners = np.loadtxt(folder / "bboxes" / f"{cid}.txt")
    assert corners.shape == (8, 3)
    pose = _shape_pose(sim_root, r)  # the box the crop was normalised by (the alignment's)
    centre, heading = pose[:3, 3], pose[:3, 0] * [1, 1, 0]
    heading /= np.linalg.norm(heading)  # levelled in the velodyne frame, as PCN's boxes are
    np.testing.assert_allclose((corners.min(0) + corners.max(0)) / 2, centre, atol=2e-3)
    np.testing.assert_allclose(corners[3] - corners[0], float(r["l"]) * heading, atol=2e-3)
    np.testing.assert_allclose(corners[1] - corners[0],
                               float(r["w"]) * np.cross([0, 0, 1], heading) * -1, atol=2e-3)
    np.testing.assert_allclose(corners[4] - corners[0], [0, 0, float(r["h"])], atol=2e-3)
    # what the readers then compute: the box becomes x in [-0.5, 0.5] and z (their y) up
    box = pcn_normalise(corners, corners)
    np.testing.assert_allclose(box[3] - box[0], [1, 0, 0], atol=1e-3)
    assert (box[4:, 1] > box[:4, 1]).all()
    lines = (folder / "tracklets" / f"tracklet_{fused_run.name}_{t['tracklet']}.txt"
             ).read_text().split()
    assert len(lines) == len(ok) and cid in lines


def test_exports_never_overwrite_and_leave_nothing_half_written(fused_run, tmp_path):
    out = tmp_path / "e"
    assert run("export", fused_run, "--format", "npz", "--out", out, "-q").exit_code == 0
    res = CliRunner().invoke(cli, ["export", str(fused_run), "--format", "npz", "--out",
                                   str(out)])
    assert res.exit_code == 2 and "--overwrite" in res.output
    assert run("export", fused_run, "--format", "npz", "--out", out, "--overwrite",
               "-q").exit_code == 0
    # a failure half way (an output's PLY gone) leaves no folder and no temporary one
    import shutil

    broken = tmp_path / "broken" / fused_run.name
    shutil.copytree(fused_run, broken)
    _, ok = _first_fused(broken)
    (broken / ok[-1]["ply_velo"]).unlink()
    res = CliRunner().invoke(cli, ["export", str(broken), "--format", "ply", "--out",
                                   str(tmp_path / "p")])
    assert res.exit_code == 2
    assert not (tmp_path / "p").exists() and not list(tmp_path.glob(".p.*"))


def test_min_quality_keeps_the_better_outputs(fused_run, tmp_path):
    import pandas as pd

    q = sorted(float(r["quality"]) for r in rows_of(fused_run / "frames.csv") if r["quality"])
    cut = q[len(q) // 2]
    assert run("export", fused_run, "--format", "npz", "--out", tmp_path / "q",
               "--min-quality", cut, "-q").exit_code == 0
    m = pd.read_csv(tmp_path / "q" / "manifest.csv")
    frames = m[m.kind == "frame"]
    assert len(frames) == sum(v >= cut for v in q) and (frames.quality >= cut).all()
    assert set(m[m.kind == "tracklet"].tracklet) == set(frames.tracklet)


def test_simulate_with_meshes_drives_them_and_stores_their_truth(tmp_path):
    """``simulate --meshes``: the cars are the mesh files (in turn), their true shape is the
    outer surface, and the dense truth rebuilt from scene.json is the same surface."""
    from kittishape.research.fuse_truth import DenseTruth
    from tests.helpers import SHARED, need

    folder = need(SHARED / "meshes")
    res = run("simulate", "--seq", 1, "--out", tmp_path, "--frames", 2, "--cars", 2,
              "--meshes", folder, "--quiet")
    assert res.exit_code == 0, res.output
    shapes = tmp_path / "training" / "shapes" / "0001"
    scene = json.loads((shapes / "scene.json").read_text())
    files = sorted(folder.glob("*.obj"))
    assert [Path(c["mesh"]).name for c in scene["cars"]] == [files[2].name, files[3].name]
    stored = np.load(shapes / "0001.npy")
    dense = DenseTruth(shapes, n=4096).points(1)
    diag = math.sqrt(sum(d * d for d in scene["cars"][0]["dims_lwh"]))
    assert np.sqrt(nn_sq_np(stored, dense)).mean() < 0.01 * diag


def test_report_of_a_fused_tracklet_has_the_products_panel(fused_run, tmp_path):
    from matplotlib.image import imread

    from kittishape.figures.report import track_figure_size

    t, _ = _first_fused(fused_run)
    res = run("report", fused_run, "--track", t["tracklet"], "--frames", 2, "--out",
              tmp_path / "t.png", "--quiet")
    assert res.exit_code == 0, res.output
    img = imread(tmp_path / "t.png")
    w, h = track_figure_size(2, products=True)
    assert img.shape[:2] == (h, w) and h > track_figure_size(2)[1]
    panel = img[-int(h * 0.12):, :, :3]  # the bottom strip: the fused shape's teal points
    teal = (panel[..., 1] > 0.4) & (panel[..., 0] < 0.2) & (panel[..., 2] > 0.4)
    assert teal.sum() > 500
