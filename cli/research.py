"""The research commands: ``train``, ``evaluate``, ``evaluate-boxes``, ``evaluate-crops``,
``make-template``, ``benchmark``, ``model-info``."""

from __future__ import annotations

from pathlib import Path

import click
from kittishape.cli.options import Finite

from kittishape.errors import UserError
from kittishape.methods import METHODS, VARIANTS
from kittishape.model.config import PRESETS


def _slack(spec: str) -> tuple[float, float, float]:
    """``--box-slack L,W,H`` → three factors in [0, 1] (UserError otherwise)."""
    try:
        vals = tuple(float(x) for x in spec.split(","))
    except ValueError:
        vals = ()
    if len(vals) != 3 or not all(0.0 <= v <= 1.0 for v in vals):
        raise UserError(f"--box-slack {spec!r}: give three numbers in [0, 1], e.g. 0.04,0.1,0.05")
    return vals  # type: ignore[return-value]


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


def _widths(text: str | None, name: str) -> tuple[int, ...] | None:
    """"64,128,256" → (64, 128, 256); None stays None."""
    if text is None:
        return None
    try:
        out = tuple(int(x) for x in text.split(","))
    except ValueError:
        out = ()
    if not out or min(out) < 1:
        raise click.BadParameter(f"expected positive integers separated by commas, got {text!r}",
                                 param_hint=name)
    return out


@click.command()
@click.option("--stage", type=click.IntRange(0, 3), required=True,
              help="0: the alignment T-Nets alone (the rest frozen); 1: alignment + "
                   "completion; 2: refinement (stage 1 frozen); 3: whole pipeline on "
                   "multi-frame sequences (--frames).")
@click.option("--data", type=click.Path(path_type=Path), default=Path("data_cache/simcars"),
              show_default=True, help="Dataset from kittishape make-data.")
@click.option("--run", "run_dir", type=click.Path(path_type=Path), default=Path("runs/train"),
              show_default=True, help="Run folder: checkpoints, loss.csv, stageK.safetensors.")
@click.option("--steps", type=click.IntRange(1), required=True)
@click.option("--batch-size", type=click.IntRange(1), default=8, show_default=True)
@click.option("--lr", type=Finite(), default=1e-3, show_default=True)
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
@click.option("--rot-weight", type=Finite(0), default=1.0, show_default=True,
              help="Weight of the direct rotation loss ||R - R*||_F^2 on the alignment T-Nets "
              "(stages 1 and 3; 0: the EMD on aligned points alone, as the paper).")
@click.option("--box-slack", default="0,0,0", show_default=True, metavar="L,W,H",
              help="KITTI-like boxes looser than the car: each axis enlarged by a factor "
              "uniform in [1, 1 + slack] (e.g. 0.04,0.10,0.05 for mirrors, bumpers and roof "
              "loads inside a box); 0,0,0: boxes fit the body.")
@click.option("--paper-crop", is_flag=True,
              help="Under the paper's disturbance, cut each lidar view and the road and "
              "neighbours around it by the true box first (as a real label box's crop is); "
              "default: the whole clean view. Needs data from sim-v3 on.")
@click.option("--tnet-widths", default=None, metavar="W,W,W",
              help="New alignment T-Nets with these point-MLP widths (every other tensor "
              "from --init; train them with --stage 0 first).")
@click.option("--tnet-fc", default=None, metavar="F,F",
              help="The new alignment T-Nets' FC widths (with --tnet-widths).")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--quiet", "-q", is_flag=True)
def train(stage, data, run_dir, steps, batch_size, lr, preset, kind, error, frames, precision,
          init, device, until, rot_weight, box_slack, paper_crop, tnet_widths, tnet_fc, seed,
          quiet) -> None:
    """Train one stage of the temporal completion network (resumes from RUN/stageK.ckpt)."""
    from kittishape.research.train import LossWeights, TrainConfig, stage_init
    from kittishape.research.train import train as run_train

    slack = _slack(box_slack)
    widths, fc = _widths(tnet_widths, "--tnet-widths"), _widths(tnet_fc, "--tnet-fc")
    init = stage_init(run_dir, stage, init)
    out = run_train(TrainConfig(data=str(data), run=str(run_dir), stage=stage, steps=steps,
                                batch_size=batch_size, lr=lr, preset=preset, kind=kind,
                                error=error, frames=frames, precision=precision, seed=seed,
                                init=str(init) if init else None, device=device,
                                until=until, box_slack=slack, paper_crop=paper_crop,
                                tnet_widths=widths, align_fc=fc),
                    LossWeights(rot=rot_weight), quiet=quiet)
    click.echo(f"stage {stage} weights -> {out}")


@click.command()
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


@click.command("make-template")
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
    from kittishape.research.template import make_template as make

    out, info = make(data, shapes, seed, n_select, out, quiet)
    click.echo(f"medoid of {info['n_candidates']} training shapes: seed {info['medoid_seed']}, "
               f"mean CD to the others {info['mean_cd_to_others_x1e4']:.2f} x1e4 "
               f"(all pairs {info['mean_cd_all_pairs_x1e4']:.2f}) -> {out}")


@click.command()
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
    from kittishape.research.bench import benchmark as run

    methods = tuple(m.strip() for m in e2e_methods.split(",") if m.strip())
    for block in run(weights, preset, root, seq, tracks, tuple(int(b) for b in batches.split(",")),
                     reps, model, e2e, e2e_frames, e2e_cars, methods):
        click.echo(block)


@click.command("model-info")
@click.option("--weights", type=click.Path(path_type=Path), default=None)
@click.option("--preset", type=click.Choice(sorted(PRESETS)), default=None)
def model_info(weights, preset) -> None:
    """Print the network's config, parameter count per part and FLOPs per object."""
    from kittishape.research.bench import load_net
    from kittishape.research.bench import model_info as info

    click.echo(info(load_net(weights, preset)))


def _runs(_ctx, _param, values: tuple[str, ...]) -> dict[str, Path]:
    out = {}
    for v in values:
        name, sep, folder = v.partition("=")
        if not sep or not name or not folder:
            raise click.BadParameter(f"expected NAME=RESULTS_FOLDER, got {v!r}")
        if not Path(folder).is_dir():
            raise click.BadParameter(f"results folder not found: {folder}")
        out[name] = Path(folder)
    return out


@click.command("evaluate-boxes")
@click.option("--real-root", type=click.Path(path_type=Path), required=True,
              help="KITTI tracking root (training/velodyne, calib, label_02), e.g. "
                   "../shared/data/kitti/tracking.")
@click.option("--tracks", type=click.Path(path_type=Path), required=True,
              help="Tracker output: an AB3DMOT data_0 folder (SSSS.txt per sequence).")
@click.option("--seq", "seq_spec", default="all", show_default=True, metavar="SEQS",
              help="Sequences (12, 0-20, 0,12) or all: every one with scans, label_02 and "
                   "tracks.")
@click.option("--method", "methods", default="temporal,temporal:offline", show_default=True,
              callback=_csv_choice(tuple(METHODS), VARIANTS),
              help="Methods run through complete's pipeline and scored (NAME[:VARIANT], as "
                   "evaluate --method); a gated run's box before its gate is scored too.")
@click.option("--run", "runs", multiple=True, callback=_runs, metavar="NAME=FOLDER",
              help="Also score an existing complete results folder (of the same tracks), "
                   "e.g. before=results/main; repeatable.")
@click.option("--out", type=click.Path(path_type=Path), default=Path("results/evaluate-boxes"),
              show_default=True, help="Folder for the runs (runs/) and the tables.")
@click.option("--max-dist", type=Finite(0, min_open=True), default=2.0,
              show_default=True, help="Largest ground-plane centre distance of a match (m).")
@click.option("--min-iou", type=Finite(0, 1), default=0.1, show_default=True,
              help="Smallest bird's-eye-view IoU of a match.")
@click.option("--fit-gate", is_flag=True,
              help="Also fit the pose gate's thresholds on each sequence and confirm them on "
                   "the others (gate_fit.csv).")
@click.option("--overwrite", is_flag=True, help="Replace the tables and the runs.")
@click.option("--quiet", "-q", is_flag=True, help="No progress, notes or tables.")
def evaluate_boxes(real_root, tracks, seq_spec, methods, runs, out, max_dist, min_iou,
                   fit_gate, overwrite, quiet) -> None:
    """Score tracker boxes and refined boxes against label_02 on real sequences: centre,
    yaw (mod 180°, flips counted) and l/w/h errors, per sequence and pooled, by crop points
    and by range (boxes matched one to one per frame by ground-plane centre distance with a
    BEV IoU gate). Writes boxes_tables.csv / .md and boxes_records.csv."""
    from kittishape import progress
    from kittishape.research.eval_boxes import evaluate_boxes as run
    from kittishape.research.eval_boxes import format_tables, real_sequences
    from kittishape.run.batch import parse_seqs

    if not (real_root / "training").is_dir():
        raise UserError(f"no 'training' folder under {real_root}")
    if not tracks.is_dir():
        raise UserError(f"tracks folder not found: {tracks}")
    seqs = parse_seqs(seq_spec, lambda: real_sequences(real_root, tracks))

    def note(msg: str) -> None:
        if not quiet:
            progress.note(msg)

    got = run(real_root, tracks, out, seqs, methods, runs, max_dist, min_iou, fit_gate,
              overwrite, quiet, note)
    if not quiet:
        click.echo(format_tables(got["tables"]))
        if "gate_fit" in got:
            click.echo("\nGate fit (fit on one sequence, confirm on the other):")
            click.echo(got["gate_fit"].to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    click.echo(f"tables -> {out}")


@click.command("evaluate-crops")
@click.option("--real-root", type=click.Path(path_type=Path), required=True,
              help="KITTI tracking root (training/velodyne, calib, label_02).")
@click.option("--seq", "seq_spec", default="all", show_default=True, metavar="SEQS",
              help="Sequences (12, 0,12) or all: every one with scans and label_02.")
@click.option("--draws", type=click.IntRange(1), default=20, show_default=True,
              help="Perturbations of every label box per error model.")
@click.option("--error", "errors", default="kitti,paper", show_default=True,
              callback=_csv_choice(("kitti", "paper")),
              help="Error models: kitti (the KITTI-like tracker, kittishape.sim.tracker), "
                   "paper (±20° / ±0.1 diagonal of the normalised input).")
@click.option("--method", "methods", default="temporal", show_default=True,
              callback=_csv_choice(tuple(METHODS), VARIANTS),
              help="Methods (NAME[:VARIANT]); a gated one's box before its gate is scored "
                   "too.")
@click.option("--out", type=click.Path(path_type=Path), default=Path("results/evaluate-crops"),
              show_default=True, help="Folder for the tables.")
@click.option("--box-extent/--no-box-extent", default=True, show_default=True,
              help="The kitti cases' refined boxes grow to the scan's points, as complete's "
                   "(--box-extent there).")
@click.option("--batch-size", type=click.IntRange(1), default=64, show_default=True)
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--overwrite", is_flag=True, help="Replace the tables.")
@click.option("--quiet", "-q", is_flag=True, help="No progress, notes or tables.")
def evaluate_crops(real_root, seq_spec, draws, errors, methods, out, box_extent, batch_size,
                   seed, overwrite, quiet) -> None:
    """Real crops with known truth: every labelled Car / Van box of real sequences seen
    through boxes of an error model, completed and refined, scored against the label box by
    crop points and by label class. Writes crops_tables.csv / .md, crops_classes.csv and
    crops_records.csv."""
    from kittishape import progress
    from kittishape.research.eval_real_crops import evaluate_crops as run
    from kittishape.research.eval_real_crops import label_sequences
    from kittishape.run.batch import parse_seqs
    from kittishape.tracking.extent import ExtentConfig

    if not (real_root / "training").is_dir():
        raise UserError(f"no 'training' folder under {real_root}")
    seqs = parse_seqs(seq_spec, lambda: label_sequences(real_root))

    def note(msg: str) -> None:
        if not quiet:
            progress.note(msg)

    got = run(real_root, out, seqs, methods, draws, errors, seed, batch_size, overwrite,
              quiet, note, extent=ExtentConfig() if box_extent else None)
    if not quiet:
        click.echo(got["markdown"])
    click.echo(f"tables -> {out}")

