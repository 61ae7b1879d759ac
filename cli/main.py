"""``kittishape``: dense, temporally consistent car shapes from KITTI-style lidar tracks."""

from __future__ import annotations

import os
import sys
from pathlib import Path

# torch's OpenMP threads otherwise spin for a while after every parallel region: on a machine
# whose cores are shared (another job, the pipeline's own helper threads) the spinning thread
# takes the core from the one with work, and a 2-thread online step ran 3x slower than a
# 1-thread one; passive waiting made it as fast (docs/design.md, speed). Read when torch loads,
# so it is set before anything imports torch; a value in the environment wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import click

from kittishape.errors import UserError
from kittishape.methods import METHODS, VARIANTS
from kittishape.model.config import PRESETS


class _Group(click.Group):
    """Turns a :class:`UserError` into one line on stderr and exit status 2."""

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except UserError as e:
            click.echo(f"kittishape: error: {e}", err=True)
            sys.exit(2)
        except KeyboardInterrupt:
            click.echo("kittishape: interrupted (finished tracklets are kept)", err=True)
            sys.exit(130)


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


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="kittishape")
def cli() -> None:
    """Complete sparse, badly aligned lidar observations of tracked cars into dense,
    temporally consistent shapes (Shi et al., "Temporal Point Cloud Completion with Pose
    Disturbance")."""


@cli.command()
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
@click.option("--method", type=click.Choice(sorted(METHODS)), default="temporal",
              show_default=True, help="Completion method (kittishape.methods.METHODS).")
@click.option("--weights", type=click.Path(path_type=Path), default=None,
              help="Network weights (.safetensors) [default: $KITTISHAPE_WEIGHTS, else the "
                   "shipped weights].")
@click.option("--batch-size", type=click.IntRange(1), default=2, show_default=True,
              help="Frames of concurrent tracklets completed per forward pass (batches run side "
                   "by side on the cores, one torch thread each).")
@click.option("--min-score", type=float, default=None,
              help="Keep tracks whose mean score reaches this [default: 3.24 for tracker "
                   "output, AB3DMOT's Car threshold; none for gt].")
@click.option("--frames", callback=_frames, default=None, metavar="A:B",
              help="Only frames A..B-1.")
@click.option("--class", "classes", multiple=True, default=("Car",), show_default=True,
              help="Object type(s) to complete.")
@click.option("--points", "n_points", type=click.IntRange(16), default=None,
              help="Input points per frame (crops are resampled to this) [default: the "
                   "network's input size for temporal, else 2048].")
@click.option("--margin", type=click.FloatRange(0), default=0.1, show_default=True,
              help="Box enlargement per side for cropping, metres.")
@click.option("--ground", type=click.FloatRange(0), default=0.1, show_default=True,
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
@click.option("--workers", type=click.IntRange(1), default=1, show_default=True,
              help="Run sequences in parallel on a Dask LocalCluster of this many processes "
                   "(1: serial, no Dask).")
@click.option("--scheduler", default=None, metavar="tcp://HOST:PORT",
              help="Send the work to an existing Dask cluster instead (docs/batch.md).")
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
             pose_refine, workers, scheduler, group_frames, strict, overwrite, seed, quiet) -> None:
    """Complete every tracked car of one or many sequences, frame by frame.

    Writes OUT/SSSS/TTTT/FFFFFF.ply (normalised canonical frame), FFFFFF_velo.ply (velodyne
    frame), frames.csv, consistency.csv and refined_tracks.txt per sequence, and
    OUT/summary.csv. A bad scan is recorded (bad_scan) and the run goes on; a sequence that
    cannot be read fails and the others go on. Exit status: 0 all done, 1 a sequence failed,
    2 a usage error.
    """
    from kittishape.run.batch import (
        EMBEDDED_DEFAULT_SEQS,
        BatchOptions,
        available_sequences,
        format_summary_table,
        parse_seqs,
        run_batch,
    )
    from kittishape.run.pipeline import PipelineConfig
    from kittishape.tracking.frames import CropConfig

    root = root or _env_root()
    if root is None:
        seqs = parse_seqs(seq_spec, lambda: list(EMBEDDED_DEFAULT_SEQS))
        root = _resolve_root(None, seqs[0], quiet)
        for s in seqs[1:]:
            _resolve_root(None, s, quiet)
    else:
        if not root.is_dir():
            raise UserError(f"KITTI root not found: {root}")
        if not (root / split).is_dir():
            raise UserError(f"no '{split}' folder under {root}")
        seqs = parse_seqs(seq_spec, lambda: available_sequences(root, split))
        absent = [s for s in seqs if not (root / split / "velodyne" / f"{s:04d}").is_dir()]
        if absent:
            raise UserError(f"sequence {_seq_list(absent)} not found: no folder "
                            f"{root / split / 'velodyne' / f'{absent[0]:04d}'}"
                            + (f" (and {len(absent) - 1} more)" if len(absent) > 1 else ""))
    if tracks is not None and tracks != "gt" and not Path(tracks).exists():
        raise UserError(f"track file or folder not found: {tracks}")
    out = out or Path("results") / method
    cfg = PipelineConfig(
        seq=seqs[0], root=str(root), split=split, tracks=tracks, out=str(out), method=method,
        weights=str(weights) if weights else None, batch_size=batch_size, min_score=min_score,
        frames=frames, seed=seed, classes=tuple(classes), max_gap=max_gap, n_out=2048,
        precision=precision, offline=offline, pose_refine=pose_refine,
        crop=CropConfig(margin=margin, ground=ground, min_points=min_points),
    )
    opts = BatchOptions(workers=workers, scheduler=scheduler, strict=strict, overwrite=overwrite,
                        quiet=quiet, group_frames=group_frames)
    result = run_batch(cfg, seqs, opts, points=n_points)
    done = [o for o in result.outcomes if o.summary is not None]
    if not quiet:
        import pandas as pd

        from kittishape.metrics.consistency import format_summary, summarise

        cons = [pd.read_csv(o.summary.out_dir / "consistency.csv") for o in done
                if (o.summary.out_dir / "consistency.csv").is_file()]
        if cons:
            click.echo(format_summary(summarise({method: pd.concat(cons, ignore_index=True)})))
        fids = [pd.read_csv(o.summary.out_dir / "fidelity.csv") for o in done
                if (o.summary.out_dir / "fidelity.csv").is_file()]
        if fids:
            from kittishape.metrics.fidelity import format_fidelity, summarise_fidelity

            click.echo(format_fidelity(summarise_fidelity(
                {method: pd.concat(fids, ignore_index=True)})))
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
    if result.failed:
        sys.exit(1)


def _slack(spec: str) -> tuple[float, float, float]:
    """``--box-slack L,W,H`` → three factors in [0, 1] (UserError otherwise)."""
    try:
        vals = tuple(float(x) for x in spec.split(","))
    except ValueError:
        vals = ()
    if len(vals) != 3 or not all(0.0 <= v <= 1.0 for v in vals):
        raise UserError(f"--box-slack {spec!r}: give three numbers in [0, 1], e.g. 0.04,0.1,0.05")
    return vals  # type: ignore[return-value]


def _seq_list(seqs: list[int]) -> str:
    return ", ".join(f"{s:04d}" for s in seqs[:5]) + (", ..." if len(seqs) > 5 else "")


def _env_root() -> Path | None:
    env = os.environ.get("KITTISHAPE_ROOT")
    return Path(env) if env else None


def _resolve_root(root: Path | None, seq: int, quiet: bool) -> Path:
    if root is not None:
        return root
    env = _env_root()
    if env is not None:
        return env
    from kittishape.sim.embedded import embedded_root

    return embedded_root(seq, quiet=quiet)


@cli.command()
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
    import pandas as pd

    from kittishape.formats.atomic import atomic_write_text
    from kittishape.metrics.consistency import consistency_table, format_summary, summarise
    from kittishape.metrics.fidelity import fidelity_table, format_fidelity, summarise_fidelity

    tables, fids, computed = {}, {}, []
    for rd in run_dirs:
        seq_dirs = _seq_dirs(rd, seq)
        parts, fparts = [], []
        for sd in seq_dirs:
            t = consistency_table(sd)
            f, note = fidelity_table(sd)
            if note:
                click.echo(f"kittishape: note: {note}", err=True)
            computed.append((sd, t, f))
            parts.append(t)
            fparts.append(f)
        name = _run_name(rd, seq_dirs, tables)
        tables[name] = pd.concat(parts, ignore_index=True)
        fids[name] = pd.concat(fparts, ignore_index=True)
    if save:  # only once every folder has been read: an error leaves every file as it was
        for sd, t, f in computed:
            atomic_write_text(sd / "consistency.csv", t.to_csv(index=False, float_format="%.6g"))
            atomic_write_text(sd / "fidelity.csv", f.to_csv(index=False, float_format="%.6g"))
    click.echo("CD x1e4 between consecutive outputs (groups of 5 frames)")
    click.echo(format_summary(summarise(tables)))
    click.echo("\nFidelity x1e4 (mean squared NN distance / box diagonal^2): observed crop -> "
               "output; future: crop of frame t+5 (own box) -> output of t")
    click.echo(format_fidelity(summarise_fidelity(fids)))


def _seq_dirs(rd: Path, seq: int | None) -> list[Path]:
    if not rd.is_dir():
        raise UserError(f"results folder not found: {rd}")
    if (rd / "frames.csv").is_file():
        return [rd]
    if seq is not None:
        sd = rd / f"{seq:04d}"
        if not (sd / "frames.csv").is_file():
            raise UserError(f"{sd}: no finished run of sequence {seq:04d}")
        return [sd]
    dirs = sorted(p for p in rd.iterdir() if (p / "frames.csv").is_file())
    if not dirs:
        raise UserError(f"{rd}: no finished kittishape run (no SSSS/frames.csv)")
    return dirs


def _run_name(rd: Path, seq_dirs: list[Path], taken: dict) -> str:
    import json

    cfg = seq_dirs[0] / "config.json"
    name = rd.name
    try:
        name = str(json.loads(cfg.read_text(encoding="utf-8"))["identity"]["method"])
    except (OSError, ValueError, KeyError, TypeError):
        pass  # no or a damaged config.json: the folder's name will do
    while name in taken:
        name = f"{name}'"
    return name


@cli.command()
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
    from kittishape.figures.report import write_report

    if compare and len(run_dirs) < 2:
        raise UserError("--compare needs two or more RUN_DIRs")
    if not compare and len(run_dirs) > 1:
        raise UserError(f"{len(run_dirs)} RUN_DIRs given: one, or several with --compare")
    if frame is not None and (compare or track is not None):
        raise UserError("--frame is for the scene figure (without --track or --compare)")
    seq_dirs = []
    for rd in run_dirs:
        found = _seq_dirs(rd, seq)
        if len(found) > 1:
            raise UserError(f"{rd} holds sequences {', '.join(p.name for p in found)}: "
                            "pass --seq")
        seq_dirs.append(found[0])
    path, what, notes = write_report(seq_dirs, track, frame, compare, n_frames, out, overwrite)
    if not quiet:
        for n in notes:
            click.echo(f"kittishape: note: {n}", err=True)
    click.echo(f"{what} -> {path}")


@cli.command()
@click.option("--seq", type=int, required=True, help="Sequence number to write (17 -> 0017).")
@click.option("--out", "root", type=click.Path(path_type=Path), required=True,
              help="KITTI root to write (ROOT/training/...).")
@click.option("--frames", "n_frames", type=click.IntRange(1), default=40, show_default=True)
@click.option("--cars", type=click.IntRange(0), default=6, show_default=True)
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--overwrite", is_flag=True, help="Replace an existing sequence of that number.")
@click.option("--quiet", "-q", is_flag=True)
def simulate(seq, root, n_frames, cars, seed, overwrite, quiet) -> None:
    """Simulate a KITTI tracking sequence: HDL-64E scans of procedural cars, calib, ground-truth
    labels, AB3DMOT-like tracker output and the true complete shape of every track."""
    from kittishape.sim.sequence import simulate_sequence

    if (root / "training" / "velodyne" / f"{seq:04d}").exists() and not overwrite:
        raise UserError(f"{root}: sequence {seq:04d} exists: pass --overwrite")
    from kittishape import progress

    with progress.bar(length=n_frames, label=f"simulating {seq:04d}", quiet=quiet) as bar:
        rep = simulate_sequence(root, seq, n_frames, cars, seed, progress=lambda _f: bar.update(1))
    click.echo(f"{rep.frames} scans, {rep.cars} cars, {rep.points_per_scan:.0f} points/scan, "
               f"{rep.gt_rows} labels, {rep.tracker_rows} tracker rows in {rep.seconds:.1f} s "
               f"({rep.frames / rep.seconds:.1f} scans/s) -> {root / 'training'}")


@cli.command("make-data")
@click.option("--out", type=click.Path(path_type=Path), default=Path("data_cache/simcars"),
              show_default=True, help="Dataset folder (shards per split).")
@click.option("--train", "n_train", type=click.IntRange(0), default=2048, show_default=True)
@click.option("--val", "n_val", type=click.IntRange(0), default=128, show_default=True)
@click.option("--test", "n_test", type=click.IntRange(0), default=256, show_default=True)
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--workers", type=click.IntRange(1), default=os.cpu_count() or 1, show_default=True)
@click.option("--dense", is_flag=True, help="Also store 16384-point ground truth.")
@click.option("--quiet", "-q", is_flag=True)
def make_data(out, n_train, n_val, n_test, seed, workers, dense, quiet) -> None:
    """Generate the simulated training data: procedural cars, 16 lidar-like and 16 depth-view
    partials each, 2048-point ground truth; sharded, resumable (existing shards are kept)."""
    import time

    from kittishape import progress
    from kittishape.datasets.simcars import SHARD, write_split

    t0 = time.perf_counter()
    total = 0
    for split, n in (("train", n_train), ("val", n_val), ("test", n_test)):
        shards = (n + SHARD - 1) // SHARD
        with progress.bar(length=shards, label=f"{split:5s}", quiet=quiet) as bar:
            made = write_split(out, split, n, seed, workers, dense, progress=lambda: bar.update(1))
        total += min(made * SHARD, n)
    dt = time.perf_counter() - t0
    rate = f", {total / dt:.2f} shapes/s" if total else ""
    click.echo(f"{total} shape(s) generated in {dt:.1f} s{rate} -> {out}")


@cli.command()
@click.option("--stage", type=click.IntRange(1, 3), required=True,
              help="1: alignment + completion; 2: refinement (stage 1 frozen); 3: whole "
                   "pipeline on multi-frame sequences (--frames).")
@click.option("--data", type=click.Path(path_type=Path), default=Path("data_cache/simcars"),
              show_default=True, help="Dataset from kittishape make-data.")
@click.option("--run", "run_dir", type=click.Path(path_type=Path), default=Path("runs/train"),
              show_default=True, help="Run folder: checkpoints, loss.csv, stageK.safetensors.")
@click.option("--steps", type=click.IntRange(1), required=True)
@click.option("--batch-size", type=click.IntRange(1), default=8, show_default=True)
@click.option("--lr", type=float, default=1e-3, show_default=True)
@click.option("--preset", type=click.Choice(sorted(PRESETS)), default="cpu512",
              show_default=True, help="Network config (stage 1 only; later stages inherit).")
@click.option("--kind", type=click.Choice(["mix", "lidar", "depth"]), default="mix",
              show_default=True, help="Partial views to train on.")
@click.option("--error", type=click.Choice(["mix", "none", "kitti", "paper"]), default="mix",
              show_default=True, help="Pose error of the inputs: a KITTI-like tracker, the "
              "paper's +-20 deg / +-0.1 disturbance, none, or the mixture of the three.")
@click.option("--frames", type=click.IntRange(1, 16), default=None,
              help="Frames per training sequence [default: 1 in stages 1-2, 5 in stage 3].")
@click.option("--precision", type=click.Choice(["auto", "fp32", "bf16"]), default="auto",
              show_default=True, help="auto: bf16 autocast where this CPU has AMX / "
              "AVX512-BF16 (or on CUDA), else fp32.")
@click.option("--init", type=click.Path(path_type=Path), default=None,
              help="Weights to start from [default for stages 2, 3: the previous stage's].")
@click.option("--device", default="auto", show_default=True, help="auto, cpu or cuda.")
@click.option("--until", type=click.IntRange(1), default=None,
              help="Stop after this step (checkpointed; rerun to go on). The learning-rate "
              "schedule still spans --steps.")
@click.option("--rot-weight", type=click.FloatRange(0), default=1.0, show_default=True,
              help="Weight of the direct rotation loss ||R - R*||_F^2 on the alignment T-Nets "
              "(stages 1 and 3; 0: the EMD on aligned points alone, as the paper).")
@click.option("--box-slack", default="0,0,0", show_default=True, metavar="L,W,H",
              help="KITTI-like boxes looser than the car: each axis enlarged by a factor "
              "uniform in [1, 1 + slack] (e.g. 0.04,0.10,0.05 for mirrors, bumpers and roof "
              "loads inside a box); 0,0,0: boxes fit the body.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--quiet", "-q", is_flag=True)
def train(stage, data, run_dir, steps, batch_size, lr, preset, kind, error, frames, precision,
          init, device, until, rot_weight, box_slack, seed, quiet) -> None:
    """Train one stage of the temporal completion network (resumes from RUN/stageK.ckpt)."""
    from kittishape.research.train import LossWeights, TrainConfig
    from kittishape.research.train import train as run_train

    slack = _slack(box_slack)
    if init is None and stage > 1:
        init = run_dir / f"stage{stage - 1}.safetensors"
        if not init.is_file():
            raise UserError(f"stage {stage} starts from {init}: train stage {stage - 1} first "
                            "or pass --init")
    out = run_train(TrainConfig(data=str(data), run=str(run_dir), stage=stage, steps=steps,
                                batch_size=batch_size, lr=lr, preset=preset, kind=kind,
                                error=error, frames=frames, precision=precision, seed=seed,
                                init=str(init) if init else None, device=device,
                                until=until, box_slack=slack),
                    LossWeights(rot=rot_weight), quiet=quiet)
    click.echo(f"stage {stage} weights -> {out}")


def _csv_choice(allowed, variants: tuple[str, ...] = ()):
    """A click callback for comma-separated values from ``allowed``, each optionally with
    ``:VARIANT`` suffixes (order kept, no repeats)."""
    def parse(_ctx, _param, value: str) -> tuple[str, ...]:
        items = [v.strip() for v in value.split(",") if v.strip()]
        bad = [v for v in items if v.split(":")[0] not in allowed
               or any(x not in variants for x in v.split(":")[1:])]
        if bad or not items:
            raise click.BadParameter(
                f"expected a comma-separated list of {', '.join(allowed)}"
                + (f" (each optionally with {', '.join(':' + x for x in variants)})"
                   if variants else ""))
        return tuple(dict.fromkeys(items))
    return parse


@cli.command()
@click.option("--data", type=click.Path(path_type=Path), default=Path("data_cache/simcars"),
              show_default=True, help="make-data folder; its test split is evaluated.")
@click.option("--weights", type=click.Path(path_type=Path), default=None,
              help="Network weights [default: the shipped weights].")
@click.option("--template", type=click.Path(path_type=Path), default=None,
              help="Template file for the template method [default: weights/template.npz].")
@click.option("--out", type=click.Path(path_type=Path), default=Path("results/evaluate"),
              show_default=True, help="Folder for the CSV tables and the PNG plot.")
@click.option("--shapes", type=click.IntRange(0), default=64, show_default=True,
              help="Held-out procedural test shapes used (0: none).")
@click.option("--meshes", type=click.Path(path_type=Path), default=None,
              help="Folder of real car meshes (*.obj) to scan and evaluate too "
                   "(e.g. ../shared/data/meshes).")
@click.option("--draws", type=click.IntRange(1), default=10, show_default=True,
              help="Draws averaged (pose errors; for meshes also dims and trajectory).")
@click.option("--frames", type=click.IntRange(1, 16), default=10, show_default=True)
@click.option("--error", "errors", default="kitti,paper", show_default=True,
              callback=_csv_choice(("none", "kitti", "paper")),
              help="Pose-error models of the decomposed tables (comma-separated).")
@click.option("--method", "methods", default=",".join(METHODS), show_default=True,
              callback=_csv_choice(tuple(METHODS), VARIANTS),
              help="Methods compared (comma-separated); NAME:offline scores the second pass "
                   "of an offline method, temporal:align2 runs the T-Nets twice, "
                   "temporal:noicp skips the pose refinement.")
@click.option("--ablations/--no-ablations", default=True, show_default=True,
              help="The paper's tables (ablations, alignment, input counts).")
@click.option("--real-root", type=click.Path(path_type=Path), default=None,
              help="Real KITTI tracking root: refined boxes vs label_02 (e.g. "
                   "../shared/data/kitti/tracking).")
@click.option("--real-tracks", default=None,
              help="Tracker output for --real-root (an AB3DMOT data_0 folder or file).")
@click.option("--real-seq", type=int, default=12, show_default=True)
@click.option("--kind", type=click.Choice(["lidar", "depth"]), default="lidar",
              show_default=True, help="Partial views of the procedural cars.")
@click.option("--batch-size", type=click.IntRange(1), default=32, show_default=True)
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--quiet", "-q", is_flag=True, help="No progress on stderr.")
def evaluate(data, weights, template, out, shapes, meshes, draws, frames, errors, methods,
             ablations, real_root, real_tracks, real_seq, kind, batch_size, seed, quiet) -> None:
    """Evaluate every method on held-out procedural cars and real meshes: the paper's tables
    (per-frame CD, ablations, alignment, input counts), errors decomposed into shape,
    refined-box pose and end to end under the kitti / paper pose-error models, and refined
    boxes on real KITTI tracks against label_02."""
    from kittishape.research.evaluate import EvalConfig, format_tables, write_results
    from kittishape.research.evaluate import evaluate as run_eval

    cfg = EvalConfig(data=str(data), weights=str(weights) if weights else None,
                     template=str(template) if template else None, shapes=shapes, draws=draws,
                     frames=frames, kind=kind, batch_size=batch_size, seed=seed,
                     methods=methods, errors=errors, meshes=str(meshes) if meshes else None,
                     ablations=ablations, real_root=str(real_root) if real_root else None,
                     real_tracks=real_tracks, real_seq=real_seq)
    tables = run_eval(cfg, quiet=quiet)
    paths = write_results(tables, out, cfg)
    click.echo(format_tables(tables))
    click.echo(f"tables -> {paths[0].parent}")


@cli.command("make-template")
@click.option("--data", type=click.Path(path_type=Path), default=Path("data_cache/simcars"),
              show_default=True, help="make-data folder; its train split is used.")
@click.option("--out", type=click.Path(path_type=Path), default=None,
              help="Template file [default: weights/template.npz, what --method template "
                   "loads].")
@click.option("--shapes", type=click.IntRange(2), default=256, show_default=True,
              help="Training shapes drawn (seeded) as medoid candidates.")
@click.option("--points", "n_select", type=click.IntRange(16), default=512, show_default=True,
              help="Points per shape for the pairwise Chamfer distances.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--quiet", "-q", is_flag=True)
def make_template(data, out, shapes, n_select, seed, quiet) -> None:
    """Make the template car: the CD-medoid of a seeded subset of the training shapes, in
    unit-box coordinates (re-run it after regenerating the training data)."""
    from kittishape.methods.template import build_template, default_template, save_template

    out = out or default_template()
    from kittishape import progress as bars

    with bars.bar(length=max(shapes - 1, 1), label="pairwise CD", quiet=quiet) as bar:
        done = [0]

        def progress(i: int) -> None:
            bar.update(i - done[0])
            done[0] = i

        points, info = build_template(data, shapes, seed, n_select, progress=progress)
    save_template(out, points, info)
    click.echo(f"medoid of {info['n_candidates']} training shapes: seed {info['medoid_seed']}, "
               f"mean CD to the others {info['mean_cd_to_others_x1e4']:.2f} x1e4 "
               f"(all pairs {info['mean_cd_all_pairs_x1e4']:.2f}) -> {out}")


@cli.command()
@click.option("--weights", type=click.Path(path_type=Path), default=None,
              help="[default: the shipped weights]")
@click.option("--preset", type=click.Choice(sorted(PRESETS)), default=None,
              help="Benchmark an untrained network of this preset instead of weights.")
@click.option("--root", type=click.Path(path_type=Path), default=None,
              help="KITTI tracking root for the reading + cropping benchmark.")
@click.option("--seq", type=int, default=12, show_default=True)
@click.option("--tracks", type=click.Path(path_type=Path), default=None,
              help="AB3DMOT results for the cropping benchmark.")
@click.option("--batches", default="1,8,32", show_default=True)
@click.option("--reps", type=click.IntRange(1), default=3, show_default=True,
              help="Timed online steps per batch size (the median counts).")
@click.option("--model/--no-model", default=True, show_default=True,
              help="Benchmark the network (--no-model: only reading + cropping).")
@click.option("--end-to-end/--no-end-to-end", "e2e", default=True, show_default=True,
              help="Time `kittishape complete` on a dense simulated sequence made for it.")
@click.option("--e2e-frames", type=click.IntRange(1), default=100, show_default=True,
              help="Frames of the simulated sequence (100 x 24 cars: the dense sequence of the "
              "speed figures, `kittishape simulate --frames 100 --cars 24 --seed 3`).")
@click.option("--e2e-cars", type=click.IntRange(1), default=24, show_default=True)
@click.option("--e2e-methods", default="temporal,accumulate,raw", show_default=True)
def benchmark(weights, preset, root, seq, tracks, batches, reps, model, e2e, e2e_frames,
              e2e_cars, e2e_methods) -> None:
    """Print ms/object (fp32, and bf16 where it is fast; batch 1, 8, 32), FLOPs, the FLOP floor,
    bf16's accuracy cost, the whole pipeline's throughput on a simulated sequence (boxes/s,
    frames/s, ratio to the 10 Hz sensor, peak memory) and with --root the reading + cropping
    time per scan."""
    import pandas as pd
    import torch

    from kittishape.research.bench import bench_crop, bench_end_to_end, bench_model, bf16_is_fast

    def table(rows):
        return pd.DataFrame(rows).to_string(index=False, float_format=lambda v: f"{v:.2f}")

    fast = bf16_is_fast()
    click.echo(f"torch {torch.__version__}, {torch.get_num_threads()} threads, "
               f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', '')}, bf16 "
               f"{'fast (AMX / AVX512-BF16)' if fast else 'slow here: fp32 only'}")
    torch_net = _load_net(weights, preset) if model or (e2e and preset) else None
    if model:
        counts = torch_net.parameter_count()
        click.echo("parameters: " + ", ".join(f"{k} {v:,}" for k, v in counts.items()))
        rows = bench_model(torch_net, tuple(int(b) for b in batches.split(",")), reps, fast)
        click.echo(table(rows))
        click.echo("ms_per_object: one step on all threads; side_by_side_ms: one step per "
                   "thread at once, one torch thread each (as `complete` runs its batches)")
        click.echo("x_floor(_side): ms per object over the FLOP floor; max_diff_vs_fp32: max "
                   "output coordinate difference to fp32 (normalised units), cd_vs_fp32_x1e4: "
                   "Chamfer distance x1e4 to the fp32 output, both on the fixed input")
    if e2e:
        methods = tuple(m.strip() for m in e2e_methods.split(",") if m.strip())
        rows, facts = bench_end_to_end(torch_net if preset else None, weights, methods,
                                       e2e_frames, e2e_cars,
                                       precisions=("fp32", "bf16") if fast else ("fp32",))
        click.echo(f"end to end: kittishape complete on a simulated sequence of "
                   f"{facts['frames']} frames, {facts['cars']} cars (seed {facts['seed']}), "
                   "one process per run")
        click.echo(table(rows))
        click.echo(f"x_sensor: frames/s over the {10:.0f} Hz sensor; pipeline_share: (total - "
                   "network) / network for temporal")
    if root is not None:
        r = bench_crop(root, seq, tracks if tracks else root / "training" / "tracker" / "data_0")
        click.echo(f"read + crop: {r['read_crop_ms_per_scan']:.1f} ms/scan (read "
                   f"{r['read_ms_per_scan']:.1f}, crop {r['crop_ms_per_scan']:.1f}; "
                   f"{r['boxes']} boxes in {r['scans']} scans)")


@cli.command("model-info")
@click.option("--weights", type=click.Path(path_type=Path), default=None)
@click.option("--preset", type=click.Choice(sorted(PRESETS)), default=None)
def model_info(weights, preset) -> None:
    """Print the network's config, parameter count per part and FLOPs per object."""
    import json

    from kittishape.research.bench import model_flops

    net = _load_net(weights, preset)
    click.echo(json.dumps(net.cfg.to_dict(), indent=1))
    for k, v in net.parameter_count().items():
        click.echo(f"{k:32s} {v:>12,}")
    click.echo(f"{'GFLOP per object (one online step)':32s} {model_flops(net) / 1e9:12.2f}")


def _load_net(weights, preset):
    if preset is not None:
        from kittishape.model.network import TemporalCompletionNet

        return TemporalCompletionNet(PRESETS[preset]).eval()
    from kittishape.methods.temporal import default_weights
    from kittishape.model.io import load_weights

    return load_weights(weights or default_weights())[0]


@cli.command("sim-report")
@click.option("--real-root", type=click.Path(path_type=Path), required=True,
              help="Real KITTI tracking root (e.g. ../shared/data/kitti/tracking).")
@click.option("--real-seq", type=int, default=12, show_default=True)
@click.option("--real-tracks", type=click.Path(path_type=Path), default=None,
              help="Real AB3DMOT results (data_0 folder) for the tracker-error comparison.")
@click.option("--real-frames", type=int, default=30, show_default=True)
@click.option("--object-root", type=click.Path(path_type=Path), default=None,
              help="KITTI object training folder (velodyne/, calib/, label_2/).")
@click.option("--sim-root", type=click.Path(path_type=Path), default=None,
              help="Simulated root [default: the embedded sequences].")
@click.option("--sim-seq", type=int, default=17, show_default=True)
def sim_report(real_root, real_seq, real_tracks, real_frames, object_root, sim_root, sim_seq
               ) -> None:
    """Realism of the simulator: points per car box vs distance, and tracker errors, for a
    simulated sequence next to real KITTI."""
    from kittishape.datasets.kitti_tracking import KittiTrackingSequence
    from kittishape.research.sim_report import (
        box_points_object,
        box_points_sequence,
        by_distance,
        tracker_errors,
    )
    from kittishape.sim.embedded import embedded_root

    sim_root = sim_root or embedded_root(sim_seq)
    tables = {f"real {real_seq:04d}": box_points_sequence(real_root, real_seq, real_frames)}
    if object_root is not None:
        tables["real object"] = box_points_object(object_root)
    tables[f"sim {sim_seq:04d}"] = box_points_sequence(sim_root, sim_seq)
    click.echo("Points per Car box (no margin) by distance [m]: median, number of boxes")
    click.echo(by_distance(tables).to_string(float_format=lambda v: f"{v:.0f}"))
    rs = KittiTrackingSequence(real_root, "training", real_seq)
    ss = KittiTrackingSequence(sim_root, "training", sim_seq)
    rows = {}
    if real_tracks is not None:
        gt = [r for r in rs.tracks("gt") if r.frame < real_frames]
        rows[f"real {real_seq:04d} AB3DMOT"] = tracker_errors(
            gt, [r for r in rs.tracks(real_tracks) if r.frame < real_frames])
    rows[f"sim {sim_seq:04d} tracker"] = tracker_errors(ss.tracks("gt"), ss.tracks(None))
    import pandas as pd

    click.echo("\nTracker error vs ground truth (tracks with mean score >= 3.24)")
    click.echo(pd.DataFrame(rows).T.to_string(float_format=lambda v: f"{v:.3f}"))


@cli.command("sim-dims")
@click.argument("label_dir", type=click.Path(path_type=Path, exists=True, file_okay=False))
def sim_dims(label_dir) -> None:
    """Fit the car dimension distribution to a KITTI label_02 folder (the simulator's source)."""
    from kittishape.sim.dims import fit_kitti_dims

    fit = fit_kitti_dims(label_dir)
    click.echo(f"{fit['tracks']} Car tracks; per-track mean h w l [m]")
    for k in ("mean", "std", "p01", "p99"):
        click.echo(f"  {k:5s} " + " ".join(f"{v:.4f}" for v in fit[k]))
    click.echo("  corr  " + " | ".join(" ".join(f"{v:.3f}" for v in row) for row in fit["corr"]))


@cli.command()
@click.option("--out", type=click.Path(path_type=Path), default=Path("docs/gallery.png"),
              show_default=True)
@click.option("--count", type=click.IntRange(1), default=36, show_default=True)
@click.option("--seed", type=int, default=0, show_default=True)
def gallery(out, count, seed) -> None:
    """Render a gallery PNG of generated cars (3/4 views, wheels dark, mirrors red)."""
    from collections import Counter

    from kittishape.figures.render import gallery_figure, save_png
    from kittishape.sim.shapes import generate_car

    cars = [generate_car(seed + k) for k in range(count)]
    save_png(gallery_figure(cars, 6), out)
    click.echo(f"{count} cars -> {out}: " + ", ".join(
        f"{k} {v}" for k, v in sorted(Counter(c.style for c in cars).items())))


def main() -> None:
    cli(prog_name="kittishape")


if __name__ == "__main__":
    main()
