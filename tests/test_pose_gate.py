"""The pose gate (kittishape.methods.pose_gate) and the offline smoother
(kittishape.tracking.smoother): the tracker's box where the evidence is weak, the registration
where it is strong, a tracklet smoothed."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from kittishape.formats.kitti import TrackRow
from kittishape.geometry.rotations import euler_to_matrix, yaw_of
from kittishape.methods.pose_gate import (
    CENTRE,
    FUSED,
    HEADING,
    NETWORK,
    TRACKER,
    TRAINED_MAX_DIMS,
    PoseGate,
    gate_poses,
)
from kittishape.methods.registration import refine_poses, tilt_deg
from kittishape.sim.shapes import generate_car, ground_truth_points
from kittishape.tracking.frames import NormalisedFrame
from kittishape.tracking.smoother import axial, smooth_boxes


@pytest.fixture(scope="module")
def car() -> tuple[np.ndarray, np.ndarray]:
    """A complete car (2048 points, normalised frame) and its left side (the crop)."""
    full = ground_truth_points(generate_car(3), 2048, seed=1)
    full = full / np.linalg.norm(full.max(0) - full.min(0))
    side = full[full[:, 1] > 0.05]
    return full.astype(np.float32), side[::2].astype(np.float32)


def _box(rot: np.ndarray, trans: np.ndarray) -> tuple[float, np.ndarray]:
    """The heading (°) and centre of the box an alignment stands for, in the tracker frame."""
    return math.degrees(float(yaw_of(rot.T))), -rot.T @ trans


def test_the_tracker_box_is_kept_for_a_five_point_crop() -> None:
    """The whole method on a 5-point crop: whatever the network and the registration make of
    it, the box is the tracker's (identity alignment), and the output's control points, the
    observed points, stay where the observation is."""
    from kittishape.model.network import TYPICAL_BOX
    from kittishape.research.evaluate import eval_method

    method = eval_method("temporal")
    rng = np.random.default_rng(0)
    l, w, h = (3.9, 1.6, 1.5)
    diag = math.sqrt(l * l + w * w + h * h)
    # five points on one flank of a car, a little turned: a registration would turn the box
    obs = np.array([[x, -0.8, z] for x, z in [(-1.5, 0.2), (-0.7, 0.4), (0.0, 0.3), (0.8, 0.5),
                                              (1.6, 0.1)]]) / diag
    obs = (obs @ euler_to_matrix(np.radians([[0, 0, 6.0]]))[0].T).astype(np.float32)
    pts = obs[rng.choice(5, method.net.cfg.n_points)]
    row = TrackRow(frame=0, track_id=1, type="Car", h=h, w=w, l=l, x=0.0, y=0.0, z=10.0, ry=0.0)
    nf = NormalisedFrame("1", row, pts, obs, np.eye(4), diag)
    assert np.allclose(np.array([l, w, h]) / diag, TYPICAL_BOX, atol=0.01)
    comp = method.step([method.new_state(0)], [nf])[0]
    assert comp.decision == TRACKER
    np.testing.assert_array_equal(comp.rotation, np.eye(3))
    np.testing.assert_array_equal(comp.translation, np.zeros(3))
    net_r = comp.network_pose[0]  # the network did turn it: the gate undid that
    assert not np.allclose(net_r, np.eye(3))
    # each control point is an observed point plus the refiner's offset (≤ max_offset per axis)
    ctrl = comp.to_tracker_frame()[:method.net.cfg.n_control]
    gap = np.abs(ctrl[:, None] - obs[None]).max(-1).min(1)
    assert gap.max() <= method.net.cfg.max_offset * 1.001 + 1e-6


def test_a_registration_that_recovers_a_known_offset_is_accepted(car) -> None:
    """A crop of 300+ points whose tracker box is 4° off: the registration recovers the 4°, the
    gate takes half (the tracker's and the registration's headings averaged), the network's
    centre whole; with yaw_weight 1 the registration's box itself."""
    full, side = car
    r_true = euler_to_matrix(np.radians([[0.0, 0.0, 4.0]]))[0]
    t_true = np.array([0.02, 0.01, 0.0])
    src = (side.astype(np.float64) - t_true) @ r_true  # canonical = r_true · src + t_true
    assert len(src) >= PoseGate().yaw_min_points
    true_heading, true_centre = _box(r_true, t_true)
    # the T-Net's answer: the right centre, the tracker's heading (upright: ICP turns it)
    rot, trans, ok = refine_poses([src], full[None], np.eye(3)[None], -true_centre[None])
    assert ok[0] and abs(_box(rot[0], trans[0])[0] - true_heading) < 0.3
    assert abs(true_heading + 4.0) < 1e-9  # the box turned by −4°
    for weight, left in ((0.5, 2.0), (1.0, 0.0)):
        r, t, dec = gate_poses(rot, trans, np.array([len(src)]), np.array([True]),
                               PoseGate(yaw_weight=weight))
        heading, centre = _box(r[0], t[0])
        assert dec == [FUSED]
        assert abs(abs(heading - true_heading) - left) < 0.3  # tracker's error: 4°
        np.testing.assert_allclose(centre, true_centre, atol=1e-9)
        assert tilt_deg(r[0]) == 0.0


def test_the_gate_decides_by_points_and_tilt() -> None:
    r = euler_to_matrix(np.radians([[0.0, 0.0, 3.0], [0.0, 0.0, 3.0], [0.0, 0.0, 3.0],
                                    [6.0, -5.0, 3.0], [6.0, -5.0, 3.0]]))
    t = np.tile([0.01, -0.02, 0.005], (5, 1))
    n = np.array([29, 35, 400, 5, 35])
    up = np.array([True, True, True, False, False])
    rg, tg, dec = gate_poses(r, t, n, up)
    assert dec == [TRACKER, CENTRE, FUSED, NETWORK, NETWORK]
    np.testing.assert_array_equal(rg[0], np.eye(3))
    np.testing.assert_array_equal(tg[0], np.zeros(3))
    h1, c1 = _box(rg[1], tg[1])
    h2, c2 = _box(rg[2], tg[2])
    assert abs(h1) < 1e-12 and abs(h2 + 1.5) < 1e-9  # the box's heading: −3° halved
    for c in (c1, c2):  # the network's centre in the ground plane, the tracker's height
        np.testing.assert_allclose(c[:2], (-r[1].T @ t[1])[:2], atol=1e-12)
        assert c[2] == 0.0 and abs((-r[1].T @ t[1])[2]) > 1e-3
    for i in (3, 4):  # tilted: the network's pose as it is, even from 5 points
        np.testing.assert_array_equal(rg[i], r[i])
        np.testing.assert_array_equal(tg[i], t[i])


def test_a_box_beyond_the_training_boxes_keeps_the_tracker_centre() -> None:
    """A van-sized box (5.5 × 1.9 × 2.2 m): its heading gated as a car's, its centre the
    tracker's; a car-sized box with the same alignment takes the network's centre; a tilted
    van keeps the network's pose."""
    r = euler_to_matrix(np.radians([[0.0, 0.0, 3.0]] * 3))
    t = np.tile([0.01, -0.02, 0.005], (3, 1))
    dims = np.array([[3.9, 1.6, 1.5], [5.53, 1.90, 2.20], [5.53, 1.90, 2.20]])
    rg, tg, dec = gate_poses(r, t, np.array([400, 400, 400]), np.array([True, True, False]),
                             dims=dims)
    assert dec == [FUSED, HEADING, NETWORK]
    (h_car, c_car), (h_van, c_van) = _box(rg[0], tg[0]), _box(rg[1], tg[1])
    assert abs(h_van - h_car) < 1e-12 and abs(h_van + 1.5) < 1e-9
    np.testing.assert_allclose(c_van, 0.0, atol=1e-12)
    assert np.linalg.norm(c_car[:2]) > 0.01
    np.testing.assert_array_equal(rg[2], r[2])
    _, _, dec = gate_poses(r, t, np.array([400] * 3), np.array([True] * 3),
                           PoseGate(max_dims=None), dims)
    assert dec == [FUSED] * 3


def test_the_training_boxes_bound_is_the_training_cars_and_slack() -> None:
    """TRAINED_MAX_DIMS is the simulator's largest car (sample_dims cuts at the KITTI fit's
    99th percentiles) enlarged by the box slack the shipped weights were trained with."""
    import json

    from safetensors import safe_open

    from kittishape.methods.temporal import WEIGHTS_NAME
    from kittishape.sim.shapes import KITTI_CAR_DIMS

    shipped = Path(__file__).resolve().parents[1] / "weights" / WEIGHTS_NAME
    with safe_open(str(shipped), "np") as f:
        info = json.loads(f.metadata()["info"])
    slack = np.asarray(info["train_config"]["box_slack"], float)
    h, w, l = KITTI_CAR_DIMS["p99"]
    np.testing.assert_allclose(TRAINED_MAX_DIMS, np.array([l, w, h]) * (1 + slack))


def test_the_smoother_lowers_the_error_of_a_noisy_constant_velocity_track() -> None:
    """Truth: constant velocity and turn rate, 10 Hz, with a gap; boxes with 0.15 m and 1.5°
    of noise and two headings flipped by a half turn. The smoothed boxes are nearer the truth,
    and each keeps its box's heading sense."""
    rng = np.random.default_rng(3)
    frames = np.array([f for f in range(60) if not 20 <= f < 24])
    t = frames * 0.1
    truth = np.stack([5 + 8 * t, -3 + 0.5 * t, np.full_like(t, -1.7)], axis=1)
    yaw = 0.3 + 0.1 * t
    meas = truth + rng.normal(0, 0.15, truth.shape)
    my = yaw + np.radians(rng.normal(0, 1.5, len(t)))
    flipped = np.zeros(len(t), bool)
    flipped[[7, 40]] = True
    my[flipped] += math.pi
    cs, ys = smooth_boxes(frames, meas, my, np.full(len(t), 0.15), np.full(len(t),
                                                                            math.radians(1.5)))
    raw_c = np.linalg.norm(meas - truth, axis=1).mean()
    sm_c = np.linalg.norm(cs - truth, axis=1).mean()
    raw_y = np.abs(axial(my - yaw)).mean()
    sm_y = np.abs(axial(ys - yaw)).mean()
    assert sm_c < 0.6 * raw_c and sm_y < 0.7 * raw_y
    assert np.all(np.abs(ys - my) < math.pi / 2)  # the flipped boxes stay flipped


def test_offline_temporal_smooths_every_box_and_beats_online() -> None:
    """KITTI-like boxes on procedural cars through the evaluation's online interface: offline,
    every box comes from the smoothed tracklet, and the centres are nearer the truth than
    online."""
    from kittishape.research.eval_errors import frames_of, pose_errors, run_online
    from kittishape.research.evaluate import eval_method
    from kittishape.sim.partials import lidar_views
    from kittishape.sim.pose_error import observe

    online, offline = eval_method("temporal"), eval_method("temporal:offline")
    obs, frames = [], []
    for k in range(3):
        c = generate_car(100 + k)
        rng = np.random.default_rng(k)
        views = lidar_views(c, rng, n_views=8)
        gt = ground_truth_points(c, 2048, seed=k) / np.linalg.norm(c.dims)
        ob = observe(views, gt, c.dims, "kitti", rng, online.net.cfg.n_points, distance=20.0)
        obs.append(ob)
        frames.append(frames_of(ob, f"car{k}", k))
    err = {}
    for name, m in (("online", online), ("offline", offline)):
        e = []
        for t, idx, comps in run_online(m, frames, [0, 1, 2]):
            for k, cp in zip(idx, comps):
                if name == "offline":
                    assert cp.decision == "smoothed"
                e.append(pose_errors(cp.rotation, cp.translation, obs[k].rot[t].astype(float),
                                     obs[k].trans[t].astype(float), obs[k].diag)[0])
        err[name] = float(np.mean(e))
    assert err["offline"] < err["online"]


def test_the_smoothers_box_noise_is_the_tracker_error_models() -> None:
    """The run may not import the simulator, so the smoother repeats TrackerNoise's values."""
    from kittishape.sim.tracker import TrackerNoise
    from kittishape.tracking.smoother import SmootherConfig

    noise, cfg = TrackerNoise(), SmootherConfig()
    assert (cfg.box_sigma, cfg.box_sigma_per_m, cfg.heading_sigma_deg) == (
        noise.centre_sigma, noise.centre_sigma_per_m, noise.heading_sigma_deg)
    assert cfg.centre_sigma(20.0, 9) == pytest.approx((0.035 + 0.016) * 2.0)
