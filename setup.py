"""The packages and the native kernels (kittishape/native/); all other metadata is in
pyproject.toml.

``cli/`` stays at the top of the repository (the commands, one module per group) and installs
as ``kittishape.cli``, never as a top-level package named ``cli``.

The kernels are optional: without a C compiler the install still succeeds and
:mod:`kittishape.native` says once that each consumer takes its fallback (NumPy, scipy's cKDTree,
plain torch): same indices, outputs within rounding, slower. The C needs POSIX threads.
"""

from setuptools import Extension, find_packages, setup

# no -ffast-math and no contraction into FMA: the kernels must round as their references do
FLAGS = ["-O3", "-ffp-contract=off", "-pthread"]
NATIVE = "kittishape/native"


def kernel(name: str, sources: list[str], extra: tuple[str, ...] = ()) -> Extension:
    return Extension(f"kittishape.native.{name}", [f"{NATIVE}/{s}" for s in sources],
                     depends=[f"{NATIVE}/threads.h"], extra_compile_args=FLAGS + list(extra),
                     extra_link_args=["-pthread"], optional=True)


setup(packages=[*find_packages(include=["kittishape", "kittishape.*"]), "kittishape.cli"],
      package_dir={"kittishape.cli": "cli"},
      ext_modules=[
    kernel("_nn", ["nn.c"]),
    kernel("_fps", ["fps.c"]),
    kernel("_fused", ["fused.c"], ("-fopenmp-simd",)),  # `omp simd` reductions, no runtime
])
