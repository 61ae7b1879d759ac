"""Grouping rows into tracklets: classes, scores, gaps."""

from __future__ import annotations

from kittishape.formats.kitti import TrackRow
from kittishape.tracking.tracklets import build_tracklets


def _row(frame: int, tid: int, typ: str = "Car", score: float = 5.0) -> TrackRow:
    return TrackRow(frame, tid, typ, 1.5, 1.6, 4.0, 0.0, 1.6, 10.0, 0.0, score)


def test_grouping_filters_and_orders():
    rows = [_row(2, 1), _row(0, 1), _row(1, 1), _row(0, 2, "Pedestrian"), _row(0, -1, "DontCare"),
            _row(0, 3, score=1.0), _row(1, 3, score=2.0)]
    tls = build_tracklets(rows, min_score=3.24)
    assert [t.key for t in tls] == ["1"]
    assert tls[0].frames == [0, 1, 2]
    assert [t.key for t in build_tracklets(rows)] == ["1", "3"]


def test_long_gap_splits_short_gap_keeps():
    rows = [_row(f, 4) for f in [0, 1, 2, 5, 6, 20, 21]]
    tls = build_tracklets(rows, max_gap=5)
    assert [(t.key, t.frames) for t in tls] == [("4", [0, 1, 2, 5, 6]), ("4.1", [20, 21])]
    assert len(build_tracklets(rows, max_gap=20)) == 1


def test_frame_range_and_duplicates():
    rows = [_row(f, 1) for f in range(10)] + [_row(3, 1, score=9.0)]
    t = build_tracklets(rows, frames=(2, 5))[0]
    assert t.frames == [2, 3, 4]
    assert t.rows[1].score == 9.0
