"""Progress bars: on stderr only, hidden with --quiet or when stderr is not a terminal."""

from __future__ import annotations

from pathlib import Path

import pytest
from click.testing import CliRunner
from kittishape.cli.main import cli

from kittishape import progress
from tests.helpers import make_sequence


@pytest.fixture
def terminal(monkeypatch):
    """Pretend stderr is a terminal (CliRunner's streams are not)."""
    import click._termui_impl

    monkeypatch.setattr(progress, "visible", lambda quiet=False: not quiet)
    monkeypatch.setattr(click._termui_impl, "isatty", lambda _f: True)


def invoke(*args):
    res = CliRunner().invoke(cli, [str(a) for a in args])
    assert res.exit_code == 0, res.output
    return res


def test_no_terminal_no_bar(tiny_root, tmp_path):
    res = invoke("complete", "--seq", 3, "--root", tiny_root, "--tracks", "gt", "--method", "raw",
                 "--out", tmp_path / "o")
    assert "8 frame(s) of 2 tracklet(s) completed" in res.stdout  # the run did its work
    assert "0003 raw" not in res.stderr and "\r" not in res.output  # and not even the label


def test_complete_bars_frames_per_sequence(tiny_calib, tmp_path, terminal):
    root = tmp_path / "k"
    for s in (1, 2):
        make_sequence(root, s, 3, tiny_calib, cars=1)
    res = invoke("complete", "--seq", "1-2", "--root", root, "--tracks", "gt", "--method", "raw",
                 "--out", tmp_path / "o")
    assert "0001 (1/2) raw" in res.stderr and "0002 (2/2) raw" in res.stderr
    assert "3/3" in res.stderr and "\r" in res.stderr
    assert "(1/2)" not in res.stdout and "\r" not in res.stdout  # never mixed into stdout
    quiet = invoke("complete", "--seq", "1-2", "--root", root, "--tracks", "gt", "--method", "raw",
                   "--out", tmp_path / "q", "-q")
    assert quiet.stderr == ""


def test_make_data_train_evaluate_simulate_bars(tmp_path, terminal):
    data, runs = tmp_path / "data", tmp_path / "runs"
    res = invoke("make-data", "--out", data, "--train", 2, "--val", 0, "--test", 2,
                 "--workers", 1)
    assert "train" in res.stderr and "1/1" in res.stderr and "\r" not in res.stdout
    res = invoke("train", "--stage", 1, "--steps", 3, "--batch-size", 2, "--preset", "tiny",
                 "--data", data, "--run", runs)
    assert "stage 1" in res.stderr and "3/3" in res.stderr and "loss" in res.stderr
    assert "\r" not in res.stdout and "stage 1 weights ->" in res.stdout
    res = invoke("evaluate", "--data", data, "--weights", runs / "stage1.safetensors", "--out",
                 tmp_path / "ev", "--shapes", 2, "--draws", 2, "--frames", 2)
    assert "evaluating (draws)" in res.stderr and "2/2" in res.stderr
    assert "\r" not in res.stdout
    res = invoke("simulate", "--seq", 1, "--out", tmp_path / "sim", "--frames", 2, "--cars", 0)
    assert "simulating 0001" in res.stderr and "2/2" in res.stderr
    assert "simulating" not in res.stdout


def test_note_keeps_the_bar(capsys, monkeypatch):
    import click._termui_impl

    monkeypatch.setattr(progress, "visible", lambda quiet=False: not quiet)
    monkeypatch.setattr(click._termui_impl, "isatty", lambda _f: True)
    steps = progress.Steps(4, start=1, label="stage 1")
    steps.advance(loss=0.5)
    progress.note("a message")
    steps.advance(2, loss=0.25)
    err = capsys.readouterr().err
    assert "a message\n" in err and "loss 0.2500" in err and "4/4" in err
    assert err.index("a message") < err.index("4/4")
    assert not progress._active  # closed itself at the total


def test_progress_module_has_no_heavy_imports():
    src = Path(progress.__file__).read_text()
    assert "import torch" not in src and "tqdm" not in src
