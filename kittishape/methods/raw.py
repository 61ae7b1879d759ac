"""``raw``: the frame's own normalised points, no completion (the floor every method must beat)."""

from __future__ import annotations

from typing import Any

from kittishape.methods.base import Capabilities, Completion, CompletionMethod
from kittishape.tracking.frames import NormalisedFrame


class RawMethod(CompletionMethod):
    """Returns each frame's resampled crop unchanged."""

    name = "raw"
    capabilities = Capabilities(completes=False)

    def new_state(self, seed: int) -> None:
        return None

    def step(self, states: list[Any], frames: list[NormalisedFrame]) -> list[Completion]:
        return [Completion(points=f.points.copy()) for f in frames]
