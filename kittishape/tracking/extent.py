"""A box's length from the scan: where the car's points end along its heading.

A detector fits a car-sized box to a long car or a van and anchors it on the face it sees, so the
box's centre falls short of the true one by half the missing length: on real 0000 the tracker's
boxes are 0.29 m short on average, and one van's (5.53 m, boxed 4.23 m) is 42% of the sequence's
centre error (docs/history.md, "The boxes' length"). The scan shows where the car ends: the
points in the box's side band, above the road, that continue the box's own points along its
heading with no gap longer than ``gap``. Each end of the refined box moves out to where they end,
less ``tolerance`` (a label's slack and the lidar's noise); never in, because a sparse or occluded
crop ends short of the car.

A car's length does not change along a tracklet: its length is the median of its frames' spans
(hi − lo, the frames with at least ``dense`` crop points; online those seen so far, offline all),
and a frame's box shorter than that grows at its far end (away from the sensor; the near end is
the one in view) until it reaches it; seen from beside, the flank shows both ends, and the frame's
own span is the measure. The spans, not the tracker's lengths: a tracker whose box
is too long in the near frames would lengthen the far ones too. A crop under ``min_points`` keeps
the tracker's box, as the pose gate keeps it (:mod:`kittishape.methods.pose_gate`).

Units are metres in the tracker box's metric object frame (x along the heading, z up).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from kittishape.formats.kitti import Calib, TrackRow
from kittishape.geometry.boxes import box_diagonal, object_to_velo, transform
from kittishape.neighbours.xy import within_xy

if TYPE_CHECKING:  # frames.py imports Span from here
    from kittishape.tracking.frames import NormalisedFrame


@dataclass(frozen=True)
class ExtentConfig:
    """How far a box's ends may move to the scan's points (metres unless stated)."""

    reach: float = 1.5  # searched beyond each end of the box; an end moves at most this far
    gap: float = 0.4  # an empty stretch this long along the heading ends the car
    tolerance: float = 0.1  # points this far beyond an end do not move it
    band: float = 0.15  # beyond the box's sides, still the car's
    ground: float = 0.3  # above the box's bottom: lower points may be the road or a kerb
    top: float = 0.2  # above the box's top
    min_points: int = 30  # crop points below which the tracker's box is kept
    dense: int = 200  # crop points from which a frame's length counts for its tracklet's
    min_frames: int = 3  # dense frames before the tracklet's length is used
    end_points: int = 3  # a run ends at its third outermost point: stray returns chain on


@dataclass(frozen=True)
class Span:
    """Where a car's points run along its box's heading, and the length they measure.

    Attributes:
        lo, hi: the ends of the connected run of points through the box, x in the tracker box's
            frame (NaN: too few points inside the box to tell).
        near: +1 where the sensor lies beyond the box's +x end (on its heading's line), −1
            beyond its −x end, 0 beside the box (the flank in view shows both ends).
    """

    lo: float
    hi: float
    near: float

    @property
    def known(self) -> bool:
        return bool(np.isfinite(self.lo))

    @property
    def length(self) -> float:
        """hi − lo: the car's length where the crop shows both its ends (shorter where one is
        hidden); the tracklet's median of it decides (:class:`TrackletLengths`)."""
        return self.hi - self.lo


def band_along(obj: np.ndarray, row: TrackRow, cfg: ExtentConfig) -> np.ndarray:
    """Sorted x of the points (metric object frame, (N, 3)) in the box's side band, above the
    road and within ``reach`` of its ends: (k,) float64."""
    keep = ((np.abs(obj[:, 1]) <= row.w / 2 + cfg.band)
            & (obj[:, 2] >= -row.h / 2 + cfg.ground) & (obj[:, 2] <= row.h / 2 + cfg.top)
            & (np.abs(obj[:, 0]) <= row.l / 2 + cfg.reach))
    return np.sort(obj[keep, 0])


def span_of(xs: np.ndarray, row: TrackRow, near: float, cfg: ExtentConfig) -> Span:
    """The connected run of the sorted ``xs`` (:func:`band_along`) through the box: grown from
    the box's own points outward while the next point is nearer than ``gap``, its ends at its
    ``end_points``-th outermost points (one or two stray returns, spray or a mixed pixel at an
    edge, chain the run on by up to a gap each and do not show the car)."""
    half = row.l / 2
    inside = np.flatnonzero(np.abs(xs) <= half)
    if len(inside) < 3:
        return Span(float("nan"), float("nan"), near)
    steps = np.diff(xs) >= cfg.gap  # step i: between xs[i] and xs[i + 1]
    i0, i1 = int(inside[0]), int(inside[-1])
    breaks_lo = np.flatnonzero(steps[:i0])
    breaks_hi = np.flatnonzero(steps[i1:])
    j0 = int(breaks_lo[-1] + 1 if len(breaks_lo) else 0)
    j1 = int(i1 + breaks_hi[0] if len(breaks_hi) else len(xs) - 1)
    k = cfg.end_points - 1
    # never inside the box's own points
    lo = float(xs[min(j0 + k, i0)])
    hi = float(xs[max(j1 - k, i1)])
    return Span(lo, hi, near)


def measure_spans(scan_xyz: np.ndarray, rows: list[TrackRow], calib: Calib,
                  cfg: ExtentConfig) -> list[Span]:
    """:func:`span_of` for each of one scan's boxes ((N, ≥3) velodyne points, metres)."""
    if not rows:
        return []
    o2vs = [object_to_velo(r, calib) for r in rows]
    reach2 = [(box_diagonal(r) / 2 + cfg.reach) ** 2 for r in rows]
    cand = within_xy(scan_xyz, [m[:2, 3] for m in o2vs], reach2)
    out = []
    for idx, r, o2v in zip(cand, rows, o2vs):
        inv = np.linalg.inv(o2v)
        obj = transform(scan_xyz[idx, :3].astype(np.float64), inv)
        sensor_x = inv[0, 3]  # the velodyne origin in the object frame
        near = float(np.sign(sensor_x)) if abs(sensor_x) > r.l / 2 else 0.0
        out.append(span_of(band_along(obj, r, cfg), r, near, cfg))
    return out


def measure_frames(scan_xyz: np.ndarray, frames: list[NormalisedFrame], calib: Calib,
                   cfg: ExtentConfig, lengths: dict[str, TrackletLengths], causal: bool) -> None:
    """Measure the spans of one scan's normalised frames (their tracker boxes), add them to
    their tracklets' :class:`TrackletLengths` (``lengths``, by tracklet key, created as needed;
    frames in frame order) and set each frame's ``span`` and ``length`` (the tracklet's length
    at it: ``causal`` online, all frames offline)."""
    for nf, span in zip(frames, measure_spans(scan_xyz, [nf.row for nf in frames], calib, cfg)):
        tl = lengths.setdefault(nf.tracklet, TrackletLengths(cfg))
        tl.add(nf.frame, span, nf.n_observed)
        nf.span, nf.length = span, tl.length(nf.frame, causal)


@dataclass
class TrackletLengths:
    """The car lengths a tracklet's dense frames measured (:attr:`Span.length`), by frame;
    :meth:`length` the tracklet's length at a frame."""

    cfg: ExtentConfig = field(default_factory=ExtentConfig)
    by_frame: dict[int, float] = field(default_factory=dict)

    def add(self, frame: int, span: Span, n_points: int) -> None:
        if span.known and n_points >= self.cfg.dense:
            self.by_frame[frame] = span.length

    def length(self, frame: int, causal: bool) -> float | None:
        """Median of the frames' lengths (``causal``: of those up to ``frame``); None before
        ``min_frames`` of them."""
        got = [v for f, v in self.by_frame.items() if not causal or f <= frame]
        return float(np.median(got)) if len(got) >= self.cfg.min_frames else None


def extend_box(span: Span, row: TrackRow, centre_x: float, n_points: int,
               tracklet_length: float | None, cfg: ExtentConfig) -> tuple[float, float]:
    """How a refined box grows to the scan's points.

    Args:
        span: the frame's :class:`Span` (tracker box frame).
        centre_x: the refined box's centre on the tracker box's x axis (metres; its heading is
            taken as the tracker's: the two differ by a degree or two).
        tracklet_length: :meth:`TrackletLengths.length`, or None.

    Returns:
        (shift, length): the refined centre's move along its heading (metres) and its new
        length; (0, row.l) where the crop is too sparse or the span unknown.
    """
    if n_points < cfg.min_points or not span.known:
        return 0.0, row.l
    half = row.l / 2
    grow_hi = float(np.clip(span.hi - (centre_x + half) - cfg.tolerance, 0.0, cfg.reach))
    grow_lo = float(np.clip((centre_x - half) - span.lo - cfg.tolerance, 0.0, cfg.reach))
    length = row.l + grow_hi + grow_lo
    if tracklet_length is not None and tracklet_length > length and span.near != 0:
        extra = min(tracklet_length - length, cfg.reach)
        if span.near > 0:  # the far end is the −x one
            grow_lo += extra
        else:
            grow_hi += extra
        length += extra
    return (grow_hi - grow_lo) / 2, length


def grown_box(box: np.ndarray, span: Span | None, row: TrackRow, n_points: int,
              tracklet_length: float | None, cfg: ExtentConfig | None
              ) -> tuple[np.ndarray, float]:
    """A refined box (its (4, 4) pose in the tracker box's metric frame, as
    :func:`kittishape.geometry.alignment.alignment_box` gives it) grown by :func:`extend_box`:
    the pose moved along its own heading, and its length; unchanged (and ``row.l``) without a
    ``span`` or ``cfg``."""
    if cfg is None or span is None:
        return box, row.l
    shift, length = extend_box(span, row, float(box[0, 3]), n_points, tracklet_length, cfg)
    out = box.copy()
    out[:3, 3] += shift * box[:3, 0]
    return out, length
