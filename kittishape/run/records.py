"""The record of one track at one frame (a row of ``frames.csv``) and a completed frame's PLYs.

Statuses: ``ok`` (completed), ``too_few_points`` (crop below ``--min-points``), ``no_scan`` (no
scan file for a tracked frame), ``bad_scan`` (the scan is unreadable or corrupt; ``reason``
says why), ``bad_box`` (a box too small to normalise, ``reason``: its diagonal). The alignment
columns: ``align_r*`` is the rotation vector [rad], ``align_t*`` the translation [normalised
units], canonical = R · tracker_normalised + t. ``net_*`` is the method's own refined box
before its pose gate (:mod:`kittishape.methods.pose_gate`), ``gate`` the gate's decision.

PLYs per completed frame, in ``TTTT/``: ``FFFFFF.ply`` (normalised canonical object frame),
``FFFFFF_velo.ply`` (velodyne frame, refined pose), ``FFFFFF_obs.ply`` (the observed crop's
distinct points, normalised tracker-box frame) and, with oxts, ``FFFFFF_world.ply``.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from kittishape.formats.kitti import Calib, TrackRow
from kittishape.formats.ply import write_ply
from kittishape.geometry.alignment import alignment_box
from kittishape.geometry.boxes import matrix_to_rotvec, rect_pose_to_box
from kittishape.methods import Completion
from kittishape.tracking.extent import ExtentConfig, grown_box
from kittishape.tracking.frames import NormalisedFrame
from kittishape.tracking.tracklets import Tracklet

FRAME_COLUMNS = [
    "track_id", "tracklet", "type", "frame", "status", "n_points", "score", "h", "w", "l", "x",
    "y", "z", "ry", "ref_x", "ref_y", "ref_z", "ref_ry", "ref_l", "align_rx", "align_ry",
    "align_rz", "align_tx", "align_ty", "align_tz", "cd_gt_x1e4", "ply", "ply_velo", "reason",
    "net_x", "net_y", "net_z", "net_ry", "gate",
    "quality", "expected_cd_x1e4",  # kittishape fuse puts them on the records (products/)
]
STATUSES = ("ok", "too_few_points", "no_scan", "bad_scan", "bad_box")


def record(tl: Tracklet, r: TrackRow, status: str, n: int, reason: str = "") -> dict:
    """A frame's record before completion: the tracker's box, NaN for what is not known."""
    return {
        "track_id": tl.track_id, "tracklet": tl.key, "type": r.type, "frame": r.frame,
        "status": status, "n_points": n, "score": r.score, "h": r.h, "w": r.w, "l": r.l,
        "x": r.x, "y": r.y, "z": r.z, "ry": r.ry, "ref_x": math.nan, "ref_y": math.nan,
        "ref_z": math.nan, "ref_ry": math.nan, "ref_l": math.nan,
        **{f"align_{c}": math.nan for c in ("rx", "ry", "rz", "tx", "ty", "tz")},
        "cd_gt_x1e4": math.nan, "ply": "", "ply_velo": "", "reason": reason,
        "net_x": math.nan, "net_y": math.nan, "net_z": math.nan, "net_ry": math.nan,
        "gate": "",
    }


def write_output(track_dir: Path, tl: Tracklet, nf: NormalisedFrame, comp: Completion,
                 calib: Calib, ego: np.ndarray | None, extent: ExtentConfig | None = None
                 ) -> tuple[dict, np.ndarray, np.ndarray]:
    """Write a completed frame's PLYs into ``track_dir``; returns its record and the float32
    points of the output and the observed crop (what the PLYs hold). ``extent``: the refined
    boxes grow to the scan's points (:func:`refined_box`)."""
    d = track_dir
    name = f"{nf.frame:06d}"
    points = np.ascontiguousarray(comp.points, dtype="<f4")
    observed = np.ascontiguousarray(nf.observed, dtype="<f4")
    write_ply(d / f"{name}.ply", points, ("kittishape normalised canonical object frame",))
    write_ply(d / f"{name}_obs.ply", observed,
              ("kittishape observed crop, normalised tracker-box frame",))
    velo = nf.to_velo(comp.to_tracker_frame())
    write_ply(d / f"{name}_velo.ply", velo, ("kittishape velodyne frame",))
    if ego is not None and nf.frame < len(ego):
        world = velo @ ego[nf.frame, :3, :3].T + ego[nf.frame, :3, 3]
        write_ply(d / f"{name}_world.ply", world, ("kittishape world frame (oxts)",))
    rec = record(tl, nf.row, "ok", nf.n_observed)
    rec.update(refined_box(nf, comp, calib, extent))
    if comp.network_pose is not None:  # the method's own box, before its gate
        own = Completion(comp.points[:0], *comp.network_pose)
        net = refined_box(nf, own, calib, extent)
        rec.update({f"net_{k[4:]}": net[k] for k in ("ref_x", "ref_y", "ref_z", "ref_ry")})
    rec["gate"] = comp.decision
    rv = matrix_to_rotvec(comp.rotation)
    for k, axis in enumerate("xyz"):
        rec[f"align_r{axis}"] = float(rv[k])
        rec[f"align_t{axis}"] = float(comp.translation[k])
    rec["ply"] = f"{d.name}/{name}.ply"
    rec["ply_velo"] = f"{d.name}/{name}_velo.ply"
    return rec, points, observed


def refined_box(nf: NormalisedFrame, comp: Completion, calib: Calib,
                extent: ExtentConfig | None = None) -> dict:
    """Tracker box composed with the inverse of the predicted alignment (camera coords), its
    ends then moved out to the scan's points where ``extent`` is given and the frame measured
    them (:func:`kittishape.tracking.extent.grown_box`): ``ref_x, ref_y, ref_z, ref_ry,
    ref_l``."""
    box, length = grown_box(alignment_box(comp.rotation, comp.translation, nf.scale), nf.span,
                            nf.row, nf.n_observed, nf.length, extent)
    x, yc, z, ry = rect_pose_to_box(calib.velo_to_rect @ nf.obj_to_velo @ box)
    return {"ref_x": x, "ref_y": yc + nf.row.h / 2, "ref_z": z, "ref_ry": ry, "ref_l": length}
