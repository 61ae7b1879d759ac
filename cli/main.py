"""``kittishape``: dense, temporally consistent car shapes from KITTI-style lidar tracks."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import click

from kittishape.errors import UserError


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
@click.option("--seq", type=int, required=True, help="Sequence number (17 means 0017).")
@click.option("--root", type=click.Path(path_type=Path), default=None,
              help="KITTI tracking root holding training/ and testing/ "
                   "[default: $KITTISHAPE_ROOT, else the embedded simulated sequences].")
@click.option("--split", type=click.Choice(["training", "testing"]), default="training",
              show_default=True)
@click.option("--tracks", default=None,
              help="AB3DMOT results (data_0 folder or SSSS.txt, or a trk_withid_0 folder), or "
                   "'gt' for label_02 [default: <root>/<split>/tracker/data_0].")
@click.option("--out", type=click.Path(path_type=Path), default=None,
              help="Results folder [default: results/<method>].")
@click.option("--method", type=click.Choice(["temporal", "accumulate", "raw"]),
              default="temporal", show_default=True)
@click.option("--weights", type=click.Path(path_type=Path), default=None,
              help="Network weights (.safetensors) [default: the shipped weights].")
@click.option("--batch-size", type=click.IntRange(1), default=8, show_default=True,
              help="Frames of concurrent tracklets completed per forward pass.")
@click.option("--min-score", type=float, default=None,
              help="Keep tracks whose mean score reaches this [default: 3.24 for tracker "
                   "output, AB3DMOT's Car threshold; none for gt].")
@click.option("--frames", callback=_frames, default=None, metavar="A:B",
              help="Only frames A..B-1.")
@click.option("--class", "classes", multiple=True, default=("Car",), show_default=True,
              help="Object type(s) to complete.")
@click.option("--points", "n_points", type=click.IntRange(16), default=2048, show_default=True,
              help="Input points per frame (crops are resampled to this).")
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
@click.option("--overwrite", is_flag=True, help="Replace an existing run in the results folder.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--quiet", "-q", is_flag=True, help="No progress bar or notes.")
def complete(seq, root, split, tracks, out, method, weights, batch_size, min_score, frames,
             classes, n_points, margin, ground, min_points, max_gap, precision, overwrite, seed,
             quiet) -> None:
    """Complete every tracked car of a sequence, frame by frame.

    Writes OUT/SSSS/TTTT/FFFFFF.ply (normalised canonical frame), FFFFFF_velo.ply (velodyne
    frame), frames.csv, consistency.csv and refined_tracks.txt.
    """
    from kittishape.consistency import format_summary, summarise
    from kittishape.frames import CropConfig
    from kittishape.pipeline import CompletionPipeline, PipelineConfig

    root = _resolve_root(root, seq, quiet)
    out = out or Path("results") / method
    cfg = PipelineConfig(
        seq=seq, root=str(root), split=split, tracks=tracks, out=str(out), method=method,
        weights=str(weights) if weights else None, batch_size=batch_size, min_score=min_score,
        frames=frames, seed=seed, classes=tuple(classes), max_gap=max_gap, n_out=2048,
        precision=precision,
        crop=CropConfig(n_points=n_points, margin=margin, ground=ground, min_points=min_points),
    )
    summary = CompletionPipeline(cfg, quiet=quiet, overwrite=overwrite).run()
    import pandas as pd

    cons = pd.read_csv(summary.out_dir / "consistency.csv")
    if not quiet:
        click.echo(format_summary(summarise({method: cons})))
    click.echo(f"{summary.frames_completed} frame(s) of {summary.tracklets} tracklet(s) "
               f"completed -> {summary.out_dir}")


def _resolve_root(root: Path | None, seq: int, quiet: bool) -> Path:
    if root is not None:
        return root
    env = os.environ.get("KITTISHAPE_ROOT")
    if env:
        return Path(env)
    from kittishape.sim.embedded import embedded_root

    return embedded_root(seq, quiet=quiet)


@cli.command()
@click.argument("run_dirs", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--seq", type=int, default=None, help="Sequence (if RUN_DIR holds several).")
@click.option("--save/--no-save", default=True, show_default=True,
              help="Rewrite consistency.csv in each run folder.")
def consistency(run_dirs, seq, save) -> None:
    """Recompute and print the inter-frame consistency (CD ×10⁴ per pair) of finished runs.

    RUN_DIR is a results folder (results/accumulate) or one sequence in it (results/raw/0012);
    give several to compare methods.
    """
    from kittishape.consistency import consistency_table, format_summary, summarise
    from kittishape.formats.atomic import atomic_write_text

    tables = {}
    for rd in run_dirs:
        seq_dirs = _seq_dirs(rd, seq)
        import pandas as pd

        parts = []
        for sd in seq_dirs:
            t = consistency_table(sd)
            if save:
                atomic_write_text(sd / "consistency.csv", t.to_csv(index=False,
                                                                   float_format="%.6g"))
            parts.append(t)
        tables[_run_name(rd, seq_dirs, tables)] = pd.concat(parts, ignore_index=True)
    click.echo("CD x1e4 between consecutive outputs (groups of 5 frames)")
    click.echo(format_summary(summarise(tables)))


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
    if cfg.is_file():
        name = json.loads(cfg.read_text()).get("identity", {}).get("method", name)
    while name in taken:
        name = f"{name}'"
    return name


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
    with click.progressbar(length=n_frames, label=f"simulating {seq:04d}", file=sys.stderr,
                           hidden=quiet) as bar:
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

    from kittishape.datasets.simcars import SHARD, write_split

    t0 = time.perf_counter()
    total = 0
    for split, n in (("train", n_train), ("val", n_val), ("test", n_test)):
        shards = (n + SHARD - 1) // SHARD
        with click.progressbar(length=shards, label=f"{split:5s}", file=sys.stderr,
                               hidden=quiet) as bar:
            made = write_split(out, split, n, seed, workers, dense, progress=lambda: bar.update(1))
        total += min(made * SHARD, n)
    dt = time.perf_counter() - t0
    rate = f", {total / dt:.2f} shapes/s" if total else ""
    click.echo(f"{total} shape(s) generated in {dt:.1f} s{rate} -> {out}")


@cli.command()
@click.option("--stage", type=click.IntRange(1, 3), required=True,
              help="1: alignment + completion; 2: refinement (stage 1 frozen); 3: whole "
                   "pipeline on 3-frame sequences.")
@click.option("--data", type=click.Path(path_type=Path), default=Path("data_cache/simcars"),
              show_default=True, help="Dataset from kittishape make-data.")
@click.option("--run", "run_dir", type=click.Path(path_type=Path), default=Path("runs/train"),
              show_default=True, help="Run folder: checkpoints, loss.csv, stageK.safetensors.")
@click.option("--steps", type=click.IntRange(1), required=True)
@click.option("--batch-size", type=click.IntRange(1), default=8, show_default=True)
@click.option("--lr", type=float, default=1e-3, show_default=True)
@click.option("--preset", type=click.Choice(["cpu", "paper", "tiny"]), default="cpu",
              show_default=True, help="Layer widths (stage 1 only; later stages inherit).")
@click.option("--kind", type=click.Choice(["mix", "lidar", "depth"]), default="mix",
              show_default=True, help="Partial views to train on.")
@click.option("--init", type=click.Path(path_type=Path), default=None,
              help="Weights to start from [default for stages 2, 3: the previous stage's].")
@click.option("--device", default="auto", show_default=True, help="auto, cpu or cuda.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--quiet", "-q", is_flag=True)
def train(stage, data, run_dir, steps, batch_size, lr, preset, kind, init, device, seed, quiet
          ) -> None:
    """Train one stage of the temporal completion network (resumes from RUN/stageK.ckpt)."""
    from kittishape.train import TrainConfig
    from kittishape.train import train as run_train

    if init is None and stage > 1:
        init = run_dir / f"stage{stage - 1}.safetensors"
        if not init.is_file():
            raise UserError(f"stage {stage} starts from {init}: train stage {stage - 1} first "
                            "or pass --init")
    out = run_train(TrainConfig(data=str(data), run=str(run_dir), stage=stage, steps=steps,
                                batch_size=batch_size, lr=lr, preset=preset, kind=kind,
                                seed=seed, init=str(init) if init else None, device=device),
                    quiet=quiet)
    click.echo(f"stage {stage} weights -> {out}")


def main() -> None:
    cli(prog_name="kittishape")


if __name__ == "__main__":
    main()
