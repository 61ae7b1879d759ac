"""The completion pipeline: one sequence's tracks → per-frame completed shapes in a results folder.

Results layout (``OUT/SSSS/``)::

    config.json            the run's settings (written first: a rerun must match it)
    run.json               counts and timings of the last run
    frames.csv             one row per track and frame: status, input points, boxes, files
    consistency.csv        CD between consecutive outputs, groups of 5 (the paper's Table I)
    fidelity.csv           per completed frame: fidelity, future fidelity (kittishape.metrics)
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

:meth:`CompletionPipeline.run` is four steps, which a batch run (``kittishape.run.batch``) also
calls one by one, in other processes: :meth:`~CompletionPipeline.prepare` (tracks, method, output
folder, what is left to do), :meth:`~CompletionPipeline.stream` (some or all of the pending
tracklets), :meth:`~CompletionPipeline.finish` (tables from every ``track.json``, ``run.json``).

Frame statuses in ``frames.csv``: ``ok`` (completed), ``too_few_points`` (crop below
``--min-points``), ``no_scan`` (no scan file for a tracked frame), ``bad_scan`` (the scan is
unreadable or corrupt; ``reason`` says why). Only ``ok`` frames change a tracklet's state.
"""

from __future__ import annotations

import hashlib
import json
import math
import shutil
import time
import zlib
from collections import defaultdict, deque
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import nullcontext
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from kittishape import progress
from kittishape.datasets.kitti_tracking import KittiTrackingSequence
from kittishape.errors import BadScanError, NoTracksError, UserError
from kittishape.formats.atomic import atomic_write_text, remove_stale_temps
from kittishape.formats.kitti import TrackRow, format_track_line, read_text
from kittishape.formats.ply import write_ply
from kittishape.formats.table import to_csv
from kittishape.geometry.boxes import matrix_to_rotvec, rect_pose_to_box
from kittishape.methods import Completion, CompletionMethod, make_method
from kittishape.metrics.consistency import StreamConsistency
from kittishape.metrics.fidelity import StreamFidelity
from kittishape.neighbours.search import Cloud, chamfer_clouds
from kittishape.tracking.frames import CropConfig, NormalisedFrame, crop_boxes, normalise_crop
from kittishape.tracking.tracklets import Tracklet, build_tracklets

FIGURE_THREADS = 2  # threads computing a stream's figures (by tracklet), with overlap
FIGURE_BACKLOG = 512  # figure tasks that may wait before the stream waits for them
AB3DMOT_CAR_THRESHOLD = 3.24  # AB3DMOT's own Car score threshold (PointRCNN detections)
FRAME_COLUMNS = [
    "track_id", "tracklet", "type", "frame", "status", "n_points", "score", "h", "w", "l", "x",
    "y", "z", "ry", "ref_x", "ref_y", "ref_z", "ref_ry", "align_rx", "align_ry", "align_rz",
    "align_tx", "align_ty", "align_tz", "cd_gt_x1e4", "ply", "ply_velo", "reason",
]
STATUSES = ("ok", "too_few_points", "no_scan", "bad_scan")


@dataclass
class PipelineConfig:
    """Everything that determines a run's outputs (written to ``config.json``)."""

    seq: int
    root: str
    split: str = "training"
    tracks: str | None = None  # None: <root>/<split>/tracker/data_0; "gt": label_02
    out: str = "results"
    method: str = "temporal"
    weights: str | None = None  # None: the default weights (resolved: see resolve_weights)
    batch_size: int = 2
    min_score: float | None = None  # None: AB3DMOT's 3.24 for tracker files, none for gt
    frames: tuple[int, int] | None = None
    seed: int = 0
    classes: tuple[str, ...] = ("Car",)
    max_gap: int = 5
    n_out: int = 2048
    precision: str = "fp32"
    offline: bool = False  # every frame's output draws on the whole tracklet (two passes)
    pose_refine: bool = True  # temporal: ICP of each crop onto its coarse completion
    crop: CropConfig = field(default_factory=CropConfig)

    def identity(self, weights_sha256: str | None = None) -> dict[str, Any]:
        """The settings two runs into the same folder must share.

        ``weights`` is the SHA-256 of the weights file that ran (``temporal`` only: the
        content, so a moved file still matches and a changed ``$KITTISHAPE_WEIGHTS`` does not);
        ``precision`` and ``batch_size`` count for ``temporal`` only (batches run at a fixed
        row count, so outputs are bit-exact for a given batch size whatever the batch-mates;
        another batch size moves them by ~1e-7).
        """
        d = asdict(self)
        temporal = self.method == "temporal"
        d.pop("out")
        if not temporal:  # the batch size changes the network's rounding, nothing else's
            d.pop("batch_size")
        d["weights"] = weights_sha256 if temporal else None
        d["precision"] = self.precision if temporal else None
        d["pose_refine"] = self.pose_refine if temporal else None
        d["frames"] = list(d["frames"]) if d["frames"] else None
        d["classes"] = list(d["classes"])
        return d


def resolve_weights(cfg: PipelineConfig) -> tuple[Path | None, str | None]:
    """The weights file a ``temporal`` run uses (absolute) and its SHA-256; (None, None) for
    the other methods."""
    if cfg.method != "temporal":
        return None, None
    from kittishape.methods.temporal import default_weights

    path = (Path(cfg.weights) if cfg.weights else default_weights()).absolute()
    return path, file_sha256(path)


def file_sha256(path: Path) -> str | None:
    """SHA-256 of a file; None if it cannot be read (loading it will say why)."""
    h = hashlib.sha256()
    try:
        with open(path, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
    except OSError:
        return None
    return h.hexdigest()


def load_method(cfg: PipelineConfig) -> CompletionMethod:
    """Build the run's method (``temporal`` loads its weights)."""
    w, _ = resolve_weights(cfg)
    method = make_method(cfg.method, cfg.n_out, w, cfg.precision)
    if hasattr(method, "pad_to"):  # the network: fixed-size batches, bit-exact outputs
        method.pad_to = cfg.batch_size
    if hasattr(method, "pose_refine"):
        method.pose_refine = cfg.pose_refine
    if cfg.offline:
        if not hasattr(method, "offline"):
            raise UserError(f"--offline: method '{cfg.method}' has no offline mode (temporal "
                            "and accumulate have)")
        method.offline = True
    return method


@dataclass
class StreamStats:
    """What one :meth:`CompletionPipeline.stream` call did (added up over tracklet groups)."""

    tracklets: int = 0
    frames_completed: int = 0
    bad_scans: int = 0
    scans_read: int = 0
    timings: dict[str, float] = field(default_factory=dict)

    def add(self, other: StreamStats) -> StreamStats:
        t = dict(self.timings)
        for k, v in other.timings.items():
            t[k] = t.get(k, 0.0) + v
        return StreamStats(self.tracklets + other.tracklets,
                           self.frames_completed + other.frames_completed,
                           self.bad_scans + other.bad_scans, self.scans_read + other.scans_read, t)


@dataclass
class RunSummary:
    out_dir: Path
    tracklets: int
    skipped_done: int
    frames_completed: int
    frames_recorded: int
    timings: dict[str, float]
    bad_scans: int = 0
    complete: bool = True


def _seed_of(*parts: object) -> int:
    return zlib.crc32("/".join(str(p) for p in parts).encode())


def print_message(kind: str, msg: str) -> None:
    """Default message sink, on stderr and bar-aware: notes as they are, warnings and errors
    (a failed sequence) prefixed."""
    prefix = {"warning": "kittishape: warning: ", "error": "kittishape: "}.get(kind, "")
    progress.note(prefix + msg)


Say = Callable[[str, str], None]


class CompletionPipeline:
    """Runs one method over one sequence and writes the results folder (see module docstring).

    Args:
        method: a ready method (else built from ``cfg``, loading weights once).
        strict: a bad scan is an error instead of a ``bad_scan`` row.
        say: where notes and warnings go, ``say(kind, message)`` with kind ``note`` or
            ``warning`` [default: stderr]; notes are not sent when ``quiet``.
        lock: take the results folder's lock in :meth:`run` (a batch run holds it itself).
    """

    OVERLAP = True  # the default of ``overlap`` (see :meth:`stream`)

    def __init__(self, cfg: PipelineConfig, quiet: bool = False, overwrite: bool = False,
                 method: CompletionMethod | None = None, strict: bool = False,
                 say: Say | None = None, lock: bool = True,
                 tracklets: list[Tracklet] | None = None) -> None:
        """``tracklets``: the sequence's tracklets if this process has built them already for
        the same config (else read and built on first use)."""
        self.cfg, self.quiet, self.overwrite, self.strict = cfg, quiet, overwrite, strict
        self.seq = KittiTrackingSequence(Path(cfg.root), cfg.split, cfg.seq)
        self.out_dir = Path(cfg.out) / self.seq.name
        self._method = method
        self._say = say or print_message
        self._lock = lock
        self._tracklets = tracklets
        self.label = f"{self.seq.name} {cfg.method}"  # the progress bar's label
        self.bars = True  # False: no progress bar even on a terminal (a Dask worker)
        self.overlap = self.OVERLAP  # False: read, complete and write here, one by one
        self.skipped = 0  # finished tracklets that prepare() found
        self.timings: dict[str, float] = defaultdict(float)

    def note(self, msg: str) -> None:
        if not self.quiet:
            self._say("note", msg)

    def warn(self, msg: str) -> None:
        self._say("warning", msg)

    # ------------------------------------------------------------------------------ the job
    def run(self) -> RunSummary:
        """The whole job for one sequence: prepare, stream the pending tracklets, finish."""
        from kittishape.run.lock import RunLock

        with RunLock(Path(self.cfg.out)) if self._lock else nullcontext() as lock:
            if lock is not None and lock.stale_owner:
                self.note(f"took over the stale lock of a dead run (pid "
                          f"{lock.stale_owner.get('pid')})")
            pending = self.prepare()
            try:
                stats = self.stream(pending)
            except (UserError, KeyboardInterrupt) as e:
                self.finish_after_error(str(e) or type(e).__name__)
                raise
            return self.finish(stats)

    def prepare(self) -> list[Tracklet]:
        """Read the tracks, build the method, check and set up the output folder; returns the
        tracklets not finished yet."""
        tracklets = self.tracklets
        method = self.method  # fail on bad weights before touching the output folder
        self._check_points(method)
        self._prepare_out_dir()
        pending = [t for t in tracklets if not self._finished(t)]
        done = len(tracklets) - len(pending)
        if done:
            self.note(f"{self.seq.name}: {done} finished tracklet(s) skipped")
        for t in pending:
            if len(t.rows) == 1:
                self.note(f"{self.seq.name}: tracklet {t.key} has one frame (no consistency "
                          "pair)")
        self.skipped = done
        return pending

    def stream(self, tracklets: list[Tracklet]) -> StreamStats:
        """Complete the given (pending) tracklets frame by frame; each one's ``track.json`` is
        written after its last frame.

        Three stages per frame, in order: read + crop (:meth:`_read_crop`), the method
        (:meth:`_complete`, this thread), writes + figures (:meth:`_write_frame`: PLYs, CD to
        truth, consistency pairs, fidelity, finished tracklets' ``track.json``). With
        ``overlap`` (the default) the figures run on helper threads, and for a method with
        ``io_threads`` (one whose steps leave the GIL for long: the network) the first and last
        stage too, one frame ahead and behind the method, so that reading, cropping and
        writing are never what it waits for; beside a Python-bound method such threads would
        only contend for the GIL (measured slower), so it does them itself. Each stage still
        takes the frames in order on one thread, and every random draw is seeded by (seed,
        sequence, tracklet, frame), so the outputs are the serial ones, byte for byte.
        """
        t0 = time.perf_counter()
        self.timings = defaultdict(float)
        by_frame, records, last_frame = self._index_frames(tracklets)
        method = self.method
        states = {t.key: method.new_state(_seed_of(self.cfg.seed, self.seq.seq, t.key))
                  for t in tracklets}
        gt = {t.track_id: self.seq.ground_truth_shape(t.track_id) for t in tracklets}
        ego = self.seq.ego_poses()
        figures = {t.key: (StreamConsistency(), StreamFidelity()) for t in tracklets}
        ends: dict[int, list[Tracklet]] = defaultdict(list)
        for t in tracklets:
            if t.key in last_frame:
                ends[last_frame[t.key]].append(t)
        stats = StreamStats(tracklets=len(tracklets))
        frames_sorted = sorted(by_frame)
        n_fig = FIGURE_THREADS if self.overlap else 1
        io = self.overlap and method.io_threads  # reading and writing on threads of their own
        pools = ([ThreadPoolExecutor(1, thread_name_prefix=f"kittishape-{n}")
                  if self.overlap and (io or n.startswith("figures")) else _Inline()
                  for n in ("read", "write", *(f"figures{i}" for i in range(n_fig)))])
        reader, writer, fig_pools = pools[0], pools[1], pools[2:]
        # a network's batches of one frame side by side, one torch thread each: no thread
        # barriers inside the ops (whose waits cost the most on a shared machine)
        steppers = None
        if self.overlap and getattr(method, "concurrent_steps", False):
            import torch

            n = torch.get_num_threads()
            if n > 1:
                steppers = ThreadPoolExecutor(n, thread_name_prefix="kittishape-step")
                pools.append(steppers)
        # a tracklet's figures (its PLYs' consistency pairs, fidelity, CD to truth, then its
        # track.json) on one of the figure threads, in frame order
        shard = {t.key: fig_pools[i % n_fig] for i, t in enumerate(tracklets)}
        writes: deque[Future] = deque()
        figs: deque[Future] = deque()
        try:
            for p in range(method.passes - 1):  # offline: see every tracklet to its end first
                with progress.bar(frames_sorted, label=f"{self.label} (pass {p + 1})",
                                  quiet=self.quiet or not self.bars) as bar:
                    for _, (ready, _) in self._read_ahead(reader, bar, by_frame, records,
                                                          write=False):
                        self._complete(ready, states, steppers)
                method.next_pass(list(states.values()))
            with progress.bar(frames_sorted, label=self.label,
                              quiet=self.quiet or not self.bars) as bar:
                for frame, (ready, bad) in self._read_ahead(reader, bar, by_frame, records):
                    done = self._complete(ready, states, steppers)
                    stats.frames_completed += len(done)
                    stats.bad_scans += bad
                    writes.append(writer.submit(self._write_frame, done, records, gt, ego,
                                                figures, ends.get(frame, []), shard, figs))
                    while len(writes) > 2:  # bound what waits in memory
                        writes.popleft().result()
                    while len(figs) > FIGURE_BACKLOG:
                        figs.popleft().result()
                while writes:
                    writes.popleft().result()
                while figs:
                    figs.popleft().result()
        finally:
            # after an error: no more reading ahead, but what the earlier frames handed on is
            # finished (a tracklet that ended before the failure gets its track.json, as in a
            # serial run)
            reader.shutdown(wait=True, cancel_futures=True)
            for pool in pools[1:]:
                pool.shutdown(wait=True)
        for t in tracklets:  # tracklets with no scan at all
            if t.key not in last_frame:
                self._finish_tracklet(t, records[t.key])
        stats.scans_read = len(frames_sorted) - stats.bad_scans
        self.timings["stream_s"] = time.perf_counter() - t0
        stats.timings = dict(self.timings)
        return stats

    def finish(self, stats: StreamStats | None = None, error: str | None = None) -> RunSummary:
        """Write frames.csv, consistency.csv and refined_tracks.txt from every finished
        tracklet, then run.json (``complete: false`` and the error if the run stopped)."""
        stats = stats or StreamStats()
        t0 = time.perf_counter()
        n_rows = self._write_tables()
        timings = dict(stats.timings)
        timings["tables_s"] = time.perf_counter() - t0
        n_scans = max(stats.scans_read, 1)
        timings["read_crop_ms_per_scan"] = (
            1e3 * (timings.get("read_s", 0.0) + timings.get("crop_s", 0.0)) / n_scans)
        done = self.skipped
        summary = RunSummary(self.out_dir, len(self.tracklets), done, stats.frames_completed,
                             n_rows, timings, stats.bad_scans, error is None)
        atomic_write_text(self.out_dir / "run.json", json.dumps(
            {"complete": error is None, "error": error, "tracklets": summary.tracklets,
             "skipped_finished": done, "frames_completed": stats.frames_completed,
             "scans_read": stats.scans_read, "bad_scans": stats.bad_scans,
             "timings": timings}, indent=2))
        return summary

    def finish_after_error(self, error: str) -> None:
        """Best effort after a failure mid-run: tables of what finished, so no folder holds
        track.json files that frames.csv does not list."""
        try:
            if (self.out_dir / "config.json").is_file():
                self.finish(None, error=error)
        except UserError:
            pass

    # ----------------------------------------------------------------------------- set-up
    @property
    def tracklets(self) -> list[Tracklet]:
        if self._tracklets is None:
            self._tracklets = self._build_tracklets()
        return self._tracklets

    def _build_tracklets(self) -> list[Tracklet]:
        cfg = self.cfg
        _ = self.seq.calib  # a sequence whose calib cannot be read fails before any work
        rows = self.seq.tracks(cfg.tracks)
        min_score = cfg.min_score
        if min_score is None and str(cfg.tracks) != "gt":
            min_score = AB3DMOT_CAR_THRESHOLD
        tls = build_tracklets(rows, cfg.classes, min_score, cfg.max_gap, cfg.frames)
        if not tls:
            raise NoTracksError(
                f"sequence {self.seq.name}: no {'/'.join(cfg.classes)} tracks"
                + (f" with mean score >= {min_score}" if min_score is not None else "")
                + (f" in frames {cfg.frames[0]}:{cfg.frames[1]}" if cfg.frames else "")
            )
        return tls

    @property
    def method(self) -> CompletionMethod:
        if self._method is None:
            self._method = load_method(self.cfg)
        return self._method

    def _check_points(self, method: CompletionMethod) -> None:
        net = getattr(method, "net", None)
        want = getattr(getattr(net, "cfg", None), "n_points", None)
        if want is not None and want != self.cfg.crop.n_points:
            raise UserError(f"--points {self.cfg.crop.n_points} does not match the network's "
                            f"{want} input points (leave --points out to use the network's)")

    def identity(self) -> dict[str, Any]:
        return self.cfg.identity(resolve_weights(self.cfg)[1])

    def _prepare_out_dir(self) -> None:
        out = self.out_dir
        if out.exists() and not out.is_dir():
            raise UserError(f"{out} is a file, not a results folder: remove it or choose "
                            "another --out")
        if out.is_dir() and self.overwrite:
            try:
                shutil.rmtree(out)
            except OSError as e:
                raise UserError(f"cannot remove {out} for --overwrite ({e.strerror or e})"
                                ) from None
        elif out.is_dir():
            remove_stale_temps(out)  # left by a killed run; we hold the folder's lock
        cfg_path = out / "config.json"
        ident = json.loads(json.dumps(self.identity()))
        if cfg_path.is_file():
            try:
                old = json.loads(read_text(cfg_path, "run config"))["identity"]
                if not isinstance(old, dict):
                    raise TypeError
            except (ValueError, KeyError, TypeError):
                raise UserError(f"{cfg_path} is unreadable (corrupt?): pass --overwrite to "
                                "start this sequence again, or choose another --out") from None
            if old != ident:
                diff = [_setting_change(k, old.get(k), ident[k])
                        for k in sorted(ident) if old.get(k) != ident[k]]
                raise UserError(
                    f"{out} holds a run with other settings ({'; '.join(diff)}): "
                    "pass --overwrite or choose another --out"
                )
        elif out.exists() and any(out.iterdir()):
            raise UserError(f"{out} exists and is not a kittishape run: pass --overwrite")
        weights, sha = resolve_weights(self.cfg)
        method = self.method
        resolved = {"weights": str(weights) if weights else None, "weights_sha256": sha,
                    "precision": self.cfg.precision if self.cfg.method == "temporal" else None,
                    "n_points": self.cfg.crop.n_points}
        atomic_write_text(cfg_path, json.dumps(
            {"identity": ident, "resolved": resolved, "method_config": method.config(),
             "batch_size": self.cfg.batch_size}, indent=2, default=str))

    def _finished(self, t: Tracklet) -> bool:
        """True if ``t`` has a readable track.json whose PLYs exist; a damaged record is
        removed (with a warning) so that the tracklet is done again."""
        p = self._track_dir(t) / "track.json"
        if not p.is_file():
            return False
        recs = _read_track_json(p)
        problem = None
        if recs is None:
            problem = "is unreadable"
        else:
            missing = [r["ply"] for r in recs if r.get("status") == "ok"
                       for f in (r.get("ply"), r.get("ply_velo"))
                       if not f or not (self.out_dir / f).is_file()]
            if missing:
                problem = f"lists {len(missing)} missing PLY file(s)"
        if problem is None:
            return True
        self.warn(f"{p} {problem}: tracklet {t.key} is completed again")
        p.unlink(missing_ok=True)
        return False

    # -------------------------------------------------------------------------------- run
    def _index_frames(self, tracklets: list[Tracklet]):
        have_scan = set(self.seq.scan_frames)
        by_frame: dict[int, list[tuple[Tracklet, TrackRow]]] = defaultdict(list)
        records: dict[str, list[dict]] = {t.key: [] for t in tracklets}
        missing: set[int] = set()
        for t in tracklets:
            for r in t.rows:
                if r.frame in have_scan:
                    by_frame[r.frame].append((t, r))
                else:
                    missing.add(r.frame)
                    records[t.key].append(self._record(t, r, "no_scan", 0))
        if missing:
            m = sorted(missing)
            self.note(f"{self.seq.name}: {len(m)} tracked frame(s) have no scan on disk "
                      f"({_ranges(m)}); processed the {len(by_frame)} that exist")
        last_frame = {t.key: max(r.frame for r in t.rows if r.frame in have_scan)
                      for t in tracklets if any(r.frame in have_scan for r in t.rows)}
        return by_frame, records, last_frame

    def _track_dir(self, t: Tracklet) -> Path:
        suffix = t.key[len(str(t.track_id)):]
        return self.out_dir / f"{t.track_id:04d}{suffix}"

    def _read_ahead(self, reader, frames, by_frame: dict, records: dict, write: bool = True):
        """Yield ``(frame, _read_crop(...))`` for each of ``frames`` in order, the next frame's
        read and crop running on ``reader`` while the caller works on this one."""
        frames = iter(frames)
        frame = next(frames, None)
        ahead = (reader.submit(self._read_crop, frame, by_frame[frame], records, write)
                 if frame is not None else None)
        while frame is not None:
            got = ahead.result()
            nxt = next(frames, None)
            if nxt is not None:
                ahead = reader.submit(self._read_crop, nxt, by_frame[nxt], records, write)
            yield frame, got
            frame = nxt

    def _read_crop(self, frame: int, items: list[tuple[Tracklet, TrackRow]], records: dict,
                   write: bool = True) -> tuple[list[tuple[Tracklet, NormalisedFrame]], int]:
        """Read one frame's scan and crop its boxes; returns the crops to complete and 1 for
        a bad scan (0 otherwise). Boxes that are not completed get their record here, unless
        ``write=False`` (an offline method's earlier passes: the states only)."""
        cfg = self.cfg
        t = time.perf_counter()
        try:
            scan = self.seq.scan(frame)  # (N, 4): the crops read x, y, z
        except BadScanError as e:
            if not write:
                return [], 0  # recorded (and warned about) in the last pass
            if self.strict:
                raise UserError(f"{e} (--strict)") from None
            self.warn(f"{self.seq.name} frame {frame}: bad scan, {e.reason}; recorded as "
                      f"bad_scan for {len(items)} track(s)")
            for tl, row in items:
                records[tl.key].append(self._record(tl, row, "bad_scan", 0, e.reason))
            return [], 1
        self.timings["read_s"] += time.perf_counter() - t
        t = time.perf_counter()
        ready: list[tuple[Tracklet, NormalisedFrame]] = []
        crops = crop_boxes(scan, [row for _, row in items], self.seq.calib, cfg.crop)
        for (tl, row), crop in zip(items, crops):
            rng = np.random.default_rng(_seed_of(cfg.seed, self.seq.seq, tl.key, frame))
            nf = normalise_crop(crop, row, cfg.crop, tl.key, rng)
            if len(nf.points):
                ready.append((tl, nf))
            elif write:
                records[tl.key].append(self._record(tl, row, "too_few_points", nf.n_observed))
        self.timings["crop_s"] += time.perf_counter() - t
        return ready, 0

    def _complete(self, ready: list[tuple[Tracklet, NormalisedFrame]], states: dict,
                  steppers=None) -> list[tuple[Tracklet, NormalisedFrame, Completion]]:
        """Run the method on one frame's crops, in batches of ``batch_size``.

        ``steppers``: a pool of single-threaded workers (see :meth:`stream`): the batches run
        there, side by side, a one-batch frame's too (one torch thread beat two at the small
        batches, where the pool's wake-ups cost more than the second core gives)."""
        chunks = [ready[i : i + self.cfg.batch_size]
                  for i in range(0, len(ready), self.cfg.batch_size)]
        t = time.perf_counter()
        if steppers is not None:
            jobs = [steppers.submit(_step_one_thread, self.method,
                                    [states[tl.key] for tl, _ in c], [nf for _, nf in c])
                    for c in chunks]
            comps = [j.result() for j in jobs]
        else:
            comps = [self.method.step([states[tl.key] for tl, _ in c], [nf for _, nf in c])
                     for c in chunks]
        self.timings["method_s"] += time.perf_counter() - t
        return [(tl, nf, comp) for c, cs in zip(chunks, comps) for (tl, nf), comp in zip(c, cs)]

    def _write_frame(self, done: list[tuple[Tracklet, NormalisedFrame, Completion]],
                     records: dict, gt: dict, ego: np.ndarray | None, figures: dict,
                     ending: list[Tracklet], shard: dict, figs: deque[Future]) -> None:
        """Write one frame's outputs; hand each record's figures, and the ``track.json`` of
        the tracklets whose last frame this is, to the tracklet's figure thread."""
        t = time.perf_counter()
        for tl, nf, comp in done:
            rec, points, observed = self._write_output(tl, nf, comp, ego)
            records[tl.key].append(rec)
            figs.append(shard[tl.key].submit(self._figures, rec, points, observed, comp.points,
                                             gt.get(tl.track_id), nf.scale, tl,
                                             figures[tl.key]))
        for tl in ending:
            figs.append(shard[tl.key].submit(self._finish_tracklet, tl, records[tl.key]))
        self.timings["write_s"] += time.perf_counter() - t

    def _write_output(self, tl: Tracklet, nf: NormalisedFrame, comp: Completion,
                      ego: np.ndarray | None) -> tuple[dict, np.ndarray, np.ndarray]:
        """Write a completed frame's PLYs; returns its record and the float32 points of the
        output and the observed crop (what the PLYs hold)."""
        d = self._track_dir(tl)
        name = f"{nf.frame:06d}"
        points = np.ascontiguousarray(comp.points, dtype="<f4")
        observed = np.ascontiguousarray(nf.observed, dtype="<f4")
        write_ply(d / f"{name}.ply", points, ("kittishape normalised canonical object frame",))
        write_ply(d / f"{name}_obs.ply", observed,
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
        rec["ply"] = f"{d.name}/{name}.ply"
        rec["ply_velo"] = f"{d.name}/{name}_velo.ply"
        return rec, points, observed

    def _figures(self, rec: dict, points: np.ndarray, observed: np.ndarray, output: np.ndarray,
                 gt: np.ndarray | None, scale: float, tl: Tracklet,
                 figures: tuple[StreamConsistency, StreamFidelity]) -> None:
        """A completed frame's figures, onto its record: CD to truth (simulated data), and what
        the consistency and fidelity tables need (from the float32 points the PLYs hold, as
        recomputing them from the files would)."""
        t = time.perf_counter()
        finite = len(points) and np.isfinite(points).all()
        # one tree for the output's several queries (the PLY's float32 points are the output's
        # own unless the method gave float64)
        cloud = Cloud(points) if finite else None
        if gt is not None:
            out = cloud if cloud is not None and output.dtype == np.float32 else Cloud(output)
            rec["cd_gt_x1e4"] = 1e4 * chamfer_clouds(out, Cloud(gt / scale))
        if finite:
            cons, fid = figures
            rec[cons.KEY] = cons.add(tl.track_id, tl.key, int(rec["frame"]), cloud)
            fid.add(rec, observed, points, cloud)
        self.timings["figures_s"] += time.perf_counter() - t

    def _refined_box(self, nf: NormalisedFrame, comp: Completion) -> dict:
        """Tracker box composed with the inverse of the predicted alignment (camera coords)."""
        inv = np.eye(4)
        inv[:3, :3] = comp.rotation.T
        inv[:3, 3] = -nf.scale * (comp.rotation.T @ comp.translation)
        rect_pose = self.seq.calib.velo_to_rect @ nf.obj_to_velo @ inv
        x, yc, z, ry = rect_pose_to_box(rect_pose)
        return {"ref_x": x, "ref_y": yc + nf.row.h / 2, "ref_z": z, "ref_ry": ry}

    @staticmethod
    def _record(tl: Tracklet, r: TrackRow, status: str, n: int, reason: str = "") -> dict:
        return {
            "track_id": tl.track_id, "tracklet": tl.key, "type": r.type, "frame": r.frame,
            "status": status, "n_points": n, "score": r.score, "h": r.h, "w": r.w, "l": r.l,
            "x": r.x, "y": r.y, "z": r.z, "ry": r.ry, "ref_x": math.nan, "ref_y": math.nan,
            "ref_z": math.nan, "ref_ry": math.nan,
            **{f"align_{c}": math.nan for c in ("rx", "ry", "rz", "tx", "ty", "tz")},
            "cd_gt_x1e4": math.nan, "ply": "", "ply_velo": "", "reason": reason,
        }

    def _finish_tracklet(self, t: Tracklet, recs: list[dict]) -> None:
        recs.sort(key=lambda r: r["frame"])
        atomic_write_text(self._track_dir(t) / "track.json", json.dumps(recs, default=_json_num))

    def _write_tables(self) -> int:
        """frames.csv, consistency.csv, fidelity.csv and refined_tracks.txt from the finished
        tracklets' records; returns the number of frame rows. The figures come from what the
        stream kept on the records, without pandas (:mod:`kittishape.formats.table`); records
        from before that take them from the PLYs, through pandas."""
        from kittishape.metrics import consistency, fidelity

        recs: list[dict] = []
        by_tracklet: dict[str, list[dict]] = {}
        for t in self.tracklets:
            p = self._track_dir(t) / "track.json"
            if p.is_file():
                got = _read_track_json(p)
                if got is None:
                    raise UserError(f"{p} is unreadable: rerun to complete tracklet {t.key} "
                                    "again")
                recs += got
                by_tracklet[t.key] = got
        recs.sort(key=lambda r: (r["frame"], r["track_id"], r["tracklet"]))
        # 9 digits: the alignment columns must give back the poses the figures were taken with
        atomic_write_text(self.out_dir / "frames.csv", to_csv(recs, FRAME_COLUMNS, "%.9g"))
        tables = {"consistency.csv": (consistency.streamed_table(by_tracklet),
                                      consistency.COLUMNS, consistency.consistency_table),
                  "fidelity.csv": (fidelity.streamed_table(by_tracklet), fidelity.COLUMNS,
                                   lambda *a: fidelity.fidelity_table(*a)[0])}
        df = None
        for name, (rows, columns, from_plys) in tables.items():
            if rows is not None:
                text = to_csv(rows, columns, "%.6g")
            else:
                if df is None:
                    import pandas as pd

                    df = pd.DataFrame(recs, columns=FRAME_COLUMNS)
                text = from_plys(self.out_dir, df, by_tracklet).to_csv(index=False,
                                                                       float_format="%.6g")
            atomic_write_text(self.out_dir / name, text)
        lines = []
        for r in recs:
            if r["status"] != "ok":
                continue
            score = r.get("score")
            row = TrackRow(int(r["frame"]), int(r["track_id"]), str(r["type"]), r["h"], r["w"],
                           r["l"], r["ref_x"], r["ref_y"], r["ref_z"], r["ref_ry"],
                           score if score is not None and math.isfinite(score) else 1.0)
            lines.append(format_track_line(row, with_score=True))
        atomic_write_text(self.out_dir / "refined_tracks.txt", "\n".join(lines) + "\n")
        return len(recs)


def _setting_change(key: str, was: Any, now: Any) -> str:
    """``key``, with both values where they are short (a batch size, a seed: what to pass to
    resume the old run); a long one (the weights' hash, a crop config) by its name alone."""
    if all(isinstance(v, (int, float, str, bool, type(None))) and len(str(v)) <= 16
           for v in (was, now)):
        return f"{key} {was} there, {now} here"
    return key


def _step_one_thread(method: CompletionMethod, states: list, frames: list) -> list[Completion]:
    """``method.step`` on a worker thread limited to one torch thread (the setting is per
    thread: the caller's is left alone)."""
    import torch

    if torch.get_num_threads() != 1:
        torch.set_num_threads(1)
    return method.step(states, frames)


class _Inline:
    """An executor that runs each task at once, on the calling thread (``overlap`` off)."""

    def submit(self, fn, *args) -> Future:
        f: Future = Future()
        try:
            f.set_result(fn(*args))
        except BaseException as e:  # re-raised by result(), as a pool's future would
            f.set_exception(e)
        return f

    def shutdown(self, wait: bool = True, cancel_futures: bool = False) -> None:
        pass


def _read_track_json(p: Path) -> list[dict] | None:
    """A tracklet's records, or None if the file is damaged."""
    try:
        recs = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(recs, list) or not all(
            isinstance(r, dict) and {"frame", "status", "track_id", "tracklet"} <= r.keys()
            for r in recs):
        return None
    for r in recs:  # records from before the type / reason columns
        r.setdefault("type", "")
        r.setdefault("reason", "")
    return recs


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
