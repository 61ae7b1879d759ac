"""The C kernels, in one place: the one loader of every extension ``setup.py`` builds.

- :data:`nn_kernel` (``nn_*.c``): exact k-nearest neighbours on a grid, nearest-neighbour keys
  and Chamfer distances on a tree of boxes, point-to-point ICP, and the crops' candidate search
  in xy (consumers: :mod:`kittishape.neighbours`, :mod:`kittishape.ops`,
  :mod:`kittishape.methods.registration`, :mod:`kittishape.tracking.frames`);
- :data:`fps_kernel` (``fps.c``): furthest point sampling (:mod:`kittishape.ops.fps`);
- :data:`fused_kernel` (``fused.c``): the network's fused layer-norm layers
  (:mod:`kittishape.ops.fused`).

All share one thread fan-out (``threads.h``). The kernels are optional: without a C compiler
the install still succeeds, each name here is ``None``, one :class:`NativeMissingWarning` says
so, and every consumer takes its fallback (NumPy / scipy's cKDTree / plain torch): the same
indices and outputs within rounding, slower. A build that lacks one of an extension's
functions (left over from an older checkout) counts as missing.
"""

from __future__ import annotations

import importlib
import warnings
from types import ModuleType

# what each extension must offer (an older build may lack a newer function)
FUNCTIONS = {
    "_nn": ("knn", "nn_sq", "chamfer", "cloud", "cloud_nn_sq", "icp", "near_xy"),
    "_fps": ("fps",),
    "_fused": ("ln_relu", "ball_linear_ln_relu"),
}


class NativeMissingWarning(RuntimeWarning):
    """The C kernels are not built (or are stale): kittishape runs on its fallbacks."""


def _load(name: str, missing: list[str]) -> ModuleType | None:
    try:
        mod = importlib.import_module(f"kittishape.native.{name}")
    except ImportError:
        missing.append(f"{name} (not built)")
        return None
    absent = [f for f in FUNCTIONS[name] if not hasattr(mod, f)]
    if absent:
        missing.append(f"{name} (stale build: no {', '.join(absent)})")
        return None
    return mod


_missing: list[str] = []
nn_kernel = _load("_nn", _missing)
fps_kernel = _load("_fps", _missing)
fused_kernel = _load("_fused", _missing)
MISSING: tuple[str, ...] = tuple(_missing)  # what did not load, and why

if MISSING:
    warnings.warn(
        f"kittishape: native kernels unavailable: {', '.join(MISSING)}; using the NumPy / "
        "cKDTree / torch fallbacks (same results, slower). Rebuild with a C compiler: "
        "pip install -e .", NativeMissingWarning, stacklevel=2)

__all__ = ["FUNCTIONS", "MISSING", "NativeMissingWarning", "fps_kernel", "fused_kernel",
           "nn_kernel"]
