"""Adding a method is a class and one registry entry (docs/design.md, *Adding a method*): a toy
method registered here runs `kittishape complete` end to end, and the run follows what its
capabilities declare."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner
from kittishape.cli.main import cli

from kittishape.formats.ply import read_ply
from kittishape.methods import METHODS, Capabilities, Completion, CompletionMethod, MethodOptions


class ToyMethod(CompletionMethod):
    """Each frame's crop, mirrored across the car's length axis and stacked onto itself (a car
    is about symmetric): ``2 × input`` points, no alignment, an offline mode."""

    name = "toy"
    capabilities = Capabilities(offline=True)

    def __init__(self, offline: bool = False) -> None:
        self.offline = offline

    @classmethod
    def build(cls, o: MethodOptions) -> ToyMethod:
        return cls(offline=o.offline)

    @property
    def passes(self) -> int:
        return 2 if self.offline else 1

    def new_state(self, seed: int) -> list[int]:
        return [0]  # frames seen (both passes)

    def step(self, states, frames):
        out = []
        for seen, f in zip(states, frames):
            seen[0] += 1
            mirrored = f.points * np.array([1.0, -1.0, 1.0])
            out.append(Completion(points=np.concatenate([f.points, mirrored]).astype(np.float32)))
        return out


@pytest.fixture
def toy(monkeypatch):
    monkeypatch.setitem(METHODS, "toy", f"{__name__}:ToyMethod")


def _complete(root, out, *extra):
    return CliRunner().invoke(cli, ["complete", "--seq", "3", "--root", str(root), "--tracks",
                                    "gt", "--out", str(out), "--method", "toy", "--points",
                                    "64", "-q", *extra])


def test_a_registered_method_runs_complete_end_to_end(toy, tiny_root, tmp_path):
    res = _complete(tiny_root, tmp_path / "o")
    assert res.exit_code == 0, res.output
    d = tmp_path / "o" / "0003"
    frames = pd.read_csv(d / "frames.csv")
    assert len(frames) == 8 and set(frames.status) == {"ok"}
    cloud = read_ply(d / frames.ply[0])
    assert cloud.shape == (128, 3)  # its 64 input points and their mirror image
    assert np.allclose(cloud[64:], cloud[:64] * [1, -1, 1])
    cfg = json.loads((d / "config.json").read_text())
    # no network: no weights, precision or batch size in the identity
    assert cfg["identity"]["method"] == "toy" and cfg["identity"]["weights"] is None
    assert "batch_size" not in cfg["identity"] and cfg["identity"]["pose_refine"] is None
    assert len(pd.read_csv(d / "consistency.csv")) == 6  # 2 tracks × 3 pairs


def test_the_run_follows_the_declared_capabilities(toy, tiny_root, tmp_path, monkeypatch):
    with monkeypatch.context() as m:
        m.setattr(ToyMethod, "capabilities", replace(ToyMethod.capabilities, offline=False))
        res = _complete(tiny_root, tmp_path / "no", "--offline")
    assert res.exit_code == 2
    assert "method 'toy' has no offline mode (temporal and accumulate have)" in res.stderr
    seen: list[list[int]] = []
    monkeypatch.setattr(ToyMethod, "new_state", lambda self, seed: seen.append([0]) or seen[-1])
    assert _complete(tiny_root, tmp_path / "off", "--offline").exit_code == 0
    assert sorted(s[0] for s in seen) == [8, 8]  # two passes over each 4-frame tracklet
