"""Tracker boxes and refined boxes against KITTI's ``label_02``, on every real sequence at hand.

``kittishape evaluate-boxes`` runs here. For every sequence under the root that has scans,
labels and tracker output, each run (a ``complete`` results folder, or a method spec run here
through :class:`kittishape.pipeline.CompletionPipeline`, the ``complete`` command's code and
defaults) is scored box by box.

**Matching** (per frame, by the *tracker's* box, so every run answers for the same boxes): the
completed tracker boxes (status ``ok``) and the frame's labelled Car and Van boxes (AB3DMOT's
Car detector boxes vans; KITTI's own benchmark does not count a Car box on a Van as a false
positive) are paired one to one by the Hungarian assignment on the ground-plane (BEV) distance
of their centres, among the pairs within ``max_dist`` (2 m) whose BEV boxes overlap by IoU ≥
``min_iou`` (0.1). The IoU is blind to a 180° turn, so a flipped tracker box still matches.

**Errors** of a box against its label:

- centre: the distance of the geometric centres (camera frame, each box's own height), and
  its ground-plane part (``bev``);
- yaw: |Δry| modulo 180°, in [0°, 90°]. A box is the same box turned by a half turn (the same
  corners, the same IoU), and the refinement turns a box by a few degrees, never by a half
  turn: modulo 360° one flipped tracker box would weigh as much as a hundred good ones and
  hide what the refinement does. The flips (|Δry| modulo 360° above 90°) are counted apart;
- l, w, h: |Δ| in metres (the refinement keeps the tracker's size, so these are the tracker's).

**Bins**: by the crop's distinct points (``n_points`` in frames.csv: < 50, 50–200, 200–1000,
≥ 1000) and by the label's ground-plane range from the camera (10 m bins). Tables per sequence
and pooled; mean and median of every error.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd

from kittishape.formats.kitti import TrackRow
from kittishape.geometry.bev import bev_iou

LABEL_TYPES = ("Car", "Van")
POINT_BINS = ((0, 50, "<50"), (50, 200, "50-200"), (200, 1000, "200-1000"),
              (1000, math.inf, ">=1000"))
RANGE_BINS = tuple((a, a + 10 if a < 50 else math.inf, f"{a}-{a + 10} m" if a < 50 else ">=50 m")
                   for a in range(0, 60, 10))
TRACKER = "tracker"
NO_GATE = " (no gate)"  # suffix of a run's network box before its pose gate (frames.csv net_*)
ERRORS = ("centre_m", "bev_m", "yaw_deg", "l_m", "w_m", "h_m")


def real_sequences(root: Path, tracks: Path, split: str = "training") -> list[int]:
    """Sequences under ``root/split`` with scans (``velodyne/SSSS/*.bin``), labels
    (``label_02/SSSS.txt``) and tracker output (``tracks/SSSS.txt`` or ``tracks/SSSS/``)."""
    base = Path(root) / split
    out = []
    for d in sorted((base / "velodyne").glob("[0-9][0-9][0-9][0-9]")):
        name = d.name
        if not d.is_dir() or not any(d.glob("*.bin")):
            continue
        if not (base / "label_02" / f"{name}.txt").is_file():
            continue
        t = Path(tracks)
        if (t / f"{name}.txt").is_file() or (t / name).is_dir():
            out.append(int(name))
    return out


def match_boxes(frames: pd.DataFrame, labels: list[TrackRow], max_dist: float = 2.0,
                min_iou: float = 0.1, types: tuple[str, ...] = LABEL_TYPES) -> pd.DataFrame:
    """Pair the ``ok`` rows of a frames.csv with label boxes, one to one per frame (see the
    module docstring).

    Returns:
        The matched rows with ``gt_id, gt_type, gt_x, gt_yc, gt_z, gt_ry, gt_l, gt_w, gt_h``
        (geometric centre), ``iou`` (BEV, tracker box) and ``range_m`` (the label's BEV range).
    """
    from scipy.optimize import linear_sum_assignment

    by_frame: dict[int, list[TrackRow]] = {}
    for r in labels:
        if r.type in types and r.track_id >= 0:
            by_frame.setdefault(r.frame, []).append(r)
    ok = frames[frames.status == "ok"]
    out = []
    for frame, rows in ok.groupby("frame", sort=True):
        cands = by_frame.get(int(frame), [])
        if not cands:
            continue
        trk = list(rows.itertuples(index=False))
        dist = np.array([[math.hypot(t.x - g.x, t.z - g.z) for g in cands] for t in trk])
        iou = np.zeros_like(dist)
        for i, t in enumerate(trk):
            for j, g in enumerate(cands):
                if dist[i, j] <= max_dist:
                    iou[i, j] = bev_iou((t.x, t.z, t.l, t.w, t.ry), (g.x, g.z, g.l, g.w, g.ry))
        allowed = (dist <= max_dist) & (iou >= min_iou)
        cost = np.where(allowed, dist, 1e6)
        for i, j in zip(*linear_sum_assignment(cost)):
            if not allowed[i, j]:
                continue
            g = cands[j]
            out.append({**trk[i]._asdict(), "gt_id": g.track_id, "gt_type": g.type,
                        "gt_x": g.x, "gt_yc": g.y - g.h / 2, "gt_z": g.z, "gt_ry": g.ry,
                        "gt_l": g.l, "gt_w": g.w, "gt_h": g.h, "iou": float(iou[i, j]),
                        "range_m": math.hypot(g.x, g.z)})
    return pd.DataFrame(out)


def yaw_error_deg(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """|a − b| modulo 180° in [0°, 90°], and whether the difference modulo 360° exceeds 90°
    (a flip)."""
    d = (np.asarray(a, np.float64) - np.asarray(b, np.float64) + math.pi) % (2 * math.pi) - math.pi
    flip = np.abs(d) > math.pi / 2
    d = (d + math.pi / 2) % math.pi - math.pi / 2
    return np.degrees(np.abs(d)), flip


def box_errors(m: pd.DataFrame, x: str, y: str, z: str, ry: str, length: str = "l"
               ) -> pd.DataFrame:
    """Per matched row, the errors of the box in columns ``x, y, z, ry`` (KITTI bottom centre;
    the tracker's h, w and the length in column ``length``) against its label: :data:`ERRORS`
    and ``flip``."""
    yc = m[y] - m["h"] / 2
    dx, dy, dz = m[x] - m.gt_x, yc - m.gt_yc, m[z] - m.gt_z
    yaw, flip = yaw_error_deg(m[ry], m.gt_ry)
    return pd.DataFrame({
        "centre_m": np.sqrt(dx**2 + dy**2 + dz**2), "bev_m": np.sqrt(dx**2 + dz**2),
        "yaw_deg": yaw, "flip": flip, "l_m": (m[length] - m.gt_l).abs(),
        "w_m": (m["w"] - m.gt_w).abs(), "h_m": (m["h"] - m.gt_h).abs()}, index=m.index)


def score_runs(root: Path, runs: dict[str, Path], seqs: list[int], max_dist: float = 2.0,
               min_iou: float = 0.1, split: str = "training") -> pd.DataFrame:
    """One record per matched box and source: ``tracker``, each run's refined box and, where
    the run wrote it, its network box before the gate (``NAME (no gate)``).

    Args:
        runs: name → results folder (holding ``SSSS/frames.csv``); every run must have the
            same tracker boxes (the same tracks and crops), which is checked.
    """
    from kittishape.datasets.kitti_tracking import KittiTrackingSequence
    from kittishape.errors import UserError

    recs = []
    for seq in seqs:
        labels = KittiTrackingSequence(Path(root), split, seq).tracks("gt")
        ref = None
        for name, folder in runs.items():
            path = Path(folder) / f"{seq:04d}" / "frames.csv"
            if not path.is_file():
                raise UserError(f"run '{name}': no {path}")
            m = match_boxes(pd.read_csv(path), labels, max_dist, min_iou)
            if m.empty:
                continue
            keys = m[["tracklet", "frame", "gt_id"]].astype(str).agg("/".join, axis=1)
            m = m.set_index(keys).sort_index()
            if ref is None:
                ref = m
                recs.append(_records(m, seq, TRACKER, ("x", "y", "z", "ry")))
            elif not (m.index.equals(ref.index)
                      and np.allclose(m[["x", "z", "ry"]], ref[["x", "z", "ry"]])):
                raise UserError(f"run '{name}' has other tracker boxes than "
                                f"'{next(iter(runs))}' on sequence {seq:04d}: score runs of "
                                "the same tracks")
            recs.append(_records(m, seq, name, ("ref_x", "ref_y", "ref_z", "ref_ry")))
            if "net_ry" in m and m.net_ry.notna().all():
                recs.append(_records(m, seq, name + NO_GATE, ("net_x", "net_y", "net_z",
                                                              "net_ry")))
    if not recs:
        raise UserError("no completed tracker box is within "
                        f"{max_dist} m of a labelled Car or Van box on any sequence")
    return pd.concat(recs, ignore_index=True)


def _records(m: pd.DataFrame, seq: int, source: str, cols: tuple[str, str, str, str]
             ) -> pd.DataFrame:
    # a refined box's own length where the run wrote it (older runs: the tracker's); the box
    # before the gate shares it (the length hardly depends on the centre: tracking/extent.py)
    length = "ref_l" if source != TRACKER and "ref_l" in m and m.ref_l.notna().all() else "l"
    e = box_errors(m, *cols, length=length)
    keep = m[["tracklet", "frame", "gt_id", "gt_type", "n_points", "range_m"]]
    out = pd.concat([keep, e], axis=1).reset_index(drop=True)
    out.insert(0, "source", source)
    out.insert(0, "seq", f"{seq:04d}")
    if "gate" in m:
        out["gate"] = m["gate"].fillna("").to_numpy() if source != TRACKER else ""
    return out


def bin_of(values: pd.Series, bins) -> pd.Series:
    """Each value's bin name from ``bins`` ((low, high, name), half-open), "" outside."""
    out = pd.Series("", index=values.index, dtype=object)
    for lo, hi, name in bins:
        out[(values >= lo) & (values < hi)] = name
    return out


def error_tables(records: pd.DataFrame) -> pd.DataFrame:
    """Mean and median of every error (and the flips, the boxes) per sequence (and
    ``pooled``), split (``all``, ``points``, ``range``), bin and source."""
    parts = []
    df = records.copy()
    df["points"] = bin_of(df.n_points, POINT_BINS)
    df["range"] = bin_of(df.range_m, RANGE_BINS)
    df["all"] = "all"
    pooled = df.assign(seq="pooled")
    both = pd.concat([df, pooled]) if df.seq.nunique() > 1 else df
    order = {s: i for i, s in enumerate(dict.fromkeys(records.source))}
    for split, bins in (("all", (("all",),)), ("points", POINT_BINS), ("range", RANGE_BINS)):
        names = [b[-1] for b in bins]
        g = both.groupby(["seq", split, "source"], sort=False)
        t = g[list(ERRORS)].agg(["mean", "median"])
        t.columns = [f"{a}_{b}" for a, b in t.columns]
        t.insert(0, "flips", g.flip.sum())
        t.insert(0, "boxes", g.size())
        t = t.reset_index().rename(columns={split: "bin"})
        t.insert(1, "split", split)
        t["_b"] = t.bin.map({n: i for i, n in enumerate(names)})
        t["_s"] = t.source.map(order)
        parts.append(t)
    out = pd.concat(parts, ignore_index=True)
    seq_order = {s: i for i, s in enumerate([*sorted(records.seq.unique()), "pooled"])}
    split_order = {"all": 0, "points": 1, "range": 2}
    out = out.sort_values(by=["seq", "split", "_b", "_s"],
                          key=lambda c: c.map(seq_order) if c.name == "seq"
                          else c.map(split_order) if c.name == "split" else c)
    return out.drop(columns=["_b", "_s"]).reset_index(drop=True)


def markdown_tables(table: pd.DataFrame) -> str:
    """The tables as markdown, one per sequence and split: per bin and source, boxes,
    centre (mean / median m), yaw (mean / median °), flips, |Δl| / |Δw| / |Δh| (mean m)."""
    lines = []
    for (seq, split), t in table.groupby(["seq", "split"], sort=False):
        what = {"all": "all boxes", "points": "by crop points",
                "range": "by range (label, ground plane)"}[split]
        lines += [f"**{seq}, {what}**", "",
                  "| bin | source | boxes | centre m (mean / median) | yaw ° (mean / median) "
                  "| flips | l / w / h m (mean) |", "|---|---|---|---|---|---|---|"]
        for r in t.itertuples(index=False):
            lines.append(f"| {r.bin} | {r.source} | {r.boxes} | {r.centre_m_mean:.3f} / "
                         f"{r.centre_m_median:.3f} | {r.yaw_deg_mean:.2f} / "
                         f"{r.yaw_deg_median:.2f} | {r.flips} | {r.l_m_mean:.2f} / "
                         f"{r.w_m_mean:.2f} / {r.h_m_mean:.2f} |")
        lines.append("")
    return "\n".join(lines)


def compare_markdown(table: pd.DataFrame, splits: tuple[str, ...] = ("all", "points", "range")
                     ) -> str:
    """The sources side by side, one markdown table per sequence and error: per bin the boxes
    and each source's mean / median (the model card's form)."""
    sources = list(dict.fromkeys(table.source))
    lines = []
    for metric, unit, fmt in (("yaw_deg", "yaw °", "{:.2f}"), ("centre_m", "centre m", "{:.3f}")):
        for seq, t in table.groupby("seq", sort=False):
            lines += [f"**{seq}, {unit} (mean / median)**", "",
                      "| bin | boxes | " + " | ".join(sources) + " |",
                      "|---|---|" + "---|" * len(sources)]
            for (_, b), g in t[t.split.isin(splits)].groupby(["split", "bin"], sort=False):
                g = g.set_index("source")
                cells = [f"{fmt.format(g.loc[src, metric + '_mean'])} / "
                         f"{fmt.format(g.loc[src, metric + '_median'])}"
                         if src in g.index else "" for src in sources]
                lines.append(f"| {b} | {int(g.boxes.iloc[0])} | " + " | ".join(cells) + " |")
            lines.append("")
    return "\n".join(lines)


def format_tables(table: pd.DataFrame) -> str:
    """The tables as text (what ``evaluate-boxes`` prints): the main columns per bin."""
    cols = ["boxes", "flips", "centre_m_mean", "centre_m_median", "bev_m_mean", "yaw_deg_mean",
            "yaw_deg_median", "l_m_mean", "w_m_mean", "h_m_mean"]
    parts = []
    for (seq, split), t in table.groupby(["seq", "split"], sort=False):
        parts += [f"{seq}, {split}:",
                  t.set_index(["bin", "source"])[cols].to_string(
                      float_format=lambda v: f"{v:7.3f}"), ""]
    return "\n".join(parts).rstrip()


def run_specs(root: Path, tracks: Path, specs: list[str], out: Path, seqs: list[int],
              overwrite: bool = False, quiet: bool = False,
              note: Callable[[str], None] | None = None) -> dict[str, Path]:
    """Run each method spec (``NAME[:VARIANT…]``, as ``evaluate --method``) through the
    pipeline into ``out/runs/SPEC/SSSS`` (a rerun resumes; other settings need
    ``overwrite``); returns spec → results folder."""
    from kittishape.research.evaluate import eval_method
    from kittishape.run.config import PipelineConfig
    from kittishape.run.pipeline import CompletionPipeline
    from kittishape.tracking.frames import CropConfig

    folders = {}
    for spec in specs:
        method = eval_method(spec)
        built = method.config()  # what the spec built: recorded as the run's settings
        folder = Path(out) / "runs" / spec.replace(":", "-")
        for seq in seqs:
            w = built.get("weights")
            cfg = PipelineConfig(
                seq=seq, root=str(root), tracks=str(tracks), out=str(folder),
                method=spec.split(":")[0], weights=str(w) if w else None,
                offline=bool(built.get("offline", False)),
                pose_refine=bool(built.get("pose_refine", True)),
                pose_gate=built.get("gate") is not None,
                crop=CropConfig(n_points=method.input_points or CropConfig().n_points))
            CompletionPipeline(cfg, quiet=quiet, overwrite=overwrite, method=method).run()
            if note:
                note(f"{spec}: sequence {seq:04d} done")
        folders[spec] = folder
    return folders


OUTPUTS = ("boxes_records.csv", "boxes_tables.csv", "boxes_tables.md", "boxes_compare.md")


def evaluate_boxes(root: Path, tracks: Path, out: Path, seqs: list[int] | None = None,
                   specs: tuple[str, ...] = ("temporal", "temporal:offline"),
                   runs: dict[str, Path] | None = None, max_dist: float = 2.0,
                   min_iou: float = 0.1, fit: bool = False, overwrite: bool = False,
                   quiet: bool = False, note: Callable[[str], None] | None = None
                   ) -> dict[str, pd.DataFrame]:
    """The whole of ``evaluate-boxes``: run the specs (resuming), score them and the given
    ``runs`` (name → results folder), write :data:`OUTPUTS` (and ``gate_fit.csv`` with
    ``fit``) into ``out``; returns the tables by name (``records``, ``tables``, ``gate_fit``).
    """
    from kittishape.errors import UserError
    from kittishape.formats.atomic import atomic_write_text

    out = Path(out)
    found = [n for n in (*OUTPUTS, "gate_fit.csv") if (out / n).exists()]
    if found and not overwrite:
        raise UserError(f"{out / found[0]} exists: pass --overwrite or choose another --out")
    avail = real_sequences(root, tracks)
    seqs = avail if seqs is None else seqs
    missing = [s for s in seqs if s not in avail]
    if missing:
        raise UserError(f"sequence {missing[0]:04d} has no scans, label_02 file or tracks "
                        f"under {root} / {tracks}")
    if not seqs:
        raise UserError(f"no sequence under {root} has scans, label_02 and tracks in {tracks}")
    folders = dict(runs or {})
    folders.update(run_specs(root, tracks, list(specs), out, seqs, overwrite, quiet, note))
    if not folders:
        raise UserError("nothing to score: give --method or --run")
    records = score_runs(root, folders, seqs, max_dist, min_iou)
    tables = error_tables(records)
    result = {"records": records, "tables": tables}
    if fit:
        result["gate_fit"] = _fit(root, tracks, out, seqs, max_dist, min_iou, overwrite, quiet)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "boxes_records.csv", records.to_csv(index=False,
                                                                float_format="%.6g"))
    atomic_write_text(out / "boxes_tables.csv", tables.to_csv(index=False, float_format="%.6g"))
    atomic_write_text(out / "boxes_tables.md", markdown_tables(tables))
    atomic_write_text(out / "boxes_compare.md", compare_markdown(tables))
    if fit:
        atomic_write_text(out / "gate_fit.csv", result["gate_fit"].to_csv(
            index=False, float_format="%.6g"))
    return result


def _fit(root: Path, tracks: Path, out: Path, seqs: list[int], max_dist: float,
         min_iou: float, overwrite: bool, quiet: bool) -> pd.DataFrame:
    """The gate fit (:mod:`kittishape.research.gate_fit`) from a run whose gate passes every
    box (``out/runs/gate-open``)."""
    from kittishape.datasets.kitti_tracking import KittiTrackingSequence
    from kittishape.methods.pose_gate import PoseGate
    from kittishape.methods.temporal import TemporalMethod
    from kittishape.research.gate_fit import fit_gate
    from kittishape.run.config import PipelineConfig
    from kittishape.run.pipeline import CompletionPipeline
    from kittishape.tracking.frames import CropConfig

    method = TemporalMethod.from_weights(
        None, gate=PoseGate(min_points=0, yaw_min_points=0, max_dims=None))
    folder = Path(out) / "runs" / "gate-open"
    matched = {}
    for seq in seqs:
        cfg = PipelineConfig(seq=seq, root=str(root), tracks=str(tracks), out=str(folder),
                             crop=CropConfig(n_points=method.input_points))
        CompletionPipeline(cfg, quiet=quiet, overwrite=overwrite, method=method).run()
        labels = KittiTrackingSequence(Path(root), "training", seq).tracks("gt")
        matched[f"{seq:04d}"] = match_boxes(pd.read_csv(folder / f"{seq:04d}" / "frames.csv"),
                                            labels, max_dist, min_iou)
    return fit_gate(matched)
