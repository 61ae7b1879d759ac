"""Completion methods behind one online interface: ``temporal`` (the paper's network),
``accumulate`` and ``raw``."""

from __future__ import annotations

from pathlib import Path

from kittishape.errors import UserError
from kittishape.methods.accumulate import AccumulateMethod
from kittishape.methods.base import Completion, CompletionMethod
from kittishape.methods.raw import RawMethod

METHODS = ("temporal", "accumulate", "raw")


def make_method(name: str, n_out: int = 2048, weights: Path | None = None,
                precision: str = "fp32", device: str = "cpu") -> CompletionMethod:
    """Build a method by name (``temporal`` loads the network weights)."""
    if name == "raw":
        return RawMethod()
    if name == "accumulate":
        return AccumulateMethod(n_out=n_out)
    if name == "temporal":
        from kittishape.methods.temporal import TemporalMethod

        return TemporalMethod.from_weights(weights, precision=precision, device=device)
    raise UserError(f"unknown method '{name}' (choose from {', '.join(METHODS)})")


__all__ = ["METHODS", "Completion", "CompletionMethod", "make_method"]
