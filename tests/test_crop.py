"""Cropping and normalisation (kittishape.tracking.frames): real KITTI frames, the per-scan
crop index, and a frame's boxes cropped together as each alone."""

from __future__ import annotations

import numpy as np
import pytest

import kittishape.neighbours.xy as xy_mod
from kittishape.formats.kitti import TrackRow, read_calib, read_object_label, read_velodyne
from kittishape.tracking.frames import (
    CropConfig,
    ScanIndex,
    crop_box,
    crop_boxes,
    normalise_frame,
    resample,
)
from tests.helpers import OBJECT, need


def _object_frame(n: str):
    scan = read_velodyne(need(OBJECT / "velodyne" / f"{n}.bin"))[:, :3]
    calib = read_calib(OBJECT / "calib" / f"{n}.txt")
    rows = read_object_label(OBJECT / "label_2" / f"{n}.txt")
    return scan, calib, rows


def test_object_000002_car_has_67_points():
    scan, calib, rows = _object_frame("000002")
    car = next(r for r in rows if r.type == "Car")
    obj, _, diag = crop_box(scan, car, calib, CropConfig(margin=0.0, ground=0.0))
    assert len(obj) == 67
    assert diag == np.sqrt(car.h**2 + car.w**2 + car.l**2)


def test_normalised_frame_fits_ball_and_round_trips():
    scan, calib, rows = _object_frame("000002")
    car = next(r for r in rows if r.type == "Car")
    nf = normalise_frame(scan, car, calib, CropConfig(margin=0.0, ground=0.0), "t",
                         np.random.default_rng(0))
    assert nf.points.shape == (2048, 3)
    assert np.linalg.norm(nf.points, axis=1).max() <= 0.5 + 1e-6
    # every resampled point is one of the 67 observed ones
    assert len(np.unique(nf.points, axis=0)) == 67
    velo = nf.to_velo(nf.observed)
    back = nf.from_velo(velo)
    np.testing.assert_allclose(back, nf.observed, atol=1e-5)
    # the observed points are exactly scan points
    d = np.linalg.norm(scan[None, :, :] - velo[:5, None, :], axis=2).min(axis=1)
    assert d.max() < 1e-5


def test_margin_and_ground_change_the_crop():
    scan, calib, rows = _object_frame("000002")
    car = next(r for r in rows if r.type == "Car")
    n0 = len(crop_box(scan, car, calib, CropConfig(margin=0.0, ground=0.0))[0])
    n_margin = len(crop_box(scan, car, calib, CropConfig(margin=0.3, ground=0.0))[0])
    n_ground = len(crop_box(scan, car, calib, CropConfig(margin=0.3, ground=0.2))[0])
    assert n_margin > n0 and n_ground < n_margin


def test_resample_lifts_and_subsets():
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(10, 3))
    up = resample(pts, 64, rng)
    assert up.shape == (64, 3)
    np.testing.assert_array_equal(up[:10], pts)  # every original point kept once
    down = resample(rng.normal(size=(100, 3)), 16, rng)
    assert len(np.unique(down, axis=0)) == 16


def test_scan_index_crops_the_same_points():
    """The crop through the per-scan grid takes the same points, in the same order, as the crop
    over the whole scan: boxes inside, at the edge and outside the scan, far outliers, a box
    straddling cell borders."""
    from kittishape.formats.kitti import Calib

    rng = np.random.default_rng(0)
    scan = np.concatenate([rng.uniform(-40, 40, (20000, 3)), rng.normal(0, 3, (5000, 3)),
                           [[9000, -9000, 1], [-9999, 5, 0], [4.0, 4.0, 0.5], [8.0, 0, 0]]]
                          ).astype(np.float32)
    calib = Calib(P2=np.eye(4)[:3], R_rect=np.eye(4), Tr_velo_cam=np.eye(4),
                  Tr_imu_velo=np.eye(4))
    index = ScanIndex(scan)
    cfg = CropConfig(ground=0.0)
    # camera = velodyne here: x, y (down), z; boxes by their bottom centre
    spots = [(0, 0), (4.0, 4.0), (39.5, -39.5), (60, 0), (8.0, 0.0), (-12, 7.9), (9000, -9000),
             *rng.uniform(-45, 45, (40, 2))]
    for i, (x, z) in enumerate(spots):
        row = TrackRow(0, i, "Car", 3.0, 3.2, 4.5, float(x), 1.0, float(z),
                       float(rng.uniform(-3, 3)))
        want = crop_box(scan, row, calib, cfg)
        got = crop_box(scan, row, calib, cfg, index)
        assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
        a = normalise_frame(scan, row, calib, cfg, "t", np.random.default_rng(i))
        b = normalise_frame(scan, row, calib, cfg, "t", np.random.default_rng(i), index)
        assert np.array_equal(a.points, b.points) and np.array_equal(a.observed, b.observed)
    assert sum(len(crop_box(scan, TrackRow(0, 0, "Car", 3.0, 3.2, 4.5, float(x), 1.0, float(z),
                                           0.0), calib, cfg, index)[0]) > 0
               for x, z in spots) > 10


@pytest.mark.parametrize("native", [True, False])
def test_crop_boxes_equal_crop_box(native, monkeypatch):
    """A frame's boxes cropped together (the one-pass pre-filter, or its fallback) give each
    box's crop_box, bit for bit: a (N, 4) scan, overlapping boxes, boxes off the scan, one box."""
    from kittishape.formats.kitti import Calib

    if native and not xy_mod.native_within_xy():
        pytest.skip("the neighbour kernel is not built")
    monkeypatch.setattr(xy_mod, "_NATIVE", native)
    rng = np.random.default_rng(1)
    scan = np.concatenate([rng.uniform(-30, 30, (30000, 4)), rng.normal(0, 4, (6000, 4))]
                          ).astype(np.float32)
    calib = Calib(P2=np.eye(4)[:3], R_rect=np.eye(4), Tr_velo_cam=np.eye(4),
                  Tr_imu_velo=np.eye(4))
    cfg = CropConfig()
    rows = [TrackRow(0, i, "Car", 1.6, 1.8, 4.2, float(x), float(rng.uniform(0.5, 1.5)),
                     float(z), float(rng.uniform(-3, 3)))
            for i, (x, z) in enumerate([(0, 0), (1.0, 0.5), (50, 50), *rng.normal(0, 6, (20, 2))])]
    for some in (rows, rows[:1], []):
        got = crop_boxes(scan, some, calib, cfg)
        want = [crop_box(scan[:, :3], r, calib, cfg) for r in some]
        assert len(got) == len(want)
        for (g, go, gd), (w, wo, wd) in zip(got, want):
            assert np.array_equal(g, w) and np.array_equal(go, wo) and gd == wd
    assert sum(len(c[0]) > 20 for c in crop_boxes(scan, rows, calib, cfg)) > 10
