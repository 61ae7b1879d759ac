"""Inter-frame consistency: CD between consecutive outputs of a track (the paper's Table I).

Each tracklet's completed frames, in order, are cut into groups of 5 consecutive outputs; within a
group the CD (×10⁴, normalised canonical frame) between outputs k and k+1 is reported as pair
``1-2``, ``2-3``, ``3-4`` or ``4-5``. A last group shorter than 5 contributes the pairs it has.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from kittishape.errors import UserError
from kittishape.formats.ply import read_ply
from kittishape.neighbours.search import Cloud, chamfer_clouds, chamfer_np

if TYPE_CHECKING:  # pandas is imported where a table is made (a slow import): the stream needs none
    import pandas as pd

GROUP = 5
PAIRS = [f"{k}-{k + 1}" for k in range(1, GROUP)]
COLUMNS = ["track_id", "tracklet", "group", "frame_a", "frame_b", "pair", "cd_x1e4"]


def consistency_table(seq_dir: Path, frames: pd.DataFrame | None = None,
                      records: dict[str, list[dict]] | None = None) -> pd.DataFrame:
    """Recompute the consistency rows of one sequence's results folder from its PLYs.

    Args:
        seq_dir: ``OUT/SSSS`` holding ``frames.csv`` and the per-track PLYs.
        frames: the frames table, if already in memory.
        records: per tracklet, its ``track.json`` records, if in memory: a tracklet whose
            completed records all carry the pairs the run computed as it went
            (:class:`StreamConsistency`) takes its rows from them instead of its PLYs (the same
            values: the same clouds, the same arithmetic).
    """
    import pandas as pd

    seq_dir = Path(seq_dir)
    if frames is None:
        frames = read_frames(seq_dir)
    ok = frames[frames.status == "ok"].sort_values(["tracklet", "frame"])
    rows = []
    for key, g in ok.groupby("tracklet", sort=False):
        kept = kept_records((records or {}).get(str(key)), StreamConsistency.KEY)
        if kept is not None:
            rows += _pairs(kept)
            continue
        plys = list(g.ply)
        fr = list(g.frame)
        clouds: dict[int, np.ndarray] = {}
        for i in range(len(plys) - 1):
            if i % GROUP == GROUP - 1:  # last frame of a group: no pair into the next group
                continue
            for j in (i, i + 1):
                if j not in clouds:
                    clouds[j] = _read_output(seq_dir / plys[j])
            rows.append(pair_row(int(g.track_id.iloc[0]), str(key), i, int(fr[i]), int(fr[i + 1]),
                                 chamfer_np(clouds[i], clouds[i + 1])))
            clouds.pop(i - 1, None)
    return pd.DataFrame(rows, columns=COLUMNS)


def pair_row(track_id: int, key: str, i: int, frame_a: int, frame_b: int, cd: float) -> dict:
    """The table row of the pair (i, i + 1) of a tracklet's completed frames."""
    return {"track_id": track_id, "tracklet": key, "group": i // GROUP, "frame_a": frame_a,
            "frame_b": frame_b, "pair": PAIRS[i % GROUP], "cd_x1e4": 1e4 * cd}


class StreamConsistency:
    """One tracklet's pairs as its outputs arrive, in frame order (the streaming pipeline):
    :meth:`add` returns what to keep on the frame's record (``cons``: the pair row ending at
    this frame, or None), so the table needs no PLY read."""

    KEY = "cons"

    def __init__(self) -> None:
        self.i = -1
        self.prev: tuple[int, Cloud] | None = None

    def add(self, track_id: int, key: str, frame: int, points: np.ndarray | Cloud
            ) -> dict | None:
        """``points``: the frame's output (M, 3), or its :class:`Cloud` (whose tree the next
        pair reuses either way)."""
        self.i += 1
        row = None
        cloud = points if isinstance(points, Cloud) else Cloud(points)
        if self.prev is not None and (self.i - 1) % GROUP != GROUP - 1:
            row = pair_row(track_id, key, self.i - 1, self.prev[0], frame,
                           chamfer_clouds(self.prev[1], cloud))
        self.prev = (frame, cloud)
        return row


def kept_records(recs: list[dict] | None, key: str) -> list[dict] | None:
    """A tracklet's completed records in frame order, if each carries the figures the stream
    kept under ``key``; None if not (no records, or an older run's: its PLYs are needed)."""
    if not recs:
        return None
    ok = sorted((r for r in recs if r.get("status") == "ok"), key=lambda r: r["frame"])
    return ok if all(key in r for r in ok) else None


def kept_table(records: dict[str, list[dict]], key: str,
               rows_of: Callable[[list[dict]], list[dict]]) -> list[dict] | None:
    """A figures table's rows from what the stream kept on the records, without pandas, in
    the order of the functions that read the PLYs (tracklets by key, frames in order):
    ``rows_of`` turns one tracklet's :func:`kept_records` into its rows. None if a tracklet
    lacks them."""
    rows: list[dict] = []
    for k in sorted(records):
        kept = kept_records(records[k], key)
        if kept is None:
            return None
        rows += rows_of(kept)
    return rows


def _pairs(kept: list[dict]) -> list[dict]:
    return [r[StreamConsistency.KEY] for r in kept if r[StreamConsistency.KEY] is not None]


def streamed_table(records: dict[str, list[dict]]) -> list[dict] | None:
    """:func:`consistency_table`'s rows from the pairs kept on the records (:func:`kept_table`)."""
    return kept_table(records, StreamConsistency.KEY, _pairs)


FRAME_NEEDS = ("track_id", "tracklet", "frame", "status", "ply")


def read_frames(seq_dir: Path) -> pd.DataFrame:
    """``SSSS/frames.csv``, checked: readable, the needed columns, whole rows, no (tracklet,
    frame) twice, and as many rows as the tracklets' ``track.json`` files hold (a truncated
    table is an error, not 0 pairs)."""
    import pandas as pd

    p = Path(seq_dir) / "frames.csv"
    if not p.is_file():
        raise UserError(f"{seq_dir}: no frames.csv (not a finished kittishape run)")
    try:
        frames = pd.read_csv(p, dtype={"tracklet": str, "status": str, "ply": str, "ply_velo": str})
    except (ValueError, OSError, UnicodeDecodeError, pd.errors.ParserError) as e:
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise UserError(f"{p}: unreadable ({msg})") from None
    missing = [c for c in FRAME_NEEDS if c not in frames.columns]
    if missing:
        raise UserError(f"{p}: truncated or not a kittishape frames table (no column "
                        f"{', '.join(missing)})")
    for c in ("track_id", "frame"):
        v = pd.to_numeric(frames[c], errors="coerce")
        if v.isna().any() or (v % 1 != 0).any():
            raise UserError(f"{p}: damaged row (column {c} is not an integer): rerun "
                            "kittishape complete to rebuild it")
        frames[c] = v.astype(np.int64)
    ok = frames.status == "ok"
    if frames.status.isna().any() or frames.tracklet.isna().any() or frames.ply[ok].isna().any():
        raise UserError(f"{p}: damaged or truncated rows: rerun kittishape complete to "
                        "rebuild it")
    twice = int(frames.duplicated(["tracklet", "frame"]).sum())
    if twice:
        raise UserError(f"{p}: {twice} row(s) repeat a (tracklet, frame) of another: rerun "
                        "kittishape complete to rebuild it")
    expect = _records_on_disk(Path(seq_dir))
    if expect is not None and expect != len(frames):
        raise UserError(f"{p} lists {len(frames)} rows but the tracklets' track.json files "
                        f"hold {expect} (truncated?): rerun kittishape complete to rebuild it")
    return frames


def _records_on_disk(seq_dir: Path) -> int | None:
    """Rows that the finished tracklets hold, or None if that cannot be told."""
    import json

    n, found = 0, False
    for tj in seq_dir.glob("*/track.json"):
        try:
            recs = json.loads(tj.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return None
        if not isinstance(recs, list):
            return None
        n += len(recs)
        found = True
    return n if found else None


def _read_output(path: Path) -> np.ndarray:
    """A completed shape listed in frames.csv: present, with points, all finite."""
    if not path.is_file():
        raise UserError(f"{path}: listed in frames.csv but missing")
    pts = read_ply(path)
    if not len(pts):
        raise UserError(f"{path}: PLY has no points")
    if not np.isfinite(pts).all():
        raise UserError(f"{path}: PLY holds NaN or infinite coordinates")
    return pts


def summarise(tables: dict[str, pd.DataFrame]) -> pd.DataFrame:
    """Mean CD ×10⁴ per pair position, one row per run (method); plus the number of pairs."""
    import pandas as pd

    out = {}
    for name, t in tables.items():
        means = t.groupby("pair").cd_x1e4.mean() if len(t) else pd.Series(dtype=float)
        row = {p: means.get(p, np.nan) for p in PAIRS}
        row["mean"] = t.cd_x1e4.mean() if len(t) else np.nan
        row["pairs"] = len(t)
        out[name] = row
    return pd.DataFrame.from_dict(out, orient="index")


def format_summary(summary: pd.DataFrame) -> str:
    """The summary as a fixed-width text table (CD ×10⁴)."""
    cols = [*PAIRS, "mean"]
    w = max(12, *(len(str(i)) for i in summary.index))
    head = f"{'run':<{w}}" + "".join(f"{c:>9}" for c in cols) + f"{'pairs':>7}"
    lines = [head, "-" * len(head)]
    for name, r in summary.iterrows():
        lines.append(f"{name!s:<{w}}" + "".join(f"{r[c]:9.2f}" for c in cols)
                     + f"{int(r['pairs']):7d}")
    return "\n".join(lines)
