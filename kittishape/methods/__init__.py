"""Completion methods behind one online interface, in ONE registry (:data:`METHODS`).

``make_method``, the CLI's ``--method`` choices and ``kittishape evaluate`` all read
:data:`METHODS`; a new method is one file here and one line there (docs/design.md, *Adding a
method*). Entries name the class (``module:Class``) and are imported on first use, so a run of
``raw`` imports no torch.

- ``temporal``: the paper's network (alignment, completion, memory, refinement);
- ``template``: the medoid training car scaled per axis to the tracker box (a pasted car);
- ``accumulate``: every crop so far stacked by the tracker's boxes;
- ``accumulate-icp``: every crop registered to the stack by ICP before stacking (its
  registration is its alignment, so it refines the box too);
- ``raw``: the frame's own crop.
"""

from __future__ import annotations

import importlib
from dataclasses import replace
from pathlib import Path
from typing import Any

from kittishape.errors import UserError
from kittishape.methods.base import Capabilities, Completion, CompletionMethod, MethodOptions

# name → "module:Class"; the order is the order of rows in evaluation tables
METHODS: dict[str, str] = {
    "temporal": "kittishape.methods.temporal:TemporalMethod",
    "template": "kittishape.methods.template:TemplateMethod",
    "accumulate": "kittishape.methods.accumulate:AccumulateMethod",
    "accumulate-icp": "kittishape.methods.accumulate_icp:AccumulateICPMethod",
    "raw": "kittishape.methods.raw:RawMethod",
}

# evaluate's method suffixes (NAME:VARIANT), each needing a capability: offline = two passes,
# scored on the second, as `complete --offline`; align2 = the alignment applied twice (realign);
# noicp = the alignment as it is, without the pose refinement (pose_refine) complete applies;
# nogate = the refined pose as it is, without the pose gate (complete --no-pose-gate)
VARIANTS = ("offline", "align2", "noicp", "nogate")
_VARIANT_NEEDS = {"offline": "offline", "align2": "realign", "noicp": "pose_refine",
                  "nogate": "pose_refine"}


def register(name: str, target: str | type[CompletionMethod]) -> None:
    """Add a method to :data:`METHODS` from outside the package (a class, or ``module:Class``);
    a method of kittishape's own is a line in :data:`METHODS` instead."""
    if isinstance(target, type):
        target = f"{target.__module__}:{target.__qualname__}"
    METHODS[name] = target


def method_class(name: str) -> type[CompletionMethod]:
    """The class registered as ``name`` (imported on first use)."""
    target = METHODS.get(name)
    if target is None:
        raise UserError(f"unknown method '{name}' (choose from {', '.join(sorted(METHODS))})")
    module, _, cls = target.partition(":")
    return getattr(importlib.import_module(module), cls)


def capabilities(name: str) -> Capabilities:
    """What the method registered as ``name`` can do (its class's declaration)."""
    return method_class(name).capabilities


def with_capability(flag: str) -> list[str]:
    """The registered names whose capabilities have ``flag`` set, in registry order."""
    return [n for n in METHODS if getattr(capabilities(n), flag)]


def make_method(name: str, n_out: int = 2048, weights: Path | None = None,
                precision: str = "fp32", device: str = "cpu", template: Path | None = None,
                **options: Any) -> CompletionMethod:
    """Build a method by its :data:`METHODS` name (a network loads its weights, ``template``
    the template file); ``options``: the other :class:`MethodOptions` fields."""
    return method_class(name).build(MethodOptions(n_out=n_out, weights=weights,
                                                  precision=precision, device=device,
                                                  template=template, **options))


def variant_options(spec: str, options: MethodOptions) -> tuple[str, MethodOptions]:
    """``NAME[:VARIANT...]`` (:data:`VARIANTS`) → the name and the options that build that
    variant; a variant the method's capabilities lack is a :class:`UserError`."""
    name, *variants = spec.split(":")
    caps = capabilities(name)
    for v in variants:
        if v not in _VARIANT_NEEDS or not getattr(caps, _VARIANT_NEEDS[v]):
            raise UserError(f"method '{name}' has no variant '{v}'")
    if "offline" in variants:
        options = replace(options, offline=True)
    if "noicp" in variants:
        options = replace(options, pose_refine=False)
    if "nogate" in variants:
        options = replace(options, pose_gate=False)
    if "align2" in variants:
        options = replace(options, align_iters=2)
    return name, options


__all__ = ["METHODS", "VARIANTS", "Capabilities", "Completion", "CompletionMethod",
           "MethodOptions", "capabilities", "make_method", "method_class", "register",
           "variant_options", "with_capability"]
