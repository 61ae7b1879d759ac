"""Inter-frame consistency: CD between consecutive outputs of a track (the paper's Table I).

Each tracklet's completed frames, in order, are cut into groups of 5 consecutive outputs; within a
group the CD (×10⁴, normalised canonical frame) between outputs k and k+1 is reported as pair
``1-2``, ``2-3``, ``3-4`` or ``4-5``. A last group shorter than 5 contributes the pairs it has.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from kittishape.errors import UserError
from kittishape.formats.ply import read_ply
from kittishape.ops.chamfer import chamfer_np

GROUP = 5
PAIRS = [f"{k}-{k + 1}" for k in range(1, GROUP)]
COLUMNS = ["track_id", "tracklet", "group", "frame_a", "frame_b", "pair", "cd_x1e4"]


def consistency_table(seq_dir: Path, frames: pd.DataFrame | None = None) -> pd.DataFrame:
    """Recompute the consistency rows of one sequence's results folder from its PLYs.

    Args:
        seq_dir: ``OUT/SSSS`` holding ``frames.csv`` and the per-track PLYs.
        frames: the frames table, if already in memory.
    """
    seq_dir = Path(seq_dir)
    if frames is None:
        p = seq_dir / "frames.csv"
        if not p.is_file():
            raise UserError(f"{seq_dir}: no frames.csv (not a finished kittishape run)")
        frames = pd.read_csv(p, dtype={"tracklet": str})
    ok = frames[frames.status == "ok"].sort_values(["tracklet", "frame"])
    rows = []
    for key, g in ok.groupby("tracklet", sort=False):
        plys = list(g.ply)
        fr = list(g.frame)
        clouds: dict[int, np.ndarray] = {}
        for i in range(len(plys) - 1):
            if i % GROUP == GROUP - 1:  # last frame of a group: no pair into the next group
                continue
            for j in (i, i + 1):
                if j not in clouds:
                    path = seq_dir / plys[j]
                    if not path.is_file():
                        raise UserError(f"{path}: listed in frames.csv but missing")
                    clouds[j] = read_ply(path)
            rows.append({
                "track_id": int(g.track_id.iloc[0]), "tracklet": str(key), "group": i // GROUP,
                "frame_a": int(fr[i]), "frame_b": int(fr[i + 1]), "pair": PAIRS[i % GROUP],
                "cd_x1e4": 1e4 * chamfer_np(clouds[i], clouds[i + 1]),
            })
            clouds.pop(i - 1, None)
    return pd.DataFrame(rows, columns=COLUMNS)


def summarise(tables: dict[str, pd.DataFrame]) -> pd.DataFrame:
    """Mean CD ×10⁴ per pair position, one row per run (method); plus the number of pairs."""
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
