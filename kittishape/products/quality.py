"""A quality score per output and per tracklet, from what is known at inference.

Per output (completed frame) the features are read from the run and from the tracklet's fusion
(:func:`frame_features`); no ground truth is used:

=================  ===============================================================
``log_points``     log of the crop's points (a far or occluded car is seen by few)
``log_fidelity``   log of the fidelity (crop → output, fidelity.csv)
``log_future``     log of the future fidelity (the crop 5 frames on → output; where
                   there is none, the tracklet's median, else the calibration's)
``log_consistency`` log of the mean CD to the previous and next outputs
``log_agreement``  log of the output's CD to the fused consensus (the other frames'
                   view of the same car)
``log_residual``   log of the RMS distance of the crop, registered onto the
                   consensus, to it
``levelled``       1 if the pose refinement was accepted (an accepted refinement of an
                   upright car levels it: roll and pitch exactly 0), else 0
``log_range``      log of the distance to the sensor (m)
``log_cross``      log of the mean squared distance of the tracklet's registered crops
                   to the output (what was seen and the output misses)
``log_unseen``     log of the share of the output farther than :data:`SEEN_RADIUS`
                   from every registered crop point of the tracklet (the part of the
                   car no frame saw: there the output is the network's guess)
=================  ===============================================================

A linear model of log(CD ×10⁴ to truth) on the standardised features, fitted by least squares
(ridge ``alpha``) on simulated sequences (:func:`fit`), predicts the CD; the score is
``quality = c0 / (c0 + predicted CD)`` in (0, 1), 0.5 at the calibration set's median CD c0,
higher is better. The tracklet's score is the same form over tracklet features
(:data:`TRACKLET_FEATURES`) against the fused shape's CD.

A :class:`Calibration` may have two parts: the tracklet's level (the mean of its outputs'
predictions) from one model and each output's offset from that mean from another
(``within``). The features that rank cars (how well a car is seen) carry from one kind of car
to another; those that rank one car's frames (agreement with the others) do not, but they
are the ones that tell a tracklet's bad frames from its good ones (docs/history.md). The
calibration ships as ``calibration.json`` beside this module (``kittishape fuse-eval
--write-calibration`` writes it).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kittishape.errors import UserError
from kittishape.neighbours.search import nn_sq_np

BASE_FEATURES = ("log_points", "log_fidelity", "log_future", "log_consistency",
                 "log_agreement", "log_residual", "levelled", "log_range", "log_cross",
                 "log_unseen")
# each base feature, and its mean over the frame's tracklet (what the car as a whole shows)
FRAME_FEATURES = BASE_FEATURES + tuple(f"trk_{f}" for f in BASE_FEATURES)
TRACKLET_FEATURES = ("log_outputs", "log_points_max", "mean_log_cross", "mean_log_agreement",
                     "mean_log_residual", "mean_frame_log_cd")
# normalised units (10 cm on a 5 m diagonal): about the spacing of the CROSS_POINTS kept; chosen
# among 0.02, 0.03, 0.05 by the leave-one-sequence-out rho on the procedural fit set
SEEN_RADIUS = 0.02
CROSS_POINTS = 4096  # registered crop points the cross fidelity uses (a seeded subset)
CALIBRATION = Path(__file__).with_name("calibration.json")
_EPS = 1e-3  # ×10⁴ units (a share for log_unseen): keeps the logs of near-zero figures finite


@dataclass
class LinearModel:
    """log(CD ×10⁴) ≈ b + Σ w_i (x_i − μ_i) / σ_i, and the score's reference CD c0."""

    features: tuple[str, ...]
    mean: np.ndarray
    std: np.ndarray
    weights: np.ndarray
    bias: float
    c0: float
    fill: np.ndarray  # a feature's value where it is missing (the calibration set's median)
    # the calibration set's range of each feature: a value beyond it is taken at its end, so
    # that an output unlike any the model was fitted on (e.g. the crops themselves, which no
    # part of is unseen) gets the score of the most extreme one it saw, not an extrapolation
    lo: np.ndarray | None = None
    hi: np.ndarray | None = None

    def predict_log_cd(self, x: np.ndarray) -> np.ndarray:
        """(N,) predicted log CD of (N, F) features (NaN → the fill values)."""
        x = np.where(np.isfinite(x), x, self.fill)
        if self.lo is not None and self.hi is not None:
            x = np.clip(x, self.lo, self.hi)
        return self.bias + ((x - self.mean) / self.std) @ self.weights

    def score(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(quality (N,), predicted CD ×10⁴ (N,)) of (N, F) features."""
        cd = np.exp(self.predict_log_cd(x))
        return self.c0 / (self.c0 + cd), cd

    def to_dict(self) -> dict:
        d = {"features": list(self.features), "mean": self.mean.tolist(),
             "std": self.std.tolist(), "weights": self.weights.tolist(),
             "bias": self.bias, "c0": self.c0, "fill": self.fill.tolist()}
        if self.lo is not None and self.hi is not None:
            d.update(lo=self.lo.tolist(), hi=self.hi.tolist())
        return d

    @classmethod
    def from_dict(cls, d: dict) -> LinearModel:
        return cls(tuple(d["features"]), np.array(d["mean"]), np.array(d["std"]),
                   np.array(d["weights"]), float(d["bias"]), float(d["c0"]),
                   np.array(d["fill"]),
                   np.array(d["lo"]) if "lo" in d else None,
                   np.array(d["hi"]) if "hi" in d else None)


def fit(x: np.ndarray, cd: np.ndarray, features: tuple[str, ...], alpha: float = 1.0
        ) -> LinearModel:
    """Least squares (ridge ``alpha`` on the standardised weights) of log ``cd`` (N,) on
    ``x`` (N, F); rows with a non-finite CD are left out, missing features filled by medians."""
    ok = np.isfinite(cd) & (cd > 0)
    x, y = np.asarray(x, float)[ok], np.log(np.asarray(cd, float)[ok])
    if len(y) < len(features) + 2:
        raise UserError(f"calibration: {len(y)} rows for {len(features)} features")
    fill = np.array([np.nanmedian(c) if np.isfinite(c).any() else 0.0 for c in x.T])
    x = np.where(np.isfinite(x), x, fill)
    mu, sd = x.mean(0), x.std(0)
    sd = np.where(sd > 1e-9, sd, 1.0)
    z = (x - mu) / sd
    b = y.mean()
    w = np.linalg.solve(z.T @ z + alpha * np.eye(z.shape[1]), z.T @ (y - b))
    return LinearModel(tuple(features), mu, sd, w, float(b), float(np.median(np.exp(y))), fill,
                       x.min(0), x.max(0))


def check_features(names) -> tuple[str, ...]:
    """``names`` as a tuple of per-output features; UserError naming any unknown one."""
    names = tuple(names)
    unknown = sorted(set(names) - set(FRAME_FEATURES))
    if unknown:
        raise UserError(f"unknown quality feature(s): {', '.join(unknown)} (known: "
                        f"{', '.join(FRAME_FEATURES)})")
    return names


def select(x: np.ndarray, names: tuple[str, ...], want: tuple[str, ...]) -> np.ndarray:
    """The columns ``want`` of (N, len(names)) features named ``names``."""
    return x[:, [names.index(n) for n in want]]


@dataclass
class Calibration:
    """The quality models: per output (``frame``, and ``within`` for the offset of an output
    from its tracklet's level where the score has two parts) and per tracklet."""

    frame: LinearModel
    tracklet: LinearModel
    within: LinearModel | None = None

    def frame_log_cd(self, x: np.ndarray) -> np.ndarray:
        """(F,) predicted log CD ×10⁴ of one tracklet's F outputs from their features
        (F, len(FRAME_FEATURES)): ``frame``'s, or with ``within`` its tracklet mean plus
        ``within``'s offset from its own tracklet mean."""
        lp = self.frame.predict_log_cd(select(x, FRAME_FEATURES, self.frame.features))
        if self.within is None:
            return lp
        w = self.within.predict_log_cd(select(x, FRAME_FEATURES, self.within.features))
        return lp.mean() + (w - w.mean())

    def score_frames(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(quality (F,), predicted CD ×10⁴ (F,)) of one tracklet's outputs."""
        cd = np.exp(self.frame_log_cd(x))
        return self.frame.c0 / (self.frame.c0 + cd), cd

    def score_tracklet(self, x: np.ndarray, frame_log_cd: np.ndarray) -> tuple[float, float]:
        """(quality, predicted CD ×10⁴ of the fused shape) of a tracklet from its outputs'
        features (F, …) and predicted log CD (F,)."""
        tx = tracklet_features(x, frame_log_cd)[None]
        q, cd = self.tracklet.score(select(tx, TRACKLET_FEATURES, self.tracklet.features))
        return float(q[0]), float(cd[0])

    def to_dict(self) -> dict:
        d = {"frame": self.frame.to_dict(), "tracklet": self.tracklet.to_dict()}
        if self.within is not None:
            d["within"] = self.within.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict) -> Calibration:
        return cls(LinearModel.from_dict(d["frame"]), LinearModel.from_dict(d["tracklet"]),
                   LinearModel.from_dict(d["within"]) if d.get("within") else None)


def load_calibration(path: Path = CALIBRATION) -> Calibration:
    """The quality models shipped in ``calibration.json``."""
    try:
        return Calibration.from_dict(json.loads(Path(path).read_text(encoding="utf-8")))
    except (OSError, ValueError, KeyError, TypeError):
        raise UserError(f"{path}: the quality calibration is missing or unreadable "
                        "(kittishape fuse-eval --write-calibration writes it)") from None


def _log(v: float) -> float:
    return math.log(v + _EPS) if v is not None and math.isfinite(v) else math.nan


def chamfer_x1e4(a: np.ndarray, b: np.ndarray) -> float:
    return 1e4 * (float(nn_sq_np(a, b).mean()) + float(nn_sq_np(b, a).mean()))


def frame_features(rows: list[dict[str, str]], outputs: list[np.ndarray],
                   fidelity: dict[int, tuple[float, float]], fused) -> np.ndarray:
    """(F, len(FRAME_FEATURES)) features of a tracklet's F completed frames (in frame order).

    Args:
        rows: their frames.csv rows; outputs: their outputs in the tracklet's frame.
        fidelity: frame → (fidelity, future fidelity) ×10⁴ (fidelity.csv; NaN where none).
        fused: the tracklet's :class:`~kittishape.products.fuse.FusedShape` (agreement,
            residual, the registered crops).
    """
    n = len(rows)
    pair = [chamfer_x1e4(outputs[i], outputs[i + 1]) for i in range(n - 1)]
    cons = [float(np.mean([pair[j] for j in (i - 1, i) if 0 <= j < n - 1]))
            if n > 1 else math.nan for i in range(n)]
    fid = [fidelity.get(int(r["frame"]), (math.nan, math.nan)) for r in rows]
    fut = np.array([_log(f[1]) for f in fid])
    if np.isfinite(fut).any():  # the last frames have no frame 5 on: the tracklet's median
        fut = np.where(np.isfinite(fut), fut, np.nanmedian(fut))
    obs = fused.observed
    if len(obs) > CROSS_POINTS:
        obs = obs[np.random.default_rng(0).choice(len(obs), CROSS_POINTS, replace=False)]
    base = np.zeros((n, len(BASE_FEATURES)))
    for i, r in enumerate(rows):
        rx, ry = num(r["align_rx"]), num(r["align_ry"])
        res = float(fused.residual[i])
        cross, unseen = _seen_terms(obs, outputs[i])
        base[i] = [math.log(max(float(r["n_points"]), 1.0)), _log(fid[i][0]), fut[i],
                   _log(cons[i]), _log(float(fused.agreement[i])),
                   math.log(res + 1e-4) if math.isfinite(res) else math.nan,
                   1.0 if rx == 0.0 and ry == 0.0 else 0.0,
                   math.log(max(math.hypot(num(r["x"]), num(r["z"])), 0.5)),
                   cross, unseen]
    seen = np.isfinite(base)
    trk = np.where(seen.any(0), np.where(seen, base, 0.0).sum(0) / np.maximum(seen.sum(0), 1),
                   np.nan)
    return np.c_[base, np.broadcast_to(trk, base.shape)]


def _seen_terms(obs: np.ndarray, output: np.ndarray) -> tuple[float, float]:
    """(log_cross, log_unseen) of one output (M, 3) against the registered crops (K, 3); NaN
    without crop points."""
    if not len(obs):
        return math.nan, math.nan
    return (_log(1e4 * float(nn_sq_np(obs, output).mean())),
            _log(float((nn_sq_np(output, obs) > SEEN_RADIUS**2).mean())))


def num(v: str | None) -> float:
    return float(v) if v not in ("", None) else math.nan


def tracklet_features(frame_x: np.ndarray, frame_log_cd: np.ndarray) -> np.ndarray:
    """(len(TRACKLET_FEATURES),) of one tracklet: from its frames' features (F, …) and their
    predicted log CD (F,)."""
    col = {k: i for i, k in enumerate(FRAME_FEATURES)}

    def mean(name: str) -> float:
        v = frame_x[:, col[name]]
        return float(np.mean(v[np.isfinite(v)])) if np.isfinite(v).any() else math.nan

    return np.array([math.log(len(frame_x)), float(np.max(frame_x[:, col["log_points"]])),
                     mean("log_cross"), mean("log_agreement"), mean("log_residual"),
                     float(np.mean(frame_log_cd))])
