"""The tables of finished runs: a sequence's ``frames.csv``, ``consistency.csv``,
``fidelity.csv`` and ``refined_tracks.txt`` (from its ``track.json`` files), the batch run's
``summary.csv``, and the consistency / fidelity tables recomputed from a run's PLYs
(``kittishape consistency``)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from kittishape.formats.atomic import atomic_write_text
from kittishape.formats.kitti import TrackRow, format_track_line
from kittishape.formats.table import read_rows, to_csv
from kittishape.metrics import consistency, fidelity
from kittishape.run.records import FRAME_COLUMNS, STATUSES
from kittishape.run.results import ResultsFolder, run_name, sequence_dirs
from kittishape.tracking.tracklets import Tracklet

if TYPE_CHECKING:  # pandas only where a table is recomputed from the PLYs or printed
    import pandas as pd

    from kittishape.run.batch import BatchResult, SeqOutcome

SUMMARY_COLUMNS = ["seq", "status", "tracklets", "frames", "ok", "too_few_points", "no_scan",
                   "bad_scan", "bad_scans", "pairs", "cd_x1e4", "error"]  # rows by status;
# bad_scans: distinct scans that were bad


# ------------------------------------------------------------------------- one sequence's
def write_tables(folder: ResultsFolder, tracklets: list[Tracklet]) -> int:
    """frames.csv, consistency.csv, fidelity.csv and refined_tracks.txt from the finished
    tracklets' records; returns the number of frame rows. The figures come from what the
    stream kept on the records, without pandas (:mod:`kittishape.formats.table`); records
    from before that take them from the PLYs, through pandas."""
    by_tracklet = folder.read_tracks(tracklets)
    recs = [r for t in tracklets if t.key in by_tracklet for r in by_tracklet[t.key]]
    recs.sort(key=lambda r: (r["frame"], r["track_id"], r["tracklet"]))
    out_dir = folder.out_dir
    # 9 digits: the alignment columns must give back the poses the figures were taken with
    atomic_write_text(out_dir / "frames.csv", to_csv(recs, FRAME_COLUMNS, "%.9g"))
    tables = {"consistency.csv": (consistency.streamed_table(by_tracklet),
                                  consistency.COLUMNS, consistency.consistency_table),
              "fidelity.csv": (fidelity.streamed_table(by_tracklet), fidelity.COLUMNS,
                               lambda *a: fidelity.fidelity_table(*a)[0])}
    df = None
    for name, (rows, columns, from_plys) in tables.items():
        if rows is not None:
            text = to_csv(rows, columns, "%.6g")
        else:
            if df is None:
                import pandas as pd

                df = pd.DataFrame(recs, columns=FRAME_COLUMNS)
            text = from_plys(out_dir, df, by_tracklet).to_csv(index=False, float_format="%.6g")
        atomic_write_text(out_dir / name, text)
    lines = []
    for r in recs:
        if r["status"] != "ok":
            continue
        score = r.get("score")
        length = r.get("ref_l", math.nan)
        row = TrackRow(int(r["frame"]), int(r["track_id"]), str(r["type"]), r["h"], r["w"],
                       length if math.isfinite(length) else r["l"], r["ref_x"], r["ref_y"],
                       r["ref_z"], r["ref_ry"],
                       score if score is not None and math.isfinite(score) else 1.0)
        lines.append(format_track_line(row, with_score=True))
    atomic_write_text(out_dir / "refined_tracks.txt", "\n".join(lines) + "\n")
    return len(recs)


# ----------------------------------------------------------------- recomputed from the PLYs
@dataclass
class Scores:
    """The consistency and fidelity tables of one or more runs, by run name (method)."""

    consistency: dict[str, pd.DataFrame]
    fidelity: dict[str, pd.DataFrame]

    def text(self) -> str:
        """Both summaries, as ``kittishape consistency`` prints them."""
        return "\n".join([
            "CD x1e4 between consecutive outputs (groups of 5 frames)",
            consistency.format_summary(consistency.summarise(self.consistency)),
            "\nFidelity x1e4 (mean squared NN distance / box diagonal^2): observed crop -> "
            "output; future: crop of frame t+5 (own box) -> output of t",
            fidelity.format_fidelity(fidelity.summarise_fidelity(self.fidelity))])


def rescore(run_dirs: list[Path], seq: int | None = None, save: bool = True,
            note=None) -> Scores:
    """Recompute the consistency and fidelity tables of finished runs from their PLYs and
    (``save``) rewrite each sequence's ``consistency.csv`` and ``fidelity.csv``, only once
    every folder has been read (an error leaves every file as it was). ``note(msg)`` gets what
    a table could not include (runs older than the observed-crop PLYs)."""
    import pandas as pd

    tables, fids, computed = {}, {}, []
    for rd in run_dirs:
        seq_dirs = sequence_dirs(Path(rd), seq)
        parts, fparts = [], []
        for sd in seq_dirs:
            t = consistency.consistency_table(sd)
            f, msg = fidelity.fidelity_table(sd)
            if msg and note is not None:
                note(msg)
            computed.append((sd, t, f))
            parts.append(t)
            fparts.append(f)
        name = run_name(Path(rd), seq_dirs, tables)
        tables[name] = pd.concat(parts, ignore_index=True)
        fids[name] = pd.concat(fparts, ignore_index=True)
    if save:
        for sd, t, f in computed:
            atomic_write_text(sd / "consistency.csv", t.to_csv(index=False, float_format="%.6g"))
            atomic_write_text(sd / "fidelity.csv", f.to_csv(index=False, float_format="%.6g"))
    return Scores(tables, fids)


def read_scores(seq_dirs: list[Path], name: str) -> Scores:
    """The consistency and fidelity tables a run wrote (its CSVs), under one name."""
    import pandas as pd

    def concat(file: str) -> dict[str, pd.DataFrame]:
        parts = [pd.read_csv(d / file) for d in seq_dirs if (d / file).is_file()]
        return {name: pd.concat(parts, ignore_index=True)} if parts else {}

    return Scores(concat("consistency.csv"), concat("fidelity.csv"))


def scores_text(scores: Scores) -> str:
    """The summaries ``complete`` prints after a run: each table it has, without headings."""
    parts = []
    if scores.consistency:
        parts.append(consistency.format_summary(consistency.summarise(scores.consistency)))
    if scores.fidelity:
        parts.append(fidelity.format_fidelity(fidelity.summarise_fidelity(scores.fidelity)))
    return "\n".join(parts)


@dataclass
class RunResults:
    """A finished run of one sequence, as tables (pandas): what :func:`read_results` gives.

    Attributes:
        seq_dir: the sequence's results folder (``OUT/SSSS``).
        frames: ``frames.csv``, one row per track and frame (status, boxes, alignment, CD to
            the true shape on simulated data, files).
        consistency: ``consistency.csv``, CD ×10⁴ between consecutive outputs.
        fidelity: ``fidelity.csv``, fidelity and future fidelity ×10⁴ per completed frame.
        method: the run's method (from ``config.json``).
    """

    seq_dir: Path
    frames: pd.DataFrame
    consistency: pd.DataFrame
    fidelity: pd.DataFrame
    method: str

    def summary(self) -> str:
        """The consistency and fidelity summaries, as ``kittishape consistency`` prints
        them."""
        return Scores({self.method: self.consistency}, {self.method: self.fidelity}).text()


def read_results(path: Path, seq: int | None = None) -> RunResults:
    """The tables of a finished run: ``path`` is a sequence's results folder
    (``results/temporal/0017``) or a results folder holding one sequence (or ``seq``)."""
    import pandas as pd

    dirs = sequence_dirs(Path(path), seq)
    if len(dirs) > 1:
        from kittishape.errors import UserError

        raise UserError(f"{path} holds sequences {', '.join(d.name for d in dirs)}: pass seq")
    d = dirs[0]
    return RunResults(d, consistency.read_frames(d), pd.read_csv(d / "consistency.csv"),
                      pd.read_csv(d / "fidelity.csv"), run_name(d.parent, dirs, {}))


# ------------------------------------------------------------------------ the batch summary
def sequence_row(outcome: SeqOutcome, out: Path) -> dict:
    """One summary row, from the sequence's files (so a resumed run writes the same row)."""
    row = dict.fromkeys(SUMMARY_COLUMNS, "")
    row.update(seq=outcome.name, status=outcome.status, error=outcome.error)
    d = out / outcome.name
    frames = read_rows(d / "frames.csv")
    cons = read_rows(d / "consistency.csv")
    if frames is not None and "status" in frames[0]:
        rows = frames[1]
        status = [r["status"] for r in rows]
        row.update(tracklets=len({r["tracklet"] for r in rows if r.get("tracklet")}),
                   frames=len(rows),
                   bad_scans=len({r.get("frame") for r in rows if r["status"] == "bad_scan"}),
                   **{s: status.count(s) for s in STATUSES})
    if cons is not None and "cd_x1e4" in cons[0]:
        try:
            cd = np.array([float(r["cd_x1e4"]) for r in cons[1] if r["cd_x1e4"] != ""])
        except ValueError:  # a damaged table: no figure rather than a wrong one
            cd = np.array([])
        row.update(pairs=len(cons[1]), cd_x1e4=float(cd.mean()) if len(cd) else "")
    return {k: (v if not (isinstance(v, float) and math.isnan(v)) else "") for k, v in row.items()}


def summary_table(result: BatchResult) -> list[dict]:
    """One :func:`sequence_row` per sequence of the run."""
    return [sequence_row(o, result.out) for o in result.outcomes]


def write_summary(result: BatchResult) -> Path:
    p = result.out / "summary.csv"
    atomic_write_text(p, to_csv(summary_table(result), SUMMARY_COLUMNS, "%.6g"))
    return p


def format_summary_table(result: BatchResult) -> str:
    """The per-sequence table printed at the end of a run, with a totals line."""
    t = summary_table(result)
    cols = ["seq", "status", "tracklets", "ok", "too_few_points", "no_scan", "bad_scans",
            "pairs", "cd_x1e4"]
    heads = ["seq", "status", "tracklets", "ok", "few_pts", "no_scan", "bad_scans", "pairs",
             "CD x1e4"]
    widths = [6, 10, 10, 8, 8, 8, 10, 7, 9]

    def cell(v, w, i):
        if isinstance(v, float):
            v = f"{v:.2f}"
        return f"{v!s:<{w}}" if i < 2 else f"{v!s:>{w}}"

    lines = ["".join(cell(h, w, i) for i, (h, w) in enumerate(zip(heads, widths)))]
    lines.append("-" * len(lines[0]))
    secs = {o.name: o.seconds for o in result.outcomes}
    for d in t:
        line = "".join(cell(d[c], w, i) for i, (c, w) in enumerate(zip(cols, widths)))
        lines.append(line + (f"  {secs[d['seq']]:.0f} s" if secs.get(d["seq"]) else ""))
    num = {c: sum(int(d[c]) for d in t if d[c] != "") for c in cols[2:8]}
    n_failed = len(result.failed)
    lines.append("-" * len(lines[0]))
    lines.append(f"{len(t)} sequence(s): {n_failed} failed, {num['bad_scans']} bad scan(s), "
                 f"{num['ok']} frame(s) completed, {num['pairs']} pair(s); "
                 f"{result.seconds:.0f} s ({result.engine})")
    return "\n".join(lines)
