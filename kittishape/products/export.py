"""``kittishape export``: a fused run's products in other tools' formats, with a manifest.

Formats (``OUT/`` is written whole into a temporary folder beside it and renamed into place,
so it appears complete or not at all; an existing ``OUT`` is replaced only with
``overwrite``):

- ``ply``: per tracklet ``SSSS/TTTT/shape.ply`` and ``mesh.ply`` in the canonical object frame
  in metres (box centre, x heading, z up), and per kept output ``FFFFFF_shape_velo.ply`` /
  ``FFFFFF_mesh_velo.ply``, the same placed in that frame's velodyne frame (the alignment's
  box: where the shape was completed; frames.csv's grown box ``ref_*`` / ``ref_l`` moves the
  box alone, :mod:`kittishape.tracking.extent`);
- ``obj``: the meshes alone as Wavefront OBJ, ``mesh.obj`` and ``FFFFFF_mesh_velo.obj``;
- ``npz``: ``SSSS_TTTT.npz`` per tracklet (:mod:`kittishape.formats.npz`);
- ``pcn-kitti``: PCN's KITTI layout (:mod:`kittishape.formats.pcn_kitti`): each kept output's
  crop (velodyne frame) and its box's 8 corners (the box our network normalised the crop by:
  the alignment's, the tracker's size), the tracklets' id lists, PoinTr's ``KITTI.json``, so
  that PCN, PoinTr (and GRNet) run on the same crops in the same frame;
- ``npz``'s ``refined_boxes`` are frames.csv's grown boxes (``ref_l`` their length).

``manifest.csv`` (and ``manifest.parquet`` with pyarrow) lists every exported output and
tracklet (:mod:`kittishape.formats.manifest`). ``min_quality`` keeps the outputs whose
quality reaches it, and the tracklets with at least one such output (their fused shape and
mesh; the tracklet's own quality is in the manifest).

Each frame's pose (its canonical normalised frame → velodyne) is recovered from the run's own
files: ``FFFFFF_velo.ply`` is ``FFFFFF.ply`` through that affine map, point for point, so a
least-squares fit gives it exactly (to float32 rounding) without the dataset or its calib.
"""

from __future__ import annotations

import math
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kittishape.errors import UserError
from kittishape.formats.manifest import write_manifest
from kittishape.formats.mesh import read_mesh_ply, write_mesh_ply, write_obj
from kittishape.formats.npz import write_tracklet_npz
from kittishape.formats.pcn_kitti import (
    pcn_corners,
    write_bbox,
    write_car,
    write_category_file,
    write_tracklet,
)
from kittishape.formats.ply import read_ply, write_ply
from kittishape.formats.table import read_rows
from kittishape.products.inputs import alignment, by_tracklet, check_run, diagonal, num, obs_path
from kittishape.products.produce import track_dir

FORMATS = ("ply", "obj", "npz", "pcn-kitti")
BOXES = ("refined", "tracker")


@dataclass
class ExportSummary:
    out: Path
    tracklets: int = 0
    outputs: int = 0
    left_out_tracklets: int = 0
    left_out_outputs: int = 0
    files: int = 0
    manifest: list[Path] = field(default_factory=list)


def frame_pose(seq_dir: Path, row: dict[str, str]) -> np.ndarray:
    """(4, 4) affine map of a completed frame: its canonical normalised frame → velodyne,
    fitted to its ``FFFFFF.ply`` / ``FFFFFF_velo.ply`` pair (UserError if they do not pair)."""
    a = read_ply(Path(seq_dir) / row["ply"]).astype(np.float64)
    b = read_ply(Path(seq_dir) / row["ply_velo"]).astype(np.float64)
    if len(a) != len(b) or len(a) < 4:
        raise UserError(f"{seq_dir / row['ply_velo']}: does not pair with {row['ply']}")
    sol, *_ = np.linalg.lstsq(np.c_[a, np.ones(len(a))], b, rcond=None)
    m = np.eye(4)
    m[:3, :] = sol.T
    return m


def object_poses(seq_dir: Path, row: dict[str, str]) -> dict[str, np.ndarray]:
    """(4, 4) metric object frame → velodyne of a completed frame's refined box (the canonical
    frame) and of its tracker box."""
    to_velo = frame_pose(seq_dir, row)
    d = diagonal(row)
    rot, t = alignment(row)
    refined = to_velo @ np.diag([1 / d, 1 / d, 1 / d, 1.0])
    tracker_to_canonical = np.eye(4)
    tracker_to_canonical[:3, :3] = rot / d
    tracker_to_canonical[:3, 3] = t
    return {"refined": refined, "tracker": to_velo @ tracker_to_canonical,
            "canonical": to_velo}


def _place(m: np.ndarray, p: np.ndarray) -> np.ndarray:
    return np.asarray(p, np.float64) @ m[:3, :3].T + m[:3, 3]


def _box_cols(r: dict[str, str], refined: bool) -> list[float]:
    keys = ("ref_x", "ref_y", "ref_z", "ref_ry") if refined else ("x", "y", "z", "ry")
    length = num(r.get("ref_l", "")) if refined else math.nan  # older runs: the tracker's
    return [num(r["h"]), num(r["w"]), length if math.isfinite(length) else num(r["l"]),
            *(num(r[k]) for k in keys)]


def export_runs(seq_dirs: list[Path], fmt: str, out: Path, min_quality: float | None = None,
                overwrite: bool = False, box: str = "refined", quiet: bool = False
                ) -> ExportSummary:
    """Export the fused sequences ``seq_dirs`` into ``out`` (see the module docstring)."""
    from kittishape import progress

    if fmt not in FORMATS:
        raise UserError(f"unknown format {fmt!r} (choose from {', '.join(FORMATS)})")
    if box not in BOXES:
        raise UserError(f"unknown box {box!r} (choose from {', '.join(BOXES)})")
    out = Path(out)
    if out.exists() and not overwrite:
        raise UserError(f"{out} exists: pass --overwrite or choose another --out")
    if out.exists() and not out.is_dir():
        raise UserError(f"{out} is a file, not a folder")
    runs = []
    for sd in seq_dirs:
        info = check_run(sd)
        got = read_rows(Path(sd) / "tracklets.csv")
        if got is None:
            raise UserError(f"{sd}: not fused (no tracklets.csv): run kittishape fuse first")
        runs.append((info, {r["tracklet"]: r for r in got[1]}))
    names = [info.seq_dir.name for info, _ in runs]
    if len(set(names)) != len(names):
        raise UserError("two runs of the same sequence: export them to separate folders")
    stage = out.parent / f".{out.name}.{os.getpid()}.tmp"
    if stage.exists():
        shutil.rmtree(stage)
    summary = ExportSummary(out)
    manifest: list[dict] = []
    ids: list[str] = []
    try:
        stage.mkdir(parents=True)
        for info, tracklets in runs:
            groups = by_tracklet(info.rows)
            with progress.bar(list(groups.items()), label=f"export {info.seq_dir.name}",
                              quiet=quiet) as bar:
                for key, rows in bar:
                    _export_tracklet(info.seq_dir, key, rows, tracklets.get(key), fmt, stage,
                                     min_quality, box, summary, manifest, ids)
        if fmt == "pcn-kitti":
            write_category_file(stage / "KITTI.json", ids)
        summary.manifest = [out / p.name for p in write_manifest(stage, manifest)]
        summary.files = sum(len(f) for _, _, f in os.walk(stage))
        _swap_in(stage, out)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    return summary


def _swap_in(stage: Path, out: Path) -> None:
    """Rename the finished folder into place (an old one is moved aside first, then removed)."""
    old = None
    if out.exists():
        old = out.parent / f".{out.name}.{os.getpid()}.old"
        os.replace(out, old)
    os.replace(stage, out)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def _export_tracklet(seq_dir: Path, key: str, rows: list[dict[str, str]],
                     trow: dict[str, str] | None, fmt: str, stage: Path,
                     min_quality: float | None, box: str, summary: ExportSummary,
                     manifest: list[dict], ids: list[str]) -> None:
    seq = seq_dir.name
    if trow is None or trow.get("status") != "fused":
        return
    tq = num(trow.get("quality", ""))
    d = track_dir(seq_dir, int(rows[0]["track_id"]), key)
    ok = [r for r in rows if r["status"] == "ok"]
    # the scores as frames.csv shows them (what a user picks --min-quality from)
    quality = {int(r["frame"]): {k: num(r.get(k, "")) for k in ("quality", "expected_cd_x1e4")}
               for r in ok}
    keep = [r for r in ok if min_quality is None
            or quality[int(r["frame"])]["quality"] >= min_quality]
    summary.left_out_outputs += len(ok) - len(keep)
    if not keep:  # every output below --min-quality: the tracklet goes too
        summary.left_out_tracklets += 1
        return
    scale = num(trow["scale_m"])
    shape = read_ply(d / "shape.ply").astype(np.float64) * scale
    mesh = None
    if trow.get("mesh") and (d / "mesh.ply").is_file():
        v, t = read_mesh_ply(d / "mesh.ply")
        mesh = (v.astype(np.float64) * scale, t)
    tdir = stage / seq / d.name
    rel = f"{seq}/{d.name}"
    poses = {int(r["frame"]): object_poses(seq_dir, r) for r in keep}
    t_paths = {"path": "", "mesh_path": ""}
    if fmt == "ply":
        write_ply(tdir / "shape.ply", shape, ("kittishape fused shape, canonical frame, m",))
        t_paths["path"] = f"{rel}/shape.ply"
        if mesh is not None:
            write_mesh_ply(tdir / "mesh.ply", *mesh, comments=("kittishape mesh, canonical, m",))
            t_paths["mesh_path"] = f"{rel}/mesh.ply"
    elif fmt == "obj" and mesh is not None:
        write_obj(tdir / "mesh.obj", *mesh, comments=("kittishape mesh, canonical frame, m",))
        t_paths["mesh_path"] = f"{rel}/mesh.obj"
    elif fmt == "npz":
        name = f"{seq}_{d.name}.npz"
        write_tracklet_npz(stage / name, {
            "points": shape.astype(np.float32),
            "mesh_vertices": (mesh[0] if mesh else np.zeros((0, 3))).astype(np.float32),
            "mesh_triangles": (mesh[1] if mesh else np.zeros((0, 3))).astype(np.int32),
            "frames": np.array([int(r["frame"]) for r in keep], np.int64),
            "boxes": np.array([_box_cols(r, False) for r in keep], np.float64).reshape(-1, 7),
            "refined_boxes": np.array([_box_cols(r, True) for r in keep],
                                      np.float64).reshape(-1, 7),
            "poses": np.array([poses[int(r["frame"])]["refined"] for r in keep]
                              ).reshape(-1, 4, 4),
            "quality": np.array([quality[int(r["frame"])]["quality"] for r in keep]),
            "tracklet_quality": np.float64(tq), "sequence": np.str_(seq),
            "track_id": np.int64(int(rows[0]["track_id"])), "tracklet": np.str_(key)})
        t_paths["path"] = name
    pcn_ids = []
    for r in keep:
        f = int(r["frame"])
        pose = poses[f]
        fq = quality[f]
        row = _manifest_row("frame", seq, r, fq)
        if fmt == "ply":
            write_ply(tdir / f"{f:06d}_shape_velo.ply", _place(pose["refined"], shape),
                      ("kittishape fused shape, velodyne frame, m",))
            row["path"] = f"{rel}/{f:06d}_shape_velo.ply"
            if mesh is not None:
                write_mesh_ply(tdir / f"{f:06d}_mesh_velo.ply", _place(pose["refined"], mesh[0]),
                               mesh[1], comments=("kittishape mesh, velodyne frame, m",))
                row["mesh_path"] = f"{rel}/{f:06d}_mesh_velo.ply"
        elif fmt == "obj" and mesh is not None:
            write_obj(tdir / f"{f:06d}_mesh_velo.obj", _place(pose["refined"], mesh[0]), mesh[1],
                      comments=("kittishape mesh, velodyne frame, m",))
            row["mesh_path"] = f"{rel}/{f:06d}_mesh_velo.obj"
        elif fmt == "npz":
            row["path"] = t_paths["path"]
        elif fmt == "pcn-kitti":
            cid = f"{seq}_frame_{f}_car_{key.replace('.', '_')}"
            q = read_ply(seq_dir / obs_path(r["ply"])).astype(np.float64)
            rot, t = alignment(r)
            write_car(stage / "cars" / f"{cid}.pcd", _place(pose["canonical"], q @ rot.T + t))
            write_bbox(stage / "bboxes" / f"{cid}.txt",
                       pcn_corners(num(r["l"]), num(r["w"]), num(r["h"]), pose[box]))
            row["path"], row["box_path"] = f"cars/{cid}.pcd", f"bboxes/{cid}.txt"
            pcn_ids.append(cid)
        manifest.append(row)
        summary.outputs += 1
    if fmt == "pcn-kitti" and pcn_ids:
        write_tracklet(stage / "tracklets" / f"tracklet_{seq}_{key.replace('.', '_')}.txt",
                       pcn_ids)
        ids += pcn_ids
    trec = _manifest_row("tracklet", seq, rows[0], {"quality": tq,
                                                    "expected_cd_x1e4": num(
                                                        trow.get("expected_cd_x1e4", ""))})
    trec.update(frame=None, status="fused", n_points=int(float(trow["points"])),
                score=None, **t_paths)
    for k in ("h", "w", "l"):
        trec[k] = num(trow[k])
    for k in ("x", "y", "z", "ry", "ref_x", "ref_y", "ref_z", "ref_ry", "ref_l"):
        trec[k] = None
    manifest.append(trec)
    summary.tracklets += 1


def _manifest_row(kind: str, seq: str, r: dict[str, str], q: dict) -> dict:
    row = {"kind": kind, "sequence": seq, "track_id": int(r["track_id"]),
           "tracklet": r["tracklet"], "frame": int(r["frame"]), "status": r["status"],
           "n_points": int(float(r["n_points"])), "score": num(r.get("score", "")),
           "quality": q.get("quality"), "expected_cd_x1e4": q.get("expected_cd_x1e4"),
           "path": "", "box_path": "", "mesh_path": ""}
    for k in ("h", "w", "l", "x", "y", "z", "ry", "ref_x", "ref_y", "ref_z", "ref_ry", "ref_l"):
        row[k] = num(r.get(k, ""))
    return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in row.items()}
