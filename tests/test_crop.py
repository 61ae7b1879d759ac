"""Cropping and normalisation on real KITTI frames."""

from __future__ import annotations

import numpy as np

from kittishape.formats.kitti import read_calib, read_object_label, read_velodyne
from kittishape.tracking.frames import CropConfig, crop_box, normalise_frame, resample
from tests.conftest import OBJECT, need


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
