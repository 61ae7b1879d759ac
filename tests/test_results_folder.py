"""The results folder's identity (config.json records what ran and guards reruns; batch
size and batch-mates leave network outputs alone) and what frames.csv / refined_tracks.txt
record per object type."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from kittishape.formats.ply import read_ply
from kittishape.model.io import save_weights
from kittishape.model.network import TemporalCompletionNet
from tests.helpers import base, one_line, run


# ------------------------------------------------------------------------------- run identity
@pytest.fixture(scope="module")
def two_nets(tmp_path_factory) -> tuple[Path, Path, Path]:
    from tests.helpers import SMALL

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
