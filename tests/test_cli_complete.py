"""`kittishape complete` / `consistency` end to end, on real 0012 and on tiny sequences."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner
from kittishape.cli.main import cli

from kittishape.formats.kitti import read_calib, read_tracks
from kittishape.formats.ply import read_ply
from kittishape.geometry.boxes import object_to_velo
from tests.helpers import AB3DMOT, TRACKING, car_label, need


def run(*args: str):
    return CliRunner().invoke(cli, [str(a) for a in args], catch_exceptions=False)


@pytest.fixture(scope="module")
def real_run(tmp_path_factory) -> Path:
    need(TRACKING / "training" / "velodyne" / "0012")
    out = tmp_path_factory.mktemp("acc")
    res = run("complete", "--seq", 12, "--root", TRACKING, "--tracks", AB3DMOT / "data_0",
              "--method", "accumulate", "--out", out, "--quiet")
    assert res.exit_code == 0, res.output
    return out / "0012"


def test_real_0012_accumulate_outputs(real_run: Path):
    frames = pd.read_csv(real_run / "frames.csv", dtype={"tracklet": str})
    ok = frames[frames.status == "ok"]
    # the three confident AB3DMOT tracks (car 1, and car 3 split in two), over frames 0-29
    assert sorted(ok.track_id.unique()) == [1953, 1954, 1966]
    assert ok.frame.max() == 29 and (frames.status == "no_scan").sum() > 0
    assert set(frames[frames.status == "no_scan"].frame) == set(range(30, 78)) & set(frames.frame)
    for r in ok.itertuples():
        assert (real_run / r.ply).is_file() and (real_run / r.ply_velo).is_file()
    assert len(ok[ok.track_id == 1953]) == 30
    cons = pd.read_csv(real_run / "consistency.csv")
    assert list(cons.columns[:7]) == ["track_id", "tracklet", "group", "frame_a", "frame_b",
                                      "pair", "cd_x1e4"]
    assert set(cons.pair) == {"1-2", "2-3", "3-4", "4-5"}
    # 30 frames of 1953 -> 6 groups x 4 pairs
    assert (cons.track_id == 1953).sum() == 24 and (cons.cd_x1e4 > 0).all()
    cfg = json.loads((real_run / "config.json").read_text())
    assert cfg["identity"]["method"] == "accumulate"


def test_normalised_velodyne_round_trip(real_run: Path):
    calib = read_calib(TRACKING / "training" / "calib" / "0012.txt")
    rows = {(r.track_id, r.frame): r for r in read_tracks(AB3DMOT / "data_0", 12)}
    for tid, frame in [(1953, 0), (1953, 17), (1954, 5)]:
        norm = read_ply(real_run / f"{tid:04d}" / f"{frame:06d}.ply").astype(np.float64)
        velo = read_ply(real_run / f"{tid:04d}" / f"{frame:06d}_velo.ply").astype(np.float64)
        r = rows[(tid, frame)]
        o2v = object_to_velo(r, calib)
        diag = np.sqrt(r.h**2 + r.w**2 + r.l**2)
        back = (velo - o2v[:3, 3]) @ np.linalg.inv(o2v[:3, :3]).T / diag
        np.testing.assert_allclose(back, norm, atol=1e-5)
        assert np.abs(norm).max() <= 0.5 + 0.1 / diag + 1e-6  # box + margin


def test_consistency_command_reprints_the_table(real_run: Path):
    res = run("consistency", real_run.parent, "--no-save")
    assert res.exit_code == 0, res.output
    cons = pd.read_csv(real_run / "consistency.csv")
    mean12 = cons[cons.pair == "1-2"].cd_x1e4.mean()
    line = next(ln for ln in res.output.splitlines() if ln.startswith("accumulate"))
    assert float(line.split()[1]) == pytest.approx(mean12, abs=0.006)


def test_rerun_skips_and_settings_guard(tiny_root: Path, tmp_path: Path):
    out = tmp_path / "out"
    base = ["complete", "--seq", 3, "--root", tiny_root, "--tracks", "gt", "--out", out]
    first = run(*base, "--method", "accumulate")
    assert first.exit_code == 0, first.output
    ply = out / "0003" / "0007" / "000002.ply"
    before = ply.read_bytes()
    again = run(*base, "--method", "accumulate")
    assert again.exit_code == 0 and "2 finished tracklet(s) skipped" in again.output
    other = CliRunner().invoke(cli, [str(a) for a in [*base, "--method", "raw"]])
    assert other.exit_code == 2 and "--overwrite" in other.output
    # each differing setting named, with both values where they are short
    assert "(method accumulate there, raw here)" in other.output
    assert ply.read_bytes() == before
    over = run(*base, "--method", "raw", "--overwrite", "-q")
    assert over.exit_code == 0
    assert ply.read_bytes() != before
    # raw output is the frame's own (resampled) crop: identical on a seeded rerun
    run(*base, "--method", "raw", "--overwrite", "-q", "--out", tmp_path / "out2")
    assert (tmp_path / "out2" / "0003" / "0007" / "000002.ply").read_bytes() == ply.read_bytes()


def test_batch_size_does_not_change_outputs(tiny_root: Path, tmp_path: Path):
    outs = []
    for bs in (1, 8):
        o = tmp_path / f"bs{bs}"
        res = run("complete", "--seq", 3, "--root", tiny_root, "--tracks", "gt", "--out", o,
                  "--method", "accumulate", "--batch-size", bs, "-q", "--min-points", 1)
        assert res.exit_code == 0, res.output
        outs.append(sorted((p.relative_to(o), p.read_bytes()) for p in o.rglob("*.ply")))
    assert outs[0] == outs[1] and len(outs[0]) == 24  # .ply, _velo.ply, _obs.ply


def _err(*args) -> tuple[int, str]:
    res = CliRunner().invoke(cli, [str(a) for a in args])
    return res.exit_code, res.output


def test_user_errors_are_one_line_exit_2(tiny_root: Path, tmp_path: Path):
    out = tmp_path / "o"
    cases = {
        "KITTI root not found": ["--root", tmp_path / "nope", "--tracks", "gt"],
        "sequence 0009 not found": ["--root", tiny_root, "--tracks", "gt", "--seq", 9],
        "track file or folder not found": ["--root", tiny_root, "--tracks", tmp_path / "x.txt"],
    }
    for msg, extra in cases.items():
        args = ["complete", "--seq", 3, "--out", out, *extra]
        if "--seq" in extra:
            args = ["complete", "--out", out, *extra]
        code, text = _err(*args)
        assert code == 2, (msg, text)
        assert msg in text and "Traceback" not in text
        assert len(text.strip().splitlines()) == 1

    # a sequence whose tracks or calib cannot be read fails (exit 1) in one line on stderr
    bad = tmp_path / "bad.txt"
    for content, msg in [("0 7 Car 0 0 0\n", "unknown track format"),
                         (car_label(0, 7, 0, 15, score=5) + "\n0 8 Car\n", "expected 18"),
                         (car_label(0, 7, 0, 15, score=5).replace("1.65", "nan") + "\n", "NaN")]:
        bad.write_text(content)
        res = CliRunner().invoke(cli, [str(a) for a in ("complete", "--seq", 3, "--root",
                                                        tiny_root, "--tracks", bad, "--out",
                                                        out)])
        assert res.exit_code == 1 and msg in res.stderr and "Traceback" not in res.output
        assert len(res.stderr.strip().splitlines()) == 1
    assert not (out / "0003").exists()  # nothing half-written by a failed run
    (tiny_root / "training" / "calib" / "0003.txt").unlink()
    code, text = _err("complete", "--seq", 3, "--root", tiny_root, "--tracks", "gt", "--out", out)
    assert code == 1 and "calib file not found" in text


def test_one_frame_track_and_empty_crops(tiny_root: Path, tmp_path: Path):
    lab = tiny_root / "training" / "label_02" / "0003.txt"
    # track 9: one frame; track 10: a box where the scan has no points at all
    lab.write_text(lab.read_text() + car_label(1, 9, 0.6, 15.5) + "\n"
                   + "\n".join(car_label(f, 10, 40.0, 70.0) for f in range(3)) + "\n")
    res = CliRunner().invoke(cli, ["complete", "--seq", "3", "--root", str(tiny_root),
                                   "--tracks", "gt", "--out", str(tmp_path / "o"),
                                   "--method", "raw"])
    assert res.exit_code == 0, res.output
    assert "tracklet 9 has one frame" in res.output
    frames = pd.read_csv(tmp_path / "o" / "0003" / "frames.csv")
    t10 = frames[frames.track_id == 10]
    assert (t10.status == "too_few_points").all() and (t10.n_points == 0).all()
    assert (frames[frames.track_id == 9].status == "ok").all()
    cons = pd.read_csv(tmp_path / "o" / "0003" / "consistency.csv")
    assert set(cons.track_id) == {7, 8}  # a lone frame has no pair


def test_no_tracks_after_filter(tiny_root: Path, tmp_path: Path):
    code, text = _err("complete", "--seq", 3, "--root", tiny_root, "--tracks", "gt",
                      "--class", "Van", "--out", tmp_path)
    assert code == 2 and "no Van tracks" in text


def test_help_on_every_command():
    for cmd in cli.commands:
        res = run(cmd, "--help")
        assert res.exit_code == 0 and "Usage" in res.output
