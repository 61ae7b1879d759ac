"""``accumulate-icp``: every crop registered to the tracklet's stack by ICP before stacking.

The strong classical baseline. A tracklet keeps a *stack* of crops in one metric reference
frame (the first frame's tracker box). Each new crop (metric, its own tracker box's frame) is
registered to the stack with open3d ICP, coarse to fine (max correspondence distances
``max_corr``; point-to-plane with the stack's normals where it has enough points to estimate
them, point-to-point otherwise), and added to the stack with that registration.

Every registration T_k maps box k's frame into the reference frame. If the tracker's box errors
E_k (truth → box) were zero-mean, T_k = E_1 · E_k⁻¹ would average to E_1, so the *canonical*
frame is taken as the mean M of the accepted registrations so far (T_1 = I included;
rotations averaged by projecting the mean matrix onto SO(3)): the output stack is M⁻¹ · stack,
and frame k's alignment (tracker box → canonical) is M⁻¹ · T_k. This is the only information
ICP has about the true pose: it smooths the tracker's per-frame noise, not its per-track bias.

Fallback: a crop with fewer than ``min_points`` points, a stack with fewer, an ICP result with
fitness below ``min_fitness`` or a correction beyond ``max_rot_deg`` / ``max_shift`` (a fraction
of the box diagonal) is not registered: T_k = M, i.e. the alignment is the identity (the
tracker's box is trusted) and the crop is stacked by its box, as ``accumulate`` does.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from kittishape.methods.base import Completion, CompletionMethod, MethodOptions
from kittishape.tracking.frames import NormalisedFrame, resample


@dataclass(frozen=True)
class ICPConfig:
    """Registration settings (metres unless stated)."""

    max_corr: tuple[float, ...] = (0.5, 0.25, 0.12)  # coarse → fine correspondence distances
    iterations: int = 30  # per stage
    voxel: float = 0.05  # the stack is voxel-downsampled to this for registration
    normal_radius: float = 0.3
    normal_nn: int = 20
    plane_min_points: int = 50  # fewer stack points: point-to-point (normals are unreliable)
    min_points: int = 10  # fewer crop or stack points: no registration
    min_fitness: float = 0.3  # fraction of crop points with a correspondence at the last stage
    max_rot_deg: float = 30.0
    max_shift: float = 0.25  # × box diagonal
    max_points: int = 65536  # stack size kept (oldest crops dropped first)


def _mean_pose(poses: list[np.ndarray]) -> np.ndarray:
    """(4, 4) mean of rigid transforms: mean translation, mean rotation projected onto SO(3)."""
    m = np.eye(4)
    r = np.mean([p[:3, :3] for p in poses], axis=0)
    u, _, vt = np.linalg.svd(r)
    d = np.sign(np.linalg.det(u @ vt))
    m[:3, :3] = u @ np.diag([1.0, 1.0, d]) @ vt
    m[:3, 3] = np.mean([p[:3, 3] for p in poses], axis=0)
    return m


def _angle_deg(r: np.ndarray) -> float:
    return math.degrees(math.acos(float(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0))))


@dataclass
class _Stack:
    rng: np.random.Generator
    clouds: list[np.ndarray] = field(default_factory=list)  # reference frame, metric
    poses: list[np.ndarray] = field(default_factory=list)  # accepted registrations T_k
    n_total: int = 0
    n_registered: int = 0
    n_fallback: int = 0


class AccumulateICPMethod(CompletionMethod):
    """Register, then stack (see module docstring)."""

    name = "accumulate-icp"

    def __init__(self, n_out: int = 2048, icp: ICPConfig = ICPConfig()) -> None:
        self.n_out = n_out
        self.icp = icp

    @classmethod
    def build(cls, o: MethodOptions) -> AccumulateICPMethod:
        return cls(n_out=o.n_out)

    def config(self) -> dict[str, Any]:
        return {"method": self.name, "n_out": self.n_out, "icp": asdict(self.icp)}

    def new_state(self, seed: int) -> _Stack:
        return _Stack(rng=np.random.default_rng(seed))

    def step(self, states: list[_Stack], frames: list[NormalisedFrame]) -> list[Completion]:
        return [self._one(s, f) for s, f in zip(states, frames)]

    def register(self, source: np.ndarray, target: np.ndarray, init: np.ndarray, diag: float
                 ) -> np.ndarray | None:
        """ICP of ``source`` (k, 3) onto ``target`` (m, 3), metric, from ``init`` (4, 4).

        Returns:
            (4, 4) source → target, or None where the registration is not trusted.
        """
        import open3d as o3d

        c = self.icp
        if len(source) < c.min_points or len(target) < c.min_points:
            return None
        reg = o3d.pipelines.registration
        src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(source.astype(np.float64)))
        tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(target.astype(np.float64)))
        if c.voxel > 0:
            tgt = tgt.voxel_down_sample(c.voxel)
        if len(tgt.points) < c.min_points:
            return None
        if len(tgt.points) >= c.plane_min_points:
            tgt.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=c.normal_radius,
                                                                      max_nn=c.normal_nn))
            est = reg.TransformationEstimationPointToPlane()
        else:
            est = reg.TransformationEstimationPointToPoint()
        crit = reg.ICPConvergenceCriteria(max_iteration=c.iterations)
        t = init.copy()
        res = None
        for d in c.max_corr:
            res = reg.registration_icp(src, tgt, d, t, est, crit)
            t = np.asarray(res.transformation)
        if res is None or res.fitness < c.min_fitness or not np.all(np.isfinite(t)):
            return None
        step = np.linalg.inv(init) @ t  # the correction ICP made
        if _angle_deg(step[:3, :3]) > c.max_rot_deg or np.linalg.norm(step[:3, 3]) > (
                c.max_shift * diag):
            return None
        return t

    def _one(self, s: _Stack, f: NormalisedFrame) -> Completion:
        src = f.observed.astype(np.float64) * f.scale  # metric, this box's frame
        if not s.clouds:
            t, ok = np.eye(4), True
        else:
            mean = _mean_pose(s.poses)
            found = self.register(src, np.concatenate(s.clouds), mean, f.scale)
            ok = found is not None
            t = found if ok else mean
        if ok:
            s.poses.append(t)
            s.n_registered += 1
        else:
            s.n_fallback += 1
        s.clouds.append(src @ t[:3, :3].T + t[:3, 3])
        s.n_total += len(src)
        while s.n_total > self.icp.max_points and len(s.clouds) > 1:
            s.n_total -= len(s.clouds.pop(0))
        inv_m = np.linalg.inv(_mean_pose(s.poses))
        align = inv_m @ t  # this box's frame → canonical (metric)
        fused = np.concatenate(s.clouds) @ inv_m[:3, :3].T + inv_m[:3, 3]
        pts = resample(fused / f.scale, self.n_out, s.rng).astype(np.float32)
        return Completion(points=pts, rotation=align[:3, :3].copy(),
                          translation=align[:3, 3] / f.scale)
