"""Shared fixtures: tiny sequences, tiny training data, a small network (the plain helpers are in
tests/helpers.py)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from kittishape.formats.kitti import Calib, write_calib, write_velodyne
from tests.helpers import car_label


@pytest.fixture
def tiny_calib() -> Calib:
    """A calib with KITTI's real axis permutation (velodyne x forward → camera z forward)."""
    tr = np.eye(4)
    tr[:3, :3] = [[0, -1, 0], [0, 0, -1], [1, 0, 0]]
    tr[:3, 3] = [0.0, -0.08, -0.27]
    return Calib(P2=np.zeros((3, 4)), R_rect=np.eye(4), Tr_velo_cam=tr)


@pytest.fixture
def tiny_root(tmp_path: Path, tiny_calib: Calib) -> Path:
    """A 4-frame sequence 0003: two cars (tracks 7 and 8) with points in their boxes."""
    from kittishape.formats.kitti import read_label_02
    from kittishape.geometry.boxes import object_to_velo, transform

    base = tmp_path / "kitti" / "training"
    write_calib(base / "calib" / "0003.txt", tiny_calib)
    lines = [car_label(f, 7, 0.5 + 0.1 * f, 15.0 + 0.5 * f) for f in range(4)]
    lines += [car_label(f, 8, -3.0, 12.0 + f, ry=1.2) for f in range(4)]
    (base / "label_02").mkdir(parents=True)
    (base / "label_02" / "0003.txt").write_text("\n".join(lines) + "\n")
    rows = read_label_02(base / "label_02" / "0003.txt")
    rng = np.random.default_rng(0)
    for frame in range(4):
        parts = [rng.uniform(-30, 30, (500, 3))]  # clutter
        for r in (r for r in rows if r.frame == frame):
            obj = rng.uniform(-1, 1, (300, 3)) * [r.l / 2, r.w / 2, r.h / 2]
            obj[:, 2] = np.abs(obj[:, 2]) * 0.9  # above the ground slab the crop drops
            parts.append(transform(obj, object_to_velo(r, tiny_calib)))
        pts = np.concatenate(parts)
        write_velodyne(base / "velodyne" / "0003" / f"{frame:06d}.bin",
                       np.c_[pts, np.zeros(len(pts))])
    return tmp_path / "kitti"


# property-based tests (tests/test_fuzz.py): the same cases on every run unless asked for more
try:
    from hypothesis import HealthCheck, settings

    settings.register_profile("kittishape", max_examples=150, deadline=None, derandomize=True,
                              database=None, suppress_health_check=[HealthCheck.too_slow])
    settings.register_profile("fuzz", max_examples=5000, deadline=None, database=None,
                              suppress_health_check=[HealthCheck.too_slow])
    settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "kittishape"))
except ImportError:  # hypothesis is a dev dependency; tests/test_fuzz.py needs it
    pass


@pytest.fixture(scope="session")
def sim_data(tmp_path_factory) -> Path:
    """A tiny make-data folder: 3 training and 2 test cars (views, ground truth, dims)."""
    from kittishape.datasets.simcars import write_split

    root = tmp_path_factory.mktemp("simcars")
    write_split(root, "train", 3)
    write_split(root, "test", 2)
    return root


@pytest.fixture(scope="session")
def small_weights(tmp_path_factory) -> Path:
    """A seeded, untrained network of the pipeline tests' SMALL config, saved once."""
    import torch

    from kittishape.model.io import save_weights
    from kittishape.model.network import TemporalCompletionNet
    from tests.helpers import SMALL

    torch.manual_seed(0)
    p = tmp_path_factory.mktemp("w") / "small.safetensors"
    save_weights(TemporalCompletionNet(SMALL), p, {"stage": 0})
    return p
