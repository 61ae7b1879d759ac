"""From track rows to tracklets: boxes grouped by track id, frames in order, gaps handled.

Gap policy (docs/design.md): a track that is absent for more than ``max_gap`` frames is split into
separate tracklets (``<id>``, ``<id>.1``, …), each starting with a fresh temporal state, because
the GRU memory of a car seen seconds ago is no longer a safe prior. Shorter gaps keep the state:
the next observation is simply the next step of the stream.
"""

from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass, field

from kittishape.formats.kitti import TrackRow


@dataclass
class Tracklet:
    """One object's boxes over consecutive frames (rows sorted by frame)."""

    key: str  # "1953" or "1953.1" after a gap split; used as the output folder name
    track_id: int
    rows: list[TrackRow] = field(default_factory=list)

    @property
    def frames(self) -> list[int]:
        return [r.frame for r in self.rows]

    @property
    def mean_score(self) -> float:
        s = [r.score for r in self.rows]
        return sum(s) / len(s) if s else -math.inf


def build_tracklets(
    rows: list[TrackRow],
    classes: tuple[str, ...] = ("Car",),
    min_score: float | None = None,
    max_gap: int = 5,
    frames: tuple[int, int] | None = None,
) -> list[Tracklet]:
    """Group rows into tracklets.

    Args:
        rows: every row of a sequence's track file.
        classes: object types kept (case-insensitive); DontCare is always dropped.
        min_score: keep a track only if its mean score reaches this (ground truth has score inf).
            Filtering whole tracks, not rows, keeps a confident track's low-score frames in its
            stream instead of punching holes in it.
        max_gap: largest run of missing frames that keeps one temporal state.
        frames: optional half-open frame range [a, b).
    """
    by_id: dict[int, list[TrackRow]] = defaultdict(list)
    for r in _kept(rows, classes, frames):
        by_id[r.track_id].append(r)
    out: list[Tracklet] = []
    for tid in sorted(by_id):
        rs = sorted(by_id[tid], key=lambda r: r.frame)
        dedup: list[TrackRow] = []
        for r in rs:  # a track file may repeat a frame; the later row wins (repeated_rows)
            if dedup and dedup[-1].frame == r.frame:
                dedup[-1] = r
            else:
                dedup.append(r)
        if min_score is not None and sum(r.score for r in dedup) / len(dedup) < min_score:
            continue
        part, parts = [dedup[0]], []
        for r in dedup[1:]:
            if r.frame - part[-1].frame - 1 > max_gap:
                parts.append(part)
                part = []
            part.append(r)
        parts.append(part)
        for i, p in enumerate(parts):
            out.append(Tracklet(key=f"{tid}" if i == 0 else f"{tid}.{i}", track_id=tid, rows=p))
    return out


def repeated_rows(rows: list[TrackRow], classes: tuple[str, ...] = ("Car",),
                  frames: tuple[int, int] | None = None) -> int:
    """How many of the rows that :func:`build_tracklets` keeps repeat a (frame, track id) seen
    before in the file: each is overruled by the last row of its pair."""
    seen: set[tuple[int, int]] = set()
    n = 0
    for r in _kept(rows, classes, frames):
        n += (r.frame, r.track_id) in seen
        seen.add((r.frame, r.track_id))
    return n


def _kept(rows: list[TrackRow], classes: tuple[str, ...], frames: tuple[int, int] | None):
    """The rows of the wanted classes (case-insensitive, no DontCare) and frames, in order."""
    want = {c.lower() for c in classes}
    for r in rows:
        if r.type == "DontCare" or r.track_id < 0 or r.type.lower() not in want:
            continue
        if frames is not None and not (frames[0] <= r.frame < frames[1]):
            continue
        yield r
