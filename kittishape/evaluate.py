"""Evaluation on held-out simulated shapes, each figure averaged over draws of the disturbance.

Tables (CD ×10⁴ in the normalised canonical frame unless said):

- ``frames``: CD at frames 1..F for ``temporal``, ``no_temporal`` (memory and window off),
  ``no_refine`` (stage 1 output P_in), ``accumulate`` and ``raw``; disturbed input
  (Tables V, VII), and ``temporal`` on undisturbed input;
- ``alignment``: CD and EMD of P_align⁰ vs the ground-truth-aligned input, and of the unaligned
  input (Table VI); plus the rotation error of the T-Net in degrees;
- ``inputs``: CD at frames 1..5 for 2048 / 1024 / 512 / 256 distinct input points (Table IX).

Ablations, undisturbed input and input counts run over ``ablation_frames`` (5, as the paper's
Tables VII and IX); the main temporal and baseline runs over ``frames`` (10, Table V).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from kittishape import progress
from kittishape.datasets.simcars import SimCarsDataset
from kittishape.frames import resample
from kittishape.loss.emd import emd_corresponding
from kittishape.methods.temporal import TemporalMethod
from kittishape.model.network import TrackState
from kittishape.ops.chamfer import chamfer_distance
from kittishape.ops.rotation6d import rotation_angle_deg


@dataclass
class EvalConfig:
    data: str
    weights: str | None = None
    shapes: int = 64
    draws: int = 10
    frames: int = 10
    kind: str = "lidar"
    batch_size: int = 32
    seed: int = 0
    inputs: tuple[int, ...] = (2048, 1024, 512, 256)
    ablation_frames: int = 5  # ablations, undisturbed input and input counts (Tables VII, IX)


def _cd(a: torch.Tensor, b: torch.Tensor) -> np.ndarray:
    return 1e4 * chamfer_distance(a.float(), b.float()).numpy()


def _run_network(method: TemporalMethod, ds: SimCarsDataset, items: list[int], n_frames: int,
                 refine: bool, temporal: bool, bs: int):
    """Stream ``n_frames`` of each item through the network; per-frame CD and alignment stats."""
    cds = np.zeros((len(items), n_frames))
    align = {"cd_aligned": [], "emd_aligned": [], "cd_input": [], "emd_input": [], "rot_err": []}
    for k in range(0, len(items), bs):
        chunk = items[k:k + bs]
        batch = [ds[i] for i in chunk]
        partial = torch.stack([b["partial"] for b in batch])
        aligned = torch.stack([b["aligned"] for b in batch])
        gt = torch.stack([b["gt"] for b in batch])
        rot_gt = torch.stack([b["rot"] for b in batch])
        states = [TrackState() for _ in chunk]
        for t in range(n_frames):
            out = method.net.step(states, partial[:, t].to(method.dtype), refine=refine,
                                  temporal=temporal)
            cds[k:k + len(chunk), t] = _cd(out.final, gt)
            if t == 0:
                a0 = out.enc.aligned[0].float()
                align["cd_aligned"] += list(_cd(a0, aligned[:, 0]))
                align["emd_aligned"] += list(emd_corresponding(a0, aligned[:, 0]).numpy())
                align["cd_input"] += list(_cd(partial[:, 0], aligned[:, 0]))
                align["emd_input"] += list(emd_corresponding(partial[:, 0], aligned[:, 0]).numpy())
                r_err = out.rotation.float() @ rot_gt[:, 0].transpose(1, 2)
                align["rot_err"] += list(rotation_angle_deg(r_err).numpy())
    return cds, {k: float(np.mean(v)) for k, v in align.items()}


def _run_baseline(name: str, ds: SimCarsDataset, items: list[int], n_frames: int, seed: int
                  ) -> np.ndarray:
    cds = np.zeros((len(items), n_frames))
    for j, i in enumerate(items):
        b = ds[i]
        rng = np.random.default_rng([seed, i])
        fused = []
        for t in range(n_frames):
            p = b["partial"][t].numpy()
            if name == "raw":
                out = p
            else:  # accumulate: every disturbed frame so far, stacked (the tracker frames)
                fused.append(np.unique(p, axis=0))
                out = resample(np.concatenate(fused), 2048, rng)
            cds[j, t] = _cd(torch.as_tensor(out)[None], b["gt"][None])[0]
    return cds


def evaluate(cfg: EvalConfig, quiet: bool = False) -> dict[str, pd.DataFrame]:
    """Run every table (see module docstring); returns them as data frames."""
    torch.set_grad_enabled(False)
    method = TemporalMethod.from_weights(Path(cfg.weights) if cfg.weights else None)
    t0 = time.perf_counter()

    def note(msg: str) -> None:
        if not quiet:
            progress.note(f"[{time.perf_counter() - t0:6.0f} s] {msg}")

    n_pts = method.net.cfg.n_points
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
        for name in ("accumulate", "raw"):
            cds = _run_baseline(name, ds, items, cfg.frames, cfg.seed + d)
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
        note(f"draw {d + 1}/{cfg.draws} done")
    frames = pd.DataFrame(rows)
    table_frames = frames.groupby(["method", "input", "frame"]).cd_x1e4.mean().unstack("frame")
    align = pd.DataFrame(align_rows).drop(columns="draw").mean().to_frame("mean").T
    inputs = pd.DataFrame(input_rows).groupby(["n_input", "frame"]).cd_x1e4.mean().unstack()
    return {"frames": table_frames, "alignment": align, "inputs": inputs, "raw": frames}


def write_results(tables: dict[str, pd.DataFrame], out: Path) -> list[Path]:
    """CSV per table and a PNG plot of CD over frames."""
    from kittishape.formats.atomic import atomic_write_text
    from kittishape.render import line_plot, save_png

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, df in tables.items():
        p = out / f"{name}.csv"
        atomic_write_text(p, df.to_csv(float_format="%.4f"))
        paths.append(p)
    fr = tables["frames"]
    series = {f"{m} ({i})": fr.loc[(m, i)].dropna().to_numpy() for m, i in fr.index}
    save_png(line_plot(series, xlabel="frame of the sequence", ylabel="CD ×10⁴ to ground truth",
                       title="Per-frame CD, held-out simulated cars", logy=True),
             out / "cd_over_frames.png")
    paths.append(out / "cd_over_frames.png")
    return paths


def format_tables(tables: dict[str, pd.DataFrame]) -> str:
    fmt = {"float_format": lambda v: f"{v:8.2f}"}
    parts = ["Per-frame CD x1e4 (held-out simulated cars, mean over disturbance draws)",
             tables["frames"].to_string(**fmt), "",
             "Alignment (frame 1): CD x1e4 / EMD of P_align vs the GT-aligned input, and of the "
             "unaligned input; T-Net rotation error (deg)",
             tables["alignment"].to_string(**fmt), "",
             "CD x1e4 by distinct input points (Table IX)", tables["inputs"].to_string(**fmt)]
    return "\n".join(parts)
