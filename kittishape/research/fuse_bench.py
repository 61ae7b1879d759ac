"""``kittishape fuse-bench``: fuse + mesh of one tracklet timed beside a baseline.

The machine is shared, so seconds alone say little: each repetition times fuse + mesh and,
right after, the baseline (40 online steps of the shipped network at batch 1, one thread per
step as ``complete`` runs them), and the medians are reported with their ratio. The baseline's
quiet-machine time is the one in ``weights/README.md`` (:data:`NET_REF_MS`), so the ratio of
the two baseline times says how loaded the machine was.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from kittishape.errors import UserError
from kittishape.products.fuse import fuse
from kittishape.products.inputs import by_tracklet, check_run, load_frames, tracklet_scale
from kittishape.products.mesh import mesh_points

NET_REF_MS = 11.9  # ms per object, batch 1, one thread per step side by side (weights/README.md)


def bench_fuse(seq_dir: Path, tracklet: str | None = None, reps: int = 5) -> dict:
    """Median seconds of fuse, mesh and the baseline over ``reps`` interleaved repetitions."""
    import torch

    from kittishape.methods.temporal import TemporalMethod, default_weights
    from kittishape.model.network import TrackState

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
        -0.4, 0.4, (40, 1, net.cfg.n_points, 3)).astype(np.float32))
    box = torch.tensor([[0.876, 0.35, 0.328]]) if net.cfg.box_input else None
    times = {"fuse": [], "mesh": [], "net": []}
    torch.set_num_threads(1)
    for _ in range(reps):
        t0 = time.perf_counter()
        fused = fuse(frames)
        t1 = time.perf_counter()
        mesh_points(fused.points)
        t2 = time.perf_counter()
        state = [TrackState()]
        with torch.no_grad():
            for k in range(40):
                net.step(state, x[k], box=box)
        t3 = time.perf_counter()
        times["fuse"].append(t1 - t0)
        times["mesh"].append(t2 - t1)
        times["net"].append(t3 - t2)
    med = {k: float(np.median(v)) for k, v in times.items()}
    total = med["fuse"] + med["mesh"]
    load = 1e3 * med["net"] / 40 / NET_REF_MS
    return {"tracklet": tracklet, "outputs": len(ok), "threads": torch.get_num_threads(),
            "fuse_s": med["fuse"], "mesh_s": med["mesh"], "total_s": total,
            "net_s": med["net"], "net_ref_ms": NET_REF_MS, "load": load,
            "ratio": total / med["net"]}
