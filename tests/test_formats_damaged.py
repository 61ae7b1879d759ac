"""Damaged and hostile input files: each reader fails with one clear UserError (found by
fuzzing and review; tests/test_fuzz.py draws the cases at random)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from kittishape.errors import UserError
from kittishape.formats.kitti import (
    read_ab3dmot,
    read_calib,
    read_label_02,
    read_oxts_poses,
    read_tracks,
)
from kittishape.formats.ply import read_pcd, read_ply, write_ply
from tests.helpers import CALIB, car_label


# ------------------------------------------------------------------------------------ readers
@pytest.mark.parametrize("reader", [read_calib, read_label_02, lambda p: read_tracks(p, 0),
                                    read_oxts_poses, lambda p: read_ab3dmot(p.parent)])
def test_non_utf8_text_is_a_user_error(tmp_path, reader):
    p = tmp_path / "000000.txt"
    p.write_bytes(b"0 1 Car 0 0 0 \xff\xfe 1 2 2 1.5 1.6 4 1 1 10 0.1 5\n")
    with pytest.raises(UserError, match="not a text"):
        reader(p)


@pytest.mark.parametrize(("line", "match"), [
    ("P2: 1 2 3\n", "P2 has 3 values"),
    ("Tr_imu_velo 1 0 0\n", "Tr_imu_velo has 3 values"),
    ("R_rect nan 0 0 0 1 0 0 0 1\n", "NaN"),
])
def test_calib_value_counts_and_nan(tmp_path, line, match):
    p = tmp_path / "0000.txt"
    lines = CALIB.splitlines(keepends=True)
    key = line.split()[0].rstrip(":")
    p.write_text("".join(ln for ln in lines if ln.split()[0].rstrip(":") != key) + line)
    with pytest.raises(UserError, match=match):
        read_calib(p)


def test_frame_files_that_are_not_plain_integers_are_ignored(tmp_path):
    d = tmp_path / "trk" / "0001"
    d.mkdir(parents=True)
    row = "Car -1 -1 0 1 1 2 2 1.5 1.6 4.0 1 1.6 10 0.1 5.0 7\n"
    for name in ("000001.txt", "000001 copy.txt", "1e3.txt", "00x2.txt"):
        (d / name).write_text(row)
    rows = read_ab3dmot(tmp_path / "trk", seq=1)
    assert [(r.frame, r.track_id) for r in rows] == [(1, 7)]


def test_scan_names_that_are_not_plain_integers_are_ignored(tiny_root):
    from kittishape.datasets.kitti_tracking import KittiTrackingSequence

    v = tiny_root / "training" / "velodyne" / "0003"
    for name in ("000001 copy.bin", "1e3.bin", "000002.bin.bak"):
        (v / name).write_bytes(b"\0" * 16)
    assert KittiTrackingSequence(tiny_root, "training", 3).scan_frames == [0, 1, 2, 3]


@pytest.mark.parametrize(("field", "value", "match"), [
    (1, "inf", "not an integer"), (1, "nan", "not an integer"), (1, "7.5", "not an integer"),
    (1, "-3", "track id -3"), (0, "1e30", "not an integer|frame"),
    (17, "nan", "score"), (17, "inf", "score"),
    (10, "0", "dimensions"), (11, "-1.6", "dimensions"), (12, "1e200", "dimensions"),
    (13, "1e300", "location"), (16, "1e30", "rotation"),
])
def test_bad_track_values(tmp_path, field, value, match):
    parts = car_label(0, 7, 0.5, 15.0, score=5.0).split()
    parts[field] = value
    p = tmp_path / "0001.txt"
    p.write_text(" ".join(parts) + "\n")
    with pytest.raises(UserError, match=match):
        read_tracks(p, 1)


def test_trk_withid_inf_id(tmp_path):
    d = tmp_path / "0001"
    d.mkdir()
    (d / "000000.txt").write_text("Car -1 -1 0 1 1 2 2 1.5 1.6 4.0 1 1.6 10 0.1 5.0 inf\n")
    with pytest.raises(UserError, match="not an integer"):
        read_ab3dmot(d)


@pytest.mark.parametrize(("col", "value", "match"), [
    (0, "91.0", "latitude"), (0, "-90", "latitude"), (1, "400", "longitude"),
    (3, "abc", "non-numeric"), (5, "nan", "NaN"), (2, "1e300", "altitude"),
])
def test_oxts_out_of_range_and_non_numeric(tmp_path, col, value, match):
    row = ["49.0", "8.4", "110.0", "0.01", "0.02", "1.0"] + ["0"] * 24
    bad = list(row)
    bad[col] = value
    p = tmp_path / "0000.txt"
    p.write_text(" ".join(row) + "\n" + " ".join(bad) + "\n")
    with pytest.raises(UserError, match=match):
        read_oxts_poses(p)


@pytest.mark.parametrize(("blob", "match"), [
    (b"ply\nformat binary_little_endian 1.0\nelement vertex 5\nproperty float x\nproperty "
     b"float y\nproperty float z\nend_header\n" + b"\0" * 12, "truncated"),
    (b"ply\nformat binary_little_endian 1.0\nelement vertex -1\nproperty float x\n"
     b"end_header\n", "out of range"),
    (b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
     b"property float z\nend_header\n1 2 3\n4 5\n", "truncated"),
    (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
     b"property float z\nend_header\n1 2 q\n", "non-numeric"),
    (b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\n"
     b"property float y\nend_header\n" + b"\0" * 8, "x, y and z"),
    (b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty quad x\nend_header\n",
     "malformed"),
    (b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\n",
     "not a PLY"),
    (b"ply\nformat \xff 1.0\nend_header\n", "non-ASCII"),
    (b"ply\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\n"
     b"end_header\n", "format"),
])
def test_ply_header_and_body_mutations(tmp_path, blob, match):
    p = tmp_path / "a.ply"
    p.write_bytes(blob)
    with pytest.raises(UserError, match=match):
        read_ply(p)


def test_ply_zero_vertices_and_round_trip(tmp_path):
    write_ply(tmp_path / "e.ply", np.zeros((0, 3)))
    assert read_ply(tmp_path / "e.ply").shape == (0, 3)
    pts = np.random.default_rng(0).normal(size=(10, 3)).astype(np.float32)
    write_ply(tmp_path / "p.ply", pts)
    np.testing.assert_array_equal(read_ply(tmp_path / "p.ply"), pts)


PCD = (b"# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
       b"WIDTH 2\nHEIGHT 1\nPOINTS 2\nDATA ascii\n1 2 3\n4 5 6\n")


@pytest.mark.parametrize(("old", "new", "match"), [
    (b"POINTS 2", b"POINTS 3", "truncated"), (b"POINTS 2", b"POINTS -2", "out of range"),
    (b"POINTS 2", b"POINTS two", "not an integer"), (b"SIZE 4 4 4", b"SIZE 4 4", "differ"),
    (b"TYPE F F F", b"TYPE F F Q", "unsupported"), (b"FIELDS x y z", b"FIELDS x y w", "x y z"),
    (b"DATA ascii", b"DATA binary_compressed", "not supported"), (b"\nDATA ascii\n", b"\n", "DATA"),
    (b"4 5 6", b"4 5 \xff", "non-ASCII"), (b"4 5 6", b"4 5 e", "non-numeric"),
    (b"COUNT 1 1 1", b"COUNT 1 1 0", "COUNT"), (b"SIZE 4 4 4", b"SIZE 4 4 3", "unsupported"),
])
def test_pcd_header_and_body_mutations(tmp_path, old, new, match):
    assert read_pcd(_write(tmp_path, PCD)).tolist() == [[1, 2, 3], [4, 5, 6]]
    with pytest.raises(UserError, match=match):
        read_pcd(_write(tmp_path, PCD.replace(old, new)))


def _write(d: Path, blob: bytes) -> Path:
    p = d / "a.pcd"
    p.write_bytes(blob)
    return p


def test_binary_pcd_truncated(tmp_path):
    head = PCD.split(b"DATA")[0] + b"DATA binary\n"
    pts = np.arange(6, dtype="<f4")
    assert read_pcd(_write(tmp_path, head + pts.tobytes())).tolist() == [[0, 1, 2], [3, 4, 5]]
    with pytest.raises(UserError, match="truncated"):
        read_pcd(_write(tmp_path, head + pts.tobytes()[:-1]))
