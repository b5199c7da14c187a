"""Compiled extensions of the runtime, all optional: a failed build leaves the numpy code in charge.

The package's metadata is in pyproject.toml; this file only lists the C extensions, which use the
CPython buffer protocol (no numpy headers) and are built by the compiler pip finds.
"""

from setuptools import Extension, setup

# -ffp-contract=off: no fused multiply-add, so that the kernels round exactly as numpy does (-O3 does
# not reorder floating-point operations; only -ffast-math would).
_C_FLAGS = ["-O3", "-ffp-contract=off"]

setup(ext_modules=[
    Extension("scan.runtime._postprocess_c", ["runtime/_postprocess_c.c"], optional=True,
              extra_compile_args=_C_FLAGS),
])
