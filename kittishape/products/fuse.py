"""One dense shape per tracklet from all of its outputs and observed crops.

Every completed frame f of a tracklet gives, in its own canonical normalised frame (the box
diagonal d_f of that frame's tracker box as the unit):

- its output O_f (``FFFFFF.ply``), and
- its observed crop placed by the refined box: the tracker-frame crop q (``FFFFFF_obs.ply``)
  taken through the frame's alignment, R_f · q + t_f (the refined box *is* the tracker box
  composed with the inverse alignment, so this is the crop in the refined box's frame).

The tracklet's canonical frame is the same frame with the tracklet's median diagonal D as the
unit, so frame f's points are scaled by d_f / D. In that frame :func:`fuse` does:

1. **weights**: frame f counts w_f = n_f^p (n_f its crop's points; a close, well-seen car gives
   a better output, and far frames are many);
2. **consensus of the outputs**: candidate points drawn from the outputs in proportion to the
   weights; a candidate is kept if the outputs that have a point within ``radius`` of it carry
   at least ``support`` of the weight (what most good frames agree on; a frame's own stray
   points are not), or, after step 3, if a kept crop point lies within ``obs_radius`` of it
   and no agreed point within ``radius`` (a side that only some frames saw, and completed,
   is still the car);
3. **registration of the crops**: each frame's placed crop is ICP'd (about z: yaw and shift)
   onto the consensus (estimated from at most ``icp_points`` of its points, evenly through
   the crop, and applied to all), a correction beyond ``max_shift`` / ``max_yaw_deg``
   refused (the refined box is already close: a larger one is ICP sliding the crop onto
   another part of the car); its residual (RMS distance after) is kept per frame. A crop point is
   kept if it lies within ``obs_radius`` of the consensus or if the crops of ``obs_frames``
   other frames saw it too (surface the outputs missed); the rest are outliers;
4. **mirror symmetry** about the x–z plane (a car's long axis): the registered crops mirrored
   (y → −y) are added where their mirror image agrees with the consensus (the unseen side
   gets real points);
5. **resampling** to ``n_points`` evenly over the surface: one point per occupied voxel of a
   grid sized to give about that many, crop points preferred within a voxel.

Everything is seeded (``seed``), so a fused shape is reproducible.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from kittishape.neighbours.search import Cloud, nn_sq_clouds


@dataclass(frozen=True)
class FuseConfig:
    """Settings of :func:`fuse` (lengths in the tracklet's normalised units: D = 1)."""

    n_points: int = 16384
    min_outputs: int = 3  # fewer completed frames: the tracklet is not fused
    weight_power: float = 0.5  # w_f = n_f ** weight_power
    candidates: int = 16384  # consensus candidates drawn from the outputs
    radius: float = 0.015  # an output supports a candidate within this
    support: float = 0.5  # share of the weight a candidate needs
    use_observed: bool = True
    register: bool = True
    icp_iterations: int = 8
    icp_points: int = 512  # a crop's ICP estimates from at most this many of its points
    icp_keep: float = 1.0  # the closest share of the pairs ICP uses (1: all)
    max_shift: float = 0.05  # a registration moving a crop farther ...
    max_yaw_deg: float = 5.0  # ... or turning it more is refused (ICP slid it elsewhere)
    obs_radius: float = 0.02  # crop points farther from the consensus are outliers ...
    obs_frames: int = 2  # ... unless the crops of this many other frames saw them too
    mirror: bool = True
    mirror_radius: float = 0.02  # a mirrored crop point is kept within this of the consensus
    seed: int = 0


@dataclass
class FrameInput:
    """One completed frame of a tracklet, in the tracklet's canonical frame.

    Attributes:
        output: (M, 3) the output, scaled by d_f / D.
        observed: (n, 3) the observed crop through the alignment, scaled alike.
        n_points: points in the crop (frames.csv ``n_points``).
    """

    frame: int
    output: np.ndarray
    observed: np.ndarray
    n_points: int


@dataclass
class FusedShape:
    """:func:`fuse`'s result.

    Attributes:
        points: (n_points, 3) float32, the tracklet's canonical normalised frame.
        residual: per input frame, the RMS distance of its registered crop to the consensus
            (NaN: no crop points); ``agreement``: the frame output's CD ×10⁴ to the consensus.
        registration: per input frame, the (3, 3) rotation and (3,) shift applied to its crop.
        observed: (K, 3) the crops' points, registered, that were kept (outliers out).
        stats: counts of what went in (consensus points, crop points kept, mirrored).
    """

    points: np.ndarray
    residual: np.ndarray
    agreement: np.ndarray
    registration: list[tuple[np.ndarray, np.ndarray]]
    observed: np.ndarray
    stats: dict[str, float] = field(default_factory=dict)


def frame_weights(frames: list[FrameInput], power: float) -> np.ndarray:
    """(F,) weights summing to 1: n_f ** power (at least one point each)."""
    w = np.array([max(f.n_points, 1) for f in frames], np.float64) ** power
    return w / w.sum()


def fuse(frames: list[FrameInput], cfg: FuseConfig = FuseConfig()) -> FusedShape:
    """Fuse a tracklet's frames (see the module docstring); at least one frame with output."""
    if not frames:
        raise ValueError("fuse: no frames")
    rng = np.random.default_rng(cfg.seed)
    w = frame_weights(frames, cfg.weight_power)
    outputs = [Cloud(f.output) for f in frames]
    cand, supported, d2 = _consensus(outputs, w, cfg, rng)
    consensus = cand[supported]
    tree = cKDTree(consensus)
    # CD of each output to the consensus: the consensus → output half is the candidates' keys
    cons = Cloud(consensus)
    agreement = 1e4 * np.array([float(np.mean(nn_sq_clouds(o, cons)))
                                + float(np.mean(d2[i][supported]))
                                for i, o in enumerate(outputs)])
    placed_all: list[np.ndarray] = []
    near: list[np.ndarray] = []
    residual = np.full(len(frames), np.nan)
    regs: list[tuple[np.ndarray, np.ndarray]] = []
    for i, f in enumerate(frames):
        obs = np.asarray(f.observed, np.float64)
        r, t = np.eye(3), np.zeros(3)
        placed = np.zeros((0, 3))
        if cfg.use_observed and len(obs) >= 3:
            if cfg.register:
                sub = obs
                if 0 < cfg.icp_points < len(obs):  # evenly through the crop's (scan) order
                    sub = obs[np.arange(cfg.icp_points) * len(obs) // cfg.icp_points]
                r, t = register_upright(sub, tree, cfg.icp_iterations, cfg.icp_keep)
                shift = np.linalg.norm(obs.mean(0) @ r.T + t - obs.mean(0))
                yaw = math.degrees(abs(math.atan2(r[1, 0], r[0, 0])))
                if shift > cfg.max_shift or yaw > cfg.max_yaw_deg:
                    r, t = np.eye(3), np.zeros(3)
            placed = obs @ r.T + t
            d2p = nn_sq_clouds(Cloud(placed), cons)
            residual[i] = float(np.sqrt(np.mean(d2p)))
            near.append(d2p <= cfg.obs_radius * cfg.obs_radius)
        else:
            near.append(np.zeros(0, bool))
        placed_all.append(placed)
        regs.append((r, t))
    obs_all = _kept_observations(placed_all, near, cfg)
    if len(obs_all) and not supported.all():  # outputs the crops confirm where none agreed
        rest = cand[~supported]
        seen = np.isfinite(cKDTree(obs_all).query(rest, distance_upper_bound=cfg.obs_radius)[0])
        new = seen & ~np.isfinite(tree.query(rest, distance_upper_bound=cfg.radius)[0])
        consensus = np.concatenate([consensus, rest[new]])
    mirrored = np.zeros((0, 3))
    if cfg.mirror and len(obs_all):
        m = obs_all * np.array([1.0, -1.0, 1.0])
        mirrored = m[nn_sq_clouds(Cloud(m), cons) <= cfg.mirror_radius * cfg.mirror_radius]
    observed = np.concatenate([obs_all, mirrored])
    pts = np.concatenate([observed, consensus])
    priority = np.concatenate([np.ones(len(observed), bool), np.zeros(len(consensus), bool)])
    out = uniform_resample(pts, cfg.n_points, rng, priority)
    stats = {"frames": len(frames), "consensus": len(consensus), "observed": len(obs_all),
             "mirrored": len(mirrored)}
    return FusedShape(out.astype(np.float32), residual, agreement, regs, obs_all, stats)


def _kept_observations(placed: list[np.ndarray], near: list[np.ndarray], cfg: FuseConfig
                       ) -> np.ndarray:
    """The registered crop points kept: those near the consensus, and those that the crops of
    ``obs_frames`` other frames also saw (within ``obs_radius``): what the outputs missed but
    the lidar saw more than once is surface, a single crop's stray points are not."""
    if not placed or not sum(len(p) for p in placed):
        return np.zeros((0, 3))
    pts = np.concatenate(placed)
    keep = np.concatenate(near)
    label = np.concatenate([np.full(len(p), i) for i, p in enumerate(placed)])
    far = np.flatnonzero(~keep)
    if len(far) and cfg.obs_frames > 0:
        k = min(4 * (cfg.obs_frames + 1), len(pts))
        d, j = cKDTree(pts).query(pts[far], k=k, distance_upper_bound=cfg.obs_radius)
        lab = np.where(np.isfinite(d), label[np.minimum(j, len(pts) - 1)], -1)
        lab = np.where(lab == label[far][:, None], -1, lab)  # the point's own frame: no
        lab.sort(axis=1)
        distinct = ((lab[:, 1:] != lab[:, :-1]) & (lab[:, 1:] >= 0)).sum(1) + (lab[:, 0] >= 0)
        keep[far[distinct >= cfg.obs_frames]] = True
    return pts[keep]


def _consensus(outputs: list[Cloud], w: np.ndarray, cfg: FuseConfig,
               rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(K, 3) candidates drawn from the outputs by weight, (K,) whether they carry ``support``
    of it, and (F, K) each candidate's squared distance to each output's nearest point."""
    sizes = np.array([len(o) for o in outputs])
    allp = np.concatenate([o.points for o in outputs])
    p = np.repeat(w / np.maximum(sizes, 1), sizes)
    k = min(cfg.candidates, len(allp))
    cand = allp[rng.choice(len(allp), k, replace=False, p=p / p.sum())]
    r2 = cfg.radius * cfg.radius
    cc = Cloud(cand)
    d2 = np.stack([nn_sq_clouds(cc, o) for o in outputs])
    sup = np.zeros(k)
    for wi, di in zip(w, d2):
        sup += wi * (di <= r2)
    keep = sup >= cfg.support
    if keep.sum() < max(k // 10, 16):  # outputs that agree nowhere: keep the best-supported
        keep = sup >= np.quantile(sup, 0.5)
    return cand, keep, d2


def register_upright(src: np.ndarray, tree: cKDTree, iterations: int = 8, keep: float = 0.8
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Trimmed point-to-point ICP of ``src`` (N, 3) onto the tree's points about z (yaw and a
    3D shift: cars stay upright). Returns (R (3, 3), t (3,)) with ``registered = R·src + t``."""
    r, t = np.eye(3), np.zeros(3)
    for _ in range(iterations):
        y = src @ r.T + t
        d, j = tree.query(y)
        m = d <= np.quantile(d, keep) if keep < 1 else np.ones(len(d), bool)
        if m.sum() < 3:
            break
        a, b = y[m], tree.data[j[m]]
        ca, cb = a.mean(0), b.mean(0)
        a0, b0 = a - ca, b - cb
        th = math.atan2(float((a0[:, 0] * b0[:, 1] - a0[:, 1] * b0[:, 0]).sum()),
                        float((a0[:, 0] * b0[:, 0] + a0[:, 1] * b0[:, 1]).sum()))
        c, s = math.cos(th), math.sin(th)
        dr = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        dt = cb - dr @ ca
        r, t = dr @ r, dr @ t + dt
        if abs(th) < 1e-5 and np.linalg.norm(dt) < 1e-5:
            break
    return r, t


def uniform_resample(points: np.ndarray, n: int, rng: np.random.Generator,
                     priority: np.ndarray | None = None) -> np.ndarray:
    """(n, 3) points spread evenly over ``points`` (K, 3): one per occupied voxel of a grid
    whose cell gives about n occupied voxels (a ``priority`` point first within its voxel, else
    a random one); voxels drawn at random when there are more than n, and the rest topped up by
    random points (repeats only when K < n)."""
    pts = np.asarray(points, np.float64)
    k = len(pts)
    if k == 0:
        return np.zeros((0, 3))
    if k <= n:
        extra = rng.choice(k, n - k, replace=True) if n > k else np.zeros(0, np.int64)
        return np.concatenate([pts, pts[extra]])
    lo = pts.min(0)
    ext = np.maximum(pts.max(0) - lo, 1e-9)
    # a surface's occupied voxels grow as 1/cell²: start there and correct a few times
    cell = math.sqrt(float(ext[0] * ext[1] + ext[1] * ext[2] + ext[0] * ext[2]) * 2 / n)
    order = rng.permutation(k)
    if priority is not None:  # priority points first: np.unique keeps each voxel's first
        order = order[np.argsort(~priority[order], kind="stable")]
    best = None
    for _ in range(12):
        key = np.floor((pts[order] - lo) / cell).astype(np.int64)
        flat = (key[:, 0] * (1 << 21) + key[:, 1]) * (1 << 21) + key[:, 2]
        _, first = np.unique(flat, return_index=True)
        m = len(first)
        if best is None or abs(m - n) < abs(len(best) - n) or (len(best) < n <= m):
            best = first
        if n <= m <= 1.1 * n:
            break
        cell *= math.sqrt(m / n)
    chosen = order[best]
    if len(chosen) > n:
        chosen = rng.choice(chosen, n, replace=False)
    elif len(chosen) < n:
        rest = np.setdiff1d(np.arange(k), chosen)
        chosen = np.concatenate([chosen, rng.choice(rest, n - len(chosen), replace=False)])
    return pts[chosen]
