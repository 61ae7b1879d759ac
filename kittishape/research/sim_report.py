"""The simulator against real KITTI, box by box: the measurements of ``kittishape sim-report``.

Sources, each a table with one row per Car box (``box_rows``):

- ``real``: a KITTI tracking sequence's scans and ``label_02`` boxes;
- ``twin``: the same labelled frames replayed in the simulator (:mod:`kittishape.sim.twin`):
  the same boxes and sensor poses, so what differs is the sensor model and the cars' shapes;
- ``scene``: a simulated sequence (the embedded one, ``kittishape simulate``): what the scene
  generator makes of distances, headings and parked rows as well;
- ``partials``: the training data's lidar views (``make-data``), measured in the true box with
  the road and neighbours' returns that a crop lets in.

Measured per box (no margin unless said): points; which faces are in view (from where the sensor
is seen from the car); the window band (0.62–0.92 of the box height: glass, pillars) against the
body band (0.15–0.6); ground (within 0.1 m of the box, below 0.1 m above its bottom: what the
crop's ground cut drops) and clutter (within 0.1 m of the box, outside it, above that: what the
crop's margin lets in); the label's occlusion flag, and the share of the car left visible by the
other objects (the twin's geometry, for real and simulated labels alike).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd

from kittishape.formats.kitti import Calib, TrackRow
from kittishape.geometry.boxes import object_to_velo, transform
from kittishape.sim.lidar import LidarModel
from kittishape.sim.twin import replay_scene, sensor_bearing

BINS = (0, 10, 20, 30, 40, 50, 60, 80)
MARGIN = 0.1  # the crop's margin and ground cut (kittishape.tracking.frames.CropConfig)
WINDOW_BAND = (0.62, 0.92)
BODY_BAND = (0.15, 0.60)
TARGET_BAND = 0.30  # simulated median within ±30% of real
MIN_BOXES = 20  # bins the target counts


def faces_in_view(bearing: float) -> str:
    """``end`` (front or back square on), ``corner`` (an end and a side) or ``side``."""
    a = abs(bearing)
    a = min(a, 180.0 - a)  # 0: looking at an end, 90: at the side
    return "end" if a < 25.0 else ("side" if a > 65.0 else "corner")


def read_label_flags(path: Path) -> dict[tuple[int, int], tuple[float, int]]:
    """``(frame, track id) → (truncated, occluded)`` of a ``label_02`` file's rows (columns the
    project's readers drop)."""
    out = {}
    for line in Path(path).read_text(encoding="utf-8").splitlines():
        p = line.split()
        if len(p) >= 17 and p[2] != "DontCare":
            out[(int(p[0]), int(p[1]))] = (float(p[3]), int(p[4]))
    return out


def measure_box(points: np.ndarray, row: TrackRow, calib: Calib) -> dict:
    """The measurements of one box in a scan ((N, 3) velodyne points)."""
    o2v = object_to_velo(row, calib)
    half = np.array([row.l, row.w, row.h]) / 2
    near = points[np.sum((points[:, :2] - o2v[:2, 3]) ** 2, axis=1)
                  <= (np.linalg.norm(half) + MARGIN) ** 2]
    obj = transform(near.astype(np.float64), np.linalg.inv(o2v))
    inside = np.all(np.abs(obj) <= half, axis=1)
    in_margin = np.all(np.abs(obj) <= half + MARGIN, axis=1)
    low = obj[:, 2] < -half[2] + MARGIN
    z = (obj[inside, 2] + half[2]) / row.h
    bearing = sensor_bearing(row, calib)
    return {"distance": math.hypot(row.x, row.z), "points": int(inside.sum()),
            "bearing": bearing, "faces": faces_in_view(bearing),
            "window": int(((z >= WINDOW_BAND[0]) & (z < WINDOW_BAND[1])).sum()),
            "body": int(((z >= BODY_BAND[0]) & (z < BODY_BAND[1])).sum()),
            "ground": int((in_margin & low).sum()),
            "clutter": int((in_margin & ~inside & ~low).sum())}


def _frames(rows: list[TrackRow]) -> dict[int, list[TrackRow]]:
    out: dict[int, list[TrackRow]] = {}
    for r in rows:
        out.setdefault(r.frame, []).append(r)
    return out


def front_cut(scan: np.ndarray) -> float | None:
    """x below which a scan holds no points when it keeps the front part only (0000 in
    ../shared: x > −3 m), else None."""
    x_min = float(scan[:, 0].min())
    return x_min if x_min > -10.0 else None


def visible_shares(rows: list[TrackRow], calib: Calib, seq: int, lidar: LidarModel
                   ) -> dict[int, float]:
    """Track id → the share of each Car's simulated hits that the frame's other labelled
    objects leave (1: nothing in front of it), from the twin's geometry."""
    rs, placed = replay_scene(rows, calib, seq, lidar)
    out = {}
    for oid, r in placed.items():
        if r.type != "Car":
            continue
        o2v = object_to_velo(r, calib)
        c = o2v[:3, 3]
        b = math.atan2(c[1], c[0])
        half = math.atan2(math.sqrt(r.l**2 + r.w**2) / 2 + 0.3,
                          max(math.hypot(c[0], c[1]) - r.l / 2, 0.5))
        rays = lidar.rays((b - half, b + half))
        h = rs.hits(rays, lidar)
        seen = ((h["oid"] == oid) & np.isfinite(h["t"])) | (
            (h["glass_oid"] == oid) & np.isfinite(h["glass_t"]))
        alone, _ = replay_scene([r], calib, seq, lidar)
        ha = alone.hits(rays, lidar)
        own = ((ha["oid"] == 0) & np.isfinite(ha["t"])) | (
            (ha["glass_oid"] == 0) & np.isfinite(ha["glass_t"]))
        out[r.track_id] = float(seen.sum()) / max(int(own.sum()), 1)
    return out


def sequence_boxes(root: Path, seq: int, source: str, frames: int | None = None,
                   lidar: LidarModel | None = None, seed: int = 0, visibility: bool = True,
                   draws: int = 1, progress=None) -> pd.DataFrame:
    """One row per Car box of a labelled sequence with scans (``source`` ``real``: its own
    scans, ``twin``: the frames replayed with ``lidar``, ``draws`` times with the paint and
    the ground under each car redrawn; ``scene``: a simulated sequence)."""
    from kittishape.datasets.kitti_tracking import KittiTrackingSequence
    from kittishape.sim.twin import replay_scan

    s = KittiTrackingSequence(root, "training", seq)
    have = set(s.scan_frames[:frames] if frames else s.scan_frames)
    flags = read_label_flags(s.label_path)
    by_frame = _frames([r for r in s.tracks("gt") if r.frame in have])
    lidar = lidar or LidarModel()
    out = []
    for f in sorted(by_frame):
        rows = by_frame[f]
        cars = [r for r in rows if r.type == "Car"]
        if not cars:
            continue
        real = s.scan(f)[:, :3]
        vis = visible_shares(rows, s.calib, seq, lidar) if visibility else {}
        for k in range(draws if source == "twin" else 1):
            scan = real
            if source == "twin":
                scan = replay_scan(rows, s.calib, seq, lidar,
                                   np.random.default_rng([seed, seq, f, k]),
                                   x_min=front_cut(real), draw=seed * 1000 + k)[:, :3]
            for r in cars:
                trunc, occ = flags.get((r.frame, r.track_id), (math.nan, -1))
                out.append({"source": source, "seq": seq, "frame": f, "track": r.track_id,
                            "draw": k, **measure_box(scan, r, s.calib), "occluded": occ,
                            "truncated": trunc, "visible": vis.get(r.track_id, math.nan)})
        if progress:
            progress(f)
    return pd.DataFrame(out)


def partial_boxes(n_cars: int, seed: int = 0, lidar: LidarModel | None = None) -> pd.DataFrame:
    """One row per lidar view of ``n_cars`` training cars (make-data's generator), measured in
    the true box with the context a crop would see."""
    from kittishape.sim.partials import lidar_trajectory
    from kittishape.sim.shapes import generate_car

    lidar = lidar or LidarModel()
    out = []
    for i in range(n_cars):
        car = generate_car(9_000_000 + seed * 100_000 + i)
        rng = np.random.default_rng([seed, i])
        l, w, h = car.dims
        diag = math.sqrt(l * l + w * w + h * h)
        row = TrackRow(0, i, "Car", h, w, l, 0.0, h / 2, 0.0, -math.pi / 2)
        for v in lidar_trajectory(car, rng, lidar=lidar):
            pts = np.concatenate([v.points, v.context]).astype(np.float64) * diag
            m = _identity_calib()
            rec = measure_box(pts, row, m)
            rec.update(distance=v.distance, bearing=v.bearing, faces=faces_in_view(v.bearing))
            out.append({"source": "partials", "seq": -1, "frame": 0, "track": i, **rec,
                        "occluded": -1, "truncated": math.nan, "visible": v.visible})
    return pd.DataFrame(out)


def _identity_calib() -> Calib:
    # object frame = velodyne frame for a row at the rect origin with ry = −π/2 under this calib
    tr = np.eye(4)
    tr[:3, :3] = [[0, -1, 0], [0, 0, -1], [1, 0, 0]]
    return Calib(P2=np.zeros((3, 4)), R_rect=np.eye(4), Tr_velo_cam=tr)


# ------------------------------------------------------------------------------------- tables
def _bin(d: pd.Series) -> pd.Series:
    return pd.cut(d, list(BINS))


def points_by_distance(boxes: pd.DataFrame, groups: dict[str, pd.Series]) -> pd.DataFrame:
    """Median points per box and box count per 10 m bin, one column pair per group."""
    cols = {}
    for name, mask in groups.items():
        t = boxes[mask]
        g = t.groupby(_bin(t.distance), observed=False).points
        cols[(name, "median")] = g.median()
        cols[(name, "boxes")] = g.size()
    return pd.DataFrame(cols)


def target_table(boxes: pd.DataFrame, real: pd.Series, sim: pd.Series) -> pd.DataFrame:
    """Per bin: real and simulated medians, their ratio, and whether it is within the target
    (bins with ≥ MIN_BOXES real boxes)."""
    r = boxes[real].groupby(_bin(boxes[real].distance), observed=False).points
    s = boxes[sim].groupby(_bin(boxes[sim].distance), observed=False).points
    t = pd.DataFrame({"real_boxes": r.size(), "real_median": r.median(),
                      "sim_boxes": s.size(), "sim_median": s.median()})
    t["ratio"] = t.sim_median / t.real_median
    counted = t.real_boxes >= MIN_BOXES
    t["target"] = np.where(~counted, "-", np.where((t.ratio - 1).abs() <= TARGET_BAND, "met",
                                                   "missed"))
    return t


def by_faces(boxes: pd.DataFrame, groups: dict[str, pd.Series], lo: float = 10.0,
             hi: float = 30.0) -> pd.DataFrame:
    """Median points per box by the faces in view, boxes at lo–hi m."""
    cols = {}
    for name, mask in groups.items():
        t = boxes[mask & boxes.distance.between(lo, hi)]
        g = t.groupby("faces").points
        cols[(name, "median")] = g.median()
        cols[(name, "boxes")] = g.size()
    return pd.DataFrame(cols).reindex(["end", "corner", "side"])


def shares_by_distance(boxes: pd.DataFrame, groups: dict[str, pd.Series]) -> pd.DataFrame:
    """Per bin: the window band's share of window + body points (pooled), median ground and
    clutter points per box, and the median visible share."""
    cols = {}
    for name, mask in groups.items():
        t = boxes[mask]
        g = t.groupby(_bin(t.distance), observed=False)
        win = g.window.sum() / (g.window.sum() + g.body.sum()).replace(0, np.nan)
        cols[(name, "window")] = win
        cols[(name, "ground")] = g.ground.median()
        cols[(name, "clutter")] = g.clutter.median()
        cols[(name, "visible")] = g.visible.median()
    return pd.DataFrame(cols)


def occlusion_table(boxes: pd.DataFrame, real: pd.Series) -> pd.DataFrame:
    """Real boxes by their label's occlusion flag: how many, at what distance, and the visible
    share the twin's geometry gives them (the flags are a person's estimate; the share is
    what the simulator measures for the same boxes)."""
    t = boxes[real]
    g = t.groupby("occluded")
    return pd.DataFrame({"boxes": g.size(), "distance_median": g.distance.median(),
                         "points_median": g.points.median(), "visible_median": g.visible.median(),
                         "visible_q25": g.visible.quantile(0.25),
                         "visible_q75": g.visible.quantile(0.75)})


# visible share ↔ KITTI's occlusion flag, from the twin of 0000 + 0012 (flag 0: median 1.0,
# q25 1.0; flag 1: median 0.96, q25 0.87; flag 2: median 0.53, q75 0.60)
FLAG_VISIBLE = (0.97, 0.70)


def visible_classes(boxes: pd.DataFrame, groups: dict[str, pd.Series]) -> pd.DataFrame:
    """Share of boxes at 10–50 m per visible-share class, the classes matched to KITTI's
    occlusion flags 0 / 1 / 2 (:data:`FLAG_VISIBLE`; compare the label statistics)."""
    hi, lo = FLAG_VISIBLE
    cols = {}
    for name, mask in groups.items():
        v = boxes[mask & boxes.distance.between(10, 50)].visible.dropna()
        cols[name] = {"boxes": len(v), f"~flag 0 (>= {hi})": (v >= hi).mean(),
                      f"~flag 1 ({lo} - {hi})": ((v >= lo) & (v < hi)).mean(),
                      f"~flag 2 (< {lo})": (v < lo).mean()}
    return pd.DataFrame(cols)


def label_statistics(label_dir: Path) -> pd.DataFrame:
    """KITTI Car labels of a label_02 folder (no scans needed) per 10 m bin: rows, occlusion
    flag shares, truncated share."""
    rows = []
    for f in sorted(Path(label_dir).glob("*.txt")):
        for line in f.read_text(encoding="utf-8").splitlines():
            p = line.split()
            if len(p) >= 17 and p[2] == "Car":
                rows.append((math.hypot(float(p[13]), float(p[15])), int(p[4]), float(p[3])))
    t = pd.DataFrame(rows, columns=["distance", "occluded", "truncated"])
    g = t.groupby(_bin(t.distance), observed=False)
    out = pd.DataFrame({"rows": g.size()})
    for k in range(3):
        out[f"occluded {k}"] = g.occluded.apply(lambda s, k=k: (s == k).mean())
    out["truncated"] = g.truncated.apply(lambda s: (s > 0).mean())
    return out


# ------------------------------------------------------------------------------ tracker errors
def tracker_errors(gt: list[TrackRow], trk: list[TrackRow], min_score: float = 3.24
                   ) -> pd.DataFrame:
    """One row per confident tracker box matched to a label Car of its frame (≤ 2 m): centre
    error (m), yaw error (°, 180° flips folded and counted), relative l / w / h errors."""
    by_frame = _frames([r for r in gt if r.type == "Car"])
    scores: dict[int, list[float]] = {}
    for r in trk:
        scores.setdefault(r.track_id, []).append(r.score)
    keep = {k for k, v in scores.items() if np.mean(v) >= min_score}
    out = []
    for r in trk:
        cands = by_frame.get(r.frame, [])
        if r.track_id not in keep or not cands:
            continue
        g = min(cands, key=lambda g: math.hypot(g.x - r.x, g.z - r.z))
        yc_r, yc_g = r.y - r.h / 2, g.y - g.h / 2  # geometric centres
        d = math.sqrt((g.x - r.x) ** 2 + (yc_g - yc_r) ** 2 + (g.z - r.z) ** 2)
        if d > 2.0:
            continue
        dh = (r.ry - g.ry + math.pi) % (2 * math.pi) - math.pi
        flip = abs(dh) > math.pi / 2
        if flip:
            dh = (dh + math.pi) % (2 * math.pi) - math.pi
        out.append({"distance": math.hypot(g.x, g.z), "centre": d, "yaw": abs(math.degrees(dh)),
                    "flip": flip, "l": r.l / g.l - 1, "w": r.w / g.w - 1, "h": r.h / g.h - 1})
    return pd.DataFrame(out, columns=["distance", "centre", "yaw", "flip", "l", "w", "h"])


def tracker_summary(errs: dict[str, pd.DataFrame]) -> pd.DataFrame:
    """Mean / median of each error per source."""
    rows = {}
    for name, e in errs.items():
        rows[name] = {"boxes": len(e), "centre mean": e.centre.mean(),
                      "centre median": e.centre.median(), "yaw mean": e.yaw.mean(),
                      "yaw median": e.yaw.median(), "flips": int(e.flip.sum()),
                      "|l| mean": e.l.abs().mean(), "|w| mean": e.w.abs().mean(),
                      "|h| mean": e.h.abs().mean(), "l mean (bias)": e.l.mean(),
                      "w mean (bias)": e.w.mean(), "h mean (bias)": e.h.mean()}
    return pd.DataFrame(rows).T


def tracker_by_distance(errs: dict[str, pd.DataFrame]) -> pd.DataFrame:
    """Median centre and yaw error per 10 m bin, per source."""
    cols = {}
    for name, e in errs.items():
        g = e.groupby(_bin(e.distance), observed=False)
        cols[(name, "boxes")] = g.size()
        cols[(name, "centre")] = g.centre.median()
        cols[(name, "yaw")] = g.yaw.median()
    return pd.DataFrame(cols)


def to_markdown(title: str, t: pd.DataFrame, fmt: str = "{:.2f}") -> str:
    """A table as GitHub markdown (no tabulate dependency)."""
    t = t.copy()
    if isinstance(t.columns, pd.MultiIndex):
        t.columns = [" ".join(str(c) for c in col) for col in t.columns]
    head = [str(t.index.name or "")] + [str(c) for c in t.columns]

    def cell(v) -> str:
        if isinstance(v, (float, np.floating)):
            if math.isnan(v):
                return ""
            return str(int(v)) if float(v).is_integer() else fmt.format(v)
        return str(v)

    lines = [f"### {title}", "", "| " + " | ".join(head) + " |",
             "|" + "---|" * len(head)]
    for idx, row in t.iterrows():
        lines.append("| " + " | ".join([str(idx)] + [cell(v) for v in row]) + " |")
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------------- report
def report(real_root: Path, real_seqs: tuple[int, ...], real_tracks: Path | None,
           sim_root: Path | None, sim_seq: int, n_partials: int, lidar: LidarModel,
           sensor: str, seed: int = 0, twin_draws: int = 3, progress=None
           ) -> tuple[str, dict[str, pd.DataFrame]]:
    """Every table of ``kittishape sim-report``, as markdown and as frames."""
    from kittishape.datasets.kitti_tracking import KittiTrackingSequence
    from kittishape.sim.tracker import simulate_tracks

    parts = []
    for seq in real_seqs:
        parts.append(sequence_boxes(real_root, seq, "real", progress=progress, lidar=lidar))
        parts.append(sequence_boxes(real_root, seq, "twin", lidar=lidar, seed=seed,
                                    visibility=False, draws=twin_draws, progress=progress))
    if sim_root is not None:
        parts.append(sequence_boxes(sim_root, sim_seq, "scene", lidar=lidar, progress=progress))
    if n_partials:
        parts.append(partial_boxes(n_partials, seed, lidar))
    boxes = pd.concat(parts, ignore_index=True)
    # the twin's boxes are the real ones: their visible share is the real boxes' own
    real = boxes.source == "real"
    twin = boxes.source == "twin"
    key = ["seq", "frame", "track"]
    vis = boxes[real].set_index(key).visible
    boxes.loc[twin, "visible"] = vis.reindex(pd.MultiIndex.from_frame(boxes.loc[twin, key])).values
    boxes.loc[twin, "occluded"] = boxes[real].set_index(key).occluded.reindex(
        pd.MultiIndex.from_frame(boxes.loc[twin, key])).values
    groups: dict[str, pd.Series] = {}
    for seq in real_seqs:
        groups[f"real {seq:04d}"] = real & (boxes.seq == seq)
        groups[f"twin {seq:04d}"] = twin & (boxes.seq == seq)
    groups["real pooled"], groups["twin pooled"] = real, twin
    if sim_root is not None:
        groups[f"scene {sim_seq:04d}"] = boxes.source == "scene"
    if n_partials:
        groups["partials"] = boxes.source == "partials"
    tables = {
        "points per Car box (no margin) by distance [m]: median, boxes":
            points_by_distance(boxes, groups),
        "target: twin vs real, 0000 and 0012 pooled (±30% in bins with ≥ 20 real boxes)":
            target_table(boxes, real, twin),
    }
    if sim_root is not None:
        tables[f"scene {sim_seq:04d} vs real pooled"] = target_table(
            boxes, real, boxes.source == "scene")
    if n_partials:
        tables["training partials vs real pooled"] = target_table(
            boxes, real, boxes.source == "partials")
    tables["points per box by the faces in view, boxes at 10-30 m"] = by_faces(boxes, groups)
    tables["window band share of window + body points; median ground, clutter points (within "
           "0.1 m of the box); median visible share"] = shares_by_distance(boxes, groups)
    tables["real boxes by label occlusion flag, and the visible share the twin finds"] = \
        occlusion_table(boxes, real)
    tables["visible-share classes, boxes at 10-50 m"] = visible_classes(boxes, groups)
    label_dir = Path(real_root) / "training" / "label_02"
    if label_dir.is_dir():
        tables[f"KITTI Car labels of {len(list(label_dir.glob('*.txt')))} sequences (no scans)"
               ] = label_statistics(label_dir)
    errs = {}
    for seq in real_seqs:
        s = KittiTrackingSequence(real_root, "training", seq)
        have = set(s.scan_frames)
        gt = [r for r in s.tracks("gt") if r.frame in have]
        if real_tracks is not None:
            trk = [r for r in s.tracks(Path(real_tracks)) if r.frame in have]
            errs[f"AB3DMOT {seq:04d}"] = tracker_errors(gt, trk)
        b = boxes[real & (boxes.seq == seq)]
        counts = {(int(t), int(f)): int(n) for t, f, n in zip(b.track, b.frame, b.points)}
        sim_trk, _ = simulate_tracks([r for r in gt if r.type == "Car"], counts,
                                     seed=seed + seq)
        errs[f"sim tracker on {seq:04d} labels"] = tracker_errors(gt, sim_trk)
    if sim_root is not None:
        ss = KittiTrackingSequence(sim_root, "training", sim_seq)
        errs[f"sim tracker, scene {sim_seq:04d}"] = tracker_errors(ss.tracks("gt"),
                                                                   ss.tracks(None))
    tables["tracker error vs label (tracks with mean score >= 3.24; size errors relative)"] = \
        tracker_summary(errs)
    tables["tracker error by distance: median centre [m], yaw [deg]"] = tracker_by_distance(errs)
    head = (f"## sim-report ({sensor} sensor, simulator {_version(sensor)})\n\n"
            f"Real: KITTI tracking {', '.join(f'{s:04d}' for s in real_seqs)} under {real_root}; "
            f"twin: the same labelled frames replayed in the simulator ({twin_draws} draws of "
            "each car's paint and the ground under it); "
            + (f"scene: simulated sequence {sim_seq:04d}; " if sim_root is not None else "")
            + (f"partials: {n_partials} training cars' lidar views. " if n_partials else "")
            + "Distances are the label's (camera) range to the box.\n")
    text = head + "\n" + "\n".join(to_markdown(k, v) for k, v in tables.items())
    return text, tables


def _version(sensor: str) -> str:
    from kittishape.sim.lidar import SIM_VERSION

    return "sim-v2 (parametric sensor)" if sensor == "sim-v2" else SIM_VERSION


def write_gallery(out: Path, count: int = 36, seed: int = 0, generator: str = "procedural"
                  ) -> str:
    """``kittishape gallery``: a PNG of ``count`` cars of ``generator`` (``procedural``, the
    training cars, or another of :data:`kittishape.sim.blocks.GENERATORS`); returns what it
    drew."""
    from collections import Counter

    from kittishape.figures.render import gallery_figure, save_png
    from kittishape.sim.blocks import car_generator

    make, source = car_generator(generator)
    cars = [make(seed + k) for k in range(count)]
    save_png(gallery_figure(cars, 6, source), out)
    return f"{count} cars -> {out}: " + ", ".join(
        f"{k} {v}" for k, v in sorted(Counter(c.style for c in cars).items()))
