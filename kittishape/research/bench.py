"""Benchmarks that print figures (never tests): network speed, FLOPs, accuracy of bf16, reading +
cropping, and the whole ``complete`` pipeline on a simulated sequence."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from kittishape import settings
from kittishape.methods import capabilities
from kittishape.model.network import TemporalCompletionNet, TrackState, typical_box

SENSOR_HZ = 10.0  # KITTI's velodyne


def model_flops(net: TemporalCompletionNet, batch: int = 1) -> int:
    """FLOPs of one online step (stage 1 + 2, with a full window) per batch, counted by torch.

    Counted on the plain torch layers (the fused kernels are invisible to the counter, and do
    the same arithmetic); the matrix products dominate, the neighbour searches are not counted.
    """
    from torch.utils.flop_counter import FlopCounterMode

    from kittishape.ops import fused

    x = torch.rand(batch, net.cfg.n_points, 3, dtype=next(net.parameters()).dtype) - 0.5
    states = [TrackState() for _ in range(batch)]
    box = typical_box(batch) if net.cfg.box_input else None
    enabled, fused._ENABLED = fused._ENABLED, False
    try:
        with torch.no_grad():
            net.step(states, x, box=box)
            net.step(states, x, box=box)  # the window is populated from here on
            with FlopCounterMode(display=False) as fc:
                net.step(states, x, box=box)
    finally:
        fused._ENABLED = enabled
    return int(fc.get_total_flops())


def matmul_peak(dtype: torch.dtype, n: int = 2048, reps: int = 10) -> float:
    """Measured dense matmul throughput on this machine (all torch threads), FLOP/s; the best
    of ``reps`` timed products, so that a busy moment does not set the floor."""
    a = torch.randn(n, n, dtype=dtype)
    b = torch.randn(n, n, dtype=dtype)
    a @ b
    best = float("inf")
    for _ in range(reps):
        t = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - t)
    return 2 * n**3 / best


def bf16_is_fast() -> bool:
    """Whether bf16 matmuls beat fp32 here (AMX / AVX512-BF16); without them they are ~100x
    slower on the CPU, and timing the network in bf16 would take hours."""
    return matmul_peak(torch.bfloat16, n=256, reps=2) > matmul_peak(torch.float32, n=256, reps=2)


def cpu_kind() -> str:
    """This CPU's vector kind, read at run time: ``AMX``, ``AVX-512 (no AMX)``, ``AVX2 only``
    or ``no AVX2`` (Linux's /proc/cpuinfo flags; elsewhere torch's own dispatch level).
    Timings from machines of different kinds are not comparable."""
    try:
        flags = next(line for line in Path("/proc/cpuinfo").read_text().splitlines()
                     if line.startswith("flags")).split(":", 1)[1].split()
    except (OSError, StopIteration):
        cap = torch.backends.cpu.get_cpu_capability()
        return {"AVX2": "AVX2 only", "AVX512": "AVX-512"}.get(cap, cap)
    if "amx_tile" in flags:
        return "AMX"
    if "avx512f" in flags:
        return "AVX-512 (no AMX)"
    return "AVX2 only" if "avx2" in flags else "no AVX2"


def fixed_input(n: int = 2048, steps: int = 3, distinct: tuple[int, ...] = (2048, 700, 300)
                ) -> np.ndarray:
    """(steps, B, n, 3) float32: noisy samples of the visible faces of a car-sized box, moving a
    little, lifted to n points by random repeats as ``frames.resample`` does (B = len(distinct),
    each tracklet with that many distinct points). Drawn from NumPy's legacy ``RandomState``,
    whose stream is frozen: ``tests/test_golden.py`` stores the shipped weights' outputs on it.
    """
    half = np.array([0.438, 0.175, 0.164])  # a 4.0 × 1.6 × 1.5 m car at diagonal 1
    rs = np.random.RandomState(7)
    out = np.empty((steps, len(distinct), n, 3), np.float32)
    for t in range(steps):
        ang = np.deg2rad(4.0 * t - 3.0)
        rot = np.array([[np.cos(ang), -np.sin(ang), 0], [np.sin(ang), np.cos(ang), 0], [0, 0, 1]])
        shift = np.array([0.01 * t, -0.02 + 0.005 * t, 0.003 * t])
        for b, k in enumerate(distinct):
            p = rs.uniform(-1, 1, (k, 3)) * half
            face = rs.randint(0, 3, k)  # rear, left side, roof
            p[face == 0, 0] = half[0]
            p[face == 1, 1] = -half[1]
            p[face == 2, 2] = half[2]
            p += 0.003 * rs.standard_normal((k, 3))  # range noise
            p = p @ rot.T + shift
            lift = np.concatenate([np.arange(k), rs.randint(0, k, n - k)]) if k < n else None
            out[t, b] = p if lift is None else p[lift]
    return out


def _as_precision(net: TemporalCompletionNet, dtype: torch.dtype) -> TemporalCompletionNet:
    """The network as ``TemporalMethod`` runs it in ``dtype`` (the GRU memory stays fp32)."""
    import copy

    if dtype == torch.float32:
        return net
    m = copy.deepcopy(net).to(dtype).eval()
    m.gru.float()
    return m


def _outputs(net: TemporalCompletionNet, dtype: torch.dtype) -> np.ndarray:
    n = net.cfg.n_points
    x = torch.from_numpy(fixed_input(n, distinct=tuple(min(d, n) for d in (2048, 700, 300))))
    b = x.shape[1]
    box = typical_box(b) if net.cfg.box_input else None
    states = [TrackState() for _ in range(b)]
    with torch.no_grad():
        return np.stack([net.step(states, x[t].to(dtype), box=box).final.float().numpy()
                         for t in range(x.shape[0])])


def precision_cost(net: TemporalCompletionNet, dtype: torch.dtype) -> tuple[float, float]:
    """What ``dtype`` costs in accuracy against fp32, over three online steps of three
    tracklets of the fixed input (:func:`fixed_input`): the max |Δ| of an output coordinate
    (point by point, normalised frame) and the mean Chamfer distance ×10⁴ between the two
    outputs (which ignores the order of the points: FPS on rounded inputs may pick others)."""
    from kittishape.neighbours.search import chamfer_np

    ref = _outputs(net, torch.float32)
    got = _outputs(_as_precision(net, dtype), dtype)
    cd = [chamfer_np(a, b) for a, b in zip(ref.reshape(-1, *ref.shape[2:]),
                                           got.reshape(-1, *got.shape[2:]))]
    return float(np.abs(got - ref).max()), 1e4 * float(np.mean(cd))


def time_step(net: TemporalCompletionNet, batch: int, dtype: torch.dtype, reps: int = 3,
              workers: int = 0) -> float:
    """Milliseconds per object of an online step (window full) at a batch size: the median of
    ``reps`` timed rounds after two warm-up rounds.

    ``workers`` 0: one step per round on this thread (all torch threads); n ≥ 1: n steps of
    disjoint tracklets at once per round, on threads of one torch thread each, as
    ``complete`` runs a frame's batches (the round's wall time over its n · batch objects).
    """
    from concurrent.futures import ThreadPoolExecutor

    x = (torch.rand(batch, net.cfg.n_points, 3) - 0.5).to(dtype)
    box = typical_box(batch) if net.cfg.box_input else None
    states = [[TrackState() for _ in range(batch)] for _ in range(max(workers, 1))]

    def one(st: list[TrackState]) -> None:
        if workers and torch.get_num_threads() != 1:  # per thread: the caller's stays
            torch.set_num_threads(1)
        with torch.no_grad():
            net.step(st, x, box=box)

    ts = []
    with ThreadPoolExecutor(max(workers, 1)) as pool:
        for i in range(2 + reps):
            t = time.perf_counter()
            if workers:
                for f in [pool.submit(one, st) for st in states]:
                    f.result()
            else:
                one(states[0])
            if i >= 2:
                ts.append(time.perf_counter() - t)
    return float(np.median(ts)) / (len(states) * batch) * 1e3


def time_side_by_side(net: TemporalCompletionNet, batch: int, dtype: torch.dtype,
                      reps: int = 3, workers: int | None = None) -> float:
    """:func:`time_step` with ``workers`` steps side by side (None: the torch thread count)."""
    return time_step(net, batch, dtype, reps, workers or torch.get_num_threads())


def bench_model(net: TemporalCompletionNet, batches=(1, 8, 32), reps: int = 3,
                bf16: bool | None = None) -> list[dict]:
    """ms/object for each batch size and precision: one step on all torch threads, and
    steps side by side on one torch thread each (:func:`time_side_by_side`, how ``complete``
    runs the network); the FLOP floor (FLOPs / measured matmul peak) and, for bf16, the max
    point difference to fp32 on the fixed input. bf16 rows only where bf16 is fast here
    (``bf16`` None: detect)."""
    flops = model_flops(net, 1)
    rows = []
    fast = bf16_is_fast() if bf16 is None else bf16
    for prec, dtype in (("fp32", torch.float32), ("bf16", torch.bfloat16)):
        if dtype == torch.bfloat16 and not fast:
            continue  # no AMX / AVX512-BF16: bf16 would be far slower; nothing to report
        peak = matmul_peak(dtype)
        m = _as_precision(net, dtype)
        diff, cd = (0.0, 0.0) if dtype == torch.float32 else precision_cost(net, dtype)
        for b in batches:
            ms = time_step(m, b, dtype, reps)
            side = time_side_by_side(m, b, dtype, reps)
            floor = flops / peak * 1e3
            rows.append({"precision": prec, "batch": b, "ms_per_object": ms,
                         "side_by_side_ms": side, "flop_floor_ms": floor, "x_floor": ms / floor,
                         "x_floor_side": side / floor, "gflop_per_object": flops / 1e9,
                         "matmul_peak_gflops": peak / 1e9, "max_diff_vs_fp32": diff,
                         "cd_vs_fp32_x1e4": cd})
    return rows


def bench_crop(root: Path, seq: int, tracks: Path, frames: int = 30) -> dict:
    """Reading + cropping time per scan for every confident track box of a sequence (a frame's
    boxes together, as the pipeline crops)."""
    from kittishape.datasets.kitti_tracking import KittiTrackingSequence
    from kittishape.run.config import AB3DMOT_CAR_THRESHOLD
    from kittishape.tracking.frames import CropConfig, crop_boxes, normalise_crop
    from kittishape.tracking.tracklets import build_tracklets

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
        scan = s.scan(f)
        t_read += time.perf_counter() - t
        t = time.perf_counter()
        rows = by_frame.get(f, [])
        for r, crop in zip(rows, crop_boxes(scan, rows, s.calib, CropConfig())):
            normalise_crop(crop, r, CropConfig(), "b", rng)
            boxes += 1
        t_crop += time.perf_counter() - t
    n = max(len(scans), 1)
    return {"scans": len(scans), "boxes": boxes, "read_ms_per_scan": 1e3 * t_read / n,
            "crop_ms_per_scan": 1e3 * t_crop / n,
            "read_crop_ms_per_scan": 1e3 * (t_read + t_crop) / n}


_CHILD = """
import atexit, os, sys

def _peak():  # VmHWM: this process's own peak (ru_maxrss would count the parent's at fork)
    try:
        with open("/proc/self/status") as f:
            kb = next(int(ln.split()[1]) for ln in f if ln.startswith("VmHWM:"))
    except (OSError, StopIteration, ValueError):
        import resource
        kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    from kittishape import settings
    with open(os.environ[settings.PEAK_FILE], "w") as f:
        f.write(str(kb))

atexit.register(_peak)
sys.argv[0] = "kittishape"
from kittishape.cli.main import main
main()
"""


def run_complete(args: list[str]) -> tuple[float, float]:
    """``kittishape complete ARGS`` as a child process: (wall seconds, the child's peak resident
    memory in MB)."""
    with tempfile.TemporaryDirectory() as d, tempfile.TemporaryFile() as err:
        env = dict(os.environ, **{settings.PEAK_FILE: str(Path(d) / "peak")})
        t = time.perf_counter()
        p = subprocess.run([sys.executable, "-c", _CHILD, "complete", *args], env=env,
                           stdout=subprocess.DEVNULL, stderr=err, check=False)
        wall = time.perf_counter() - t
        if p.returncode != 0:
            err.seek(0)
            msg = err.read().decode(errors="replace").strip()[-500:]
            raise RuntimeError(f"complete failed ({p.returncode}): {msg}")
        peak_kb = float((Path(d) / "peak").read_text())
    return wall, peak_kb / 1024.0


def bench_end_to_end(net: TemporalCompletionNet | None, weights: Path | None,
                     methods=("temporal", "accumulate", "raw"), frames: int = 100,
                     cars: int = 24, seed: int = 3, precisions=("fp32",),
                     workdir: Path | None = None) -> tuple[list[dict], dict]:
    """The whole ``complete`` pipeline, one child process per method, on a dense simulated
    sequence made for the purpose (``kittishape simulate --frames F --cars C --seed S``).

    Args:
        net: an untrained network to run (a ``--preset``), saved to a temporary weights file;
            None: ``weights`` (None: the shipped ones).
        precisions: for a network's runs; bf16 only where it is fast (the caller checks).

    Returns:
        One row per run (seconds, boxes, frames, boxes/s, frames/s, ratio to the 10 Hz sensor,
        peak RSS, the network's own seconds and the pipeline's share) and the sequence's facts.
    """
    from kittishape.sim.sequence import simulate_sequence

    tmp = tempfile.TemporaryDirectory(prefix="kittishape-bench-") if workdir is None else None
    work = Path(tmp.name if tmp else workdir)
    try:
        root = work / "sim"
        t = time.perf_counter()
        simulate_sequence(root, 1, n_frames=frames, n_cars=cars, seed=seed)
        facts = {"frames": frames, "cars": cars, "seed": seed,
                 "simulate_s": time.perf_counter() - t}
        if net is not None:
            from kittishape.model.io import save_weights

            weights = work / "preset.safetensors"
            save_weights(net, weights, {"stage": 0, "note": "untrained (benchmark)"})
        rows = []
        for method in methods:
            network = capabilities(method).network  # weights, precision, the network's time
            for prec in (precisions if network else ("fp32",)):
                out = work / f"out_{method}_{prec}"
                args = ["--seq", "1", "--root", str(root), "--method", method, "--out", str(out),
                        "-q"]
                if network:
                    args += ["--precision", prec] + (["--weights", str(weights)] if weights
                                                     else [])
                wall, rss = run_complete(args)
                seq = out / "0001"
                run = json.loads((seq / "run.json").read_text())
                n_boxes = sum(1 for _ in open(seq / "frames.csv")) - 1
                scans = run["scans_read"] + run["bad_scans"]
                net_s = run["timings"].get("method_s", 0.0)
                rows.append({
                    "method": method, "precision": prec if network else "",
                    "seconds": wall, "boxes": n_boxes, "frames": scans,
                    "boxes_per_s": n_boxes / wall, "frames_per_s": scans / wall,
                    "x_sensor": scans / wall / SENSOR_HZ, "peak_rss_mb": rss,
                    "network_s": net_s if network else float("nan"),
                    "pipeline_share": (wall - net_s) / net_s if network and net_s
                    else float("nan"),
                })
        return rows, facts
    finally:
        if tmp is not None:
            tmp.cleanup()


def load_net(weights: Path | None = None, preset: str | None = None) -> TemporalCompletionNet:
    """An untrained network of a preset (``--preset``), else the weights' [the shipped]."""
    if preset is not None:
        from kittishape.model.config import PRESETS

        return TemporalCompletionNet(PRESETS[preset]).eval()
    from kittishape.methods.temporal import default_weights
    from kittishape.model.io import load_weights

    return load_weights(weights or default_weights())[0]


def model_info(net: TemporalCompletionNet) -> str:
    """``kittishape model-info``: the config, parameters per part and FLOPs per object."""
    lines = [json.dumps(net.cfg.to_dict(), indent=1)]
    lines += [f"{k:32s} {v:>12,}" for k, v in net.parameter_count().items()]
    lines.append(f"{'GFLOP per object (one online step)':32s} {model_flops(net) / 1e9:12.2f}")
    return "\n".join(lines)


def benchmark(weights: Path | None, preset: str | None, root: Path | None, seq: int,
              tracks: Path | None, batches: tuple[int, ...], reps: int, model: bool, e2e: bool,
              e2e_frames: int, e2e_cars: int, e2e_methods: tuple[str, ...]):
    """``kittishape benchmark``: yields its report block by block, as each part is measured."""
    import pandas as pd

    def table(rows):
        return pd.DataFrame(rows).to_string(index=False, float_format=lambda v: f"{v:.2f}")

    fast = bf16_is_fast()
    yield (f"torch {torch.__version__}, {torch.get_num_threads()} threads, "
           f"OMP_WAIT_POLICY={settings.omp_wait_policy()}, bf16 "
           f"{'fast (AMX / AVX512-BF16)' if fast else 'slow here: fp32 only'}")
    torch_net = load_net(weights, preset) if model or (e2e and preset) else None
    if model:
        counts = torch_net.parameter_count()
        yield "parameters: " + ", ".join(f"{k} {v:,}" for k, v in counts.items())
        yield table(bench_model(torch_net, batches, reps, fast))
        yield ("ms_per_object: one step on all threads; side_by_side_ms: one step per "
               "thread at once, one torch thread each (as `complete` runs its batches)")
        yield ("x_floor(_side): ms per object over the FLOP floor; max_diff_vs_fp32: max "
               "output coordinate difference to fp32 (normalised units), cd_vs_fp32_x1e4: "
               "Chamfer distance x1e4 to the fp32 output, both on the fixed input")
    if e2e:
        rows, facts = bench_end_to_end(torch_net if preset else None, weights, e2e_methods,
                                       e2e_frames, e2e_cars,
                                       precisions=("fp32", "bf16") if fast else ("fp32",))
        yield (f"end to end: kittishape complete on a simulated sequence of "
               f"{facts['frames']} frames, {facts['cars']} cars (seed {facts['seed']}), "
               "one process per run")
        yield table(rows)
        yield (f"x_sensor: frames/s over the {SENSOR_HZ:.0f} Hz sensor; pipeline_share: (total - "
               "network) / network for temporal")
    if root is not None:
        r = bench_crop(root, seq, tracks if tracks else root / "training" / "tracker" / "data_0")
        yield (f"read + crop: {r['read_crop_ms_per_scan']:.1f} ms/scan (read "
               f"{r['read_ms_per_scan']:.1f}, crop {r['crop_ms_per_scan']:.1f}; "
               f"{r['boxes']} boxes in {r['scans']} scans)")
