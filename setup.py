"""Builds the native kernels; all other metadata is in pyproject.toml.

The kernels are optional: without a C compiler the install still succeeds and the ops fall back
(``kittishape.ops.fps`` to its NumPy loop, ``kittishape.ops.knn`` to scipy's cKDTree,
``kittishape.model.fused`` to plain torch): same indices, outputs within rounding, slower.
"""

import sys

from setuptools import Extension, setup

# no -ffast-math and no contraction into FMA: the kernels must round as their references do
flags = ["/O2", "/fp:precise"] if sys.platform == "win32" else ["-O3", "-ffp-contract=off"]
link = [] if sys.platform == "win32" else ["-pthread"]


setup(ext_modules=[
    Extension("kittishape.ops._fps_native", ["kittishape/ops/_fps_native.c"],
              extra_compile_args=flags + link, extra_link_args=link, optional=True),
    Extension("kittishape._nn_native", ["kittishape/_nn_native.c"],
              extra_compile_args=flags + link, extra_link_args=link, optional=True),
    # `omp simd` reductions only (no OpenMP runtime)
    Extension("kittishape.ops._fused_native", ["kittishape/ops/_fused_native.c"],
              extra_compile_args=flags + link + ([] if sys.platform == "win32"
                                                 else ["-fopenmp-simd"]),
              extra_link_args=link, optional=True),
])
