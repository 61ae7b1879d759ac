"""A second car generator, of convex blocks: cars the network was never trained on.

The training cars (:mod:`kittishape.sim.shapes`) are lofts: smooth superellipse sections along
the length, the cabin flowing out of the body. These are made differently: a lower body and a
cabin, each the convex hull of a few stations (flat faces, sharp edges, chamfered ends), the
cabin a separate narrower block standing on the body (a step at the belt line), low-poly
wheels flush with the body's sides, optional mirrors and a rear spoiler. The cabin's placement
gives the kind of car: three-box (boot and bonnet), two-box (hatch), one-box (van) or pickup
(cabin ahead of a flat rear deck). Dimensions come from the same KITTI fit
(:func:`~kittishape.sim.shapes.sample_dims`), so that the cars differ from the training cars
in shape, not in size. Used to fit the quality calibration on cars unlike the training cars
(``kittishape simulate --generator blocks``); never for training.

A third kind, ``rounded`` (``--generator rounded``), is the same cars with every block's edges
and corners rounded (the hull of spheres at its corners, pulled in so that the car keeps its
box): between the sharp blocks and the smooth lofts, a third kind of car for the fits across
kinds (``fuse-eval --select fit-sets``). Its radii come from a stream of their own, so a seed
gives the same car in both kinds, sharp or rounded.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from functools import partial

import numpy as np

from kittishape.errors import UserError
from kittishape.sim.shapes import (
    CarMesh,
    box_mesh,
    cylinder_y,
    generate_car,
    merge_parts,
    sample_dims,
)

GENERATOR = "blocks"
ROUNDED = "rounded"
BEYOND = "beyond"  # the training lofts drawn outside their ranges (kittishape.sim.shapes)
GENERATORS = ("procedural", GENERATOR, ROUNDED, BEYOND)  # the training cars', and three others
CABINS = ("three-box", "two-box", "one-box", "pickup")
CABIN = 4  # CarMesh part kind of the cabin block (its own kind: the truth drops what it hides)


def car_generator(name: str) -> tuple[Callable[[int], CarMesh], str]:
    """(seed → car, the module) of a generator named in :data:`GENERATORS`."""
    if name == "procedural":
        return generate_car, "kittishape.sim.shapes"
    if name == GENERATOR:
        return generate_block_car, "kittishape.sim.blocks"
    if name == ROUNDED:
        return generate_rounded_car, "kittishape.sim.blocks"
    if name == BEYOND:
        return partial(generate_car, beyond=True), "kittishape.sim.shapes (beyond)"
    raise UserError(f"unknown car generator {name!r} (one of {', '.join(GENERATORS)})")


def convex_block(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closed, outward-facing triangle mesh of the convex hull of (N, 3) points."""
    from scipy.spatial import ConvexHull

    hull = ConvexHull(points)
    v = points[hull.vertices]
    remap = np.full(len(points), -1)
    remap[hull.vertices] = np.arange(len(hull.vertices))
    t = remap[hull.simplices]
    # ConvexHull does not orient its facets: make each face its outward normal's
    n = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    flip = np.einsum("ij,ij->i", n, hull.equations[:, :3]) < 0
    t[flip] = t[flip][:, ::-1]
    return v, t.astype(np.int32)


def _fibonacci_sphere(n: int = 26) -> np.ndarray:
    """(n + 6, 3) unit vectors: a Fibonacci sphere and its six poles (they keep a box's faces)."""
    k = np.arange(n) + 0.5
    phi, z = k * math.pi * (3 - math.sqrt(5)), 1 - 2 * k / n
    ring = np.sqrt(1 - z**2)
    return np.r_[np.c_[ring * np.cos(phi), ring * np.sin(phi), z], np.eye(3), -np.eye(3)]


_SPHERE = _fibonacci_sphere()


def rounded_block(points: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`convex_block` of (N, 3) ``points`` with edges and corners rounded by ``radius``
    (metres; 0: sharp): the hull of spheres at the points pulled in per axis by the radius, so
    that its bounding box is the points' own."""
    if radius <= 0:
        return convex_block(points)
    lo, hi = points.min(0), points.max(0)
    mid, half = (lo + hi) / 2, (hi - lo) / 2
    r = min(radius, 0.45 * float(half.min()))
    inner = mid + (points - mid) * (half - r) / np.maximum(half, 1e-9)
    return convex_block((inner[:, None, :] + r * _SPHERE[None]).reshape(-1, 3))


def _stations(rows: list[tuple[float, float, float, float]]) -> np.ndarray:
    """(4·K, 3) corner points of stations (x, z_low, z_high, half width)."""
    return np.array([(x, s * hw, z) for x, zl, zh, hw in rows for s in (-1, 1)
                     for z in (zl, zh)], np.float64)


def generate_block_car(seed: int, dims: tuple[float, float, float] | None = None,
                       cabin: str | None = None, rounding: float = 0.0) -> CarMesh:
    """One car of blocks, deterministic given ``seed`` (see the module docs).

    Args:
        dims: (l, w, h) metres; drawn from the KITTI fit when None.
        cabin: one of :data:`CABINS`; drawn when None.
        rounding: the radius of the body's and the cabin's edges, as a share of the height
            (0: sharp; :func:`generate_rounded_car`).

    Returns:
        A :class:`CarMesh` exactly inside its ``l × w × h`` box (x forward, z up); parts 0 the
        lower body, :data:`CABIN` the cabin (its sides glass), 1 wheels, 2 mirrors, 3 the
        spoiler; ``style`` is ``blocks-<cabin>``.
    """
    rng = np.random.default_rng([seed, 0xB10C])
    l, w, h = dims if dims is not None else sample_dims(rng)
    cabin = cabin or CABINS[int(rng.choice(len(CABINS), p=[0.4, 0.3, 0.15, 0.15]))]
    z0, top = -h / 2, h / 2
    mirrors = rng.random() < 0.6
    hw = w / 2 - (0.07 if mirrors else 0.0)

    # lower body: four stations, chamfered at both ends in side and plan view
    z_b = z0 + rng.uniform(0.08, 0.18) * h
    z_rear = z0 + rng.uniform(0.45, 0.68) * h
    z_front = z0 + rng.uniform(0.40, 0.60) * h
    rx, fx = rng.uniform(0.02, 0.14, 2) * l
    body = _stations([
        (-l / 2, z_b + rng.uniform(0.0, 0.08) * h, z_rear - rng.uniform(0.0, 0.10) * h,
         hw * rng.uniform(0.75, 0.97)),
        (-l / 2 + rx, z_b, z_rear, hw),
        (l / 2 - fx, z_b, z_front, hw),
        (l / 2, z_b + rng.uniform(0.02, 0.10) * h, z_front - rng.uniform(0.03, 0.14) * h,
         hw * rng.uniform(0.75, 0.97)),
    ])

    # cabin: a block on the body, its base where the body's top is at its ends
    if cabin == "three-box":
        xr, xf = rng.uniform(-0.32, -0.15) * l, rng.uniform(0.10, 0.28) * l
    elif cabin == "two-box":
        xr, xf = -l / 2 + rng.uniform(0.02, 0.08) * l, rng.uniform(0.10, 0.28) * l
    elif cabin == "one-box":
        xr, xf = -l / 2 + rng.uniform(0.01, 0.04) * l, rng.uniform(0.30, 0.42) * l
    else:
        xr, xf = rng.uniform(-0.12, 0.02) * l, rng.uniform(0.22, 0.36) * l
    span = xf - xr
    xr_top = xr + rng.uniform(0.0, 0.25) * span
    xf_top = max(xf - rng.uniform(0.15, 0.45) * span, xr_top + 0.25 * span)
    body_top = np.interp([xr, xf], [-l / 2 + rx, l / 2 - fx], [z_rear, z_front])
    z_cab = float(min(body_top)) - 0.02  # sunk into the body: one solid
    c_hw = hw * rng.uniform(0.82, 0.98)
    cab = _stations([(xr, z_cab, z_cab, c_hw), (xf, z_cab, z_cab, c_hw),
                     (xr_top, top, top, c_hw * (1 - rng.uniform(0.05, 0.25))),
                     (xf_top, top, top, c_hw * (1 - rng.uniform(0.05, 0.25)))])
    parts = [rounded_block(body, rounding * h), rounded_block(cab, rounding * h)]
    kinds = [0, CABIN]
    r = float(np.clip(rng.uniform(0.17, 0.25) * h, 0.25, 0.42))
    t_w = rng.uniform(0.16, 0.25)
    base = rng.uniform(0.55, 0.68) * l
    room = l / 2 - r - base / 2  # the wheels stay inside the length
    mid = float(np.clip(rng.uniform(-0.04, 0.04) * l, -room, room))
    for xw in (mid - base / 2, mid + base / 2):
        for s in (-1, 1):
            parts.append(cylinder_y(r, t_w, (xw, s * (hw - t_w / 2), z0 + r), n=12))
            kinds.append(1)
    if mirrors:
        xm = xf - 0.05 * span
        zm = max(body_top[1], z_cab) + 0.05
        for s in (-1, 1):
            lo, hi = (xm - 0.08, s * (c_hw - 0.04), zm - 0.05), (xm + 0.08, s * w / 2, zm + 0.06)
            parts.append(box_mesh(np.minimum(lo, hi), np.maximum(lo, hi)))
            kinds.append(2)
    if cabin == "three-box" and rng.random() < 0.3:
        z_s = z_rear - 0.01
        parts.append(box_mesh((-l / 2 + 0.02 * l, -0.85 * hw, z_s),
                              (-l / 2 + rng.uniform(0.08, 0.14) * l, 0.85 * hw,
                               min(z_s + rng.uniform(0.04, 0.10) * h, top))))
        kinds.append(3)

    vertices, triangles = merge_parts([v for v, _ in parts], [t for _, t in parts])
    part = np.concatenate([np.full(len(t), k, np.int8) for (_, t), k in zip(parts, kinds)])
    n = np.cross(vertices[triangles[:, 1]] - vertices[triangles[:, 0]],
                 vertices[triangles[:, 2]] - vertices[triangles[:, 0]])
    nz = np.abs(n[:, 2]) / np.maximum(np.linalg.norm(n, axis=1), 1e-12)
    glass = (part == CABIN) & (nz < 0.9)
    style = f"{ROUNDED if rounding > 0 else GENERATOR}-{cabin}"
    return CarMesh(vertices, triangles, part, (float(l), float(w), float(h)), style, seed, glass)


def generate_rounded_car(seed: int, dims: tuple[float, float, float] | None = None,
                         cabin: str | None = None) -> CarMesh:
    """:func:`generate_block_car`'s car of ``seed`` with its blocks rounded: a radius of
    0.06–0.16 of the height (from a stream of its own), style ``rounded-<cabin>``."""
    rounding = float(np.random.default_rng([seed, 0x40D]).uniform(0.06, 0.16))
    return generate_block_car(seed, dims, cabin, rounding)


class GeneratedCars:
    """A simulated sequence's cars of ``generator`` (one of :data:`GENERATORS` but the training
    cars': a :class:`~kittishape.sim.sequence.CarSource`; ``kittishape simulate --generator
    blocks`` / ``rounded`` / ``beyond``)."""

    def __init__(self, generator: str = GENERATOR) -> None:
        self.generator = generator
        self._make = car_generator(generator)[0]

    def make(self, i: int, seed: int) -> CarMesh:
        return self._make(seed)

    def truth(self, car: CarMesh, n: int, seed: int) -> np.ndarray:
        from kittishape.sim.shapes import ground_truth_points

        return ground_truth_points(car, n, seed=seed)

    def info(self, i: int) -> dict:
        return {"generator": self.generator}
