"""Realism checks: simulated sequences against real KITTI, side by side.

- points per Car box versus distance (ground-truth boxes, no margin, no ground removal);
- tracker error versus ground truth (centre error, heading error, 180° flips), matching each
  tracker box to the nearest ground-truth Car of the same frame within 2 m.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd

from kittishape.datasets.kitti_tracking import KittiTrackingSequence
from kittishape.formats.kitti import TrackRow, read_calib, read_object_label, read_velodyne
from kittishape.tracking.frames import CropConfig, crop_box

BINS = [0, 10, 20, 30, 40, 50, 60, 80]
_NO_MARGIN = CropConfig(margin=0.0, ground=0.0)


def box_points_sequence(root: Path, seq: int, frames: int | None = None) -> pd.DataFrame:
    """(distance m, points) of every ground-truth Car box of a tracking sequence."""
    s = KittiTrackingSequence(root, "training", seq)
    have = set(s.scan_frames[:frames] if frames else s.scan_frames)
    rows = [r for r in s.tracks("gt") if r.type == "Car" and r.frame in have]
    out, scans = [], {}
    for r in rows:
        if r.frame not in scans:
            scans = {r.frame: s.scan(r.frame)[:, :3]}
        obj, _, _ = crop_box(scans[r.frame], r, s.calib, _NO_MARGIN)
        out.append({"distance": math.hypot(r.x, r.z), "points": len(obj)})
    return pd.DataFrame(out, columns=["distance", "points"])


def box_points_object(root: Path) -> pd.DataFrame:
    """(distance, points) of the Car boxes of object-benchmark frames (``label_2/``)."""
    out = []
    for lab in sorted((Path(root) / "label_2").glob("*.txt")):
        calib = read_calib(Path(root) / "calib" / lab.name)
        scan = read_velodyne(Path(root) / "velodyne" / f"{lab.stem}.bin")[:, :3]
        for r in read_object_label(lab):
            if r.type == "Car":
                obj, _, _ = crop_box(scan, r, calib, _NO_MARGIN)
                out.append({"distance": math.hypot(r.x, r.z), "points": len(obj)})
    return pd.DataFrame(out, columns=["distance", "points"])


def by_distance(tables: dict[str, pd.DataFrame]) -> pd.DataFrame:
    """Median and count of points per box in distance bins, one column pair per source."""
    cols = {}
    for name, t in tables.items():
        cut = pd.cut(t.distance, BINS)
        g = t.groupby(cut, observed=False).points
        cols[(name, "median")] = g.median()
        cols[(name, "boxes")] = g.size()
    return pd.DataFrame(cols)


def tracker_errors(gt: list[TrackRow], trk: list[TrackRow], min_score: float = 3.24
                   ) -> dict[str, float]:
    """Centre / heading error of confident tracker boxes matched to ground truth (≤ 2 m)."""
    by_frame: dict[int, list[TrackRow]] = {}
    for r in gt:
        if r.type == "Car":
            by_frame.setdefault(r.frame, []).append(r)
    scores: dict[int, list[float]] = {}
    for r in trk:
        scores.setdefault(r.track_id, []).append(r.score)
    keep = {k for k, v in scores.items() if np.mean(v) >= min_score}
    centre, heading, flips, dists = [], [], 0, []
    for r in trk:
        cands = by_frame.get(r.frame, [])
        if r.track_id not in keep or not cands:
            continue
        g = min(cands, key=lambda g: math.hypot(g.x - r.x, g.z - r.z))
        d = math.hypot(g.x - r.x, g.y - r.y, g.z - r.z)
        if d > 2.0:
            continue
        dh = (r.ry - g.ry + math.pi) % (2 * math.pi) - math.pi
        if abs(dh) > math.pi / 2:
            flips += 1
            dh = (dh + math.pi) % (2 * math.pi) - math.pi
        centre.append(d)
        heading.append(abs(math.degrees(dh)))
        dists.append(math.hypot(g.x, g.z))
    n = len(centre)
    return {"matched_boxes": n, "centre_err_mean_m": float(np.mean(centre)) if n else math.nan,
            "centre_err_median_m": float(np.median(centre)) if n else math.nan,
            "heading_err_median_deg": float(np.median(heading)) if n else math.nan,
            "flips_180": flips, "mean_distance_m": float(np.mean(dists)) if n else math.nan}
