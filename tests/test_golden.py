"""Golden outputs: the shipped weights on a fixed input must keep giving the stored results.

One golden file per shipped network: ``temporal_cpu`` (v1, 2048 input points) and
``temporal_cpu512`` (v2, the default: 512 input points, box input; its golden boxes are the
golden car's own l, w, h).

``tests/data/golden_temporal_cpu.npz`` was written by the ops as they were before the neighbour
search and FPS rewrite (commit a5df91a, docs/history.md), so an op change that moves the network's
output shows up here. The input is drawn from NumPy's legacy ``RandomState`` (its stream is
frozen): 3 tracklets, 3 online steps, one with 2048 distinct points and two lifted from 700 and 300
distinct points by repeats, as ``frames.resample`` does (FPS then picks duplicates, so its tie rule
decides the output).

A first version of this input, an additive recurrence (a quasi-lattice), was dropped: it makes
many near-equal neighbour distances, at which the former fp32-matmul distances picked neighbours
by rounding: 67 of 5.5·10⁴ k-NN and ball rows differed from the exact ones, by key gaps ≤ 1e-9,
and the output moved by up to 1.4e-3. Random input, like real crops, has no such near-ties.

Regenerate (only on purpose) with ``python -m tests.test_golden [NAME]``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

WEIGHTS = Path(__file__).resolve().parents[1] / "weights"
DATA = Path(__file__).resolve().parent / "data"
NETWORKS = ("temporal_cpu", "temporal_cpu512")  # weights/NAME.safetensors, data/golden_NAME.npz
DISTINCT = (2048, 700, 300)  # distinct points per tracklet
STEPS = 3
STRIDE = 4  # every 4th output point is stored (512 of 2048: control and coarse points)
TOL = 1e-4  # max |Δ| of a point coordinate, normalised units


def golden_input(n: int = 2048) -> np.ndarray:
    """(STEPS, B, n, 3) float32: ``kittishape.research.bench.fixed_input`` (noisy samples of the
    visible faces of a car-sized box, moving a little, lifted to n points by random repeats as
    ``frames.resample`` does); distinct points DISTINCT for n = 2048, the same shares of n
    otherwise."""
    from kittishape.research.bench import fixed_input

    return fixed_input(n, STEPS, tuple(k * n // 2048 for k in DISTINCT))


def run_golden(name: str) -> dict[str, np.ndarray]:
    """Shipped weights ``name``, fp32, through STEPS online steps of the golden input."""
    from kittishape.methods.temporal import TemporalMethod
    from kittishape.model.network import TrackState

    method = TemporalMethod.from_weights(WEIGHTS / f"{name}.safetensors", precision="fp32")
    x = torch.from_numpy(golden_input(method.net.cfg.n_points))
    box = torch.tensor([[0.876, 0.350, 0.328]]).expand(len(DISTINCT), 3)  # 2 × half, below
    states = [TrackState() for _ in DISTINCT]
    pts, rot, tr = [], [], []
    for t in range(STEPS):
        out = method.net.step(states, x[t], box=box if method.net.cfg.box_input else None)
        pts.append(out.final[:, ::STRIDE].float().numpy())
        rot.append(out.rotation.float().numpy())
        tr.append(out.translation.float().numpy())
    return {"points": np.stack(pts), "rotation": np.stack(rot), "translation": np.stack(tr)}


@pytest.mark.parametrize("name", NETWORKS)
def test_shipped_weights_reproduce_the_golden_outputs(name: str):
    want = np.load(DATA / f"golden_{name}.npz")
    got = run_golden(name)
    assert got["points"].shape == want["points"].shape == (STEPS, len(DISTINCT), 512, 3)
    diff = np.abs(got["points"] - want["points"]).max()
    assert diff <= TOL, f"max point difference {diff:.2e} > {TOL:.0e}"
    np.testing.assert_allclose(got["rotation"], want["rotation"], atol=TOL, rtol=0)
    np.testing.assert_allclose(got["translation"], want["translation"], atol=TOL, rtol=0)


if __name__ == "__main__":
    import sys

    for name in sys.argv[1:] or NETWORKS:
        path = DATA / f"golden_{name}.npz"
        np.savez_compressed(path, **run_golden(name))
        print(f"wrote {path} ({path.stat().st_size} bytes)")
