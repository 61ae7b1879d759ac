"""`complete` on bad data and bad folders: one line and the right exit status, a failed
sequence keeps what finished, a rerun resumes."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest

from kittishape.errors import UserError
from tests.helpers import base, car_label, one_line, run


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
