"""The main job's commands: ``complete``, ``consistency``, ``report``."""

from __future__ import annotations

import sys
from pathlib import Path

import click
from kittishape.cli.options import Finite

from kittishape import settings
from kittishape.errors import UserError
from kittishape.methods import METHODS
from kittishape.run.limits import max_batch_size, max_points


class MethodChoice(click.Choice):
    """``--method``: the registry's names when the option is used (a method registered after
    the CLI was imported is a choice too)."""

    def __init__(self) -> None:
        super().__init__(sorted(METHODS))

    @property
    def choices(self) -> tuple[str, ...]:
        return tuple(sorted(METHODS))

    @choices.setter
    def choices(self, _value) -> None:  # click sets it once; the registry is the source
        pass


def _frames(_ctx, _param, value: str | None) -> tuple[int, int] | None:
    if value is None:
        return None
    try:
        a, b = value.split(":")
        lo, hi = int(a or 0), int(b) if b else 10**9
    except ValueError:
        raise click.BadParameter("expected A:B (frames A to B-1), e.g. 0:30") from None
    if hi <= lo:
        raise click.BadParameter("B must be greater than A")
    return lo, hi


@click.command()
@click.option("--seq", "seq_spec", required=True, metavar="SEQS",
              help="Sequence(s): 12 (0012), a range 0-20, a list 1,4,12, or 'all' (every "
                   "sequence with scans under the root; with no root, the embedded default).")
@click.option("--root", type=click.Path(path_type=Path), default=None,
              help="KITTI tracking root holding training/ and testing/ "
                   "[default: $KITTISHAPE_ROOT, else the embedded simulated sequences].")
@click.option("--split", type=click.Choice(["training", "testing"]), default="training",
              show_default=True)
@click.option("--tracks", default=None,
              help="AB3DMOT results (data_0 folder or SSSS.txt, or a trk_withid_0 folder), or "
                   "'gt' for label_02 [default: <root>/<split>/tracker/data_0].")
@click.option("--out", type=click.Path(path_type=Path), default=None,
              help="Results folder, one SSSS/ per sequence [default: results/<method>].")
@click.option("--method", type=MethodChoice(), default="temporal",
              show_default=True, help="Completion method (kittishape.methods.METHODS).")
@click.option("--weights", type=click.Path(path_type=Path), default=None,
              help="Network weights (.safetensors) [default: $KITTISHAPE_WEIGHTS, else the "
                   "shipped weights].")
@click.option("--batch-size", type=click.IntRange(1, max_batch_size()), default=2,
              show_default=True,
              help="Frames of concurrent tracklets completed per forward pass (batches run side "
                   "by side on the cores, one torch thread each; at most what this machine's "
                   "memory holds, ~12 MiB a row per core).")
@click.option("--min-score", type=Finite(), default=None,
              help="Keep tracks whose mean score reaches this [default: 3.24 for tracker "
                   "output, AB3DMOT's Car threshold; none for gt].")
@click.option("--frames", callback=_frames, default=None, metavar="A:B",
              help="Only frames A..B-1.")
@click.option("--class", "classes", multiple=True, default=("Car",), show_default=True,
              help="Object type(s) to complete.")
@click.option("--points", "n_points", type=click.IntRange(16, max_points()), default=None,
              help="Input points per frame (crops are resampled to this; at most what this "
                   "machine's memory holds) [default: the network's input size for temporal, "
                   "else 2048].")
@click.option("--margin", type=Finite(0), default=0.1, show_default=True,
              help="Box enlargement per side for cropping, metres.")
@click.option("--ground", type=Finite(0), default=0.1, show_default=True,
              help="Drop crop points less than this above the box bottom, metres (0 keeps).")
@click.option("--min-points", type=click.IntRange(1), default=5, show_default=True,
              help="Frames with fewer crop points are recorded, not completed.")
@click.option("--max-gap", type=click.IntRange(0), default=5, show_default=True,
              help="A track missing for more frames restarts its temporal state.")
@click.option("--precision", type=click.Choice(["fp32", "bf16"]), default="fp32",
              show_default=True, help="Network arithmetic (bf16 is faster on AMX CPUs).")
@click.option("--offline", is_flag=True,
              help="Batch mode: every frame's output draws on the whole tracklet (two passes; "
              "temporal: each frame starts from the tracklet's final memory; accumulate: all "
              "of its crops).")
@click.option("--pose-refine/--no-pose-refine", default=True, show_default=True,
              help="temporal: refine each box by ICP of its crop onto the network's coarse "
              "completion (yaw only for upright cars; docs/design.md).")
@click.option("--pose-gate/--no-pose-gate", default=True, show_default=True,
              help="temporal: keep the tracker's box for crops under 30 points, its heading "
              "under 50, and above those the network's ground-plane centre and the mean of "
              "the tracker's and the registration's headings; with --offline, smooth each "
              "tracklet's boxes forward and backward (docs/design.md, 'The pose gate'). "
              "--no-pose-gate: the registration's box as it is.")
@click.option("--box-extent/--no-box-extent", default=True, show_default=True,
              help="Grow each refined box's ends out to the car's points in the scan along its "
              "heading (a van in a car-sized box), its length the tracklet's median "
              "(docs/design.md, 'The boxes' length'); the length goes in frames.csv's ref_l. "
              "--no-box-extent: the tracker's length and the alignment's centre.")
@click.option("--workers", type=click.IntRange(1), default=1, show_default=True,
              help="Run sequences in parallel on a Dask LocalCluster of this many processes "
                   "(1: serial, no Dask); at most one per core and as many as the memory holds "
                   "(a line says so).")
@click.option("--scheduler", default=None, metavar="tcp://HOST:PORT",
              help="Send the work to an existing Dask cluster instead (docs/batch.md); one "
                   "that does not answer as Dask within 5 s is a usage error.")
@click.option("--group-frames", type=click.IntRange(0), default=4000, show_default=True,
              help="Cut a long sequence into units of work of about this many tracked boxes "
                   "(0: one unit per sequence).")
@click.option("--strict", is_flag=True,
              help="An unreadable or corrupt scan fails its sequence instead of being recorded "
                   "as bad_scan.")
@click.option("--overwrite", is_flag=True, help="Replace existing runs in the results folder.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--quiet", "-q", is_flag=True, help="No progress bar, notes or tables.")
def complete(seq_spec, root, split, tracks, out, method, weights, batch_size, min_score, frames,
             classes, n_points, margin, ground, min_points, max_gap, precision, offline,
             pose_refine, pose_gate, box_extent, workers, scheduler, group_frames, strict,
             overwrite, seed, quiet) -> None:
    """Complete every tracked car of one or many sequences, frame by frame.

    Writes OUT/SSSS/TTTT/FFFFFF.ply (normalised canonical frame), FFFFFF_velo.ply (velodyne
    frame), frames.csv, consistency.csv and refined_tracks.txt per sequence, and
    OUT/summary.csv. A bad scan is recorded (bad_scan) and the run goes on; a sequence that
    cannot be read fails and the others go on. Exit status: 0 all done, 1 a sequence failed,
    2 a usage error.
    """
    from kittishape.datasets.kitti_tracking import check_tracks
    from kittishape.run.batch import (
        EMBEDDED_DEFAULT_SEQS,
        BatchOptions,
        parse_seqs,
        run_batch,
        sequences_of,
    )
    from kittishape.run.config import PipelineConfig
    from kittishape.tracking.extent import ExtentConfig
    from kittishape.tracking.frames import CropConfig

    root = root or settings.root()
    if root is None:  # the embedded simulated sequences, generated on first use
        from kittishape.sim.embedded import embedded_root

        seqs = parse_seqs(seq_spec, lambda: list(EMBEDDED_DEFAULT_SEQS))
        root = embedded_root(seqs[0], quiet=quiet)
        for s in seqs[1:]:
            embedded_root(s, quiet=quiet)
    else:
        seqs = sequences_of(root, split, seq_spec)
    check_tracks(tracks)
    out = out or Path("results") / method
    cfg = PipelineConfig(
        seq=seqs[0], root=str(root), split=split, tracks=tracks, out=str(out), method=method,
        weights=str(weights) if weights else None, batch_size=batch_size, min_score=min_score,
        frames=frames, seed=seed, classes=tuple(classes), max_gap=max_gap, n_out=2048,
        precision=precision, offline=offline, pose_refine=pose_refine, pose_gate=pose_gate,
        crop=CropConfig(margin=margin, ground=ground, min_points=min_points),
        extent=ExtentConfig() if box_extent else None,
    )
    opts = BatchOptions(workers=workers, scheduler=scheduler, strict=strict, overwrite=overwrite,
                        quiet=quiet, group_frames=group_frames)
    result = run_batch(cfg, seqs, opts, points=n_points)
    if result.summary_problem():
        click.echo(f"kittishape: error: {result.summary_problem()}", err=True)
    done = [o for o in result.outcomes if o.summary is not None]
    if offline:  # dataset production: each sequence's fused shapes, meshes and scores too
        from kittishape.products.produce import fuse_after_complete

        for o in done:
            if o.summary.complete:
                fuse_after_complete(o.summary.out_dir, quiet,
                                    lambda m: click.echo(f"kittishape: warning: {m}", err=True))
    if not quiet:
        from kittishape.run.tables import format_summary_table, read_scores, scores_text

        text = scores_text(read_scores([o.summary.out_dir for o in done], method))
        if text:
            click.echo(text)
        click.echo(format_summary_table(result))
    completed = sum(o.summary.frames_completed for o in done)
    tracklets = sum(o.summary.tracklets for o in done)
    if len(seqs) == 1 and done:
        click.echo(f"{completed} frame(s) of {tracklets} tracklet(s) completed -> "
                   f"{done[0].summary.out_dir}")
    else:
        written = len(done) - sum(o.status == "failed" for o in done)
        click.echo(f"{written} of {len(seqs)} sequence(s) written, {len(result.failed)} "
                   f"failed; {completed} frame(s) of {tracklets} tracklet(s) completed -> {out} "
                   "(summary.csv)")
    if not result.ok:
        sys.exit(1)


@click.command()
@click.argument("run_dirs", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--seq", type=int, default=None, help="Sequence (if RUN_DIR holds several).")
@click.option("--save/--no-save", default=True, show_default=True,
              help="Rewrite consistency.csv in each run folder.")
def consistency(run_dirs, seq, save) -> None:
    """Recompute and print the inter-frame consistency (CD ×10⁴ per pair) and the fidelity of
    finished runs.

    RUN_DIR is a results folder (results/accumulate) or one sequence in it (results/raw/0012);
    give several to compare methods. Fidelity: observed crop → output (mean squared NN distance
    / box diagonal², ×10⁴); future: frame t+5's observed crop (its own box) → output of t.
    """
    from kittishape.run.tables import rescore

    scores = rescore(list(run_dirs), seq, save,
                     note=lambda msg: click.echo(f"kittishape: note: {msg}", err=True))
    click.echo(scores.text())


@click.command()
@click.argument("run_dirs", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--seq", type=int, default=None, help="Sequence (if RUN_DIR holds several).")
@click.option("--track", default=None,
              help="Track id (all its tracklets) or tracklet key (1954.1): the tracklet figure "
                   "[without: the scene figure; with --compare: the track most completed].")
@click.option("--frame", type=click.IntRange(0), default=None,
              help="Frame of the scene figure [default: the one with the most completed cars].")
@click.option("--compare", is_flag=True, help="RUN_DIRs are runs (methods) to show side by side "
                                              "on one track.")
@click.option("--frames", "n_frames", type=click.IntRange(1, 12), default=None,
              help="Frames shown as shapes [default: 5; 4 with --compare].")
@click.option("--out", type=click.Path(path_type=Path), default=None,
              help="PNG to write [default: RUN_DIR/SSSS/report/{scene_FFFFFF,track_ID,"
                   "compare_ID}.png].")
@click.option("--overwrite", is_flag=True, help="Replace an existing PNG.")
@click.option("--quiet", "-q", is_flag=True, help="No notes.")
def report(run_dirs, seq, track, frame, compare, n_frames, out, overwrite, quiet) -> None:
    """Draw a finished run as a PNG: a tracklet (observed vs completed shapes, tracker vs
    refined boxes, per-frame points / consistency / fidelity / CD to truth), the scene at a
    frame (bird's-eye view, every completed car over the scan), or with --compare several runs
    on one track."""
    from kittishape.figures.report import report_dirs, write_report

    if compare and len(run_dirs) < 2:
        raise UserError("--compare needs two or more RUN_DIRs")
    if not compare and len(run_dirs) > 1:
        raise UserError(f"{len(run_dirs)} RUN_DIRs given: one, or several with --compare")
    if frame is not None and (compare or track is not None):
        raise UserError("--frame is for the scene figure (without --track or --compare)")
    path, what, notes = write_report(report_dirs(list(run_dirs), seq), track, frame, compare,
                                     n_frames, out, overwrite)
    if not quiet:
        for n in notes:
            click.echo(f"kittishape: note: {n}", err=True)
    click.echo(f"{what} -> {path}")
