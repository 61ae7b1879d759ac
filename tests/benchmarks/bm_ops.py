"""Per-op timings at the network's shapes; a script, never a test:
``python -m tests.benchmarks.bm_ops``.

Clouds are points on the visible faces of a car-sized box (the network's inputs and outputs look
like that), not a uniform cube. Each figure is the median of ``--reps`` timed calls after one
warm-up call, in milliseconds per call (whole batch).
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import torch

from kittishape.ops import ball_query, chamfer_distance, furthest_point_sample, knn_indices
from kittishape.ops.chamfer import chamfer_np
from tests.helpers import car as car_cloud  # the tests' car-like clouds


def timeit(fn: Callable[[], object], reps: int) -> float:
    fn()
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return 1e3 * statistics.median(ts)


def cases(batches: tuple[int, ...]) -> list[tuple[str, int, Callable[[], Callable[[], object]]]]:
    out = []
    for b in batches:
        def knn(b=b):
            p = car_cloud(b, 2048, 0)
            return lambda: knn_indices(p, p, 9)

        def ball(b=b, m=512):
            c, p = car_cloud(b, 2048, 1), car_cloud(b, m, 2)
            return lambda: ball_query(c, p, 0.08, 8)

        def ball_w(b=b):
            return ball(b, 1024)

        def cd(b=b, n=2048):
            x, y = car_cloud(b, n, 3), car_cloud(b, 2048, 4)
            return lambda: chamfer_distance(x, y)

        def cd_r(b=b):
            return cd(b, 1792)

        def fps(b=b):
            p = car_cloud(b, 2048, 5)
            p[:, 1500:] = p[:, :548]  # lifted input: repeats
            return lambda: furthest_point_sample(p, 1024)

        out += [("knn graph 2048x2048 k=9", b, knn), ("ball 2048 vs 512 k=8", b, ball),
                ("ball 2048 vs 1024 k=8", b, ball_w), ("chamfer 2048 vs 2048", b, cd),
                ("chamfer 1792 vs 2048", b, cd_r), ("fps 2048 -> 1024", b, fps)]

    def cd_np():
        x, y = car_cloud(2, 2048, 6).double().numpy()
        return lambda: chamfer_np(x, y)

    out.append(("chamfer_np 2048 vs 2048 (fp64)", 1, cd_np))
    for n in (1792, 2048):
        def train(n=n):
            x, y = car_cloud(16, n, 7), car_cloud(16, 2048, 8)

            def run():
                xg = x.clone().requires_grad_(True)
                yg = y.clone().requires_grad_(True)
                chamfer_distance(xg, yg).mean().backward()
            return run
        out.append((f"chamfer fwd+bwd {n} vs 2048 (train)", 16, train))
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--batches", default="1,8,32")
    ap.add_argument("--only", default="", help="substring of the case names to run")
    a = ap.parse_args()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; median of {a.reps}")
    for name, b, make in cases(tuple(int(x) for x in a.batches.split(","))):
        if a.only and a.only not in name:
            continue
        ms = timeit(make(), a.reps)
        print(f"{name:38s} B={b:<3d} {ms:9.2f} ms  {ms / b:8.2f} ms/object", flush=True)


if __name__ == "__main__":
    main()
