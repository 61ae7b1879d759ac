"""``kittishape fuse RUN``: the products of a finished run, written into its folder.

Per tracklet (``OUT/SSSS/TTTT/``)::

    shape.ply     the fused shape (:mod:`~kittishape.products.fuse`), the tracklet's canonical
                  normalised frame (unit: the tracklet's median box diagonal, ``scale_m``)
    mesh.ply      its mesh (:mod:`~kittishape.products.mesh`), the same frame
    fused.json    written last: the settings and inputs it was made from, the tracklet's
                  record and each frame's quality (a rerun skips a tracklet whose fused.json
                  matches; anything else is made again)

and per sequence ``tracklets.csv`` (one row per tracklet, :data:`TRACKLET_COLUMNS`; a tracklet
with fewer than ``min_outputs`` outputs is ``skipped`` with its reason). Each output's
``quality`` and ``expected_cd_x1e4`` go onto its record in the tracklet's ``track.json`` (so
that ``complete``, rebuilding ``frames.csv`` from those, keeps them) and into ``frames.csv``,
rewritten (empty where none). Every file is written atomically; the results folder's lock is
held throughout.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from kittishape import progress
from kittishape.formats.atomic import atomic_write_text
from kittishape.formats.mesh import write_mesh_ply
from kittishape.formats.ply import write_ply
from kittishape.formats.table import read_rows, to_csv
from kittishape.products.fuse import FuseConfig, fuse
from kittishape.products.inputs import (
    RunInfo,
    by_tracklet,
    check_run,
    load_frames,
    num,
    tracklet_scale,
)
from kittishape.products.mesh import MeshConfig, mesh_points
from kittishape.products.quality import (
    CALIBRATION,
    Calibration,
    frame_features,
    load_calibration,
)

PRODUCTS_VERSION = 1  # fused.json's layout; another value is made again
QUALITY_COLUMNS = ["quality", "expected_cd_x1e4"]
TEXT_COLUMNS = ("tracklet", "type", "status", "reason", "shape", "mesh")
TRACKLET_COLUMNS = [
    "track_id", "tracklet", "type", "status", "reason", "frames", "outputs", "first_frame",
    "last_frame", "scale_m", "h", "w", "l", "points", "observed", "mirrored", "mean_residual",
    "mesh_vertices", "mesh_triangles", "mesh_depth", "watertight", "quality",
    "expected_cd_x1e4", "shape", "mesh",
]


@dataclass(frozen=True)
class FuseOptions:
    """What ``kittishape fuse`` does (all of it identifies the products but ``overwrite``)."""

    fuse: FuseConfig = field(default_factory=FuseConfig)
    mesh: MeshConfig = field(default_factory=MeshConfig)
    make_mesh: bool = True
    overwrite: bool = False

    def identity(self) -> dict:
        cal = CALIBRATION.read_bytes() if CALIBRATION.is_file() else b""
        return {"version": PRODUCTS_VERSION, "fuse": asdict(self.fuse),
                "mesh": asdict(self.mesh) if self.make_mesh else None,
                "calibration": hashlib.sha256(cal).hexdigest()[:16]}


@dataclass
class FuseSummary:
    seq_dir: Path
    tracklets: int = 0
    fused: int = 0
    reused: int = 0
    skipped: int = 0
    watertight: int = 0
    meshes: int = 0
    seconds: float = 0.0
    rows: list[dict] = field(default_factory=list)


def track_dir(seq_dir: Path, track_id: int, key: str) -> Path:
    """``SSSS/TTTT[.k]``: a tracklet's folder, named as ``complete`` names it."""
    return Path(seq_dir) / f"{int(track_id):04d}{key[len(str(int(track_id))):]}"


def inputs_key(ok: list[dict[str, str]], ident: dict) -> str:
    """A digest of what a tracklet's products are made from: its completed rows' files, poses,
    boxes and crop counts, and the settings."""
    cols = ("frame", "ply", "n_points", "h", "w", "l", "x", "z", "align_rx", "align_ry",
            "align_rz", "align_tx", "align_ty", "align_tz")
    text = json.dumps([[r.get(c, "") for c in cols] for r in ok]) + json.dumps(ident,
                                                                                sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


def read_fidelity(seq_dir: Path) -> dict[str, dict[int, tuple[float, float]]]:
    """fidelity.csv as tracklet → frame → (fidelity, future fidelity); empty if absent."""
    got = read_rows(Path(seq_dir) / "fidelity.csv")
    out: dict[str, dict[int, tuple[float, float]]] = {}
    if got is None:
        return out
    for r in got[1]:
        try:
            out.setdefault(r["tracklet"], {})[int(r["frame"])] = (
                num(r.get("fidelity_x1e4", "")), num(r.get("future_fidelity_x1e4", "")))
        except (KeyError, ValueError):
            continue
    return out


def _read_record(path: Path) -> dict | None:
    try:
        rec = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(rec, dict) or not {"key", "tracklet", "frames"} <= rec.keys():
        return None
    return rec


def fuse_run(seq_dir: Path, opts: FuseOptions = FuseOptions(), quiet: bool = False,
             lock: bool = True, say=None) -> FuseSummary:
    """Fuse, mesh and score every tracklet of one finished sequence (see the module docs).

    Args:
        lock: take the results folder's lock (``complete --offline`` holds it already).
        say: ``say(message)`` for notes [default: stderr, none when ``quiet``].
    """
    from contextlib import nullcontext

    from kittishape.run.lock import RunLock

    seq_dir = Path(seq_dir)
    info = check_run(seq_dir)
    t0 = time.perf_counter()
    with RunLock(seq_dir.parent) if lock else nullcontext():
        summary = _fuse_locked(info, opts, quiet, say or progress.note)
    summary.seconds = time.perf_counter() - t0
    return summary


def fuse_after_complete(seq_dir: Path, quiet: bool, warn) -> FuseSummary | None:
    """``complete --offline``'s last step: the products of a sequence it has just written. A
    run whose method cannot be fused is left as it is, with a warning."""
    from kittishape.errors import UserError

    try:
        return fuse_run(seq_dir, FuseOptions(), quiet=quiet)
    except UserError as e:
        warn(f"{Path(seq_dir).name}: not fused ({e})")
        return None


def _fuse_locked(info: RunInfo, opts: FuseOptions, quiet: bool, say) -> FuseSummary:
    seq_dir = info.seq_dir
    cal = load_calibration()
    fid = read_fidelity(seq_dir)
    ident = opts.identity()
    summary = FuseSummary(seq_dir)
    per_frame: dict[tuple[str, int], dict] = {}
    groups = by_tracklet(info.rows)
    with progress.bar(list(groups.items()), label=f"fusing {seq_dir.name}",
                      quiet=quiet) as bar:
        for key, rows in bar:
            ok = [r for r in rows if r["status"] == "ok"]
            d = track_dir(seq_dir, int(rows[0]["track_id"]), key)
            digest = inputs_key(ok, ident)
            old = _read_record(d / "fused.json")
            products = [d / "shape.ply"] + ([d / "mesh.ply"] if opts.make_mesh else [])
            if (old is not None and not opts.overwrite and old.get("key") == digest
                    and (old["tracklet"]["status"] != "fused"
                         or all(p.is_file() for p in products))):
                rec = old
                summary.reused += rec["tracklet"]["status"] == "fused"
            else:
                rec = _fuse_tracklet(seq_dir, d, key, rows, ok, opts, fid.get(key, {}), cal)
                rec["key"], rec["identity"] = digest, ident
                # written last: its presence (with this key) marks the tracklet done
                atomic_write_text(d / "fused.json", json.dumps(rec, default=_num))
                summary.fused += rec["tracklet"]["status"] == "fused"
            t = rec["tracklet"]
            summary.tracklets += 1
            summary.skipped += t["status"] != "fused"
            summary.meshes += bool(t.get("mesh"))
            summary.watertight += bool(t.get("watertight"))
            summary.rows.append(t)
            for f in rec["frames"]:
                per_frame[(key, int(f["frame"]))] = f
            _score_records(d / "track.json", {int(f["frame"]): f for f in rec["frames"]})
    rows = [{k: (None if v == "" and k not in TEXT_COLUMNS else v) for k, v in r.items()}
            for r in summary.rows]
    atomic_write_text(seq_dir / "tracklets.csv", to_csv(rows, TRACKLET_COLUMNS, "%.6g"))
    _rewrite_frames(seq_dir, info, per_frame)
    if summary.reused and not quiet:
        say(f"{seq_dir.name}: {summary.reused} tracklet(s) fused before with these settings: "
            "kept")
    return summary


def _fuse_tracklet(seq_dir: Path, d: Path, key: str, rows: list[dict[str, str]],
                   ok: list[dict[str, str]], opts: FuseOptions,
                   fid: dict[int, tuple[float, float]], cal: Calibration) -> dict:
    """One tracklet's products (files written) and its record."""
    first = rows[0]
    t: dict = {c: None for c in TRACKLET_COLUMNS}  # None: empty, and numbers stay numbers
    t.update(reason="", shape="", mesh="")
    t.update(track_id=int(first["track_id"]), tracklet=key, type=first.get("type", ""),
             frames=len(rows), outputs=len(ok), first_frame=int(rows[0]["frame"]),
             last_frame=int(rows[-1]["frame"]))
    for p in (d / "shape.ply", d / "mesh.ply"):  # stale products of other inputs go first
        p.unlink(missing_ok=True)
    if len(ok) < opts.fuse.min_outputs:
        t.update(status="skipped", reason=f"{len(ok)} output(s), fewer than the "
                 f"{opts.fuse.min_outputs} fusing needs")
        return {"version": PRODUCTS_VERSION, "tracklet": t, "frames": []}
    scale = tracklet_scale(ok)
    frames = load_frames(seq_dir, ok, scale)
    fused = fuse(frames, opts.fuse)
    write_ply(d / "shape.ply", fused.points,
              (f"kittishape fused shape, tracklet canonical frame, unit {scale:.6f} m",))
    dims = np.median([[num(r["h"]), num(r["w"]), num(r["l"])] for r in ok], axis=0)
    t.update(status="fused", scale_m=scale, h=dims[0], w=dims[1], l=dims[2],
             points=len(fused.points), observed=int(fused.stats["observed"]),
             mirrored=int(fused.stats["mirrored"]),
             mean_residual=float(np.nanmean(fused.residual))
             if np.isfinite(fused.residual).any() else math.nan,
             shape=f"{d.name}/shape.ply")
    if opts.make_mesh:
        m = mesh_points(fused.points, opts.mesh)
        write_mesh_ply(d / "mesh.ply", m.vertices, m.triangles, m.normals,
                       (f"kittishape mesh, tracklet canonical frame, unit {scale:.6f} m",))
        t.update(mesh_vertices=len(m.vertices), mesh_triangles=len(m.triangles),
                 mesh_depth=m.depth, watertight=int(m.watertight), mesh=f"{d.name}/mesh.ply")
    x = frame_features(ok, [f.output for f in frames], fid, fused)
    q, cd = cal.score_frames(x)
    tq, tcd = cal.score_tracklet(x, np.log(cd))
    t.update(quality=tq, expected_cd_x1e4=tcd)
    per = [{"frame": int(r["frame"]), "quality": float(q[i]), "expected_cd_x1e4": float(cd[i]),
            "residual": float(fused.residual[i]), "agreement": float(fused.agreement[i])}
           for i, r in enumerate(ok)]
    return {"version": PRODUCTS_VERSION, "tracklet": t, "frames": per}


def _score_records(path: Path, scores: dict[int, dict]) -> None:
    """Put the scores on a tracklet's records in ``track.json`` (others' cleared), rewriting it
    only if that changes it."""
    from kittishape.run.results import read_track_json

    recs = read_track_json(path) if path.is_file() else None
    if recs is None:
        return
    changed = False
    for r in recs:
        f = scores.get(int(r["frame"])) if r.get("status") == "ok" else None
        for k in QUALITY_COLUMNS:
            v = f[k] if f else None
            if r.get(k) != v:
                r[k] = v
                changed = True
    if changed:
        atomic_write_text(path, json.dumps(recs, default=_num))


def _rewrite_frames(seq_dir: Path, info: RunInfo, per_frame: dict[tuple[str, int], dict]
                    ) -> None:
    """frames.csv with the quality columns (the others kept as they were, byte for byte)."""
    cols = [c for c in info.columns if c not in QUALITY_COLUMNS] + QUALITY_COLUMNS
    rows = []
    for r in info.rows:
        f = per_frame.get((r["tracklet"], int(r["frame"]))) if r["status"] == "ok" else None
        rows.append({**r, "quality": _fmt(f["quality"]) if f else "",
                     "expected_cd_x1e4": _fmt(f["expected_cd_x1e4"]) if f else ""})
    atomic_write_text(seq_dir / "frames.csv", to_csv(rows, cols, "%.9g"))


def _fmt(v: float) -> str:
    return "" if v is None or not math.isfinite(v) else f"{v:.6g}"


def _num(v):
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    raise TypeError(type(v))
