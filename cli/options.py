"""Option types shared by the commands: numbers that must be finite, and the bounds that follow
from the machine (:mod:`kittishape.run.limits`)."""

from __future__ import annotations

import math

import click


class Finite(click.FloatRange):
    """A float in ``[min, max]`` that is a finite number: ``nan`` and ``inf`` parse as floats
    and ``nan`` passes every bound (it compares false), so they are refused here."""

    name = "float"

    def convert(self, value, param, ctx):
        rv = super().convert(value, param, ctx)
        if not math.isfinite(rv):
            self.fail(f"{value} is not a finite number", param, ctx)
        return rv
