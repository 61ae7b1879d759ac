"""The PCN loader on tiny files in PCN's layout, and the real PCN demo car."""

from __future__ import annotations

import numpy as np
import pytest

from kittishape.datasets.pcn import CAR_SYNSET, PCN_TO_OBJECT, PCNCars
from kittishape.errors import UserError
from kittishape.formats.ply import read_pcd, write_pcd
from tests.helpers import SHARED, need


def _make_tree(root, split="train"):
    rng = np.random.default_rng(0)
    # a box-shaped "car" in PCN's frame: length along x, height along y (up)
    complete = rng.uniform(-1, 1, (500, 3)) * [0.45, 0.15, 0.2]
    for m in ("m1", "m2"):
        write_pcd(root / split / "complete" / CAR_SYNSET / f"{m}.pcd", complete)
        for v in range(3):
            write_pcd(root / split / "partial" / CAR_SYNSET / m / f"{v:02d}.pcd",
                      complete[complete[:, 2] > 0.05 * v])
    return complete


def test_pcn_layout_and_frames(tmp_path):
    complete = _make_tree(tmp_path)
    ds = PCNCars(tmp_path, "train")
    assert len(ds) == 2 and ds.models == ["m1", "m2"]
    item = ds[0]
    c, parts = item["complete"], item["partials"]
    assert len(parts) == 3
    ext = c.max(0) - c.min(0)
    assert np.linalg.norm(ext) == pytest.approx(1.0, rel=1e-5)  # / box diagonal
    np.testing.assert_allclose((c.max(0) + c.min(0)) / 2, 0, atol=1e-6)
    # PCN's y (up) becomes z: the height (0.15 half-extent) is now the third axis
    assert ext[2] < ext[1] < ext[0]
    assert np.linalg.det(PCN_TO_OBJECT) == pytest.approx(1.0)
    # partials share the complete shape's transform: they are subsets of it
    d = np.abs(parts[2][:, None] - c[None]).sum(-1).min(1)
    assert d.max() < 1e-5
    assert len(complete) == 500


def test_pcn_missing_tree(tmp_path):
    with pytest.raises(UserError, match="not a PCN tree"):
        PCNCars(tmp_path, "val")


def test_real_pcn_demo_car_reads():
    pts = read_pcd(need(SHARED / "pcn_demo" / "car.pcd"))
    assert pts.shape == (1511, 3)
    obj = pts @ PCN_TO_OBJECT.T
    ext = obj.max(0) - obj.min(0)
    assert ext[0] == ext.max()  # a car is longest along its heading
