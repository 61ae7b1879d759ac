"""The stream (kittishape.run.pipeline): reading, cropping and writing on helper threads give
the serial run's outputs byte for byte; the tables from the figures kept on the records equal
the ones recomputed from the PLYs."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner
from kittishape.cli.main import cli

from kittishape.metrics.consistency import consistency_table
from kittishape.metrics.fidelity import fidelity_table
from kittishape.run.pipeline import CompletionPipeline
from tests.helpers import make_sequence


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




