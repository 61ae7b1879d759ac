"""Plain helpers shared by the tests (not a test module): where the real data is, tiny
synthetic KITTI sequences, the small network config, car-like clouds."""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pytest

from kittishape.formats.kitti import Calib, write_calib, write_velodyne
from kittishape.model.config import ModelConfig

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


def car_label(frame: int, tid: int, x: float, z: float, ry: float = 0.3,
              score: float | None = None) -> str:
    """A label_02 (or data_0 with score) line for a 1.5 × 1.6 × 4.0 m car on the ground."""
    s = (f"{frame} {tid} Car 0 0 0.0 0 0 10 10 1.5 1.6 4.0 {x} 1.65 {z} {ry}")
    return s + (f" {score}" if score is not None else "")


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


# a small net with the default 2048-point input and output, so it plugs into the pipeline as is
SMALL = ModelConfig(tnet_widths=(8, 16), tnet_fc=(16,), enc_widths1=(8, 16), ftnet_widths=(8, 16),
                    enc_widths2=(16, 32), code_dim=32, dec_widths=(32,), n_fe=128, ball_k=4,
                    fe_widths=(8,), refine_widths=(16,), graph_k=4, gcn_widths=(16,))


def car(b: int, n: int, seed: int, dtype=None):
    """(b, n, 3) torch tensor (float32 unless ``dtype``): noisy points on three faces of a
    car-sized box (diagonal 1)."""
    import torch

    rng = np.random.default_rng(seed)
    half = np.array([0.438, 0.175, 0.164])
    p = rng.uniform(-1, 1, (b, n, 3)) * half
    face = rng.integers(0, 3, (b, n))
    for f, sign in ((0, 1), (1, -1), (2, 1)):
        p[..., f][face == f] = sign * half[f]
    return torch.as_tensor(p + 0.003 * rng.standard_normal(p.shape), dtype=dtype or torch.float32)


# ------------------------------------------------------------------ the CLI, as a user runs it
CALIB = ("P2: 7.2e+02 0 6.1e+02 44.8 0 7.2e+02 1.7e+02 0.2 0 0 1 0.003\n"
         "R_rect 0.9999 0.0098 -0.0074 -0.0098 0.9999 -0.0043 0.0074 0.0042 0.9999\n"
         "Tr_velo_cam 0.0075 -0.9999 -0.0006 -0.0040 0.0148 0.0007 -0.9999 -0.0763 "
         "0.9999 0.0075 0.0148 -0.2718\n")


def run(*args):
    """``kittishape ARGS`` through click's runner (stderr kept apart)."""
    from click.testing import CliRunner
    from kittishape.cli.main import cli

    return CliRunner().invoke(cli, [str(a) for a in args])


def one_line(res, code: int) -> str:
    """The run exited with ``code`` and said why in one line on stderr, no traceback."""
    assert res.exit_code == code, res.output
    assert "Traceback" not in res.output
    assert res.exception is None or isinstance(res.exception, SystemExit)
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    return lines[0]


def base(root: Path, out: Path, *extra) -> list:
    """``complete`` of the tiny sequence 0003 (ground-truth tracks, raw) into ``out``."""
    return ["complete", "--seq", 3, "--root", root, "--tracks", "gt", "--method", "raw", "--out",
            out, "-q", *extra]


def car_points(seed: int = 3, n: int = 6000) -> np.ndarray:
    """(n, 3) points on a procedural car's true surface, scaled by its box diagonal."""
    from kittishape.sim.shapes import generate_car, ground_truth_points

    car = generate_car(seed)
    return ground_truth_points(car, n, seed=1) / math.sqrt(sum(d * d for d in car.dims))
