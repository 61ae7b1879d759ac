"""Realistic 3D-tracker output from ground-truth boxes (AB3DMOT's error profile).

Calibrated on real AB3DMOT (PointRCNN) tracks of KITTI sequence 0012 against its ground truth:
centre errors of 0.08–0.2 m that grow with distance and shrink with point count, ~1–2° heading
noise, occasional 180° heading flips on far, low-score frames, a few % of size error, dropped
frames, and tracks split into two ids around a gap. ``kittishape sim-report`` measures the same
statistics on real and simulated sequences side by side.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from kittishape.formats.kitti import TrackRow


@dataclass(frozen=True)
class TrackerNoise:
    centre_sigma: float = 0.035  # metres at 0 m …
    centre_sigma_per_m: float = 0.0008  # … growing with range
    heading_sigma_deg: float = 1.5
    size_sigma: float = 0.03  # relative
    # a box looser than the body (mirrors, bumpers, roof loads inside a label box): each axis
    # enlarged by a factor uniform in [1, 1 + slack]; (0, 0, 0) draws nothing (training only)
    box_slack: tuple[float, float, float] = (0.0, 0.0, 0.0)
    flip_prob_far: float = 0.15  # per frame, beyond flip_range with few points
    flip_range: float = 35.0
    drop_prob: float = 0.04  # a detection missed (the tracker then skips the frame)
    split_prob: float = 0.2  # a track split into two ids with a gap
    min_points: int = 5  # no detection below this


def score_for(n_points: int, rng: np.random.Generator) -> float:
    """An AB3DMOT-like confidence: ~1–3 for a handful of points, ~8–13 for hundreds."""
    return float(1.2 * math.log1p(n_points) + rng.normal(0.0, 0.8))


def simulate_tracks(gt: list[TrackRow], n_points: dict[tuple[int, int], int], seed: int,
                    noise: TrackerNoise = TrackerNoise(), first_id: int = 1000
                    ) -> tuple[list[TrackRow], dict[int, int]]:
    """Turn ground-truth rows into tracker rows.

    Args:
        gt: ground-truth rows (camera coordinates), any order.
        n_points: lidar points on each (track_id, frame).

    Returns:
        tracker rows and the map tracker id → ground-truth id.
    """
    rng = np.random.default_rng(seed)
    out: list[TrackRow] = []
    id_map: dict[int, int] = {}
    next_id = first_id
    by_track: dict[int, list[TrackRow]] = {}
    for r in sorted(gt, key=lambda r: (r.track_id, r.frame)):
        by_track.setdefault(r.track_id, []).append(r)
    for tid, rows in by_track.items():
        split_at = None
        if len(rows) > 12 and rng.random() < noise.split_prob:
            split_at = int(rng.integers(4, len(rows) - 8))
            gap = int(rng.integers(3, 8))
        cur = next_id
        next_id += 1
        id_map[cur] = tid
        bias = rng.normal(0.0, 0.5, 3)  # a per-track systematic part, as real detectors have
        for k, r in enumerate(rows):
            if split_at is not None and k == split_at:
                cur = next_id
                next_id += 1
                id_map[cur] = tid
            if split_at is not None and split_at <= k < split_at + gap:
                continue
            n = n_points.get((tid, r.frame), 0)
            if n < noise.min_points or rng.random() < noise.drop_prob:
                continue
            d = math.hypot(r.x, r.z)
            sig = (noise.centre_sigma + noise.centre_sigma_per_m * d) * (1.0 + 3.0 / math.sqrt(n))
            dx, dy, dz = (rng.normal(0.0, sig, 3) + bias * sig) * (1.0, 0.4, 1.0)
            ry = r.ry + math.radians(rng.normal(0.0, noise.heading_sigma_deg))
            score = score_for(n, rng)
            if d > noise.flip_range and n < 60 and rng.random() < noise.flip_prob_far:
                ry += math.pi
                score = min(score, 3.0)
            ry = (ry + math.pi) % (2 * math.pi) - math.pi
            s = np.exp(rng.normal(0.0, noise.size_sigma, 3))
            out.append(replace(r, track_id=cur, x=r.x + dx, y=r.y + dy, z=r.z + dz, ry=ry,
                               h=r.h * s[0], w=r.w * s[1], l=r.l * s[2], score=score))
    out.sort(key=lambda r: (r.frame, -r.track_id))
    return out, id_map
