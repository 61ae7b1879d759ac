"""Real crops with known truth: label boxes perturbed by an error model, completed, refined,
scored against the label (``kittishape evaluate-crops``).

Real tracker output scores a refinement only against the few hundred boxes a tracker made. Here
every labelled Car and Van box of a real sequence (its frames with a scan) is seen through
boxes drawn from an error model, ``draws`` times, and each method completes and refines them as
``complete`` does (tracklets of the label tracks, frame by frame, a state per tracklet). Real
sparsity, occlusion, ground and glass; the truth is the label box.

- ``kitti``: the KITTI-like tracker of :func:`kittishape.sim.tracker.simulate_tracks`, whole
  (centre error growing with range and shrinking with the crop's points plus a per-track bias,
  1.5° heading noise, 3% size error per track, 180° flips of far sparse boxes, dropped frames,
  tracks split around a gap), fed each label box's real point count; each box is then cut out
  of the scan as the pipeline cuts a tracker's box (:func:`kittishape.frames.crop_boxes`).
- ``paper``: the paper's disturbance of the normalised input (rotation uniform in ±20° about
  each axis, translation uniform in ±0.1 diagonal per axis, per frame) applied to the crop of
  the label box; the "perturbed box" is the disturbed frame the method sees.

Errors (rectified camera frame, as ``evaluate-boxes``): centre (geometric, each box's own
height), yaw modulo 180°, the full rotation angle (the smaller of the rotation to the label box
and to it turned by a half turn: a flip is one box), per crop-points bin.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from kittishape.formats.kitti import TrackRow
from kittishape.geometry.alignment import alignment_box
from kittishape.geometry.boxes import box_to_rect_pose, rect_pose_to_box
from kittishape.geometry.rotations import rotation_angle
from kittishape.research.eval_boxes import (
    LABEL_TYPES,
    NO_GATE,
    POINT_BINS,
    bin_of,
    yaw_error_deg,
)
from kittishape.sim.pose_error import draw_disturbance
from kittishape.sim.tracker import TrackerNoise, simulate_tracks
from kittishape.tracking.extent import ExtentConfig, TrackletLengths, grown_box, measure_frames
from kittishape.tracking.frames import CropConfig, NormalisedFrame

MODELS = ("kitti", "paper")
PERTURBED = "perturbed box"


def _seed(*parts: object) -> int:
    return zlib.crc32("/".join(str(p) for p in parts).encode())


@dataclass
class Case:
    """One tracklet of the protocol: the boxes a method sees, and the label box of each frame.

    Attributes:
        key: ``model/draw/tracklet`` (unique in a sequence).
        rows: the boxes in frame order (perturbed for ``kitti``; the labels for ``paper``).
        truth: frame → the label row.
    """

    key: str
    model: str
    draw: int
    gt_id: int
    rows: list[TrackRow]
    truth: dict[int, TrackRow]


def kitti_perturbations(labels: list[TrackRow], n_points: dict[tuple[int, int], int], seed: int,
                        noise: TrackerNoise = TrackerNoise()
                        ) -> list[tuple[int, list[TrackRow]]]:
    """Tracker boxes of the KITTI-like error model for one draw: (label track id, its
    tracklet's rows in frame order) per tracker tracklet (a split track is two).

    Args:
        labels: the label rows (camera frame). n_points: points in each label box's crop,
            keyed (track id, frame) (the model's centre noise and flips read them).
    """
    from kittishape.tracking.tracklets import build_tracklets

    rows, id_map = simulate_tracks(labels, n_points, seed, noise)
    return [(id_map[t.track_id], t.rows)
            for t in build_tracklets(rows, tuple(sorted({r.type for r in labels})), None)]


def disturb(nf: NormalisedFrame, rng: np.random.Generator) -> NormalisedFrame:
    """The frame as the paper's protocol shows it: points ``q = R p + t`` (one draw of
    :func:`kittishape.sim.pose_error.draw_disturbance`), the box frame moved so that
    ``to_velo`` still places them where they were."""
    r, t = draw_disturbance(rng, 1)
    r, t = r[0], t[0]
    m = np.eye(4)  # disturbed frame (metric) → box frame: p·s = Rᵀ(q·s) − Rᵀ t s
    m[:3, :3] = r.T
    m[:3, 3] = -nf.scale * (r.T @ t)

    def move(p: np.ndarray) -> np.ndarray:
        return (p.astype(np.float64) @ r.T + t).astype(np.float32)

    return NormalisedFrame(nf.tracklet, nf.row, move(nf.points), move(nf.observed),
                           nf.obj_to_velo @ m, nf.scale)


def box_errors(pose_rect: np.ndarray, truth: TrackRow) -> dict[str, float]:
    """Errors of a box given by its (4, 4) pose in the rectified camera frame (geometric
    centre) against a label row: centre, bev (m), yaw modulo 180°, full rotation (°, flip
    allowed), flip."""
    t = box_to_rect_pose(truth.h, truth.w, truth.l, truth.x, truth.y, truth.z, truth.ry)
    d = pose_rect[:3, 3] - t[:3, 3]
    _, _, _, ry = rect_pose_to_box(pose_rect)
    yaw, flip = yaw_error_deg(np.array([ry]), np.array([truth.ry]))
    rel = pose_rect[:3, :3].T @ t[:3, :3]
    half = np.diag([-1.0, -1.0, 1.0])  # a half turn about the box's own vertical
    rot = min(float(rotation_angle(rel)), float(rotation_angle(rel @ half)))
    return {"centre_m": float(np.linalg.norm(d)), "bev_m": float(math.hypot(d[0], d[2])),
            "yaw_deg": float(yaw[0]), "rot_deg": math.degrees(rot), "flip": bool(flip[0])}


def _cases(labels: list[TrackRow], n_points: dict[tuple[int, int], int], models: tuple[str, ...],
           draws: int, seed: int, seq: int) -> list[Case]:
    from kittishape.tracking.tracklets import build_tracklets

    truth = {(r.track_id, r.frame): r for r in labels}
    cases: list[Case] = []
    for d in range(draws):
        if "kitti" in models:
            for k, (gid, rows) in enumerate(kitti_perturbations(
                    labels, n_points, _seed(seed, seq, "kitti", d))):
                cases.append(Case(f"kitti/{d}/{k}", "kitti", d, gid, rows,
                                  {r.frame: truth[(gid, r.frame)] for r in rows}))
        if "paper" in models:
            for t in build_tracklets(labels, LABEL_TYPES, None):
                cases.append(Case(f"paper/{d}/{t.key}", "paper", d, t.track_id, t.rows,
                                  {r.frame: r for r in t.rows}))
    return cases


def run_protocol(root: Path, seqs: list[int], specs: list[str], draws: int = 20,
                 models: tuple[str, ...] = MODELS, seed: int = 0, batch_size: int = 64,
                 note: Callable[[str], None] | None = None, quiet: bool = True,
                 extent: ExtentConfig | None = ExtentConfig()) -> pd.DataFrame:
    """Every method spec (``NAME[:VARIANT…]``) on every case of every sequence: one record
    per box and source (``perturbed box``, each spec, and a gated spec's network box before
    its gate, ``SPEC (no gate)``: the gate does not change what the network computes, so one
    run scores both). ``extent``: the refined boxes of the ``kitti`` cases grow to the scan's
    points as ``complete``'s do (:mod:`kittishape.tracking.extent`); the ``paper`` cases
    disturb the crop, not the box, so their box has nothing to grow to."""
    from kittishape import progress
    from kittishape.datasets.kitti_tracking import KittiTrackingSequence
    from kittishape.research.evaluate import eval_method
    from kittishape.tracking.frames import crop_boxes, normalise_crop

    methods = {s: eval_method(s) for s in specs}
    n_in = next((m.input_points for m in methods.values() if m.input_points), None)
    crop = CropConfig(n_points=n_in or CropConfig().n_points)
    recs: list[dict] = []
    for seq in seqs:
        sq = KittiTrackingSequence(Path(root), "training", seq)
        scans = set(sq.scan_frames)
        labels = [r for r in sq.tracks("gt") if r.type in LABEL_TYPES and r.frame in scans]
        counts: dict[tuple[int, int], int] = {}
        by_label: dict[int, list[TrackRow]] = {}
        for r in labels:
            by_label.setdefault(r.frame, []).append(r)
        for f, rows in by_label.items():
            for r, (obj, _, _) in zip(rows, crop_boxes(sq.scan(f), rows, sq.calib, crop)):
                counts[(r.track_id, f)] = len(obj)
        cases = _cases(labels, counts, models, draws, seed, seq)
        by_frame: dict[int, list[tuple[Case, TrackRow]]] = {}
        for c in cases:
            for r in c.rows:
                by_frame.setdefault(r.frame, []).append((c, r))
        frames = sorted(by_frame)
        if note:
            note(f"{seq:04d}: {len(labels)} label boxes, {len(cases)} tracklets over "
                 f"{draws} draw(s) of {', '.join(models)}")
        first = True
        for spec, method in methods.items():
            states = {c.key: method.new_state(_seed(seed, seq, spec, c.key)) for c in cases}
            lengths: dict[str, TrackletLengths] = {}
            causal = method.passes == 1
            for p in range(method.passes):
                last = p == method.passes - 1
                label = f"{seq:04d} {spec}" + (f" (pass {p + 1})" if method.passes > 1 else "")
                with progress.bar(frames, label=label, quiet=quiet) as bar:
                    for frame in bar:
                        ready = _frames(sq, frame, by_frame[frame], crop, seed, seq,
                                        crop_boxes, normalise_crop, extent, lengths, causal)
                        for i in range(0, len(ready), batch_size):
                            chunk = ready[i:i + batch_size]
                            comps = method.step([states[c.key] for c, _ in chunk],
                                                [nf for _, nf in chunk])
                            if not last:
                                continue
                            for (c, nf), comp in zip(chunk, comps):
                                base = {"seq": f"{seq:04d}", "model": c.model, "draw": c.draw,
                                        "tracklet": c.key, "frame": frame, "gt_id": c.gt_id,
                                        "type": c.truth[frame].type,
                                        "n_points": nf.n_observed,
                                        "range_m": math.hypot(c.truth[frame].x,
                                                              c.truth[frame].z)}
                                if first:
                                    recs.append({**base, "source": PERTURBED,
                                                 **_score(sq, nf, np.eye(3), np.zeros(3),
                                                          c.truth[frame])})
                                recs.append({**base, "source": spec, "decision": comp.decision,
                                             **_score(sq, nf, comp.rotation, comp.translation,
                                                      c.truth[frame], extent)})
                                if comp.network_pose is not None:  # the same network, ungated
                                    recs.append({**base, "source": spec + NO_GATE,
                                                 **_score(sq, nf, *comp.network_pose,
                                                          c.truth[frame], extent)})
                if not last:
                    method.next_pass(list(states.values()))
            first = False
            if note:
                note(f"{seq:04d}: {spec} done")
    return pd.DataFrame(recs)


def _frames(sq, frame: int, items: list[tuple[Case, TrackRow]], crop: CropConfig, seed: int,
            seq: int, crop_boxes, normalise_crop, extent: ExtentConfig | None = None,
            lengths: dict[str, TrackletLengths] | None = None, causal: bool = True
            ) -> list[tuple[Case, NormalisedFrame]]:
    """One frame's boxes cut out of its scan (the paper's cases disturbed), those with
    enough points; with ``extent``, the ``kitti`` cases' spans measured and their tracklets'
    lengths (``lengths``, by case) kept up to date, as the pipeline does."""
    scan = sq.scan(frame)
    crops = crop_boxes(scan, [r for _, r in items], sq.calib, crop)
    nfs = [normalise_crop(cr, r, crop, c.key, np.random.default_rng(
        _seed(seed, seq, c.key, frame))) for (c, r), cr in zip(items, crops)]
    if extent is not None and lengths is not None:
        measure_frames(scan, [nf for (c, _), nf in zip(items, nfs) if c.model == "kitti"],
                       sq.calib, extent, lengths, causal)
    out = []
    for (c, _), nf in zip(items, nfs):
        if not len(nf.points):
            continue
        if c.model == "paper":
            nf = disturb(nf, np.random.default_rng(_seed(seed, seq, "disturb", c.key, frame)))
        out.append((c, nf))
    return out


def _score(sq, nf: NormalisedFrame, rot: np.ndarray, trans: np.ndarray, truth: TrackRow,
           extent: ExtentConfig | None = None) -> dict[str, float]:
    box, _ = grown_box(alignment_box(rot, trans, nf.scale), nf.span, nf.row, nf.n_observed,
                       nf.length, extent)
    return box_errors(sq.calib.velo_to_rect @ nf.obj_to_velo @ box, truth)


def _error_table(df: pd.DataFrame, keys: list[str], stats: tuple[str, ...],
                 ratios: tuple[str, ...]) -> pd.DataFrame:
    """Per ``keys`` (the last one ``source``): boxes, the ``stats`` of the centre, yaw and
    rotation errors, and each of ``ratios``' mean over the perturbed box's (``*_ratio``), with
    ``pooled`` sequences where there are several."""
    if df.seq.nunique() > 1:
        df = pd.concat([df, df.assign(seq="pooled")])
    g = df.groupby(keys, sort=False)
    t = g[["centre_m", "yaw_deg", "rot_deg"]].agg(list(stats))
    t.columns = [f"{a}_{b}" for a, b in t.columns]
    t.insert(0, "boxes", g.size())
    t = t.reset_index()
    base = t[t.source == PERTURBED].set_index(keys[:-1])
    at = pd.MultiIndex.from_frame(t[keys[:-1]])
    for m in ratios:
        t[f"{m}_ratio"] = t[f"{m}_mean"].to_numpy() / base[f"{m}_mean"].reindex(at).to_numpy()
    return t


def protocol_tables(records: pd.DataFrame) -> pd.DataFrame:
    """Per sequence (and ``pooled``), model, crop-points bin (and ``all``) and source: boxes,
    mean and median centre, yaw and rotation errors, and each mean over the perturbed box's
    (``*_ratio``)."""
    df = records.copy()
    df["bin"] = bin_of(df.n_points, POINT_BINS)
    df = pd.concat([df, df.assign(bin="all")])
    t = _error_table(df, ["seq", "model", "bin", "source"], ("mean", "median"),
                     ("centre_m", "yaw_deg", "rot_deg"))
    bins = {b[-1]: i for i, b in enumerate(POINT_BINS)} | {"all": len(POINT_BINS)}
    seqs = {s: i for i, s in enumerate([*sorted(records.seq.unique()), "pooled"])}
    src = {s: i for i, s in enumerate(dict.fromkeys(records.source))}
    t = t.sort_values(["seq", "model", "bin", "source"], key=lambda c: c.map(
        {"seq": seqs, "bin": bins, "source": src}.get(c.name, {m: i for i, m in
                                                                enumerate(MODELS)})))
    return t.reset_index(drop=True)


def class_tables(records: pd.DataFrame) -> pd.DataFrame:
    """Per sequence (and ``pooled``), model, label class (Car, Van) and source: boxes, mean
    centre, yaw and rotation errors, and the centre's mean over the perturbed box's: where the
    error is a kind of vehicle, not a crop size (0000's van, docs/history.md)."""
    return _error_table(records, ["seq", "model", "type", "source"], ("mean",), ("centre_m",))


def markdown_classes(table: pd.DataFrame) -> str:
    """:func:`class_tables` as one markdown table."""
    lines = ["**By label class**", "",
             "| sequence | error | class | source | boxes | centre m (× perturbed) | yaw ° | "
             "rotation ° |", "|---|---|---|---|---|---|---|---|"]
    lines += [f"| {r.seq} | {r.model} | {r.type} | {r.source} | {r.boxes} | "
              f"{r.centre_m_mean:.3f} ({r.centre_m_ratio:.2f}) | {r.yaw_deg_mean:.2f} | "
              f"{r.rot_deg_mean:.2f} |" for r in table.itertuples(index=False)]
    return "\n".join([*lines, ""])


def markdown_protocol(table: pd.DataFrame) -> str:
    """The protocol's tables as markdown, one per sequence and model."""
    lines = []
    for (seq, model), t in table.groupby(["seq", "model"], sort=False):
        lines += [f"**{seq}, {model} error**", "",
                  "| crop points | source | boxes | centre m (mean / median; × perturbed) | "
                  "yaw ° (mean / median; ×) | rotation ° (mean / median; ×) |",
                  "|---|---|---|---|---|---|"]
        for r in t.itertuples(index=False):
            lines.append(
                f"| {r.bin} | {r.source} | {r.boxes} | {r.centre_m_mean:.3f} / "
                f"{r.centre_m_median:.3f}; {r.centre_m_ratio:.2f} | {r.yaw_deg_mean:.2f} / "
                f"{r.yaw_deg_median:.2f}; {r.yaw_deg_ratio:.2f} | {r.rot_deg_mean:.2f} / "
                f"{r.rot_deg_median:.2f}; {r.rot_deg_ratio:.2f} |")
        lines.append("")
    return "\n".join(lines)



OUTPUTS = ("crops_records.csv", "crops_tables.csv", "crops_classes.csv", "crops_tables.md")


def label_sequences(root: Path, split: str = "training") -> list[int]:
    """Sequences under ``root/split`` with scans and a ``label_02`` file."""
    base = Path(root) / split
    return [int(d.name) for d in sorted((base / "velodyne").glob("[0-9][0-9][0-9][0-9]"))
            if d.is_dir() and any(d.glob("*.bin"))
            and (base / "label_02" / f"{d.name}.txt").is_file()]


def evaluate_crops(root: Path, out: Path, seqs: list[int] | None, specs: tuple[str, ...],
                   draws: int = 20, models: tuple[str, ...] = MODELS, seed: int = 0,
                   batch_size: int = 64, overwrite: bool = False, quiet: bool = False,
                   note: Callable[[str], None] | None = None,
                   extent: ExtentConfig | None = ExtentConfig()) -> dict:
    """The whole of ``evaluate-crops``: run the protocol, write :data:`OUTPUTS` into ``out``;
    returns ``records``, ``tables`` and ``markdown``."""
    from kittishape.errors import UserError
    from kittishape.formats.atomic import atomic_write_text

    out = Path(out)
    found = [n for n in OUTPUTS if (out / n).exists()]
    if found and not overwrite:
        raise UserError(f"{out / found[0]} exists: pass --overwrite or choose another --out")
    avail = label_sequences(root)
    seqs = avail if seqs is None else seqs
    missing = [s for s in seqs if s not in avail]
    if missing or not seqs:
        raise UserError(f"sequence {missing[0]:04d} has no scans or label_02 file under {root}"
                        if missing else f"no sequence under {root} has scans and label_02")
    records = run_protocol(root, seqs, list(specs), draws, tuple(models), seed, batch_size,
                           note, quiet, extent)
    tables, classes = protocol_tables(records), class_tables(records)
    md = markdown_protocol(tables) + "\n" + markdown_classes(classes)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "crops_records.csv", records.to_csv(index=False,
                                                                float_format="%.6g"))
    atomic_write_text(out / "crops_tables.csv", tables.to_csv(index=False, float_format="%.6g"))
    atomic_write_text(out / "crops_classes.csv", classes.to_csv(index=False,
                                                                float_format="%.6g"))
    atomic_write_text(out / "crops_tables.md", md)
    return {"records": records, "tables": tables, "classes": classes, "markdown": md}
