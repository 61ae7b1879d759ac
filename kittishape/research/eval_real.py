"""Refined boxes on real KITTI tracks against ``label_02``: does a method beat the tracker's pose?

Each method runs through :class:`kittishape.run.pipeline.CompletionPipeline` (the ``complete``
command's code, default settings: AB3DMOT's Car score filter, crops, gaps) into a temporary
folder. Every completed frame (status ``ok``) is matched to the ``label_02`` Car box of the same
frame whose centre is nearest the *tracker* box's, within ``max_dist`` metres; matching by the
tracker box makes every method answer for the same boxes. Errors against that box:

- centre: distance between the geometric box centres (camera coordinates, each box's own h),
  and in the ground plane (``bev``: x, z only);
- yaw: |Δry| folded to [0°, 90°] (a box is symmetric under a 180° turn; the real tracker flips
  a few far boxes, counted in ``flips``).
"""

from __future__ import annotations

import math
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

from kittishape.methods.base import CompletionMethod


def _yaw_err_deg(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    d = (np.asarray(a) - np.asarray(b) + math.pi) % (2 * math.pi) - math.pi
    flip = np.abs(d) > math.pi / 2
    d = np.where(flip, (d + 2 * math.pi) % (2 * math.pi) - math.pi, d)
    return np.degrees(np.abs(d)), flip


def match_to_labels(frames: pd.DataFrame, labels: list, max_dist: float = 2.0) -> pd.DataFrame:
    """Pair each ``ok`` row of a ``frames.csv`` with its nearest label_02 Car box.

    Returns:
        The matched rows with ``gt_x, gt_yc, gt_z, gt_ry`` (geometric centre, camera frame).
    """
    by_frame: dict[int, list] = {}
    for r in labels:
        if r.type == "Car":
            by_frame.setdefault(r.frame, []).append(r)
    out = []
    for r in frames[frames.status == "ok"].itertuples(index=False):
        cands = by_frame.get(int(r.frame), [])
        if not cands:
            continue
        yc = r.y - r.h / 2
        d = [math.dist((g.x, g.y - g.h / 2, g.z), (r.x, yc, r.z)) for g in cands]
        k = int(np.argmin(d))
        if d[k] <= max_dist:
            g = cands[k]
            out.append({**r._asdict(), "gt_x": g.x, "gt_yc": g.y - g.h / 2, "gt_z": g.z,
                        "gt_ry": g.ry})
    return pd.DataFrame(out)


def _errors(m: pd.DataFrame, x: str, y: str, z: str, h_col: str, ry: str) -> dict[str, float]:
    yc = m[y] - m[h_col] / 2
    centre = np.sqrt((m[x] - m.gt_x) ** 2 + (yc - m.gt_yc) ** 2 + (m[z] - m.gt_z) ** 2)
    bev = np.sqrt((m[x] - m.gt_x) ** 2 + (m[z] - m.gt_z) ** 2)
    yaw, flip = _yaw_err_deg(m[ry], m.gt_ry)
    return {"matched": len(m), "centre_mean_m": float(centre.mean()),
            "centre_median_m": float(np.median(centre)), "centre_bev_mean_m": float(bev.mean()),
            "yaw_mean_deg": float(yaw.mean()),
            "yaw_median_deg": float(np.median(yaw)), "flips": int(flip.sum())}


def real_pose_table(root: Path, tracks: str, methods: dict[str, CompletionMethod],
                    seq: int = 12, frames: tuple[int, int] | None = None, seed: int = 0,
                    max_dist: float = 2.0, n_points: int = 2048, note=None) -> pd.DataFrame:
    """Rows ``tracker`` and one per method: matched boxes, centre and yaw errors (mean, median).

    Args:
        root: KITTI tracking root (``training/velodyne/SSSS`` …, ``label_02``).
        tracks: tracker output (as ``complete --tracks``).
        n_points: points per cropped frame (the network's input size).
    """
    from kittishape.datasets.kitti_tracking import KittiTrackingSequence
    from kittishape.run.config import PipelineConfig
    from kittishape.run.pipeline import CompletionPipeline
    from kittishape.tracking.frames import CropConfig

    labels = KittiTrackingSequence(Path(root), "training", seq).tracks("gt")
    rows: dict[str, dict] = {}
    with tempfile.TemporaryDirectory(prefix="kittishape-real-") as tmp:
        for name, method in methods.items():
            built = method.config()  # its weights are recorded as the run's
            w = built.get("weights")
            cfg = PipelineConfig(seq=seq, root=str(root), tracks=str(tracks),
                                 out=str(Path(tmp) / name.replace(":", "-")),
                                 method=name.split(":")[0], frames=frames, seed=seed,
                                 weights=str(w) if w else None,
                                 offline=bool(built.get("offline", False)),
                                 crop=CropConfig(n_points=n_points))
            summary = CompletionPipeline(cfg, quiet=True, method=method).run()
            m = match_to_labels(pd.read_csv(summary.out_dir / "frames.csv"), labels, max_dist)
            if m.empty:
                from kittishape.errors import UserError

                raise UserError(f"sequence {seq:04d}: no completed box within {max_dist} m of "
                                "a label_02 Car box")
            if not rows:  # matching is by the tracker's box: the same for every method
                rows["tracker"] = _errors(m, "x", "y", "z", "h", "ry")
            rows[name] = _errors(m, "ref_x", "ref_y", "ref_z", "h", "ref_ry")
            if note:
                note(f"real {seq:04d}: {name} done ({len(m)} matched boxes)")
    return pd.DataFrame(rows).T
