"""The compiled extensions; everything else about the package is in pyproject.toml.

Each extension is optional: where no C compiler is found the install goes on without it, and the
runtime falls back to numpy (``scan.runtime.preprocess.compiled_available``,
``scan.runtime.cleanup.compiled_available``). They use the CPython buffer protocol, so no numpy
headers are needed to build them.
"""

from setuptools import Extension, setup

# -ffp-contract=off: no fused multiply-add, so float results round as numpy's (bit for bit);
# -fno-trapping-math lets floor run as SIMD lanes (it changes which FP flags are raised, not a value).
# No -march: the same build must run on every x86-64 CPU (AVX2 or AVX-512 alike).
COMPILE_ARGS = ["-O3", "-ffp-contract=off", "-fno-trapping-math"]

setup(ext_modules=[
    Extension("scan.runtime._preprocess_c", sources=["runtime/_preprocess_c.c", "runtime/preprocess_grid.c"],
              depends=["runtime/preprocess_c.h"], optional=True,
              extra_compile_args=COMPILE_ARGS),
    Extension("scan.runtime._postprocess_c", optional=True, extra_compile_args=COMPILE_ARGS,
              sources=["runtime/_postprocess_c.c", "runtime/postprocess_ground.c", "runtime/postprocess_cells.c",
                       "runtime/postprocess_instances.c"],
              depends=["runtime/postprocess_c.h"]),
])
