"""Property-based tests of every reader: random bytes and mutated real lines give either a parsed
result or the project's one-line :class:`UserError`, never another exception.

Real lines come from ../shared/data where present (else from the synthetic samples below). The
``kittishape`` hypothesis profile (tests/conftest.py) is derandomised, so CI runs the same cases
every time; ``HYPOTHESIS_PROFILE=fuzz`` runs many more.
"""

from __future__ import annotations

import math
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from kittishape.errors import UserError
from kittishape.formats.kitti import (
    read_ab3dmot,
    read_calib,
    read_label_02,
    read_oxts_poses,
    read_tracks,
    read_velodyne,
)
from kittishape.formats.ply import read_pcd, read_ply, write_pcd, write_ply
from tests.helpers import AB3DMOT, SHARED, TRACKING

WORK = Path(tempfile.mkdtemp(prefix="kittishape-fuzz-"))  # one folder for every example


def _lines(path: Path, fallback: str, n: int = 6) -> list[str]:
    """The first ``n`` lines of a real file, or the fallback sample where it is absent."""
    try:
        return path.read_text().splitlines()[:n]
    except OSError:
        return fallback.splitlines()


CALIB_DEVKIT = _lines(TRACKING / "training" / "calib" / "0012.txt", """\
P2: 7.215377e+02 0 6.095593e+02 4.485728e+01 0 7.215377e+02 1.728540e+02 2.163791e-01 0 0 1 0.0027
R_rect 0.9999239 0.00983776 -0.007445048 -0.009869795 0.9999421 -0.004278459 0.007402527 \
0.004351614 0.9999631
Tr_velo_cam 0.007533745 -0.9999714 -0.000616602 -0.004069766 0.01480249 0.0007280733 \
-0.9998902 -0.07631618 0.9998621 0.007523790 0.01480755 -0.2717806
Tr_imu_velo 0.9999976 0.0007553071 -0.002035826 -0.8086759 -0.0007854027 0.9998898 \
-0.01482298 0.3195559 0.002024406 0.01482454 0.9998881 -0.7997231""", n=7)
CALIB_OBJECT = _lines(TRACKING / "training" / "calib_ab3dmot_keys" / "0012.txt",
                      "\n".join(ln.replace("R_rect", "R0_rect:").replace(
                          "Tr_velo_cam", "Tr_velo_to_cam:").replace("Tr_imu_velo",
                                                                    "Tr_imu_to_velo:")
                          for ln in CALIB_DEVKIT), n=7)
LABEL = _lines(TRACKING / "training" / "label_02" / "0012.txt", """\
0 0 Cyclist 0 0 -1.9 692.6 168.5 716.2 214.6 1.7 0.5 1.8 1.7 1.5 30.0 -1.8
0 1 Car 0 0 -1.6 675.4 169.7 702.6 191.9 1.5 1.6 4.3 1.9 1.6 31.0 -1.5
0 -1 DontCare -1 -1 -10 1000.7 150.8 1030.3 178.7 -1 -1 -1 -1000 -1000 -1000 -10""")
DATA0 = _lines(AB3DMOT / "data_0" / "0012.txt", """\
0 1953 Car 0 0 -1.6 675.4 169.7 702.6 191.9 1.5 1.6 4.3 1.9 1.6 30.8 -1.5 12.7438
1 1953 Car 0 0 -1.6 675.4 169.7 702.6 191.9 1.5 1.6 4.3 1.9 1.6 31.0 -1.5 11.2""")
TRK = _lines(AB3DMOT / "trk_withid_0" / "0012" / "000000.txt", """\
Car -1 -1 1.632100 678.753700 184.587100 701.324000 204.817000 1.469500 1.535800 3.806800 \
6.296900 2.425300 56.743800 1.742600 -0.329100 1957""")
OXTS = ["49.011212804408 8.4228850417969 112.83492279053 0.022447 1e-05 -1.2219096732051 "
        + " ".join(["0.1"] * 24)] * 3

TOKENS = st.sampled_from(["nan", "NaN", "inf", "-inf", "1e200", "-1e308", "1e400", "-1", "0",
                          "-0", "+5", "1_0", "0x10", "1e3", "x", "", "Car", "DontCare", "9" * 40,
                          "1.5.2", "\u00b2", "\u0663", "R_rect", "P2:", "Tr_velo_cam", ":"])


@st.composite
def mutated(draw, lines: list[str]) -> bytes:
    """Real lines with token / line / byte mutations."""
    rows = [ln.split() for ln in lines]
    for _ in range(draw(st.integers(1, 6))):
        kind = draw(st.sampled_from(["replace", "delete", "insert", "drop_line", "dup_line",
                                     "truncate", "swap"]))
        if not rows:
            break
        i = draw(st.integers(0, len(rows) - 1))
        row = rows[i]
        j = draw(st.integers(0, max(len(row) - 1, 0)))
        if kind == "replace" and row:
            row[j] = draw(TOKENS | st.text(max_size=8))
        elif kind == "delete" and row:
            del row[j]
        elif kind == "insert":
            row.insert(j, draw(TOKENS))
        elif kind == "drop_line":
            del rows[i]
        elif kind == "dup_line":
            rows.insert(i, list(row))
        elif kind == "truncate" and row:
            row[j] = row[j][: draw(st.integers(0, len(row[j])))]
        elif kind == "swap" and len(row) > 1:
            k = draw(st.integers(0, len(row) - 1))
            row[j], row[k] = row[k], row[j]
    data = "\n".join(" ".join(r) for r in rows).encode("utf-8", "surrogatepass")
    if draw(st.booleans()):  # a few raw bytes somewhere (non-UTF-8, NUL, CR)
        at = draw(st.integers(0, len(data)))
        data = data[:at] + draw(st.binary(min_size=1, max_size=4)) + data[at:]
    return data


def _check(reader, data: bytes, name: str = "0012.txt", folder: str | None = None):
    """``reader(path)`` parses or raises a one-line UserError; nothing else."""
    d = WORK / (folder or "f")
    d.mkdir(parents=True, exist_ok=True)
    p = d / name
    p.write_bytes(data)
    try:
        reader(p)
    except UserError as e:
        msg = str(e)
        assert msg and "\n" not in msg, repr(msg)


# ------------------------------------------------------------------------------- velodyne
@given(st.binary(max_size=400))
def test_fuzz_velodyne_bytes(data):
    _check(read_velodyne, data, "000000.bin")


@given(st.lists(st.floats(width=32) | st.sampled_from([np.nan, np.inf, 1e30]), max_size=60),
       st.integers(0, 3))
def test_fuzz_velodyne_floats(values, cut):
    data = np.asarray(values, "<f4").tobytes()
    _check(read_velodyne, data[: len(data) - cut], "000000.bin")


# ---------------------------------------------------------------------------------- calib
@given(st.binary(max_size=400))
def test_fuzz_calib_bytes(data):
    _check(read_calib, data)


@given(st.sampled_from([CALIB_DEVKIT, CALIB_OBJECT]).flatmap(mutated))
def test_fuzz_calib_mutations(data):
    _check(read_calib, data)


# ------------------------------------------------------------------------ track files
@given(st.binary(max_size=400))
def test_fuzz_label_02_bytes(data):
    _check(read_label_02, data)


@given(mutated(LABEL))
def test_fuzz_label_02_mutations(data):
    _check(read_label_02, data)


@given(st.binary(max_size=400))
def test_fuzz_data_0_bytes(data):
    _check(lambda p: read_tracks(p, 12), data)


@given(mutated(DATA0))
def test_fuzz_data_0_mutations(data):
    _check(lambda p: read_tracks(p, 12), data)


@given(st.binary(max_size=400), st.sampled_from(["000000.txt", "000001 copy.txt", "1e3.txt",
                                                  "7.txt", "0000000000001.txt"]))
def test_fuzz_trk_withid_bytes(data, name):
    _check(lambda p: read_ab3dmot(p.parent), data, name, folder=f"trk/{name}")


@given(mutated(TRK))
def test_fuzz_trk_withid_mutations(data):
    _check(lambda p: read_ab3dmot(p.parent), data, "000003.txt", folder="trk_m")


@given(st.binary(max_size=600))
def test_fuzz_oxts_bytes(data):
    _check(read_oxts_poses, data)


@given(mutated(OXTS))
def test_fuzz_oxts_mutations(data):
    _check(read_oxts_poses, data)


# ------------------------------------------------------------------------------ PLY / PCD
def _sample(writer, name: str, ascii_ply: bool = False) -> bytes:
    p = WORK / "samples" / name
    p.parent.mkdir(parents=True, exist_ok=True)
    pts = np.random.default_rng(0).normal(size=(6, 3))
    if ascii_ply:
        body = "\n".join(" ".join(f"{v:.4f}" for v in r) for r in pts)
        p.write_text("ply\nformat ascii 1.0\ncomment x\nelement vertex 6\nproperty float x\n"
                     "property float y\nproperty float z\nelement face 0\n"
                     "property list uchar int vertex_indices\nend_header\n" + body + "\n")
    else:
        writer(p, pts)
    return p.read_bytes()


PLY_BIN = _sample(write_ply, "a.ply")
PLY_ASCII = _sample(None, "b.ply", ascii_ply=True)


def _pcd_samples() -> tuple[bytes, bytes]:
    """The head of PCN's real car.pcd (12 points) where present, and a binary PCD."""
    real = SHARED / "pcn_demo" / "car.pcd"
    if real.is_file():
        lines = real.read_bytes().split(b"\n")
        k = next(i for i, ln in enumerate(lines) if ln.startswith(b"DATA")) + 1
        head = [ln if not ln.startswith((b"WIDTH", b"POINTS")) else
                ln.split(b" ")[0] + b" 12" for ln in lines[:k]]
        text = b"\n".join(head + lines[k:k + 12]) + b"\n"
    else:
        text = _sample(write_pcd, "c.pcd")
    head = [ln.split(b" ")[0] + b" 5" if ln.startswith((b"WIDTH", b"POINTS")) else ln
            for ln in text[: text.index(b"DATA")].split(b"\n")]  # whatever the text's count
    pts = np.random.default_rng(1).normal(size=(5, 3)).astype("<f4")
    return text, b"\n".join(head) + b"DATA binary\n" + pts.tobytes()


PCD_ASCII, PCD_BINARY = _pcd_samples()


@st.composite
def mutated_blob(draw, blobs: list[bytes]) -> bytes:
    """A valid file with its header lines edited (tokens replaced or dropped, lines dropped)
    and its bytes flipped, cut or spliced."""
    blob = draw(st.sampled_from(blobs))
    split = blob.find(b"end_header\n") + 11 if b"end_header" in blob else blob.find(b"DATA")
    split = blob.find(b"\n", split) + 1 if blob.startswith(b"#") or b"DATA" in blob[:split + 5] \
        else split
    head = blob[:split].decode("ascii", "replace").split("\n")
    lines = [ln.split(" ") for ln in head]
    for _ in range(draw(st.integers(0, 4))):
        i = draw(st.integers(0, len(lines) - 1))
        edit = draw(st.sampled_from(["replace", "replace", "drop_token", "drop_line"]))
        if edit == "drop_line" and len(lines) > 1:  # a header keyword missing (POINTS, ...)
            del lines[i]
        elif edit == "drop_token" and len(lines[i]) > 1:  # a keyword without its value(s)
            del lines[i][draw(st.integers(1, len(lines[i]) - 1))]
        elif lines[i]:
            j = draw(st.integers(0, len(lines[i]) - 1))
            lines[i][j] = draw(TOKENS | st.sampled_from(
                ["vertex", "face", "property", "list", "uchar", "double", "float", "x", "y", "z",
                 "-5", "99999999999", "binary", "binary_big_endian", "ascii", "element", "DATA",
                 "POINTS", "FIELDS", "SIZE", "TYPE", "COUNT", "F", "U", "I", "8", "2"]))
    data = "\n".join(" ".join(ln) for ln in lines).encode("utf-8", "surrogatepass") + blob[split:]
    for _ in range(draw(st.integers(0, 3))):
        kind = draw(st.sampled_from(["flip", "cut", "splice"]))
        at = draw(st.integers(0, max(len(data) - 1, 0)))
        if kind == "flip" and data:
            data = data[:at] + bytes([data[at] ^ draw(st.integers(1, 255))]) + data[at + 1:]
        elif kind == "cut":
            data = data[:at]
        else:
            data = data[:at] + draw(st.binary(max_size=8)) + data[at:]
    return data


@given(st.binary(max_size=400))
def test_fuzz_ply_bytes(data):
    _check(read_ply, b"ply\n" + data if data[:1] == b"\0" else data, "a.ply")


@given(mutated_blob([PLY_BIN, PLY_ASCII]))
def test_fuzz_ply_mutations(data):
    _check(read_ply, data, "a.ply")


@given(st.binary(max_size=400))
def test_fuzz_pcd_bytes(data):
    _check(read_pcd, data, "a.pcd")


@given(mutated_blob([PCD_ASCII, PCD_BINARY]))
def test_fuzz_pcd_mutations(data):
    _check(read_pcd, data, "a.pcd")


def test_fuzz_samples_are_valid():
    """The unmutated samples parse (so the mutations start from real, readable files)."""
    for reader, blob, name in ((read_ply, PLY_BIN, "a.ply"), (read_ply, PLY_ASCII, "b.ply"),
                               (read_pcd, PCD_ASCII, "c.pcd"), (read_pcd, PCD_BINARY, "d.pcd")):
        p = WORK / "valid" / name
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(blob)
        assert len(reader(p)) > 0
    p = WORK / "valid" / "0012.txt"
    calibs = []
    for lines in (CALIB_DEVKIT, CALIB_OBJECT):  # both key styles: the same calib
        p.write_text("\n".join(lines) + "\n")
        calibs.append(read_calib(p))
    assert np.array_equal(calibs[0].velo_to_rect, calibs[1].velo_to_rect)
    assert calibs[0].P2.shape == (3, 4) and np.isfinite(calibs[0].velo_to_rect).all()
    for reader, lines in ((read_label_02, LABEL), (lambda p: read_tracks(p, 12), DATA0)):
        p.write_text("\n".join(lines) + "\n")
        rows = reader(p)  # one row per line, its type and frame as written
        assert [(r.frame, r.type) for r in rows] == [(int(ln.split()[0]), ln.split()[2])
                                                     for ln in lines]
        assert all(math.isfinite(r.l) for r in rows)
    p.write_text("\n".join(OXTS) + "\n")
    assert read_oxts_poses(p).shape == (len(OXTS), 4, 4)
    d = WORK / "valid" / "trk"
    d.mkdir(exist_ok=True)
    (d / "000000.txt").write_text("\n".join(TRK) + "\n")
    assert [r.track_id for r in read_ab3dmot(d)] == [int(ln.split()[-1]) for ln in TRK]


@pytest.fixture(autouse=True, scope="module")
def _clean_work():
    yield
    import shutil

    shutil.rmtree(WORK, ignore_errors=True)
