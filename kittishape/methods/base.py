"""The online completion interface every method implements.

A method sees a tracklet's frames one at a time, in order, and returns a completed shape for each
frame on its arrival. Per-tracklet memory lives in a state object owned by the caller, so frames
of many tracklets can be completed in one batched call.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from kittishape.geometry.boxes import undo_alignment
from kittishape.tracking.frames import NormalisedFrame


@dataclass
class Completion:
    """A completed shape and the alignment the method applied.

    Attributes:
        points: (M, 3) float32 in the canonical normalised object frame (disturbance undone).
        rotation: (3, 3) R and translation (3,) t with ``canonical = R · input + t``; identity
            for methods that do not align.
    """

    points: np.ndarray
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def to_tracker_frame(self) -> np.ndarray:
        """(M, 3) the output in the tracker box's normalised frame: R⁻¹ (points − t)."""
        return undo_alignment(self.points, self.rotation, self.translation)


class CompletionMethod(ABC):
    """Base class: ``new_state`` per tracklet, ``step`` per batch of frames.

    Offline methods see every tracklet more than once: the caller streams all frames ``passes``
    times, calls :meth:`next_pass` between passes, and keeps only the last pass's outputs, so
    every frame's output can draw on the whole tracklet.
    """

    name: str = "base"
    passes: int = 1
    # whether the streaming pipeline reads, crops and writes on helper threads beside the
    # method: worth it where a step spends long stretches outside the GIL (torch, the native
    # registration); beside a Python-bound step those threads only contend for the GIL, so
    # the method's own thread does that work between steps (the figures still run beside it)
    io_threads: bool = False

    def next_pass(self, states: list[Any]) -> None:  # noqa: B027  (online methods: nothing)
        """Prepare the tracklets' states (each seen to its end) for another pass."""

    def config(self) -> dict[str, Any]:
        """Settings written beside the results (must identify the method's behaviour)."""
        return {"method": self.name}

    @abstractmethod
    def new_state(self, seed: int) -> Any:
        """Fresh memory for a tracklet; ``seed`` makes its random choices reproducible."""

    @abstractmethod
    def step(self, states: list[Any], frames: list[NormalisedFrame]) -> list[Completion]:
        """Complete one frame of each of ``len(frames)`` tracklets, updating their states.

        Args:
            states: one state per frame (each from :meth:`new_state`), updated in place.
            frames: the next frame of each tracklet (``frame.points`` is (N, 3)).
        """
