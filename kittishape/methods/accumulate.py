"""``accumulate``: every observation so far fused in the object frame via the tracker's boxes.

The accumulation baseline of the paper (and of model-free tracking, Pang et al. 2021): each
frame's crop is kept in the metric object frame of its own tracker box, all of them are stacked,
and the stack is normalised by the current box and randomly sampled to the output size. Its error
is the tracker's pose error, which accumulates.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from kittishape.frames import NormalisedFrame, resample
from kittishape.methods.base import Completion, CompletionMethod


@dataclass
class _Memory:
    rng: np.random.Generator
    clouds: list[np.ndarray] = field(default_factory=list)  # metric object-frame crops
    n_total: int = 0
    frozen: bool = False  # offline second pass: the whole tracklet is in memory


class AccumulateMethod(CompletionMethod):
    """Fuse all past crops; keep at most ``max_points`` (oldest thinned first). ``offline``:
    every frame's output fuses the whole tracklet (a second pass over the stacked crops)."""

    name = "accumulate"

    def __init__(self, n_out: int = 2048, max_points: int = 65536, offline: bool = False
                 ) -> None:
        self.n_out = n_out
        self.max_points = max_points
        self.offline = offline

    @property
    def passes(self) -> int:
        return 2 if self.offline else 1

    def next_pass(self, states: list[_Memory]) -> None:
        for mem in states:
            mem.frozen = True

    def config(self) -> dict:
        return {"method": self.name, "n_out": self.n_out, "max_points": self.max_points,
                "offline": self.offline}

    def new_state(self, seed: int) -> _Memory:
        return _Memory(rng=np.random.default_rng(seed))

    def step(self, states: list[_Memory], frames: list[NormalisedFrame]) -> list[Completion]:
        out = []
        for mem, f in zip(states, frames):
            if not mem.frozen:
                mem.clouds.append(f.observed.astype(np.float64) * f.scale)
                mem.n_total += len(f.observed)
                while mem.n_total > self.max_points and len(mem.clouds) > 1:
                    mem.n_total -= len(mem.clouds.pop(0))
            fused = np.concatenate(mem.clouds) / f.scale
            out.append(Completion(points=resample(fused, self.n_out, mem.rng).astype(np.float32)))
        return out
