"""Ground-truth-free accuracy: how well each output explains what the lidar saw.

Consistency alone is won by a constant output (a template pasted into every box), so real data
also gets two fidelity figures, per completed frame, for every method (``raw`` and ``accumulate``
included), from the files a run writes:

- **fidelity** of frame t: the one-sided mean squared nearest-neighbour distance from the frame's
  observed crop points to the frame's output, in the velodyne frame, divided by the box
  diagonal², ×10⁴. The output in the velodyne frame is ``_velo.ply`` = ``M_box · (s · R⁻¹(p −
  t))`` and the observed points are ``M_box · (s · q)``; ``M_box`` is rigid, so the distance over
  ``s`` equals the distance between ``q`` (``TTTT/FFFFFF_obs.ply``, the crop in the tracker box's
  normalised frame) and ``R⁻¹(p − t)`` (the canonical output ``FFFFFF.ply`` taken back through
  the alignment in ``frames.csv``). It is computed that way, so no dataset is needed. For
  ``temporal`` the output carries the predicted alignment, so fidelity also rewards a correct pose.
  Zero for any output that contains the observed points (``raw`` by construction).
- **future fidelity** of frame t: the observed points of frame t + 5 (sequence frame number, same
  tracklet; skipped when that frame is absent or was not completed), in the normalised frame of
  frame t + 5's own tracker box, to the output of frame t in its canonical normalised frame. Pose
  changes between t and t + 5 are taken out by the tracker's boxes. It asks whether the
  completion predicts the sides of the car seen later, which an observation alone cannot.

Nearest-neighbour distances are :func:`kittishape.neighbours.search.nn_sq_np`'s (float64, the
tie rule's keys; the values of :func:`kittishape.ops.knn.nn_sq_dist` without a torch import),
on trees built once per cloud (:class:`kittishape.neighbours.search.Cloud`).
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from kittishape.errors import UserError
from kittishape.formats.ply import read_ply
from kittishape.geometry.boxes import rotvec_to_matrix, undo_alignment
from kittishape.metrics.consistency import kept_records, kept_table
from kittishape.neighbours.search import Cloud, nn_sq_clouds

if TYPE_CHECKING:  # pandas is imported where a table is made (a slow import): the stream needs none
    import pandas as pd

FUTURE = 5  # future fidelity looks this many frames ahead
COLUMNS = ["track_id", "tracklet", "frame", "n_observed", "fidelity_x1e4", "future_frame",
           "future_fidelity_x1e4"]


def fidelity(observed: np.ndarray | Cloud, output: np.ndarray | Cloud) -> float:
    """One-sided mean squared NN distance from ``observed`` to ``output`` ×10⁴.

    Both (N, 3) / (M, 3) in the same normalised frame (metres / box diagonal), or their
    :class:`Cloud` (whose tree is reused; the same value). NaN if either cloud is empty.
    """
    d = nn_sq_clouds(_cloud(observed), _cloud(output))
    return float(1e4 * d.mean()) if len(d) else float("nan")


def _cloud(x: np.ndarray | Cloud) -> Cloud:
    return x if isinstance(x, Cloud) else Cloud(x)


def obs_name(ply: str) -> str:
    """``TTTT/FFFFFF.ply`` → ``TTTT/FFFFFF_obs.ply`` (the observed crop written beside it)."""
    return ply[: -len(".ply")] + "_obs.ply" if ply.endswith(".ply") else ply + "_obs.ply"


def to_tracker_frame(points: np.ndarray, rotvec, t) -> np.ndarray:
    """Canonical output → the tracker box's normalised frame: R⁻¹(p − t), float64.

    Args:
        points: (M, 3) canonical normalised frame.
        rotvec: (3,) the alignment's rotation vector (``align_r*`` in ``frames.csv``).
        t: (3,) its translation (``align_t*``). NaN counts as 0 (no alignment), ±inf as the
            largest float (NumPy's ``nan_to_num``).
    """
    return undo_alignment(points, rotvec_to_matrix(np.array([_num(x) for x in rotvec])),
                          np.array([_num(x) for x in t]))


def no_alignment(rotvec, t) -> bool:
    """Whether (``rotvec``, ``t``) is the identity once NaN counts as 0 (a method that does not
    align): :func:`to_tracker_frame` then gives the points themselves."""
    return not any(_num(x) for x in (*rotvec, *t))


def _num(x) -> float:
    """One value as ``np.nan_to_num`` maps it (NaN → 0, ±inf → ±the largest float)."""
    x = float(x)
    if math.isfinite(x):
        return x
    return 0.0 if math.isnan(x) else math.copysign(sys.float_info.max, x)


def alignment_of(row) -> tuple[np.ndarray, np.ndarray]:
    """(rotvec, translation) of a ``frames.csv`` row (NaN → identity)."""
    rv = np.array([getattr(row, f"align_r{a}", np.nan) for a in "xyz"], float)
    t = np.array([getattr(row, f"align_t{a}", np.nan) for a in "xyz"], float)
    return np.nan_to_num(rv), np.nan_to_num(t)


def read_frames(seq_dir: Path) -> pd.DataFrame:
    """``frames.csv`` of a sequence's results folder (UserError if it is not one)."""
    import pandas as pd

    p = Path(seq_dir) / "frames.csv"
    if not p.is_file():
        raise UserError(f"{seq_dir}: no frames.csv (not a finished kittishape run)")
    return pd.read_csv(p, dtype={"tracklet": str, "ply": str, "ply_velo": str},
                       keep_default_na=True)


def fidelity_table(seq_dir: Path, frames: pd.DataFrame | None = None,
                   records: dict[str, list[dict]] | None = None
                   ) -> tuple[pd.DataFrame, str | None]:
    """Fidelity and future fidelity of every completed frame of one sequence's results folder.

    Args:
        records: per tracklet, its ``track.json`` records, if in memory: a tracklet whose
            completed records all carry the figures the run computed as it went
            (:class:`StreamFidelity`) takes its rows from them instead of its PLYs (the same
            values: the same clouds, the same arithmetic).

    Returns:
        The table (:data:`COLUMNS`, one row per completed frame; NaN where a figure cannot be
        computed) and a one-line note when the run has no observed crops (made before
        ``_obs.ply`` files were written), else None.
    """
    import pandas as pd

    seq_dir = Path(seq_dir)
    if frames is None:
        frames = read_frames(seq_dir)
    ok = frames[frames.status == "ok"].sort_values(["tracklet", "frame"])
    rows: list[dict] = []
    n_missing = 0
    for key, g in ok.groupby("tracklet", sort=False):
        kept = kept_records((records or {}).get(str(key)), StreamFidelity.KEY)
        if kept is not None:
            rows += _kept_rows(kept)
            continue
        recs, missing = _tracklet_rows(seq_dir, str(key), list(g.itertuples()))
        rows += recs
        n_missing += missing
    table = pd.DataFrame(rows, columns=COLUMNS)
    note = None
    if n_missing:
        note = (f"{seq_dir}: {n_missing} completed frame(s) have no observed crop (*_obs.ply: "
                "run made before they were written); their fidelity is left empty")
    return table, note


def fidelity_row(track_id: int, key: str, frame: int, n_observed: int, fid: float,
                 fut_frame: int | None, fut: float) -> dict:
    return {"track_id": track_id, "tracklet": key, "frame": frame, "n_observed": n_observed,
            "fidelity_x1e4": fid, "future_frame": np.nan if fut_frame is None else fut_frame,
            "future_fidelity_x1e4": fut}


def _tracklet_rows(seq_dir: Path, key: str, recs: list) -> tuple[list[dict], int]:
    """Fidelity rows of one tracklet's completed frames (in frame order), and how many frames
    have no observed crop."""
    by_frame = {int(r.frame): r for r in recs}
    cache: dict[int, np.ndarray | None] = {}

    def observed(f: int) -> np.ndarray | None:
        if f not in cache:
            p = seq_dir / obs_name(str(by_frame[f].ply))
            cache[f] = read_ply(p) if p.is_file() else None
        return cache[f]

    rows, n_missing = [], 0
    for r in recs:
        f = int(r.frame)
        out_path = seq_dir / str(r.ply)
        if not out_path.is_file():
            raise UserError(f"{out_path}: listed in frames.csv but missing")
        out = read_ply(out_path)
        o = observed(f)
        fid = fut = np.nan
        fut_frame = f + FUTURE if (f + FUTURE) in by_frame else None
        if o is None:
            n_missing += 1
        else:
            fid = fidelity(o, to_tracker_frame(out, *alignment_of(r)))
        if fut_frame is not None and (of := observed(fut_frame)) is not None:
            fut = fidelity(of, out)
        rows.append(fidelity_row(int(r.track_id), key, f, int(r.n_points), fid, fut_frame, fut))
        cache.pop(f, None)  # frame f - 5, the only one looking ahead to f, is done
    return rows, n_missing


class StreamFidelity:
    """One tracklet's fidelity figures as its outputs arrive, in frame order (the streaming
    pipeline): :meth:`add` puts ``fid`` (fidelity, future frame, future fidelity) on the frame's
    record and fills in the future fidelity of the record 5 frames back; the outputs of the
    last 5 frames are kept for that."""

    KEY = "fid"

    def __init__(self) -> None:
        self.recent: dict[int, tuple[Cloud, dict]] = {}

    def add(self, rec: dict, observed: np.ndarray, output: np.ndarray,
            cloud: Cloud | None = None) -> None:
        """``cloud``: ``output``'s :class:`Cloud` if the caller has one (its tree is reused:
        for the frame's own fidelity when the alignment is the identity, and five frames on)."""
        f = int(rec["frame"])
        rv = [rec[f"align_r{a}"] for a in "xyz"]
        t = [rec[f"align_t{a}"] for a in "xyz"]
        obs = Cloud(observed)
        out = cloud if cloud is not None else Cloud(output)
        in_tracker = out if no_alignment(rv, t) else Cloud(to_tracker_frame(output, rv, t))
        rec[self.KEY] = {"fidelity_x1e4": fidelity(obs, in_tracker), "future_frame": None,
                         "future_fidelity_x1e4": np.nan}
        past = self.recent.pop(f - FUTURE, None)
        if past is not None:
            past[1][self.KEY]["future_frame"] = f
            past[1][self.KEY]["future_fidelity_x1e4"] = fidelity(obs, past[0])
        self.recent[f] = (out, rec)
        for g in [g for g in self.recent if g <= f - FUTURE]:
            del self.recent[g]


def _kept_rows(kept: list[dict]) -> list[dict]:
    return [fidelity_row(int(r["track_id"]), str(r["tracklet"]), int(r["frame"]),
                         int(r["n_points"]), r[StreamFidelity.KEY]["fidelity_x1e4"],
                         r[StreamFidelity.KEY]["future_frame"],
                         r[StreamFidelity.KEY]["future_fidelity_x1e4"]) for r in kept]


def streamed_table(records: dict[str, list[dict]]) -> list[dict] | None:
    """:func:`fidelity_table`'s rows from the figures kept on the records
    (:func:`kittishape.metrics.consistency.kept_table`)."""
    return kept_table(records, StreamFidelity.KEY, _kept_rows)


def summarise_fidelity(tables: dict[str, pd.DataFrame]) -> pd.DataFrame:
    """Mean fidelity and future fidelity (×10⁴) per run, with the frame counts behind them."""
    import pandas as pd

    out = {}
    for name, t in tables.items():
        out[name] = {
            "fidelity": t.fidelity_x1e4.mean() if len(t) else np.nan,
            "frames": int(t.fidelity_x1e4.notna().sum()),
            "future": t.future_fidelity_x1e4.mean() if len(t) else np.nan,
            "future_frames": int(t.future_fidelity_x1e4.notna().sum()),
        }
    return pd.DataFrame.from_dict(out, orient="index")


def format_fidelity(summary: pd.DataFrame) -> str:
    """The fidelity summary as a fixed-width text table."""
    w = max([12, *(len(str(i)) for i in summary.index)])
    head = (f"{'run':<{w}}{'fidelity':>10}{'frames':>8}{'future(t+' + str(FUTURE) + ')':>14}"
            f"{'frames':>8}")
    lines = [head, "-" * len(head)]
    for name, r in summary.iterrows():
        fid = "" if np.isnan(r["fidelity"]) else f"{r['fidelity']:.2f}"
        fut = "" if np.isnan(r["future"]) else f"{r['future']:.2f}"
        lines.append(f"{name!s:<{w}}{fid:>10}{int(r['frames']):8d}{fut:>14}"
                     f"{int(r['future_frames']):8d}")
    return "\n".join(lines)
