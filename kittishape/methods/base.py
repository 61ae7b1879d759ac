"""The online completion interface every method implements.

A method sees a tracklet's frames one at a time, in order, and returns a completed shape for each
frame on its arrival. Per-tracklet memory lives in a state object owned by the caller, so frames
of many tracklets can be completed in one batched call.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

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
        network_pose: the (R, t) the method itself found, where a gate then chose another
            (``temporal``: the registration's, before :mod:`kittishape.methods.pose_gate`);
            None: the alignment is the method's own.
        decision: how the alignment was chosen (the gate's ``tracker`` / ``centre`` /
            ``fused`` / ``heading`` / ``network``, or ``smoothed`` offline); empty for methods
            without a gate.
    """

    points: np.ndarray
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3))
    network_pose: tuple[np.ndarray, np.ndarray] | None = None
    decision: str = ""

    def to_tracker_frame(self) -> np.ndarray:
        """(M, 3) the output in the tracker box's normalised frame: R⁻¹ (points − t)."""
        return undo_alignment(self.points, self.rotation, self.translation)


@dataclass(frozen=True)
class Capabilities:
    """What a method can do, declared by its class: everything the run (``kittishape.run``),
    the CLI and the research tools branch on, so that none of them tests a method's name or
    attributes.

    Attributes:
        network: runs network weights: the run resolves the weights file and keeps its SHA-256
            in the results folder's identity, and the precision and the batch size count there
            too (batches run at a fixed row count: :attr:`MethodOptions.batch_size`).
        pose_refine: has the pose refinement switch (``--pose-refine/--no-pose-refine``; it
            counts in the identity), and with it the pose gate's (``--pose-gate``).
        offline: has an offline mode (``--offline``: :attr:`CompletionMethod.passes` > 1).
        realign: its alignment can be applied again to its own output (evaluate's ``:align2``).
        io_threads: the stream reads, crops and writes on helper threads beside it: worth it
            where a step spends long stretches outside the GIL (torch, the native
            registration); beside a Python-bound step those threads only contend for the GIL,
            so the method's own thread does that work between steps (the figures still run
            beside it).
        concurrent_steps: ``step`` may run on several threads at once for disjoint tracklets
            (the stream runs a frame's batches side by side, one torch thread each); its
            outputs do not depend on the torch thread count.
        completes: its output is a whole shape in the canonical frame, not the crop itself
            (``kittishape fuse`` fuses such outputs; ``raw``'s are the crops).
    """

    network: bool = False
    pose_refine: bool = False
    offline: bool = False
    realign: bool = False
    io_threads: bool = False
    concurrent_steps: bool = False
    completes: bool = True


@dataclass(frozen=True)
class MethodOptions:
    """What a method may need to be built (each method reads only its own fields)."""

    n_out: int = 2048  # output points
    weights: Path | None = None  # network: the weights file (None: the shipped ones)
    precision: str = "fp32"  # network: fp32 / bf16
    device: str = "cpu"
    template: Path | None = None  # template: the template file (None: weights/template.npz)
    batch_size: int | None = None  # network: every batch padded to this many rows (bit-exact)
    pose_refine: bool = True  # with Capabilities.pose_refine
    pose_gate: bool = True  # with Capabilities.pose_refine: the refined box gated (pose_gate)
    offline: bool = False  # with Capabilities.offline
    align_iters: int = 1  # with Capabilities.realign: the alignment applied this many times


class CompletionMethod(ABC):
    """Base class: ``new_state`` per tracklet, ``step`` per batch of frames.

    Offline methods see every tracklet more than once: the caller streams all frames ``passes``
    times, calls :meth:`next_pass` between passes, and keeps only the last pass's outputs, so
    every frame's output can draw on the whole tracklet.

    A method is built by :meth:`build` from :class:`MethodOptions` and declares what it can do
    in :attr:`capabilities`; adding one is a file in ``kittishape/methods/`` and a line in
    :data:`kittishape.methods.METHODS` (docs/design.md, *Adding a method*).
    """

    name: str = "base"
    capabilities: ClassVar[Capabilities] = Capabilities()
    passes: int = 1
    input_points: int | None = None  # the input size the method needs (None: any)

    @classmethod
    def build(cls, options: MethodOptions) -> CompletionMethod:
        """The method for ``options`` (a method with settings overrides this)."""
        return cls()

    @classmethod
    def default_weights(cls) -> Path | None:
        """The weights file a network runs without ``--weights`` (None: no network)."""
        return None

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
