"""The stream: one sequence's tracklets, frame by frame in sequence order, through a method.

At each frame the boxes of all live tracklets are cropped from one scan read and completed in
batches of ``batch_size``; each completed frame is written (:mod:`kittishape.run.records`) and
scored (:mod:`kittishape.run.scoring`), and a tracklet's ``track.json`` is written after its
last frame. Around the stream: the results folder (:mod:`kittishape.run.results`), the tables
(:mod:`kittishape.run.tables`), the settings (:mod:`kittishape.run.config`); the units of work
that drive it (:mod:`kittishape.run.sequence`).

Only ``ok`` frames change a tracklet's state.
"""

from __future__ import annotations

import time
import zlib
from collections import defaultdict, deque
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kittishape import progress
from kittishape.datasets.kitti_tracking import KittiTrackingSequence
from kittishape.errors import BadScanError, NoTracksError, UserError
from kittishape.methods import Completion, CompletionMethod
from kittishape.progress import Say, print_message
from kittishape.run.batches import Entry, batches, frame_entries
from kittishape.run.config import (
    PipelineConfig,
    data_identity,
    load_method,
    resolve_weights,
    resolved,
    rows_digest,
)
from kittishape.run.records import record, write_output
from kittishape.run.results import ResultsFolder, RunSummary
from kittishape.run.scoring import TrackletScores
from kittishape.run.tables import write_tables
from kittishape.tracking.extent import TrackletLengths, measure_frames
from kittishape.tracking.frames import NormalisedFrame, crop_boxes, degenerate, normalise_crop
from kittishape.tracking.tracklets import Tracklet, build_tracklets, repeated_rows

FIGURE_THREADS = 2  # threads computing a stream's figures (by tracklet), with overlap
FIGURE_BACKLOG = 512  # figure tasks that may wait before the stream waits for them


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


def _seed_of(*parts: object) -> int:
    return zlib.crc32("/".join(str(p) for p in parts).encode())


class CompletionPipeline:
    """Runs one method over one sequence and writes the results folder (see module docstring).

    Args:
        method: a ready method (else built from ``cfg``, loading weights once).
        strict: a bad scan is an error instead of a ``bad_scan`` row.
        say: where notes and warnings go, ``say(kind, message)`` with kind ``note`` or
            ``warning`` [default: stderr]; notes are not sent when ``quiet``.
        lock: take the results folder's lock in :meth:`run` (a batch run holds it itself).
        tracklets: the sequence's tracklets if this process has built them already for the
            same config (else read and built on first use).
    """

    OVERLAP = True  # the default of ``overlap`` (see :meth:`stream`)

    def __init__(self, cfg: PipelineConfig, quiet: bool = False, overwrite: bool = False,
                 method: CompletionMethod | None = None, strict: bool = False,
                 say: Say | None = None, lock: bool = True,
                 tracklets: list[Tracklet] | None = None) -> None:
        self.cfg, self.quiet, self.overwrite, self.strict = cfg, quiet, overwrite, strict
        self.seq = KittiTrackingSequence(Path(cfg.root), cfg.split, cfg.seq)
        self.folder = ResultsFolder(Path(cfg.out) / self.seq.name)
        self.out_dir = self.folder.out_dir
        self._method = method
        self._say = say or print_message
        self._lock = lock
        self._tracklets = tracklets
        self.label = f"{self.seq.name} {cfg.method}"  # the progress bar's label
        self.bars = True  # False: no progress bar even on a terminal (a Dask worker)
        self.overlap = self.OVERLAP  # False: read, complete and write here, one by one
        self.skipped = 0  # finished tracklets that prepare() found
        self.repeated_rows = 0  # track rows overruled by a later row of their (frame, id)
        self._tracks_sha256: str | None = None  # of the rows read (the data's identity)
        self._state: str | None = None  # what check() said of the results folder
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
            if lock is not None and lock.stale_note():
                self.note(lock.stale_note())
            pending = self.prepare()
            try:
                stats = self.stream(pending)
            except (UserError, KeyboardInterrupt) as e:
                self.finish_after_error(str(e) or type(e).__name__)
                raise
            return self.finish(stats)

    def check(self) -> str:
        """Read the tracks, build the method and check the output folder, writing nothing
        (:meth:`ResultsFolder.check`: what :meth:`prepare` will do there)."""
        _ = self.tracklets
        method = self.method  # fail on bad weights before touching the output folder
        want = method.input_points
        if want is not None and want != self.cfg.crop.n_points:
            raise UserError(f"--points {self.cfg.crop.n_points} does not match the network's "
                            f"{want} input points (leave --points out to use the network's)")
        self._state = self.folder.check(self.identity(), self.overwrite)
        return self._state

    def identity(self) -> dict:
        """The run's identity: the settings' (:meth:`PipelineConfig.identity`) and the data's
        (:func:`~kittishape.run.config.data_identity`)."""
        if self._tracks_sha256 is None:
            self._tracks_sha256 = rows_digest(self.seq.tracks(self.cfg.tracks))
        d = self.cfg.identity(resolve_weights(self.cfg)[1])
        d["data"] = data_identity(self.seq, self._tracks_sha256)
        return d

    def prepare(self) -> list[Tracklet]:
        """:meth:`check` (unless done), then set up the output folder; returns the tracklets
        not finished yet."""
        state = self._state or self.check()
        tracklets = self.tracklets
        self.folder.prepare(self.identity(), resolved(self.cfg), self.method.config(),
                            self.cfg.batch_size, self.overwrite, state)
        pending = [t for t in tracklets if not self.folder.finished(t, self.warn)]
        done = len(tracklets) - len(pending)
        if done:
            self.note(f"{self.seq.name}: {done} finished tracklet(s) skipped")
        for t in pending:
            if len(t.rows) == 1:
                self.note(f"{self.seq.name}: tracklet {t.key} has one frame (no consistency "
                          "pair)")
        if self.repeated_rows:  # once per run: a worker that rebuilds the tracklets is silent
            self.warn(f"{self.seq.name}: {self.repeated_rows} duplicate (frame, track id) "
                      f"row(s) in the tracks ({self.seq.tracks_source(self.cfg.tracks)}): the "
                      "last row of each pair is used")
        self.skipped = done
        return pending

    def stream(self, tracklets: list[Tracklet]) -> StreamStats:
        """Complete the given (pending) tracklets frame by frame; each one's ``track.json`` is
        written after its last frame.

        Three stages per frame, in order: read + crop (:meth:`_read_crop`), the method
        (:meth:`_complete`, this thread), writes + figures (:meth:`_write_frame`: PLYs, CD to
        truth, consistency pairs, fidelity, finished tracklets' ``track.json``). With
        ``overlap`` (the default) the figures run on helper threads, and for a method with
        ``capabilities.io_threads`` (one whose steps leave the GIL for long: the network) the
        first and last stage too, one frame ahead and behind the method, so that reading,
        cropping and writing are never what it waits for; beside a Python-bound method such
        threads would only contend for the GIL, so it does them itself. Each stage still
        takes the frames in order on one thread, and every random draw is seeded by (seed,
        sequence, tracklet, frame), so the outputs are the serial ones, byte for byte.
        """
        t0 = time.perf_counter()
        self.timings = defaultdict(float)
        self.lengths: dict[str, TrackletLengths] = {}  # by tracklet: its frames' car lengths
        by_frame, records, last_frame = self._index_frames(tracklets)
        method = self.method
        states = {t.key: method.new_state(_seed_of(self.cfg.seed, self.seq.seq, t.key))
                  for t in tracklets}
        gt = {t.track_id: self.seq.ground_truth_shape(t.track_id) for t in tracklets}
        ego = self.seq.ego_poses()
        scores = {t.key: TrackletScores(gt.get(t.track_id)) for t in tracklets}
        ends: dict[int, list[Tracklet]] = defaultdict(list)
        for t in tracklets:
            if t.key in last_frame:
                ends[last_frame[t.key]].append(t)
        stats = StreamStats(tracklets=len(tracklets))
        frames_sorted = sorted(by_frame)
        n_fig = FIGURE_THREADS if self.overlap else 1
        # reading and writing on threads of their own
        io = self.overlap and method.capabilities.io_threads
        pools = ([ThreadPoolExecutor(1, thread_name_prefix=f"kittishape-{n}")
                  if self.overlap and (io or n.startswith("figures")) else _Inline()
                  for n in ("read", "write", *(f"figures{i}" for i in range(n_fig)))])
        reader, writer, fig_pools = pools[0], pools[1], pools[2:]
        # a network's batches of one frame side by side, one torch thread each: no thread
        # barriers inside the ops (whose waits cost the most on a shared machine)
        steppers = None
        if self.overlap and method.capabilities.concurrent_steps:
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
                    writes.append(writer.submit(self._write_frame, done, records, ego, scores,
                                                ends.get(frame, []), shard, figs))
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
                self.folder.write_track(t, records[t.key])
        stats.scans_read = len(frames_sorted) - stats.bad_scans
        self.timings["stream_s"] = time.perf_counter() - t0
        stats.timings = dict(self.timings)
        return stats

    def finish(self, stats: StreamStats | None = None, error: str | None = None) -> RunSummary:
        """Write frames.csv, consistency.csv and refined_tracks.txt from every finished
        tracklet, then run.json (``complete: false`` and the error if the run stopped)."""
        stats = stats or StreamStats()
        t0 = time.perf_counter()
        n_rows = write_tables(self.folder, self.tracklets)
        timings = dict(stats.timings)
        timings["tables_s"] = time.perf_counter() - t0
        n_scans = max(stats.scans_read, 1)
        timings["read_crop_ms_per_scan"] = (
            1e3 * (timings.get("read_s", 0.0) + timings.get("crop_s", 0.0)) / n_scans)
        done = self.skipped
        summary = RunSummary(self.out_dir, len(self.tracklets), done, stats.frames_completed,
                             n_rows, timings, stats.bad_scans, error is None)
        self.folder.write_run_json(
            {"complete": error is None, "error": error, "tracklets": summary.tracklets,
             "skipped_finished": done, "frames_completed": stats.frames_completed,
             "scans_read": stats.scans_read, "bad_scans": stats.bad_scans,
             "timings": timings})
        return summary

    def finish_after_error(self, error: str) -> None:
        """Best effort after a failure mid-run: tables of what finished, so no folder holds
        track.json files that frames.csv does not list."""
        try:
            if self.folder.has_config():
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
        min_score = cfg.min_score_for_tracks()
        tls = build_tracklets(rows, cfg.classes, min_score, cfg.max_gap, cfg.frames)
        self.repeated_rows = repeated_rows(rows, cfg.classes, cfg.frames)
        self._tracks_sha256 = rows_digest(rows)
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

    # ---------------------------------------------------------------------------- the stream
    def _index_frames(self, tracklets: list[Tracklet]):
        have_scan = set(self.seq.scan_frames)
        # a network's batches as the whole sequence's (kittishape.run.batches)
        by_frame = frame_entries(tracklets, self.tracklets, have_scan,
                                 self.method.capabilities.network)
        records: dict[str, list[dict]] = {t.key: [] for t in tracklets}
        missing: set[int] = set()
        for t in tracklets:
            for r in t.rows:
                if r.frame not in have_scan:
                    missing.add(r.frame)
                    records[t.key].append(record(t, r, "no_scan", 0))
        if missing:
            m = sorted(missing)
            self.note(f"{self.seq.name}: {len(m)} tracked frame(s) have no scan on disk "
                      f"({_ranges(m)}); processed the {len(by_frame)} that exist")
        last_frame = {t.key: max(r.frame for r in t.rows if r.frame in have_scan)
                      for t in tracklets if any(r.frame in have_scan for r in t.rows)}
        return by_frame, records, last_frame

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

    def _read_crop(self, frame: int, items: list[Entry], records: dict, write: bool = True
                   ) -> tuple[list[tuple[Tracklet, NormalisedFrame, bool]], int]:
        """Read one frame's scan and crop its boxes; returns the crops to complete (with
        whether this stream holds their tracklet: :mod:`kittishape.run.batches`) and 1 for a
        bad scan (0 otherwise). Held boxes that are not completed get their record here,
        unless ``write=False`` (an offline method's earlier passes: the states only)."""
        cfg = self.cfg
        held = [(tl, row) for tl, row, mine in items if mine]
        t = time.perf_counter()
        try:
            scan = self.seq.scan(frame)  # (N, 4): the crops read x, y, z
        except BadScanError as e:
            if not write:
                return [], 0  # recorded (and warned about) in the last pass
            if self.strict:
                raise UserError(f"{e} (--strict)") from None
            self.warn(f"{self.seq.name} frame {frame}: bad scan, {e.reason}; recorded as "
                      f"bad_scan for {len(held)} track(s)")
            for tl, row in held:
                records[tl.key].append(record(tl, row, "bad_scan", 0, e.reason))
            return [], 1
        self.timings["read_s"] += time.perf_counter() - t
        t = time.perf_counter()
        ready: list[tuple[Tracklet, NormalisedFrame, bool]] = []
        boxes = []
        for tl, row, mine in items:  # a box too small to normalise is a status, not a crop
            why = degenerate(row)
            if why is None:
                boxes.append((tl, row, mine))
            elif write and mine:
                records[tl.key].append(record(tl, row, "bad_box", 0, why))
        crops = crop_boxes(scan, [row for _, row, _ in boxes], self.seq.calib, cfg.crop)
        nfs = [normalise_crop(crop, row, cfg.crop, tl.key, np.random.default_rng(
            _seed_of(cfg.seed, self.seq.seq, tl.key, frame)))
            for (tl, row, _), crop in zip(boxes, crops)]
        if cfg.extent is not None:  # this thread alone touches the lengths, in frame order
            measure_frames(scan, nfs, self.seq.calib, cfg.extent, self.lengths,
                           causal=self.method.passes == 1)
        for (tl, row, mine), nf in zip(boxes, nfs):
            if len(nf.points):
                ready.append((tl, nf, mine))
            elif write and mine:
                records[tl.key].append(record(tl, row, "too_few_points", nf.n_observed))
        self.timings["crop_s"] += time.perf_counter() - t
        return ready, 0

    def _complete(self, ready: list[tuple[Tracklet, NormalisedFrame, bool]], states: dict,
                  steppers=None) -> list[tuple[Tracklet, NormalisedFrame, Completion]]:
        """Run the method on one frame's crops, in batches of ``batch_size`` (the rows of
        tracklets this stream does not hold take fresh states; their outputs are dropped).

        ``steppers``: a pool of single-threaded workers (see :meth:`stream`): the batches run
        there, side by side, a one-batch frame's too (one torch thread beat two at the small
        batches, where the pool's wake-ups cost more than the second core gives)."""
        chunks = batches(ready, self.cfg.batch_size)
        rows = [([states[tl.key] if mine else self.method.new_state(0) for tl, _, mine in c],
                 [nf for _, nf, _ in c]) for c in chunks]
        t = time.perf_counter()
        if steppers is not None:
            jobs = [steppers.submit(_step_one_thread, self.method, st, nfs) for st, nfs in rows]
            comps = [j.result() for j in jobs]
        else:
            comps = [self.method.step(st, nfs) for st, nfs in rows]
        self.timings["method_s"] += time.perf_counter() - t
        return [(tl, nf, comp) for c, cs in zip(chunks, comps)
                for (tl, nf, mine), comp in zip(c, cs) if mine]

    def _write_frame(self, done: list[tuple[Tracklet, NormalisedFrame, Completion]],
                     records: dict, ego: np.ndarray | None, scores: dict[str, TrackletScores],
                     ending: list[Tracklet], shard: dict, figs: deque[Future]) -> None:
        """Write one frame's outputs; hand each record's figures, and the ``track.json`` of
        the tracklets whose last frame this is, to the tracklet's figure thread."""
        t = time.perf_counter()
        for tl, nf, comp in done:
            rec, points, observed = write_output(self.folder.track_dir(tl), tl, nf, comp,
                                                 self.seq.calib, ego, self.cfg.extent)
            records[tl.key].append(rec)
            figs.append(shard[tl.key].submit(self._score, scores[tl.key], rec, points,
                                             observed, comp.points, nf.scale, tl))
        for tl in ending:
            figs.append(shard[tl.key].submit(self.folder.write_track, tl, records[tl.key]))
        self.timings["write_s"] += time.perf_counter() - t

    def _score(self, scores: TrackletScores, rec: dict, points: np.ndarray,
               observed: np.ndarray, output: np.ndarray, scale: float, tl: Tracklet) -> None:
        t = time.perf_counter()
        scores.add(rec, points, observed, output, scale, tl.track_id, tl.key)
        self.timings["figures_s"] += time.perf_counter() - t


# -------------------------------------------------------------------------------- helpers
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


def _ranges(frames: list[int]) -> str:
    """[0,1,2,5,7,8] → '0–2, 5, 7–8'."""
    out, start = [], frames[0]
    for a, b in zip(frames, [*frames[1:], None]):
        if b != a + 1:
            out.append(f"{start}" if start == a else f"{start}–{a}")
            start = b
    return "frames " + ", ".join(out)
