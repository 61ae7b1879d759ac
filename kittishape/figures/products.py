"""The tracklet report's products panel: the fused shape (side and top) and its mesh.

Drawn by :func:`kittishape.report.track_figure` under the per-frame plots when the tracklet
was fused (``TTTT/shape.ply``); everything comes from the run folder.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from kittishape.formats.mesh import read_mesh_ply
from kittishape.formats.ply import read_ply
from kittishape.formats.table import read_rows

PRODUCTS_ROW = 3.0  # inches of figure the panel takes
FUSED = "teal"


def fused_tracklets(seq_dir: Path, keys: set[str]) -> list[dict[str, str]]:
    """tracklets.csv rows of ``keys`` that were fused (most outputs first)."""
    got = read_rows(Path(seq_dir) / "tracklets.csv")
    if got is None:
        return []
    rows = [r for r in got[1] if r["tracklet"] in keys and r["status"] == "fused"
            and (Path(seq_dir) / r["shape"]).is_file()]
    return sorted(rows, key=lambda r: -int(r["outputs"]))


def draw_products(subfig, seq_dir: Path, t: dict[str, str]) -> None:
    """Fill ``subfig`` with one fused tracklet's shape (side, top) and mesh (3/4 view)."""
    seq_dir = Path(seq_dir)
    pts = read_ply(seq_dir / t["shape"]).astype(np.float64)
    q = float(t["quality"]) if t.get("quality") else math.nan
    subfig.suptitle(
        f"tracklet {t['tracklet']} fused from {t['outputs']} outputs: {len(pts)} points "
        f"(teal; {t['observed']} crop points, {t['mirrored']} mirrored), quality {q:.2f} "
        f"(expected CD {float(t['expected_cd_x1e4'] or 'nan'):.2f})", fontsize=10)
    axes = subfig.subplots(1, 3, gridspec_kw={"width_ratios": [1.6, 1.6, 1.2]})
    for ax, (i, j, name) in zip(axes[:2], ((0, 2, "side"), (0, 1, "top"))):
        ax.scatter(pts[:, i], pts[:, j], s=0.3, c=FUSED, lw=0)
        ax.set_aspect("equal")
        ax.set_xlim(-0.56, 0.56)
        ax.set_ylim(*((-0.26, 0.26) if j == 2 else (-0.3, 0.3)))
        ax.set_title(f"fused shape, {name} (tracklet frame, / its median box diagonal "
                     f"{float(t['scale_m']):.2f} m)", fontsize=8)
        ax.tick_params(labelsize=6)
    ax = axes[2]
    if t.get("mesh") and (seq_dir / t["mesh"]).is_file():
        v, tri = read_mesh_ply(seq_dir / t["mesh"])
        ax.remove()
        ax = subfig.add_subplot(1, 3, 3, projection="3d")
        from kittishape.figures.render import draw_mesh

        colors = np.broadcast_to(np.array([0.45, 0.66, 0.66]), (len(tri), 3))
        draw_mesh(ax, v.astype(np.float64), tri, colors, extent=0.5)
        wt = "watertight" if t.get("watertight") == "1" else "not watertight"
        ax.set_title(f"mesh: {t['mesh_triangles']} triangles, {wt} (Poisson depth "
                     f"{t['mesh_depth']})", fontsize=8)
    else:
        ax.text(0.5, 0.5, "no mesh (kittishape fuse --no-mesh)", ha="center", va="center",
                fontsize=8, transform=ax.transAxes)
        ax.set_axis_off()


def products_figure(seq_dir: Path, tracklet: str | None = None, width: float = 12.0):
    """The products panel alone, for one fused tracklet [default: the one with the most
    outputs]; a :class:`~matplotlib.figure.Figure`."""
    from kittishape.errors import UserError
    from kittishape.figures.render import new_figure

    got = read_rows(Path(seq_dir) / "tracklets.csv")
    keys = {r["tracklet"] for r in got[1]} if got else set()
    rows = fused_tracklets(seq_dir, {tracklet} if tracklet else keys)
    if not rows:
        raise UserError(f"{seq_dir}: no fused tracklet {tracklet or ''} (kittishape fuse first)")
    fig = new_figure(width, PRODUCTS_ROW * width / 17.0 * 1.25)
    draw_products(fig, seq_dir, rows[0])
    return fig
