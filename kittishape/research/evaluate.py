"""Evaluation on held-out simulated cars and real meshes, each figure averaged over draws.

Tables (CD ×10⁴ in the normalised canonical frame unless said):

- ``frames``: CD at frames 1..F for ``temporal``, ``no_temporal`` (memory and window off),
  ``no_refine`` (stage 1 output P_in) and every other method of the run; paper disturbance
  (Tables V, VII), and ``temporal`` on undisturbed input;
- ``alignment``: CD and EMD of P_align⁰ vs the ground-truth-aligned input, and of the unaligned
  input (Table VI); plus the rotation error of the T-Net in degrees, and both after the pose
  refinement (:mod:`kittishape.methods.registration`);
- ``inputs``: CD at frames 1..5 for 2048 / 1024 / 512 / 256 distinct input points (Table IX);
- ``errors_*`` (:mod:`kittishape.research.eval_errors`): shape CD, refined-box pose (centre, yaw,
  rotation) and end-to-end CD for every method, per car set (procedural test cars, real meshes)
  and pose-error model (``kitti``, ``paper``), frames 1..F;
- ``real_pose`` (:mod:`kittishape.research.eval_real`): refined boxes on real KITTI tracks vs
  label_02.

Ablations, undisturbed input and input counts run over ``ablation_frames`` (5, as the paper's
Tables VII and IX); the main temporal and baseline runs over ``frames`` (10, Table V).
"""

from __future__ import annotations

import time
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from kittishape import progress
from kittishape.datasets.meshes import mesh_files
from kittishape.datasets.simcars import SimCarsDataset
from kittishape.loss.emd import emd_corresponding
from kittishape.methods import (
    METHODS,
    VARIANTS,
    CompletionMethod,
    MethodOptions,
    method_class,
    variant_options,
)
from kittishape.methods.temporal import TemporalMethod
from kittishape.model.network import TrackState
from kittishape.ops.chamfer import chamfer_distance
from kittishape.ops.rotation6d import rotation_angle_deg
from kittishape.research.eval_errors import (
    METRICS,
    decomposed_tables,
    evaluate_cars,
    frames_of,
    mesh_cars,
    per_car_table,
    procedural_cars,
    run_online,
)
from kittishape.research.eval_real import real_pose_table
from kittishape.tracking.frames import CropConfig


@dataclass
class EvalConfig:
    """What ``kittishape evaluate`` runs (see the module docstring for the tables)."""

    data: str
    weights: str | None = None
    template: str | None = None  # None: weights/template.npz
    shapes: int = 64  # procedural test cars (0: none)
    draws: int = 10
    frames: int = 10
    kind: str = "lidar"
    batch_size: int = 32
    seed: int = 0
    inputs: tuple[int, ...] = (2048, 1024, 512, 256)
    ablation_frames: int = 5  # ablations, undisturbed input and input counts (Tables VII, IX)
    methods: tuple[str, ...] = tuple(METHODS)
    errors: tuple[str, ...] = ("kitti", "paper")  # pose-error models of the errors_* tables
    meshes: str | None = None  # folder of real car meshes (*.obj)
    ablations: bool = True  # the frames / alignment / inputs tables
    real_root: str | None = None  # KITTI tracking root for the real_pose table
    real_tracks: str | None = None
    real_seq: int = 12
    real_frames: tuple[int, int] | None = None


def _cd(a: torch.Tensor, b: torch.Tensor) -> np.ndarray:
    return 1e4 * chamfer_distance(a.float(), b.float()).numpy()


def _run_network(method: TemporalMethod, ds: SimCarsDataset, items: list[int], n_frames: int,
                 refine: bool, temporal: bool, bs: int):
    """Stream ``n_frames`` of each item through the network; per-frame CD and alignment stats."""
    cds = np.zeros((len(items), n_frames))
    align = {"cd_aligned": [], "emd_aligned": [], "cd_input": [], "emd_input": [], "rot_err": [],
             "cd_aligned_icp": [], "rot_err_icp": []}
    for k in range(0, len(items), bs):
        chunk = items[k:k + bs]
        batch = [ds[i] for i in chunk]
        partial = torch.stack([b["partial"] for b in batch])
        aligned = torch.stack([b["aligned"] for b in batch])
        gt = torch.stack([b["gt"] for b in batch])
        rot_gt = torch.stack([b["rot"] for b in batch])
        box = torch.stack([b["box"] for b in batch])  # (B, T, 3) tracker l, w, h / diagonal
        states = [TrackState() for _ in chunk]
        for t in range(n_frames):
            out = method.net.step(states, partial[:, t].to(method.dtype), refine=refine,
                                  temporal=temporal,
                                  box=box[:, t] if method.net.cfg.box_input else None)
            cds[k:k + len(chunk), t] = _cd(out.final, gt)
            if t == 0:
                a0 = out.enc.aligned[0].float()
                align["cd_aligned"] += list(_cd(a0, aligned[:, 0]))
                align["emd_aligned"] += list(emd_corresponding(a0, aligned[:, 0]).numpy())
                align["cd_input"] += list(_cd(partial[:, 0], aligned[:, 0]))
                align["emd_input"] += list(emd_corresponding(partial[:, 0], aligned[:, 0]).numpy())
                r_err = out.rotation.float() @ rot_gt[:, 0].transpose(1, 2)
                align["rot_err"] += list(rotation_angle_deg(r_err).numpy())
                # the same after the pose refinement of complete --pose-refine
                r_icp, t_icp = _icp_alignment(partial[:, 0], out)
                a_icp = partial[:, 0].double() @ r_icp.transpose(1, 2) + t_icp[:, None]
                align["cd_aligned_icp"] += list(_cd(a_icp, aligned[:, 0]))
                r_err = r_icp.float() @ rot_gt[:, 0].transpose(1, 2)
                align["rot_err_icp"] += list(rotation_angle_deg(r_err).numpy())
    return cds, {k: float(np.mean(v)) for k, v in align.items()}


def _icp_alignment(partial: torch.Tensor, out) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, 3, 3), (B, 3) float64: the network's alignment refined by ICP of the (B, N, 3) input
    onto its coarse completion (:func:`kittishape.methods.registration.refine_pose`)."""
    from kittishape.methods.registration import refine_poses

    src = [np.unique(s, axis=0) for s in partial.double().numpy()]
    rot, tr, _ = refine_poses(src, out.coarse.double().numpy(), out.rotation.double().numpy(),
                              out.translation.double().numpy())
    return torch.as_tensor(rot), torch.as_tensor(tr)


def _run_baseline(method: CompletionMethod, ds: SimCarsDataset, items: list[int],
                  n_frames: int, seed: int, bs: int) -> np.ndarray:
    """Per-frame shape CD of any registry method on the dataset's observations (online)."""
    obs = [ds.observation(i) for i in items]
    frames = [frames_of(ob, f"test/{i}", i)[:n_frames] for i, ob in zip(items, obs)]
    cds = np.zeros((len(items), n_frames))
    seeds = [int(zlib.crc32(f"{seed}/{i}".encode())) for i in items]
    for t, idx, comps in run_online(method, frames, seeds, bs):
        out = torch.as_tensor(np.stack([c.points for c in comps]))
        gt = torch.as_tensor(np.stack([obs[k].gt for k in idx]))
        cds[idx, t] = _cd(out, gt)
    return cds


def _ablation_tables(cfg: EvalConfig, method: TemporalMethod,
                     baselines: dict[str, CompletionMethod], note, quiet: bool
                     ) -> dict[str, pd.DataFrame]:
    """The paper's tables on procedural test cars (paper disturbance): frames, alignment,
    inputs and their long form ``raw``."""
    n_pts = method.input_points
    rows, align_rows, input_rows = [], [], []
    for d in progress.track(range(cfg.draws), "evaluating (draws)", quiet):
        ds = SimCarsDataset(Path(cfg.data), "test", n_frames=cfg.frames, n_points=n_pts,
                            kind=cfg.kind, first_frames=True, seed=cfg.seed + 1000 * d,
                            limit=cfg.shapes)
        items = list(range(len(ds)))
        n_abl = min(cfg.ablation_frames, cfg.frames)
        for name, refine, temporal in (("temporal", True, True), ("no_temporal", True, False),
                                       ("no_refine", False, True)):
            n_fr = cfg.frames if name == "temporal" else n_abl
            cds, al = _run_network(method, ds, items, n_fr, refine, temporal, cfg.batch_size)
            rows += [{"draw": d, "method": name, "input": "disturbed", "frame": t + 1,
                      "cd_x1e4": float(cds[:, t].mean())} for t in range(n_fr)]
            if name == "temporal":
                align_rows.append({"draw": d, **al})
        for name, base in baselines.items():
            cds = _run_baseline(base, ds, items, cfg.frames, cfg.seed + d, cfg.batch_size)
            rows += [{"draw": d, "method": name, "input": "disturbed", "frame": t + 1,
                      "cd_x1e4": float(cds[:, t].mean())} for t in range(cfg.frames)]
        clean = SimCarsDataset(Path(cfg.data), "test", n_frames=cfg.frames, n_points=n_pts,
                               kind=cfg.kind, first_frames=True, seed=cfg.seed + 1000 * d,
                               disturb=False, limit=cfg.shapes)
        cds, _ = _run_network(method, clean, items, n_abl, True, True, cfg.batch_size)
        rows += [{"draw": d, "method": "temporal", "input": "undisturbed", "frame": t + 1,
                  "cd_x1e4": float(cds[:, t].mean())} for t in range(n_abl)]
        for n_in in cfg.inputs:
            sub = SimCarsDataset(Path(cfg.data), "test", n_frames=n_abl,
                                 n_points=n_pts, kind=cfg.kind, first_frames=True,
                                 seed=cfg.seed + 1000 * d, n_input=n_in, limit=cfg.shapes)
            cds, _ = _run_network(method, sub, items, n_abl, True, True, cfg.batch_size)
            input_rows += [{"draw": d, "n_input": n_in, "frame": t + 1,
                            "cd_x1e4": float(cds[:, t].mean())} for t in range(n_abl)]
        note(f"ablations: draw {d + 1}/{cfg.draws} done")
    frames = pd.DataFrame(rows)
    table_frames = frames.groupby(["method", "input", "frame"], sort=False).cd_x1e4.mean(
        ).unstack("frame")
    align = pd.DataFrame(align_rows).drop(columns="draw").mean().to_frame("mean").T
    inputs = pd.DataFrame(input_rows).groupby(["n_input", "frame"]).cd_x1e4.mean().unstack()
    return {"frames": table_frames, "alignment": align, "inputs": inputs, "raw": frames}


def _error_tables(cfg: EvalConfig, methods: dict[str, CompletionMethod], n_points: int,
                  note, quiet: bool) -> dict[str, pd.DataFrame]:
    """The decomposed errors (:mod:`kittishape.research.eval_errors`) of every method."""
    proc = []
    if cfg.shapes > 0:
        proc = procedural_cars(Path(cfg.data), cfg.shapes, cfg.frames, cfg.kind, note=note)
        note(f"errors: {len(proc)} procedural test car(s) loaded")
    recs: list[dict] = []
    for d in progress.track(range(cfg.draws), "evaluating errors (draws)", quiet):
        cars = list(proc)
        if cfg.meshes:
            cars += mesh_cars(Path(cfg.meshes), d, cfg.frames, cfg.seed)
            note(f"errors: draw {d + 1}: {len(cars) - len(proc)} mesh(es) scaled and scanned")
        for model in cfg.errors:
            recs += evaluate_cars(methods, cars, model, d, n_points, cfg.batch_size, cfg.seed,
                                  note=note)
    records = pd.DataFrame(recs)
    out = {f"errors_{k}": v for k, v in decomposed_tables(records, list(methods)).items()}
    out["errors_per_car"] = per_car_table(records, list(methods))
    out["errors_records"] = records
    return out


def evaluate(cfg: EvalConfig, quiet: bool = False) -> dict[str, pd.DataFrame]:
    """Run every table the config asks for (see module docstring); returns them as data frames.

    Progress goes to stderr unless ``quiet``.
    """
    from kittishape.errors import UserError

    unknown = [m for m in cfg.methods if m.split(":")[0] not in METHODS
               or any(v not in VARIANTS for v in m.split(":")[1:])]
    if unknown:
        raise UserError(f"unknown method(s) {', '.join(unknown)} (choose from "
                        f"{', '.join(sorted(METHODS))}, each optionally with "
                        f"{', '.join(':' + v for v in VARIANTS)})")
    if cfg.shapes <= 0 and not cfg.meshes and not cfg.real_root:
        raise UserError("nothing to evaluate: --shapes 0 and no --meshes or --real-root")
    if cfg.real_root and not cfg.real_tracks:
        raise UserError("--real-root needs --real-tracks (the tracker output to refine)")
    if cfg.meshes:
        mesh_files(Path(cfg.meshes))  # a wrong folder fails now, not after the ablations
    with torch.no_grad():  # not set_grad_enabled(False): that would outlive the call
        return _evaluate(cfg, quiet)


def eval_method(spec: str, **kw) -> CompletionMethod:
    """A method by ``NAME[:VARIANT...]``: ``offline`` (two passes, as ``complete --offline``),
    ``align2`` (the network's T-Nets run twice), ``noicp`` (the T-Net's alignment without
    the pose refinement that ``temporal`` and ``complete`` apply), so variants are compared in
    one table."""
    name, options = variant_options(spec, MethodOptions(**kw))
    return method_class(name).build(options)


def _evaluate(cfg: EvalConfig, quiet: bool) -> dict[str, pd.DataFrame]:
    t0 = time.perf_counter()

    def note(msg: str) -> None:
        if not quiet:
            progress.note(f"[{time.perf_counter() - t0:6.0f} s] {msg}")

    weights = Path(cfg.weights) if cfg.weights else None
    template = Path(cfg.template) if cfg.template else None
    methods = {name: eval_method(name, weights=weights, template=template)
               for name in cfg.methods}
    net = methods.get("temporal")
    if net is None and cfg.ablations and cfg.shapes > 0:
        net = TemporalMethod.from_weights(weights)
    # the input size of the network, whichever variant of it runs (temporal:noicp alone too)
    nets = [m for m in [net, *methods.values()] if isinstance(m, TemporalMethod)]
    n_points = nets[0].input_points if nets else CropConfig().n_points
    tables: dict[str, pd.DataFrame] = {}
    if cfg.ablations and cfg.shapes > 0:
        tables.update(_ablation_tables(cfg, net, {k: m for k, m in methods.items()
                                                  if k != "temporal"}, note, quiet))
    if cfg.errors and (cfg.shapes > 0 or cfg.meshes):
        tables.update(_error_tables(cfg, methods, n_points, note, quiet))
    if cfg.real_root:
        tables["real_pose"] = real_pose_table(Path(cfg.real_root), cfg.real_tracks, methods,
                                              cfg.real_seq, cfg.real_frames, cfg.seed,
                                              n_points=n_points, note=note)
    note("done")
    return tables


def write_results(tables: dict[str, pd.DataFrame], out: Path, cfg: EvalConfig | None = None
                  ) -> list[Path]:
    """CSV per table (``NAME.csv``), the run's settings (``config.json``) and, with the
    ablations, a PNG plot of CD over frames."""
    import json
    from dataclasses import asdict

    from kittishape.figures.render import line_plot, save_png
    from kittishape.formats.atomic import atomic_write_text

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, df in tables.items():
        p = out / f"{name}.csv"
        long_form = name in ("raw", "errors_records")
        atomic_write_text(p, df.to_csv(index=not long_form, float_format="%.6g"))
        paths.append(p)
    if cfg is not None:
        atomic_write_text(out / "config.json", json.dumps(asdict(cfg), indent=2))
        paths.append(out / "config.json")
    if "frames" in tables:
        fr = tables["frames"]
        series = {f"{m} ({i})": fr.loc[(m, i)].dropna().to_numpy() for m, i in fr.index}
        save_png(line_plot(series, xlabel="frame of the sequence",
                           ylabel="CD ×10⁴ to ground truth",
                           title="Per-frame CD, held-out simulated cars", logy=True),
                 out / "cd_over_frames.png")
        paths.append(out / "cd_over_frames.png")
    return paths


def format_tables(tables: dict[str, pd.DataFrame]) -> str:
    """The tables as text (what ``kittishape evaluate`` prints)."""
    fmt = {"float_format": lambda v: f"{v:8.2f}"}
    parts = []
    if "frames" in tables:
        parts += ["Per-frame CD x1e4 (held-out simulated cars, paper disturbance, mean over "
                  "draws)", tables["frames"].to_string(**fmt), "",
                  "Alignment (frame 1): CD x1e4 / EMD of P_align vs the GT-aligned input, and "
                  "of the unaligned input; T-Net rotation error (deg); *_icp: after the pose "
                  "refinement (complete --pose-refine)",
                  tables["alignment"].to_string(**fmt), "",
                  "CD x1e4 by distinct input points (Table IX)",
                  tables["inputs"].to_string(**fmt), ""]
    fine = {"float_format": lambda v: f"{v:7.3f}"}
    for metric, title in METRICS.items():
        t = tables.get(f"errors_{metric}")
        if t is not None:
            parts += [f"{title}, per frame, mean over cars and draws; then mean and median",
                      t.to_string(**(fine if metric == "centre_m" else fmt)), ""]
    if "errors_per_car" in tables:
        t = tables["errors_per_car"]
        if "meshes" in t.index.get_level_values("set"):
            parts += ["End-to-end CD x1e4 per mesh (mean over frames and draws)",
                      t.loc["meshes"].to_string(**fmt), ""]
    if "real_pose" in tables:
        parts += ["Real KITTI: refined boxes vs label_02 Car boxes (matched by the tracker box, "
                  "same frame, nearest centre <= 2 m)",
                  tables["real_pose"].to_string(float_format=lambda v: f"{v:7.3f}"), ""]
    return "\n".join(parts).rstrip()
