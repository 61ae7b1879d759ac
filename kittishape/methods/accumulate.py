"""``accumulate``: every observation so far fused in the object frame via the tracker's boxes.

The accumulation baseline of the paper (and of model-free tracking, Pang et al. 2021): each
frame's crop is kept in the metric object frame of its own tracker box, all of them are stacked,
and the stack is normalised by the current box and randomly sampled to the output size. Its error
is the tracker's pose error, which accumulates.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from kittishape.methods.base import Capabilities, Completion, CompletionMethod, MethodOptions
from kittishape.tracking.frames import NormalisedFrame, resample


@dataclass
class _Memory:
    """The stack: metric object-frame crops appended to one buffer, oldest first.

    ``buf[start:end]`` is the live stack (a view, never concatenated per frame); ``sizes`` the
    live crops' point counts, oldest first, so the oldest can be dropped by moving ``start``.
    """

    rng: np.random.Generator
    buf: np.ndarray = field(default_factory=lambda: np.empty((0, 3)))
    start: int = 0
    end: int = 0
    sizes: deque = field(default_factory=deque)
    frozen: bool = False  # offline second pass: the whole tracklet is in memory

    @property
    def n_total(self) -> int:
        return self.end - self.start

    @property
    def stack(self) -> np.ndarray:
        return self.buf[self.start:self.end]

    def append(self, pts: np.ndarray) -> None:
        k = len(pts)
        if self.end + k > len(self.buf):  # compact to the front, growing where needed
            live = self.n_total
            cap = max(len(self.buf), 2 * (live + k), 1024)
            new = np.empty((cap, 3))
            new[:live] = self.stack
            self.buf, self.start, self.end = new, 0, live
        self.buf[self.end:self.end + k] = pts
        self.end += k
        self.sizes.append(k)

    def drop_oldest(self) -> None:
        self.start += self.sizes.popleft()


class AccumulateMethod(CompletionMethod):
    """Fuse all past crops; keep at most ``max_points`` (oldest thinned first). ``offline``:
    every frame's output fuses the whole tracklet (a second pass over the stacked crops)."""

    name = "accumulate"
    capabilities = Capabilities(offline=True)

    def __init__(self, n_out: int = 2048, max_points: int = 65536, offline: bool = False
                 ) -> None:
        self.n_out = n_out
        self.max_points = max_points
        self.offline = offline

    @classmethod
    def build(cls, o: MethodOptions) -> AccumulateMethod:
        return cls(n_out=o.n_out, offline=o.offline)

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
                mem.append(f.observed.astype(np.float64) * f.scale)
                while mem.n_total > self.max_points and len(mem.sizes) > 1:
                    mem.drop_oldest()
            # sample the metric stack, then scale the samples: the same numbers as scaling
            # the whole stack first, without a copy of it per frame
            pts = resample(mem.stack, self.n_out, mem.rng) / f.scale
            out.append(Completion(points=pts.astype(np.float32)))
        return out
