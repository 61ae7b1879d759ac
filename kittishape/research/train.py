"""Three-stage training of the temporal completion network (the paper's schedule).

0. ``stage 0`` (ours, optional): the alignment T-Nets alone on single frames, every other
   tensor frozen; the stage-1 terms on the alignment, α·L_emd + L_huber + the rotation loss.
   With ``tnet_widths`` / ``align_fc`` it fits new, wider T-Nets into trained weights.
1. ``stage 1``: alignment + completion (T-Nets, encoders, GRU, decoder) on single frames;
   loss α·L_emd + L_huber + β·CD(P_r, gt) + λ_f·‖I − AAᵀ‖².
2. ``stage 2``: the refinement network on single frames, stage 1 frozen; β·CD(P_f, gt) + γ·L_lap.
3. ``stage 3``: the whole pipeline on sequences of ``frames`` views (BPTT through the GRU,
   sliding window), every per-frame term plus β_t·CD between consecutive outputs.

Checkpoints (``RUN/stageK.ckpt``) make every stage resumable, exactly: the batch of every step
is a function of (seed, step) alone, so a resumed run sees the same batches and gives the same
losses as an uninterrupted one. The loss log is ``RUN/loss.csv``.
"""

from __future__ import annotations

import csv
import math
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch

from kittishape import progress
from kittishape.datasets.simcars import SimCarsDataset
from kittishape.loss import chamfer_distance, emd_corresponding, laplacian_loss, translation_huber
from kittishape.model.config import PRESETS, ModelConfig
from kittishape.model.io import save_weights
from kittishape.model.network import TemporalCompletionNet
from kittishape.model.tnet import orthogonality_penalty
from kittishape.ops.fps import gather_points


@dataclass
class LossWeights:
    """α, β, γ of the paper's overall loss, plus the feature-transform and temporal terms."""

    alpha: float = 1.0  # EMD (3 for resolution 0, 1 for the others, inside L_emd)
    beta: float = 100.0  # CD on P_r and P_f
    gamma: float = 1000.0  # scale-dependent Laplacian
    feat_reg: float = 1e-3  # PointNet's ‖I − AAᵀ‖² on the feature T-Nets
    temporal: float = 50.0  # CD between consecutive frames' outputs (stage 3)
    emd_res_weights: tuple[float, ...] = (3.0, 1.0, 1.0)
    huber_delta: float = 2.0
    rot: float = 1.0  # ‖R − R*‖²_F on every alignment T-Net's rotation (see docs/design.md)


LOG_TERMS = ("emd", "huber", "rot", "cd_r", "cd_f", "lap", "temporal")  # loss.csv's terms


@dataclass
class TrainConfig:
    data: str
    run: str
    stage: int
    steps: int
    batch_size: int = 8
    lr: float = 1e-3
    preset: str = "cpu"
    kind: str = "mix"
    error: str = "mix"  # pose-error model of the inputs (kittishape.sim.pose_error)
    frames: int | None = None  # sequence length (default: 1 in stages 1-2, 5 in stage 3)
    precision: str = "auto"  # bf16 autocast where the CPU has AMX / AVX512-BF16 (or CUDA)
    seed: int = 0
    init: str | None = None  # weights of the previous stage
    ckpt_every: int = 50
    log_every: int = 10
    device: str = "auto"
    until: int | None = None  # stop (checkpointed) after this step; the schedule spans `steps`
    box_slack: tuple[float, float, float] = (0.0, 0.0, 0.0)  # KITTI-like boxes looser than cars
    paper_crop: bool = False  # ±20° lidar views cut by the true box with their clutter
    # new alignment T-Nets of these widths (point MLP, FC), every other tensor from ``init``
    tnet_widths: tuple[int, ...] | None = None
    align_fc: tuple[int, ...] | None = None

    @property
    def n_frames(self) -> int:
        if self.stage == 0:  # the alignment is per frame
            return 1
        if self.frames is not None:
            return self.frames
        return 5 if self.stage == 3 else 1


ALIGN_PREFIX = "encoder.tnets."  # the alignment T-Nets' tensors (stage 0 trains only these)


def build_network(cfg: TrainConfig, dev: torch.device) -> TemporalCompletionNet:
    """The network a stage starts from: ``cfg.init`` (or a fresh ``cfg.preset``), with new
    alignment T-Nets where ``cfg.tnet_widths`` / ``cfg.align_fc`` change their widths."""
    new_tnets = {k: v for k, v in (("tnet_widths", cfg.tnet_widths), ("align_fc", cfg.align_fc))
                 if v is not None}
    if cfg.init:
        from kittishape.model.io import load_weights

        net, _ = load_weights(Path(cfg.init), device=str(dev))
    else:
        net = TemporalCompletionNet(PRESETS[cfg.preset] if cfg.preset in PRESETS
                                    else ModelConfig()).to(dev)
    now = {"tnet_widths": net.cfg.tnet_widths, "align_fc": net.cfg.align_fc or net.cfg.tnet_fc}
    changed = any(tuple(now[k]) != tuple(v) for k, v in new_tnets.items())
    if changed:
        wide = TemporalCompletionNet(replace(net.cfg, **new_tnets)).to(dev)
        keep = {k: v for k, v in net.state_dict().items() if not k.startswith(ALIGN_PREFIX)}
        missing, unexpected = wide.load_state_dict(keep, strict=False)
        assert not unexpected and all(k.startswith(ALIGN_PREFIX) for k in missing)
        net = wide
    return net.train()


def alignment_terms(idx: list[torch.Tensor], rots: list[torch.Tensor],
                    transs: list[torch.Tensor], aligned: list[torch.Tensor], batch: dict, t: int,
                    w: LossWeights) -> dict[str, torch.Tensor]:
    """The alignment T-Nets' terms of frame ``t`` (EMD of the aligned points, Huber on the
    translation, the direct rotation loss) from the encoder's per-resolution alignment
    (:meth:`~kittishape.model.encoder.MultiResolutionEncoder.align`)."""
    aligned_gt = batch["aligned"][:, t]
    emd = sum(w.emd_res_weights[i] * emd_corresponding(a, gather_points(aligned_gt, j)).mean()
              for i, (j, a) in enumerate(zip(idx, aligned)))
    terms = {"emd": w.alpha * emd,
             "huber": sum(translation_huber(tr, batch["trans"][:, t], w.huber_delta).mean()
                          for tr in transs)}
    if w.rot:
        rot_gt = batch["rot"][:, t].float()
        terms["rot"] = w.rot * sum(((r.float() - rot_gt) ** 2).sum(dim=(1, 2)).mean()
                                   for r in rots)
    return terms


def align_losses(net: TemporalCompletionNet, batch: dict, w: LossWeights
                 ) -> dict[str, torch.Tensor]:
    """Stage 0: :func:`alignment_terms` of one frame from the alignment alone (no encoder,
    decoder or refiner in the step)."""
    idx, rots, transs, aligned, _ = net.encoder.align(batch["partial"][:, 0])
    return alignment_terms(idx, rots, transs, aligned, batch, 0, w)


def frame_losses(out, batch: dict, t: int, w: LossWeights,
                 stage: int) -> dict[str, torch.Tensor]:
    """Per-frame loss terms (each a scalar) for frame ``t`` of a batch."""
    terms: dict[str, torch.Tensor] = {}
    gt = batch["gt"]
    if stage in (1, 3):
        enc = out.enc
        terms.update(alignment_terms(enc.idx, enc.rot, enc.trans, enc.aligned, batch, t, w))
        terms["cd_r"] = w.beta * chamfer_distance(out.coarse, gt).mean()
        terms["feat_reg"] = w.feat_reg * sum(orthogonality_penalty(m).mean()
                                             for m in out.enc.feat_transforms)
    if stage in (2, 3):
        terms["cd_f"] = w.beta * chamfer_distance(out.final, gt).mean()
        terms["lap"] = w.gamma * laplacian_loss(out.final, out.p_in.detach(), out.graph).mean()
    return terms


def _device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def use_bf16(precision: str, dev: torch.device) -> bool:
    """bf16 autocast: ``bf16`` forces it, ``auto`` uses it where bf16 matmuls are fast here
    (CUDA, or a CPU with AMX / AVX512-BF16; without them bf16 is far slower on the CPU)."""
    if precision == "fp32":
        return False
    if precision == "bf16" or dev.type == "cuda":
        return True
    from kittishape.research.bench import bf16_is_fast

    return bf16_is_fast()


def batch_for_step(ds: SimCarsDataset, step: int, batch_size: int, seed: int
                   ) -> dict[str, torch.Tensor]:
    """The batch of training step ``step``: epoch e = step // steps-per-epoch is a seeded
    permutation of the data (and the dataset's per-epoch draws of views and pose errors)."""
    per_epoch = max(len(ds) // batch_size, 1)
    epoch, k = divmod(step, per_epoch)
    order = np.random.default_rng([seed, epoch]).permutation(len(ds))
    ds.epoch = epoch
    items = [ds[int(i)] for i in order[k * batch_size:(k + 1) * batch_size]]
    return {key: torch.stack([it[key] for it in items]) for key in items[0]}


def train(cfg: TrainConfig, weights: LossWeights = LossWeights(), quiet: bool = False) -> Path:
    """Run (or resume) one stage; returns the path of the stage's weights file."""
    torch.set_grad_enabled(True)  # a caller (evaluate, a test) may have switched it off
    torch.manual_seed(cfg.seed)
    run = Path(cfg.run)
    run.mkdir(parents=True, exist_ok=True)
    dev = _device(cfg.device)
    ckpt_path = run / f"stage{cfg.stage}.ckpt"
    out_path = run / f"stage{cfg.stage}.safetensors"
    net = build_network(cfg, dev)
    if cfg.stage in (0, 2):  # 0: only the alignment T-Nets learn; 2: only the refiner
        learn = ALIGN_PREFIX if cfg.stage == 0 else "refiner."
        for name, p in net.named_parameters():
            p.requires_grad = name.startswith(learn)
    params = [p for p in net.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=cfg.lr)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: 0.5 * (1 + math.cos(math.pi * min(s / max(cfg.steps, 1), 1.0))) * 0.95
        + 0.05)
    step, elapsed = 0, 0.0
    if ckpt_path.is_file():
        ck = torch.load(ckpt_path, map_location=dev, weights_only=False)
        net.load_state_dict(ck["model"])
        opt.load_state_dict(ck["opt"])
        sched.load_state_dict(ck["sched"])
        step, elapsed = ck["step"], ck.get("elapsed", 0.0)
        if not quiet:
            print(f"resuming stage {cfg.stage} at step {step}", file=sys.stderr)
    n_frames = cfg.n_frames
    bf16 = use_bf16(cfg.precision, dev)
    ds = SimCarsDataset(Path(cfg.data), "train", n_frames=n_frames,
                        n_points=net.cfg.n_points, kind=cfg.kind, seed=cfg.seed,
                        error=cfg.error, box_slack=cfg.box_slack, paper_crop=cfg.paper_crop)
    log_path = run / "loss.csv"
    columns = ["stage", "step", "loss", *LOG_TERMS, "lr", "seconds"]
    if log_path.is_file():  # a resumed run keeps its log's columns (older logs lack "rot")
        with open(log_path, newline="") as f:
            columns = next(csv.reader(f), columns)
    log = open(log_path, "a", newline="")
    writer = csv.DictWriter(log, columns, extrasaction="ignore")
    if log_path.stat().st_size == 0:
        writer.writeheader()
    t_start = time.perf_counter() - elapsed
    last = min(cfg.steps, cfg.until) if cfg.until is not None else cfg.steps
    bar = progress.Steps(last, step, f"stage {cfg.stage}", quiet)
    while step < last:
        batch = batch_for_step(ds, step, cfg.batch_size, cfg.seed)
        batch = {k: v.to(dev) for k, v in batch.items()}
        with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=bf16):
            terms = (align_losses(net, batch, weights) if cfg.stage == 0
                     else _sequence_loss(net, batch, n_frames, weights, cfg.stage))
        loss = sum(terms.values())
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 10.0)
        opt.step()
        sched.step()
        step += 1
        bar.advance(loss=loss.detach())
        if step % cfg.log_every == 0 or step == last:
            el = time.perf_counter() - t_start
            terms = {k: float(v.detach()) for k, v in terms.items()}
            loss = float(loss.detach())
            writer.writerow({"stage": cfg.stage, "step": step, "loss": loss, **terms,
                             "lr": sched.get_last_lr()[0], "seconds": round(el, 1)})
            log.flush()
            if not quiet:
                progress.note(f"stage {cfg.stage} step {step}/{cfg.steps} loss {loss:.4f} "
                              + " ".join(f"{k} {v:.4f}" for k, v in terms.items())
                              + f" [{el:.0f} s]")
        if step % cfg.ckpt_every == 0 or step == last:
            _checkpoint(ckpt_path, net, opt, sched, step, time.perf_counter() - t_start)
            save_weights(net, out_path, _info(cfg, weights, step, time.perf_counter() - t_start,
                                              dev, bf16))
    log.close()
    return out_path


def _sequence_loss(net, batch, n_frames, w: LossWeights, stage: int) -> dict[str, torch.Tensor]:
    hidden, past = None, []
    totals: dict[str, torch.Tensor] = {}
    prev = None
    refine = stage >= 2
    for t in range(n_frames):
        past_t = torch.stack(past[-(net.cfg.window - 1):], 1) if past else None
        if past_t is not None and past_t.shape[1] < net.cfg.window - 1:
            pad = net.cfg.window - 1 - past_t.shape[1]
            past_t = torch.cat([past_t[:, :1].expand(-1, pad, -1, -1), past_t], 1)
        out = net(batch["partial"][:, t], hidden, past_t, refine=refine,
                  box=batch["box"][:, t])
        for k, v in frame_losses(out, batch, t, w, stage).items():
            totals[k] = totals.get(k, 0.0) + v / n_frames
        if stage == 3 and prev is not None:
            tc = chamfer_distance(out.final, prev).mean() * w.temporal / (n_frames - 1)
            totals["temporal"] = totals.get("temporal", 0.0) + tc
        prev = out.final
        hidden = out.hidden
        cur = gather_points(out.enc.aligned[0], out.enc.fps_order[:, : net.cfg.n_fe])
        past.append(cur.detach())
    return totals


def _checkpoint(path: Path, net, opt, sched, step: int, elapsed: float) -> None:
    import io

    from kittishape.formats.atomic import atomic_write_bytes

    buf = io.BytesIO()
    torch.save({"model": net.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict(),
                "step": step, "elapsed": elapsed}, buf)
    atomic_write_bytes(path, buf.getvalue())


def _info(cfg: TrainConfig, w: LossWeights, step: int, seconds: float, dev, bf16: bool
          ) -> dict:
    hw = torch.cuda.get_device_name(0) if dev.type == "cuda" else (
        f"CPU ({torch.get_num_threads()} threads)")
    return {"stage": cfg.stage, "steps": step, "train_config": asdict(cfg),
            "precision": "bf16 autocast" if bf16 else "fp32",
            "loss_weights": asdict(w), "seconds": round(seconds, 1), "hardware": hw,
            "date": time.strftime("%Y-%m-%d"), "torch": torch.__version__}


def stage_init(run_dir: Path, stage: int, init: Path | None) -> Path | None:
    """The weights a stage starts from: ``init``, else for stages 2 and 3 the previous stage's
    (UserError if it is not trained yet; stage 0 needs ``init``)."""
    if init is None and stage == 0:
        from kittishape.errors import UserError

        raise UserError("stage 0 fits the alignment T-Nets into trained weights: pass --init")
    if init is None and stage > 1:
        init = Path(run_dir) / f"stage{stage - 1}.safetensors"
        if not init.is_file():
            from kittishape.errors import UserError

            raise UserError(f"stage {stage} starts from {init}: train stage {stage - 1} first "
                            "or pass --init")
    return init
