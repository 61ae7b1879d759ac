"""Pose refinement by ICP onto a completed shape (kittishape.methods.registration)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from kittishape.methods import registration
from kittishape.methods.registration import PoseRefineConfig, refine_pose, refine_poses, tilt_deg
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


@pytest.mark.parametrize("level", [True, False])
def test_an_upright_car_is_levelled_unless_asked_not_to(car, level: bool) -> None:
    full, side = car
    r_true = euler_to_matrix(np.radians([[0.0, 0.0, 3.0]]))[0]
    src = _observe(side, r_true, np.zeros(3))
    r0 = euler_to_matrix(np.radians([[1.5, -1.0, 0.0]]))[0]  # a T-Net's small spurious tilt
    assert tilt_deg(r0) < PoseRefineConfig().tilt_gate_deg
    r, t, ok = refine_pose(src, full, r0, np.zeros(3), PoseRefineConfig(level=level))
    assert ok
    if level:
        assert tilt_deg(r) == 0.0 and _angle(r @ r_true.T) < 0.3
    else:  # the T-Net's tilt kept, the yaw corrected about z
        assert abs(tilt_deg(r) - tilt_deg(r0)) < 1e-9
    np.testing.assert_allclose(r.T @ t, np.zeros(3), atol=1e-12)  # the T-Net's centre


def test_large_corrections_are_refused(car) -> None:
    full, side = car
    r_true = euler_to_matrix(np.radians([[0.0, 0.0, 6.0]]))[0]
    src = _observe(side, r_true, np.zeros(3))
    r0, t0 = np.eye(3), np.zeros(3)
    r, t, ok = refine_pose(src, full, r0, t0, PoseRefineConfig(max_rot_deg=2.0))
    assert not ok and np.array_equal(r, r0) and np.array_equal(t, t0)
    r, t, ok = refine_pose(src[:2], full, r0, t0)  # too few points to register
    assert not ok and np.array_equal(r, r0)


needs_native = pytest.mark.skipif(
    not registration._NATIVE,
    reason="kittishape.native._nn.icp not built (python setup.py build_ext --inplace)")


def _perturbed(car, seed: int, upright: bool, n: int | None = None
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A random small misalignment of the car's side: (source, T-Net rot, T-Net trans).

    upright: the truth and the start differ in yaw (the start's tilt under the gate); else the
    start is the tilted truth a few degrees off (over the gate). n: that many source points
    (a random subset)."""
    side = car[1]
    rng = np.random.default_rng(seed)
    if upright:
        r_true = euler_to_matrix(np.radians([[0.0, 0.0, rng.uniform(-6, 6)]]))[0]
        r0 = euler_to_matrix(np.radians([[*rng.uniform(-1, 1, 2), rng.uniform(-2, 2)]]))[0]
    else:
        r0 = np.eye(3)
        while tilt_deg(r0) < 4.0:
            r_true = euler_to_matrix(np.radians([rng.uniform(-9, 9, 3)]))[0]
            r0 = euler_to_matrix(np.radians([rng.uniform(-4, 4, 3)]))[0] @ r_true
    src = _observe(side, r_true, rng.uniform(-0.03, 0.03, 3))
    if n is not None:
        src = src[rng.choice(len(src), n, replace=False)]
    return src, r0, rng.uniform(-0.02, 0.02, 3)


def _reference(sources, target, rots, trans, cfg=PoseRefineConfig()):
    out = [refine_pose(s, target, r, t, cfg) for s, r, t in zip(sources, rots, trans)]
    return (np.stack([o[0] for o in out]), np.stack([o[1] for o in out]),
            np.array([o[2] for o in out]))


@needs_native
@pytest.mark.parametrize("upright", [True, False])
def test_native_icp_matches_the_reference(car, upright: bool) -> None:
    full, _ = car
    cases = [_perturbed(car, seed, upright) for seed in range(6)]
    cases.append(_perturbed(car, 99, upright, n=6))  # very few points
    sources = [c[0] for c in cases]
    rots, trans = np.stack([c[1] for c in cases]), np.stack([c[2] for c in cases])
    assert all((tilt_deg(r) < PoseRefineConfig().tilt_gate_deg) == upright for r in rots)
    targets = np.repeat(full[None], len(cases), 0)
    r_ref, t_ref, ok_ref = _reference(sources, full, rots, trans)
    r, t, ok = registration.refine_poses_once(sources, targets, rots, trans)
    assert ok_ref[:-1].all()  # the six full crops are refined (not refused)
    np.testing.assert_array_equal(ok, ok_ref)
    np.testing.assert_allclose(r, r_ref, rtol=0, atol=1e-9)
    np.testing.assert_allclose(t, t_ref, rtol=0, atol=1e-9)
    assert not np.array_equal(r[:-1], rots[:-1])  # it moved


@needs_native
def test_native_icp_batch_of_different_sizes(car) -> None:
    full, _ = car
    cfg = PoseRefineConfig(iterations=40, max_rot_deg=45.0, max_shift=1.0)  # refuse none
    cases = [_perturbed(car, 10 + i, i % 2 == 0, n) for i, n in enumerate([3, 300, 17, 2, 120])]
    sources = [c[0] for c in cases]
    rots, trans = np.stack([c[1] for c in cases]), np.stack([c[2] for c in cases])
    # other targets per object: the car moved and subsampled
    targets = np.stack([full[i::2][:1000] + 0.01 * i for i in range(len(cases))])
    out = [refine_pose(s, targets[i], rots[i], trans[i], cfg) for i, s in enumerate(sources)]
    r, t, ok = registration.refine_poses_once(sources, targets, rots, trans, cfg, workers=2)
    for i, (ri, ti, oki) in enumerate(out):
        assert ok[i] == oki
        np.testing.assert_allclose(r[i], ri, rtol=0, atol=1e-9)
        np.testing.assert_allclose(t[i], ti, rtol=0, atol=1e-9)
    assert list(ok) == [True, True, True, False, True]  # 2 points: nothing to register


@needs_native
def test_native_icp_refuses_non_finite_input(car) -> None:
    full, _ = car
    src, r0, t0 = _perturbed(car, 3, True)
    bad = src.copy()
    bad[5] = np.nan
    r, t, ok = refine_poses([bad, src], np.stack([full, full]), np.stack([r0, r0]),
                            np.stack([t0, t0]))
    assert list(ok) == [False, True]
    np.testing.assert_array_equal(r[0], r0)
    np.testing.assert_array_equal(t[0], t0)
    r_nan = r0.copy()
    r_nan[0, 0] = np.nan  # a non-finite start: the kernel stops, the wrapper refuses
    r, t, ok = refine_poses([src], full[None], r_nan[None], t0[None])
    assert not ok[0] and np.array_equal(r[0], r_nan, equal_nan=True)


@pytest.mark.parametrize("native", [True, False])
def test_refine_poses_equals_refine_pose(car, monkeypatch, native: bool) -> None:
    """Either path of the one-start batch (the kernel, or the loop over refine_pose without it),
    and trimmed ICP (always the loop)."""
    if native and not registration._NATIVE:
        pytest.skip("kittishape.native._nn.icp not built (python setup.py build_ext --inplace)")
    monkeypatch.setattr(registration, "_NATIVE", native)
    full, _ = car
    cases = [_perturbed(car, 20 + i, i < 2) for i in range(4)]
    sources = [c[0] for c in cases]
    rots, trans = np.stack([c[1] for c in cases]), np.stack([c[2] for c in cases])
    targets = np.repeat(full[None], len(cases), 0)
    for cfg in (PoseRefineConfig(), PoseRefineConfig(keep=0.9)):
        r_ref, t_ref, ok_ref = _reference(sources, full, rots, trans, cfg)
        r, t, ok = registration.refine_poses_once(sources, targets, rots, trans, cfg)
        np.testing.assert_array_equal(ok, ok_ref)
        np.testing.assert_allclose(r, r_ref, rtol=0, atol=1e-9)
        np.testing.assert_allclose(t, t_ref, rtol=0, atol=1e-9)
    r, t, ok = refine_poses([], np.zeros((0, 5, 3)), np.zeros((0, 3, 3)), np.zeros((0, 3)))
    assert r.shape == (0, 3, 3) and t.shape == (0, 3) and ok.shape == (0,)
    r, t, ok = refine_poses(sources[:1], np.zeros((1, 2, 3)), rots[:1], trans[:1])  # 2 points
    assert not ok[0] and np.array_equal(r[0], rots[0]) and np.array_equal(t[0], trans[0])


def test_pose_refinement_moves_the_pose_and_keeps_the_observation_in_place() -> None:
    """The decoded points are the network's; the control points (observed points) move with
    the pose correction, so in the tracker's frame they stay where the observation is (up to
    the refiner's small offset)."""
    import torch

    from kittishape.model.network import TrackState, typical_box
    from kittishape.research.bench import fixed_input
    from kittishape.research.evaluate import eval_method

    plain, icp = eval_method("temporal:noicp"), eval_method("temporal")
    assert icp.pose_refine and icp.config()["pose_refine"] and not plain.pose_refine
    x = torch.as_tensor(fixed_input(plain.net.cfg.n_points, 2, (512, 300, 120)))
    sa, sb = [TrackState() for _ in range(3)], [TrackState() for _ in range(3)]
    moved = 0.0
    for t in range(2):
        a, b = plain.complete(sa, x[t], typical_box(3)), icp.complete(sb, x[t], typical_box(3))
        nc = plain.net.cfg.n_control
        for ca, cb in zip(a, b):
            np.testing.assert_array_equal(ca.points[nc:], cb.points[nc:])
            # they differ only by the refiner's offset Δ (≤ max_offset) seen through the two
            # rotations: |(R'ᵀ − Rᵀ) Δ| ≤ max_offset · angle
            bound = plain.net.cfg.max_offset * math.radians(_angle(ca.rotation @ cb.rotation.T))
            gap = np.abs(ca.to_tracker_frame()[:nc] - cb.to_tracker_frame()[:nc]).max()
            assert gap <= bound * 1.01 + 1e-6
            np.testing.assert_allclose(cb.rotation @ cb.rotation.T, np.eye(3), atol=1e-6)
            assert np.linalg.det(cb.rotation) > 0
            moved = max(moved, _angle(ca.rotation @ cb.rotation.T))
    assert 0.0 < moved < PoseRefineConfig().max_rot_deg


def _rolled_starts(n_cars: int, roll_deg: float, tmp_path, error: str = "paper"):
    """Lidar crops of procedural cars under pose-error model ``error``, the true shapes as
    targets, and starts that are the true alignment turned by ``roll_deg`` about x."""
    from kittishape.datasets.simcars import SimCarsDataset, write_split
    from kittishape.geometry.rotations import euler_to_matrix

    write_split(tmp_path, "test", n_cars)
    ds = SimCarsDataset(tmp_path, "test", n_frames=1, n_points=512, kind="lidar",
                        error=error, seed=1)
    q = euler_to_matrix(np.radians(np.array([roll_deg, 0.0, 0.0])))
    obs = [ds.observation(i) for i in range(len(ds))]
    return ([o.observed[0] for o in obs], np.stack([o.gt for o in obs]),
            np.stack([q @ o.rot[0] for o in obs]), np.stack([q @ o.trans[0] for o in obs]),
            np.stack([o.rot[0] for o in obs]))


def test_tilted_starts_free_icp_from_a_rolled_pose(tmp_path):
    """From an 8° roll error, onto the true shape: ICP from the one start keeps most of the
    tilt (one-sided crops), the extra starts remove most of it."""
    src, tgt, r0, t0, truth = _rolled_starts(8, 8.0, tmp_path)
    assert all(tilt_deg(r) >= 3.0 for r in r0)  # tilted: the starts apply

    def tilt_error(cfg):
        r, _, ok = refine_poses(src, tgt, r0, t0, cfg)
        assert ok.all()
        return np.array([tilt_deg(x) for x in r @ truth.transpose(0, 2, 1)])

    one = tilt_error(PoseRefineConfig(tilt_starts=()))
    many = tilt_error(PoseRefineConfig())
    assert many.mean() < 0.6 * one.mean()
    assert many.mean() < 3.0


def test_upright_inputs_take_one_start(tmp_path):
    """An upright input (every tracker's box) is registered exactly as without the starts."""

    src, tgt, r0, t0, _ = _rolled_starts(3, 1.0, tmp_path, "kitti")  # below the 3° gate
    assert all(0.5 < tilt_deg(r) < 3.0 for r in r0)
    a = refine_poses(src, tgt, r0, t0, PoseRefineConfig(tilt_starts=()))
    b = refine_poses(src, tgt, r0, t0, PoseRefineConfig())
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)


def test_point_to_plane_step_turns_the_crop_about_its_centroid(tmp_path):
    """The point-to-plane step after the starts moves the pose, but by default only turns the
    crop about its centroid, which stays where point-to-point put it."""
    src, tgt, r0, t0, _ = _rolled_starts(4, 8.0, tmp_path)
    r_pp, t_pp, ok_pp = refine_poses(src, tgt, r0, t0, PoseRefineConfig(tilt_plane=False))
    r_pl, t_pl, ok_pl = refine_poses(src, tgt, r0, t0, PoseRefineConfig())
    assert ok_pp.all() and ok_pl.all()
    assert max(rotation_angle_of(a @ b.T) for a, b in zip(r_pl, r_pp)) > math.radians(0.1)
    for s, a, b, c, d in zip(src, r_pp, t_pp, r_pl, t_pl):
        m = np.asarray(s, np.float64).mean(0)
        np.testing.assert_allclose(c @ m + d, a @ m + b, atol=1e-9)


def test_point_to_plane_recovers_a_small_rotation_of_a_curved_surface():
    """Point-to-plane ICP of a patch of a car's surface, turned by 3° about x and moved, onto the
    whole surface returns the known pose."""
    from scipy.spatial import cKDTree

    from kittishape.methods.registration import point_to_plane, surface_normals

    car = generate_car(4)
    full = ground_truth_points(car, 4096, 5).astype(np.float64)
    patch = full[full[:, 1] > 0.02]  # one side, as a lidar sees it
    r_true = euler_to_matrix(np.radians(np.array([3.0, -1.0, 2.0])))
    t_true = np.array([0.01, -0.005, 0.008])
    seen = (patch - t_true) @ r_true  # canonical = r_true · seen + t_true
    tree = cKDTree(full)
    r, t = point_to_plane(seen, tree, surface_normals(tree, 12), np.eye(3), np.zeros(3),
                          PoseRefineConfig(plane_keep=1.0))
    assert np.degrees(rotation_angle_of(r @ r_true.T)) < 0.5
    np.testing.assert_allclose(t, t_true, atol=5e-3)


def rotation_angle_of(m: np.ndarray) -> float:
    return math.acos(min(1.0, max(-1.0, (np.trace(m) - 1) / 2)))
