"""kittishape: dense, temporally consistent car shapes from sparse, badly aligned lidar tracks.

The public API, stable across the package's layout (each name is imported on first use, so
``import kittishape`` stays cheap):

Running a sequence
    :class:`PipelineConfig`, :class:`CropConfig`, :func:`run_sequence` → :class:`RunSummary`;
    :func:`embedded_root` (the simulated sequences generated on first use).
The online completer, one call per frame (a tracker or SLAM loop)
    :class:`KittiTrackingSequence`, :func:`build_tracklets`, :func:`normalise_frame` →
    :class:`NormalisedFrame`; :func:`make_method` or :class:`TemporalMethod`, whose
    ``new_state()`` is a track's state (:class:`TrackState` for the network) and whose
    ``step(states, frames)`` gives one :class:`Completion` per frame;
    :data:`AB3DMOT_CAR_THRESHOLD`.
Reading a run's results
    :func:`read_results` → :class:`RunResults` (frames, consistency, fidelity tables).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

_API = {
    "PipelineConfig": "kittishape.run.config",
    "AB3DMOT_CAR_THRESHOLD": "kittishape.run.config",
    "CropConfig": "kittishape.tracking.frames",
    "NormalisedFrame": "kittishape.tracking.frames",
    "normalise_frame": "kittishape.tracking.frames",
    "build_tracklets": "kittishape.tracking.tracklets",
    "KittiTrackingSequence": "kittishape.datasets.kitti_tracking",
    "run_sequence": "kittishape.run.sequence",
    "RunSummary": "kittishape.run.results",
    "read_results": "kittishape.run.tables",
    "RunResults": "kittishape.run.tables",
    "make_method": "kittishape.methods",
    "Completion": "kittishape.methods",
    "TemporalMethod": "kittishape.methods.temporal",
    "TrackState": "kittishape.model.network",
    "embedded_root": "kittishape.sim.embedded",
}

__all__ = [
    "AB3DMOT_CAR_THRESHOLD",
    "Completion",
    "CropConfig",
    "KittiTrackingSequence",
    "NormalisedFrame",
    "PipelineConfig",
    "RunResults",
    "RunSummary",
    "TemporalMethod",
    "TrackState",
    "build_tracklets",
    "embedded_root",
    "make_method",
    "normalise_frame",
    "read_results",
    "run_sequence",
]

if TYPE_CHECKING:
    from kittishape.datasets.kitti_tracking import KittiTrackingSequence
    from kittishape.methods import Completion, make_method
    from kittishape.methods.temporal import TemporalMethod
    from kittishape.model.network import TrackState
    from kittishape.run.config import AB3DMOT_CAR_THRESHOLD, PipelineConfig
    from kittishape.run.results import RunSummary
    from kittishape.run.sequence import run_sequence
    from kittishape.run.tables import RunResults, read_results
    from kittishape.sim.embedded import embedded_root
    from kittishape.tracking.frames import CropConfig, NormalisedFrame, normalise_frame
    from kittishape.tracking.tracklets import build_tracklets


def __getattr__(name: str) -> Any:
    module = _API.get(name)
    if module is None:
        raise AttributeError(f"module 'kittishape' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # once imported, a plain attribute
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *_API])
