"""One test per kind of defect found by fuzzing and review (issue 9): readers, `complete`,
silent wrong results, `consistency`, run identity, batching, object types."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from click.testing import CliRunner
from kittishape.cli.main import cli

from kittishape.errors import UserError
from kittishape.formats.kitti import (
    read_ab3dmot,
    read_calib,
    read_label_02,
    read_oxts_poses,
    read_tracks,
)
from kittishape.formats.ply import read_pcd, read_ply, write_ply
from kittishape.model.io import save_weights
from kittishape.model.network import TemporalCompletionNet
from tests.conftest import car_label

CALIB = ("P2: 7.2e+02 0 6.1e+02 44.8 0 7.2e+02 1.7e+02 0.2 0 0 1 0.003\n"
         "R_rect 0.9999 0.0098 -0.0074 -0.0098 0.9999 -0.0043 0.0074 0.0042 0.9999\n"
         "Tr_velo_cam 0.0075 -0.9999 -0.0006 -0.0040 0.0148 0.0007 -0.9999 -0.0763 "
         "0.9999 0.0075 0.0148 -0.2718\n")


def run(*args):
    return CliRunner().invoke(cli, [str(a) for a in args])


def one_line(res, code: int) -> str:
    """The run exited with ``code`` and said why in one line on stderr, no traceback."""
    assert res.exit_code == code, res.output
    assert "Traceback" not in res.output
    assert res.exception is None or isinstance(res.exception, SystemExit)
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    return lines[0]


def base(root: Path, out: Path, *extra) -> list:
    return ["complete", "--seq", 3, "--root", root, "--tracks", "gt", "--method", "raw", "--out",
            out, "-q", *extra]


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


# --------------------------------------------------------------------------------- complete
def _calib(root: Path) -> Path:
    return root / "training" / "calib" / "0003.txt"


@pytest.mark.parametrize(("edit", "match"), [
    (lambda t: t.replace("Tr_velo_cam 0.0", "Tr_velo_cam 0.0 0.0 0.0 0.0 0.0 0.0 0.0 0.0 0.0 "
                         "0.0 0.0 0.0 #"), "not a rotation|values"),
    (lambda t: "\n".join(ln if not ln.startswith("Tr_velo_cam") else
                         "Tr_velo_cam " + " ".join(["0"] * 12) for ln in t.splitlines()),
     "not a rotation"),
    (lambda t: "\n".join(ln if not ln.startswith("Tr_velo_cam") else
                         "Tr_velo_cam " + " ".join(["nan"] * 12) for ln in t.splitlines()), "NaN"),
])
def test_singular_or_nan_calib_fails_the_sequence(tiny_root, tmp_path, edit, match):
    c = _calib(tiny_root)
    c.write_text(edit(c.read_text()))
    line = one_line(run(*base(tiny_root, tmp_path / "o")), 1)
    assert "sequence 0003 failed" in line
    import re

    assert re.search(match, line)


@pytest.mark.parametrize(("field", "value", "match"), [
    (10, "1e200", "dimensions"), (11, "0", "dimensions"), (12, "-4", "dimensions"),
    (17, "nan", "score"),
])
def test_bad_boxes_and_scores_fail_the_sequence(tiny_root, tmp_path, field, value, match):
    lines = [car_label(f, 7, 0.5, 15.0, score=5.0).split() for f in range(4)]
    lines[2][field] = value
    trk = tmp_path / "trk.txt"
    trk.write_text("\n".join(" ".join(p) for p in lines) + "\n")
    args = base(tiny_root, tmp_path / "o")
    args[args.index("gt")] = trk
    line = one_line(run(*args), 1)
    assert match in line and "trk.txt:3" in line


def test_out_or_sequence_folder_is_a_file(tiny_root, tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    assert "is a file" in one_line(run(*base(tiny_root, f)), 2)
    (tmp_path / "o").mkdir()
    (tmp_path / "o" / "0003").write_text("x")
    assert "is a file" in one_line(run(*base(tiny_root, tmp_path / "o")), 2)


def test_corrupt_config_json_is_one_line(tiny_root, tmp_path):
    out = tmp_path / "o"
    assert run(*base(tiny_root, out)).exit_code == 0
    (out / "0003" / "config.json").write_bytes(b'{"identity": {"seq": 3, "ro')
    line = one_line(run(*base(tiny_root, out)), 2)
    assert "config.json is unreadable" in line and "--overwrite" in line
    assert run(*base(tiny_root, out, "--overwrite")).exit_code == 0


def test_corrupt_track_json_is_redone(tiny_root, tmp_path):
    out = tmp_path / "o"
    assert run(*base(tiny_root, out)).exit_code == 0
    before = {p: p.read_bytes() for p in sorted((out / "0003").rglob("*")) if p.is_file()
              and p.name != "run.json"}
    (out / "0003" / "0007" / "track.json").write_bytes(b'[{"frame": 0, "sta')
    (out / "0003" / "0008" / "000002.ply").unlink()
    res = run(*base(tiny_root, out))
    assert res.exit_code == 0
    warn = [ln for ln in res.stderr.splitlines() if "completed again" in ln]
    assert len(warn) == 2 and "unreadable" in warn[0] and "missing PLY" in warn[1]
    after = {p: p.read_bytes() for p in before}
    assert after == before


def test_read_only_output_folder_is_one_line(tiny_root, tmp_path, monkeypatch):
    import kittishape.formats.atomic as atomic

    def denied(*a, **k):  # what a read-only folder does (the tests may run as root)
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(atomic, "_create_temp", denied)
    line = one_line(run(*base(tiny_root, tmp_path / "o")), 2)
    assert "cannot write" in line and "config.json" in line and "Permission denied" in line


def test_write_error_mid_run_fails_the_sequence_and_keeps_the_tables(tiny_root, tmp_path,
                                                                     monkeypatch):
    import kittishape.run.records as pipeline

    lab = tiny_root / "training" / "label_02" / "0003.txt"
    lab.write_text("".join(ln for ln in lab.read_text().splitlines(keepends=True)
                           if not ln.startswith("3 7 ")))  # track 7 ends at frame 2
    real = pipeline.write_ply

    def flaky(path, *a, **k):
        if Path(path).parent.name == "0008" and Path(path).name.startswith("000003"):
            raise UserError(f"cannot write {path} (No space left on device)")
        return real(path, *a, **k)

    monkeypatch.setattr(pipeline, "write_ply", flaky)
    out = tmp_path / "o"
    line = one_line(run(*base(tiny_root, out)), 1)
    assert "No space left" in line
    frames = pd.read_csv(out / "0003" / "frames.csv")  # a user error mid-run: tables written
    assert set(frames.track_id) == {7}  # the tracklet that finished
    assert not json.loads((out / "0003" / "run.json").read_text())["complete"]
    monkeypatch.setattr(pipeline, "write_ply", real)
    assert run(*base(tiny_root, out)).exit_code == 0  # the rerun resumes
    assert set(pd.read_csv(out / "0003" / "frames.csv").track_id) == {7, 8}


# --------------------------------------------------------------------------------- consistency
@pytest.fixture
def finished(tiny_root, tmp_path) -> Path:
    out = tmp_path / "o"
    assert run(*base(tiny_root, out)).exit_code == 0
    return out / "0003"


def _cons(run_dir: Path):
    return run("consistency", run_dir)


@pytest.mark.parametrize("damage", ["empty", "truncated_row", "half", "header_only",
                                    "garbage", "no_columns"])
def test_consistency_damaged_frames_csv(finished, damage):
    p = finished / "frames.csv"
    text = p.read_text()
    good = (finished / "consistency.csv").read_bytes()
    lines = text.splitlines(keepends=True)
    p.write_bytes({
        "empty": b"",
        "truncated_row": "".join(lines[:-1]).encode() + lines[-1][:40].encode(),
        "half": text[: len(text) // 2].encode(),
        "header_only": lines[0].encode(),
        "garbage": b"\xff\xfe\x00garbage",
        "no_columns": b"a,b\n1,2\n",
    }[damage])
    line = one_line(_cons(finished), 2)
    assert "frames.csv" in line
    assert (finished / "consistency.csv").read_bytes() == good  # never overwritten with 0 pairs


@pytest.mark.parametrize("damage", ["truncated", "header_only", "zero", "nan", "missing"])
def test_consistency_damaged_ply(finished, damage):
    p = finished / "0007" / "000001.ply"
    raw = p.read_bytes()
    head = raw[: raw.index(b"end_header\n") + 11]
    if damage == "truncated":
        p.write_bytes(raw[:-5])
    elif damage == "header_only":
        p.write_bytes(head)
    elif damage == "zero":
        write_ply(p, np.zeros((0, 3)))
    elif damage == "nan":
        write_ply(p, np.full((2048, 3), np.nan))
    else:
        p.unlink()
    line = one_line(_cons(finished), 2)
    assert "000001.ply" in line


def test_consistency_with_a_corrupt_config_json(finished):
    (finished / "config.json").write_bytes(b"{not json")
    res = _cons(finished)
    assert res.exit_code == 0 and "0003" in res.stdout  # the folder name stands in


# ------------------------------------------------------------------------------- run identity
@pytest.fixture(scope="module")
def two_nets(tmp_path_factory) -> tuple[Path, Path, Path]:
    from tests.test_temporal_pipeline import SMALL

    d = tmp_path_factory.mktemp("nets")
    paths = []
    for seed, cfg in ((0, SMALL), (1, SMALL), (0, _replace(SMALL, n_points=1024))):
        torch.manual_seed(seed)
        p = d / f"net{seed}_{cfg.n_points}.safetensors"
        save_weights(TemporalCompletionNet(cfg), p, {"stage": 0})
        paths.append(p)
    return tuple(paths)


def _replace(cfg, **kw):
    from dataclasses import replace

    return replace(cfg, **kw)


def test_config_records_what_ran_and_guards_reruns(tiny_root, tmp_path, two_nets, monkeypatch):
    from kittishape.run.config import file_sha256

    a, b, small_input = two_nets
    out = tmp_path / "o"
    args = ["complete", "--seq", 3, "--root", tiny_root, "--tracks", "gt", "--out", out, "-q",
            "--frames", "0:2"]
    monkeypatch.setenv("KITTISHAPE_WEIGHTS", str(a))  # the default weights come from here
    assert run(*args).exit_code == 0
    cfg = json.loads((out / "0003" / "config.json").read_text())
    assert cfg["identity"]["weights"] == file_sha256(a)
    assert cfg["identity"]["precision"] == "fp32" and cfg["identity"]["crop"]["n_points"] == 2048
    assert cfg["resolved"] == {"weights": str(a.absolute()), "weights_sha256": file_sha256(a),
                               "precision": "fp32", "n_points": 2048}
    monkeypatch.setenv("KITTISHAPE_WEIGHTS", str(b))  # other default weights: refused
    assert "weights" in one_line(run(*args), 2)
    assert "precision" in one_line(run(*args, "--weights", a, "--precision", "bf16"), 2)
    assert run(*args, "--weights", a).exit_code == 0  # the same weights, named: resumes
    # --points must match the network; left out, it is the network's
    line = one_line(run(*args, "--weights", a, "--points", 64, "--out", tmp_path / "p"), 2)
    assert "--points 64 does not match the network's 2048" in line
    assert run(*args, "--weights", small_input, "--out", tmp_path / "q").exit_code == 0
    cfg = json.loads((tmp_path / "q" / "0003" / "config.json").read_text())
    assert cfg["resolved"]["n_points"] == 1024


def test_batch_size_and_batch_mates_leave_network_outputs_alone(tiny_root, tmp_path, two_nets):
    """Batches run at a fixed row count: a tracklet's output is bit-exact whatever shares its
    batch (here: alone, after its batch-mate finished, vs together); another batch size moves
    outputs only by matmul rounding."""
    def complete(out, bs):
        res = run("complete", "--seq", 3, "--root", tiny_root, "--tracks", "gt", "--out", out,
                  "--weights", two_nets[0], "--batch-size", bs, "--frames", "0:2", "-q")
        assert res.exit_code == 0, res.output
        return {str(p.relative_to(out)): p for p in sorted(out.rglob("*.ply"))}

    together = complete(tmp_path / "bs8", 8)
    assert len(together) == 12  # 2 tracks x 2 frames x 3 files
    one = complete(tmp_path / "bs1", 1)
    lab = tiny_root / "training" / "label_02" / "0003.txt"
    lab.write_text("\n".join(ln for ln in lab.read_text().splitlines() if " 8 Car " not in ln))
    alone = complete(tmp_path / "only7", 8)  # track 7 without its batch-mate
    assert len(alone) == 6
    for k, p in alone.items():
        assert p.read_bytes() == together[k].read_bytes()
    from kittishape.formats.ply import read_ply

    for k, p in together.items():
        np.testing.assert_allclose(read_ply(one[k]), read_ply(p), atol=1e-5)


# ------------------------------------------------------------------------------- object types
def test_types_in_frames_csv_and_refined_tracks(tiny_root, tmp_path):
    lab = tiny_root / "training" / "label_02" / "0003.txt"
    lab.write_text(lab.read_text().replace(" 8 Car ", " 8 Van "))
    out = tmp_path / "o"
    assert run(*base(tiny_root, out, "--class", "Car", "--class", "Van")).exit_code == 0
    frames = pd.read_csv(out / "0003" / "frames.csv")
    assert dict(zip(frames.track_id, frames.type)) == {7: "Car", 8: "Van"}
    refined = [ln.split() for ln in (out / "0003" / "refined_tracks.txt").read_text().splitlines()]
    assert {(int(p[1]), p[2]) for p in refined} == {(7, "Car"), (8, "Van")}
    assert all(math.isfinite(float(p[-1])) for p in refined)
