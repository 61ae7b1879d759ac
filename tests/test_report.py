"""`kittishape report` (tracklet, scene, compare figures), the gallery and the evaluation plot."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner
from kittishape.cli.main import cli

from kittishape.figures.report import compare_figure_size, scene_figure_size, track_figure_size


def _cli(*args) -> tuple[int, str]:
    res = CliRunner().invoke(cli, [str(a) for a in args])
    return res.exit_code, res.output


def png_size(path: Path) -> tuple[int, int]:
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", head[16:24])


def assert_drawn(path: Path, size: tuple[int, int]) -> None:
    """A PNG of exactly ``size`` pixels with something on it (not one flat colour)."""
    from matplotlib.image import imread

    assert path.is_file() and path.stat().st_size > 10_000
    assert png_size(path) == size
    img = imread(path)
    assert img.shape[:2] == (size[1], size[0])
    assert img[..., :3].std() > 0.05


@pytest.fixture
def runs(tiny_root: Path, tmp_path: Path) -> dict[str, Path]:
    out = {}
    for m in ("accumulate", "raw"):
        code, text = _cli("complete", "--seq", 3, "--root", tiny_root, "--tracks", "gt",
                          "--out", tmp_path / m, "--method", m, "-q")
        assert code == 0, text
        out[m] = tmp_path / m
    return out


@pytest.mark.slow
def test_report_figures_for_a_tiny_run(runs: dict[str, Path], tmp_path: Path):
    acc = runs["accumulate"]
    code, text = _cli("report", acc, "-q")
    assert code == 0, text
    scene = acc / "0003" / "report" / "scene_000000.png"
    assert str(scene) in text
    assert_drawn(scene, scene_figure_size())

    code, text = _cli("report", acc, "--track", 7, "--frames", 2, "--out", tmp_path / "t.png")
    assert code == 0, text
    assert_drawn(tmp_path / "t.png", track_figure_size(2))

    code, text = _cli("report", "--compare", acc, runs["raw"], "--track", 8,
                      "--out", tmp_path / "c.png")
    assert code == 0, text
    assert_drawn(tmp_path / "c.png", compare_figure_size(2, 4, truth=False))

    code, text = _cli("report", acc, "--frame", 3, "--out", tmp_path / "s3.png")
    assert code == 0 and "scene at frame 3" in text
    # never over an existing file without --overwrite
    code, text = _cli("report", acc, "--frame", 3, "--out", tmp_path / "s3.png")
    assert code == 2 and "--overwrite" in text and len(text.strip().splitlines()) == 1
    code, _ = _cli("report", acc, "--frame", 3, "--out", tmp_path / "s3.png", "--overwrite")
    assert code == 0


def test_report_user_errors_are_one_line(runs: dict[str, Path], tmp_path: Path):
    acc = runs["accumulate"]
    cases = [
        (["report", tmp_path / "nope"], "results folder not found"),
        (["report", acc, "--track", 99], "no track 99"),
        (["report", acc, "--frame", 40], "no completed car in frame 40"),
        (["report", "--compare", acc], "two or more"),
        (["report", acc, acc], "with --compare"),
        (["report", acc, "--out", tmp_path / "x.jpg"], "PNG"),
    ]
    for args, msg in cases:
        code, text = _cli(*args)
        assert code == 2, (args, text)
        assert msg in text and "Traceback" not in text
        assert len(text.strip().splitlines()) == 1


@pytest.mark.slow
def test_report_of_an_older_run_without_crops(runs: dict[str, Path], tmp_path: Path):
    raw = runs["raw"]
    for p in raw.rglob("*_obs.ply"):
        p.unlink()
    res = CliRunner().invoke(cli, ["report", str(raw), "--track", "7", "--out",
                                   str(tmp_path / "old.png")])
    assert res.exit_code == 0, res.output
    assert "no observed crop" in res.output
    assert_drawn(tmp_path / "old.png", track_figure_size(4))


def test_gallery_png(tmp_path: Path):
    code, text = _cli("gallery", "--count", 2, "--out", tmp_path / "g.png")
    assert code == 0, text
    w, h = png_size(tmp_path / "g.png")
    assert (w, h) == (round(2.4 * 6 * 100), round((1.6 + 0.4) * 100))
    assert_drawn(tmp_path / "g.png", (w, h))


def test_evaluation_plot(tmp_path: Path):
    from kittishape.research.evaluate import write_results

    idx = pd.MultiIndex.from_tuples([("temporal", "disturbed"), ("raw", "disturbed")],
                                    names=["method", "input"])
    frames = pd.DataFrame(np.array([[7.5, 7.2, 7.1], [290.0, 300.0, 310.0]]), index=idx,
                          columns=[1, 2, 3])
    paths = write_results({"frames": frames}, tmp_path)
    assert_drawn(tmp_path / "cd_over_frames.png", png_size(tmp_path / "cd_over_frames.png"))
    assert png_size(tmp_path / "cd_over_frames.png") == (800, 450)
    assert paths[-1].name == "cd_over_frames.png"


def test_real_0012_fidelity_and_scene(tmp_path: Path):
    from tests.helpers import AB3DMOT, TRACKING, need

    need(TRACKING / "training" / "velodyne" / "0012")
    out = tmp_path / "raw"
    code, text = _cli("complete", "--seq", 12, "--root", TRACKING, "--tracks",
                      AB3DMOT / "data_0", "--method", "raw", "--frames", "0:12", "--out", out, "-q")
    assert code == 0, text
    fid = pd.read_csv(out / "0012" / "fidelity.csv")
    # crops on 0012 have fewer than 2048 points: raw's output contains them all
    assert len(fid) > 0 and np.allclose(fid.fidelity_x1e4, 0.0, atol=1e-6)
    fut = fid.dropna(subset=["future_fidelity_x1e4"])
    assert (fut.future_frame == fut.frame + 5).all() and (fut.future_fidelity_x1e4 > 0).all()
    code, text = _cli("report", out, "--frame", 5, "--out", tmp_path / "s.png")
    assert code == 0, text
    assert_drawn(tmp_path / "s.png", scene_figure_size())
