"""Completion methods behind one online interface, in ONE registry (:data:`METHODS`).

``make_method``, the CLI's ``--method`` choices and ``kittishape evaluate`` all read
:data:`METHODS`; a new method is one entry here.

- ``temporal``: the paper's network (alignment, completion, memory, refinement);
- ``template``: the medoid training car scaled per axis to the tracker box (a pasted car);
- ``accumulate``: every crop so far stacked by the tracker's boxes;
- ``accumulate-icp``: every crop registered to the stack by ICP before stacking (its
  registration is its alignment, so it refines the box too);
- ``raw``: the frame's own crop.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from kittishape.errors import UserError
from kittishape.methods.base import Completion, CompletionMethod


@dataclass(frozen=True)
class MethodOptions:
    """What a method may need to be built (each builder reads only its own fields)."""

    n_out: int = 2048  # output points
    weights: Path | None = None  # temporal: network weights (None: the shipped ones)
    precision: str = "fp32"  # temporal: fp32 / bf16
    device: str = "cpu"
    template: Path | None = None  # template: the template file (None: weights/template.npz)


def _temporal(o: MethodOptions) -> CompletionMethod:
    from kittishape.methods.temporal import TemporalMethod

    return TemporalMethod.from_weights(o.weights, precision=o.precision, device=o.device)


def _template(o: MethodOptions) -> CompletionMethod:
    from kittishape.methods.template import TemplateMethod

    return TemplateMethod.from_file(o.template, n_out=o.n_out)


def _accumulate(o: MethodOptions) -> CompletionMethod:
    from kittishape.methods.accumulate import AccumulateMethod

    return AccumulateMethod(n_out=o.n_out)


def _accumulate_icp(o: MethodOptions) -> CompletionMethod:
    from kittishape.methods.accumulate_icp import AccumulateICPMethod

    return AccumulateICPMethod(n_out=o.n_out)


def _raw(o: MethodOptions) -> CompletionMethod:
    from kittishape.methods.raw import RawMethod

    return RawMethod()


# name → builder; the order is the order of rows in evaluation tables
METHODS: dict[str, Callable[[MethodOptions], CompletionMethod]] = {
    "temporal": _temporal,
    "template": _template,
    "accumulate": _accumulate,
    "accumulate-icp": _accumulate_icp,
    "raw": _raw,
}


# evaluate's method suffixes (NAME:VARIANT): offline = two passes, scored on the second, as
# `complete --offline`; align2 = the network's T-Nets applied twice; noicp = the network's
# alignment as it is, without the pose refinement (kittishape.methods.registration) complete applies
VARIANTS = ("offline", "align2", "noicp")


def make_method(name: str, n_out: int = 2048, weights: Path | None = None,
                precision: str = "fp32", device: str = "cpu", template: Path | None = None
                ) -> CompletionMethod:
    """Build a method by its :data:`METHODS` name (``temporal`` loads network weights,
    ``template`` the template file)."""
    build = METHODS.get(name)
    if build is None:
        raise UserError(f"unknown method '{name}' (choose from {', '.join(sorted(METHODS))})")
    return build(MethodOptions(n_out=n_out, weights=weights, precision=precision, device=device,
                               template=template))


__all__ = ["METHODS", "VARIANTS", "Completion", "CompletionMethod", "MethodOptions", "make_method"]
