"""KITTI readers on real files and on broken ones; the results tables' CSV writer."""

from __future__ import annotations

import math
import random

import numpy as np
import pandas as pd
import pytest

from kittishape.errors import UserError
from kittishape.formats.kitti import (
    read_ab3dmot,
    read_calib,
    read_label_02,
    read_tracks,
    read_velodyne,
)
from kittishape.formats.table import read_rows, to_csv
from tests.helpers import AB3DMOT, TRACKING, need


def test_both_calib_styles_give_the_same_transform():
    devkit = read_calib(need(TRACKING / "training" / "calib" / "0012.txt"))
    obj = read_calib(need(TRACKING / "training" / "calib_ab3dmot_keys" / "0012.txt"))
    np.testing.assert_array_equal(devkit.velo_to_rect, obj.velo_to_rect)
    np.testing.assert_array_equal(devkit.Tr_imu_velo, obj.Tr_imu_velo)
    # the composition maps velodyne forward (x) to camera forward (z), nearly exactly
    fwd = devkit.velo_to_rect[:3, :3] @ [1, 0, 0]
    assert fwd[2] > 0.999
    np.testing.assert_allclose(devkit.rect_to_velo @ devkit.velo_to_rect, np.eye(4), atol=1e-12)


def test_real_velodyne_scan_shape():
    scan = read_velodyne(need(TRACKING / "training" / "velodyne" / "0012" / "000000.bin"))
    assert scan.shape[1] == 4 and 100_000 < len(scan) < 130_000
    assert np.linalg.norm(scan[:, :3], axis=1).max() <= 81.0


def test_velodyne_size_not_multiple_of_16(tmp_path):
    p = tmp_path / "000000.bin"
    p.write_bytes(b"\0" * 20)
    with pytest.raises(UserError, match="not a multiple of 16"):
        read_velodyne(p)


def test_velodyne_values_checked_on_the_coordinates_only(tmp_path):
    """A scan is read bit for bit and writable; a NaN or far coordinate makes it corrupt (with
    the count), a NaN or huge reflectance does not; empty and missing files are refused."""
    rng = np.random.default_rng(0)
    scan = rng.uniform(-50, 50, (1000, 4)).astype(np.float32)
    p = tmp_path / "000000.bin"
    p.write_bytes(scan.tobytes())
    got = read_velodyne(p)
    assert got.dtype == np.float32 and got.flags.writeable and np.array_equal(got, scan)
    odd = scan.copy()
    odd[3, 3], odd[7, 3] = np.nan, 1e30
    p.write_bytes(odd.tobytes())
    assert np.array_equal(read_velodyne(p), odd, equal_nan=True)
    for bad in (np.nan, np.inf, -2e4):
        odd = scan.copy()
        odd[[5, 9], 1] = bad
        p.write_bytes(odd.tobytes())
        with pytest.raises(UserError, match="2 of 1000 points"):
            read_velodyne(p)
    p.write_bytes(b"")
    with pytest.raises(UserError, match="empty"):
        read_velodyne(p)
    with pytest.raises(UserError, match="not found"):
        read_velodyne(tmp_path / "000001.bin")


def test_label_02_and_ab3dmot_formats():
    gt = read_label_02(need(TRACKING / "training" / "label_02" / "0012.txt"))
    cars = [r for r in gt if r.type == "Car" and r.track_id == 1]
    assert cars[0].frame == 0 and math.isinf(cars[0].score)
    assert cars[0].l == pytest.approx(4.311152)
    trk = read_ab3dmot(need(AB3DMOT / "data_0"), seq=12)
    assert {r.track_id for r in trk} >= {1953, 1954, 1966}
    r0 = next(r for r in trk if r.track_id == 1953 and r.frame == 0)
    assert r0.score == pytest.approx(12.7438) and r0.z == pytest.approx(30.8234)


def test_trk_withid_folder_matches_data_0():
    per_frame = read_ab3dmot(need(AB3DMOT / "trk_withid_0"), seq=12)
    data0 = read_tracks(AB3DMOT / "data_0" / "0012.txt", 12)
    key = {(r.frame, r.track_id): r for r in data0}
    assert len(per_frame) > 50
    for r in per_frame:
        d = key[(r.frame, r.track_id)]
        assert (r.x, r.y, r.z, r.ry, r.score) == pytest.approx((d.x, d.y, d.z, d.ry, d.score))


@pytest.mark.parametrize(("text", "match"), [
    ("0 1 Car 0 0 0 1 1 2 2 1.5 1.6 4 1 1 10\n", "unknown track format"),
    ("0 1 Car 0 0 0 1 1 2 2 1.5 1.6 4 1 1 10 0.1 5\n0 2 Car 0 0\n", "5 columns, expected 18"),
    ("0 1 Car 0 0 0 1 1 2 2 1.5 nan 4 1 1 10 0.1 5\n", "NaN"),
    ("0 1 Car 0 0 0 1 1 2 2 1.5 x 4 1 1 10 0.1\n", "non-numeric"),
])
def test_bad_track_files(tmp_path, text, match):
    p = tmp_path / "0001.txt"
    p.write_text(text)
    with pytest.raises(UserError, match=match):
        read_tracks(p, 1)


def test_calib_missing_key(tmp_path):
    p = tmp_path / "0000.txt"
    p.write_text("P2: 1 0 0 0 0 1 0 0 0 0 1 0\nR_rect 1 0 0 0 1 0 0 0 1\n")
    with pytest.raises(UserError, match="Tr_velo_cam"):
        read_calib(p)


# ------------------------------------------------------------------------ results tables (CSV)
_TRICKY = [0, 1, -3, 10**12, 1.5, -0.0, 0.1, 1e-7, 1e20, float("nan"), float("inf"),
           -float("inf"), None, "", "a,b", 'q"x', "x\ny", " lead", True, False, np.float64(2.5),
           np.int64(7), np.float32(0.3)]


@pytest.mark.parametrize("fmt", ["%.6g", "%.9g"])
def test_table_csv_is_what_pandas_writes(fmt):
    """Random rows of awkward values (ints and floats mixed with missing ones, NaN, inf, -0,
    strings needing quotes, booleans, numpy scalars, absent keys): the same bytes as
    ``DataFrame(rows, columns).to_csv(index=False, float_format=fmt)``."""
    rng = random.Random(0)
    for _ in range(400):
        cols = [f"c{i}" for i in range(rng.randint(1, 4))]
        kinds = [rng.sample(_TRICKY, rng.randint(1, 4)) for _ in cols]
        rows = [{c: rng.choice(k) for c, k in zip(cols, kinds) if rng.random() < 0.9}
                for _ in range(rng.randint(0, 5))]
        want = pd.DataFrame(rows, columns=cols).to_csv(index=False, float_format=fmt)
        assert to_csv(rows, cols, fmt) == want, rows


def test_table_rows_read_back(tmp_path):
    p = tmp_path / "t.csv"
    p.write_text(to_csv([{"a": 1, "b": "x,y", "c": float("nan")}, {"a": 2, "b": 'q"t'}],
                        ["a", "b", "c"], "%.6g"))
    head, rows = read_rows(p)
    assert head == ["a", "b", "c"]
    assert rows == [{"a": "1", "b": "x,y", "c": ""}, {"a": "2", "b": 'q"t', "c": ""}]
    short = tmp_path / "short.csv"  # a short row is padded (pandas: NaN)
    short.write_text("a,b\n1\n")
    assert read_rows(short) == (["a", "b"], [{"a": "1", "b": ""}])
    for name, data in (("long.csv", b"a,b\n1,2,3\n"), ("empty.csv", b""),
                       ("latin.csv", b"a\n\xff\n")):
        (tmp_path / name).write_bytes(data)
        assert read_rows(tmp_path / name) is None, name
    assert read_rows(tmp_path / "absent.csv") is None
