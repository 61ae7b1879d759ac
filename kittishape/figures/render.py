"""Figures by matplotlib (Agg, no screen): saving atomically, the car gallery, line plots.

Every figure is a :class:`matplotlib.figure.Figure` on its own Agg canvas, built without pyplot
(no global backend switch, no display), saved as PNG through :func:`save_png` (temp file +
rename).
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from kittishape.formats.atomic import atomic_write_bytes

DPI = 100


def new_figure(width_in: float, height_in: float) -> Figure:
    """A blank figure, ``width_in`` × ``height_in`` inches at :data:`DPI`."""
    fig = Figure(figsize=(width_in, height_in), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def save_png(fig: Figure, path: Path) -> Path:
    """Write ``fig`` as PNG to ``path`` atomically (the folder is created)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI, facecolor="white")
    atomic_write_bytes(Path(path), buf.getvalue())
    return Path(path)


# body, wheels, mirrors, bumpers, cabin (the blocks generator's)
PART_COLORS = np.array([[0.55, 0.62, 0.75], [0.15, 0.15, 0.15], [0.8, 0.3, 0.3],
                        [0.35, 0.38, 0.45], [0.62, 0.68, 0.8]])


def draw_mesh(ax, vertices: np.ndarray, triangles: np.ndarray, colors: np.ndarray,
              extent: float = 2.2) -> None:
    """Flat-shaded mesh on a 3D axes (3/4 view, equal aspect).

    Args:
        vertices: (V, 3) metres; triangles: (T, 3); colors: (T, 3) base colour in [0, 1].
        extent: half the box shown, metres.
    """
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    tri = vertices[triangles]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
    light = np.array([-0.4, -0.8, 0.45])
    shade = 0.3 + 0.7 * np.abs(n @ (light / np.linalg.norm(light)))
    face = np.clip(colors * shade[:, None], 0, 1)
    # edges in the face colour close the hairline seams antialiasing leaves between triangles
    ax.add_collection3d(Poly3DCollection(tri, facecolors=face, edgecolors=face, linewidths=0.3))
    ax.set(xlim=(-extent, extent), ylim=(-extent, extent), zlim=(-extent / 2, extent / 2))
    ax.set_box_aspect((2, 2, 1), zoom=1.35)
    ax.view_init(elev=18, azim=-55)  # from the front right
    ax.set_axis_off()


def gallery_figure(cars: list, cols: int = 6, source: str = "kittishape.sim.shapes"
                   ) -> Figure:
    """A grid of generated cars (``CarMesh``), body blue-grey, wheels dark, mirrors red, each
    titled with its style and ``l × w × h`` in metres; ``source`` names their generator."""
    rows = (len(cars) + cols - 1) // cols
    fig = new_figure(2.4 * cols, 1.6 * rows + 0.4)
    fig.suptitle(f"{len(cars)} generated cars ({source}): body, wheels, mirrors, bumpers")
    for k, car in enumerate(cars):
        ax = fig.add_subplot(rows, cols, k + 1, projection="3d")
        draw_mesh(ax, car.vertices, car.triangles, PART_COLORS[car.part])
        l, w, h = car.dims
        ax.set_title(f"{car.style} {l:.2f}×{w:.2f}×{h:.2f} m", fontsize=8, pad=-4)
    return fig


def line_plot(series: dict[str, np.ndarray], xlabel: str = "", ylabel: str = "",
              title: str = "", x: np.ndarray | None = None, logy: bool = False) -> Figure:
    """Lines with markers, one per series (legend outside the plot), x = 1, 2, … by default;
    ``logy`` for series spanning decades."""
    fig = new_figure(8.0, 4.5)
    ax = fig.add_subplot()
    for name, v in series.items():
        v = np.asarray(v, float)
        xs = np.arange(1, len(v) + 1) if x is None else np.asarray(x)[: len(v)]
        ax.plot(xs, v, marker="o", ms=3, label=name)
    ax.set(xlabel=xlabel, ylabel=ylabel, title=title)
    if logy:
        ax.set_yscale("log")
    ax.grid(alpha=0.3, which="both")
    if series:
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    return fig
