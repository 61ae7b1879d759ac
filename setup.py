"""Builds the furthest-point-sampling kernel; all other metadata is in pyproject.toml.

The kernel is optional: without a C compiler the install still succeeds and
``kittishape.ops.fps`` falls back to its NumPy loop (same indices, slower).
"""

import sys

from setuptools import Extension, setup

# no -ffast-math and no contraction into FMA: the kernel must round exactly as NumPy does
flags = ["/O2", "/fp:precise"] if sys.platform == "win32" else ["-O3", "-ffp-contract=off"]

setup(ext_modules=[Extension("kittishape.ops._fps_native", ["kittishape/ops/_fps_native.c"],
                             extra_compile_args=flags, optional=True)])
