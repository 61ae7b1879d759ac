"""The boxes' length from the scan (kittishape.tracking.extent): a short box grows to the car's
points, never past a gap, the road or into a sparse crop's guess; the tracklet's length
reaches the frames whose far end is hidden; ``complete`` writes the grown box."""

from __future__ import annotations

import csv
import math

import numpy as np

from kittishape.formats.kitti import TrackRow, write_calib, write_velodyne
from kittishape.geometry.boxes import object_to_velo, transform
from kittishape.tracking.extent import (
    ExtentConfig,
    Span,
    TrackletLengths,
    band_along,
    extend_box,
    grown_box,
    span_of,
)
from tests.helpers import run

CFG = ExtentConfig()
VAN = (2.0, 1.9, 5.5)  # h, w, l (m)


def van_surface(rng: np.random.Generator, n: int = 600, l: float = VAN[2], near: float = -1.0,
                side: float = -1.0, hide_far: float = 0.0) -> np.ndarray:
    """(n, 3) points on a van's two faces in view (its ``near`` end, its ``side`` flank), in
    its own box frame; ``hide_far`` metres of the flank's far end unseen (occluded)."""
    h, w = VAN[0], VAN[1]
    k = n // 3
    end = np.c_[np.full(k, near * l / 2), rng.uniform(-w / 2, w / 2, k),
                rng.uniform(-h / 2 + 0.35, h / 2, k)]
    x = rng.uniform(-l / 2, l / 2 - hide_far, n - k) * -near  # from the near end away
    flank = np.c_[x, np.full(n - k, side * w / 2), rng.uniform(-h / 2 + 0.35, h / 2, n - k)]
    return np.concatenate([end, flank]) + 0.01 * rng.standard_normal((n, 3))


def short_box(l: float = 4.3) -> tuple[TrackRow, float]:
    """A car-sized box on the van, anchored at its near (−x) end, and the van's centre on the
    box's x axis (metres)."""
    h, w, _ = VAN
    return TrackRow(0, 1, "Car", h, w, l, 0.0, 0.0, 0.0, 0.0), (VAN[2] - l) / 2


def in_box_frame(pts: np.ndarray, offset: float) -> np.ndarray:
    """Van-frame points in the frame of a box whose centre is ``offset`` behind the van's."""
    return pts + [offset, 0.0, 0.0]


def test_a_short_box_grows_to_the_vans_end() -> None:
    rng = np.random.default_rng(0)
    row, offset = short_box()
    pts = in_box_frame(van_surface(rng), offset)
    span = span_of(band_along(pts, row, CFG), row, -1.0, CFG)
    shift, length = extend_box(span, row, 0.0, len(pts), None, CFG)
    # the van's far end is 1.2 m beyond the box's: the box reaches it, less the tolerance
    # (and the run's third outermost point)
    assert abs(length - VAN[2]) < CFG.tolerance + 0.1
    assert abs(offset - shift) < 0.08  # the centre error 0.6 m → under 8 cm
    assert shift > 0  # … moved away from the sensor, towards the far end


def test_a_right_box_and_the_road_do_not_move_it() -> None:
    rng = np.random.default_rng(1)
    row = TrackRow(0, 1, "Car", *VAN, 0.0, 0.0, 0.0, 0.0)
    pts = van_surface(rng)
    road = np.c_[rng.uniform(-5, 5, 800), rng.uniform(-1, 1, 800),
                 np.full(800, -VAN[0] / 2 + 0.05)]  # the road, under and past the ends
    span = span_of(band_along(np.concatenate([pts, road]), row, CFG), row, -1.0, CFG)
    shift, length = extend_box(span, row, 0.0, len(pts), None, CFG)
    assert (shift, length) == (0.0, row.l)


def test_a_gap_ends_the_car() -> None:
    """A car parked 0.6 m behind a 4.6 m one (past ``gap``) is not part of it."""
    rng = np.random.default_rng(2)
    row, _ = short_box()
    offset = (4.6 - row.l) / 2
    front = 4.6 / 2 + offset
    car = in_box_frame(van_surface(rng, l=4.6), offset)
    behind = van_surface(rng, 400, l=4.0) + [front + 0.6 + 2.0, 0.0, 0.0]
    span = span_of(band_along(np.concatenate([car, behind]), row, CFG), row, -1.0, CFG)
    _, length = extend_box(span, row, 0.0, len(car), None, CFG)
    assert abs(length - 4.6) < CFG.tolerance + 0.05
    # the same two closer than the gap read as one long car, up to the search's reach
    closer = behind - [0.6 - 0.2, 0.0, 0.0]
    span = span_of(band_along(np.concatenate([car, closer]), row, CFG), row, -1.0, CFG)
    assert extend_box(span, row, 0.0, len(car), None, CFG)[1] > row.l + CFG.reach - 0.2


def test_a_sparse_crop_keeps_the_trackers_box() -> None:
    rng = np.random.default_rng(3)
    row, offset = short_box()
    pts = in_box_frame(van_surface(rng, 20), offset)
    span = span_of(band_along(pts, row, CFG), row, -1.0, CFG)
    assert span.known  # the span is there …
    assert extend_box(span, row, 0.0, CFG.min_points - 1, 4.9, CFG) == (0.0, row.l)  # … unused
    empty = span_of(np.array([0.1, 0.2]), row, -1.0, CFG)
    assert not empty.known and extend_box(empty, row, 0.0, 500, 4.9, CFG) == (0.0, row.l)


def test_the_tracklets_length_grows_the_far_end_only() -> None:
    """A frame whose flank's far 1.5 m are hidden measures short; the tracklet's length (its
    dense frames' median, causal online) reaches it at the far end, the near end stays."""
    rng = np.random.default_rng(4)
    row, offset = short_box()
    lengths = TrackletLengths(CFG)
    for f in range(3):
        pts = in_box_frame(van_surface(rng), offset)
        lengths.add(f, span_of(band_along(pts, row, CFG), row, -1.0, CFG), len(pts))
    lengths.add(3, Span(-2.0, 9.0, -1.0), CFG.dense - 1)  # sparse: not counted
    assert lengths.length(1, causal=True) is None  # two dense frames so far
    full = lengths.length(2, causal=True)
    assert full == lengths.length(3, causal=False) and abs(full - VAN[2]) < 0.06
    pts = in_box_frame(van_surface(rng, hide_far=1.5), offset)
    span = span_of(band_along(pts, row, CFG), row, -1.0, CFG)
    own_shift, own = extend_box(span, row, 0.0, len(pts), None, CFG)
    shift, length = extend_box(span, row, 0.0, len(pts), full, CFG)
    assert own < VAN[2] - 1.0 and abs(length - full) < 1e-9
    assert math.isclose(shift - length / 2, own_shift - own / 2)  # the near (−x) end stays
    # the sensor on the other side: the far end is +x's mirror, so the box grows the other way
    flipped = Span(-span.hi, -span.lo, 1.0)
    f_shift, f_len = extend_box(flipped, row, 0.0, len(pts), full, CFG)
    assert math.isclose(f_len, length) and math.isclose(f_shift, -shift)


def test_grown_box_moves_along_the_refined_heading() -> None:
    yaw = math.radians(10.0)
    box = np.eye(4)
    box[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    box[:3, 3] = [0.05, -0.02, 0.0]
    row, _ = short_box()
    span = Span(-row.l / 2, row.l / 2 + 1.0, -1.0)
    out, length = grown_box(box, span, row, 500, None, CFG)
    moved = out[:3, 3] - box[:3, 3]
    assert np.allclose(out[:3, :3], box[:3, :3])
    assert np.allclose(moved / np.linalg.norm(moved), box[:3, 0])  # along its own x
    assert grown_box(box, span, row, 500, None, None) == (box, row.l)
    assert length > row.l


def _van_sequence(root, calib, frames: int = 8) -> None:
    """Sequence 0005: a 5.5 m van driving across at ~16 m; label_02 has its box, the tracker
    (data_0) a 4.3 m box on it anchored at the end nearest the sensor."""
    base = root / "training"
    write_calib(base / "calib" / "0005.txt", calib)
    h, w, l = VAN
    short = 4.3
    labels, tracks, scans = [], [], []
    rng = np.random.default_rng(5)
    for f in range(frames):
        x, z = -3.0 + 0.4 * f, 16.0
        truth = TrackRow(f, 3, "Van", h, w, l, x, 1.65, z, 0.0)
        o2v = object_to_velo(truth, calib)
        sensor = transform(np.zeros((1, 3)), np.linalg.inv(o2v))[0]
        near, side = np.sign(sensor[0]), np.sign(sensor[1])
        pts = transform(van_surface(rng, 700, near=near, side=side), o2v)
        clutter = rng.uniform(-30, 30, (500, 3))
        scans.append(np.concatenate([pts, clutter]))
        # the short box: its near end on the van's, x along the heading (camera x for ry 0)
        cx = x + near * (l - short) / 2
        labels.append(f"{f} 3 Car 0 0 0.0 0 0 10 10 {h} {w} {l} {x} 1.65 {z} 0.0")
        tracks.append(f"{f} 3 Car 0 0 0.0 0 0 10 10 {h} {w} {short} {cx} 1.65 {z} 0.0 9.0")
    (base / "label_02").mkdir(parents=True)
    (base / "label_02" / "0005.txt").write_text("\n".join(labels) + "\n")
    (base / "tracker" / "data_0").mkdir(parents=True)
    (base / "tracker" / "data_0" / "0005.txt").write_text("\n".join(tracks) + "\n")
    for f, s in enumerate(scans):
        write_velodyne(base / "velodyne" / "0005" / f"{f:06d}.bin", np.c_[s, np.zeros(len(s))])


def _centre_errors(path, truth_x: dict[int, float]) -> tuple[list[float], list[float]]:
    rows = list(csv.DictReader(open(path)))
    assert rows and all(r["status"] == "ok" for r in rows)
    return ([abs(float(r["ref_x"]) - truth_x[int(r["frame"])]) for r in rows],
            [float(r["ref_l"]) for r in rows])


def test_complete_writes_the_grown_box(tmp_path, tiny_calib) -> None:
    root = tmp_path / "kitti"
    _van_sequence(root, tiny_calib)
    truth_x = {f: -3.0 + 0.4 * f for f in range(8)}
    common = ["complete", "--seq", 5, "--root", root, "--method", "raw", "-q"]
    res = run(*common, "--out", tmp_path / "grown")
    assert res.exit_code == 0, res.output
    err, length = _centre_errors(tmp_path / "grown" / "0005" / "frames.csv", truth_x)
    # from 0.6 m and 4.3 m; the grown end stops the tolerance short of the car's last points
    assert max(err) < 0.1 and all(abs(v - VAN[2]) < CFG.tolerance + 0.1 for v in length)
    kitti = (tmp_path / "grown" / "0005" / "refined_tracks.txt").read_text().split()
    assert abs(float(kitti[12]) - length[0]) < 1e-3  # the KITTI file has the grown length
    res = run(*common, "--out", tmp_path / "plain", "--no-box-extent")
    assert res.exit_code == 0, res.output
    err, length = _centre_errors(tmp_path / "plain" / "0005" / "frames.csv", truth_x)
    assert min(err) > 0.55 and set(length) == {4.3}



def test_stray_returns_do_not_carry_the_run() -> None:
    """Two stray returns chained past a right-length box's end (each within the gap of the
    next) do not move it; a third makes it a run of the car's."""
    rng = np.random.default_rng(6)
    row = TrackRow(0, 1, "Car", *VAN, 0.0, 0.0, 0.0, 0.0)
    pts = van_surface(rng)
    stray = np.array([[-VAN[2] / 2 - 0.3, 0.0, 0.2], [-VAN[2] / 2 - 0.6, 0.1, 0.3]])
    span = span_of(band_along(np.concatenate([pts, stray]), row, CFG), row, -1.0, CFG)
    assert extend_box(span, row, 0.0, len(pts), None, CFG) == (0.0, row.l)
    third = np.array([[-VAN[2] / 2 - 0.9, -0.1, 0.1]])
    span = span_of(band_along(np.concatenate([pts, stray, third]), row, CFG), row, -1.0, CFG)
    assert extend_box(span, row, 0.0, len(pts), None, CFG)[1] > row.l + 0.15
