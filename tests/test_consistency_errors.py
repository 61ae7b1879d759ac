"""`consistency` on damaged results folders: one line, exit status 2, nothing rewritten."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from kittishape.formats.ply import write_ply
from tests.helpers import base, one_line, run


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
