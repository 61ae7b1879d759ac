"""Tiny dependency-free raster output: shaded mesh thumbnails and PNG encoding (for galleries)."""

from __future__ import annotations

import itertools
import struct
import zlib
from pathlib import Path

import numpy as np

from kittishape.formats.atomic import atomic_write_bytes


def write_png(path: Path, rgb: np.ndarray) -> None:
    """Write an (H, W, 3) uint8 image as PNG, atomically."""
    h, w, _ = rgb.shape
    raw = b"".join(b"\x00" + rgb[y].tobytes() for y in range(h))

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(
            ">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    png = (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
           + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b""))
    atomic_write_bytes(Path(path), png)


def _view(azim_deg: float, elev_deg: float) -> np.ndarray:
    a, e = np.radians(azim_deg), np.radians(elev_deg)
    rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    rx = np.array([[1, 0, 0], [0, np.cos(e), -np.sin(e)], [0, np.sin(e), np.cos(e)]])
    # camera looks along +y of the rotated frame; image x right, image y up
    return rx @ rz


def render_mesh(vertices: np.ndarray, triangles: np.ndarray, size: int = 160,
                azim: float = 35.0, elev: float = 20.0, extent: float = 2.6,
                colors: np.ndarray | None = None) -> np.ndarray:
    """Flat-shaded orthographic rendering of a mesh by dense surface splatting.

    Args:
        vertices: (V, 3) metres; triangles: (T, 3).
        extent: half the field of view, metres.
        colors: optional (T, 3) per-triangle base colour in [0, 1].

    Returns:
        (size, size, 3) uint8.
    """
    from kittishape.sim.shapes import triangle_areas

    rng = np.random.default_rng(0)
    r = _view(azim, elev)
    v = vertices @ r.T
    area = triangle_areas(v, triangles)
    px = (2 * extent / size) ** 2
    counts = np.minimum((area / px * 3).astype(int) + 1, 400)
    tri = np.repeat(np.arange(len(triangles)), counts)
    r1, r2 = rng.random(len(tri)), rng.random(len(tri))
    s1 = np.sqrt(r1)
    a, b, c = (v[triangles[tri, k]] for k in range(3))
    p = (1 - s1)[:, None] * a + (s1 * (1 - r2))[:, None] * b + (s1 * r2)[:, None] * c
    n = np.cross(v[triangles[:, 1]] - v[triangles[:, 0]], v[triangles[:, 2]] - v[triangles[:, 0]])
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
    light = np.array([-0.4, -0.8, 0.45])
    light /= np.linalg.norm(light)
    shade = 0.25 + 0.75 * np.abs(n @ light)
    base = colors if colors is not None else np.tile([0.55, 0.62, 0.75], (len(triangles), 1))
    col = (base * shade[:, None])[tri]
    ix = ((p[:, 0] + extent) / (2 * extent) * size).astype(int)
    iy = ((extent - p[:, 2]) / (2 * extent) * size).astype(int)
    ok = (ix >= 0) & (ix < size) & (iy >= 0) & (iy < size)
    ix, iy, depth, col = ix[ok], iy[ok], p[ok, 1], col[ok]
    order = np.argsort(-depth)  # far first; nearer points overwrite
    img = np.ones((size, size, 3))
    img[iy[order], ix[order]] = col[order]
    return (img * 255).clip(0, 255).astype(np.uint8)


def tile(images: list[np.ndarray], cols: int) -> np.ndarray:
    """Tile equally sized (H, W, 3) images into a grid."""
    h, w, _ = images[0].shape
    rows = (len(images) + cols - 1) // cols
    out = np.full((rows * h, cols * w, 3), 255, np.uint8)
    for k, im in enumerate(images):
        out[(k // cols) * h:(k // cols + 1) * h, (k % cols) * w:(k % cols + 1) * w] = im
    return out


# 5x7 bitmap glyphs for plot labels (digits, a few letters and symbols)
_GLYPHS = {
    "0": "01110100011001110101110011000101110", "1": "00100011000010000100001000010001110",
    "2": "01110100010000100010001000100011111", "3": "11111000100010000010000011000101110",
    "4": "00010001100101010010111110001000010", "5": "11111100001111000001000011000101110",
    "6": "00110010001000011110100011000101110", "7": "11111000010001000100010000100001000",
    "8": "01110100011000101110100011000101110", "9": "01110100011000101111000010001001100",
    ".": "00000000000000000000000000110001100", "-": "00000000000000011111000000000000000",
    " ": "0" * 35,
}


def _text(img: np.ndarray, s: str, x: int, y: int, color=(0, 0, 0)) -> None:
    for k, ch in enumerate(s):
        g = _GLYPHS.get(ch)
        if g is None:
            continue
        m = np.array([int(c) for c in g], bool).reshape(7, 5)
        ys, xs = np.nonzero(m)
        ok = (y + ys < img.shape[0]) & (x + 6 * k + xs < img.shape[1])
        img[y + ys[ok], x + 6 * k + xs[ok]] = color


def line_plot(series: dict[str, np.ndarray], size: tuple[int, int] = (720, 420),
              xlabel: str = "", ylabel: str = "") -> np.ndarray:
    """A minimal line plot (no fonts needed): one colour per series, a legend strip of colours
    in series order, numeric y ticks. Returns (H, W, 3) uint8."""
    w, h = size
    img = np.full((h, w, 3), 255, np.uint8)
    x0, y0, x1, y1 = 60, 20, w - 170, h - 40
    vals = np.concatenate([np.asarray(v, float) for v in series.values()])
    lo, hi = float(np.nanmin(vals)), float(np.nanmax(vals))
    lo, hi = lo - 0.05 * (hi - lo + 1e-9), hi + 0.05 * (hi - lo + 1e-9)
    img[y1, x0:x1] = 0
    img[y0:y1, x0] = 0
    for k in range(5):
        v = lo + (hi - lo) * k / 4
        yy = int(y1 - (y1 - y0) * k / 4)
        img[yy, x0 - 4:x0] = 0
        _text(img, f"{v:.1f}", 5, yy - 3)
    colors = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
              (140, 86, 75), (227, 119, 194), (127, 127, 127)]
    n = max(len(v) for v in series.values())
    for j in range(n):
        xx = int(x0 + (x1 - x0) * j / max(n - 1, 1))
        img[y1:y1 + 4, xx] = 0
        _text(img, str(j + 1), xx - 3, y1 + 8)
    for c, v in enumerate(series.values()):
        col = colors[c % len(colors)]
        v = np.asarray(v, float)
        pts = [(int(x0 + (x1 - x0) * j / max(n - 1, 1)), int(y1 - (y1 - y0) * (v[j] - lo)
                                                             / (hi - lo))) for j in range(len(v))]
        for (ax, ay), (bx, by) in itertools.pairwise(pts):
            m = max(abs(bx - ax), abs(by - ay), 1)
            for s in np.linspace(0, 1, m + 1):
                px, py = int(np.rint(ax + s * (bx - ax))), int(np.rint(ay + s * (by - ay)))
                img[max(py - 1, 0):py + 2, max(px - 1, 0):px + 2] = col
        ly = y0 + 18 * c
        img[ly:ly + 10, x1 + 15:x1 + 35] = col
    return img
