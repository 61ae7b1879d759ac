"""The products against truth on simulated sequences (``kittishape fuse-eval``).

For each tracklet of finished runs on simulated sequences (``kittishape simulate``, with or
without ``--meshes``), against the car's dense true shape (:mod:`~kittishape.research.fuse_truth`),
all in the tracklet's canonical frame (unit: its median box diagonal):

- **fused shape**: CD ×10⁴ of the fused shape (as written, ``n_points``) to truth, beside its
  frames' outputs (2048 points each: the best one, found with the truth, and their mean), a
  naive fusion (every output pooled, resampled to the same count) and, at equal density, the
  fused shape resampled to 2048 points;
- **mesh**: mesh → truth (points on the mesh to the true car's surface) and truth → mesh (the
  dense true points to the mesh surface), mean distance in cm and the surface CD ×10⁴, beside
  the fused points' (the same distance from them to the true surface; truth to the nearest
  fused point); watertight as :func:`~kittishape.products.mesh.mesh_points` tests it and as
  open3d's ``is_watertight`` (which also rejects self-intersections) does;
- **quality**: Spearman's ρ of the predicted CD with the true CD over every output, the share
  of the worst decile (by true CD) that the lowest-quality decile holds, and ρ per tracklet.

:func:`calibrate` fits the two quality models on one set of runs and the report is made on
another. Leave-one-sequence-out cross-validation picks the features (the fewest within 0.005 of
the best ρ), or, given fit sets of different kinds of car (``fuse-eval --select fit-sets``),
the worst ρ of a model fitted on one kind and scored on another does: a calibration fitted on
one kind collapsed on the other (history.md), and the cars it is used on are of neither.
A two-part calibration (``--select two-part``) takes the tracklet's level from that choice
and each output's offset within its tracklet from a model of the first fit set alone.
:func:`held_out` gives the same figures out of sample on the fit set itself (each sequence
predicted by a calibration fitted without it), which is how a fit set is judged without the
validation meshes.
"""

from __future__ import annotations

import itertools
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kittishape.errors import UserError
from kittishape.formats.atomic import atomic_write_text
from kittishape.neighbours.search import chamfer_np, nn_sq_np
from kittishape.products.fuse import FrameInput, FuseConfig, fuse, uniform_resample
from kittishape.products.inputs import by_tracklet, check_run, load_frames, tracklet_scale
from kittishape.products.mesh import MeshConfig, mesh_points, surface_samples
from kittishape.products.produce import read_fidelity
from kittishape.products.quality import (
    BASE_FEATURES,
    CALIBRATION,
    FRAME_FEATURES,
    TRACKLET_FEATURES,
    Calibration,
    check_features,
    fit,
    frame_features,
    select,
    tracklet_features,
)
from kittishape.research.fuse_truth import DenseTruth

EQUAL = 2048  # the outputs' point count: the equal-density comparison
MIN_MESH_OUTPUTS = 10  # the watertight share counts tracklets with this many outputs


@dataclass
class TrackletResult:
    """One tracklet's figures (CD ×10⁴, tracklet units; distances in cm)."""

    group: str  # run folder and sequence: the cross-validation's unit
    key: str
    mesh_car: bool
    frame_cd: np.ndarray
    x: np.ndarray  # (F, len(FRAME_FEATURES)) quality features
    fused_cd: float
    fused_equal_cd: float
    union_cd: float
    ablations: dict[str, float] = field(default_factory=dict)
    mesh: dict[str, float] = field(default_factory=dict)
    seconds: dict[str, float] = field(default_factory=dict)

    @property
    def outputs(self) -> int:
        return len(self.frame_cd)


def _cd(a: np.ndarray, b: np.ndarray) -> float:
    return 1e4 * chamfer_np(np.asarray(a, np.float64), np.asarray(b, np.float64))


def naive_union(frames: list[FrameInput], n: int, seed: int = 0) -> np.ndarray:
    """Every output pooled and resampled to n points: fusion without any of its steps."""
    return uniform_resample(np.concatenate([f.output for f in frames]), n,
                            np.random.default_rng(seed))


def surface_distances(points: np.ndarray | None, mesh, truth_car, truth_points: np.ndarray,
                      unit_cm: float) -> dict[str, float]:
    """Accuracy (shape → true surface) and completeness (true points → shape) of a mesh
    (``mesh``: vertices, triangles) or of points: mean distance (cm) each way and their
    surface CD ×10⁴ (mean squared distances summed, normalised units)."""
    import open3d as o3d

    def scene_of(v, t):
        s = o3d.t.geometry.RaycastingScene()
        s.add_triangles(np.asarray(v, np.float32), np.asarray(t, np.uint32))
        return s

    def dist(scene, q):
        return scene.compute_distance(o3d.core.Tensor(np.asarray(q, np.float32))).numpy()

    true_scene = scene_of(truth_car[0], truth_car[1])
    if mesh is not None:
        a = dist(true_scene, surface_samples(mesh, len(truth_points)))
        b = dist(scene_of(mesh.vertices, mesh.triangles), truth_points)
    else:
        a = dist(true_scene, points)
        b = np.sqrt(nn_sq_np(truth_points, points))
    a, b = a.astype(np.float64), b.astype(np.float64)
    return {"acc_cm": float(a.mean() * unit_cm), "comp_cm": float(b.mean() * unit_cm),
            "cd": float(1e4 * (np.mean(a * a) + np.mean(b * b)))}


def collect(run_dirs: list[Path], fuse_cfg: FuseConfig = FuseConfig(),
            mesh_cfg: MeshConfig | None = MeshConfig(), ablations: bool = False,
            open3d_watertight: bool = False, progress=None) -> list[TrackletResult]:
    """The figures of every fusable tracklet of the runs' simulated sequences
    (``progress(message)`` once per sequence)."""
    out: list[TrackletResult] = []
    for rd in run_dirs:
        rd = Path(rd)
        seq_dirs = [rd] if (rd / "frames.csv").is_file() else sorted(
            p for p in rd.iterdir() if (p / "frames.csv").is_file()) if rd.is_dir() else []
        if not seq_dirs:
            raise UserError(f"{rd}: no finished kittishape run (no frames.csv)")
        for sd in seq_dirs:
            info = check_run(sd)
            shapes = Path(info.identity["root"]) / info.identity.get("split", "training") \
                / "shapes" / sd.name
            truth = DenseTruth(shapes)
            fid = read_fidelity(sd)
            if progress:
                progress(f"fuse-eval: {rd.name}/{sd.name}")
            for key, rows in by_tracklet(info.rows).items():
                ok = [r for r in rows if r["status"] == "ok"]
                tid = int(rows[0]["track_id"])
                if len(ok) < fuse_cfg.min_outputs or truth.car_id(tid) is None:
                    continue
                out.append(_one(sd, rd, key, ok, truth, tid, fid.get(key, {}), fuse_cfg,
                                mesh_cfg, ablations, open3d_watertight))
    return out


def _one(sd: Path, rd: Path, key: str, ok: list[dict[str, str]], truth: DenseTruth, tid: int,
         fid: dict, fuse_cfg: FuseConfig, mesh_cfg: MeshConfig | None, ablations: bool,
         o3d_wt: bool) -> TrackletResult:
    from dataclasses import replace

    scale = tracklet_scale(ok)
    frames = load_frames(sd, ok, scale)
    t_pts = truth.points(tid).astype(np.float64) / scale
    t0 = time.perf_counter()
    fused = fuse(frames, fuse_cfg)
    secs = {"fuse": time.perf_counter() - t0}
    res = TrackletResult(
        f"{rd.name}/{sd.name}", key, truth.is_mesh(tid),
        np.array([_cd(f.output, t_pts) for f in frames]),
        frame_features(ok, [f.output for f in frames], fid, fused),
        _cd(fused.points, t_pts),
        _cd(uniform_resample(fused.points, EQUAL, np.random.default_rng(1)), t_pts),
        _cd(naive_union(frames, fuse_cfg.n_points), t_pts), seconds=secs)
    if ablations:
        for name, cfg in (("no mirror", replace(fuse_cfg, mirror=False)),
                          ("no crops", replace(fuse_cfg, use_observed=False)),
                          ("no registration", replace(fuse_cfg, register=False)),
                          ("equal weights", replace(fuse_cfg, weight_power=0.0))):
            res.ablations[name] = _cd(fuse(frames, cfg).points, t_pts)
    if mesh_cfg is not None:
        t0 = time.perf_counter()
        m = mesh_points(fused.points, mesh_cfg)
        secs["mesh"] = time.perf_counter() - t0
        car = truth.car(truth.car_id(tid))
        tc = (car.vertices / scale, car.triangles)
        cm = 100.0 * scale
        res.mesh = {"watertight": float(m.watertight), "triangles": float(len(m.triangles)),
                    **{f"mesh_{k}": v for k, v in surface_distances(None, m, tc, t_pts,
                                                                    cm).items()},
                    **{f"points_{k}": v for k, v in surface_distances(
                        fused.points, None, tc, t_pts, cm).items()}}
        if o3d_wt and len(frames) >= MIN_MESH_OUTPUTS:
            import open3d as o3d

            om = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(m.vertices),
                                           o3d.utility.Vector3iVector(m.triangles))
            res.mesh["watertight_open3d"] = float(om.is_watertight())
    return res


# ----------------------------------------------------------------------------- calibration
def _groups(results: list[TrackletResult]) -> np.ndarray:
    return np.concatenate([[r.group] * r.outputs for r in results])


def _spearman(a: np.ndarray, b: np.ndarray) -> float:
    from scipy.stats import spearmanr

    ok = np.isfinite(a) & np.isfinite(b)
    return float(spearmanr(a[ok], b[ok])[0]) if ok.sum() > 2 else math.nan


def _cv_rho(x: np.ndarray, y: np.ndarray, g: np.ndarray, names: tuple[str, ...]) -> float:
    pred = np.full(len(y), np.nan)
    for grp in np.unique(g):
        test = g == grp
        if (~test).sum() < len(names) + 2:
            continue
        m = fit(x[~test], y[~test], names)
        pred[test] = m.predict_log_cd(x[test])
    return _spearman(pred, y)


def _choose(names: tuple[str, ...], score: Callable[[list[int], tuple[str, ...]], float],
            max_k: int) -> tuple[tuple[str, ...], float, list]:
    """The subset of ``names`` (up to ``max_k``) by ``score(columns, names)``: the fewest
    within 0.005 of the best, then the best of those; with the top five."""
    scores = []
    for k in range(1, max_k + 1):
        for c in itertools.combinations(range(len(names)), k):
            sub = tuple(names[i] for i in c)
            scores.append((score(list(c), sub), sub))
    ok = [(s, c) for s, c in scores if math.isfinite(s)]
    best = max(s for s, _ in ok)
    _, neg, chosen = min((len(c), -s, c) for s, c in ok if s >= best - 0.005)
    return chosen, -neg, sorted(ok, reverse=True)[:5]


def _select(x: np.ndarray, y: np.ndarray, g: np.ndarray, names: tuple[str, ...],
            max_k: int = 3) -> tuple[tuple[str, ...], float, list]:
    """The features (subsets of ``names`` up to ``max_k``) by leave-one-group-out ρ
    (:func:`_choose`)."""
    return _choose(names, lambda c, sub: _cv_rho(x[:, c], y, g, sub), max_k)


FRAME_CANDIDATES = BASE_FEATURES + ("trk_log_cross", "trk_log_residual", "trk_log_agreement")


def _across_rho(x: np.ndarray, y: np.ndarray, sets: np.ndarray, names: tuple[str, ...]
                ) -> float:
    """The worst Spearman ρ of a model fitted on one fit set and scored on another, over
    every ordered pair of sets."""
    worst = math.inf
    for a in np.unique(sets):
        m = fit(x[sets == a], y[sets == a], names)
        for b in np.unique(sets):
            if b != a:
                worst = min(worst, _spearman(m.predict_log_cd(x[sets == b]), y[sets == b]))
    return worst


def _select_across(x: np.ndarray, y: np.ndarray, sets: np.ndarray, names: tuple[str, ...],
                   max_k: int = 3) -> tuple[tuple[str, ...], float, list]:
    """As :func:`_select`, the score being :func:`_across_rho`: the features that carry from
    one kind of car to another (each fit set one kind), not the best on one kind."""
    return _choose(names, lambda c, sub: _across_rho(x[:, c], y, sets, sub), max_k)


def calibrate(results: list[TrackletResult], sets: list[int] | None = None,
              within_set: int | None = None, within_features: tuple[str, ...] | None = None
              ) -> tuple[Calibration, dict]:
    """Fit the per-output and the per-tracklet model on ``results`` (see the module docs).

    ``sets``: each result's fit set (one per kind of car, e.g. the procedural and the block
    cars); given (two sets or more), the features are chosen by :func:`_select_across` among
    every feature, else by leave-one-sequence-out ρ among :data:`FRAME_CANDIDATES`.
    ``within_set``: a two-part score (``fuse-eval --select two-part``): the tracklet's level
    as above, and each output's offset from it by the per-output model of fit set
    ``within_set`` alone, on ``within_features`` or, without them, on features chosen leave
    one sequence out.
    """
    if within_set is None:
        return _calibrate(results, sets)
    if sets is None:
        raise UserError("a two-part score needs fit sets")
    own = [r for r, s in zip(results, sets) if s == within_set]
    if len({r.group for r in own}) < 2:
        raise UserError("a two-part score's within-tracklet part needs two sequences of "
                        "its fit set at least")
    # the cheap part first: a bad feature name fails before the across-sets choice runs
    within, winfo = _calibrate(own, features=within_features)
    cal, info = _calibrate(results, sets)
    cal.within = within.frame
    info.update(selection="two-part: the level across fit sets, the offset within a "
                "tracklet on the first fit set",
                within_features=winfo["frame_features"], within_cv_rho=winfo["frame_cv_rho"],
                within_frames=winfo["frames"], within_groups=winfo["groups"])
    return cal, info


def _calibrate(results: list[TrackletResult], sets: list[int] | None = None,
               features: tuple[str, ...] | None = None) -> tuple[Calibration, dict]:
    x = np.concatenate([r.x for r in results])
    y = np.concatenate([r.frame_cd for r in results])
    g = _groups(results)
    across = sets is not None and len(set(sets)) > 1
    if features is not None:
        feats, top = check_features(features), []
        rho = _cv_rho(select(x, FRAME_FEATURES, feats), y, g, feats)
    elif across:
        fs = np.concatenate([[s] * r.outputs for s, r in zip(sets, results)])
        feats, rho, top = _select_across(x, y, fs, FRAME_FEATURES)
    else:
        cand = select(x, FRAME_FEATURES, FRAME_CANDIDATES)
        feats, rho, top = _select(cand, y, g, FRAME_CANDIDATES)
    frame_model = fit(select(x, FRAME_FEATURES, feats), y, feats)
    tx = np.stack([tracklet_features(r.x, frame_model.predict_log_cd(
        select(r.x, FRAME_FEATURES, feats))) for r in results])
    ty = np.array([r.fused_cd for r in results])
    tg = np.array([r.group for r in results])
    if across:
        tfeats, trho, ttop = _select_across(tx, ty, np.asarray(sets), TRACKLET_FEATURES,
                                            max_k=2)
    else:
        tfeats, trho, ttop = _select(tx, ty, tg, TRACKLET_FEATURES, max_k=2)
    tracklet_model = fit(select(tx, TRACKLET_FEATURES, tfeats), ty, tfeats)
    info = {"selection": "across fit sets" if across else "leave one sequence out",
            "frame_features": list(feats), "frame_cv_rho": rho,
            "tracklet_features": list(tfeats), "tracklet_cv_rho": trho,
            "frames": len(y), "tracklets": len(results),
            "groups": sorted(set(g.tolist())),
            "frame_top": [[s, list(c)] for s, c in top],
            "tracklet_top": [[s, list(c)] for s, c in ttop]}
    return Calibration(frame_model, tracklet_model), info


def write_calibration(cal: Calibration, info: dict, path: Path = CALIBRATION) -> Path:
    atomic_write_text(Path(path), json.dumps({**cal.to_dict(), "fitted": info}, indent=1)
                      + "\n")
    return Path(path)


# ---------------------------------------------------------------------------------- report
def predictions(results: list[TrackletResult], cal: Calibration
                ) -> list[tuple[np.ndarray, float]]:
    """Per tracklet: the predicted log CD of its outputs (F,) and its fused shape's predicted
    CD."""
    out = []
    for r in results:
        lp = cal.frame_log_cd(r.x)
        out.append((lp, cal.score_tracklet(r.x, lp)[1]))
    return out


def held_out(fit_results: list[TrackletResult], results: list[TrackletResult],
             sets: list[int] | None = None, within_set: int | None = None,
             within_features: tuple[str, ...] | None = None
             ) -> list[tuple[np.ndarray, float]]:
    """:func:`predictions` of ``results``, each sequence's by the calibration
    (:func:`calibrate`, its feature choice included, ``sets`` and the within part as there)
    fitted on the ``fit_results`` of the other sequences: out of sample for a sequence of the
    fit set, the full fit for any other."""
    out: list = [None] * len(results)
    for grp in sorted({r.group for r in results}):
        keep = [i for i, r in enumerate(fit_results) if r.group != grp]
        rest = [fit_results[i] for i in keep]
        if len({r.group for r in rest}) < 2:
            raise UserError("held-out figures need at least two fit sequences besides the one "
                            "held out")
        cal, _ = calibrate(rest, None if sets is None else [sets[i] for i in keep],
                           within_set, within_features)
        idx = [i for i, r in enumerate(results) if r.group == grp]
        for i, p in zip(idx, predictions([results[i] for i in idx], cal)):
            out[i] = p
    return out


def quality_figures(results: list[TrackletResult], cal: Calibration | None = None,
                    preds: list[tuple[np.ndarray, float]] | None = None) -> dict[str, float]:
    """ρ (predicted vs true CD) over outputs and over tracklets; the share of the worst decile
    (by true CD) in the decile predicted worst (the lowest quality); the median ρ within a
    tracklet. From a calibration, or from ``preds`` (:func:`predictions`, :func:`held_out`)."""
    if preds is None:
        preds = predictions(results, cal)
    y = np.concatenate([r.frame_cd for r in results])
    lp = np.concatenate([p for p, _ in preds])
    worst = y >= np.quantile(y, 0.9)
    flagged = lp >= np.quantile(lp, 0.9)  # quality falls as the predicted CD rises
    within = [_spearman(p, r.frame_cd) for r, (p, _) in zip(results, preds)
              if r.outputs >= MIN_MESH_OUTPUTS]
    return {"outputs": float(len(y)), "rho": _spearman(lp, y),
            "worst_decile_flagged": float((worst & flagged).sum() / max(worst.sum(), 1)),
            "rho_within_tracklet_median": float(np.nanmedian(within)) if within else math.nan,
            "tracklets": float(len(results)),
            "rho_tracklets": _spearman(np.array([t for _, t in preds]),
                                       np.array([r.fused_cd for r in results]))}


def fused_table(results: list[TrackletResult]) -> list[dict]:
    """Rows of the fused-shape table: one per car set present (generated cars, of any
    generator; meshes)."""
    rows = []
    for name, sel in (("generated", [r for r in results if not r.mesh_car]),
                      ("meshes", [r for r in results if r.mesh_car])):
        if not sel:
            continue
        best = np.array([r.frame_cd.min() for r in sel])
        mean = np.array([r.frame_cd.mean() for r in sel])
        fz = np.array([r.fused_cd for r in sel])
        eq = np.array([r.fused_equal_cd for r in sel])
        un = np.array([r.union_cd for r in sel])
        row = {"cars": name, "tracklets": len(sel), "best frame": best.mean(),
               "mean frame": mean.mean(), "naive union": un.mean(), "fused": fz.mean(),
               "fused <= best": float(np.mean(fz <= best)),
               "fused / mean": float(np.mean(fz / mean)),
               "fused@2048": eq.mean(), "@2048 <= best": float(np.mean(eq <= best)),
               "@2048 / mean": float(np.mean(eq / mean))}
        for k in sel[0].ablations:
            row[k] = float(np.mean([r.ablations[k] for r in sel]))
        rows.append(row)
    return rows


def mesh_table(results: list[TrackletResult]) -> list[dict]:
    rows = []
    for name, sel in (("generated", [r for r in results if not r.mesh_car]),
                      ("meshes", [r for r in results if r.mesh_car])):
        sel = [r for r in sel if r.mesh]
        if not sel:
            continue
        big = [r for r in sel if r.outputs >= MIN_MESH_OUTPUTS]
        row = {"cars": name, "tracklets": len(sel), f"with >= {MIN_MESH_OUTPUTS}": len(big),
               "watertight": float(np.mean([r.mesh["watertight"] for r in big]))
               if big else math.nan}
        o3d = [r.mesh["watertight_open3d"] for r in big if "watertight_open3d" in r.mesh]
        if o3d:
            row["open3d is_watertight"] = float(np.mean(o3d))
        for what in ("mesh", "points"):
            for k, label in (("acc_cm", "->truth cm"), ("comp_cm", "truth-> cm"),
                             ("cd", "surface CD")):
                row[f"{what} {label}"] = float(np.mean([r.mesh[f"{what}_{k}"] for r in sel]))
        row["triangles"] = float(np.mean([r.mesh["triangles"] for r in sel]))
        rows.append(row)
    return rows


def format_rows(rows: list[dict], digits: int = 2) -> str:
    """A small fixed-width table (a header and one line per row)."""
    if not rows:
        return "(none)"
    cols = list(rows[0])
    cells = [[c for c in cols]] + [[_cell(r.get(c), digits) for c in cols] for r in rows]
    w = [max(len(row[i]) for row in cells) for i in range(len(cols))]
    return "\n".join("  ".join(v.rjust(w[i]) for i, v in enumerate(row)) for row in cells)


def _cell(v, digits: int) -> str:
    if isinstance(v, float):
        return "" if not math.isfinite(v) else f"{v:.{digits}f}"
    return str(v)
