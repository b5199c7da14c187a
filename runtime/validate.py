"""The one array validator of the runtime: shape, dtype kind and finiteness checks with clear messages.

Every public entry point that takes an array (``Predictor``, the I/O writers, pre- and
post-processing) checks it here, so that a wrong array gets the same kind of message everywhere:
``points: expected shape [N, >=4] (x, y, z, intensity), got [5, 3]``. Errors are ``ValueError``.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from .cleanup import compiled_kernels

__all__ = ["all_finite", "check_array", "check_points"]

#: The float dtypes the compiled finiteness test reads (native byte order).
_NATIVE_FLOATS = (np.dtype(np.float32), np.dtype(np.float64))
#: dtype kinds by the word used in messages.
_KINDS = {"float": "f", "integer": "iu", "numeric": "fiu", "unsigned": "u", "bool": "b"}


def _shape_text(shape: Sequence[int | str | None]) -> str:
    return "[" + ", ".join("?" if d is None else str(d) for d in shape) + "]"


def check_array(a: object, name: str, *, ndim: int | None = None, shape: Sequence[int | str | None] | None = None,
                kind: str = "numeric", min_cols: int | None = None, finite: bool = False,
                doc: str = "") -> np.ndarray:
    """Return ``np.asarray(a)`` after checking it; ValueError naming ``name`` otherwise.

    ndim: required number of dimensions. shape: required sizes (an int is fixed; a str or None
    matches any size, and a str names it in the message). kind: "float", "integer", "unsigned",
    "numeric" (float or integer, not bool) or "bool". min_cols: the last axis must have at least
    this many entries. finite: every value must be finite. doc: what the columns mean, for messages.
    """
    arr = np.asarray(a)
    want = _shape_text(shape) if shape is not None else (f"{ndim}-D" if ndim is not None else "")
    if min_cols is not None and shape is None:
        want = f"[N, >={min_cols}]"
    suffix = f" ({doc})" if doc else ""
    if shape is not None:
        ndim = len(shape)
    if ndim is not None and arr.ndim != ndim:
        raise ValueError(f"{name}: expected shape {want}{suffix}, got {list(arr.shape)}")
    if shape is not None:
        for got, need in zip(arr.shape, shape):
            if isinstance(need, int) and got != need:
                raise ValueError(f"{name}: expected shape {want}{suffix}, got {list(arr.shape)}")
    if min_cols is not None and (arr.ndim < 1 or arr.shape[-1] < min_cols):
        raise ValueError(f"{name}: expected shape {want}{suffix}, got {list(arr.shape)}")
    kinds = _KINDS[kind]
    if arr.dtype.kind not in kinds:
        article = "an" if kind[0] in "aeiou" else "a"
        raise ValueError(f"{name}: expected {article} {kind} array, got dtype {arr.dtype}")
    if finite and arr.dtype.kind == "f" and arr.size and not all_finite(arr):
        bad = int(np.count_nonzero(~np.isfinite(arr)))
        raise ValueError(f"{name}: {bad} of {arr.size} values are NaN or infinite")
    return arr


def all_finite(arr: np.ndarray) -> bool:
    """Whether every value of the float array is finite. A contiguous float32 or float64 array goes
    to the compiled test of the exponent bits (``_postprocess_c.all_finite``, about twice as fast
    as a sum) when it is built. Otherwise: a NaN or an infinity makes the sum NaN or infinite, so
    a finite sum settles it in one pass with no temporary; a sum that overflowed on finite values
    falls back to the element-wise test."""
    kernels = compiled_kernels()
    if kernels is not None and arr.dtype in _NATIVE_FLOATS and arr.flags.c_contiguous:
        return kernels.all_finite(arr.reshape(-1), arr.dtype.itemsize)
    with np.errstate(over="ignore", invalid="ignore"):
        if np.isfinite(arr.sum()):
            return True
    return bool(np.isfinite(arr).all())


def check_points(points: object, *, name: str = "points") -> np.ndarray:
    """A scan as float32[N, C >= 4] (x, y, z metres, intensity, any further columns ignored).

    Integer arrays are converted; a structured array (fields by name) is refused here with a
    pointer to ``scan.runtime.pointcloud2.from_structured``. NaN and infinite values are allowed
    (pre-processing drops such points and they get label 0).
    """
    arr = np.asarray(points)
    if arr.dtype.names is not None:
        raise ValueError(f"{name}: a structured array (fields {list(arr.dtype.names)}); turn it into "
                         "[N, 4] float32 with scan.runtime.pointcloud2.from_structured first")
    arr = check_array(arr, name, ndim=2, min_cols=4, doc="x, y, z, intensity")
    return arr.astype(np.float32, copy=False)
