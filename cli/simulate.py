"""The simulator's commands: ``simulate``, ``sim-report``, ``sim-dims``, ``make-data``,
``gallery``."""

from __future__ import annotations

import os
from pathlib import Path

import click

# kittishape.sim.blocks.GENERATORS, spelled out so that --help does not import the simulator
GENERATORS = ("procedural", "blocks", "rounded", "beyond")


@click.command()
@click.option("--seq", type=int, required=True, help="Sequence number to write (17 -> 0017).")
@click.option("--out", "root", type=click.Path(path_type=Path), required=True,
              help="KITTI root to write (ROOT/training/...).")
@click.option("--frames", "n_frames", type=click.IntRange(1), default=40, show_default=True)
@click.option("--cars", type=click.IntRange(0), default=6, show_default=True)
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--meshes", type=click.Path(path_type=Path), default=None,
              help="Folder of car meshes (*.obj, e.g. ../shared/data/meshes; validation only) "
                   "driven instead of procedural cars, in turn from the sequence number on.")
@click.option("--generator", type=click.Choice(GENERATORS),
              default="procedural", show_default=True,
              help="The cars' generator: the training cars'; cars of convex blocks, sharp or "
                   "with rounded edges (kittishape.sim.blocks); or the training cars' lofts in "
                   "proportions beyond their training ranges. The last three are never trained "
                   "on: they fit the quality calibration.")
@click.option("--overwrite", is_flag=True, help="Replace an existing sequence of that number.")
@click.option("--quiet", "-q", is_flag=True)
def simulate(seq, root, n_frames, cars, seed, meshes, generator, overwrite, quiet) -> None:
    """Simulate a KITTI tracking sequence: HDL-64E scans of procedural cars (or of --meshes, or
    of --generator blocks / rounded / beyond), calib, ground-truth labels, AB3DMOT-like tracker
    output and the true complete shape of every track."""
    from kittishape import progress
    from kittishape.sim.sequence import check_new_sequence, simulate_sequence

    source = None
    if meshes is not None and generator != "procedural":
        from kittishape.errors import UserError

        raise UserError("--meshes and --generator exclude each other")
    if generator != "procedural":
        from kittishape.sim.blocks import GeneratedCars

        source = GeneratedCars(generator)
    if meshes is not None:
        from kittishape.datasets.meshes import MeshCars, mesh_files

        source = MeshCars(mesh_files(meshes), seq * cars)
    check_new_sequence(root, seq, overwrite)
    with progress.bar(length=n_frames, label=f"simulating {seq:04d}", quiet=quiet) as bar:
        rep = simulate_sequence(root, seq, n_frames, cars, seed, progress=lambda _f: bar.update(1),
                                cars=source)
    click.echo(f"{rep.frames} scans, {rep.cars} cars, {rep.points_per_scan:.0f} points/scan, "
               f"{rep.gt_rows} labels, {rep.tracker_rows} tracker rows in {rep.seconds:.1f} s "
               f"({rep.frames / rep.seconds:.1f} scans/s) -> {root / 'training'}")


@click.command("sim-report")
@click.option("--real-root", type=click.Path(path_type=Path, exists=True, file_okay=False),
              required=True, help="Real KITTI tracking root (e.g. ../shared/data/kitti/tracking).")
@click.option("--real-seq", "real_seqs", type=int, multiple=True, default=(0, 12),
              show_default=True, help="Real sequences with scans (repeat the option).")
@click.option("--real-tracks", type=click.Path(path_type=Path, exists=True), default=None,
              help="Real AB3DMOT results (data_0 folder) for the tracker-error comparison.")
@click.option("--sim-root", type=click.Path(path_type=Path), default=None,
              help="Simulated root [default: the embedded sequences].")
@click.option("--sim-seq", type=int, default=17, show_default=True)
@click.option("--partials", "n_partials", type=click.IntRange(0), default=32, show_default=True,
              help="Training cars whose lidar views are measured (0: none).")
@click.option("--sensor", type=click.Choice(["calibrated", "sim-v2"]), default="calibrated",
              show_default=True, help="The simulator's sensor: today's, or the one before its "
              "calibration on real scans (for before / after tables).")
@click.option("--twin-draws", type=click.IntRange(1), default=3, show_default=True,
              help="Replays of each real frame, each car's paint and ground redrawn.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--out", type=click.Path(path_type=Path, dir_okay=False), default=None,
              help="Also write the tables to this markdown file.")
@click.option("--overwrite", is_flag=True, help="Replace an existing --out file.")
@click.option("--quiet", "-q", is_flag=True)
def sim_report(real_root, real_seqs, real_tracks, sim_root, sim_seq, n_partials, sensor,
               twin_draws, seed, out, overwrite, quiet) -> None:
    """Realism of the simulator, box by box against real KITTI: points per car box by distance
    and by the faces in view, occlusion, the window (glass) band, ground and clutter in the
    crops, and the tracker's errors; for the real sequences, their frames replayed in the
    simulator (twin), a simulated sequence and the training data's lidar views."""
    from kittishape import progress
    from kittishape.research.sim_report import report
    from kittishape.sim.lidar import LidarModel

    if out is not None and out.exists() and not overwrite:
        from kittishape.errors import UserError

        raise UserError(f"{out} exists: pass --overwrite")
    lidar = LidarModel() if sensor == "calibrated" else LidarModel.sim_v2()
    if sim_root is None and sensor == "calibrated":
        from kittishape.sim.embedded import embedded_root

        sim_root = embedded_root(sim_seq, quiet=quiet)
    from kittishape.datasets.kitti_tracking import KittiTrackingSequence

    n = sum(2 * len(KittiTrackingSequence(real_root, "training", q).scan_frames)
            for q in real_seqs)
    if sim_root is not None:
        n += len(KittiTrackingSequence(sim_root, "training", sim_seq).scan_frames)
    with progress.bar(length=n, label="measuring frames", quiet=quiet) as bar:
        text, _ = report(real_root, tuple(real_seqs), real_tracks, sim_root, sim_seq, n_partials,
                         lidar, sensor, seed, twin_draws, progress=lambda _f: bar.update(1))
    click.echo(text)
    if out is not None:
        from kittishape.formats.atomic import atomic_write_text

        atomic_write_text(out, text)
        click.echo(f"tables -> {out}", err=True)


@click.command("sim-dims")
@click.argument("label_dir", type=click.Path(path_type=Path, exists=True, file_okay=False))
def sim_dims(label_dir) -> None:
    """Fit the car dimension distribution to a KITTI label_02 folder (the simulator's source)."""
    from kittishape.sim.dims import fit_kitti_dims

    fit = fit_kitti_dims(label_dir)
    click.echo(f"{fit['tracks']} Car tracks; per-track mean h w l [m]")
    for k in ("mean", "std", "p01", "p99"):
        click.echo(f"  {k:5s} " + " ".join(f"{v:.4f}" for v in fit[k]))
    click.echo("  corr  " + " | ".join(" ".join(f"{v:.3f}" for v in row) for row in fit["corr"]))


@click.command("make-data")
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

    from kittishape.datasets.simcars import write_dataset

    t0 = time.perf_counter()
    total = write_dataset(out, {"train": n_train, "val": n_val, "test": n_test}, seed, workers,
                          dense, quiet)
    dt = time.perf_counter() - t0
    rate = f", {total / dt:.2f} shapes/s" if total else ""
    click.echo(f"{total} shape(s) generated in {dt:.1f} s{rate} -> {out}")


@click.command()
@click.option("--out", type=click.Path(path_type=Path), default=Path("docs/gallery.png"),
              show_default=True)
@click.option("--count", type=click.IntRange(1), default=36, show_default=True)
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--generator", type=click.Choice(GENERATORS),
              default="procedural", show_default=True,
              help="The training cars' generator; the blocks ones, sharp or rounded; or the "
                   "training lofts beyond their ranges (the last three never trained on).")
def gallery(out, count, seed, generator) -> None:
    """Render a gallery PNG of generated cars (3/4 views, wheels dark, mirrors red)."""
    from kittishape.research.sim_report import write_gallery

    click.echo(write_gallery(out, count, seed, generator))
