"""The completion pipeline: one sequence's tracks → per-frame completed shapes in a results folder.

Results layout (``OUT/SSSS/``)::

    config.json            the run's settings (written first: a rerun must match it)
    run.json               counts and timings of the last run
    frames.csv             one row per track and frame: status, input points, boxes, files
    consistency.csv        CD between consecutive outputs, groups of 5 (the paper's Table I)
    fidelity.csv           per completed frame: fidelity and future fidelity (kittishape.fidelity)
    refined_tracks.txt     the refined boxes, AB3DMOT data_0 layout
                           (frames.csv also holds the predicted alignment: align_r* is the
                           rotation vector [rad], align_t* the translation [normalised units],
                           canonical = R · tracker_normalised + t)
    TTTT/FFFFFF.ply        completed shape, normalised canonical object frame
    TTTT/FFFFFF_velo.ply   the same shape in the velodyne frame (refined pose)
    TTTT/FFFFFF_obs.ply    the frame's observed crop (distinct points), normalised tracker-box
                           frame (what fidelity compares the output with)
    TTTT/track.json        written last for a tracklet: marks it finished (reruns skip it)

Tracklets are streamed frame by frame in sequence order; at each frame the boxes of all live
tracklets are cropped from one scan read and completed in batches of ``batch_size``.
"""

from __future__ import annotations

import json
import math
import shutil
import sys
import time
import zlib
from collections import defaultdict
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from kittishape.boxes import matrix_to_rotvec, rect_pose_to_box
from kittishape.datasets.kitti_tracking import KittiTrackingSequence
from kittishape.errors import UserError
from kittishape.formats.atomic import atomic_write_text
from kittishape.formats.kitti import TrackRow, format_track_line
from kittishape.formats.ply import write_ply
from kittishape.frames import CropConfig, NormalisedFrame, normalise_frame
from kittishape.methods import Completion, CompletionMethod, make_method
from kittishape.ops.chamfer import chamfer_np
from kittishape.tracklets import Tracklet, build_tracklets

AB3DMOT_CAR_THRESHOLD = 3.24  # AB3DMOT's own Car score threshold (PointRCNN detections)
FRAME_COLUMNS = [
    "track_id", "tracklet", "frame", "status", "n_points", "score", "h", "w", "l", "x", "y",
    "z", "ry", "ref_x", "ref_y", "ref_z", "ref_ry", "align_rx", "align_ry", "align_rz",
    "align_tx", "align_ty", "align_tz", "cd_gt_x1e4", "ply", "ply_velo",
]


@dataclass
class PipelineConfig:
    """Everything that determines a run's outputs (written to ``config.json``)."""

    seq: int
    root: str
    split: str = "training"
    tracks: str | None = None  # None: <root>/<split>/tracker/data_0; "gt": label_02
    out: str = "results"
    method: str = "temporal"
    weights: str | None = None
    batch_size: int = 8
    min_score: float | None = None  # None: AB3DMOT's 3.24 for tracker files, none for gt
    frames: tuple[int, int] | None = None
    seed: int = 0
    classes: tuple[str, ...] = ("Car",)
    max_gap: int = 5
    n_out: int = 2048
    precision: str = "fp32"
    crop: CropConfig = field(default_factory=CropConfig)

    def identity(self) -> dict[str, Any]:
        """The settings two runs into the same folder must share."""
        d = asdict(self)
        for k in ("out", "batch_size", "precision"):  # do not change what a frame's output is
            d.pop(k)
        d["frames"] = list(d["frames"]) if d["frames"] else None
        d["classes"] = list(d["classes"])
        return d


@dataclass
class RunSummary:
    out_dir: Path
    tracklets: int
    skipped_done: int
    frames_completed: int
    frames_recorded: int
    timings: dict[str, float]


def _seed_of(*parts: object) -> int:
    return zlib.crc32("/".join(str(p) for p in parts).encode())


def _note(msg: str, quiet: bool) -> None:
    if not quiet:
        print(msg, file=sys.stderr)


class CompletionPipeline:
    """Runs one method over one sequence and writes the results folder (see module docstring)."""

    def __init__(self, cfg: PipelineConfig, quiet: bool = False, overwrite: bool = False,
                 method: CompletionMethod | None = None) -> None:
        self.cfg, self.quiet, self.overwrite = cfg, quiet, overwrite
        self.seq = KittiTrackingSequence(Path(cfg.root), cfg.split, cfg.seq)
        self.out_dir = Path(cfg.out) / self.seq.name
        self._method = method
        self.timings: dict[str, float] = defaultdict(float)

    # ----------------------------------------------------------------------------- set-up
    def _tracklets(self) -> list[Tracklet]:
        cfg = self.cfg
        rows = self.seq.tracks(cfg.tracks)
        min_score = cfg.min_score
        if min_score is None and str(cfg.tracks) != "gt":
            min_score = AB3DMOT_CAR_THRESHOLD
        tls = build_tracklets(rows, cfg.classes, min_score, cfg.max_gap, cfg.frames)
        if not tls:
            raise UserError(
                f"sequence {self.seq.name}: no {'/'.join(cfg.classes)} tracks"
                + (f" with mean score >= {min_score}" if min_score is not None else "")
                + (f" in frames {cfg.frames[0]}:{cfg.frames[1]}" if cfg.frames else "")
            )
        return tls

    def _prepare_out_dir(self) -> None:
        cfg_path = self.out_dir / "config.json"
        ident = self.cfg.identity()
        if self.out_dir.exists() and self.overwrite:
            shutil.rmtree(self.out_dir)
        elif cfg_path.is_file():
            old = json.loads(cfg_path.read_text()).get("identity")
            if old != json.loads(json.dumps(ident)):
                diff = sorted(k for k in ident if old is None or old.get(k) != ident[k])
                raise UserError(
                    f"{self.out_dir} holds a run with other settings ({', '.join(diff)}): "
                    "pass --overwrite or choose another --out"
                )
        elif self.out_dir.exists() and any(self.out_dir.iterdir()):
            raise UserError(f"{self.out_dir} exists and is not a kittishape run: pass --overwrite")
        method = self.method
        atomic_write_text(cfg_path, json.dumps(
            {"identity": ident, "method_config": method.config(), "batch_size": self.cfg.batch_size,
             "precision": self.cfg.precision}, indent=2, default=str))

    @property
    def method(self) -> CompletionMethod:
        if self._method is None:
            w = Path(self.cfg.weights) if self.cfg.weights else None
            self._method = make_method(self.cfg.method, self.cfg.n_out, w, self.cfg.precision)
        return self._method

    # -------------------------------------------------------------------------------- run
    def run(self) -> RunSummary:
        t0 = time.perf_counter()
        tracklets = self._tracklets()
        method = self.method  # fail on bad weights before touching the output folder
        self._prepare_out_dir()
        pending = [t for t in tracklets if not (self._track_dir(t) / "track.json").is_file()]
        done = len(tracklets) - len(pending)
        if done:
            _note(f"{self.seq.name}: {done} finished tracklet(s) skipped", self.quiet)
        for t in pending:
            if len(t.rows) == 1:
                _note(f"{self.seq.name}: tracklet {t.key} has one frame (no consistency pair)",
                      self.quiet)

        have_scan = set(self.seq.scan_frames)
        by_frame: dict[int, list[tuple[Tracklet, TrackRow]]] = defaultdict(list)
        records: dict[str, list[dict]] = {t.key: [] for t in pending}
        missing: set[int] = set()
        for t in pending:
            for r in t.rows:
                if r.frame in have_scan:
                    by_frame[r.frame].append((t, r))
                else:
                    missing.add(r.frame)
                    records[t.key].append(self._record(t, r, "no_scan", 0))
        if missing:
            m = sorted(missing)
            _note(f"{self.seq.name}: {len(m)} tracked frame(s) have no scan on disk "
                  f"({_ranges(m)}); processed the {len(by_frame)} that exist", self.quiet)

        last_frame = {t.key: max(r.frame for r in t.rows if r.frame in have_scan)
                      for t in pending if any(r.frame in have_scan for r in t.rows)}
        states = {t.key: method.new_state(_seed_of(self.cfg.seed, self.seq.seq, t.key))
                  for t in pending}
        gt = {t.track_id: self.seq.ground_truth_shape(t.track_id) for t in pending}
        ego = self.seq.ego_poses()
        n_done = 0
        import click  # the progress bar is the only UI piece the library uses

        frames_sorted = sorted(by_frame)
        with click.progressbar(frames_sorted, label=f"{self.seq.name} {self.cfg.method}",
                               file=sys.stderr, hidden=self.quiet) as bar:
            for frame in bar:
                n_done += self._process_frame(frame, by_frame[frame], states, records, gt, ego)
                for t, _ in by_frame[frame]:
                    if last_frame.get(t.key) == frame:
                        self._finish_tracklet(t, records[t.key])
        for t in pending:  # tracklets with no scan at all
            if t.key not in last_frame:
                self._finish_tracklet(t, records[t.key])

        frames_df = self._write_tables(tracklets)
        self.timings["total_s"] = time.perf_counter() - t0
        n_scans = max(len(frames_sorted), 1)
        self.timings["read_crop_ms_per_scan"] = (
            1e3 * (self.timings["read_s"] + self.timings["crop_s"]) / n_scans
        )
        summary = RunSummary(self.out_dir, len(tracklets), done, n_done, len(frames_df),
                             dict(self.timings))
        atomic_write_text(self.out_dir / "run.json", json.dumps(
            {"tracklets": summary.tracklets, "skipped_finished": done,
             "frames_completed": n_done, "scans_read": len(frames_sorted),
             "timings": summary.timings}, indent=2))
        return summary

    def _track_dir(self, t: Tracklet) -> Path:
        suffix = t.key[len(str(t.track_id)):]
        return self.out_dir / f"{t.track_id:04d}{suffix}"

    def _process_frame(self, frame: int, items: list[tuple[Tracklet, TrackRow]],
                       states: dict, records: dict, gt: dict, ego: np.ndarray | None) -> int:
        cfg = self.cfg
        t = time.perf_counter()
        scan = self.seq.scan(frame)[:, :3]
        self.timings["read_s"] += time.perf_counter() - t
        t = time.perf_counter()
        ready: list[tuple[Tracklet, NormalisedFrame]] = []
        for tl, row in items:
            rng = np.random.default_rng(_seed_of(cfg.seed, self.seq.seq, tl.key, frame))
            nf = normalise_frame(scan, row, self.seq.calib, cfg.crop, tl.key, rng)
            if len(nf.points):
                ready.append((tl, nf))
            else:
                records[tl.key].append(self._record(tl, row, "too_few_points", nf.n_observed))
        self.timings["crop_s"] += time.perf_counter() - t
        for i in range(0, len(ready), cfg.batch_size):
            chunk = ready[i : i + cfg.batch_size]
            t = time.perf_counter()
            comps = self.method.step([states[tl.key] for tl, _ in chunk], [nf for _, nf in chunk])
            self.timings["method_s"] += time.perf_counter() - t
            t = time.perf_counter()
            for (tl, nf), comp in zip(chunk, comps):
                records[tl.key].append(self._write_output(tl, nf, comp, gt.get(tl.track_id), ego))
            self.timings["write_s"] += time.perf_counter() - t
        return len(ready)

    def _write_output(self, tl: Tracklet, nf: NormalisedFrame, comp: Completion,
                      gt: np.ndarray | None, ego: np.ndarray | None) -> dict:
        d = self._track_dir(tl)
        name = f"{nf.frame:06d}"
        write_ply(d / f"{name}.ply", comp.points, ("kittishape normalised canonical object frame",))
        write_ply(d / f"{name}_obs.ply", nf.observed,
                  ("kittishape observed crop, normalised tracker-box frame",))
        velo = nf.to_velo(comp.to_tracker_frame())
        write_ply(d / f"{name}_velo.ply", velo, ("kittishape velodyne frame",))
        if ego is not None and nf.frame < len(ego):
            world = velo @ ego[nf.frame, :3, :3].T + ego[nf.frame, :3, 3]
            write_ply(d / f"{name}_world.ply", world, ("kittishape world frame (oxts)",))
        rec = self._record(tl, nf.row, "ok", nf.n_observed)
        rec.update(self._refined_box(nf, comp))
        rv = matrix_to_rotvec(comp.rotation)
        for k, axis in enumerate("xyz"):
            rec[f"align_r{axis}"] = float(rv[k])
            rec[f"align_t{axis}"] = float(comp.translation[k])
        if gt is not None:
            rec["cd_gt_x1e4"] = 1e4 * chamfer_np(comp.points, gt / nf.scale)
        rec["ply"] = f"{d.name}/{name}.ply"
        rec["ply_velo"] = f"{d.name}/{name}_velo.ply"
        return rec

    def _refined_box(self, nf: NormalisedFrame, comp: Completion) -> dict:
        """Tracker box composed with the inverse of the predicted alignment (camera coords)."""
        inv = np.eye(4)
        inv[:3, :3] = comp.rotation.T
        inv[:3, 3] = -nf.scale * (comp.rotation.T @ comp.translation)
        rect_pose = self.seq.calib.velo_to_rect @ nf.obj_to_velo @ inv
        x, yc, z, ry = rect_pose_to_box(rect_pose)
        return {"ref_x": x, "ref_y": yc + nf.row.h / 2, "ref_z": z, "ref_ry": ry}

    @staticmethod
    def _record(tl: Tracklet, r: TrackRow, status: str, n: int) -> dict:
        return {
            "track_id": tl.track_id, "tracklet": tl.key, "frame": r.frame, "status": status,
            "n_points": n, "score": r.score, "h": r.h, "w": r.w, "l": r.l, "x": r.x, "y": r.y,
            "z": r.z, "ry": r.ry, "ref_x": math.nan, "ref_y": math.nan, "ref_z": math.nan,
            "ref_ry": math.nan, **{f"align_{c}": math.nan for c in
                                   ("rx", "ry", "rz", "tx", "ty", "tz")},
            "cd_gt_x1e4": math.nan, "ply": "", "ply_velo": "",
        }

    def _finish_tracklet(self, t: Tracklet, recs: list[dict]) -> None:
        recs.sort(key=lambda r: r["frame"])
        atomic_write_text(self._track_dir(t) / "track.json", json.dumps(recs, default=_json_num))

    def _write_tables(self, tracklets: list[Tracklet]):
        import pandas as pd

        from kittishape.consistency import consistency_table

        recs: list[dict] = []
        for t in tracklets:
            p = self._track_dir(t) / "track.json"
            if p.is_file():
                recs += json.loads(p.read_text())
        df = pd.DataFrame(recs, columns=FRAME_COLUMNS).sort_values(["frame", "track_id"])
        atomic_write_text(self.out_dir / "frames.csv", df.to_csv(index=False, float_format="%.6g"))
        cons = consistency_table(self.out_dir, df)
        atomic_write_text(self.out_dir / "consistency.csv",
                          cons.to_csv(index=False, float_format="%.6g"))
        from kittishape.fidelity import fidelity_table

        fid, _ = fidelity_table(self.out_dir, df)
        atomic_write_text(self.out_dir / "fidelity.csv", fid.to_csv(index=False,
                                                                    float_format="%.6g"))
        lines = []
        for r in df[df.status == "ok"].itertuples():
            row = TrackRow(int(r.frame), int(r.track_id), self.cfg.classes[0], r.h, r.w, r.l,
                           r.ref_x, r.ref_y, r.ref_z, r.ref_ry,
                           r.score if math.isfinite(r.score) else 1.0)
            lines.append(format_track_line(row, with_score=True))
        atomic_write_text(self.out_dir / "refined_tracks.txt", "\n".join(lines) + "\n")
        return df


def _json_num(v: Any) -> Any:
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    raise TypeError(type(v))


def _ranges(frames: list[int]) -> str:
    """[0,1,2,5,7,8] → '0–2, 5, 7–8'."""
    out, start = [], frames[0]
    for a, b in zip(frames, [*frames[1:], None]):
        if b != a + 1:
            out.append(f"{start}" if start == a else f"{start}–{a}")
            start = b
    return "frames " + ", ".join(out)
