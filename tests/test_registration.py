"""Pose refinement by ICP onto a completed shape (kittishape.registration)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from kittishape.registration import PoseRefineConfig, refine_pose, tilt_deg
from kittishape.sim.pose_error import euler_to_matrix
from kittishape.sim.shapes import generate_car, ground_truth_points


def _angle(r: np.ndarray) -> float:
    return math.degrees(math.acos(float(np.clip((np.trace(r) - 1) / 2, -1, 1))))


@pytest.fixture(scope="module")
def car() -> tuple[np.ndarray, np.ndarray]:
    """A complete car (target, 2048 points) and one side of it (source, in the same frame)."""
    full = ground_truth_points(generate_car(3), 2048, seed=1)
    full = full / np.linalg.norm(full.max(0) - full.min(0))  # the normalised frame's scale
    side = full[full[:, 1] > 0.05]  # the half seen from the car's left, as a scan sees it
    return full.astype(np.float32), side[::2].astype(np.float32)


def _observe(side: np.ndarray, rot: np.ndarray, trans: np.ndarray) -> np.ndarray:
    """The input whose true alignment is (rot, trans): canonical = rot · input + trans."""
    return (side.astype(np.float64) - trans) @ rot


def test_tilted_input_is_registered_in_6dof(car) -> None:
    full, side = car
    r_true = euler_to_matrix(np.radians([[8.0, -6.0, 5.0]]))[0]
    t_true = np.array([0.03, -0.02, 0.01])
    src = _observe(side, r_true, t_true)
    # the T-Net's answer: half the rotation and none of the translation (tilt > the gate)
    r0 = euler_to_matrix(np.radians([[4.0, -3.0, 2.5]]))[0]
    assert tilt_deg(r0) > PoseRefineConfig().tilt_gate_deg
    r, t, ok = refine_pose(src, full, r0, np.zeros(3))
    assert ok
    assert _angle(r @ r_true.T) < 0.5  # from 5.3 deg off
    assert np.linalg.norm(t - t_true) < 0.005


def test_upright_input_gets_the_yaw_and_keeps_tilt_and_centre(car) -> None:
    full, side = car
    r_true = euler_to_matrix(np.radians([[0.0, 0.0, 4.0]]))[0]  # a tracker's yaw error
    t_true = np.array([0.02, 0.01, 0.0])
    src = _observe(side, r_true, t_true)
    r, t, ok = refine_pose(src, full, np.eye(3), np.zeros(3))
    assert ok
    assert r[2, 2] == 1.0 and np.all(r[2, :2] == 0) and np.all(r[:2, 2] == 0)  # about z only
    assert abs(math.degrees(math.atan2(r[1, 0], r[0, 0])) - 4.0) < 0.3
    # ICP solved the shift to find the yaw, but the centre stays the T-Net's (here: the box's)
    np.testing.assert_allclose(r.T @ t, np.zeros(3), atol=1e-12)


def test_large_corrections_are_refused(car) -> None:
    full, side = car
    r_true = euler_to_matrix(np.radians([[0.0, 0.0, 6.0]]))[0]
    src = _observe(side, r_true, np.zeros(3))
    r0, t0 = np.eye(3), np.zeros(3)
    r, t, ok = refine_pose(src, full, r0, t0, PoseRefineConfig(max_rot_deg=2.0))
    assert not ok and np.array_equal(r, r0) and np.array_equal(t, t0)
    r, t, ok = refine_pose(src[:2], full, r0, t0)  # too few points to register
    assert not ok and np.array_equal(r, r0)


def test_temporal_icp_variant_refines_the_pose_not_the_shape() -> None:
    import torch

    from kittishape.bench import fixed_input
    from kittishape.evaluate import eval_method
    from kittishape.model.network import TrackState, typical_box

    plain, icp = eval_method("temporal"), eval_method("temporal:icp")
    assert icp.pose_refine and icp.config()["pose_refine"] and not plain.pose_refine
    x = torch.as_tensor(fixed_input(plain.net.cfg.n_points, 2, (512, 300, 120)))
    sa, sb = [TrackState() for _ in range(3)], [TrackState() for _ in range(3)]
    moved = 0.0
    for t in range(2):
        a, b = plain.complete(sa, x[t], typical_box(3)), icp.complete(sb, x[t], typical_box(3))
        for ca, cb in zip(a, b):
            np.testing.assert_array_equal(ca.points, cb.points)
            np.testing.assert_allclose(cb.rotation @ cb.rotation.T, np.eye(3), atol=1e-6)
            assert np.linalg.det(cb.rotation) > 0
            moved = max(moved, _angle(ca.rotation @ cb.rotation.T))
    assert 0.0 < moved < PoseRefineConfig().max_rot_deg
