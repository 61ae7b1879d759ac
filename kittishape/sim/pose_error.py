"""Observing a car through an erroneous box: the pose-error models of training and evaluation.

A partial view is stored in the car's *true* normalised frame (true box centre, heading x, z up,
/ true diagonal). A tracker or detector reports another box; the network sees the points in
*that* box's normalised frame. Three error models:

- ``none``: the tracker box is the true box;
- ``kitti``: a KITTI-like tracker (AB3DMOT's error profile, the constants of
  :class:`kittishape.sim.tracker.TrackerNoise`): centre error growing with range and shrinking
  with the view's point count plus a per-track bias, ~1.5° heading noise, a few % of size error
  (per track: AB3DMOT's Kalman filter keeps the size nearly constant);
- ``paper``: the paper's disturbance of the normalised input: rotation about each axis uniform in
  [−20°, 20°], translation uniform in [−0.1, 0.1] per axis, per frame.

The network's canonical frame is the true object frame scaled by the *tracker* box's diagonal
(the only scale known at inference), so the targets (aligned input, ground truth) are rescaled by
true diagonal / tracker diagonal. With ``crop`` (``none`` and ``kitti``) the view is cut by the
tracker box as the pipeline cuts a scan (margin, ground removal), so training sees the same
truncated crops the pipeline produces.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kittishape.geometry.rotations import (  # noqa: F401  (re-exported: the error models' vocabulary)
    euler_to_matrix,
    rotation_angle,
    wrap_angle,
    yaw_of,
)
from kittishape.sim.tracker import TrackerNoise

ERROR_MODELS = ("none", "kitti", "paper")
MIX = {"none": 0.2, "kitti": 0.4, "paper": 0.4}  # the training mixture (see docs/design.md)
MAX_ROT_DEG = 20.0
MAX_TRANS = 0.1


def draw_disturbance(rng: np.random.Generator, n: int, max_deg: float = MAX_ROT_DEG,
                     max_t: float = MAX_TRANS) -> tuple[np.ndarray, np.ndarray]:
    """n independent paper disturbances: (n, 3, 3) rotations, (n, 3) translations.

    Angles about each axis uniform in [−max_deg, max_deg], translation uniform in [−max_t, max_t].
    """
    ang = np.radians(rng.uniform(-max_deg, max_deg, (n, 3)))
    return euler_to_matrix(ang), rng.uniform(-max_t, max_t, (n, 3))


@dataclass(frozen=True)
class CropSpec:
    """How the pipeline cuts a box out of a scan (metres;
    :class:`kittishape.tracking.frames.CropConfig`)."""

    margin: float = 0.1
    ground: float = 0.1
    min_points: int = 5


@dataclass
class Observation:
    """Frames of one car seen through erroneous boxes (T frames, N points each).

    Attributes:
        partial: (T, N, 3) input in the tracker box's normalised frame.
        aligned: (T, N, 3) the same points in the canonical frame (the truth-aligned input).
        rot, trans: (T, 3, 3), (T, 3) the alignment that undoes the error:
            ``aligned = rot · partial + trans`` (normalised units).
        gt: (M, 3) the complete shape in the canonical frame.
        box: (T, 3) the tracker box's l, w, h / its diagonal (known at inference).
        scale: tracker diagonal / true diagonal.
        diag: the tracker box diagonal in metres.
        observed: per frame the distinct cropped points (k_t, 3), tracker normalised frame.
    """

    partial: np.ndarray
    aligned: np.ndarray
    rot: np.ndarray
    trans: np.ndarray
    gt: np.ndarray
    box: np.ndarray
    scale: float
    diag: float
    observed: list[np.ndarray]


def _rz(yaw: np.ndarray) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    z, o = np.zeros_like(yaw), np.ones_like(yaw)
    return np.stack([c, -s, z, s, c, z, z, z, o], -1).reshape(*yaw.shape, 3, 3)


def _resample_idx(k: int, n: int, rng: np.random.Generator) -> np.ndarray:
    # kittishape.tracking.frames.resample's rule, on indices (so partial and aligned stay paired)
    if k >= n:
        return rng.choice(k, n, replace=False)
    return np.concatenate([np.arange(k), rng.choice(k, n - k, replace=True)])


def observe(views: list[np.ndarray], gt: np.ndarray, dims: tuple[float, float, float],
            model: str, rng: np.random.Generator, n_points: int,
            crop: CropSpec | None = CropSpec(), n_input: int | None = None,
            noise: TrackerNoise = TrackerNoise(), distance: float | None = None,
            context: list[np.ndarray] | None = None, paper_crop: bool = False) -> Observation:
    """See ``views`` (each (k, 3), true normalised frame) through boxes drawn from ``model``.

    Args:
        gt: (M, 3) true shape, true normalised frame. dims: true (l, w, h), metres.
        model: ``none``, ``kitti`` or ``paper``.
        crop: cut each view by its tracker box as the pipeline does (``none``/``kitti``; the
            paper's protocol feeds whole views unless ``paper_crop``). A crop left with fewer
            than ``min_points`` points keeps the whole view.
        n_input: keep at most this many distinct points per view before lifting (Table IX).
        distance: the car's range in metres for the ``kitti`` centre error (default: drawn
            uniform in [10, 45] m per car, where KITTI's tracked cars mostly are).
        context: per view (c_k, 3) other returns near the box (the road, neighbours; true
            normalised frame), cut with the view by a cropping model's box.
        paper_crop: under ``paper``, cut each view and its context by the true box first (as
            ``evaluate-crops`` cuts a real label box before disturbing it), so the network
            meets the clutter a real box holds under the paper's disturbance too.
    """
    if model not in ERROR_MODELS:
        raise ValueError(f"unknown pose-error model {model!r} (choose from {ERROR_MODELS})")
    t = len(views)
    dims_a = np.asarray(dims, np.float64)
    d_true = float(np.linalg.norm(dims_a))
    if model == "kitti":
        size = np.exp(rng.normal(0.0, noise.size_sigma, 3))
        if any(noise.box_slack):  # drawn only when asked: the other draws keep their stream
            size = size * (1.0 + rng.uniform(0.0, 1.0, 3) * np.asarray(noise.box_slack))
    else:
        size = np.ones(3)
    dims_t = dims_a * size
    d_t = float(np.linalg.norm(dims_t))
    scale = d_t / d_true
    if model == "paper":
        r_e, t_e = draw_disturbance(rng, t)
    elif model == "kitti":
        rng_d = distance if distance is not None else rng.uniform(10.0, 45.0)
        bias = rng.normal(0.0, 0.5, 3)
        n_pts = np.array([max(len(v), 1) for v in views], np.float64)
        sig = (noise.centre_sigma + noise.centre_sigma_per_m * rng_d) * (1 + 3 / np.sqrt(n_pts))
        # object frame: x, y horizontal, z up (the tracker's vertical error is ~0.4x)
        c = (rng.normal(0.0, 1.0, (t, 3)) + bias) * sig[:, None] * np.array([1.0, 1.0, 0.4])
        yaw = np.radians(rng.normal(0.0, noise.heading_sigma_deg, t))
        r_e = np.transpose(_rz(yaw), (0, 2, 1))
        t_e = -np.einsum("tij,tj->ti", r_e, c / d_t)
    else:
        r_e, t_e = np.tile(np.eye(3), (t, 1, 1)), np.zeros((t, 3))
    true_crop = crop is not None and model == "paper" and paper_crop
    do_crop = crop is not None and (model != "paper" or paper_crop)
    half = np.r_[dims_t[0] / 2, dims_t[1] / 2, dims_t[2] / 2]
    partial, aligned, observed = [], [], []
    for k, v in enumerate(views):
        a = v.astype(np.float64) / scale  # true normalised → canonical (/ tracker diagonal)
        q = a @ r_e[k].T + t_e[k]
        if do_crop:
            if context is not None and len(context[k]):
                a_all = np.concatenate([a, context[k].astype(np.float64) / scale])
                q_all = a_all @ r_e[k].T + t_e[k]
            else:
                a_all, q_all = a, q
            qm = (a_all if true_crop else q_all) * d_t  # the box that cuts: true or tracker's
            keep = np.all(np.abs(qm) <= half + crop.margin, axis=1)
            keep &= qm[:, 2] >= -half[2] + crop.ground
            if keep.sum() >= crop.min_points:
                a, q = a_all[keep], q_all[keep]
        if n_input is not None and len(q) > n_input:
            sel = rng.choice(len(q), n_input, replace=False)
            a, q = a[sel], q[sel]
        idx = _resample_idx(len(q), n_points, rng)
        partial.append(q[idx])
        aligned.append(a[idx])
        observed.append(q.astype(np.float32))
    rot = np.transpose(r_e, (0, 2, 1))
    trans = -np.einsum("tij,tj->ti", rot, t_e)
    return Observation(
        partial=np.stack(partial).astype(np.float32), aligned=np.stack(aligned).astype(np.float32),
        rot=rot.astype(np.float32), trans=trans.astype(np.float32),
        gt=(gt / scale).astype(np.float32),
        box=np.tile(dims_t / d_t, (t, 1)).astype(np.float32), scale=scale, diag=d_t,
        observed=observed)


def pick_model(model: str, rng: np.random.Generator) -> str:
    """``mix`` draws one of :data:`ERROR_MODELS` with the :data:`MIX` weights; others pass."""
    if model != "mix":
        return model
    names = list(MIX)
    return names[int(rng.choice(len(names), p=[MIX[n] for n in names]))]
