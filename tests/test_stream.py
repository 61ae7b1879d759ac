"""The streaming pipeline (issue 7 B): reading, cropping and writing on helper threads give the
serial run's outputs byte for byte; the tables from the figures kept on the records equal the
ones recomputed from the PLYs; the per-scan crop index finds the same points."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner
from kittishape.cli.main import cli

import kittishape.neighbours.xy as xy_mod
from kittishape.formats.kitti import TrackRow
from kittishape.metrics.consistency import consistency_table
from kittishape.metrics.fidelity import fidelity_table
from kittishape.run.pipeline import CompletionPipeline
from kittishape.tracking.frames import CropConfig, ScanIndex, crop_box, crop_boxes, normalise_frame
from tests.conftest import make_sequence


@pytest.fixture(scope="module")
def stream_root(tmp_path_factory) -> Path:
    """Sequence 0005: 4 cars ending at different frames (so tracklets finish mid-stream), 12
    frames, one scan corrupt and one missing."""
    from kittishape.formats.kitti import Calib

    tr = np.eye(4)
    tr[:3, :3] = [[0, -1, 0], [0, 0, -1], [1, 0, 0]]
    calib = Calib(P2=np.eye(4)[:3], R_rect=np.eye(4), Tr_velo_cam=tr, Tr_imu_velo=np.eye(4))
    root = make_sequence(tmp_path_factory.mktemp("stream") / "kitti", 5, 12, calib, cars=4,
                         stagger=2)
    velo = root / "training" / "velodyne" / "0005"
    (velo / "000004.bin").write_bytes(b"\0" * 17)  # truncated: a bad scan
    (velo / "000007.bin").unlink()  # no scan
    return root


@pytest.fixture(scope="module")
def weights(small_weights) -> Path:
    return small_weights


def _complete(root: Path, out: Path, method: str, weights: Path, *extra) -> dict[str, bytes]:
    args = ["complete", "--seq", "5", "--root", str(root), "--tracks", "gt", "--method", method,
            "--out", str(out), "-q", *extra]
    if method == "temporal":
        args += ["--weights", str(weights), "--batch-size", "3"]
    res = CliRunner().invoke(cli, args)
    assert res.exit_code == 0, res.output
    return {str(p.relative_to(out)): p.read_bytes() for p in sorted(out.rglob("*"))
            if p.is_file() and p.name != "run.json"}


@pytest.mark.parametrize("method,io_threads", [("raw", False), ("accumulate", False),
                                               ("accumulate", True), ("temporal", True)])
def test_overlapped_stream_equals_the_serial_one(stream_root, weights, tmp_path, method,
                                                 io_threads, monkeypatch):
    """Helper threads for the figures, and (``io_threads``) for reading and writing too: the
    serial run's files, byte for byte."""
    from dataclasses import replace

    from kittishape.methods import method_class

    cls = method_class(method)
    monkeypatch.setattr(cls, "capabilities", replace(cls.capabilities, io_threads=io_threads))
    monkeypatch.setattr(CompletionPipeline, "OVERLAP", True)
    overlapped = _complete(stream_root, tmp_path / "a", method, weights)
    monkeypatch.setattr(CompletionPipeline, "OVERLAP", False)
    serial = _complete(stream_root, tmp_path / "b", method, weights)
    assert overlapped.keys() == serial.keys()
    assert len([k for k in serial if k.endswith("track.json")]) == 4
    assert [k for k in serial if overlapped[k] != serial[k]] == []
    frames = (tmp_path / "a" / "0005" / "frames.csv").read_text()
    assert "bad_scan" in frames and "no_scan" in frames


def test_tables_from_the_records_equal_the_ones_from_the_plys(stream_root, weights, tmp_path):
    out = tmp_path / "o"
    _complete(stream_root, out, "temporal", weights)
    seq = out / "0005"
    records = {}
    for tj in seq.glob("*/track.json"):
        recs = json.loads(tj.read_text())
        assert all("cons" in r and "fid" in r for r in recs if r["status"] == "ok")
        records[recs[0]["tracklet"]] = recs
    for table, name in ((consistency_table, "consistency.csv"), (fidelity_table, "fidelity.csv")):
        from_plys = table(seq)
        from_plys = from_plys[0] if isinstance(from_plys, tuple) else from_plys
        # the same rows and values; figures near 0 (an output that holds the observed points)
        # are rounding noise, which the alignment's round trip through frames.csv moves
        written = pd.read_csv(seq / name, dtype={"tracklet": str})
        again = pd.read_csv(io.StringIO(from_plys.to_csv(index=False, float_format="%.6g")),
                            dtype={"tracklet": str})
        pd.testing.assert_frame_equal(again, written, check_exact=False, rtol=1e-5, atol=1e-9)
        assert len(from_plys) > 10
    # a record without the streamed figures (an older run's) falls back to its PLYs
    key = sorted(records)[0]
    for r in records[key]:
        r.pop("cons", None)
    mixed = consistency_table(seq, records=records)
    assert mixed.to_csv(index=False, float_format="%.6g") == (seq / "consistency.csv").read_text()
    # and a rerun over such a track.json (finished tracklets skipped, tables rebuilt) writes
    # the tables through that fallback, with the same bytes
    before = {n: (seq / n).read_bytes() for n in ("consistency.csv", "fidelity.csv",
                                                 "frames.csv", "refined_tracks.txt")}
    tj = next(p for p in seq.glob("*/track.json") if json.loads(p.read_text())[0]["tracklet"]
              == key)
    tj.write_text(json.dumps([{k: v for k, v in r.items() if k not in ("cons", "fid")}
                              for r in json.loads(tj.read_text())]))
    _complete(stream_root, out, "temporal", weights)
    assert {n: (seq / n).read_bytes() for n in before} == before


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
