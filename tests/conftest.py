"""Shared fixtures: the real data beside the project (skipped where absent) and tiny sequences."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from kittishape.formats.kitti import Calib, write_calib, write_velodyne

SHARED = Path(os.environ.get("KITTISHAPE_SHARED_DATA",
                             Path(__file__).resolve().parents[1].parent / "shared" / "data"))
TRACKING = SHARED / "kitti" / "tracking"
AB3DMOT = TRACKING / "ab3dmot" / "pointrcnn_Car_val_H1"
OBJECT = SHARED / "kitti" / "object" / "training"


def need(path: Path) -> Path:
    """Skip the test with a reason if a piece of ../shared/data is absent."""
    if not path.exists():
        pytest.skip(f"real data not present: {path} (see ../shared/data/README.md)")
    return path


@pytest.fixture
def tiny_calib() -> Calib:
    """A calib with KITTI's real axis permutation (velodyne x forward → camera z forward)."""
    tr = np.eye(4)
    tr[:3, :3] = [[0, -1, 0], [0, 0, -1], [1, 0, 0]]
    tr[:3, 3] = [0.0, -0.08, -0.27]
    return Calib(P2=np.zeros((3, 4)), R_rect=np.eye(4), Tr_velo_cam=tr)


def car_label(frame: int, tid: int, x: float, z: float, ry: float = 0.3,
              score: float | None = None) -> str:
    """A label_02 (or data_0 with score) line for a 1.5 × 1.6 × 4.0 m car on the ground."""
    s = (f"{frame} {tid} Car 0 0 0.0 0 0 10 10 1.5 1.6 4.0 {x} 1.65 {z} {ry}")
    return s + (f" {score}" if score is not None else "")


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


def make_sequence(root: Path, seq: int, n_frames: int, calib: Calib, cars: int = 2,
                  score: float | None = None, seed: int = 0, stagger: int = 0) -> Path:
    """A quick synthetic KITTI sequence (no ray casting): ``cars`` cars driving past, points in
    their boxes plus clutter; label_02 and (with ``score``) tracker data_0. Car ``c`` leaves
    ``stagger * c`` frames before the end. Returns ``root``."""
    from kittishape.formats.kitti import read_label_02
    from kittishape.geometry.boxes import object_to_velo, transform

    base = root / "training"
    name = f"{seq:04d}"
    write_calib(base / "calib" / f"{name}.txt", calib)
    lines = [car_label(f, 10 + c, -4.0 + 4.0 * c + 0.05 * f, 12.0 + 3 * c + 0.4 * f,
                       ry=0.2 + 0.5 * c)
             for c in range(cars) for f in range(n_frames - stagger * c)]
    (base / "label_02").mkdir(parents=True, exist_ok=True)
    (base / "label_02" / f"{name}.txt").write_text("\n".join(lines) + "\n")
    if score is not None:
        (base / "tracker" / "data_0").mkdir(parents=True, exist_ok=True)
        (base / "tracker" / "data_0" / f"{name}.txt").write_text(
            "\n".join(f"{ln} {score}" for ln in lines) + "\n")
    rows = read_label_02(base / "label_02" / f"{name}.txt")
    rng = np.random.default_rng([seed, seq])
    for frame in range(n_frames):
        parts = [rng.uniform(-30, 30, (400, 3))]
        for r in (r for r in rows if r.frame == frame):
            obj = rng.uniform(-1, 1, (200, 3)) * [r.l / 2, r.w / 2, r.h / 2]
            obj[:, 2] = np.abs(obj[:, 2]) * 0.9
            parts.append(transform(obj, object_to_velo(r, calib)))
        pts = np.concatenate(parts)
        write_velodyne(base / "velodyne" / name / f"{frame:06d}.bin",
                       np.c_[pts, np.zeros(len(pts))])
    return root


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
    from tests.test_temporal_pipeline import SMALL

    torch.manual_seed(0)
    p = tmp_path_factory.mktemp("w") / "small.safetensors"
    save_weights(TemporalCompletionNet(SMALL), p, {"stage": 0})
    return p
