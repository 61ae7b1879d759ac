"""From a scan and a frame's boxes to normalised object frames (the network's input).

For each box: the scan points inside the box enlarged by ``margin``, minus ground points, mapped
into the normalised object frame (centre at the box centre, x along the heading, z up, scaled by
1 / box diagonal) and resampled to ``n_points`` (fewer points are lifted by repeating random
ones, as the paper does). The transform is kept, so every output can go back to the velodyne frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from kittishape.formats.kitti import Calib, TrackRow
from kittishape.geometry.boxes import box_diagonal, object_to_velo, points_in_box, transform
from kittishape.neighbours.xy import native_within_xy, within_xy
from kittishape.tracking.extent import Span


@dataclass(frozen=True)
class CropConfig:
    """How boxes are cut out of scans (metres unless stated)."""

    n_points: int = 2048  # points per normalised frame
    margin: float = 0.1  # box enlarged by this on every side
    ground: float = 0.1  # drop points less than this above the box bottom (0: keep them)
    min_points: int = 5  # fewer points in the crop: the frame is recorded but not completed


@dataclass
class NormalisedFrame:
    """One tracked box in one frame, cropped and normalised.

    Attributes:
        points: (n_points, 3) float32 in the normalised object frame (empty if not ``ok``).
        observed: (n, 3) float32, the crop's distinct points in the normalised frame.
        obj_to_velo: (4, 4) float64, metric object frame → velodyne.
        scale: box diagonal in metres (normalised = metric / scale).
        span: where the car's points run along the heading (:mod:`kittishape.tracking.extent`),
            and ``length``: its tracklet's length so far; None where the run does not measure.
    """

    tracklet: str
    row: TrackRow
    points: np.ndarray
    observed: np.ndarray
    obj_to_velo: np.ndarray
    scale: float
    span: Span | None = None
    length: float | None = None

    @property
    def frame(self) -> int:
        return self.row.frame

    @property
    def n_observed(self) -> int:
        return len(self.observed)

    def to_velo(self, pts: np.ndarray) -> np.ndarray:
        """(M, 3) normalised object frame → (M, 3) velodyne frame, float64."""
        return transform(np.asarray(pts, np.float64) * self.scale, self.obj_to_velo)

    def from_velo(self, pts: np.ndarray) -> np.ndarray:
        """(M, 3) velodyne frame → (M, 3) normalised object frame, float64."""
        return transform(np.asarray(pts, np.float64), np.linalg.inv(self.obj_to_velo)) / self.scale


MIN_BOX_DIAG = 0.01  # metres: a smaller box is no object, and its normalised crop (points /
# diagonal) overflows what a network's float32 distances can hold


def degenerate(row: TrackRow) -> str | None:
    """Why a box cannot be cropped and normalised (its diagonal is under :data:`MIN_BOX_DIAG`),
    or None; such a frame is recorded as ``bad_box`` with this reason."""
    diag = box_diagonal(row)
    if diag >= MIN_BOX_DIAG:
        return None
    return f"degenerate box: diagonal {diag:.3g} m, under {MIN_BOX_DIAG:g} m"


def resample(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Resample (k, 3) points to exactly (n, 3): a random subset, or all plus random repeats."""
    k = len(points)
    if k >= n:
        idx = rng.choice(k, n, replace=False)
    else:
        idx = np.concatenate([np.arange(k), rng.choice(k, n - k, replace=True)])
    return points[idx]


class ScanIndex:
    """A scan's points bucketed by a coarse xy grid (``cell`` metres), built once per scan, so
    that each box's crop looks at the points of the few cells around it instead of all of them.

    :meth:`candidates` returns indices (in ascending order unless asked otherwise), a superset
    of every point within ``reach`` of the centre in xy: the crop then runs its exact test on
    those rows only, and gets the same points in the same order as from the whole scan.
    """

    CLIP = 4096  # cells either side of the origin; points beyond share the edge cells
    MAX_CELLS = 1 << 16  # the grid's cells at most (for the default cell size)

    def __init__(self, scan_xyz: np.ndarray, cell: float | None = None) -> None:
        """``cell``: the grid's cell in metres; None: 2 m, or coarser (doubling, at most 16
        times) while the grid would have more than :attr:`MAX_CELLS` cells (a scan spanning
        kilometres). Any cell gives the same crops; small ones hand the crop fewer candidates."""
        xy = np.asarray(scan_xyz[:, :2], np.float64)
        self.cell = 2.0 if cell is None else float(cell)
        for _ in range(17):
            ij = self._cells(xy)
            i, j = ij[:, 0], ij[:, 1]
            # a grid just large enough for this scan: cells (lo_i + a, lo_j + b)
            self.lo = (int(i.min()), int(j.min())) if len(i) else (0, 0)
            self.shape = ((int(i.max()) - self.lo[0] + 1, int(j.max()) - self.lo[1] + 1)
                          if len(i) else (1, 1))
            if cell is not None or self.shape[0] * self.shape[1] <= self.MAX_CELLS:
                break
            self.cell *= 2
        key = (i - self.lo[0]) * self.shape[1] + (j - self.lo[1])
        # the same stable order from 16-bit keys where they fit (NumPy's radix sort)
        small = self.shape[0] * self.shape[1] <= 1 << 16
        self.order = np.argsort(key.astype(np.uint16) if small else key, kind="stable")
        counts = np.bincount(key, minlength=self.shape[0] * self.shape[1])
        self.start = np.concatenate([[0], np.cumsum(counts)])

    def _cells(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) x, y → (N, 2) int64 cells: floor(v / cell) in float64, clipped."""
        f = np.asarray(xy, np.float64) / self.cell  # a new array: floored in place
        np.floor(f, out=f)
        np.clip(f, -self.CLIP, self.CLIP, out=f)
        return f.astype(np.int64)

    def _cell(self, v: float) -> int:
        """One coordinate's cell, as :meth:`_cells` (floats: no array round trip)."""
        f = float(v) / self.cell
        if not math.isfinite(f):
            return int(self._cells(np.array([[v, v]]))[0, 0])
        return min(max(math.floor(f), -self.CLIP), self.CLIP)

    def candidates(self, cx: float, cy: float, reach: float, ordered: bool = True) -> np.ndarray:
        """Indices of the points in the cells within ``reach`` (+ one cell) of (cx, cy):
        ascending, or (``ordered=False``) cell by cell, for a caller that filters first."""
        rows, cols = self.shape
        i0 = max(self._cell(cx - reach) - 1 - self.lo[0], 0)
        i1 = min(self._cell(cx + reach) + 1 - self.lo[0], rows - 1)
        j0 = max(self._cell(cy - reach) - 1 - self.lo[1], 0)
        j1 = min(self._cell(cy + reach) + 1 - self.lo[1], cols - 1)
        if i0 > i1 or j0 > j1:
            return np.zeros(0, np.int64)
        parts = [self.order[self.start[i * cols + j0]:self.start[i * cols + j1 + 1]]
                 for i in range(i0, i1 + 1)]
        found = np.concatenate(parts)
        return np.sort(found) if ordered else found


def crop_box(scan_xyz: np.ndarray, row: TrackRow, calib: Calib, cfg: CropConfig,
             index: ScanIndex | None = None) -> tuple[np.ndarray, np.ndarray, float]:
    """Points of a scan inside one box, in the metric object frame.

    Args:
        scan_xyz: (N, 3) velodyne points, metres (more columns are ignored).
        index: the scan's :class:`ScanIndex` (same result, faster for many boxes per scan).

    Returns:
        (k, 3) float64 points in the metric object frame, the (4, 4) object → velodyne transform,
        and the box diagonal in metres.
    """
    o2v = object_to_velo(row, calib)
    diag = box_diagonal(row)
    # cheap cylinder pre-filter in velodyne xy before the full transform
    reach = _reach(diag, cfg)
    if index is None:
        d = scan_xyz[:, :2] - o2v[:2, 3]
        near = scan_xyz[(d * d).sum(axis=1) <= reach * reach, :3]
    else:  # the same test on the candidates only; the few that pass back in scan order
        cand = index.candidates(o2v[0, 3], o2v[1, 3], reach, ordered=False)
        d = scan_xyz[cand, :2] - o2v[:2, 3]
        near = scan_xyz[np.sort(cand[(d * d).sum(axis=1) <= reach * reach]), :3]
    return _in_box(near, row, o2v, cfg), o2v, diag


def crop_boxes(scan_xyz: np.ndarray, rows: list[TrackRow], calib: Calib, cfg: CropConfig
               ) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """:func:`crop_box` for each of one scan's boxes, the same results: the pre-filter for all
    of them in one pass over a float32 scan (native kernel, :func:`within_xy`), else through a
    :class:`ScanIndex` (several boxes) or the whole scan (one)."""
    if not rows:
        return []
    if not (native_within_xy() and scan_xyz.dtype == np.float32):
        index = ScanIndex(scan_xyz) if len(rows) > 1 else None
        return [crop_box(scan_xyz, r, calib, cfg, index) for r in rows]
    o2vs = [object_to_velo(r, calib) for r in rows]
    diags = [box_diagonal(r) for r in rows]
    reach = [_reach(d, cfg) for d in diags]
    near = within_xy(scan_xyz, [o2v[:2, 3] for o2v in o2vs], [r * r for r in reach])
    return [(_in_box(scan_xyz[idx, :3], r, o2v, cfg), o2v, d)
            for idx, r, o2v, d in zip(near, rows, o2vs, diags)]


def _reach(diag: float, cfg: CropConfig) -> float:
    """The pre-filter's radius in xy around a box centre (metres): half the diagonal + margin."""
    return diag / 2 + cfg.margin


def _in_box(near: np.ndarray, row: TrackRow, o2v: np.ndarray, cfg: CropConfig) -> np.ndarray:
    """(k, 3) velodyne points near a box → those inside it (enlarged by the margin, above the
    ground cut), (k', 3) float64 in the metric object frame, in the order given."""
    obj = transform(near.astype(np.float64), np.linalg.inv(o2v))
    keep = points_in_box(obj, row.l, row.w, row.h, cfg.margin)
    if cfg.ground > 0:
        keep &= obj[:, 2] >= -row.h / 2 + cfg.ground
    return obj[keep]


def normalise_frame(scan_xyz: np.ndarray, row: TrackRow, calib: Calib, cfg: CropConfig,
                    tracklet: str, rng: np.random.Generator, index: ScanIndex | None = None
                    ) -> NormalisedFrame:
    """Crop one box from a scan and normalise it (see module docstring); ``index``: the scan's
    :class:`ScanIndex` (same result)."""
    return normalise_crop(crop_box(scan_xyz, row, calib, cfg, index), row, cfg, tracklet, rng)


def normalise_crop(crop: tuple[np.ndarray, np.ndarray, float], row: TrackRow, cfg: CropConfig,
                   tracklet: str, rng: np.random.Generator) -> NormalisedFrame:
    """A box's crop (what :func:`crop_box` returns) → its :class:`NormalisedFrame`."""
    obj, o2v, diag = crop
    observed = (obj / diag).astype(np.float32)
    if len(observed) >= max(cfg.min_points, 1):
        pts = resample(observed, cfg.n_points, rng)
    else:
        pts = np.zeros((0, 3), np.float32)
    return NormalisedFrame(tracklet, row, pts, observed, o2v, diag)
