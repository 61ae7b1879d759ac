"""The temporal completion network (Shi et al.): stage 1 (alignment + completion, GRU) and
stage 2 (refinement over a sliding window), with per-tracklet state kept outside the module."""

from __future__ import annotations

from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, field

import torch
from torch import nn

from kittishape.model.config import ModelConfig
from kittishape.model.decoder import CoarseDecoder
from kittishape.model.encoder import EncoderOutput, MultiResolutionEncoder
from kittishape.model.refine import Refiner
from kittishape.model.temporal import ShapeGRU
from kittishape.ops.fps import gather_points

FAR = 10.0  # normalised units: beyond any ball query of the unit-ball clouds

# l, w, h / diagonal of KITTI's mean car (3.90 × 1.62 × 1.51 m): benchmarks and examples
TYPICAL_BOX = (0.870, 0.362, 0.337)


# batches of up to this many rows run on one torch thread: there the pool's wake-ups cost
# more than a second core gives (docs/history.md, speed part 6)
SMALL_BATCH = 2


@contextmanager
def _one_thread():
    """This thread on one torch thread for the block (the outputs do not depend on it), then
    back to its own count."""
    old = torch.get_num_threads()
    if old == 1:
        yield
        return
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(old)


def typical_box(batch: int) -> torch.Tensor:
    """(batch, 3) the mean KITTI car's normalised box, for inputs that come without a box."""
    return torch.tensor([TYPICAL_BOX]).expand(batch, 3).clone()


@dataclass
class TrackState:
    """One tracklet's memory: the GRU hidden state (layers, C) and the window of past aligned
    clouds (each (n_fe, 3), FPS subset of P_align⁰), most recent last; ``replay`` (offline
    mode) a fixed hidden state each step starts from."""

    hidden: torch.Tensor | None = None
    window: list[torch.Tensor] = field(default_factory=list)
    replay: torch.Tensor | None = None  # offline second pass: the memory every frame starts from


@dataclass
class NetOutput:
    enc: EncoderOutput
    coarse: torch.Tensor  # P_r (B, n_coarse, 3)
    p_in: torch.Tensor  # (B, n_out, 3)
    final: torch.Tensor  # P_f (B, n_out, 3), or P_in-sized P_r subset without refinement
    graph: torch.Tensor | None  # (B, n_out, k)
    hidden: torch.Tensor  # (layers, B, C)

    @property
    def rotation(self) -> torch.Tensor:
        """R⁰ (B, 3, 3): canonical = R · input + T."""
        return self.enc.rot[0]

    @property
    def translation(self) -> torch.Tensor:
        return self.enc.trans[0]


class TemporalCompletionNet(nn.Module):
    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.encoder = MultiResolutionEncoder(cfg)
        self.gru = ShapeGRU(cfg.code_dim, cfg.gru_layers)
        self.decoder = CoarseDecoder(cfg.code_dim, cfg.dec_widths, cfg.n_coarse)
        self.refiner = Refiner(cfg)

    def forward(self, partial: torch.Tensor, hidden: torch.Tensor | None = None,
                past: torch.Tensor | None = None, past_valid: torch.Tensor | None = None,
                refine: bool = True, temporal: bool = True,
                box: torch.Tensor | None = None) -> NetOutput:
        """One online step for a batch of tracklets.

        Args:
            partial: (B, N, 3) this frame's disturbed input (tracker-normalised frame).
            hidden: (layers, B, C) GRU memory, None at a tracklet's first frame.
            past: (B, W-1, n_fe, 3) the window's past aligned clouds (FPS subsets of P_align⁰),
                None: none yet.
            past_valid: (B, W-1) bool; invalid slots (a young tracklet) take this frame.
            refine: run stage 2. temporal: False ignores memory and window (the ablation).
            box: (B, 3) the tracker box's l, w, h / diagonal (networks with ``box_input``).
        """
        enc = self.encoder(partial, box)
        code, h = self.gru(enc.code, hidden if temporal else None)
        coarse = self.decoder(code.to(partial.dtype)).float()
        # FPS of P_align⁰ = FPS of the input (rigid), so its FPS order serves: control points
        # are its first n_control, FE's distinct points its first n_fe
        current = gather_points(enc.aligned[0], enc.fps_order[:, : self.cfg.n_fe])
        ctrl = gather_points(enc.aligned[0], enc.fps_order[:, : self.cfg.n_control])
        p_in = torch.cat([ctrl, coarse], dim=1)
        if not refine:
            return NetOutput(enc, coarse, p_in, p_in, None, h)
        is_ctrl = torch.zeros(p_in.shape[1], dtype=torch.bool, device=p_in.device)
        is_ctrl[: self.cfg.n_control] = True
        if past is None or not temporal:
            window = current
        else:
            if past_valid is not None:
                # a tracklet with no past: one slot holds this frame, the others the same points
                # moved far out of every ball, so FE sees exactly FE(p, current), as it does when
                # the whole batch is young (no duplicates crowding the k nearest)
                cur = current[:, None].float()
                fill = torch.cat([cur, (cur + FAR).expand(-1, past.shape[1] - 1, -1, -1)], 1)
                past = torch.where(past_valid[:, :, None, None], past.float(), fill)
            window = past.reshape(past.shape[0], -1, 3)
        final, graph = self.refiner(p_in.to(partial.dtype), is_ctrl, current.to(partial.dtype),
                                    window.to(partial.dtype))
        return NetOutput(enc, coarse, p_in, final, graph, h)

    @torch.no_grad()
    def step(self, states: list[TrackState], partial: torch.Tensor, refine: bool = True,
             temporal: bool = True, box: torch.Tensor | None = None) -> NetOutput:
        """Batched online step over tracklets, updating each ``states[b]`` in place.

        Args:
            partial: (B, N, 3), frame b belongs to the tracklet of ``states[b]``.
            box: (B, 3) the tracker boxes' l, w, h / diagonal (networks with ``box_input``).
        """
        dev = partial.device
        b, n = partial.shape[0], self.cfg.n_fe
        w = self.cfg.window - 1
        hidden = past = valid = None
        # one code path whatever the batch-mates' ages (zeros for a fresh memory, invalid window
        # slots), so a tracklet's output never depends on which tracklets share its batch
        if temporal:
            zeros = torch.zeros(self.cfg.gru_layers, self.cfg.code_dim)
            hidden = torch.stack([s.hidden if s.hidden is not None else zeros for s in states],
                                 dim=1).to(dev)
        if temporal and w > 0:
            past = torch.zeros(b, w, n, 3, device=dev)
            valid = torch.zeros(b, w, dtype=torch.bool, device=dev)
            for i, s in enumerate(states):
                win = s.window[-w:]
                for j, c in enumerate(win):  # most recent last; pad the oldest slots
                    past[i, w - len(win) + j] = c.to(dev)
                    valid[i, w - len(win) + j] = True
                for j in range(w - len(win)):
                    if win:
                        past[i, j] = win[0].to(dev)
                        valid[i, j] = True
        with _one_thread() if b <= SMALL_BATCH else nullcontext():
            out = self.forward(partial, hidden, past, valid, refine=refine, temporal=temporal,
                               box=box)
        for i, s in enumerate(states):
            if temporal:
                s.hidden = out.hidden[:, i].detach().float().cpu()
                cur = gather_points(out.enc.aligned[0][i:i + 1],
                                    out.enc.fps_order[i:i + 1, : self.cfg.n_fe])[0]
                s.window = [*s.window, cur.detach().float().cpu()][-max(w, 1):]
        return out

    def parameter_count(self) -> dict[str, int]:
        parts = {"encoder (T-Nets + encoders)": self.encoder, "gru": self.gru,
                 "decoder": self.decoder, "refiner": self.refiner}
        out = {k: sum(p.numel() for p in m.parameters()) for k, m in parts.items()}
        out["total"] = sum(out.values())
        return out
