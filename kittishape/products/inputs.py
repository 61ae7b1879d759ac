"""A finished run's tracklets as the products need them: rows of ``frames.csv``, outputs and
observed crops in each tracklet's canonical frame.

Reads only the results folder (``config.json``, ``frames.csv``, ``TTTT/FFFFFF.ply`` and
``TTTT/FFFFFF_obs.ply``); no dataset. A folder that another version of kittishape wrote, or
whose method has nothing to fuse, is refused in one line (:func:`check_run`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kittishape.errors import UserError
from kittishape.formats.ply import read_ply
from kittishape.formats.table import read_rows
from kittishape.geometry.boxes import rotvec_to_matrix
from kittishape.products.fuse import FrameInput

NEEDED = ("track_id", "tracklet", "frame", "status", "n_points", "h", "w", "l", "x", "y", "z",
          "ry", "ref_x", "ref_y", "ref_z", "ref_ry", "align_rx", "align_ry", "align_rz",
          "align_tx", "align_ty", "align_tz", "ply", "ply_velo")


@dataclass
class RunInfo:
    """What a results folder says about itself."""

    seq_dir: Path
    method: str
    identity: dict
    columns: list[str]
    rows: list[dict[str, str]]


def check_run(seq_dir: Path) -> RunInfo:
    """Read ``config.json`` and ``frames.csv`` of a finished run, refusing (UserError, one
    line) a folder that is not one, one of another results version, one missing columns or
    observed crops (an older layout), and one of a method that cannot be fused."""
    seq_dir = Path(seq_dir)
    cfg_path = seq_dir / "config.json"
    if not (seq_dir / "frames.csv").is_file() or not cfg_path.is_file():
        raise UserError(f"{seq_dir}: not a finished kittishape run (no frames.csv / "
                        "config.json)")
    from kittishape.run.results import read_run_config

    cfg = read_run_config(cfg_path)
    identity = cfg["identity"]
    if not isinstance(identity.get("method"), str):
        raise UserError(f"{cfg_path} is unreadable (no method in its identity)")
    method = identity["method"]
    from kittishape.run.results import RESULTS_VERSION

    version = cfg.get("results_version", 1)  # absent: the layout before the field was written
    if version != RESULTS_VERSION:
        raise UserError(f"{seq_dir}: results version {version}, this kittishape reads version "
                        f"{RESULTS_VERSION}: use the kittishape that wrote it, or rerun complete")
    from kittishape.methods import capabilities, with_capability

    if not capabilities(method).completes:
        raise UserError(f"{seq_dir}: method '{method}' cannot be fused (its outputs are the "
                        f"crops themselves); fusable: {', '.join(with_capability('completes'))}")
    got = read_rows(seq_dir / "frames.csv")
    if got is None:
        raise UserError(f"{seq_dir / 'frames.csv'}: unreadable")
    columns, rows = got
    missing = [c for c in NEEDED if c not in columns]
    if missing:
        raise UserError(f"{seq_dir / 'frames.csv'}: written by another version of kittishape "
                        f"(no column {', '.join(missing[:3])}): rerun complete")
    ok = [r for r in rows if r["status"] == "ok"]
    if ok and not (seq_dir / obs_path(ok[0]["ply"])).is_file():
        raise UserError(f"{seq_dir}: no observed crops (*_obs.ply): a run of an older version; "
                        "rerun complete with --overwrite")
    return RunInfo(seq_dir, method, identity, columns, rows)


def obs_path(ply: str) -> str:
    return ply[: -len(".ply")] + "_obs.ply"


def by_tracklet(rows: list[dict[str, str]]) -> dict[str, list[dict[str, str]]]:
    """Every row of each tracklet, in frame order (tracklets in key order)."""
    out: dict[str, list[dict[str, str]]] = {}
    for r in rows:
        out.setdefault(r["tracklet"], []).append(r)
    for v in out.values():
        v.sort(key=lambda r: int(r["frame"]))
    return dict(sorted(out.items()))


def diagonal(r: dict[str, str]) -> float:
    """Box diagonal (metres) of a frames.csv row."""
    return math.sqrt(float(r["h"]) ** 2 + float(r["w"]) ** 2 + float(r["l"]) ** 2)


def num(v: str) -> float:
    """A CSV cell as a float (empty: NaN)."""
    return float(v) if v not in ("", None) else math.nan


def alignment(r: dict[str, str]) -> tuple[np.ndarray, np.ndarray]:
    """(R (3, 3), t (3,)) of a row, ``canonical = R · tracker_normalised + t`` (NaN → 0)."""
    rv = np.nan_to_num(np.array([num(r[f"align_r{a}"]) for a in "xyz"]))
    t = np.nan_to_num(np.array([num(r[f"align_t{a}"]) for a in "xyz"]))
    return rotvec_to_matrix(rv), t


def tracklet_scale(ok: list[dict[str, str]]) -> float:
    """D: the median box diagonal (metres) of a tracklet's completed rows."""
    return float(np.median([diagonal(r) for r in ok]))


def load_frames(seq_dir: Path, ok: list[dict[str, str]], scale: float) -> list[FrameInput]:
    """The completed rows' outputs and placed crops in the tracklet's canonical frame (unit
    ``scale`` metres). UserError if a listed file is missing or unreadable."""
    seq_dir = Path(seq_dir)
    frames = []
    for r in ok:
        s = diagonal(r) / scale
        out_p, obs_p = seq_dir / r["ply"], seq_dir / obs_path(r["ply"])
        for p in (out_p, obs_p):
            if not p.is_file():
                raise UserError(f"{p}: listed in frames.csv but missing")
        out = read_ply(out_p).astype(np.float64)
        obs = read_ply(obs_p).astype(np.float64)
        if not (np.isfinite(out).all() and np.isfinite(obs).all()):
            raise UserError(f"{out_p}: non-finite coordinates")
        rot, t = alignment(r)
        frames.append(FrameInput(int(r["frame"]), out * s, (obs @ rot.T + t) * s,
                                 int(float(r["n_points"]))))
    return frames
