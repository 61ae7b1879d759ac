"""``kittishape fuse-bench``: fuse + mesh of one tracklet timed beside a baseline.

The machine is shared, so seconds alone say little: each repetition times fuse + mesh and,
right after, the baseline (40 online steps of the shipped network at batch 1, one thread per
step as ``complete`` runs them), and the medians are reported with their ratio, fuse + mesh
scaled to 40 outputs over the 40 steps (the target's tracklet). Only that ratio carries over
from a loaded machine; the seconds are this machine's at this moment, reported with its CPU
kind (:func:`~kittishape.research.bench.cpu_kind`: the network runs several times faster with
AMX) and its load average, never converted into another machine's.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from kittishape.errors import UserError
from kittishape.products.fuse import fuse
from kittishape.products.inputs import by_tracklet, check_run, load_frames, tracklet_scale
from kittishape.products.mesh import mesh_points

STEPS = 40  # the target's tracklet length, and the baseline's network steps


def bench_fuse(seq_dir: Path, tracklet: str | None = None, reps: int = 5) -> dict:
    """Median seconds of fuse, mesh and the baseline over ``reps`` interleaved repetitions."""
    import torch

    from kittishape.methods.temporal import TemporalMethod, default_weights
    from kittishape.model.network import TrackState
    from kittishape.research.bench import cpu_kind

    info = check_run(seq_dir)
    groups = {k: [r for r in v if r["status"] == "ok"] for k, v in by_tracklet(info.rows).items()}
    if tracklet is None:
        tracklet = max(groups, key=lambda k: len(groups[k]))
    if tracklet not in groups or len(groups[tracklet]) < 3:
        raise UserError(f"{seq_dir}: no tracklet {tracklet} with 3 or more outputs")
    ok = groups[tracklet]
    frames = load_frames(seq_dir, ok, tracklet_scale(ok))
    net = TemporalMethod.from_weights(default_weights(), precision="fp32").net
    x = torch.from_numpy(np.random.default_rng(0).uniform(
        -0.4, 0.4, (STEPS, 1, net.cfg.n_points, 3)).astype(np.float32))
    box = torch.tensor([[0.876, 0.35, 0.328]]) if net.cfg.box_input else None
    times = {"fuse": [], "mesh": [], "net": []}
    torch.set_num_threads(1)
    load0 = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    for _ in range(reps):
        t0 = time.perf_counter()
        fused = fuse(frames)
        t1 = time.perf_counter()
        mesh_points(fused.points)
        t2 = time.perf_counter()
        state = [TrackState()]
        with torch.no_grad():
            for k in range(STEPS):
                net.step(state, x[k], box=box)
        t3 = time.perf_counter()
        times["fuse"].append(t1 - t0)
        times["mesh"].append(t2 - t1)
        times["net"].append(t3 - t2)
    med = {k: float(np.median(v)) for k, v in times.items()}
    total = med["fuse"] + med["mesh"]
    per40 = total / len(ok) * STEPS
    load1 = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return {"tracklet": tracklet, "outputs": len(ok), "threads": torch.get_num_threads(),
            "fuse_s": med["fuse"], "mesh_s": med["mesh"], "total_s": total, "per40_s": per40,
            "net_s": med["net"], "ratio": per40 / med["net"], "cpu": cpu_kind(),
            "cores": os.cpu_count(), "load": max(load0, load1)}
