"""Errors decomposed: shape, pose of the refined box, and end to end, for every method.

Cars: the procedural *test* split of a ``make-data`` folder (its first F lidar views) and real
meshes (:mod:`kittishape.datasets.meshes`, scanned along a fresh trajectory per draw). Each car
is seen through the boxes of a pose-error model by :func:`kittishape.sim.pose_error.observe`
(the function the training loader uses) and every method is driven through the SAME online
interface the pipeline uses (``new_state`` / ``step`` on real :class:`NormalisedFrame`
objects). Per frame and method:

- **shape CD**: the output in its canonical frame vs the truth in the canonical frame;
- **pose** of the refined box (tracker box ∘ the method's inverse alignment) vs the true box:
  centre error in metres, yaw error and full rotation error in degrees; the ``tracker`` row is
  the error model's own box;
- **end-to-end CD**: the output mapped back to the sensor frame as the pipeline writes
  ``_velo.ply`` (tracker box ∘ inverse alignment) vs the true surface in the true box, in units
  of the tracker box's diagonal; reference rows ``true-shape@tracker`` (an independent sample
  of the true surface placed by the tracker box: perfect shape, the tracker's pose) and
  ``floor`` (two independent samples of the true surface, the best any output can do).

CDs are ×10⁴ (:func:`kittishape.ops.chamfer.chamfer_distance`).
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from kittishape.formats.kitti import TrackRow
from kittishape.methods.base import Completion, CompletionMethod
from kittishape.ops.chamfer import chamfer_distance
from kittishape.sim.pose_error import (
    ERROR_MODELS,
    CropSpec,
    Observation,
    observe,
    rotation_angle,
    wrap_angle,
    yaw_of,
)
from kittishape.tracking.frames import NormalisedFrame

TRACKER = "tracker"
TRUE_SHAPE = "true-shape@tracker"
FLOOR = "floor"
METRICS = {"shape_cd": "shape CD x1e4 (canonical frame)",
           "centre_m": "refined-box centre error [m]",
           "yaw_deg": "refined-box yaw error [deg]",
           "rot_deg": "refined-box rotation error [deg]",
           "e2e_cd": "end-to-end CD x1e4 (sensor frame, / tracker diagonal)"}


@dataclass
class EvalCar:
    """One car to observe: views and truth in its true normalised frame (/ true diagonal).

    Attributes:
        views: per frame (k_t, 3) lidar points. gt: (M, 3) the true surface.
        gt2: an independent second sample of the true surface (None: not available).
        dims: true (l, w, h), metres.
    """

    set: str
    name: str
    views: list[np.ndarray]
    gt: np.ndarray
    gt2: np.ndarray | None
    dims: tuple[float, float, float]


def procedural_cars(data: Path, n_shapes: int, n_frames: int, kind: str = "lidar",
                    split: str = "test", note: Callable[[str], None] | None = None
                    ) -> list[EvalCar]:
    """The first ``n_shapes`` cars of a split, their first ``n_frames`` views.

    The second truth sample is redrawn from the car's generator seed; when the generator no
    longer makes the stored car (redrawing the stored sample does not reproduce it), it is left
    out and the reference rows are empty.
    """
    from kittishape.datasets.simcars import SimCarsDataset
    from kittishape.sim.shapes import generate_car, ground_truth_points

    ds = SimCarsDataset(Path(data), split, n_frames=n_frames, kind=kind, limit=n_shapes)
    cars, stale = [], 0
    for i in range(len(ds)):
        s, j = ds.index[i]
        seed = int(ds.shards[s]["seeds"][j])
        dims = ds.dims(i)
        car = generate_car(seed)
        gt2 = None
        diag = math.sqrt(sum(d * d for d in dims))
        n = len(ds.gt(i))
        # make-data drew the stored sample with the car's seed: the same car redraws it
        same = np.allclose(car.dims, dims, atol=1e-3) and np.allclose(
            ground_truth_points(car, n, seed=seed) / diag, ds.gt(i), atol=1e-4)
        if same:
            gt2 = (ground_truth_points(car, n, seed=seed + 7_777_777) / diag).astype(np.float32)
        else:
            stale += 1
        cars.append(EvalCar("procedural", f"{split}/{seed}", [ds.view(i, kind, v)
                                                            for v in range(n_frames)],
                            ds.gt(i).astype(np.float32), gt2, dims))
    if stale and note:
        note(f"{stale} procedural car(s) not remade by the current generator: no floor rows")
    return cars


def mesh_cars(folder: Path, draw: int, n_frames: int, seed: int = 0) -> list[EvalCar]:
    """Every mesh of a folder, scaled to dims drawn for ``draw`` and scanned along a trajectory.

    The scan uses the lidar settings of the training / test data
    (:func:`kittishape.datasets.simcars.training_lidar`), so meshes and procedural cars are
    seen by the same sensor.
    """
    from kittishape.datasets.meshes import mesh_draw, mesh_files
    from kittishape.datasets.simcars import training_lidar
    from kittishape.sim.partials import lidar_views

    cars = []
    for f in mesh_files(folder):
        md = mesh_draw(f, draw, seed)
        views = lidar_views(md.car, md.rng, n_views=n_frames, lidar=training_lidar())
        cars.append(EvalCar("meshes", md.name, views, md.gt.astype(np.float32),
                            md.gt2.astype(np.float32), md.car.dims))
    return cars


def sensor_pose(ob: Observation, t: int) -> np.ndarray:
    """(4, 4) frame ``t``'s tracker box in the "sensor" frame of the evaluation: the car's true
    metric frame, the same in every frame (a car standing still: the views' motion is already
    in the stored partials). ``aligned = rot · partial + trans`` in units of the tracker
    diagonal, so the box is [rot | trans · diag]."""
    m = np.eye(4)
    m[:3, :3] = ob.rot[t].astype(np.float64)
    m[:3, 3] = ob.trans[t].astype(np.float64) * ob.diag
    return m


def frames_of(ob: Observation, key: str, track_id: int) -> list[NormalisedFrame]:
    """The observation's frames as the pipeline builds them from a scan.

    ``obj_to_velo`` places each tracker box where it is relative to the car
    (:func:`sensor_pose`), so that a method that reads where the boxes are (the pose gate's
    upright test, the offline smoother) sees a tracklet as the pipeline shows it one; every
    CD is invariant to the frame. The rows hold the box sizes only (no method reads their
    position).
    """
    out = []
    for t in range(len(ob.partial)):
        l, w, h = (float(x) for x in ob.box[t] * ob.diag)
        row = TrackRow(frame=t, track_id=track_id, type="Car", h=h, w=w, l=l, x=0.0, y=0.0,
                       z=0.0, ry=0.0)
        out.append(NormalisedFrame(key, row, ob.partial[t], ob.observed[t],
                                   sensor_pose(ob, t), ob.diag))
    return out


def _cd_batch(a: list[np.ndarray], b: list[np.ndarray]) -> np.ndarray:
    """1e4 · CD of paired clouds (each list (B,) of (N, 3) / (M, 3)); float32 like training."""
    ta = torch.as_tensor(np.stack(a), dtype=torch.float32)
    tb = torch.as_tensor(np.stack(b), dtype=torch.float32)
    with torch.no_grad():
        return 1e4 * chamfer_distance(ta, tb).numpy().astype(np.float64)


def pose_errors(rot: np.ndarray, trans: np.ndarray, rot_true: np.ndarray,
                trans_true: np.ndarray, diag: float) -> tuple[float, float, float]:
    """Errors of a refined box given by the alignment (R, t) against the true one.

    A box's pose in the tracker box's normalised frame is the inverse of its alignment
    (canonical = R · tracker + t): centre −Rᵀt, axes Rᵀ.

    Returns:
        centre error (metres: normalised × the tracker diagonal), yaw error and full rotation
        error (degrees).
    """
    c = -rot.T @ trans
    c_true = -rot_true.T @ trans_true
    centre = float(np.linalg.norm(c - c_true)) * diag
    yaw = abs(float(wrap_angle(yaw_of(rot.T) - yaw_of(rot_true.T))))
    full = float(rotation_angle(rot.T @ rot_true))
    return centre, math.degrees(yaw), math.degrees(full)


def _seed(*parts: object) -> int:
    return zlib.crc32("/".join(str(p) for p in parts).encode())


def run_online(method: CompletionMethod, frames: list[list[NormalisedFrame]],
               seeds: list[int], batch_size: int = 32
               ) -> Iterator[tuple[int, list[int], list[Completion]]]:
    """Stream tracklets through ``method`` as the pipeline does: batches of ``batch_size``
    tracklets, frame by frame, one state per tracklet (from ``seeds``); an offline method
    (``passes`` > 1) sees every frame in its earlier passes and is scored on its last.

    Args:
        frames: per tracklet its frames (all of the same length).

    Yields:
        (frame index t, the tracklet indices of the batch, their completions).
    """
    for lo in range(0, len(frames), batch_size):
        idx = list(range(lo, min(lo + batch_size, len(frames))))
        states = [method.new_state(seeds[k]) for k in idx]
        for _ in range(method.passes - 1):  # offline: see every tracklet to its end first
            for t in range(len(frames[lo])):
                method.step(states, [frames[k][t] for k in idx])
            method.next_pass(states)
        for t in range(len(frames[lo])):
            yield t, idx, method.step(states, [frames[k][t] for k in idx])


def evaluate_cars(methods: dict[str, CompletionMethod], cars: list[EvalCar], model: str,
                  draw: int, n_points: int, batch_size: int = 32, seed: int = 0,
                  note: Callable[[str], None] | None = None) -> list[dict]:
    """Every method on every car under one error model and draw: one record per car, frame and
    method (``shape_cd``, ``e2e_cd``, ``centre_m``, ``yaw_deg``, ``rot_deg``), plus the
    ``tracker``, ``true-shape@tracker`` and ``floor`` rows."""
    if model not in ERROR_MODELS:
        raise ValueError(f"unknown error model {model!r}")
    obs = [observe(c.views, c.gt, c.dims, model,
                   np.random.default_rng(_seed(seed, draw, model, c.set, c.name)), n_points,
                   crop=CropSpec()) for c in cars]
    frames = [frames_of(ob, f"{c.set}/{c.name}", k) for k, (c, ob) in enumerate(zip(cars, obs))]
    n_frames = len(obs[0].partial) if obs else 0
    # the truth in the sensor frame (the true surface in the true box, metric: sensor_pose)
    truth = [ob.gt.astype(np.float64) * ob.diag for ob in obs]
    base = [{"set": c.set, "error": model, "draw": draw, "car": c.name} for c in cars]
    recs: list[dict] = []
    for k, (c, ob) in enumerate(zip(cars, obs)):
        for t in range(n_frames):
            r = pose_errors(np.eye(3), np.zeros(3), ob.rot[t].astype(np.float64),
                            ob.trans[t].astype(np.float64), ob.diag)
            recs.append({**base[k], "method": TRACKER, "frame": t + 1, "centre_m": r[0],
                         "yaw_deg": r[1], "rot_deg": r[2]})
            if c.gt2 is not None:
                gt2 = (c.gt2 / ob.scale).astype(np.float32)
                if t == 0:  # two samples of the truth: the same in every frame
                    floor = _cd_batch([gt2], [ob.gt])[0]
                placed = _cd_batch([frames[k][t].to_velo(gt2)], [truth[k]])[0]
                recs.append({**base[k], "method": FLOOR, "frame": t + 1, "shape_cd": floor,
                             "e2e_cd": floor})
                recs.append({**base[k], "method": TRUE_SHAPE, "frame": t + 1,
                             "e2e_cd": placed / ob.diag**2})
    for name, method in methods.items():
        seeds = [_seed(seed, draw, model, name, c.set, c.name) for c in cars]
        for t, idx, comps in run_online(method, frames, seeds, batch_size):
            fr = [frames[k][t] for k in idx]
            shape = _cd_batch([cp.points for cp in comps], [obs[k].gt for k in idx])
            velo = [f.to_velo(cp.to_tracker_frame()) for f, cp in zip(fr, comps)]
            e2e = _cd_batch(velo, [truth[k] for k in idx])
            for j, (k, cp) in enumerate(zip(idx, comps)):
                ob = obs[k]
                r = pose_errors(np.asarray(cp.rotation, np.float64),
                                np.asarray(cp.translation, np.float64),
                                ob.rot[t].astype(np.float64), ob.trans[t].astype(np.float64),
                                ob.diag)
                recs.append({**base[k], "method": name, "frame": t + 1,
                             "shape_cd": float(shape[j]), "e2e_cd": e2e[j] / ob.diag**2,
                             "centre_m": r[0], "yaw_deg": r[1], "rot_deg": r[2]})
        if note:
            note(f"errors: draw {draw + 1}, {model}: {name} on {len(cars)} car(s) done")
    return recs


def _order(names: list[str], methods: list[str]) -> list[str]:
    first = [TRACKER, *methods, TRUE_SHAPE, FLOOR]
    return [n for n in first if n in names] + sorted(n for n in names if n not in first)


def decomposed_tables(records: pd.DataFrame, methods: list[str]) -> dict[str, pd.DataFrame]:
    """One table per metric (:data:`METRICS`): rows (set, error, method), columns the frames
    1..F, then ``mean`` and ``median`` over every car, draw and frame."""
    out = {}
    for metric in METRICS:
        if metric not in records:
            continue
        df = records.dropna(subset=[metric])
        if df.empty:
            continue
        keys = ["set", "error", "method"]
        table = df.groupby([*keys, "frame"])[metric].mean().unstack("frame")
        table.columns = [int(c) for c in table.columns]
        g = df.groupby(keys)[metric]
        table["mean"] = g.mean()
        table["median"] = g.median()
        order = []  # sets, then error models, in the order they were run; methods as registered
        present = set(table.index.droplevel("method"))
        for s in dict.fromkeys(records["set"]):
            for e in dict.fromkeys(records["error"]):
                if (s, e) in present:
                    names = list(table.loc[(s, e)].index)
                    order += [(s, e, m) for m in _order(names, methods)]
        out[metric] = table.loc[order]
    return out


def per_car_table(records: pd.DataFrame, methods: list[str]) -> pd.DataFrame:
    """Mean end-to-end CD per (set, error, car) × method: which cars a method fails on."""
    df = records.dropna(subset=["e2e_cd"])
    t = df.groupby(["set", "error", "car", "method"], sort=False).e2e_cd.mean().unstack("method")
    t = t.sort_index(level=["set", "error"], sort_remaining=False,
                     key=lambda ix: ix.map({k: i for i, k in enumerate(
                         dict.fromkeys([*records["set"], *records["error"]]))}))
    return t[_order(list(t.columns), methods)]
