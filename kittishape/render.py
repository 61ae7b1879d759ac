"""Tiny dependency-free raster output: shaded mesh thumbnails and PNG encoding (for galleries)."""

from __future__ import annotations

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
