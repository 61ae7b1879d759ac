"""Fit the pose gate's thresholds on one real sequence and confirm them on the other.

From one ``complete`` run whose gate lets every box through (``PoseGate(min_points=0,
yaw_min_points=0, max_dims=None)``: each box's network pose in ``net_*``, and whether its input
was upright in ``gate``: ``fused`` upright, ``network`` tilted), the boxes any gate setting
would give are recomputed exactly (:func:`gate_boxes`: the gate is linear in the centre and,
about the box's vertical, in the heading), so a grid of settings costs no network runs.

The criterion, on the fit sequence: among the settings for which every crop-points bin with at
least ``min_bin`` boxes has mean and median errors not above the tracker's (the issue's
"never hurts"), the lowest pooled mean error; a tie goes to the more cautious setting (the
higher threshold, the smaller weight). First ``min_points`` (the centre's floor: the centre
error), then ``yaw_min_points`` and ``yaw_weight`` (the heading: the yaw error) with it. The
chosen setting is then scored on the other sequence by the same test.
"""

from __future__ import annotations

import itertools

import numpy as np
import pandas as pd

from kittishape.research.eval_boxes import POINT_BINS, bin_of, box_errors
from kittishape.tracking.smoother import axial

MIN_POINTS = (0, 5, 10, 20, 30, 40)
YAW_MIN_POINTS = (0, 10, 20, 30, 40, 50, 70, 100, 150)
YAW_WEIGHTS = (0.25, 0.5, 0.75, 1.0)


def gate_boxes(m: pd.DataFrame, min_points: int, yaw_min_points: int, yaw_weight: float,
               centre_weight: float = 1.0) -> pd.DataFrame:
    """The boxes (``x, y, z, ry``, KITTI bottom centre) a gate with these settings gives, from
    the matched rows of an ungated run (tracker box in ``x…ry``, network box in ``net_*``,
    ``gate`` = ``fused`` where the input was upright): what
    :func:`kittishape.methods.pose_gate.gate_poses` gives (checked in the tests)."""
    n = m.n_points.to_numpy()
    up = (m.gate == "fused").to_numpy()
    keep = up & (n < min_points)
    out = pd.DataFrame({c: m[f"net_{c}"].to_numpy(np.float64) for c in ("x", "y", "z", "ry")},
                       index=m.index)
    for c in ("x", "y", "z"):
        trk = m[c].to_numpy(np.float64)
        # camera y is the vertical: an upright box keeps the tracker's height
        fused = trk if c == "y" else trk + centre_weight * (out[c].to_numpy() - trk)
        out[c] = np.where(keep, trk, np.where(up, fused, out[c]))
    ry = m.ry.to_numpy(np.float64)
    w = np.where(n >= yaw_min_points, yaw_weight, 0.0)
    fused = ry + w * axial(out.ry.to_numpy() - ry)
    out["ry"] = np.where(keep, ry, np.where(up, fused, out.ry))
    return out


def _errors(m: pd.DataFrame, boxes: pd.DataFrame) -> pd.DataFrame:
    cols = m.copy()
    cols[["x_", "y_", "z_", "ry_"]] = boxes[["x", "y", "z", "ry"]].to_numpy()
    return box_errors(cols, "x_", "y_", "z_", "ry_")


def _score(m: pd.DataFrame, err: pd.DataFrame, trk: pd.DataFrame, metric: str,
           min_bin: int) -> tuple[float, bool]:
    """Pooled mean of ``metric``, and whether every bin with ``min_bin`` boxes (and the whole)
    has mean and median not above the tracker's."""
    bins = bin_of(m.n_points, POINT_BINS)
    ok = True
    for b in [None, *(x[-1] for x in POINT_BINS)]:
        k = np.ones(len(m), bool) if b is None else (bins == b).to_numpy()
        if k.sum() < min_bin:
            continue
        e, t = err[metric].to_numpy()[k], trk[metric].to_numpy()[k]
        ok &= bool(e.mean() <= t.mean() and np.median(e) <= np.median(t))
    return float(err[metric].mean()), ok


def fit_gate(matched: dict[str, pd.DataFrame], min_bin: int = 30) -> pd.DataFrame:
    """Fit on each sequence, confirm on each other one.

    Args:
        matched: sequence name → the matched rows of an ungated run
            (:func:`kittishape.research.eval_boxes.match_boxes` on its frames.csv).

    Returns:
        One row per (fit sequence, confirming sequence, parameter group): the chosen
        setting, the tracker's and the gated pooled error on both, and whether the
        confirming sequence passes the test.
    """
    trk = {s: _errors(m, m[["x", "y", "z", "ry"]]) for s, m in matched.items()}
    rows = []
    for fit, m in matched.items():
        best_c = None
        for mp in sorted(MIN_POINTS, reverse=True):  # cautious first: ties keep it
            err = _errors(m, gate_boxes(m, mp, 0, 0.0))
            score, ok = _score(m, err, trk[fit], "centre_m", min_bin)
            if ok and (best_c is None or score < best_c[1]):
                best_c = (mp, score)
        # where no setting passes on the fit sequence, the most cautious one is reported
        mp = best_c[0] if best_c else max(MIN_POINTS)
        best_y = None
        for ymp, w in itertools.product(sorted(YAW_MIN_POINTS, reverse=True), YAW_WEIGHTS):
            err = _errors(m, gate_boxes(m, mp, ymp, w))
            score, ok = _score(m, err, trk[fit], "yaw_deg", min_bin)
            if ok and (best_y is None or score < best_y[2]):
                best_y = (ymp, w, score)
        ymp, w = (best_y[0], best_y[1]) if best_y else (max(YAW_MIN_POINTS), 0.0)
        for other, mo in matched.items():
            if other == fit:
                continue
            for group, metric, setting in (
                    ("centre", "centre_m", f"min_points {mp}"),
                    ("heading", "yaw_deg", f"yaw_min_points {ymp}, yaw_weight {w}")):
                e_fit = _errors(m, gate_boxes(m, mp, ymp, w))
                e_oth = _errors(mo, gate_boxes(mo, mp, ymp, w))
                s_oth, ok = _score(mo, e_oth, trk[other], metric, min_bin)
                passed = (best_c if group == "centre" else best_y) is not None
                rows.append({"fit": fit, "confirm": other, "group": group, "setting": setting,
                             "passes_on_fit": passed,
                             "fit_tracker": float(trk[fit][metric].mean()),
                             "fit_gated": float(e_fit[metric].mean()),
                             "confirm_tracker": float(trk[other][metric].mean()),
                             "confirm_gated": s_oth, "confirmed": ok})
    return pd.DataFrame(rows)
