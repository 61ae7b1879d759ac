"""One sequence's units of work around the stream (:mod:`kittishape.run.pipeline`).

:func:`run_sequence` is the whole job for one sequence (the library's ``complete --seq S``). A
batch run (:mod:`kittishape.run.batch`) calls one function per unit of work instead, each in
any process: :func:`check_sequence` (tracks, the results folder checked: nothing written yet),
:func:`plan_sequence` (the results folder set up, what is left to do),
:func:`stream_tracklets` (some of the pending tracklets), :func:`finish_sequence` (tables,
``run.json``).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from kittishape.errors import UserError
from kittishape.methods import CompletionMethod
from kittishape.progress import Say
from kittishape.run.config import PipelineConfig, load_method
from kittishape.run.pipeline import CompletionPipeline, StreamStats
from kittishape.run.results import RunSummary
from kittishape.tracking.tracklets import Tracklet


def run_sequence(cfg: PipelineConfig, points: int | None = None, quiet: bool = True,
                 overwrite: bool = False, strict: bool = False) -> RunSummary:
    """Complete one sequence into ``cfg.out / SSSS`` (the whole job: the folder's lock, the
    stream, the tables); a rerun resumes. The library's ``kittishape complete --seq S``.

    Args:
        points: input points per frame [default: the method's input size (the network's),
            else ``cfg.crop.n_points``], as ``complete --points``.
    """
    method = load_method(cfg)
    n = points or method.input_points or cfg.crop.n_points
    cfg = replace(cfg, crop=replace(cfg.crop, n_points=n))
    return CompletionPipeline(cfg, quiet=quiet, overwrite=overwrite, strict=strict,
                              method=method).run()


@dataclass
class SequencePlan:
    """A sequence made ready by :func:`plan_sequence`."""

    tracklets: list[Tracklet]
    pending: set[str]  # keys of the tracklets left to do
    skipped: int  # finished tracklets found
    label: str  # the progress bar's


def check_sequence(cfg: PipelineConfig, method: CompletionMethod, quiet: bool, overwrite: bool,
                   strict: bool, say: Say) -> CompletionPipeline:
    """Read a sequence's calib and tracks (NoTracksError / UserError: this sequence fails),
    then check its results folder, writing nothing (FolderError: the run stops)."""
    p = CompletionPipeline(cfg, quiet=quiet, overwrite=overwrite, method=method,
                           strict=strict, say=say, lock=False)
    _ = p.tracklets
    try:
        p.check()
    except UserError as e:
        raise FolderError(str(e)) from None
    return p


def plan_sequence(cfg: PipelineConfig, method: CompletionMethod, quiet: bool, overwrite: bool,
                  strict: bool, say: Say, checked: CompletionPipeline | None = None
                  ) -> SequencePlan:
    """Set up a sequence's results folder and find what is left to do (UserError: the run
    stops); ``checked``: what :func:`check_sequence` returned for it (else it runs here)."""
    p = checked or check_sequence(cfg, method, quiet, overwrite, strict, say)
    try:
        pending = {t.key for t in p.prepare()}
    except UserError as e:
        raise FolderError(str(e)) from None
    return SequencePlan(p.tracklets, pending, p.skipped, p.label)


class FolderError(UserError):
    """A results folder that cannot take the run (other settings, a file in the way, a
    corrupt config.json): a usage error for the whole run, not one sequence's failure."""


def stream_tracklets(cfg: PipelineConfig, keys: list[str], method: CompletionMethod,
                     strict: bool, say: Say, quiet: bool = True, label: str | None = None,
                     bars: bool = True, tracklets: list[Tracklet] | None = None
                     ) -> StreamStats:
    """Stream the given tracklets of one sequence (pending ones, of a planned sequence)."""
    p = CompletionPipeline(cfg, quiet=quiet, method=method, strict=strict, say=say,
                           lock=False, tracklets=tracklets)
    p.bars = bars
    if label:
        p.label = label
    want = set(keys)
    return p.stream([t for t in p.tracklets if t.key in want])


def finish_sequence(cfg: PipelineConfig, stats: StreamStats, error: str | None, skipped: int,
                    tracklets: list[Tracklet] | None = None) -> RunSummary:
    """Write a sequence's tables and run.json from its finished tracklets."""
    p = CompletionPipeline(cfg, quiet=True, lock=False, tracklets=tracklets)
    p.skipped = skipped
    return p.finish(stats, error)
