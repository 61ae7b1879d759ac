"""Real-data box evaluation (kittishape.research.eval_boxes, the evaluate-boxes command) and
the real-crop protocol's perturbations (kittishape.research.eval_real_crops)."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from kittishape.formats.kitti import TrackRow
from kittishape.geometry.bev import bev_iou
from kittishape.research.eval_boxes import (
    error_tables,
    match_boxes,
    real_sequences,
    yaw_error_deg,
)
from kittishape.research.eval_real_crops import _score, box_errors, disturb, kitti_perturbations
from kittishape.sim.tracker import TrackerNoise
from kittishape.tracking.frames import NormalisedFrame
from tests.helpers import AB3DMOT, TRACKING, need


def _row(frame, tid, x, z, ry=0.0, l=4.0, w=1.7, h=1.5, typ="Car", score=9.0):
    return TrackRow(frame=frame, track_id=tid, type=typ, h=h, w=w, l=l, x=x, y=1.6, z=z, ry=ry,
                    score=score)


def _frames(rows: list[TrackRow]) -> pd.DataFrame:
    return pd.DataFrame([{"tracklet": str(r.track_id), "track_id": r.track_id, "frame": r.frame,
                          "status": "ok", "n_points": 100, "h": r.h, "w": r.w, "l": r.l,
                          "x": r.x, "y": r.y, "z": r.z, "ry": r.ry} for r in rows])


def test_bev_iou() -> None:
    a = (0.0, 0.0, 4.0, 2.0, 0.0)
    assert bev_iou(a, a) == pytest.approx(1.0)
    assert bev_iou(a, (1.0, 0.0, 4.0, 2.0, 0.0)) == pytest.approx(6 / 10)  # along the length
    assert bev_iou(a, (0.0, 0.0, 4.0, 2.0, math.pi / 2)) == pytest.approx(4 / 12)
    assert bev_iou(a, (0.0, 0.0, 4.0, 2.0, math.pi)) == pytest.approx(1.0)  # a flip: same box
    assert bev_iou(a, (5.0, 0.0, 4.0, 2.0, 0.0)) == 0.0


def test_matching_is_one_to_one_and_gated() -> None:
    """Two tracker boxes on one label: the nearer is matched; a Van counts, a DontCare and a
    far or barely overlapping box do not; a flipped box still matches."""
    labels = [_row(0, 1, 0.0, 20.0), _row(0, 2, 6.0, 20.0, typ="Van"),
              _row(0, 3, -6.0, 20.0, typ="DontCare"), _row(1, 1, 0.0, 20.0, ry=0.5)]
    trk = [_row(0, 10, 0.3, 20.0), _row(0, 11, 0.8, 20.0), _row(0, 12, 6.2, 20.1),
           _row(0, 13, -6.0, 20.0), _row(1, 10, 0.1, 20.0, ry=0.5 + math.pi)]
    m = match_boxes(_frames(trk), labels)
    pairs = sorted(zip(m.frame, m.track_id, m.gt_id))
    assert pairs == [(0, 10, 1), (0, 12, 2), (1, 10, 1)]
    yaw, flip = yaw_error_deg(np.array([0.5 + math.pi, 0.52]), np.array([0.5, 0.5]))
    np.testing.assert_allclose(yaw, [0.0, math.degrees(0.02)], atol=1e-9)
    assert list(flip) == [True, False]
    # a box beside the label (IoU below the gate) is not matched though within 2 m
    side = match_boxes(_frames([_row(0, 20, 1.9, 20.0, w=0.2)]), labels[:1])
    assert side.empty


def test_tables_bin_by_points_and_range() -> None:
    rec = pd.DataFrame({"seq": ["0000"] * 4 + ["0012"] * 2, "source": ["tracker"] * 6,
                        "n_points": [10, 60, 300, 5000, 40, 40],
                        "range_m": [5.0, 15.0, 25.0, 35.0, 45.0, 55.0],
                        "centre_m": [0.1, 0.2, 0.3, 0.4, 0.5, 0.7], "bev_m": 0.0,
                        "yaw_deg": [1.0, 2.0, 3.0, 4.0, 5.0, 6.0], "flip": [True] + [False] * 5,
                        "l_m": 0.0, "w_m": 0.0, "h_m": 0.0})
    t = error_tables(rec).set_index(["seq", "split", "bin", "source"])
    assert t.loc[("pooled", "all", "all", "tracker"), "boxes"] == 6
    assert t.loc[("pooled", "points", "<50", "tracker"), "boxes"] == 3
    assert t.loc[("pooled", "points", "<50", "tracker"), "yaw_deg_median"] == 5.0
    assert t.loc[("0000", "points", ">=1000", "tracker"), "centre_m_mean"] == 0.4
    assert t.loc[("0012", "range", ">=50 m", "tracker"), "centre_m_mean"] == 0.7
    assert t.loc[("0000", "all", "all", "tracker"), "flips"] == 1


def test_real_sequences_are_the_ones_with_scans_labels_and_tracks() -> None:
    need(TRACKING / "training" / "velodyne" / "0000")
    assert real_sequences(TRACKING, AB3DMOT / "data_0") == [0, 12]


def test_kitti_perturbations_reproduce_the_error_model() -> None:
    """The protocol's KITTI-like boxes of 300 synthetic label tracks: heading noise, flips of
    far sparse boxes, size error and the centre error's growth with range and shrinking with
    points, as :class:`TrackerNoise` says."""
    noise = TrackerNoise()
    rng = np.random.default_rng(0)
    labels, n_points = [], {}
    for tid in range(300):
        x, z, ry = rng.uniform(-15, 15), rng.uniform(8, 55), rng.uniform(-3, 3)
        for f in range(20):
            labels.append(_row(f, tid, x, z + 0.2 * f, ry))
            n_points[(tid, f)] = int(rng.integers(10, 800))
    truth = {(r.track_id, r.frame): r for r in labels}
    got = [(gid, r) for gid, rows in kitti_perturbations(labels, n_points, seed=7, noise=noise)
           for r in rows]
    assert 0.85 < len(got) / len(labels) <= 1.0  # drops and split gaps only
    dyaw, flips, eligible, size, centre = [], [], [], [], []
    for gid, r in got:
        g = truth[(gid, r.frame)]
        d = (r.ry - g.ry + math.pi) % (2 * math.pi) - math.pi
        flip = abs(d) > math.pi / 2
        d = (d + math.pi / 2) % math.pi - math.pi / 2
        n = n_points[(gid, r.frame)]
        rng_m = math.hypot(g.x, g.z)
        far = rng_m > noise.flip_range and n < 60
        flips.append(flip)
        eligible.append(far)
        if not flip:
            dyaw.append(math.degrees(d))
        size.append(math.log(r.l / g.l))
        sig = (noise.centre_sigma + noise.centre_sigma_per_m * rng_m) * (1 + 3 / math.sqrt(n))
        centre.append(((r.x - g.x) / sig, (r.y - g.y) / sig, (r.z - g.z) / sig))
    flips, eligible = np.array(flips), np.array(eligible)
    assert np.std(dyaw) == pytest.approx(noise.heading_sigma_deg, abs=0.1)
    assert not flips[~eligible].any()
    assert flips[eligible].mean() == pytest.approx(noise.flip_prob_far, abs=0.04)
    assert np.std(size) == pytest.approx(noise.size_sigma, abs=0.003)
    # per axis: unit noise plus a per-track bias of sd 0.5 (camera y, the vertical, at 0.4x)
    sd = np.std(np.array(centre), axis=0)
    np.testing.assert_allclose(sd, np.array([1.0, 0.4, 1.0]) * math.sqrt(1.25), rtol=0.08)


def test_paper_disturbance_of_a_real_crop(tiny_calib) -> None:
    """The disturbed frame leaves every point where it was in the sensor frame, and the
    "perturbed box" the protocol scores is off by the paper's disturbance: rotations uniform
    in ±20° about each axis, translations uniform in ±0.1 diagonal per axis."""
    from kittishape.geometry.boxes import object_to_velo

    row = _row(0, 1, 2.0, 15.0, ry=0.4)
    o2v = object_to_velo(row, tiny_calib)
    diag = math.sqrt(row.l**2 + row.w**2 + row.h**2)
    pts = np.random.default_rng(1).uniform(-0.4, 0.4, (64, 3)).astype(np.float32)
    nf = NormalisedFrame("1", row, pts, pts[:32], o2v, diag)

    class Seq:  # what _score reads of a sequence
        calib = tiny_calib

    angles, shifts = [], []
    for k in range(1500):
        d = disturb(nf, np.random.default_rng(k))
        np.testing.assert_allclose(d.to_velo(d.points), nf.to_velo(nf.points), atol=1e-5)
        err = _score(Seq, d, np.eye(3), np.zeros(3), row)
        rel = np.linalg.inv(o2v) @ d.obj_to_velo  # the disturbed box in the label box's frame
        r = rel[:3, :3].T  # the disturbance (canonical = R · input)
        angles.append([math.atan2(r[2, 1], r[2, 2]), -math.asin(r[2, 0]),
                       math.atan2(r[1, 0], r[0, 0])])
        shifts.append(-r @ rel[:3, 3] / diag)
        # the scored rotation error is the disturbance's angle (under 35°: no flip to take)
        assert err["rot_deg"] == pytest.approx(
            math.degrees(math.acos(np.clip((np.trace(r) - 1) / 2, -1, 1))), abs=1e-5)
    a, s = np.degrees(np.array(angles)), np.array(shifts)
    assert np.abs(a).max() <= 20.0 + 1e-6 and np.abs(s).max() <= 0.1 + 1e-9
    np.testing.assert_allclose(np.abs(a).mean(0), 10.0, atol=0.6)  # uniform: mean |·| = half
    np.testing.assert_allclose(np.abs(s).mean(0), 0.05, atol=0.004)


def test_box_errors_of_a_known_box() -> None:
    from kittishape.geometry.boxes import box_to_rect_pose

    g = _row(0, 1, 1.0, 20.0, ry=0.2)
    p = box_to_rect_pose(g.h, g.w, g.l, g.x + 0.3, g.y, g.z - 0.4, g.ry + math.radians(3))
    e = box_errors(p, g)
    assert e["centre_m"] == pytest.approx(0.5) and e["bev_m"] == pytest.approx(0.5)
    assert e["yaw_deg"] == pytest.approx(3.0) and e["rot_deg"] == pytest.approx(3.0)
    flipped = box_to_rect_pose(g.h, g.w, g.l, g.x, g.y, g.z, g.ry + math.pi)
    e = box_errors(flipped, g)
    assert e["flip"] and e["yaw_deg"] == pytest.approx(0.0, abs=1e-9)
    assert e["rot_deg"] == pytest.approx(0.0, abs=1e-5)


def test_evaluate_boxes_command_end_to_end(tmp_path, tiny_calib) -> None:
    """Two synthetic sequences whose tracks are their labels: every completed box is matched,
    the tracker's errors are zero, both runs and the gate's own box are scored, per sequence
    and pooled; a second run into the same folder needs --overwrite."""
    from click.testing import CliRunner
    from kittishape.cli.main import cli

    from tests.helpers import make_sequence

    root = tmp_path / "k"
    for seq in (3, 5):
        make_sequence(root, seq, 3, tiny_calib, cars=2, score=9.0)
    tracks = root / "training" / "tracker" / "data_0"
    out = tmp_path / "eb"
    args = ["evaluate-boxes", "--real-root", str(root), "--tracks", str(tracks), "--out",
            str(out), "--method", "temporal", "--quiet"]
    res = CliRunner().invoke(cli, args)
    assert res.exit_code == 0, res.output
    t = pd.read_csv(out / "boxes_tables.csv", dtype={"seq": str})
    allrows = t[(t.split == "all")].set_index(["seq", "source"])
    assert allrows.loc[("pooled", "tracker"), "boxes"] == 12
    assert allrows.loc[("pooled", "tracker"), "centre_m_mean"] < 1e-6
    assert allrows.loc[("pooled", "tracker"), "yaw_deg_mean"] < 1e-4
    assert {"temporal", "temporal (no gate)"} <= set(t.source)
    assert (out / "boxes_compare.md").read_text().count("| all | 12 |") == 2
    again = CliRunner().invoke(cli, args)
    assert again.exit_code == 2 and "--overwrite" in again.output


def test_evaluate_boxes_user_errors(tmp_path) -> None:
    from click.testing import CliRunner
    from kittishape.cli.main import cli

    res = CliRunner().invoke(cli, ["evaluate-boxes", "--real-root", str(tmp_path), "--tracks",
                                   str(tmp_path), "--quiet"])
    assert res.exit_code == 2 and "error:" in res.output and "Traceback" not in res.output


def test_evaluate_crops_command_end_to_end(tmp_path, tiny_calib) -> None:
    """Both error models on a synthetic sequence: per model the perturbed boxes, the gated
    method and its box before the gate; the paper's perturbed boxes are off by degrees to
    tens of degrees, the KITTI-like ones by about the model's 1.5°."""
    from click.testing import CliRunner
    from kittishape.cli.main import cli

    from tests.helpers import make_sequence

    root = make_sequence(tmp_path / "k", 3, 6, tiny_calib, cars=2)
    out = tmp_path / "ec"
    res = CliRunner().invoke(cli, ["evaluate-crops", "--real-root", str(root), "--draws", "3",
                                   "--out", str(out), "--quiet"])
    assert res.exit_code == 0, res.output
    t = pd.read_csv(out / "crops_tables.csv", dtype={"seq": str})
    t = t[t.bin == "all"].set_index(["model", "source"])
    for model in ("kitti", "paper"):
        assert {"perturbed box", "temporal", "temporal (no gate)"} <= set(t.loc[model].index)
    assert 0.3 < t.loc[("kitti", "perturbed box"), "yaw_deg_mean"] < 3.0
    assert 8.0 < t.loc[("paper", "perturbed box"), "rot_deg_mean"] < 30.0
    assert t.loc[("paper", "perturbed box"), "boxes"] == 3 * 2 * 6
    c = pd.read_csv(out / "crops_classes.csv", dtype={"seq": str}).set_index(
        ["model", "type", "source"])
    assert c.loc[("paper", "Car", "perturbed box"), "boxes"] == 3 * 2 * 6
    assert c.loc[("kitti", "Car", "temporal"), "centre_m_mean"] == pytest.approx(
        t.loc[("kitti", "temporal"), "centre_m_mean"])
    assert "**By label class**" in (out / "crops_tables.md").read_text()


def test_class_tables_split_the_error_by_kind_of_vehicle() -> None:
    """A van whose refined centre is three times its perturbed box's, cars level: the ratio
    per class, per sequence and pooled."""
    from kittishape.research.eval_real_crops import PERTURBED, class_tables

    rows = []
    for seq, n_car in (("0000", 4), ("0012", 2)):
        for i in range(n_car + 1):
            kind = "Van" if i == n_car else "Car"
            for source, err in ((PERTURBED, 0.1), ("temporal", 0.3 if kind == "Van" else 0.1)):
                rows.append({"seq": seq, "model": "kitti", "type": kind, "source": source,
                             "centre_m": err, "yaw_deg": 1.0, "rot_deg": 1.0})
    t = class_tables(pd.DataFrame(rows)).set_index(["seq", "type", "source"])
    assert t.loc[("0000", "Van", "temporal"), "centre_m_ratio"] == pytest.approx(3.0)
    assert t.loc[("0000", "Car", "temporal"), "centre_m_ratio"] == pytest.approx(1.0)
    assert t.loc[("pooled", "Car", "temporal"), "boxes"] == 6
    assert t.loc[("pooled", "Van", PERTURBED), "boxes"] == 2
