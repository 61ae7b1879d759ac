"""Dataset production commands: ``fuse``, ``export``, ``fuse-eval``, ``fuse-bench``.

Registered on the main group by :func:`register` (one line in ``cli/main.py``); nothing here
depends on the other command modules.
"""

from __future__ import annotations

from pathlib import Path

import click

from kittishape.errors import UserError


def seq_dirs_of(run_dirs: tuple[Path, ...], seq: int | None) -> list[Path]:
    """Each RUN_DIR as its finished sequence folders (RUN_DIR itself, or RUN_DIR/SSSS)."""
    from kittishape.run.results import sequence_dirs

    return [sd for rd in run_dirs for sd in sequence_dirs(Path(rd), seq)]


@click.command()
@click.argument("run_dirs", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--seq", type=int, default=None, help="Sequence (if RUN_DIR holds several).")
@click.option("--points", "n_points", type=click.IntRange(256), default=16384,
              show_default=True, help="Points of each fused shape.")
@click.option("--min-outputs", type=click.IntRange(1), default=3, show_default=True,
              help="Tracklets with fewer completed frames are skipped (tracklets.csv says so).")
@click.option("--mesh/--no-mesh", "make_mesh", default=True, show_default=True,
              help="Also mesh each fused shape (TTTT/mesh.ply).")
@click.option("--overwrite", is_flag=True, help="Fuse again tracklets fused before.")
@click.option("--quiet", "-q", is_flag=True, help="No progress bar or notes.")
def fuse(run_dirs, seq, n_points, min_outputs, make_mesh, overwrite, quiet) -> None:
    """Fuse every tracklet of finished runs into one dense shape (TTTT/shape.ply), mesh it
    (TTTT/mesh.ply), score each output and tracklet (frames.csv quality, tracklets.csv).

    A rerun keeps the tracklets fused before with the same settings from the same outputs.
    """
    from dataclasses import replace

    from kittishape.products.produce import FuseOptions, fuse_run

    opts = FuseOptions(overwrite=overwrite, make_mesh=make_mesh)
    opts = replace(opts, fuse=replace(opts.fuse, n_points=n_points, min_outputs=min_outputs))
    for sd in seq_dirs_of(run_dirs, seq):
        s = fuse_run(sd, opts, quiet=quiet)
        mesh = (f", {s.watertight} of {s.meshes} mesh(es) watertight" if make_mesh else "")
        click.echo(f"{sd.name}: {s.fused} tracklet(s) fused, {s.reused} kept, {s.skipped} "
                   f"skipped{mesh} in {s.seconds:.1f} s -> {sd / 'tracklets.csv'}")


@click.command()
@click.argument("run_dirs", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--format", "fmt", type=click.Choice(["ply", "obj", "npz", "pcn-kitti"]),
              required=True, help="ply / obj: shapes and meshes (canonical and per frame in "
              "the velodyne frame); npz: arrays per tracklet; pcn-kitti: PCN's KITTI layout.")
@click.option("--out", type=click.Path(path_type=Path), required=True,
              help="Folder to write (made whole, then renamed into place).")
@click.option("--seq", type=int, default=None, help="Sequence (if RUN_DIR holds several).")
@click.option("--min-quality", type=click.FloatRange(0, 1), default=None,
              help="Keep the outputs whose quality reaches this (and the tracklets with one).")
@click.option("--box", type=click.Choice(["refined", "tracker"]), default="refined",
              show_default=True, help="pcn-kitti: the box whose corners are written.")
@click.option("--overwrite", is_flag=True, help="Replace an existing --out folder.")
@click.option("--quiet", "-q", is_flag=True, help="No progress bar.")
def export(run_dirs, fmt, out, seq, min_quality, box, overwrite, quiet) -> None:
    """Export fused runs (kittishape fuse) for other tools, with a manifest (manifest.csv,
    and manifest.parquet where pyarrow is installed)."""
    from kittishape.products.export import export_runs

    s = export_runs(seq_dirs_of(run_dirs, seq), fmt, out, min_quality, overwrite, box, quiet)
    left = ""
    if min_quality is not None:
        left = (f" ({s.left_out_tracklets} tracklet(s) and {s.left_out_outputs} output(s) "
                f"below quality {min_quality:g} left out)")
    click.echo(f"{s.tracklets} tracklet(s), {s.outputs} output(s){left}: {s.files} files -> "
               f"{out} ({', '.join(p.name for p in s.manifest)})")


@click.command("fuse-eval")
@click.option("--fit", "fit_runs", multiple=True, type=click.Path(path_type=Path),
              help="Runs on simulated sequences the quality models are fitted on (e.g. "
                   "procedural, blocks, rounded, beyond cars: one kind per --fit); repeatable.")
@click.option("--report", "report_runs", multiple=True, type=click.Path(path_type=Path),
              help="Runs on simulated sequences the figures are reported on (e.g. the "
                   "validation meshes'); repeatable.")
@click.option("--held-out", "held_runs", multiple=True, type=click.Path(path_type=Path),
              help="Runs on simulated sequences whose quality figures are printed out of "
                   "sample: each sequence predicted by the calibration fitted on the --fit "
                   "sequences other than it (judges a fit set without the validation "
                   "meshes); repeatable.")
@click.option("--write-calibration", is_flag=True,
              help="Write the models fitted on --fit as the shipped calibration.")
@click.option("--select", "selection",
              type=click.Choice(["sequences", "fit-sets", "two-part"]), default="sequences",
              show_default=True,
              help="How the quality features are chosen: leave one sequence out; (fit-sets: "
                   "each --fit one kind of car, two at least) the worst rho of a model fitted "
                   "on one --fit and scored on another; or two-part: the tracklet's level as "
                   "fit-sets, each output's offset from it fitted on the first --fit "
                   "(features chosen leave one sequence out, or --within-features).")
@click.option("--within-features", default=None, metavar="F1,F2,...",
              help="--select two-part: the output features of the offset within a tracklet "
                   "(fitted on the first --fit) instead of choosing them, e.g. "
                   "log_points,log_agreement,trk_log_cross.")
@click.option("--ablations", is_flag=True, help="Fused CD without each step of the fusion.")
@click.option("--mesh/--no-mesh", "make_mesh", default=True, show_default=True)
@click.option("--open3d-watertight", is_flag=True,
              help="Also open3d's is_watertight (self-intersections too; seconds per mesh).")
@click.option("--quiet", "-q", is_flag=True)
def fuse_eval(fit_runs, report_runs, held_runs, write_calibration, selection, within_features,
              ablations, make_mesh, open3d_watertight, quiet) -> None:
    """Print the products' figures against truth on simulated sequences: fused shape vs the
    best and the mean frame, mesh <-> truth distances and the watertight share, and the
    quality score's Spearman correlation with CD to truth (on --report with the fitted or
    the shipped calibration; on --held-out out of sample)."""
    from kittishape import progress
    from kittishape.products.mesh import MeshConfig
    from kittishape.products.quality import check_features, load_calibration
    from kittishape.research import fuse_eval as ev

    if write_calibration and not fit_runs:
        raise UserError("--write-calibration needs --fit runs")
    if held_runs and not fit_runs:
        raise UserError("--held-out needs --fit runs")
    if not report_runs and not held_runs:
        raise UserError("nothing to report: pass --report or --held-out runs")
    if within_features is not None and selection != "two-part":
        raise UserError("--within-features needs --select two-part")
    wf = (check_features(f.strip() for f in within_features.split(",") if f.strip())
          if within_features else None)
    if selection != "sequences" and len(fit_runs) < 2:
        raise UserError(f"--select {selection} needs two --fit runs at least (one per kind of "
                        "car)")

    def gather(runs, mesh: bool, o3d: bool, abl: bool):
        return ev.collect(list(runs), mesh_cfg=MeshConfig() if mesh else None,
                          ablations=abl, open3d_watertight=o3d,
                          progress=None if quiet else lambda m: progress.note(m))

    if fit_runs:
        parts = [gather([f], False, False, False) for f in fit_runs]
        fitted = [r for rs in parts for r in rs]
        sets = ([k for k, rs in enumerate(parts) for _ in rs] if selection != "sequences"
                else None)
        within = 0 if selection == "two-part" else None
        cal, info = ev.calibrate(fitted, sets, within, wf)
        click.echo(f"quality fitted on {info['frames']} outputs of {info['tracklets']} "
                   f"tracklets ({len(info['groups'])} sequences; features chosen "
                   f"{info['selection']}): output features "
                   f"{', '.join(info['frame_features'])} (rho {info['frame_cv_rho']:.3f}); "
                   f"tracklet features {', '.join(info['tracklet_features'])} (rho "
                   f"{info['tracklet_cv_rho']:.3f})")
        if within is not None:
            click.echo(f"  offset within a tracklet: output features "
                       f"{', '.join(info['within_features'])} (rho "
                       f"{info['within_cv_rho']:.3f}, on {fit_runs[0]})")
        if write_calibration:
            click.echo(f"calibration -> {ev.write_calibration(cal, info)}")
        if held_runs:
            _print_held_out(ev, fitted, [gather([h], False, False, False) for h in held_runs],
                            held_runs, sets, within, wf)
    else:
        cal = load_calibration()
    if not report_runs:
        return
    results = gather(report_runs, make_mesh, open3d_watertight, ablations)
    click.echo("\nFused shape: CD x1e4 to the dense truth (tracklet units); frames' outputs "
               "2048 points, fused as written and resampled to 2048")
    click.echo(ev.format_rows(ev.fused_table(results)))
    if make_mesh:
        click.echo(f"\nMesh (watertight: tracklets with >= {ev.MIN_MESH_OUTPUTS} outputs) "
                   "beside the fused points: mean distance [cm] each way, surface CD x1e4")
        click.echo(ev.format_rows(ev.mesh_table(results)))
    click.echo("\nQuality: " + _quality_line(ev.quality_figures(results, cal)))
    secs = [r.seconds for r in results if "mesh" in r.seconds and r.outputs >= 35]
    if secs:
        import numpy as np

        fz, me = (float(np.median([s[k] for s in secs])) for k in ("fuse", "mesh"))
        click.echo(f"time (this machine, shared: not a benchmark): fuse {fz:.2f} s + mesh "
                   f"{me:.2f} s per tracklet of >= 35 outputs (median); kittishape fuse-bench "
                   "times it against a baseline")


def _quality_line(q: dict) -> str:
    return (f"Spearman rho (expected vs true CD) over {int(q['outputs'])} outputs "
            f"{q['rho']:.3f}; worst decile flagged by the lowest-quality decile "
            f"{q['worst_decile_flagged']:.2f}; median rho within a tracklet "
            f"{q['rho_within_tracklet_median']:.3f}; over {int(q['tracklets'])} tracklets "
            f"{q['rho_tracklets']:.3f}")


def _print_held_out(ev, fitted: list, held: list[list], names, sets=None, within=None,
                    within_features=None) -> None:
    """The out-of-sample quality figures of each --held-out run and of all of them pooled."""
    pooled = [r for rs in held for r in rs]
    preds = ev.held_out(fitted, pooled, sets, within, within_features)
    click.echo("\nQuality out of sample (each sequence by the calibration fitted on the "
               "other --fit sequences):")
    k = 0
    for name, rs in zip(names, held):
        click.echo(f"  {name}: " + _quality_line(ev.quality_figures(rs,
                                                                     preds=preds[k:k + len(rs)])))
        k += len(rs)
    if len(held) > 1:
        click.echo("  pooled: " + _quality_line(ev.quality_figures(pooled, preds=preds)))


@click.command("fuse-bench")
@click.argument("run_dir", type=click.Path(path_type=Path))
@click.option("--seq", type=int, default=None)
@click.option("--tracklet", default=None, help="Tracklet key [default: the one with the most "
                                               "outputs].")
@click.option("--reps", type=click.IntRange(1), default=5, show_default=True)
def fuse_bench(run_dir, seq, tracklet, reps) -> None:
    """Time fuse + mesh of one tracklet, interleaved with a baseline on the same machine: 40
    online steps of the shipped network at batch 1, so that a loaded machine shows in both
    and their ratio carries over; prints the CPU kind (AMX or not) and the load average."""
    from kittishape.research.fuse_bench import bench_fuse

    sds = seq_dirs_of((run_dir,), seq)
    if len(sds) > 1:
        raise UserError(f"{run_dir} holds several sequences: pass --seq")
    r = bench_fuse(sds[0], tracklet, reps)
    click.echo(f"tracklet {r['tracklet']} ({r['outputs']} outputs), one thread each (Poisson, the "
               f"baseline's torch steps), median of {reps}, interleaved; {r['cpu']} CPU, "
               f"{r['cores']} cores, load average {r['load']:.1f}:")
    click.echo(f"  fuse {r['fuse_s']:.3f} s + mesh {r['mesh_s']:.3f} s = {r['total_s']:.3f} s "
               f"per tracklet ({r['per40_s']:.3f} s per 40 outputs)")
    click.echo(f"  baseline: 40 online network steps at batch 1: {r['net_s']:.3f} s "
               f"({1e3 * r['net_s'] / 40:.1f} ms per step)")
    click.echo(f"  fuse + mesh / baseline: {r['total_s'] / r['net_s']:.2f} per tracklet, "
               f"{r['ratio']:.2f} per 40 outputs (the seconds are this machine's, as loaded as "
               "it was; the ratio is the figure that carries over)")


def register(group: click.Group) -> None:
    """Add this module's commands to the ``kittishape`` group."""
    for cmd in (fuse, export, fuse_eval, fuse_bench):
        group.add_command(cmd)
