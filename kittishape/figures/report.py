"""Figures of finished runs (``kittishape report``): a tracklet, a scene, methods side by side.

Everything is read from the results folder (``frames.csv``, the per-frame PLYs, the observed
crops ``*_obs.ply``); the scan and the calibration (for the bird's-eye views in the velodyne
frame) come from the dataset recorded in ``config.json``. Where the dataset is gone the shape
panels and the per-frame figures are still drawn and the bird's-eye panels say why they are empty.

- :func:`track_figure`: for a few frames of one track, the observed crop (tracker box's
  normalised frame) and the completed shape (canonical normalised frame, with the crop taken
  through the predicted alignment on top), side and top views, and a bird's-eye view of the
  tracker box vs the refined box; below, the per-frame figures over the whole track: points
  observed, consistency, fidelity, future fidelity, CD to ground truth (simulated data) and the
  refined box's offset from the tracker's.
- :func:`scene_figure`: one frame of a sequence, bird's-eye view of the scan with every completed
  car drawn in place (velodyne frame) and its tracker and refined boxes; a zoom on each car.
- :func:`compare_figure`: one track, several runs (methods) side by side, and their per-frame
  figures on shared axes.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from kittishape.errors import UserError
from kittishape.figures.panels import (
    COMPLETED,
    OBSERVED,
    bev_box,
    bev_zoom,
    empty,
    fmt,
    metrics_panels,
    offset_panel,
    pick,
    shape_axes,
)
from kittishape.figures.products import PRODUCTS_ROW, draw_products, fused_tracklets
from kittishape.figures.render import DPI, new_figure
from kittishape.figures.run_data import RunData

# figure geometry (inches): the PNG is exactly these times DPI
TRACK_WIDTH, TRACK_ROW, TRACK_METRICS = 17.0, 2.3, 5.6
SCENE_SIZE = (17.0, 9.5)
COMPARE_COL, COMPARE_ROW, COMPARE_METRICS = 2.6, 1.45, 3.2


def track_figure_size(n_frames: int, products: bool = False) -> tuple[int, int]:
    """(width, height) in pixels of :func:`track_figure` with ``n_frames`` shape rows (and
    the fused tracklet's panel, ``products``)."""
    extra = PRODUCTS_ROW if products else 0.0
    return round(TRACK_WIDTH * DPI), round((TRACK_ROW * n_frames + TRACK_METRICS + extra) * DPI)


def scene_figure_size() -> tuple[int, int]:
    """(width, height) in pixels of :func:`scene_figure`."""
    return round(SCENE_SIZE[0] * DPI), round(SCENE_SIZE[1] * DPI)


def compare_figure_size(n_runs: int, n_frames: int, truth: bool) -> tuple[int, int]:
    """(width, height) in pixels of :func:`compare_figure`."""
    cols = 2 * (n_runs + int(truth))
    w = max(COMPARE_COL * cols, 12.0)
    return round(w * DPI), round((COMPARE_ROW * n_frames + COMPARE_METRICS + 0.5) * DPI)




























# ------------------------------------------------------------------------------- figures
def track_figure(run: RunData, track: str, n_frames: int = 5):
    """The tracklet figure (see the module docstring). ``track``: id (all its tracklets) or a
    tracklet key such as ``1954.1``."""
    rows = run.rows_of(track)
    ok = rows[rows.status == "ok"]
    if ok.empty:
        raise UserError(f"{run.seq_dir}: track {track} has no completed frame")
    sel = pick(list(ok.frame), n_frames)
    by_frame = {int(r.frame): r for r in ok.itertuples()}
    fused = fused_tracklets(run.seq_dir, set(rows.tracklet.astype(str)))
    heights = [TRACK_ROW * len(sel), TRACK_METRICS] + ([PRODUCTS_ROW] if fused else [])
    fig = new_figure(TRACK_WIDTH, sum(heights))
    top, bottom, *products = fig.subfigures(len(heights), 1, height_ratios=heights)
    if fused:  # kittishape fuse's shape and mesh of the tracklet with the most outputs
        draw_products(products[0], run.seq_dir, fused[0])
    fid = run.fidelity.set_index(["tracklet", "frame"])
    seq = run.sequence
    n_ok, n_all = len(ok), len(rows)
    fig.suptitle(f"{run.seq_name} track {track} — {run.label}: {n_ok} completed frame(s) of "
                 f"{n_all} tracked (frames {int(ok.frame.min())}–{int(ok.frame.max())}); "
                 f"red: observed crop, blue: completed shape", fontsize=12)
    axes = top.subplots(len(sel), 5, squeeze=False,
                        gridspec_kw={"width_ratios": [1.45, 1.45, 1.45, 1.45, 0.95]})
    for i, f in enumerate(sel):
        r = by_frame[f]
        obs = run.observed(r)
        out = run.output(r)
        aligned = run.aligned(obs, r) if obs is not None else None
        fr = fid.loc[(str(r.tracklet), f)] if (str(r.tracklet), f) in fid.index else None
        fval = fmt(fr.fidelity_x1e4) if fr is not None else "–"
        fut = fmt(fr.future_fidelity_x1e4) if fr is not None else "–"
        gt = f", CD to truth {fmt(r.cd_gt_x1e4)}" if np.isfinite(r.cd_gt_x1e4) else ""
        head = f"frame {f}"
        for k, dims in enumerate(("xz", "xy")):
            view = "side" if dims == "xz" else "top"
            if obs is None:
                empty(axes[i, 2 * k], "no observed crop in this run")
            else:
                shape_axes(axes[i, 2 * k], obs, dims, r,
                            f"{head}: observed crop, {view} ({len(obs)} points)", OBSERVED, 6)
            shape_axes(axes[i, 2 * k + 1], out, dims, r,
                        f"{head}: completed, {view}" + (f" (fidelity {fval}, future {fut}{gt})"
                                                        if k == 0 else " + crop aligned"),
                        COMPLETED, 1, over=aligned)
        scan = seq.scan(f)[:, :3] if seq is not None and f in set(seq.scan_frames) else None
        bev_zoom(axes[i, 4], run, r, f"{head}: bird's-eye view", scan,
                  legend=i == 0)
    m = bottom.subplots(2, 3)
    rest = metrics_panels(m.ravel(), [run], track, sel, with_counts=True)
    offset_panel(rest[0], run, track, sel)
    return fig


def default_scene_frame(run: RunData) -> int:
    """The frame with the most completed cars (the earliest such)."""
    ok = run.frames[run.frames.status == "ok"]
    if ok.empty:
        raise UserError(f"{run.seq_dir}: no completed frame")
    counts = ok.groupby("frame").size()
    return int(counts.idxmax())


def scene_figure(run: RunData, frame: int | None = None, max_zooms: int = 6):
    """The scene figure (see the module docstring) at ``frame`` [default: the frame with the
    most completed cars]."""
    frame = default_scene_frame(run) if frame is None else int(frame)
    rows = run.frames[(run.frames.frame == frame)].sort_values("tracklet")
    ok = rows[rows.status == "ok"]
    if ok.empty:
        have = sorted(set(run.frames[run.frames.status == "ok"].frame))
        rng = f"{have[0]}–{have[-1]}" if have else "none"
        raise UserError(f"{run.seq_dir}: no completed car in frame {frame} (frames with one: "
                        f"{rng})")
    seq = run.sequence
    scan = seq.scan(frame)[:, :3] if seq is not None and frame in set(seq.scan_frames) else None
    fig = new_figure(*SCENE_SIZE)
    n_zoom = min(len(ok), max_zooms)
    zcols = 1 if n_zoom <= 2 else 2
    zrows = max(-(-n_zoom // zcols), 2 if zcols == 1 else 3)
    gs = fig.add_gridspec(zrows, 1 + zcols, width_ratios=[2.6] + [1.6 / zcols] * zcols)
    ax = fig.add_subplot(gs[:, 0])
    fid = run.fidelity.set_index(["tracklet", "frame"])
    centres = []
    for k, r in enumerate(ok.itertuples()):
        o2v = run.box_to_velo(r, refined=False)
        color = f"C{k % 10}"
        out = run.output_velo(r)
        key = (str(r.tracklet), frame)
        fv = fmt(fid.loc[key].fidelity_x1e4) if key in fid.index else "–"
        ax.scatter(out[:, 0], out[:, 1], s=1.5, c=color, lw=0, zorder=3,
                   label=f"{r.tracklet}: {int(r.n_points)} pts, fidelity {fv}")
        centres.append(out.mean(axis=0)[:2])
        if o2v is not None:
            bev_box(ax, o2v, r, color="black", lw=0.9, ls="--", zorder=4)
            ref = run.box_to_velo(r, refined=True)
            if ref is not None:
                bev_box(ax, ref, r, color=color, lw=1.3, zorder=4)
        ax.annotate(str(r.tracklet), centres[-1], xytext=(6, 6), textcoords="offset points",
                    fontsize=8, color=color, weight="bold", zorder=5)
    c = np.array(centres)
    lo = np.minimum(c.min(axis=0), 0) - 8
    hi = np.maximum(c.max(axis=0), 0) + 8
    span = max(hi - lo)
    mid = (lo + hi) / 2
    lo, hi = mid - span / 2 * np.array([1, 0.75]), mid + span / 2 * np.array([1, 0.75])
    if scan is not None:
        inb = scan[(scan[:, 0] > lo[0]) & (scan[:, 0] < hi[0]) & (scan[:, 1] > lo[1])
                   & (scan[:, 1] < hi[1])]
        # ground (the densest height band near the sensor) faint, everything above it darker
        r2 = (inb[:, :2] ** 2).sum(axis=1)
        ground = np.median(inb[r2 < 30**2, 2]) if (r2 < 30**2).any() else inb[:, 2].min()
        up = inb[:, 2] > ground + 0.3
        ax.scatter(inb[~up, 0], inb[~up, 1], s=0.2, c="0.8", lw=0, zorder=1)
        ax.scatter(inb[up, 0], inb[up, 1], s=0.5, c="0.35", lw=0, zorder=2)
        what = f"over the scan ({len(scan):,} points)"
    else:
        what = "(scan not readable: see the note on stderr)"
    ax.plot([0], [0], marker=">", ms=10, color="black", zorder=5)
    ax.annotate("ego (velodyne)", (0, 0), xytext=(8, -12), textcoords="offset points",
                fontsize=8)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x [m] (forward)")
    ax.set_ylabel("y [m] (left)")
    ax.set_title(f"bird's-eye view, velodyne frame: completed cars {what}\n(light: ground, "
                 "dark: above it); dashed black: tracker box, solid: refined box", fontsize=10)
    ax.legend(fontsize=8, loc="lower left", markerscale=5, title="tracklet", title_fontsize=8)
    ax.grid(alpha=0.2)
    fig.suptitle(f"{run.seq_name} frame {frame} — {run.label}: {len(ok)} completed car(s)",
                 fontsize=13)
    for k, r in enumerate(list(ok.itertuples())[:n_zoom]):
        zax = fig.add_subplot(gs[k // zcols, 1 + k % zcols])
        key = (str(r.tracklet), frame)
        fv = fmt(fid.loc[key].fidelity_x1e4) if key in fid.index else "–"
        bev_zoom(zax, run, r, f"{r.tracklet}: {int(r.n_points)} pts, fidelity {fv}", scan,
                  legend=k == 0)
        for s in zax.spines.values():
            s.set_edgecolor(f"C{k % 10}")
            s.set_linewidth(2)
    return fig


def compare_figure(runs: list[RunData], track: str | None = None, n_frames: int = 4):
    """Methods side by side on one track (see the module docstring); ``track`` defaults to the
    one with the most frames completed by every run."""
    if track is None:
        track = default_compare_track(runs)
    oks = []
    for run in runs:
        rows = run.rows_of(track)
        oks.append({int(r.frame): r for r in rows[rows.status == "ok"].itertuples()})
    common = sorted(set.intersection(*(set(o) for o in oks)))
    if not common:
        raise UserError(f"track {track}: no frame completed by every run")
    sel = pick(common, n_frames)
    truth = any(runs[0].truth(oks[0][f]) is not None for f in sel[:1])
    w, h = compare_figure_size(len(runs), len(sel), truth)
    fig = new_figure(w / DPI, h / DPI)
    top, bottom = fig.subfigures(2, 1, height_ratios=[COMPARE_ROW * len(sel) + 0.5,
                                                      COMPARE_METRICS])
    groups = top.subfigures(1, len(runs) + int(truth), squeeze=False)[0]
    fig.suptitle(f"{runs[0].seq_name} track {track}: " + " vs ".join(r.label for r in runs)
                 + " (blue: output, red: observed crop through the method's alignment)",
                 fontsize=12)
    for j, run in enumerate(runs):
        keys = set(run.rows_of(track).tracklet)
        fd = run.fidelity[run.fidelity.tracklet.isin(keys)]
        cons = run.consistency[run.consistency.tracklet.isin(keys)]
        groups[j].suptitle(f"{run.label}: fidelity {fmt(fd.fidelity_x1e4.mean())}, "
                           f"future {fmt(fd.future_fidelity_x1e4.mean())}, "
                           f"consistency {fmt(cons.cd_x1e4.mean())}", fontsize=9,
                           weight="bold")
        axes = groups[j].subplots(len(sel), 2, squeeze=False)
        for i, f in enumerate(sel):
            r = oks[j][f]
            obs = run.observed(r)
            aligned = run.aligned(obs, r) if obs is not None else None
            out = run.output(r)
            for k, dims in enumerate(("xz", "xy")):
                shape_axes(axes[i, k], out, dims, r, f"frame {f}, {('side', 'top')[k]}",
                            COMPLETED, 1, over=aligned)
    if truth:
        groups[-1].suptitle("ground truth (simulated)", fontsize=9, weight="bold")
        axes = groups[-1].subplots(len(sel), 2, squeeze=False)
        for i, f in enumerate(sel):
            r = oks[0][f]
            g = runs[0].truth(r)
            for k, dims in enumerate(("xz", "xy")):
                shape_axes(axes[i, k], g if g is not None else np.zeros((0, 3)), dims, r,
                            f"frame {f}, {('side', 'top')[k]}", "0.35", 1)
    m = bottom.subplots(1, 4)
    metrics_panels(m, runs, track, sel, with_counts=False)
    return fig


def default_compare_track(runs: list[RunData]) -> str:
    """The track id with the most frames completed by every run."""
    counts: dict[int, int] = {}
    common = None
    for run in runs:
        ok = run.frames[run.frames.status == "ok"]
        s = set(zip(ok.track_id.astype(int), ok.frame.astype(int)))
        common = s if common is None else common & s
    for tid, _ in common or ():
        counts[tid] = counts.get(tid, 0) + 1
    if not counts:
        raise UserError("the runs have no track completed in a common frame")
    return str(max(sorted(counts), key=lambda t: counts[t]))


def default_track(run: RunData) -> str:
    """The track id with the most completed frames."""
    ok = run.frames[run.frames.status == "ok"]
    if ok.empty:
        raise UserError(f"{run.seq_dir}: no completed frame")
    return str(int(ok.groupby("track_id").size().idxmax()))


# ---------------------------------------------------------------------------- one call
def write_report(seq_dirs: list[Path], track: str | None = None, frame: int | None = None,
                 compare: bool = False, n_frames: int | None = None, out: Path | None = None,
                 overwrite: bool = False) -> tuple[Path, str, list[str]]:
    """Draw the figure asked for and write it (atomically, never over a file unless
    ``overwrite``).

    ``compare``: the runs side by side on ``track``; else with ``track`` the tracklet figure,
    without it the scene figure at ``frame``. The default ``out`` is ``SSSS/report/…png`` in the
    (first) run folder.

    Returns:
        The PNG's path, what it shows (one line) and the notes gathered on the way.
    """
    from kittishape.figures.render import save_png

    runs = [RunData(sd) for sd in seq_dirs]
    labels: dict[str, int] = {}
    for r in runs:  # the same method twice: tell them apart by their results folder
        labels[r.label] = labels.get(r.label, 0) + 1
    for r in runs:
        if labels[r.label] > 1:
            r.label = f"{r.label} ({r.seq_dir.parent.name})"
    base = runs[0].seq_dir / "report"
    if compare:
        track = track or default_compare_track(runs)
        fig = compare_figure(runs, track, n_frames or 4)
        what = f"{len(runs)} runs compared on track {track}"
        default = base / f"compare_{_safe(track)}.png"
    elif track is not None:
        fig = track_figure(runs[0], track, n_frames or 5)
        what = f"track {track}"
        default = base / f"track_{_safe(track)}.png"
    else:
        frame = default_scene_frame(runs[0]) if frame is None else frame
        fig = scene_figure(runs[0], frame)
        what = f"scene at frame {frame}"
        default = base / f"scene_{frame:06d}.png"
    path = Path(out) if out is not None else default
    if path.exists() and not overwrite:
        raise UserError(f"{path} exists: pass --overwrite or choose another --out")
    if path.suffix.lower() != ".png":
        raise UserError(f"{path}: the report is a PNG (name it .png)")
    save_png(fig, path)
    notes = list(dict.fromkeys(n for r in runs for n in r.notes))
    return path, what, notes


def report_dirs(run_dirs: list[Path], seq: int | None) -> list[Path]:
    """One finished sequence folder per RUN_DIR (``report``'s arguments); a results folder
    holding several sequences needs ``seq``."""
    from kittishape.run.results import sequence_dirs

    seq_dirs = []
    for rd in run_dirs:
        found = sequence_dirs(Path(rd), seq)
        if len(found) > 1:
            raise UserError(f"{rd} holds sequences {', '.join(p.name for p in found)}: "
                            "pass --seq")
        seq_dirs.append(found[0])
    return seq_dirs


def _safe(track: str) -> str:
    return str(track).replace("/", "_")
