"""The panels the report's figures are made of: shapes in the object frame, bird's-eye zooms,
per-frame figures over a track; and the colours used in every figure."""

from __future__ import annotations

import numpy as np

from kittishape.figures.run_data import RunData, diag
from kittishape.geometry.boxes import transform

# colours used in every figure
OBSERVED = "crimson"
COMPLETED = "steelblue"
TRACKER = "darkorange"
REFINED = "forestgreen"
SCAN = "0.6"


def pick(frames: list[int], n: int) -> list[int]:
    """``n`` frames spread evenly over ``frames`` (all of them if fewer)."""
    if len(frames) <= n:
        return list(frames)
    idx = np.round(np.linspace(0, len(frames) - 1, n)).astype(int)
    return [frames[i] for i in idx]


# ------------------------------------------------------------------------------ drawing
def box_outline(ax, row, dims: str, **kw) -> None:
    """The tracker box in its normalised frame: ``dims`` "xz" (side) or "xy" (top)."""
    d = diag(row)
    half = {"x": row.l / 2 / d, "y": row.w / 2 / d, "z": row.h / 2 / d}
    a, b = half[dims[0]], half[dims[1]]
    ax.plot([-a, a, a, -a, -a], [-b, -b, b, b, -b], **{"color": "0.5", "lw": 0.8, "ls": "--",
                                                       **kw})


def bev_box(ax, o2v: np.ndarray, row, **kw) -> None:
    """A box's footprint (and heading) in the velodyne x-y plane."""
    l, w = row.l / 2, row.w / 2
    c = np.array([[l, w, 0], [l, -w, 0], [-l, -w, 0], [-l, w, 0], [l, w, 0]])
    p = transform(c, o2v)
    ax.plot(p[:, 0], p[:, 1], **kw)
    h = transform(np.array([[0.0, 0, 0], [l, 0, 0]]), o2v)
    ax.plot(h[:, 0], h[:, 1], **{**kw, "label": None})


def shape_axes(ax, pts: np.ndarray, dims: str, row, title: str, color: str, size: float,
                over: np.ndarray | None = None) -> None:
    i, j = "xyz".index(dims[0]), "xyz".index(dims[1])
    box_outline(ax, row, dims)
    if len(pts):
        ax.scatter(pts[:, i], pts[:, j], s=size, c=color, lw=0, alpha=0.7)
    if over is not None and len(over):
        ax.scatter(over[:, i], over[:, j], s=2.5, c=OBSERVED, lw=0)
    ax.set_xlim(-0.56, 0.56)
    ax.set_ylim(*((-0.26, 0.26) if dims[1] == "z" else (-0.3, 0.3)))
    ax.set_aspect("equal")
    names = {"x": "x (heading)", "y": "y (left)", "z": "z (up)"}
    ax.set_xlabel(f"{names[dims[0]]}, / box diagonal", fontsize=7)
    ax.set_ylabel(f"{names[dims[1]]}", fontsize=7)
    ax.tick_params(labelsize=6)
    ax.set_title(title, fontsize=8)


def empty(ax, text: str) -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", fontsize=8, wrap=True,
            transform=ax.transAxes, color="0.3")
    ax.set_xticks([])
    ax.set_yticks([])


def fmt(v: float, digits: int = 2) -> str:
    return "–" if v is None or not np.isfinite(v) else f"{v:.{digits}f}"


def bev_zoom(ax, run: RunData, row, title: str, scan: np.ndarray | None = None,
              legend: bool = False, reach: float = 1.2) -> None:
    """Bird's-eye view around one box (velodyne frame, metres): scan, crop, output, boxes."""
    o2v = run.box_to_velo(row, refined=False)
    if o2v is None:
        empty(ax, "bird's-eye view needs the dataset's calib\n(see the note on stderr)")
        ax.set_title(title, fontsize=8)
        return
    c = o2v[:2, 3]
    r = row.l / 2 + reach
    if scan is not None:
        near = scan[(np.abs(scan[:, 0] - c[0]) < r) & (np.abs(scan[:, 1] - c[1]) < r)]
        ax.scatter(near[:, 0], near[:, 1], s=1, c=SCAN, lw=0, label="scan")
    out = run.output_velo(row)
    ax.scatter(out[:, 0], out[:, 1], s=1, c=COMPLETED, lw=0, alpha=0.6, label="completed")
    obs = run.observed(row)
    if obs is not None and len(obs):
        ov = transform(obs * diag(row), o2v)
        ax.scatter(ov[:, 0], ov[:, 1], s=3, c=OBSERVED, lw=0, label="observed")
    bev_box(ax, o2v, row, color=TRACKER, lw=1.2, ls="--", label="tracker box")
    ref = run.box_to_velo(row, refined=True)
    if ref is not None:
        bev_box(ax, ref, row, color=REFINED, lw=1.2, label="refined box")
    ax.set_xlim(c[0] - r, c[0] + r)
    ax.set_ylim(c[1] - r, c[1] + r)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m] (forward)", fontsize=7)
    ax.set_ylabel("y [m] (left)", fontsize=7)
    ax.tick_params(labelsize=6)
    ax.set_title(title, fontsize=8)
    if legend:
        ax.legend(fontsize=6, loc="upper right", markerscale=4, framealpha=0.8)


def metric(ax, title: str, ylabel: str, marks: list[int], log: bool = False) -> None:
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("frame", fontsize=8)
    ax.set_ylabel(ylabel, fontsize=8)
    ax.tick_params(labelsize=7)
    ax.grid(alpha=0.3, which="both")
    for f in marks:
        ax.axvline(f, color="0.7", ls=":", lw=0.8)
    if log:
        from matplotlib.ticker import FuncFormatter, NullFormatter

        ax.set_yscale("log")
        ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
        ax.yaxis.set_minor_formatter(NullFormatter())


def spans_decades(v) -> bool:
    """All finite values positive and spread over more than a factor 20 (log axis)."""
    v = np.asarray(v, float)
    v = v[np.isfinite(v)]
    return bool(len(v) and (v > 0).all() and v.max() > 20 * v.min())


def metrics_panels(axs, runs: list[RunData], track: str, marks: list[int],
                    with_counts: bool) -> None:
    """Per-frame figures of one track for one or more runs, one line per run."""
    axs = list(axs)
    multi = len(runs) > 1
    if with_counts:
        ax = axs.pop(0)
        rows = runs[0].rows_of(track)
        ok = rows[rows.status == "ok"]
        few = rows[rows.status == "too_few_points"]
        ax.plot(ok.frame, ok.n_points, "o-", ms=3, color="0.3", label="completed")
        if len(few):
            ax.plot(few.frame, few.n_points, "x", color=OBSERVED, label="too few: skipped")
            ax.legend(fontsize=7)
        metric(ax, "points observed in the crop", "points", marks)
    panels = [("consistency: CD between consecutive outputs", "CD ×10⁴"),
              ("fidelity: observed crop → output", "mean sq. NN dist. ×10⁴"),
              ("future fidelity: crop of frame t+5 → output of t", "mean sq. NN dist. ×10⁴"),
              ("CD to ground truth (simulated data)", "CD ×10⁴")]
    for (title, ylabel), ax in zip(panels, axs):
        drawn, logs = False, []
        for k, run in enumerate(runs):
            color = f"C{k}" if multi else COMPLETED
            rows = run.rows_of(track)
            keys = set(rows.tracklet)
            if title.startswith("consistency"):
                c = run.consistency[run.consistency.tracklet.isin(keys)]
                x, y = c.frame_b.to_numpy(), c.cd_x1e4.to_numpy()
            elif title.startswith("CD to ground truth"):
                ok = rows[rows.status == "ok"]
                x, y = ok.frame.to_numpy(), ok.cd_gt_x1e4.to_numpy(float)
            else:
                fd = run.fidelity[run.fidelity.tracklet.isin(keys)]
                col = "fidelity_x1e4" if title.startswith("fidelity") else "future_fidelity_x1e4"
                x, y = fd.frame.to_numpy(), fd[col].to_numpy(float)
            if np.isfinite(y).any():
                ax.plot(x, y, "o-", ms=3, color=color,
                        label=f"{run.label} (mean {fmt(np.nanmean(y))})")
                drawn = True
                logs.append(y)
        if drawn:
            metric(ax, title, ylabel, marks, log=spans_decades(np.concatenate(logs)))
            ax.legend(fontsize=7)
        else:
            why = ("no ground truth (real data)" if "truth" in title else
                   "no observed crops in this run\n(made before *_obs.ply were written)"
                   if "fidelity" in title else "no consecutive pair")
            empty(ax, why)
            ax.set_title(title, fontsize=9)
    return axs[len(panels):]


def offset_panel(ax, run: RunData, track: str, marks: list[int]) -> None:
    """Refined box − tracker box: BEV centre offset (cm) and yaw change (degrees)."""
    ok = run.rows_of(track)
    ok = ok[ok.status == "ok"]
    # camera frame: x right, z forward; bottom centres share y up to the (tiny) pitch residual
    dxy = 100 * np.hypot(ok.ref_x - ok.x, ok.ref_z - ok.z)
    dyaw = np.degrees(np.angle(np.exp(1j * (ok.ref_ry - ok.ry))))
    ax.plot(ok.frame, dxy, "o-", ms=3, color=REFINED, label="centre offset (bird's-eye) [cm]")
    ax2 = ax.twinx()
    ax2.plot(ok.frame, dyaw, "s--", ms=3, color=TRACKER, label="yaw change [deg]")
    ax2.set_ylabel("yaw change [deg]", fontsize=8)
    ax2.tick_params(labelsize=7)
    metric(ax, "refined box − tracker box", "centre offset [cm]", marks)
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, fontsize=7)
