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


def sim_report(real_root: Path, real_seq: int = 12, real_tracks: Path | None = None,
               real_frames: int = 30, object_root: Path | None = None,
               sim_root: Path | None = None, sim_seq: int = 17) -> str:
    """``kittishape sim-report``: points per car box by distance and tracker errors, a
    simulated sequence [the embedded one] next to real KITTI."""
    from kittishape.sim.embedded import embedded_root

    sim_root = sim_root or embedded_root(sim_seq)
    tables = {f"real {real_seq:04d}": box_points_sequence(real_root, real_seq, real_frames)}
    if object_root is not None:
        tables["real object"] = box_points_object(object_root)
    tables[f"sim {sim_seq:04d}"] = box_points_sequence(sim_root, sim_seq)
    lines = ["Points per Car box (no margin) by distance [m]: median, number of boxes",
             by_distance(tables).to_string(float_format=lambda v: f"{v:.0f}")]
    rs = KittiTrackingSequence(real_root, "training", real_seq)
    ss = KittiTrackingSequence(sim_root, "training", sim_seq)
    rows = {}
    if real_tracks is not None:
        gt = [r for r in rs.tracks("gt") if r.frame < real_frames]
        rows[f"real {real_seq:04d} AB3DMOT"] = tracker_errors(
            gt, [r for r in rs.tracks(real_tracks) if r.frame < real_frames])
    rows[f"sim {sim_seq:04d} tracker"] = tracker_errors(ss.tracks("gt"), ss.tracks(None))
    lines += ["\nTracker error vs ground truth (tracks with mean score >= 3.24)",
              pd.DataFrame(rows).T.to_string(float_format=lambda v: f"{v:.3f}")]
    return "\n".join(lines)


def write_gallery(out: Path, count: int = 36, seed: int = 0) -> str:
    """``kittishape gallery``: a PNG of ``count`` generated cars; returns what it drew."""
    from collections import Counter

    from kittishape.figures.render import gallery_figure, save_png
    from kittishape.sim.shapes import generate_car

    cars = [generate_car(seed + k) for k in range(count)]
    save_png(gallery_figure(cars, 6), out)
    return f"{count} cars -> {out}: " + ", ".join(
        f"{k} {v}" for k, v in sorted(Counter(c.style for c in cars).items()))
