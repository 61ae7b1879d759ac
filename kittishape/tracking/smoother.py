"""A tracklet's boxes smoothed forward and backward (Rauch–Tung–Striebel) under a motion model.

Each box coordinate is a constant-velocity state (position and rate) driven by white
acceleration noise: the ground-plane centre and the height in metres, the heading in radians
(constant turn rate). The coordinates are smoothed apart: with no ego poses (there are none
beside tracker output, and none in ``../shared``) the motion in the camera frame is the car's
relative to a moving sensor, whose direction is not the car's heading, so a coupled
turn-rate model would tie the heading to the wrong velocity.

The heading is handled on the circle and as an axis: each innovation is wrapped to
(−90°, 90°], so a box the tracker turned by 180° (a flip: the same box) counts as the
measurement it is, not as an error of 180°; the smoothed heading is handed back in each box's
own sense.

The process noise is physical, not fitted: ``accel`` 2 m/s² (an urban car's braking or
accelerating, and the ego's), ``yaw_accel`` 0.5 rad/s² (a car entering a turn reaches
~0.3–0.5 rad/s within a second). The measurement noise is the tracker error model's
(:class:`kittishape.sim.tracker.TrackerNoise`, calibrated on real AB3DMOT tracks; its values
are repeated in :class:`SmootherConfig`, as the run may not import the simulator, and a test
keeps the two equal): :meth:`SmootherConfig.centre_sigma`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SmootherConfig:
    """Motion model of :func:`smooth_boxes` (SI units)."""

    accel: float = 2.0  # m/s², white acceleration of the centre (each axis)
    yaw_accel: float = 0.5  # rad/s², white angular acceleration of the heading
    frame_dt: float = 0.1  # seconds per frame (KITTI: 10 Hz)
    rate_sigma: float = 30.0  # m/s: the prior on a tracklet's first velocity (diffuse)
    yaw_rate_sigma: float = 1.0  # rad/s: the prior on its first turn rate
    # a box's measurement noise: TrackerNoise's centre_sigma, centre_sigma_per_m and
    # heading_sigma_deg (the tracker error model)
    box_sigma: float = 0.035  # metres at 0 m …
    box_sigma_per_m: float = 0.0008  # … growing with range
    heading_sigma_deg: float = 1.5

    def centre_sigma(self, range_m: float, n_points: int) -> float:
        """A box centre's noise (m) at this range with this many crop points: the tracker
        error model's (more for a sparse crop)."""
        return ((self.box_sigma + self.box_sigma_per_m * range_m)
                * (1.0 + 3.0 / math.sqrt(max(n_points, 1))))


def axial(a: np.ndarray | float) -> np.ndarray:
    """Angles wrapped to [−π/2, π/2): a heading difference modulo a half turn."""
    return (np.asarray(a, np.float64) + math.pi / 2) % math.pi - math.pi / 2


def rts_cv(times: np.ndarray, z: np.ndarray, var: np.ndarray, q: float, rate_var: float,
           wrap: bool = False) -> np.ndarray:
    """Rauch–Tung–Striebel smoothing of one coordinate under constant velocity.

    Args:
        times: (T,) seconds, increasing (gaps allowed).
        z: (T,) measurements; var: (T,) their variances.
        q: white-acceleration spectral density (unit²/s³).
        rate_var: prior variance of the first rate.
        wrap: innovations taken modulo a half turn (:func:`axial`): z are headings.

    Returns:
        (T,) the smoothed positions (for headings: unwrapped from the first measurement).
    """
    t = np.asarray(times, np.float64)
    z = np.asarray(z, np.float64)
    n = len(t)
    xf, pf = np.zeros((n, 2)), np.zeros((n, 2, 2))
    xp, pp = np.zeros((n, 2)), np.zeros((n, 2, 2))
    fs = np.zeros((n, 2, 2))
    x, p = np.array([z[0], 0.0]), np.diag([var[0], rate_var])
    for k in range(n):
        if k:
            dt = t[k] - t[k - 1]
            f = np.array([[1.0, dt], [0.0, 1.0]])
            qk = q * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
            x, p = f @ x, f @ p @ f.T + qk
            fs[k] = f
        xp[k], pp[k] = x, p
        innov = z[k] - x[0]
        if wrap:
            innov = float(axial(innov))
        gain = p[:, 0] / (p[0, 0] + var[k])
        x = x + gain * innov
        p = p - np.outer(gain, p[0])
        xf[k], pf[k] = x, p
    xs = xf.copy()
    for k in range(n - 2, -1, -1):
        c = pf[k] @ fs[k + 1].T @ np.linalg.inv(pp[k + 1])
        xs[k] = xf[k] + c @ (xs[k + 1] - xp[k + 1])
    return xs[:, 0]


def smooth_boxes(frames: np.ndarray, centres: np.ndarray, yaws: np.ndarray,
                 centre_sigma: np.ndarray, yaw_sigma: np.ndarray,
                 cfg: SmootherConfig = SmootherConfig()) -> tuple[np.ndarray, np.ndarray]:
    """Smooth one tracklet's boxes.

    Args:
        frames: (T,) frame numbers, increasing. centres: (T, 3) metres (any fixed frame).
        yaws: (T,) headings, radians, about that frame's vertical axis.
        centre_sigma, yaw_sigma: (T,) each box's measurement noise (metres, radians).

    Returns:
        (T, 3) smoothed centres and (T,) headings, each within a quarter turn of its box's.
    """
    f = np.asarray(frames, np.float64)
    c = np.asarray(centres, np.float64).reshape(-1, 3)
    y = np.asarray(yaws, np.float64)
    if len(f) < 2:
        return c.copy(), y.copy()
    t = f * cfg.frame_dt
    cv = np.asarray(centre_sigma, np.float64) ** 2
    out = np.stack([rts_cv(t, c[:, i], cv, cfg.accel**2, cfg.rate_sigma**2)
                    for i in range(3)], axis=1)
    ys = rts_cv(t, y, np.asarray(yaw_sigma, np.float64) ** 2, cfg.yaw_accel**2,
                cfg.yaw_rate_sigma**2, wrap=True)
    return out, y + axial(ys - y)
