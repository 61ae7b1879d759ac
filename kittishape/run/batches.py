"""A frame's batches: which crops share a forward pass, and in which rows.

A network's matrix products round differently by row (a crop's output moves by ~1e-7 between
row 0 and row 1 of a batch, whatever the other rows hold), so a crop's row must not depend on
which tracklets a stream happens to hold. Every stream therefore batches a frame's crops as the
whole sequence would, in the order of the sequence's tracklets: a unit of work (``--group-frames``)
or a resumed run (its finished tracklets skipped) that holds only some of them still puts each
crop in the row an uninterrupted single-unit run gives it. The rows of the tracklets it does not
hold are filled with their crops and fresh states, and their outputs discarded; a batch that
holds none of its tracklets is not run.
"""

from __future__ import annotations

from collections import defaultdict

from kittishape.formats.kitti import TrackRow
from kittishape.tracking.tracklets import Tracklet

Entry = tuple[Tracklet, TrackRow, bool]  # a box of a frame, and whether the stream holds it


def frame_entries(members: list[Tracklet], sequence: list[Tracklet], have_scan: set[int],
                  positional: bool) -> dict[int, list[Entry]]:
    """Per frame with a scan, the boxes to crop there: the members' and, where ``positional``
    (a network's batches), those of the sequence's other tracklets at the members' frames, in
    the sequence's tracklet order."""
    by_frame: dict[int, list[Entry]] = defaultdict(list)
    for t in members:
        for r in t.rows:
            if r.frame in have_scan:
                by_frame[r.frame].append((t, r, True))
    if not positional or len(members) == len(sequence):
        return by_frame
    held = {t.key for t in members}
    frames = set(by_frame)
    full: dict[int, list[Entry]] = defaultdict(list)
    for t in sequence:
        for r in t.rows:
            if r.frame in frames:
                full[r.frame].append((t, r, t.key in held))
    return full


def batches(ready: list, batch_size: int) -> list[list]:
    """A frame's ready crops, ``(tracklet, frame, held)`` in order, cut into batches of
    ``batch_size``; those without a crop of a held tracklet are left out."""
    chunks = [ready[i : i + batch_size] for i in range(0, len(ready), batch_size)]
    return [c for c in chunks if any(held for _, _, held in c)]
