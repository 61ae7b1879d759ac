"""Benchmarks that print figures (never tests): network speed, FLOPs, reading + cropping."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from kittishape.model.network import TemporalCompletionNet, TrackState, typical_box


def model_flops(net: TemporalCompletionNet, batch: int = 1) -> int:
    """FLOPs of one online step (stage 1 + 2, with a full window) per batch, counted by torch."""
    from torch.utils.flop_counter import FlopCounterMode

    x = torch.rand(batch, net.cfg.n_points, 3, dtype=next(net.parameters()).dtype) - 0.5
    states = [TrackState() for _ in range(batch)]
    box = typical_box(batch) if net.cfg.box_input else None
    with torch.no_grad():
        net.step(states, x, box=box)
        net.step(states, x, box=box)  # the window is populated from here on
        with FlopCounterMode(display=False) as fc:
            net.step(states, x, box=box)
    return int(fc.get_total_flops())


def matmul_peak(dtype: torch.dtype, n: int = 2048, reps: int = 10) -> float:
    """Measured dense matmul throughput on this machine, FLOP/s."""
    a = torch.randn(n, n, dtype=dtype)
    b = torch.randn(n, n, dtype=dtype)
    a @ b
    t = time.perf_counter()
    for _ in range(reps):
        a @ b
    return 2 * n**3 * reps / (time.perf_counter() - t)


def bf16_is_fast() -> bool:
    """Whether bf16 matmuls beat fp32 here (AMX / AVX512-BF16); without them they are ~100x
    slower on the CPU, and timing the network in bf16 would take hours."""
    return matmul_peak(torch.bfloat16, n=256, reps=2) > matmul_peak(torch.float32, n=256, reps=2)


def time_step(net: TemporalCompletionNet, batch: int, dtype: torch.dtype, reps: int = 3
              ) -> float:
    """Milliseconds per object of an online step (window full) at a batch size."""
    x = (torch.rand(batch, net.cfg.n_points, 3) - 0.5).to(dtype)
    states = [TrackState() for _ in range(batch)]
    box = typical_box(batch) if net.cfg.box_input else None
    with torch.no_grad():
        for _ in range(2):
            net.step(states, x, box=box)
        t = time.perf_counter()
        for _ in range(reps):
            net.step(states, x, box=box)
    return (time.perf_counter() - t) / reps / batch * 1e3


def bench_model(net: TemporalCompletionNet, batches=(1, 8, 32)) -> list[dict]:
    """ms/object for each batch size and precision, with the FLOP floor."""
    import copy

    flops = model_flops(net, 1)
    rows = []
    for prec, dtype in (("fp32", torch.float32), ("bf16", torch.bfloat16)):
        if dtype == torch.bfloat16 and not bf16_is_fast():
            continue  # no AMX / AVX512-BF16: bf16 would be ~100x slower; nothing to report
        peak = matmul_peak(dtype, n=512, reps=3)
        m = copy.deepcopy(net).to(dtype).eval()
        m.gru.float()
        for b in batches:
            rows.append({"precision": prec, "batch": b, "ms_per_object": time_step(m, b, dtype),
                         "gflop_per_object": flops / 1e9, "matmul_peak_gflops": peak / 1e9,
                         "flop_floor_ms": flops / peak * 1e3})
    return rows


def bench_crop(root: Path, seq: int, tracks: Path, frames: int = 30) -> dict:
    """Reading + cropping time per scan for every confident track box of a sequence."""
    from kittishape.datasets.kitti_tracking import KittiTrackingSequence
    from kittishape.frames import CropConfig, normalise_frame
    from kittishape.pipeline import AB3DMOT_CAR_THRESHOLD
    from kittishape.tracklets import build_tracklets

    s = KittiTrackingSequence(root, "training", seq)
    tls = build_tracklets(s.tracks(tracks), min_score=AB3DMOT_CAR_THRESHOLD)
    by_frame: dict[int, list] = {}
    for t in tls:
        for r in t.rows:
            by_frame.setdefault(r.frame, []).append(r)
    scans = [f for f in s.scan_frames[:frames]]
    t_read = t_crop = 0.0
    boxes = 0
    rng = np.random.default_rng(0)
    for f in scans:
        t = time.perf_counter()
        scan = s.scan(f)[:, :3]
        t_read += time.perf_counter() - t
        t = time.perf_counter()
        for r in by_frame.get(f, []):
            normalise_frame(scan, r, s.calib, CropConfig(), "b", rng)
            boxes += 1
        t_crop += time.perf_counter() - t
    n = max(len(scans), 1)
    return {"scans": len(scans), "boxes": boxes, "read_ms_per_scan": 1e3 * t_read / n,
            "crop_ms_per_scan": 1e3 * t_crop / n,
            "read_crop_ms_per_scan": 1e3 * (t_read + t_crop) / n}
