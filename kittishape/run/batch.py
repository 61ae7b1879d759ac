"""Batch runs: many sequences, serially or on a Dask cluster, surviving bad data and crashes.

:func:`run_batch` is what ``kittishape complete`` runs, for one sequence or fifty:

1. check ``--scheduler`` (:mod:`kittishape.run.scheduler`) and cap ``--workers``
   (:mod:`kittishape.run.limits`), take the results folder's lock (:mod:`kittishape.run.lock`)
   and load the method once;
2. :func:`_plan`: per sequence, read calib and tracks and check its folder; then write every
   ``config.json`` and cut the tracklets into *groups* of about ``group_frames`` box-frames (a
   long sequence becomes several units of work; a short one is one). A sequence whose calib or
   tracks cannot be read fails here, in one line, and the others go on; a results folder that
   cannot take the run (other settings, a file in the way, a corrupt config.json) stops the run
   before anything is written;
3. :func:`_execute_serial` or :func:`_execute_dask`: stream every group's pending tracklets,
   then finish each sequence (tables from its ``track.json`` files, ``run.json``);
4. :func:`write_summary`: one row per sequence in ``OUT/summary.csv``, from the files on disk.

Serial and distributed runs execute the same groups with the same functions, so their outputs are
identical, byte for byte (serial runs never import Dask). Groups are fixed by the tracklets alone
(not by what is left to do), and each batches a frame's crops in the rows the whole sequence
gives them (:mod:`kittishape.run.batches`), so neither the groups nor a resume move a byte. With
``--workers N`` the tasks go to a Dask ``LocalCluster`` of N processes on 127.0.0.1; with
``--scheduler tcp://HOST:PORT`` to an existing cluster, whose workers must see the KITTI root,
the weights and the results folder at the same paths (docs/batch.md). Each worker process
builds the method (loads the network) once and keeps it for all its tasks.
"""

from __future__ import annotations

import re
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

from kittishape.datasets.kitti_tracking import check_root
from kittishape.errors import NoTracksError, UserError
from kittishape.formats.atomic import remove_stale_temps
from kittishape.formats.kitti import velodyne_dir
from kittishape.methods import CompletionMethod
from kittishape.progress import Say, print_message
from kittishape.run.config import PipelineConfig, load_method, resolve_weights
from kittishape.run.limits import cap_workers
from kittishape.run.pipeline import StreamStats
from kittishape.run.results import RunSummary
from kittishape.run.scheduler import (
    CONNECT_TIMEOUT_S,
    check_scheduler,
    parse_scheduler,
    quiet_shutdown,
)
from kittishape.run.sequence import (
    FolderError,
    SequencePlan,
    check_sequence,
    plan_sequence,
    stream_tracklets,
)
from kittishape.run.sequence import finish_sequence as _finish
from kittishape.run.tables import write_summary
from kittishape.tracking.tracklets import Tracklet

EMBEDDED_DEFAULT_SEQS = (17,)  # what ``--seq all`` means with no KITTI root


# ---------------------------------------------------------------------------------- sequences
def parse_seqs(spec: str, available: Callable[[], list[int]]) -> list[int]:
    """``12``, ``0-20``, ``1,4,12`` (and mixes such as ``1,4-6``) or ``all`` → sorted sequence
    numbers; ``available()`` lists the sequences ``all`` stands for."""
    s = str(spec).strip().lower()
    if s == "all":
        seqs = sorted(set(available()))
        if not seqs:
            raise UserError("--seq all: no sequences with velodyne scans found")
        return seqs
    out: set[int] = set()
    for part in s.split(","):
        m = re.fullmatch(r"\s*(\d{1,4})\s*(?:-\s*(\d{1,4})\s*)?", part)
        if m is None:
            raise UserError(f"--seq {spec!r}: expected a number (12), a range (0-20), a list "
                            "(1,4,12) or all")
        a = int(m.group(1))
        b = int(m.group(2)) if m.group(2) is not None else a
        if b < a:
            raise UserError(f"--seq {spec!r}: range {a}-{b} runs backwards")
        out.update(range(a, b + 1))
    return sorted(out)


def available_sequences(root: Path, split: str = "training") -> list[int]:
    """Sequences with at least one scan under ``root/split/velodyne/SSSS/``."""
    base = velodyne_dir(root, split)
    if not base.is_dir():
        return []
    return sorted(int(d.name) for d in base.iterdir()
                  if re.fullmatch(r"\d{4}", d.name) and d.is_dir() and any(d.glob("*.bin")))


def sequences_of(root: Path, split: str, spec: str) -> list[int]:
    """The sequences ``spec`` names (:func:`parse_seqs`) in a KITTI root, each checked to have
    its velodyne folder (UserError: the root, the split or a sequence is missing)."""
    check_root(root, split)
    seqs = parse_seqs(spec, lambda: available_sequences(root, split))
    absent = [s for s in seqs if not velodyne_dir(root, split, s).is_dir()]
    if absent:
        listed = ", ".join(f"{s:04d}" for s in absent[:5]) + (", ..." if len(absent) > 5 else "")
        raise UserError(f"sequence {listed} not found: no folder "
                        f"{velodyne_dir(root, split, absent[0])}"
                        + (f" (and {len(absent) - 1} more)" if len(absent) > 1 else ""))
    return seqs


# ------------------------------------------------------------------------------ the work units
@dataclass
class BatchOptions:
    workers: int = 1  # > 1: a Dask LocalCluster of this many processes
    scheduler: str | None = None  # tcp://HOST:PORT of an existing Dask scheduler
    strict: bool = False  # a bad scan fails its sequence instead of being recorded
    overwrite: bool = False
    quiet: bool = False
    group_frames: int = 4000  # box-frames per unit of work (0: one unit per sequence)


@dataclass
class SeqOutcome:
    """How one sequence went (``status``: done, failed or no_tracks)."""

    seq: int
    status: str
    error: str = ""
    summary: RunSummary | None = None
    seconds: float = 0.0

    @property
    def name(self) -> str:
        return f"{self.seq:04d}"


@dataclass
class _Plan:
    index: int
    cfg: PipelineConfig
    groups: list[list[str]]  # tracklet keys of each unit of work (pending ones only)
    frames: list[int]  # pending box-frames of each group (for the progress bar)
    seq: SequencePlan
    stats: StreamStats = field(default_factory=StreamStats)
    errors: list[str] = field(default_factory=list)
    left: int = 0
    started: float = 0.0


@dataclass
class GroupResult:
    """What a unit of work sends back: counts, the first error, and its messages."""

    stats: StreamStats
    error: str | None
    messages: list[tuple[str, str]]
    pid: int
    method_loads: int


@dataclass
class BatchResult:
    out: Path
    outcomes: list[SeqOutcome]
    seconds: float
    engine: str
    method_loads: dict[int, int] = field(default_factory=dict)  # per process id (Dask)

    summary_error: str | None = None  # summary.csv could not be written

    @property
    def failed(self) -> list[SeqOutcome]:
        return [o for o in self.outcomes if o.status == "failed"]

    @property
    def ok(self) -> bool:
        """Every sequence done and the summary written (the exit status 0)."""
        return not self.failed and self.summary_error is None

    def summary_problem(self) -> str | None:
        """The summary's write error, unless a failed sequence's line already gave its cause
        (a full disk fails the sequence, then its summary: one line says it)."""
        err = self.summary_error
        if err is None:
            return None
        cause = err[err.rfind("("):] if err.endswith(")") else err
        return None if any(o.error.endswith(cause) for o in self.failed) else err


def group_tracklets(tracklets: list[Tracklet], group_frames: int) -> list[list[str]]:
    """Cut tracklets (in order) into groups of about ``group_frames`` box-frames each."""
    if group_frames <= 0:
        return [[t.key for t in tracklets]]
    groups: list[list[str]] = [[]]
    n = 0
    for t in tracklets:
        if n >= group_frames:
            groups.append([])
            n = 0
        groups[-1].append(t.key)
        n += len(t.rows)
    return groups


# --------------------------------------------------------------------- per-process method cache
_METHODS: dict[tuple, CompletionMethod] = {}
_METHODS_LOCK = threading.Lock()
_LOADS = 0


def cached_method(cfg: PipelineConfig) -> CompletionMethod:
    """The run's method, built once per process (a Dask worker loads the network once)."""
    global _LOADS
    weights, sha = resolve_weights(cfg)
    # everything load_method reads: a cached method must behave as a fresh one would
    key = (cfg.method, str(weights), sha, cfg.precision, cfg.n_out, cfg.batch_size, cfg.offline,
           cfg.pose_refine)
    with _METHODS_LOCK:
        m = _METHODS.get(key)
        if m is None:
            m = _METHODS[key] = load_method(cfg)
            _LOADS += 1
        return m


def run_group(cfg: PipelineConfig, keys: list[str], strict: bool, weights_sha256: str | None,
              quiet: bool = True, label: str | None = None, say: Say | None = None,
              tracklets: list[Tracklet] | None = None) -> GroupResult:
    """One unit of work: stream the given tracklets of one sequence (in any process).

    With ``say`` None (a Dask worker) messages are sent back in the result and no progress
    bar is drawn; otherwise they go to ``say`` as they come, with a bar labelled ``label``.
    ``tracklets``: the sequence's, when the caller (in this process) has them already.
    """
    import os

    messages: list[tuple[str, str]] = []
    sink = say or (lambda kind, msg: messages.append((kind, msg)))
    stats, error = StreamStats(), None
    try:
        if resolve_weights(cfg)[1] != weights_sha256:
            raise UserError(f"the weights at {cfg.weights} differ from the ones the run "
                            "started with (a worker sees another file?)")
        stats = stream_tracklets(cfg, keys, cached_method(cfg), strict, sink, quiet, label,
                                 bars=say is not None, tracklets=tracklets)
    except UserError as e:
        error = str(e)
    return GroupResult(stats, error, messages, os.getpid(), _LOADS)


def finish_sequence(cfg: PipelineConfig, stats: StreamStats, error: str | None, skipped: int,
                    tracklets: list[Tracklet] | None = None
                    ) -> tuple[RunSummary | None, str | None]:
    """Write a sequence's tables and run.json (in any process); returns the summary, or the
    error that stopped it. ``tracklets``: as for :func:`run_group`."""
    try:
        return _finish(cfg, stats, error, skipped, tracklets), None
    except UserError as e:
        return None, str(e)


# ---------------------------------------------------------------------------------- the driver
def run_batch(base: PipelineConfig, seqs: list[int], opts: BatchOptions,
              points: int | None = None, say: Say = print_message) -> BatchResult:
    """Complete every sequence in ``seqs`` into ``base.out`` (see the module docstring).

    Args:
        base: the settings shared by every sequence (its ``seq`` is replaced).
        points: input points per frame; None: the network's (``temporal``), else 2048.

    Raises:
        UserError: for problems with the run as a whole (results folder, lock, weights,
            options, no tracks in any sequence); a sequence's own problems are outcomes.
    """
    from kittishape.run.lock import RunLock

    t0 = time.perf_counter()
    out = Path(base.out)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out} is a file, not a folder")
    if opts.scheduler and opts.workers > 1:
        raise UserError("give --workers (a local cluster) or --scheduler (an existing one), "
                        "not both")
    if opts.scheduler:
        parse_scheduler(opts.scheduler)  # a bad address: a usage error before any work
    if opts.workers > 1:  # one worker process per core, as many as the memory holds
        n, line = cap_workers(opts.workers, base.batch_size)
        if line:
            say("warning", line)
        opts = replace(opts, workers=n)
    weights, sha = resolve_weights(base)
    if weights is not None:
        base = replace(base, weights=str(weights))
    method = cached_method(base)  # bad weights: a usage error before any work
    if method.capabilities.io_threads and not opts.quiet:
        # the printed summary's pandas while the network runs, not after (the tables
        # need none)
        _import_in_background("pandas")
    base = replace(base, crop=replace(base.crop, n_points=points or method.input_points or 2048))
    if opts.scheduler:  # nothing answers, or not Dask: refused before anything is written
        check_scheduler(opts.scheduler)
    with RunLock(out) as lock:
        if lock.stale_note() and not opts.quiet:
            say("note", lock.stale_note())
        remove_stale_temps(out, recursive=False, name="summary.csv")  # a killed run's
        outcomes: dict[int, SeqOutcome] = {}
        plans = _plan(base, seqs, opts, method, say, outcomes)
        if not plans and outcomes and all(o.status == "no_tracks" for o in outcomes.values()):
            first = outcomes[seqs[0]]
            raise NoTracksError(first.error if len(seqs) == 1 else
                                f"no tracks in any of the {len(seqs)} sequences "
                                f"(first: {first.error})")
        loads: dict[int, int] = {}
        if opts.workers > 1 or opts.scheduler:
            engine = _execute_dask(plans, opts, sha, say, outcomes, loads)
        else:
            engine = "serial"
            _execute_serial(plans, opts, sha, say, outcomes)
        result = BatchResult(out, [outcomes[s] for s in seqs], time.perf_counter() - t0, engine,
                             loads)
        try:
            write_summary(result)
        except UserError as e:  # a full disk: the sequences' own outcomes stand
            result.summary_error = str(e)
    return result


def _import_in_background(*modules: str) -> None:
    """Import modules on a daemon thread: worth it beside a method that leaves the GIL for
    long (the network); beside a Python-bound one the import only competes for the GIL."""
    import importlib

    def load() -> None:
        for m in modules:
            try:
                importlib.import_module(m)
            except Exception:  # the import where it is used reports it
                return

    threading.Thread(target=load, name="kittishape-import", daemon=True).start()


def _plan(base: PipelineConfig, seqs: list[int], opts: BatchOptions, method: CompletionMethod,
          say: Say, outcomes: dict[int, SeqOutcome]) -> list[_Plan]:
    """Every sequence's data read and results folder checked, then (only if every folder may
    take the run: a refused run writes nothing) the folders set up and the units cut."""
    checked = []
    for s in seqs:
        cfg = replace(base, seq=s)
        try:  # the sequence's own data: calib, tracks (a failure here fails this sequence);
            # its output folder (settings guard, --overwrite): a problem there stops the run
            checked.append((cfg, check_sequence(cfg, method, opts.quiet, opts.overwrite,
                                                opts.strict, say)))
        except FolderError:
            raise
        except NoTracksError as e:
            outcomes[s] = SeqOutcome(s, "no_tracks", str(e))
            if not opts.quiet:
                say("note", f"{e}: nothing to complete")
        except UserError as e:
            outcomes[s] = SeqOutcome(s, "failed", str(e))
            say("error", f"sequence {s:04d} failed: {e}")
    plans = []
    for cfg, p in checked:
        sp = plan_sequence(cfg, method, opts.quiet, opts.overwrite, opts.strict, say, p)
        groups, frames = [], []
        rows = {t.key: len(t.rows) for t in sp.tracklets}
        for g in group_tracklets(sp.tracklets, opts.group_frames):
            keys = [k for k in g if k in sp.pending]
            if keys:
                groups.append(keys)
                frames.append(sum(rows[k] for k in keys))
        plans.append(_Plan(len(plans), cfg, groups, frames, sp, left=len(groups)))
    return plans


def _outcome(plan: _Plan, summary: RunSummary | None, finish_error: str | None, say: Say,
             seconds: float) -> SeqOutcome:
    errors = plan.errors + ([finish_error] if finish_error else [])
    seq = plan.cfg.seq
    if errors:
        say("error", f"sequence {seq:04d} failed: {errors[0]}")
        return SeqOutcome(seq, "failed", errors[0], summary, seconds)
    return SeqOutcome(seq, "done", "", summary, seconds)


def _execute_serial(plans: list[_Plan], opts: BatchOptions, sha: str | None, say: Say,
                    outcomes: dict[int, SeqOutcome]) -> None:
    for plan in plans:
        t0 = time.perf_counter()
        for g, keys in enumerate(plan.groups):
            label = plan.seq.label
            if len(plans) > 1:
                label = f"{plan.cfg.seq:04d} ({plan.index + 1}/{len(plans)}) {plan.cfg.method}"
            if len(plan.groups) > 1:
                label += f" group {g + 1}/{len(plan.groups)}"
            # the plan read this sequence's tracks and built its tracklets: not again here
            res = run_group(plan.cfg, keys, opts.strict, sha, quiet=opts.quiet, label=label,
                            say=say, tracklets=plan.seq.tracklets)
            plan.stats = plan.stats.add(res.stats)
            if res.error:
                plan.errors.append(res.error)
                break  # the sequence failed: finish what is done, go on with the next one
        summary, err = finish_sequence(plan.cfg, plan.stats, plan.errors[0] if plan.errors
                                       else None, plan.seq.skipped,
                                       plan.seq.tracklets)
        outcomes[plan.cfg.seq] = _outcome(plan, summary, err, say, time.perf_counter() - t0)


def _execute_dask(plans: list[_Plan], opts: BatchOptions, sha: str | None, say: Say,
                  outcomes: dict[int, SeqOutcome], loads: dict[int, int]) -> str:
    """The same units of work as the serial path, on a Dask cluster (local or existing)."""
    import logging
    import warnings

    from dask.distributed import Client, LocalCluster, as_completed

    from kittishape import progress

    cluster = client = None
    try:
        if opts.scheduler:
            address = opts.scheduler
            engine = f"dask scheduler {opts.scheduler}"
        else:
            with warnings.catch_warnings():  # "port 8787 in use": its health page moves
                warnings.filterwarnings("ignore", message="Port .* is already in use")
                cluster = LocalCluster(n_workers=opts.workers, threads_per_worker=1,
                                       processes=True, host="127.0.0.1", dashboard_address=None,
                                       silence_logs=logging.ERROR)
            address = cluster.scheduler_address
            engine = f"dask LocalCluster, {opts.workers} workers"
        try:  # one path from here on: a client of the scheduler at that address
            client = Client(address, timeout=CONNECT_TIMEOUT_S)
        except (OSError, TimeoutError, ValueError, TypeError) as e:
            raise UserError(f"cannot reach the Dask scheduler at {address} within "
                            f"{CONNECT_TIMEOUT_S:g} s ({e})") from None
        owner: dict[str, tuple[_Plan, str, int]] = {}
        futures = []
        for plan in plans:
            plan.started = time.perf_counter()
            for keys, n in zip(plan.groups, plan.frames):
                f = client.submit(run_group, plan.cfg, keys, opts.strict, sha, opts.quiet,
                                  pure=False, priority=-plan.index)
                owner[f.key] = (plan, "group", n)
                futures.append(f)
            if not plan.groups:
                f = client.submit(finish_sequence, plan.cfg, plan.stats, None,
                                  plan.seq.skipped, pure=False, priority=1)
                owner[f.key] = (plan, "finish", 0)
                futures.append(f)
        total = sum(sum(p.frames) for p in plans)
        label = f"{len(plans)} sequence(s), {engine}"
        with progress.bar(length=max(total, 1), label=label, quiet=opts.quiet) as bar:
            pending = as_completed(futures)
            for f in pending:
                plan, kind, n = owner.pop(f.key)
                if kind == "finish":
                    summary, err = f.result()
                    outcomes[plan.cfg.seq] = _outcome(plan, summary, err, say,
                                                      time.perf_counter() - plan.started)
                    continue
                res: GroupResult = f.result()
                loads[res.pid] = res.method_loads
                for k, msg in res.messages:
                    say(k, msg)
                bar.update(n)
                plan.stats = plan.stats.add(res.stats)
                if res.error:
                    plan.errors.append(res.error)
                plan.left -= 1
                if plan.left == 0:
                    ff = client.submit(finish_sequence, plan.cfg, plan.stats,
                                       plan.errors[0] if plan.errors else None,
                                       plan.seq.skipped, pure=False, priority=1)
                    owner[ff.key] = (plan, "finish", 0)
                    pending.add(ff)
        return engine
    finally:
        # our cluster's workers heartbeat until they are closed, and a heartbeat that meets the
        # closing scheduler logs a CommClosedError traceback: nothing is wrong by then
        with quiet_shutdown(client if cluster is not None else None):
            if client is not None:
                client.close()
            if cluster is not None:
                cluster.close()

